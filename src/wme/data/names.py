"""D4RL-protocol dataset names: ``<task>-<kind>`` (experiments.md [E2]), without any building logic."""

from __future__ import annotations

TASKS = ("halfcheetah", "hopper", "walker2d")
KINDS = ("random", "medium", "medium-replay", "expert", "medium-expert")


def parse_name(name: str) -> tuple[str, str]:
    """'hopper-medium-expert' -> ('hopper', 'medium-expert'); clear error otherwise."""
    task, _, kind = str(name).partition("-")
    if task not in TASKS or kind not in KINDS:
        raise ValueError(
            f"unknown dataset name {name!r}: expected <task>-<kind> with task in {list(TASKS)} "
            f"and kind in {list(KINDS)}, e.g. 'hopper-medium'"
        )
    return task, kind


def build_command(name: str, size: int | None = None, seed: int = 0, *, retrain: bool = False,
                  out: str | None = None, fmt: str = "hdf5") -> str:
    """The ``wme data build`` command line that builds ``name`` with these settings."""
    cmd = f"wme data build {name}"
    if size is not None:
        cmd += f" --size {int(size)}"
    if seed:
        cmd += f" --seed {int(seed)}"
    if retrain:
        cmd += " --retrain"
    if out is not None:
        cmd += f" --out {out}"
    if fmt != "hdf5":
        cmd += f" --format {fmt}"
    return cmd
