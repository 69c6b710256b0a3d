"""The ``wme`` command: finds the command a command line names and hands the rest to tyro.

Every command is a frozen dataclass with a ``run() -> int`` method (``wme.cli.data``,
``wme.cli.models``, ``wme.cli.studies``, ``wme.cli.train``); tyro builds its parser, its
``--help`` (every field with its default, the help text from the field docstrings) and its
errors from that dataclass. This module only

- maps the leading words of the command line (``data build``, ``bench ope``, ...) to that
  dataclass, importing its module lazily so that ``wme data info`` does not pay for JAX-heavy
  imports of the other commands;
- reads ``--preset NAME`` first where a command has presets, so that the defaults tyro shows and
  fills in are the chosen preset's and the flags given override them;
- applies the conventions of :mod:`wme.cli.conventions` before tyro reads the line (renamed flags
  kept for one version with a note, ``--seeds`` ranges, ``--flag true|false`` of a boolean flag) and
  turns every error, tyro's included, into one line ``wme: error: ...`` on stderr with exit status 2
  (``--debug`` anywhere on the line shows the traceback instead);
- prints the short help of commands with many options (``wme train --help``; ``--help-all``: all of
  them, :mod:`wme.cli.helptext`).
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import shlex
import sys
from typing import Any, Optional, Sequence

import tyro

from wme import __version__
from wme.cli.helptext import HELP_ALL, short_help
from wme.cli.conventions import FALSE_WORDS, TRUE_WORDS, UsageError, bool_flags, did_you_mean, one_line, rewrite_argv, setup_logging

COMMANDS: dict[tuple[str, ...], tuple[str, str]] = {
    ("data", "info"): ("wme.cli.data:DataInfo", "size, episodes, return statistics and validation problems of a dataset"),
    ("data", "build"): ("wme.cli.data:DataBuild",
                        "build a D4RL-protocol dataset (<task>-<kind>) from the shipped behaviour policies"),
    ("data", "behaviour"): ("wme.cli.data:DataBehaviour", "train (or resume) a SAC behaviour run in a MuJoCo task"),
    ("data", "list"): ("wme.cli.data:DataList", "datasets built in the cache, with their cards"),
    ("model", "fit"): ("wme.cli.models:ModelFit", "fit the ensemble by maximum likelihood and report held-out NLL"),
    ("evaluate", "pendulum"): ("wme.cli.studies:EvaluatePendulum",
                               "ERM vs Algorithm 2 vs Algorithm 1 on the paper's pendulum (Fig. 1)"),
    ("evaluate", "policy"): ("wme.cli.select:EvaluatePolicy", "estimate one policy's value from logged data (estimate, SE, diagnostics)"),
    ("select",): ("wme.cli.select:Select", "choose among candidate policies by their off-policy estimates from logged data"),
    ("train",): ("wme.cli.train:Train",
                 "policy optimisation by weighted model estimation (Algorithm 3, EM) on an offline dataset"),
    ("bench", "ope"): ("wme.cli.studies:BenchOPE",
                       "DOPE-style OPE benchmark: ERM vs weighted model estimates of SAC checkpoints"),
    ("bench", "d4rl"): ("wme.cli.train:BenchD4RL",
                        "D4RL-style policy optimisation grid (paper Table 1): datasets x alphas x seeds"),
    ("bench", "peers"): ("wme.cli.peers:BenchPeers", "d3rlpy's TD3+BC / IQL / CQL on the same data and evaluation as wme"),
    ("bench", "pendulum-control"): ("wme.cli.control:BenchPendulumControl",
                                    "Algorithm 3 on the paper's pendulum: alpha 0 vs alpha > 0 over seeds"),
    ("demo",): ("wme.cli.models:Demo", "run the embedded default job (no downloads)"),
}
"""Command words -> ("module:Class" of its dataclass, one line of help)."""

GROUPS = {"data": "inspect and build datasets", "model": "fit dynamics models",
          "evaluate": "policy-evaluation studies", "bench": "benchmark grids (off-policy evaluation, D4RL, pendulum control)"}


CommandLineError = UsageError
"""A command line that names no command or misses a required option (one line, exit 2)."""


# ----------------------------------------------------------------------------------------------
# bool / None values as this CLI has always read them
# ----------------------------------------------------------------------------------------------

def _bool_from_str(args: list[str]) -> bool:
    v = args[0].strip().lower()
    if v in TRUE_WORDS:
        return True
    if v in FALSE_WORDS:
        return False
    raise ValueError(f"expected a boolean (true/false, yes/no, 1/0), got {args[0]!r}")


def _none_from_str(args: list[str]) -> None:
    if args[0].strip().lower() != "none":
        raise ValueError(f"expected 'none', got {args[0]!r}")
    return None


REGISTRY = tyro.constructors.ConstructorRegistry()


@REGISTRY.primitive_rule
def _bool_rule(info: tyro.constructors.PrimitiveTypeInfo):
    """An optional boolean's value (``--penalty-one-minus-gamma 0``); plain booleans are flags."""
    if info.type is not bool:
        return None
    return tyro.constructors.PrimitiveConstructorSpec(
        nargs=1, metavar="{true,false}", instance_from_str=_bool_from_str,
        is_instance=lambda x: isinstance(x, bool), str_from_instance=lambda x: ["true" if x else "false"])


@REGISTRY.primitive_rule
def _none_rule(info: tyro.constructors.PrimitiveTypeInfo):
    if info.type is not type(None):
        return None
    return tyro.constructors.PrimitiveConstructorSpec(
        nargs=1, metavar="none", instance_from_str=_none_from_str,
        is_instance=lambda x: x is None, str_from_instance=lambda x: ["none"])


# ----------------------------------------------------------------------------------------------
# finding the command
# ----------------------------------------------------------------------------------------------


def _split(argv: Sequence[str]) -> tuple[tuple[str, ...], list[str]]:
    """(command words, the rest); ``CommandLineError`` with the choices when no command matches."""
    words: tuple[str, ...] = ()
    for i, a in enumerate(argv):
        if a.startswith("-"):
            break
        cand = words + (a,)
        if cand in COMMANDS:
            return cand, list(argv[i + 1:])
        if not any(k[: len(cand)] == cand for k in COMMANDS):
            choices = sorted({k[len(words)] for k in COMMANDS if k[: len(words)] == words})
            where = f" after 'wme {' '.join(words)}'" if words else ""
            raise CommandLineError(f"unknown command {a!r}{where}{did_you_mean(a, choices)}; "
                                   f"choose one of {', '.join(choices)}")
        words = cand
    raise _Listing(words)


class _Listing(Exception):
    """No complete command: show the commands under these words."""

    def __init__(self, words: tuple[str, ...]):
        self.words = words


def listing(words: tuple[str, ...] = ()) -> str:
    """The help of ``wme`` (or of a group such as ``wme data``): the commands under it."""
    head = f"usage: wme {' '.join(words) + ' ' if words else '[--debug] [--version] '}COMMAND [--help] ..."
    lines = [head, "", "Weighted model estimation for offline model-based RL." if not words else GROUPS[words[0]], "",
             "commands:"]
    for key, (_, text) in COMMANDS.items():
        if key[: len(words)] == words:
            lines.append(f"  {' '.join(key):<24} {text}")
    lines += ["", "`wme COMMAND --help` shows a command's options with their defaults (`--help-all`: every one, where "
              "the short help groups them); `--debug` anywhere on the line shows the traceback of an error."]
    return "\n".join(lines)


def _command_class(words: tuple[str, ...]):
    module, name = COMMANDS[words][0].split(":")
    return getattr(importlib.import_module(module), name)


def _preset_value(rest: Sequence[str]) -> Optional[str]:
    for i, a in enumerate(rest):
        if a == "--preset" and i + 1 < len(rest):
            return rest[i + 1]
        if a.startswith("--preset="):
            return a.split("=", 1)[1]
    return None


def parse_command(argv: Sequence[str]) -> Any:
    """The command dataclass instance a command line (without ``wme``) describes.

    ``wme train --dataset hopper-medium --alpha 0.2 --mstep_steps 30`` gives a
    :class:`wme.cli.train.Train` whose ``config`` is the ``cpu`` preset with ``mstep_steps = 30``.
    Raises ``CommandLineError`` (or exits through tyro's ``SystemExit(2)`` for a bad option)."""
    words, rest = _split(list(argv))
    cls = _command_class(words)
    prog = "wme " + " ".join(words)
    default = None
    presets = getattr(cls, "PRESETS", None)
    if presets is not None:
        preset = _preset_value(rest) or cls.DEFAULT_PRESET
        if preset not in presets:
            raise CommandLineError(f"{prog}: argument --preset: invalid choice: {preset!r} "
                                   f"(choose from {', '.join(presets)})")
        default = cls.with_preset(preset)
    rest = rewrite_argv(words, rest, bool_flags(cls))
    kwargs = dict(prog=prog, args=rest, registry=REGISTRY)
    if default is not None:
        kwargs["default"] = default
    if HELP_ALL in rest:
        kwargs["args"] = [a if a != HELP_ALL else "--help" for a in rest]
        return tyro.cli(cls, **kwargs)
    if any(a in ("-h", "--help") for a in rest):
        first = getattr(cls, "HELP_FIRST", None)
        if first is not None:
            print(short_help(default if default is not None else cls(), prog, first), end="")
            raise SystemExit(0)
        return tyro.cli(cls, **kwargs)
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(cls, **kwargs)
    except SystemExit as e:
        if e.code in (0, None):
            raise
        text = one_line(err.getvalue())
        if text is None:
            sys.stderr.write(err.getvalue())
            raise
        raise CommandLineError(f"{prog}: {text} (see {prog} --help)") from None


def command_line(argv: Sequence[str]) -> str:
    """The command as the user typed it (recorded in run summaries)."""
    return "wme " + shlex.join(argv)


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    while argv and argv[0] in ("--version", "-h", "--help"):
        flag = argv.pop(0)
        if flag == "--version":
            print(f"wme {__version__}")
            return 0
        print(listing())
        return 0
    setup_logging(debug)
    try:
        try:
            cmd = parse_command(argv)
        except _Listing as e:
            print(listing(e.words))
            return 0
        except SystemExit as e:  # tyro: --help (0) or a bad option, already printed (2)
            return int(e.code or 0)
        return int(cmd.run(command_line(argv)) or 0)
    except CommandLineError as e:
        if debug:
            raise
        print(f"wme: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `wme ... --help | head`: the reader left; say nothing more
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except KeyboardInterrupt:
        print("wme: interrupted (long runs resume where they stopped when re-run)", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - one line for the user; --debug shows the traceback
        if debug:
            raise
        kind = "" if isinstance(e, (ValueError, FileNotFoundError)) else f"{type(e).__name__}: "
        print(f"wme: error: {kind}{e} (run with --debug for the traceback)", file=sys.stderr)
        return 2
