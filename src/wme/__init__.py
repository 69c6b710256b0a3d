"""wme: weighted model estimation for offline model-based reinforcement learning.

Hishinuma & Senda, "Weighted model estimation for offline model-based
reinforcement learning", NeurIPS 2021. See SPEC.md for the mathematics.
"""

__version__ = "0.1.0"
