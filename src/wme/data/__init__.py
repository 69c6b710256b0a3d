"""Offline datasets (docs/method.md [M1]-[M3], data D): container, loaders, validation, collection.

- :class:`Dataset`: frozen container of D4RL-named arrays with episode helpers.
- :func:`load`: D4RL HDF5, our .npz, local Minari datasets (never downloads).
- :func:`collect` / :func:`collect_random`: run a policy in a gymnasium env.
- :func:`summarize` / :func:`format_summary` / :func:`inspect_path`: summaries.
- :class:`Normalizer`: per-dimension affine normaliser.
"""

from wme.data.collect import collect, collect_random
from wme.data.dataset import Dataset, DataWarning
from wme.data.loaders import derive_next_observations, fetch_minari, load
from wme.data.normalizer import Normalizer
from wme.data.summary import format_summary, inspect_path, summarize
from wme.data.validation import DatasetValidationError

__all__ = [
    "Dataset",
    "DataWarning",
    "DatasetValidationError",
    "Normalizer",
    "collect",
    "collect_random",
    "derive_next_observations",
    "fetch_minari",
    "format_summary",
    "inspect_path",
    "load",
    "summarize",
]
