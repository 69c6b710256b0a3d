"""Peer estimators that wme is compared with: :mod:`wme.baselines.fqe`, Fitted Q-Evaluation (wme's JAX
backend, :mod:`wme.baselines.fqe_jax`, or d3rlpy's behind the optional extra ``wme[fqe]``). Importing this
package needs no extra; the d3rlpy backend without its extra raises ImportError naming the extra."""

from wme.baselines.fqe import FQEConfig, FQEResult, fqe_evaluate
from wme.baselines.fqe_jax import fqe_evaluate_batch

__all__ = ["FQEConfig", "FQEResult", "fqe_evaluate", "fqe_evaluate_batch"]
