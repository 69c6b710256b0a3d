"""``wme select`` (rank candidate policies by their off-policy estimate and choose one) and ``wme evaluate
policy`` (one policy's estimate with its diagnostics), both from logged data alone; the work is
:func:`wme.selection.select_policy`."""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Literal, Optional

Method = Literal["simplified", "erm", "fqe"]
"""wme.selection.SELECT_METHODS."""
Preset = Literal["smoke", "cpu"]
"""wme.selection.SELECT_PRESETS."""


def _name(path: str) -> str:
    return os.path.basename(os.fspath(path).rstrip("/")).rsplit(".", 1)[0] or "x"


def _run_selection(dataset, policies, method, alpha, preset, seed, out, progress):
    from wme.selection import select_policy

    try:
        return select_policy(dataset, list(policies), method, alpha=alpha, preset=preset, seed=seed, out=out,
                             progress=progress)
    except ImportError as e:  # a missing optional extra: one line with the install command
        raise ValueError(str(e)) from None


@dataclasses.dataclass(frozen=True)
class Select:
    """Rank candidate policies by their value estimated from the dataset alone and choose the best. Candidates:
    policy directories, `wme train` run directories (each of their snapshots), directories of policy
    directories, d3rlpy saved models (.d3). Writes ranking.json and ranking.md to --out; re-running resumes
    (the model is fitted once and kept there)."""

    dataset: str
    """Dataset name in the cache (e.g. hopper-medium) or a file path."""
    policies: tuple[str, ...]
    """Candidate policies (paths)."""
    method: Method = "simplified"
    """simplified (weighted model, Algorithm 2), erm (unweighted model) or fqe (Fitted Q-Evaluation)."""
    alpha: float = 0.2
    """Weight power w^alpha of the simplified method."""
    preset: Preset = "cpu"
    """smoke (seconds) or cpu (the OPE benchmark's settings)."""
    seed: int = 0
    """Seed of the subsample, model fit and Monte-Carlo draws (the same for every candidate)."""
    out: Optional[str] = None
    """Output directory (default runs/select-DATASET-METHOD)."""
    progress: bool = True
    """Progress bars."""

    def run(self, command: str) -> int:
        out = self.out or os.path.join("runs", f"select-{_name(self.dataset)}-{self.method}")
        sel = _run_selection(self.dataset, self.policies, self.method, self.alpha, self.preset, self.seed, out,
                             self.progress)
        from wme.selection import ranking_markdown

        print(ranking_markdown(sel))
        print(f"chosen: {sel.chosen} ({sel.ranking[0]['source']})")
        print(f"wrote {os.path.join(out, 'ranking.json')} and ranking.md")
        return 0


@dataclasses.dataclass(frozen=True)
class EvaluatePolicy:
    """Estimate one policy's discounted return from the dataset alone, with its standard error and the
    diagnostics (effective sample size of the weights, fraction of diverged model episodes). Prints the
    result and writes it as JSON (evaluation.json in --out)."""

    dataset: str
    """Dataset name in the cache (e.g. hopper-medium) or a file path."""
    policy: str
    """Policy directory (or a d3rlpy saved model)."""
    method: Method = "simplified"
    """simplified (weighted model, Algorithm 2), erm (unweighted model) or fqe (Fitted Q-Evaluation)."""
    alpha: float = 0.2
    """Weight power w^alpha of the simplified method."""
    preset: Preset = "cpu"
    """smoke (seconds) or cpu (the OPE benchmark's settings)."""
    seed: int = 0
    """Seed of the subsample, model fit and Monte-Carlo draws."""
    out: Optional[str] = None
    """Output directory (default runs/evaluate-DATASET-POLICY-METHOD)."""
    progress: bool = True
    """Progress bars."""

    def run(self, command: str) -> int:
        from wme.jsonio import write_json_atomic

        out = self.out or os.path.join("runs", f"evaluate-{_name(self.dataset)}-{_name(self.policy)}-{self.method}")
        sel = _run_selection(self.dataset, (self.policy,), self.method, self.alpha, self.preset, self.seed, out,
                             self.progress)
        r = sel.ranking[0]
        rec = {"dataset": sel.dataset, "policy": r["source"], "method": sel.method, "alpha": sel.alpha,
               "preset": sel.preset, "seed": sel.seed, "rows": sel.rows, "estimate": r["estimate"],
               "standard_error": r["standard_error"], "ess": r.get("ess"),
               "diverged_fraction": r.get("diverged_fraction"), "seconds": sel.seconds, "command": command}
        write_json_atomic(os.path.join(out, "evaluation.json"), rec)
        print(json.dumps(rec, indent=2))
        print(f"wrote {os.path.join(out, 'evaluation.json')}")
        return 0
