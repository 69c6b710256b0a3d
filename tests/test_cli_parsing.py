"""The command line as tyro reads it from the command dataclasses (wme.cli): the flags users know
give the configs they always gave, ``--help`` lists every config field with its default, the
choices in the type annotations agree with the library's lists, and no command is lost.

(The commands run end to end in tests/test_cli_commands.py and beside their modules' tests.)"""

import dataclasses
import re
import typing

import pytest

from wme import cli
from wme.cli import COMMANDS, parse_command


@pytest.fixture(autouse=True)
def _wide_help(monkeypatch):
    monkeypatch.setenv("COLUMNS", "120")  # one column of options in tyro's help


def _help(capsys, *words) -> str:
    assert cli.main([*words, "--help-all"]) == 0
    return capsys.readouterr().out


def _leaf_fields(cls, default, prefix=""):
    """(option name, default value) of every leaf field of a config dataclass, nested ones prefixed
    (the names tyro shows: ``tyro.conf.arg(name=...)`` honoured); a boolean flag by its negated form."""
    from wme.cli.helptext import _arg_name, _suppressed

    hints = typing.get_type_hints(cls, include_extras=True)
    for f in dataclasses.fields(cls):
        value = getattr(default, f.name)
        if _suppressed(hints[f.name]):
            continue
        name = _arg_name(cls, f).replace("_", "-")
        if dataclasses.is_dataclass(value):
            yield from _leaf_fields(type(value), value, f"{prefix}{name}." if name else prefix)
        elif isinstance(value, bool) and typing.get_origin(hints[f.name]) is not typing.Union:
            head, dot, leaf = (prefix + name).rpartition(".")
            yield head + dot + "no-" + leaf, value, hints[f.name]
        else:
            yield prefix + name, value, hints[f.name]


def _shown(value) -> str:
    if isinstance(value, bool):
        return "True" if value else "False"
    if value is None:
        return "none"
    if isinstance(value, tuple):
        return " ".join(map(str, value))
    return str(value)


@pytest.mark.parametrize("words,attr,preset", [
    (("train",), "config", "smoke"), (("train",), "config", "paper"), (("bench", "d4rl"), "config", "cpu"),
    (("model", "fit"), "model", "mopo"), (("evaluate", "pendulum"), "study", "quick"), (("bench", "ope"), "config", "cpu"),
    (("bench", "pendulum-control"), "config", "smoke"), (("bench", "pendulum-control"), "config", "quick"),
])
def test_help_lists_every_config_field_with_the_presets_default(words, attr, preset, capsys):
    text = _help(capsys, *words, "--preset", preset)
    from wme.cli.main import _command_class

    default = getattr(_command_class(words).with_preset(preset), attr)
    prefix = "model." if attr == "model" else ""
    flat = " ".join(text.replace("│", " ").replace("╭", " ").replace("╰", " ").split())  # the frames' lines joined
    missing = []
    for name, value, _ in _leaf_fields(type(default), default, prefix):
        if name == "evaluation-overrides":  # pairs of (field, value) for Python callers only
            continue
        m = re.search(rf"(?<= )--{re.escape(name)} (.*?)(?= --[a-z]|$)", flat)
        if m is None or (name != "alpha" and f"(default: {_shown(value)})" not in m.group(1)):
            missing.append((name, _shown(value), m and m.group(1)))
    assert not missing, missing


def test_old_flag_spellings_give_the_same_configs():
    from wme.algorithms.optimization import optimization_preset
    from wme.bench.ope import ope_preset
    from wme.bench.pendulum import pendulum_preset
    from wme.models import model_preset

    t = parse_command(["train", "--dataset", "d", "--alpha", "1", "--preset", "paper", "--mstep_steps", "30",
                       "--model.hidden_sizes", "8", "8", "--model.normalize_inputs", "false", "--sac.auto_alpha", "True",
                       "--error.max_epochs", "7", "--ratio.l2", "0.5", "--real_ratio", "none", "--bprime", "0.5",
                       "--penalty_one_minus_gamma", "0", "--no-progress", "--sac.init-alpha", "0.3"])
    p = optimization_preset("paper")
    assert t.config == dataclasses.replace(
        p, alpha=1.0, mstep_steps=30, real_ratio=None, bprime=0.5, penalty_one_minus_gamma=False,
        model=dataclasses.replace(p.model, hidden_sizes=(8, 8), normalize_inputs=False),
        sac=dataclasses.replace(p.sac, auto_alpha=True, init_alpha=0.3), error_model=dataclasses.replace(p.error_model, max_epochs=7),
        ratio=dataclasses.replace(p.ratio, l2=0.5))
    assert (t.dataset, t.preset, t.progress, t.seed, t.out) == ("d", "paper", False, 0, None)
    # hyphens and underscores both work
    assert parse_command(["train", "--dataset", "d", "--alpha", "0", "--mstep-steps", "30"]).config.mstep_steps == 30

    d = parse_command(["bench", "d4rl", "--alphas", "0", "0.2", "1", "--seeds", "2", "--mstep_steps", "50",
                       "--model.patience", "3", "--preset", "smoke"])
    assert d.alphas == (0.0, 0.2, 1.0) and d.seeds == (1, 2) and d.datasets is None  # --seeds 2: the old count
    assert parse_command(["bench", "d4rl", "--seed-list", "4", "5"]).seeds == (4, 5)
    assert d.overrides() == {"mstep_steps": 50,
                             "model": dataclasses.replace(optimization_preset("smoke").model, patience=3)}
    with pytest.raises(ValueError, match="--alphas"):  # not an option of the grid: did you mean --alphas
        parse_command(["bench", "d4rl", "--alpha", "0.5"])

    m = parse_command(["model", "fit", "data.hdf5", "--preset", "mopo", "--model.max_epochs", "3",
                       "--test-fraction", "0.2", "--drop-invalid"])
    assert m.model == dataclasses.replace(model_preset("mopo"), max_epochs=3)
    assert (m.data, m.test_fraction, m.drop_invalid) == ("data.hdf5", 0.2, True)

    e = parse_command(["evaluate", "pendulum", "--preset", "smoke", "--seeds", "0", "1", "--methods", "erm", "full"])
    assert e.study == dataclasses.replace(pendulum_preset("smoke"), seeds=(0, 1), methods=("erm", "full"))

    o = parse_command(["bench", "ope", "--preset", "smoke", "--datasets", "hopper-medium", "--policies", "3",
                       "--methods", "erm", "--alphas", "0.2", "1", "--seeds", "2", "--divergence-factor", "none"])
    assert o.config == ope_preset("smoke", datasets=("hopper-medium",), num_policies=3, seeds=(0, 1),
                                  methods=("erm",), alphas=(0.2, 1.0), divergence_factor=None)
    assert parse_command(["bench", "ope", "--divergence-factor", "0.5"]).config.divergence_factor == 0.5


def test_the_choices_in_the_annotations_are_the_librarys():
    from wme.algorithms.optimization import PRESETS
    from wme.cli import data as cdata
    from wme.cli import train as ctrain
    from wme.data.names import TASKS
    from wme.datasets import FORMATS
    from wme.datasets.behaviour import BEHAVIOUR_PRESETS
    from wme.loggers import KINDS
    from wme.models import model_preset

    assert typing.get_args(cdata.Task) == TASKS
    assert typing.get_args(cdata.Format) == FORMATS
    assert typing.get_args(cdata.Logger) == KINDS
    assert typing.get_args(cdata.BehaviourPreset) == BEHAVIOUR_PRESETS
    assert set(typing.get_args(ctrain.Preset)) == set(PRESETS) == set(ctrain.Train.PRESETS)
    for name in cli.models.ModelFit.PRESETS:
        model_preset(name)  # each exists


def test_every_command_is_reachable_and_groups_list_their_commands(capsys):
    assert cli.main([]) == 0
    top = capsys.readouterr().out
    for words in COMMANDS:
        assert " ".join(words) in top
        assert cli.main([*words, "--help"]) == 0, words
        assert capsys.readouterr().out.startswith(f"usage: wme {' '.join(words)}")
    assert cli.main(["data"]) == 0 and "data build" in capsys.readouterr().out
    assert cli.main(["data", "biuld"]) == 2
    assert capsys.readouterr().err.strip() == ("wme: error: unknown command 'biuld' after 'wme data' (did you mean "
                                               "'build'?); choose one of behaviour, build, info, list")
    assert cli.main(["--version"]) == 0 and capsys.readouterr().out.startswith("wme ")


def test_bool_and_none_values_read_as_always():
    for text, value in (("true", True), ("True", True), ("yes", True), ("1", True), ("false", False),
                        ("OFF", False), ("0", False)):
        c = parse_command(["train", "--dataset", "d", "--alpha", "0", "--sac.auto_alpha", text]).config
        assert c.sac.auto_alpha is value, text
    for text in ("none", "None", "NONE"):
        assert parse_command(["train", "--dataset", "d", "--alpha", "0", "--real_ratio", text]).config.real_ratio is None
