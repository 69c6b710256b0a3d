"""Building D4RL-protocol datasets (experiments.md [E2]): behaviour policies (trained or shipped),
rollouts, replay prefixes, dataset cards, Minari export. Sits above ``wme.agents`` and
``wme.data``; ``wme.data`` itself stays plain data (container, loaders, validation).

- :func:`build_dataset` (``wme data build``): one ``<task>-<kind>`` dataset and its card.
- :mod:`wme.datasets.behaviour`: behaviour settings, runs, the shipped policies.
- :mod:`wme.datasets.minari_export`: write a dataset as a Minari dataset.
"""

from wme.datasets.build import DEFAULT_SIZE, FORMATS, SOURCES, build_dataset, dataset_card

__all__ = ["DEFAULT_SIZE", "FORMATS", "SOURCES", "build_dataset", "dataset_card"]
