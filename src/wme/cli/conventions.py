"""The conventions every ``wme`` command follows, in one place (docs/cli.md lists them for users).

- One flag name per idea on every command (``--model.hidden-sizes``, ``--ratio.hidden-sizes``,
  ``--seeds``, ``--alpha`` for the weight power and ``--sac.temperature`` for SAC's).
- ``--seeds`` is a list (``--seeds 1 2 3``); the range form ``--seeds 1-5`` is expanded here.
- Booleans are flags: ``--progress/--no-progress``. The older ``--flag true|false`` form is rewritten
  here with a deprecation note.
- Renamed flags keep working for one version (:data:`DEPRECATED`), with a one-line note on stderr.
- Errors are one line ``wme: error: ...`` and exit status 2 (:class:`UsageError`, or any ValueError
  raised by a command); ``--debug`` anywhere on the line shows the traceback instead.
- "Did you mean" for names a user types (:func:`did_you_mean`).
- Library modules log with :mod:`logging`; the CLI routes those records to stderr
  (:func:`setup_logging`).
"""

from __future__ import annotations

import dataclasses
import logging
import re
import sys
import typing
from typing import Iterable, Optional, Sequence

from wme.suggest import did_you_mean  # noqa: F401 - the CLI's "did you mean"

TRUE_WORDS, FALSE_WORDS = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


class UsageError(ValueError):
    """A command line that cannot be run: printed as one line ``wme: error: ...``, exit status 2."""


def note(text: str) -> None:
    """One line ``wme: note: TEXT`` on stderr (deprecations, defaults left out)."""
    print(f"wme: note: {text}", file=sys.stderr)


# ----------------------------------------------------------------------------------------------
# renamed flags (kept for one version)
# ----------------------------------------------------------------------------------------------

_SAC_TEMPERATURE = {"--sac.init-alpha": "--sac.temperature", "--sac.auto-alpha": "--sac.learn-temperature",
                    "--sac.alpha-lr": "--sac.temperature-lr"}
_OPE = {"--hidden": "--model.hidden-sizes", "--members": "--model.num-members", "--elites": "--model.num-elites",
        "--model-max-epochs": "--model.max-epochs", "--ratio-hidden": "--ratio.hidden-sizes"}

DEPRECATED: dict[tuple[str, ...], dict[str, str]] = {
    ("train",): dict(_SAC_TEMPERATURE),
    ("bench", "d4rl"): {**_SAC_TEMPERATURE, "--seed-list": "--seeds"},
    ("bench", "ope"): dict(_OPE),
    ("bench", "pendulum-control"): dict(_SAC_TEMPERATURE),
    ("evaluate", "pendulum"): {"--model-hidden-sizes": "--model.hidden-sizes"},
}
"""Command words -> {old flag: new flag} (hyphenated spellings; the underscore forms match too)."""

DEPRECATED_PREFIXES: dict[tuple[str, ...], dict[str, str]] = {("bench", "pendulum-control"): {"--optimization.": "--"}}
"""Command words -> {old prefix: new prefix} of whole option groups (applied before :data:`DEPRECATED`)."""

SEED_COUNT_BASE: dict[tuple[str, ...], int] = {("bench", "d4rl"): 1, ("bench", "ope"): 0}
"""Commands whose ``--seeds N`` used to be a count (seeds BASE..BASE+N-1): a lone value keeps that
meaning for one version, with a note."""


def _canon(flag: str) -> str:
    return flag.replace("_", "-")


def parse_seeds(tokens: Sequence[str]) -> list[int]:
    """``["1", "2", "5-7"]`` -> ``[1, 2, 5, 6, 7]`` (a range ``A-B`` includes both ends)."""
    out: list[int] = []
    for t in tokens:
        m = re.fullmatch(r"(-?\d+)-(-?\d+)", t.strip())
        if m:
            a, b = int(m.group(1)), int(m.group(2))
            if b < a:
                raise UsageError(f"argument --seeds: the range {t!r} is empty (write A-B with A <= B)")
            out.extend(range(a, b + 1))
        else:
            try:
                out.append(int(t))
            except ValueError:
                raise UsageError(f"argument --seeds: expected integers or ranges A-B, got {t!r}") from None
    return out


def rewrite_argv(words: tuple[str, ...], argv: Sequence[str], bool_flags: Iterable[str] = ()) -> list[str]:
    """The command line tyro is given: deprecated flags renamed, ``--seeds`` ranges expanded, a lone
    ``--seeds N`` count of the commands in :data:`SEED_COUNT_BASE` turned into its seeds, and
    ``--flag true|false`` of a boolean flag turned into ``--flag`` / ``--no-flag``; a note for each old
    form. ``bool_flags``: the command's boolean flags (hyphenated, e.g. ``--model.learn-reward``)."""
    renames = {_canon(k): v for k, v in DEPRECATED.get(words, {}).items()}
    bools = {_canon(b) for b in bool_flags}
    out: list[str] = []
    args = list(argv)
    i = 0
    while i < len(args):
        a = args[i]
        flag, eq, value = a.partition("=") if a.startswith("--") else (a, "", "")
        canon = _canon(flag)
        given = flag
        for old, new in DEPRECATED_PREFIXES.get(words, {}).items():
            if canon.startswith(old):
                flag = canon = new + canon[len(old):]
        if canon in renames:
            flag = canon = renames[canon]
        if flag != given:
            note(f"{given} is deprecated (it goes in the next version); use {flag}")
        if canon == "--seeds" or (canon.endswith(".seeds") and canon.startswith("--")):
            vals = [value] if eq else []
            j = i + 1
            while not eq and j < len(args) and not args[j].startswith("--"):
                vals.append(args[j])
                j += 1
            if a.startswith("--seed-list") or a.startswith("--seed_list"):
                pass
            elif len(vals) == 1 and words in SEED_COUNT_BASE and re.fullmatch(r"\d+", vals[0]):
                base, n = SEED_COUNT_BASE[words], int(vals[0])
                if n < 1:
                    raise UsageError(f"--seeds must be >= 1 as a number of seeds (deprecated: --seeds is a list "
                                     f"of seeds), got {n}")
                rng = f"{base}-{base + n - 1}"
                note(f"--seeds {n} as a number of seeds is deprecated (it goes in the next version): it means "
                     f"--seeds {rng} here; --seeds is a list (--seeds 1 2 3, or a range --seeds {rng})")
                vals = [rng]
            out.append(flag)
            out.extend(str(s) for s in parse_seeds(vals))
            i = j if not eq else i + 1
            continue
        if canon in bools:
            nxt = value if eq else (args[i + 1] if i + 1 < len(args) else None)
            if nxt is not None and nxt.strip().lower() in TRUE_WORDS + FALSE_WORDS:
                on = nxt.strip().lower() in TRUE_WORDS
                new = canon if on else _negated(canon)
                note(f"{flag} {nxt} is deprecated (it goes in the next version); write {new}")
                out.append(new)
                i += 1 if eq else 2
                continue
        out.append(flag + (eq + value if eq else ""))
        i += 1
    return out


def _negated(flag: str) -> str:
    """``--model.learn-reward`` -> ``--model.no-learn-reward`` (tyro's negation form)."""
    body = flag[2:]
    head, dot, leaf = body.rpartition(".")
    return "--" + (head + dot if dot else "") + "no-" + leaf


def bool_flags(cls: type, prefix: str = "") -> list[str]:
    """The boolean flags tyro makes of a dataclass's ``bool`` fields (nested dataclasses included,
    ``tyro.conf.arg(name=...)`` honoured), hyphenated: ``["--progress", "--model.learn-reward", ...]``."""
    import tyro

    out: list[str] = []
    hints = typing.get_type_hints(cls, include_extras=True)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp = hints.get(f.name, f.type)
        name = f.name
        base = tp
        while typing.get_origin(base) is typing.Annotated:
            for meta in base.__metadata__:
                if isinstance(meta, tyro.conf._confstruct._ArgConfig) and meta.name is not None:
                    name = meta.name
            base = typing.get_args(base)[0]
        if base is bool:
            out.append("--" + _canon(prefix + name))
        elif dataclasses.is_dataclass(base):
            out.extend(bool_flags(base, prefix + (name + "." if name else "")))
    return out


# ----------------------------------------------------------------------------------------------
# optional methods (extras)
# ----------------------------------------------------------------------------------------------


def optional_methods(methods: Sequence[str], *, explicit: bool, extras: dict[str, tuple[bool, str]]) -> tuple[str, ...]:
    """The methods a run uses: ``extras`` maps a method to (its package is installed, install line).
    A method whose extra is missing is left out of a default list with one logged line, and an
    explicit request for it fails (UsageError with the install line)."""
    keep = []
    for m in methods:
        if m in extras and not extras[m][0]:
            if explicit:
                raise UsageError(f"method {m!r} needs an optional extra: {extras[m][1]}")
            logging.getLogger("wme").warning("%s left out of the default methods: it needs %s", m, extras[m][1])
            continue
        keep.append(m)
    return tuple(keep)


# ----------------------------------------------------------------------------------------------
# logging
# ----------------------------------------------------------------------------------------------


class _TqdmHandler(logging.Handler):
    """Writes through ``tqdm.write`` (so that a record does not break a progress bar) to ``stream``, or
    to the ``sys.stderr`` of the moment."""

    def __init__(self, stream=None):
        super().__init__()
        self._stream = stream

    def emit(self, record: logging.LogRecord) -> None:
        try:
            from tqdm import tqdm

            tqdm.write(self.format(record), file=self._stream or sys.stderr)
        except Exception:  # noqa: BLE001 - logging must not raise
            self.handleError(record)


class _WmeFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        prefix = "wme: note: " if record.levelno >= logging.WARNING else "wme: "
        return prefix + record.getMessage()


def setup_logging(debug: bool = False, stream=None) -> None:
    """Route the ``wme`` loggers to stderr (INFO; DEBUG with ``--debug``), one line per record."""
    logger = logging.getLogger("wme")
    for h in list(logger.handlers):
        if getattr(h, "_wme_cli", False):
            logger.removeHandler(h)
    handler = _TqdmHandler(stream)
    handler._wme_cli = True  # type: ignore[attr-defined]
    handler.setFormatter(_WmeFormatter())
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG if debug else logging.INFO)


def one_line(box: str) -> Optional[str]:
    """The message of one of tyro's error boxes on one line (its first part, a "did you mean" from its
    "Perhaps you meant" part); ``None`` if ``box`` holds none."""
    title, parts = None, [[]]
    for raw in box.splitlines():  # rich draws the frame in ASCII (+, -, |) where stderr is not UTF-8
        s = raw.strip()
        if title is None and s[:1] in ("╭", "+"):
            title = s.strip("╭╮+-─ ").strip()
            continue
        if s[:1] in ("╰", "+"):
            break
        s = s.strip("│|").strip()
        if s and set(s) <= set("─━- "):
            parts.append([])
        elif s:
            parts[-1].append(s)
    if title is None and len(parts) > 1 and len(parts[0]) == 1:  # no frame (a plain terminal): title, rule, text
        title, parts = parts[0][0], parts[1:]
    body = parts[0]
    if title is None and not body:
        return None
    if body and body[0].lower().startswith("missing from"):
        missing = [b.split()[0] for b in body[1:] if b.startswith("-")]
        if missing:
            return "missing required option(s): " + ", ".join(missing)
        return f"missing the required argument {body[1].split()[0]}" if len(body) > 1 else (title or body[0])
    text = " ".join(body) if body else (title or "")
    for part in parts[1:]:
        if part and part[0].lower().startswith("perhaps you meant"):
            flags = [b.split()[0].rstrip(",") for b in part[1:] if b.startswith("-")]
            if flags:
                text += " (did you mean " + " or ".join(flags[:3]) + "?)"
    return text
