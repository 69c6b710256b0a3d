"""The pendulum policy-evaluation study (experiments.md [E1], paper Sec. 6.1 and Fig. 1).

:func:`run_pendulum_study` reproduces the paper's experiment end to end:

1. the true discounted return of the target policy (a swing-up controller, experiments.md [E1]) from
   ``true_return_episodes`` real episodes (experiments.md [E0]: 100 episodes of 200 steps, gamma 0.99);
2. per seed: the offline data (``generate_offline_dataset(seed)``: 5 random-torque episodes),
   ONE ERM fit (``evaluate(method="erm")``), then Algorithm 2 ("simplified", method.md [M11]),
   Algorithm 1 ("full": the descent scheme on L_hat, method.md [M10]) and Algorithm 1 as the authors'
   code runs it ("full_authors"; optional "full_weighted_fit", the earlier scheme), all started from
   that same ERM model (``erm_model=``), as in Fig. 1(b); every returned model's stationarity
   (||grad L_hat||, L_hat under fresh weights, the same keys for every method of a seed) is recorded;
3. ``summary.json``, ``report.md`` (side by side with the paper's numbers) and the three
   Fig. 1 panels (:mod:`wme.bench.plots`) in ``out_dir``.

Resumable: every finished (seed, method) publishes its selected model
``out_dir/partial/seed{S}_{method}_model`` (one directory renamed into place), then writes
``out_dir/partial/seed{S}_{method}.json`` (atomically; it marks the pair complete) (the ERM model of a seed is
``seed{S}_erm_model``); a re-run with the same ``out_dir`` loads them instead of recomputing.
The true return (``partial/true_return.json``) and the data of the figures
(``partial/plot_data_seed{S}.npz``) are cached the same way. ``partial/study_config.json``
guards against mixing configurations: a re-run whose settings differ in anything but
``seeds`` / ``methods`` raises ValueError.

Randomness: seed S uses ``generate_offline_dataset(S)`` for its data and the study key
``fold_in(PRNGKey(S), 2021)`` split into (ERM key, weighted-loop key, figure key); the
weighted methods share the weighted-loop key (common random numbers: their checkpoint 0 is
identical), and the stationarity estimates use ``fold_in`` of the study key with 1. The true
return uses ``PRNGKey(true_return_seed)``.

Modules: :mod:`~wme.bench.pendulum.config` (:class:`PendulumStudyConfig`, :func:`pendulum_preset`),
:mod:`~wme.bench.pendulum.cells` (one (seed, method) cell, the true return and the figure data, cached),
:mod:`~wme.bench.pendulum.study` (:func:`run_pendulum_study`), :mod:`~wme.bench.pendulum.report` (the
per-method statistics, the paper's numbers and the Markdown report).
"""

from wme.bench.common import machine_info
from wme.bench.pendulum.cells import make_target_policy
from wme.bench.pendulum.config import STUDY_METHODS, PendulumStudyConfig, pendulum_preset
from wme.bench.pendulum.report import default_reference_path, format_report, load_paper_reference
from wme.bench.pendulum.study import run_pendulum_study

__all__ = [
    "STUDY_METHODS", "PendulumStudyConfig", "default_reference_path", "format_report", "load_paper_reference",
    "machine_info", "make_target_policy", "pendulum_preset", "run_pendulum_study",
]
