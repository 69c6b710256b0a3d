"""Model-based off-policy evaluation benchmark in the style of DOPE (Fu et al., ICLR 2021).

Question (docs/method.md [M4]-[M6]): does weighting the model fit by the artificial weight make the
model a better judge of policies, and a better one than Fitted Q-Evaluation? For each dataset (built
from the shipped behaviour policies), take K target policies of varied quality (by default the shipped
DOPE-sized set of the task, :mod:`~wme.bench.ope.targets`: 11 SAC checkpoints spread over the range of
their values; or checkpoints of a behaviour run trained in the cache, spread over the ranks of their
evaluated returns), compute each one's true discounted return in the real environment (with enough
episodes that its standard error is below ``true_se_fraction`` of the range), and estimate it from the
dataset with each method:

- ``erm``: the maximum-likelihood ensemble, one fit per (dataset, seed) shared by all policies;
- ``simplified`` (Algorithm 2) for each alpha: weighted re-fits started from that ERM model,
  with weights between the offline (s, a) and the model's d^pi of each target policy;
- ``fqe``: d3rlpy's Fitted Q-Evaluation (:mod:`wme.baselines.fqe`, the ``wme[fqe]`` extra) on the same
  subsample of the same seed.

Metrics per dataset and method (DOPE, Sec. 5): mean absolute error over policies (also divided
by the range max - min of the true returns), Spearman rank correlation between estimates and
true returns, and regret@1 = (max true return - true return of the policy ranked first by the
estimates) / (max - min). Each is computed per seed; the report gives mean and std over seeds.

Returns are discounted: eta^pi = E[sum_{t<H} gamma^t r_t], gamma = 0.99, H = 1000 (D4RL's
episode length) in both the real environment and the model; the model's start states are
the dataset's episode starts. A model episode ends, without further reward, once it diverges:
by default once a state leaves the data's per-dimension range widened by ``divergence_factor``
(1.0) times that range on each side (:func:`wme.rollout.divergence_bounds`). The fraction of
model episodes that diverged is recorded per (policy, method, seed) and summarised per method
(``diverged_fraction``); above 5 % a RuntimeWarning is raised. Each method's compute time per seed is
reported, and per dataset the best weighted method is compared with FQE (paired differences over seeds).
Resumable: every (dataset, seed) model cell, every FQE fit and every true return is cached under
``out_dir/partial``.

Modules: :mod:`~wme.bench.ope.config` (:class:`OPEConfig`, :func:`ope_preset`), :mod:`~wme.bench.ope.cells`
(the target policies, the true returns and one (dataset, seed) cell, cached; local or Ray),
:mod:`~wme.bench.ope.metrics` (the DOPE metrics and their aggregation over seeds),
:mod:`~wme.bench.ope.benchmark` (:func:`run_ope_benchmark`), :mod:`~wme.bench.ope.report` (report.md,
scatter.png).
"""

from wme.bench.ope.benchmark import run_ope_benchmark, versus_fqe
from wme.bench.ope.cells import select_target_policies, subsample_episodes
from wme.bench.ope.config import OPEConfig, ope_preset
from wme.bench.ope.metrics import _diverged_mean, ope_metrics, spearman  # noqa: F401  (_diverged_mean: tests)
from wme.bench.ope.report import format_report, plot_scatter

__all__ = [
    "OPEConfig", "format_report", "ope_metrics", "ope_preset", "plot_scatter", "run_ope_benchmark",
    "select_target_policies", "spearman", "subsample_episodes", "versus_fqe",
]
