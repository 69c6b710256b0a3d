"""Metric sinks: the rows a run appends to ``metrics.jsonl``, also sent to TensorBoard or W&B.

``metrics.jsonl`` (:class:`wme.rundir.JsonlLog`) is the source of truth and is always written; a
sink gets each row after its line is in the file, parsed back from that line, so the names and
values it sees are the file's by construction. A sink never changes a run's configuration, run id
or resume logic.

Kinds (:data:`KINDS`), chosen by ``logger=`` of ``wme.algorithms.optimization.optimize`` and
``wme.agents.sac.train_online``:

* ``"none"`` (default): only ``metrics.jsonl``.
* ``"tensorboard"``: tensorboardX event files in ``RUN_DIR/tensorboard/`` (``pip install
  'wme[tensorboard]'``); every scalar of a row is one ``add_scalar(name, value, global_step=step)``.
* ``"wandb"``: one W&B run per run directory (``pip install 'wme[wandb]'``): ``wandb.init(project=
  $WANDB_PROJECT or "wme", dir=RUN_DIR, id=<hash of the directory's absolute path>, resume="allow",
  config=...)`` on the first row, then ``run.log(scalars, step=step)`` per row.

What a row becomes (:func:`scalars`): its int, float and bool fields (bools as 0 / 1), nested dicts
flattened with ``/`` (``{"fit": {"epochs": 6}}`` -> ``fit/epochs``); strings, lists, ``None`` and
non-finite numbers (NaN, inf) are left out (the JSON row keeps them).

The step (:func:`row_step`, unless the run passes its own ``step_of``): the first of the row's fields
``step``, ``env_step``, ``iteration`` that holds an integer, else the row's 0-based line number in
``metrics.jsonl``. Online SAC rows use ``step`` (environment steps); ``optimize`` passes a run-wide
clock (``wme.algorithms.optimization.run_directory.metrics_step``).

Resume: after a kill, a rerun drops the rows of redone work from ``metrics.jsonl``. The first row a
process writes (and the first after any drop) therefore rebuilds TensorBoard's view from the file:
the earlier event files in ``tensorboard/`` are deleted and a new one starts with a purge of every
step (tensorboardX ``purge_step=0``, for a TensorBoard that is watching and has the old events
loaded), then holds every kept row and, after them, the new ones. TensorBoard shows exactly
``metrics.jsonl``. A W&B run's history cannot be rewritten: W&B keeps what it was sent and ignores
(with its own warning) rows of a step below the last it received, so a resumed run's redone rows
keep their first values there. The TensorBoard view is rebuilt by every process that logs to it;
a rerun with ``logger="none"`` leaves it as it was.
"""

from __future__ import annotations

import glob
import hashlib
import importlib
import math
import os
import warnings
from typing import Callable, Iterable, Optional

KINDS = ("none", "tensorboard", "wandb")
"""The valid ``logger`` settings."""

TENSORBOARD_DIR = "tensorboard"
"""The event files' directory inside a run directory."""

STEP_FIELDS = ("step", "env_step", "iteration")
"""The fields :func:`row_step` takes a row's step from, in this order."""

_PACKAGES = {"tensorboard": "tensorboardX", "wandb": "wandb"}

StepFn = Callable[[dict, int], int]


# ---------------------------------------------------------------------------------- rows
def scalars(row: dict, prefix: str = "") -> dict[str, float]:
    """The finite numeric fields of ``row`` as {name: float}; nested dicts flattened with ``/``."""
    out: dict[str, float] = {}
    for key, value in row.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(scalars(value, name + "/"))
        elif isinstance(value, bool):
            out[name] = float(value)
        elif isinstance(value, (int, float)) and math.isfinite(value):
            out[name] = float(value)
    return out


def _as_int(value) -> Optional[int]:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return int(value) if math.isfinite(value) and float(value).is_integer() else None


def row_step(row: dict, index: int) -> int:
    """The step of a metrics row: its first integer field of :data:`STEP_FIELDS`, else ``index``
    (the row's 0-based line number in metrics.jsonl)."""
    for key in STEP_FIELDS:
        step = _as_int(row.get(key))
        if step is not None:
            return step
    return int(index)


# ---------------------------------------------------------------------------------- choosing
def check_kind(kind: Optional[str]) -> str:
    """``kind`` normalised (None -> "none") after checking it is one of :data:`KINDS` and that its
    package imports; ValueError for an unknown name, ImportError naming the extra to install."""
    kind = "none" if kind is None else kind
    if not isinstance(kind, str) or kind not in KINDS:
        raise ValueError(f"unknown logger {kind!r}; choose one of {', '.join(KINDS)}")
    if kind != "none":
        _require(kind)
    return kind


def _require(kind: str):
    package = _PACKAGES[kind]
    try:
        return importlib.import_module(package)
    except ImportError as e:
        raise ImportError(f"logger={kind!r} needs the {package} package, which is not installed ({e}); "
                          f"install it with: pip install 'wme[{kind}]'") from None


# ---------------------------------------------------------------------------------- sinks
class TensorBoardSink:
    """Scalars into tensorboardX event files in ``logdir`` (opened at the first row).

    tensorboardX writes from a background thread: events reach the file within ``FLUSH_SECONDS``
    and for certain at :meth:`close`. Events a kill loses are restored from metrics.jsonl by the
    rebuild at the next process's first row (see the module docstring).
    """

    FLUSH_SECONDS = 5

    def __init__(self, logdir):
        self.logdir = os.fspath(logdir)
        self._tbx = _require("tensorboard")
        self._writer = None
        self._opened = 0
        self._closed = False

    def replay(self, items: Iterable[tuple[dict, int]]) -> None:
        """Start the view anew: delete earlier event files, open one that purges every step, write ``items``."""
        if self._closed:
            raise RuntimeError(f"the TensorBoard sink of {self.logdir} is closed")
        self._close_writer()
        os.makedirs(self.logdir, exist_ok=True)
        for old in glob.glob(os.path.join(glob.escape(self.logdir), "events.out.tfevents.*")):
            os.remove(old)
        self._opened += 1
        self._writer = self._tbx.SummaryWriter(logdir=self.logdir, purge_step=0, flush_secs=self.FLUSH_SECONDS,
                                               filename_suffix=f".{os.getpid()}.{self._opened}")
        for values, step in items:
            self._emit(values, step)

    def write(self, values: dict[str, float], step: int) -> None:
        """One row's scalars at ``step`` (the first write without a :meth:`replay` starts an empty view)."""
        if self._writer is None:
            self.replay(())
        self._emit(values, step)

    def _emit(self, values: dict[str, float], step: int) -> None:
        for name, value in values.items():
            self._writer.add_scalar(name, value, global_step=int(step))

    def _close_writer(self) -> None:
        if self._writer is not None:
            self._writer.close()  # drains tensorboardX's queue into the file
            self._writer = None

    def close(self) -> None:
        """Write out every pending event and close the file; the sink takes no more rows."""
        self._close_writer()
        self._closed = True


def wandb_run_id(run_dir) -> str:
    """The W&B run id of a run directory: stable across reruns (a hash of its absolute path)."""
    return hashlib.sha256(os.path.abspath(os.fspath(run_dir)).encode()).hexdigest()[:16]


class WandbSink:
    """Scalars into one W&B run per run directory (``wandb.init`` at the first row, resumed by id)."""

    def __init__(self, run_dir, config: Optional[dict] = None, run_name: Optional[str] = None):
        self._wandb = _require("wandb")
        self.init_args = dict(project=os.environ.get("WANDB_PROJECT") or "wme", dir=os.fspath(run_dir),
                              id=wandb_run_id(run_dir), name=run_name, config=config, resume="allow")
        self._run = None

    def _started(self):
        if self._run is None:
            self._run = self._wandb.init(**self.init_args)
        return self._run

    def replay(self, items: Iterable[tuple[dict, int]]) -> None:
        """W&B keeps what it was sent: the rows already in metrics.jsonl are not sent again."""
        self._started()

    def write(self, values: dict[str, float], step: int) -> None:
        self._started().log(values, step=int(step))

    def close(self) -> None:
        if self._run is not None:
            self._run.finish()
            self._run = None


class MetricSinks:
    """The sinks of one run (none, one or several) and its step rule; falsy when it has no sink.

    A sink that raises is reported once with a warning and then left out: ``metrics.jsonl`` is
    complete regardless, and a logging problem does not stop a long run.
    """

    def __init__(self, sinks: Iterable = (), step_of: Optional[StepFn] = None):
        self.sinks = list(sinks)
        self.step_of = step_of or row_step

    def __bool__(self) -> bool:
        return bool(self.sinks)

    def _each(self, method: str, *args) -> None:
        for sink in list(self.sinks):
            try:
                getattr(sink, method)(*args)
            except Exception as e:  # noqa: BLE001 - any sink failure: warn, keep the run going
                self.sinks.remove(sink)
                warnings.warn(f"metric sink {type(sink).__name__} failed ({type(e).__name__}: {e}); it receives "
                              "no more rows (metrics.jsonl is complete)", stacklevel=3)

    def replay(self, rows: list[dict]) -> None:
        """Give the sinks the rows metrics.jsonl holds now (a process's first write, or after a drop)."""
        items = [(scalars(r), self.step_of(r, n)) for n, r in enumerate(rows)]
        self._each("replay", items)

    def add(self, row: dict, index: int) -> None:
        """Forward one row, line ``index`` (0-based) of metrics.jsonl."""
        self._each("write", scalars(row), self.step_of(row, index))

    def close(self) -> None:
        for sink in self.sinks:
            try:
                sink.close()
            except Exception as e:  # noqa: BLE001 - closing must not hide the run's own error
                warnings.warn(f"closing metric sink {type(sink).__name__} failed: {e}", stacklevel=2)

    def __enter__(self) -> "MetricSinks":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_sinks(kind: Optional[str], run_dir, *, config: Optional[dict] = None, run_name: Optional[str] = None,
               step_of: Optional[StepFn] = None) -> MetricSinks:
    """The sinks of ``logger=kind`` for the run directory ``run_dir`` (see the module docstring).

    ``config`` is the run's configuration (W&B's run config), ``run_name`` its display name (W&B),
    ``step_of(row, index)`` the step rule (default :func:`row_step`). Nothing is created on disk or
    online before the first row. Raises ValueError for an unknown kind or a kind other than "none"
    without ``run_dir``, ImportError when the kind's package is missing.
    """
    kind = check_kind(kind)
    if kind == "none":
        return MetricSinks(step_of=step_of)
    if run_dir is None:
        raise ValueError(f"logger={kind!r} logs the rows of a run directory's metrics.jsonl; pass a run directory")
    if kind == "tensorboard":
        sink = TensorBoardSink(os.path.join(os.fspath(run_dir), TENSORBOARD_DIR))
    else:
        sink = WandbSink(run_dir, config=config, run_name=run_name)
    return MetricSinks([sink], step_of=step_of)


__all__ = [
    "KINDS", "MetricSinks", "STEP_FIELDS", "TENSORBOARD_DIR", "TensorBoardSink", "WandbSink", "check_kind",
    "open_sinks", "row_step", "scalars", "wandb_run_id",
]
