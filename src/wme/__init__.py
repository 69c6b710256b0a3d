"""wme: weighted model estimation for offline model-based reinforcement learning.

Hishinuma & Senda, "Weighted model estimation for offline model-based
reinforcement learning", NeurIPS 2021. See docs/method.md for the mathematics.

``wme.evaluate_policy``, ``wme.train`` and ``wme.select_policy`` (see :mod:`wme.api`, :mod:`wme.selection`) are imported lazily so that
``import wme`` stays cheap.
"""

__version__ = "0.1.0"


def __getattr__(name):
    if name in ("evaluate_policy", "PolicyEvaluation", "train"):
        from wme import api

        return getattr(api, name)
    if name in ("select_policy", "Selection"):
        from wme import selection

        return getattr(selection, name)
    raise AttributeError(f"module 'wme' has no attribute {name!r}")
