"""Peer estimators that wme is compared with, behind optional extras (``wme[fqe]``): :mod:`wme.baselines.fqe`,
d3rlpy's Fitted Q-Evaluation. Importing this package needs none of them; calling one without its extra
raises ImportError naming the extra."""

from wme.baselines.fqe import FQEConfig, FQEResult, fqe_evaluate

__all__ = ["FQEConfig", "FQEResult", "fqe_evaluate"]
