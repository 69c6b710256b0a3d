"""Offline policy selection: choosing among candidate policies with off-policy estimates from logged data.

:func:`select_policy` ranks candidates (policy directories, ``wme train`` snapshots, d3rlpy models, callables;
:mod:`wme.selection.candidates`) by wme's weighted-model estimate (or ERM, or FQE) and returns the chosen one
(:mod:`wme.selection.select`); :func:`select_run_policy` makes a ``wme train`` run's policy the chosen
snapshot (``wme train --select ope``; :mod:`wme.selection.run`).
"""

from wme.selection.candidates import Candidate, resolve_candidates
from wme.selection.run import SELECT_RULES, select_run_policy
from wme.selection.select import SELECT_METHODS, SELECT_PRESETS, Selection, ranking_markdown, select_policy

__all__ = ["Candidate", "SELECT_METHODS", "SELECT_PRESETS", "SELECT_RULES", "Selection", "ranking_markdown",
           "resolve_candidates", "select_policy", "select_run_policy"]
