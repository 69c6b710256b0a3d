"""A command line and API a user can guess (docs/cli.md): Minari ids wherever a dataset is named, a
``--task`` that contradicts the dataset refused, one flag name per idea (old spellings kept for one
version with a note), a short ``wme train --help``, defaults that work on a plain install, one error
style, scipy.stats for the report statistics, logging in library code. Every test here fails on the
code before these conventions."""

import dataclasses
import json
import re
import typing
from pathlib import Path

import numpy as np
import pytest

from wme import cli
from wme.cli import COMMANDS, parse_command

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _wide_help(monkeypatch):
    monkeypatch.setenv("COLUMNS", "120")


# ------------------------------------------------------------------------------- Minari ids

REFS = (-50.0, 450.0)  # the test dataset's own reference returns (not D4RL's hopper ones)


def _minari_hopper(root: Path, dataset_id: str = "mujoco/hopper/tiny-v0", rows: int = 300):
    """A small Hopper-v5 dataset (random actions) written as the Minari dataset ``dataset_id`` under
    ``root`` (= $MINARI_DATASETS_PATH), with reference returns :data:`REFS`."""
    import gymnasium as gym
    import minari

    from wme.data.collect import collect_random
    from wme.datasets.minari_export import episode_buffers

    data = collect_random("Hopper-v5", rows, seed=0, max_episode_steps=100)
    env = gym.make("Hopper-v5", max_episode_steps=100)
    try:
        minari.create_dataset_from_buffers(dataset_id, episode_buffers(data), env=env, algorithm_name="random",
                                           author="wme tests", ref_min_score=REFS[0], ref_max_score=REFS[1],
                                           description="wme test dataset")
    finally:
        env.close()
    return data


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_a_minari_id_trains_and_evaluates_with_its_task_and_reference_scores(tmp_path, monkeypatch, capsys):
    import wme

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("WME_DATA_DIR", str(tmp_path / "cache"))
    data = _minari_hopper(tmp_path / "minari")
    out = tmp_path / "run"
    rc = cli.main(["train", "--dataset", "mujoco/hopper/tiny-v0", "--alpha", "0", "--preset", "smoke",
                   "--out", str(out), "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    s = json.loads((out / "summary.json").read_text())
    assert s["task"] == "hopper"  # from the Minari dataset's environment spec (Hopper-v5), no --task
    expected = 100.0 * (s["return_mean"] - REFS[0]) / (REFS[1] - REFS[0])
    assert s["normalized_score"] == pytest.approx(expected, rel=1e-9)  # the dataset's references, not D4RL's
    assert s["normalization"]["random"] == REFS[0] and s["normalization"]["expert"] == REFS[1]
    # the trained policy, evaluated from the same id (the task, hence the termination rule, from the spec)
    res = wme.evaluate_policy("mujoco/hopper/tiny-v0", str(out / "policy"), "erm", horizon=20, eval_episodes=2,
                              model_config=wme.models.mopo_model_config(num_members=2, num_elites=1,
                                                                       hidden_sizes=(16,), max_epochs=2))
    assert np.isfinite(res.estimate)
    assert wme.api._task_from(wme.data.load("mujoco/hopper/tiny-v0"), "mujoco/hopper/tiny-v0") == "hopper"
    assert data.size == wme.data.load("mujoco/hopper/tiny-v0").size


def test_a_missing_minari_id_is_not_downloaded_unless_asked(tmp_path, monkeypatch, capsys):
    import minari

    from wme.data import fetch_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    calls = []
    monkeypatch.setattr(minari, "download_dataset", lambda dataset_id, **kw: calls.append(dataset_id)
                        or _minari_hopper(tmp_path / "minari", dataset_id, rows=60))
    assert cli.main(["data", "info", "mujoco/hopper/other-v0"]) == 2
    err = capsys.readouterr().err
    assert "nothing is downloaded unless --download" in err and not calls
    with pytest.warns(UserWarning):
        path = fetch_minari("mujoco/hopper/other-v0")  # what `wme train --download` calls first
    assert calls == ["mujoco/hopper/other-v0"] and (path / "data" / "metadata.json").is_file()
    assert parse_command(["train", "--dataset", "mujoco/hopper/other-v0", "--alpha", "0", "--download"]).download


# ---------------------------------------------------------------------------- --task checked


def test_a_task_that_contradicts_the_dataset_is_refused_naming_both(tmp_path, capsys):
    import wme
    from wme.data import Dataset

    rng = np.random.default_rng(0)
    n = 40
    d = Dataset(observations=rng.normal(size=(n, 17)).astype(np.float32), actions=rng.uniform(-1, 1, (n, 6)).astype(np.float32),
                rewards=rng.normal(size=n).astype(np.float32), next_observations=rng.normal(size=(n, 17)).astype(np.float32),
                terminals=np.zeros(n, bool), timeouts=np.r_[np.zeros(n - 1, bool), True],
                metadata={"task": "halfcheetah"})
    path = tmp_path / "cheetah.hdf5"
    d.save(path)
    rc = cli.main(["train", "--dataset", str(path), "--task", "walker2d", "--alpha", "0", "--preset", "smoke",
                   "--out", str(tmp_path / "t")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "'walker2d'" in err[0] and "halfcheetah" in err[0], err
    assert not (tmp_path / "t").exists()
    with pytest.raises(ValueError, match="walker2d.*halfcheetah"):
        wme.evaluate_policy(str(path), lambda o, k: np.zeros(o.shape[:-1] + (6,), np.float32), "erm", task="walker2d")
    # the same task, or none, is accepted
    from wme.algorithms.optimization.tasks import resolve_task

    assert resolve_task("halfcheetah", {"task": "halfcheetah"}, "x") == resolve_task(None, {"env_id": "HalfCheetah-v5"}, "x")


# ------------------------------------------------------------------------ one name per idea


def test_one_flag_name_per_idea_on_every_command():
    width = {("train",): ("config", lambda c: c.model.hidden_sizes),
             ("bench", "pendulum-control"): ("config", lambda c: c.library_config().optimization.model.hidden_sizes),
             ("bench", "d4rl"): ("config", lambda c: c.model.hidden_sizes),
             ("bench", "ope"): ("config", lambda c: c.hidden),
             ("evaluate", "pendulum"): ("study", lambda c: c.model_hidden_sizes)}
    req = {("train",): ["--dataset", "d", "--alpha", "0"]}
    for words, (attr, get) in width.items():
        c = parse_command([*words, *req.get(words, []), "--model.hidden-sizes", "7", "9"])
        assert get(getattr(c, attr)) == (7, 9), words
    for words in (("train",), ("bench", "ope")):
        c = parse_command([*words, *req.get(words, []), "--ratio.hidden-sizes", "5", "--model.num-members", "3"])
        cfg = c.config
        assert (cfg.ratio.hidden_sizes if words == ("train",) else cfg.ratio_hidden) == (5,)
        assert (cfg.model.num_members if words == ("train",) else cfg.members) == 3
    # --seeds: a list everywhere, with a range form
    for words, get in ((("evaluate", "pendulum"), lambda c: c.study.seeds), (("bench", "ope"), lambda c: c.config.seeds),
                       (("bench", "d4rl"), lambda c: c.seeds), (("bench", "pendulum-control"), lambda c: c.config.seeds)):
        assert get(parse_command([*words, "--seeds", "3", "4", "7-9"])) == (3, 4, 7, 8, 9), words
    # the weight power and SAC's temperature cannot be confused
    t = parse_command(["train", "--dataset", "d", "--alpha", "0.3", "--sac.temperature", "0.05",
                       "--sac.no-learn-temperature", "--sac.temperature-lr", "1e-4"])
    assert (t.config.alpha, t.config.sac.init_alpha, t.config.sac.auto_alpha, t.config.sac.alpha_lr) == (0.3, 0.05, False, 1e-4)


def test_old_spellings_still_work_with_a_one_line_note(capsys):
    cases = [
        (["bench", "ope", "--hidden", "8", "--members", "2", "--ratio-hidden", "4"], lambda c: (c.config.hidden, c.config.members, c.config.ratio_hidden) == ((8,), 2, (4,))),
        (["bench", "ope", "--seeds", "3"], lambda c: c.config.seeds == (0, 1, 2)),  # the old count: 0..N-1
        (["bench", "d4rl", "--seeds", "3"], lambda c: c.seeds == (1, 2, 3)),  # the old count: 1..N
        (["bench", "d4rl", "--seed-list", "4", "5"], lambda c: c.seeds == (4, 5)),
        (["evaluate", "pendulum", "--model-hidden-sizes", "4", "--stationarity", "false"],
         lambda c: c.study.model_hidden_sizes == (4,) and c.study.stationarity is False),
        (["train", "--dataset", "d", "--alpha", "0", "--sac.init-alpha", "0.1", "--model.learn_reward", "false"],
         lambda c: c.config.sac.init_alpha == 0.1 and c.config.model.learn_reward is False),
        (["bench", "pendulum-control", "--optimization.mstep-steps", "77", "--optimization.sac.init-alpha", "0.3"],
         lambda c: c.config.library_config().optimization.mstep_steps == 77
         and c.config.library_config().optimization.sac.init_alpha == 0.3),
    ]
    for argv, ok in cases:
        c = parse_command(argv)
        assert ok(c), argv
        notes = capsys.readouterr().err.strip().splitlines()
        assert notes and all(n.startswith("wme: note: ") and "deprecated" in n for n in notes), (argv, notes)


def _command_fields(cls, prefix=""):
    """(dotted name, type, default) of every leaf field of a command dataclass."""
    hints = typing.get_type_hints(cls, include_extras=True)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        base = tp
        while typing.get_origin(base) is typing.Annotated:
            base = typing.get_args(base)[0]
        if dataclasses.is_dataclass(base):
            yield from _command_fields(base, prefix + f.name + ".")
        else:
            yield prefix + f.name, base


FREE_TEXT = {"dataset", "datasets", "path", "name", "policy", "policies", "data", "out", "task", "ray_address", "fqe.device", "wme",
             "config.fqe.device", "evaluation_overrides", "study.evaluation_overrides"}
"""String options whose values are not a fixed set (names, paths, addresses); ``task`` of wme train is
checked against the known tasks with a "did you mean"."""


def test_every_enumerated_option_is_a_literal_and_booleans_are_flags(capsys):
    from wme.cli.main import _command_class

    for words in COMMANDS:
        cls = _command_class(words)
        for name, tp in _command_fields(cls):
            args = [a for a in typing.get_args(tp) if a is not type(None)] or [tp]
            inner = [typing.get_args(a)[0] if typing.get_origin(a) is tuple else a for a in args]
            if str in inner:
                assert name.split(".")[-1] in FREE_TEXT or name in FREE_TEXT, (words, name)
        assert cli.main([*words, "--help-all"]) == 0
        text = capsys.readouterr().out
        assert "--no-no-" not in text and "--no-progress, --no-no-progress" not in text, words
        for line in text.splitlines():  # a plain boolean takes no value; only an optional one shows the values
            m = re.search(r"(--[\w.-]+) \{true,false\}", line)
            assert m is None or "None" in line, (words, line)


def test_run_directory_configs_keep_their_field_names():
    """The new flag names are tyro names over the same fields: config.json of an existing run compares equal."""
    from wme.algorithms.optimization import optimization_preset

    d = optimization_preset("smoke").to_dict()
    assert {"init_alpha", "auto_alpha", "alpha_lr"} <= set(d["sac"]) and {"hidden_sizes", "num_members"} <= set(d["model"])
    from wme.bench.ope import ope_preset

    assert {"hidden", "members", "elites", "ratio_hidden", "seeds"} <= set(dataclasses.asdict(ope_preset("smoke")))


# --------------------------------------------------------------------------------- the help


def test_train_help_shows_the_user_options_first_and_the_rest_grouped(capsys):
    assert cli.main(["train", "--help"]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    assert len(lines) < 90, len(lines)
    first = [m.group(1) for m in re.finditer(r"^  (--[\w.-]+)", text, re.M)][:7]
    assert first == ["--dataset", "--alpha", "--preset", "--seed", "--out", "--logger", "--mstep-steps"]
    for group in ("--model.*", "--ratio.*", "--error.*", "--sac.*", "M-step", "evaluation"):
        assert group in text, group
    assert "--sac.temperature" in text and "--help-all" in text
    assert cli.main(["train", "--help-all"]) == 0
    assert len(capsys.readouterr().out.splitlines()) > 300  # every option with its help


NOT_IN_HELP = re.compile(r"(\b20\d\d-\d\d-\d\d\b|\bissue \d+|\b\d+(\.\d+)?\s?(s|ms|seconds?|minutes?|hours?)\b(?! ?=)"
                         r"|\b\d+(\.\d+)?x (faster|slower)\b|\bmeasured\b|\bthis CPU\b|\b\d-core\b)", re.I)


def test_no_dates_measurements_or_issue_numbers_in_any_help(capsys):
    found = []
    for words in COMMANDS:
        for flag in ("--help", "--help-all"):
            assert cli.main([*words, flag]) == 0
            for line in capsys.readouterr().out.splitlines():
                if NOT_IN_HELP.search(line):
                    found.append((" ".join(words), line.strip()))
    assert not found, found


# ------------------------------------------------------------------- defaults on a plain install


def test_fqe_left_out_of_the_default_methods_without_its_extra(monkeypatch, caplog):
    import logging

    from wme.baselines import fqe
    from wme.cli.conventions import UsageError

    monkeypatch.setattr(fqe, "fqe_available", lambda: False)
    # the jax backend (the default) needs no extra: fqe stays
    assert "fqe" in parse_command(["bench", "ope", "--preset", "smoke"]).resolved_config("wme bench ope").methods
    c = parse_command(["bench", "ope", "--preset", "smoke", "--fqe.backend", "d3rlpy"])
    assert "fqe" in c.config.methods
    with caplog.at_level(logging.INFO, logger="wme"):
        cfg = c.resolved_config("wme bench ope --preset smoke")
    assert "fqe" not in cfg.methods and cfg.methods == tuple(m for m in c.config.methods if m != "fqe")
    said = [r.getMessage() for r in caplog.records if "fqe" in r.getMessage()]
    assert len(said) == 1 and "pip install 'wme[fqe]'" in said[0]
    explicit = parse_command(["bench", "ope", "--preset", "smoke", "--methods", "erm", "fqe", "--fqe.backend", "d3rlpy"])
    with pytest.raises(UsageError, match=r"pip install 'wme\[fqe\]'"):
        explicit.resolved_config("wme bench ope --preset smoke --methods erm fqe")
    monkeypatch.setattr(fqe, "fqe_available", lambda: True)
    assert "fqe" in c.resolved_config("wme bench ope --preset smoke").methods


def test_one_default_per_idea_between_the_cli_and_python():
    import inspect

    import wme
    from wme import ratio
    from wme.algorithms.evaluation import EvaluationConfig
    from wme.algorithms.optimization import OptimizationConfig
    from wme.policy_checks import DEFAULT_ALPHA

    assert inspect.signature(wme.train).parameters["alpha"].default == DEFAULT_ALPHA
    assert inspect.signature(wme.evaluate_policy).parameters["alpha"].default == DEFAULT_ALPHA
    assert inspect.signature(ratio.fit).parameters["method"].default == OptimizationConfig.ratio_method \
        == EvaluationConfig.ratio_method == "mlp"


# ------------------------------------------------------------------------------- errors


def test_one_error_style_and_did_you_mean(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("WME_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    for argv, fragments in ((["foo"], ["unknown command 'foo'"]), (["trian"], ["(did you mean 'train'?)"]),
                            (["bench", "opee"], ["(did you mean 'ope'?)"]),
                            (["train", "--dataset", "d", "--alpha", "0", "--mstep-stepz", "3"], ["--mstep-stepz", "did you mean --mstep-steps"]),
                            (["train", "--dataset", "d"], ["missing required option(s): --alpha"]),
                            (["bench", "ope", "--policy-set", "nope"], ["nope", "shipped"])):
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("wme: error: ") and "wme: error: wme:" not in err[0], err
        assert "╭" not in err[0] and "│" not in err[0]
        for f in fragments:
            assert f in err[0], (f, err)
    # a dataset name close to a known one
    assert cli.main(["data", "info", "hoper-medium"]) == 2
    assert "Did you mean 'hopper-medium'?" in capsys.readouterr().err
    # a missing file: the path looked at, no ".hdf5.hdf5"
    assert cli.main(["data", "info", str(tmp_path / "nonexistent.hdf5")]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "nonexistent.hdf5") in err and ".hdf5.hdf5" not in err


def test_debug_anywhere_shows_the_traceback(tmp_path, monkeypatch):
    monkeypatch.setenv("WME_DATA_DIR", str(tmp_path))
    with pytest.raises(FileNotFoundError):
        cli.main(["model", "fit", str(tmp_path / "none.hdf5"), "--debug"])
    with pytest.raises(FileNotFoundError):
        cli.main(["--debug", "model", "fit", str(tmp_path / "none.hdf5")])


def test_data_info_reports_a_dropped_last_row(tmp_path, capsys):
    import h5py

    n = 1000
    with h5py.File(tmp_path / "no_next.hdf5", "w") as f:
        f["observations"] = np.random.default_rng(0).normal(size=(n, 3)).astype(np.float32)
        f["actions"] = np.zeros((n, 1), np.float32)
        f["rewards"] = np.ones(n, np.float32)
        f["terminals"] = np.zeros(n, bool)
        f["timeouts"] = np.zeros(n, bool)
    assert cli.main(["data", "info", str(tmp_path / "no_next.hdf5")]) == 0
    out = capsys.readouterr().out
    assert "transitions : 999" in out
    assert re.search(r"dropped\s+: 1 of 1000 rows: the file has no next_observations", out), out


# ---------------------------------------------------------------------------- statistics


def _legacy_sign_flip_p(d):
    x = np.asarray(d, np.float64)
    signs = 1 - 2 * ((np.arange(2 ** x.size)[:, None] >> np.arange(x.size)[None]) & 1)
    return float(np.mean(np.abs(signs @ x) / x.size >= abs(x.mean()) * (1 - 1e-12)))


def _legacy_bootstrap_ci(d, level=0.95, reps=10_000, seed=0):
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, size=(reps, d.size))].mean(axis=1)
    return [float(q) for q in np.quantile(means, [0.5 - level / 2, 0.5 + level / 2])]


def _legacy_spearman(a, b):
    def ranks(x):
        order = np.argsort(x, kind="mergesort")
        r = np.empty(len(x))
        r[order] = np.arange(len(x), dtype=np.float64)
        for v in np.unique(x):
            m = x == v
            r[m] = r[m].mean()
        return r
    ra, rb = ranks(np.asarray(a, float)), ranks(np.asarray(b, float))
    return float(np.mean((ra - ra.mean()) * (rb - rb.mean())) / (ra.std() * rb.std()))


def test_report_statistics_are_scipys_and_agree_with_the_hand_written_ones():
    import inspect

    from scipy import stats

    from wme.bench import stats as S
    from wme.bench.ope import metrics as M

    import tomllib

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert any(re.match(r"scipy\s*>=", d) for d in deps)  # declared, not only installed through JAX
    for name in ("paired_difference", "paired_bootstrap", "sign_flip_p"):
        assert "stats." in inspect.getsource(getattr(S, name)), name  # computed by scipy.stats
    assert "stats.spearmanr" in inspect.getsource(M.spearman) and not hasattr(M, "_ranks")
    rng = np.random.default_rng(7)
    for n in (3, 5, 8, 12):
        a, b = rng.normal(size=n), rng.normal(size=n) + 0.4
        d = a - b
        assert S.sign_flip_p(d) == pytest.approx(_legacy_sign_flip_p(d), abs=1e-12)
        half = stats.t.ppf(0.975, n - 1) * d.std(ddof=1) / np.sqrt(n)
        assert S.paired_difference(a, b)["ci"] == pytest.approx([d.mean() - half, d.mean() + half], rel=1e-12)
        assert S.paired_bootstrap(a, b)["ci"] == pytest.approx(_legacy_bootstrap_ci(d), abs=0.02 * d.std())
        assert M.spearman(a, b) == pytest.approx(_legacy_spearman(a, b), abs=1e-12)
    ties_a, ties_b = np.array([1, 1, 2, 2, 3.0]), np.array([3, 1, 2, 2, 5.0])
    assert M.spearman(ties_a, ties_b) == pytest.approx(_legacy_spearman(ties_a, ties_b), abs=1e-12)
    assert M.spearman([1, 1, 1], [1, 2, 3]) is None
    assert S.sign_flip_p([2.5]) == _legacy_sign_flip_p([2.5]) == 1.0 and S.sign_flip_p([0.0, 0.0]) == 1.0
    # above the exact limit: random sign vectors, near the exact value
    d = rng.normal(size=22) + 0.2
    assert S.sign_flip_p(d, max_exact=10, reps=200_000) == pytest.approx(_legacy_sign_flip_p(d), abs=0.01)


def test_interquartile_mean_with_a_stratified_bootstrap():
    from wme.bench.stats import interquartile_mean, iqm_stratified_bootstrap

    x = np.arange(1.0, 9.0)  # middle 50 %: 3 4 5 6
    assert interquartile_mean(x) == pytest.approx(4.5)
    by = {"a": [10.0, 12.0, 11.0, 100.0], "b": [0.0, 1.0, 2.0, 3.0], "c": [None, 5.0, 6.0, 7.0]}
    r = iqm_stratified_bootstrap(by, reps=4000, seed=1)
    pooled = np.sort([v for vs in by.values() for v in vs if v is not None])
    assert r["iqm"] == pytest.approx(interquartile_mean(pooled)) and (r["n_runs"], r["n_datasets"]) == (11, 3)
    lo, hi = r["ci"]
    assert lo < r["iqm"] < hi
    # stratified: every resample keeps each dataset's number of runs, so a dataset never vanishes
    rng = np.random.default_rng(1)
    groups = [np.array([v for v in vs if v is not None]) for vs in by.values()]
    draws = np.concatenate([g[rng.integers(0, g.size, size=(4000, g.size))] for g in groups], axis=1)
    from scipy import stats

    assert [lo, hi] == pytest.approx(np.quantile(stats.trim_mean(draws, 0.25, axis=1), [0.025, 0.975]).tolist())


def test_the_d4rl_report_shows_the_iqm_beside_the_per_dataset_means():
    from wme.bench.d4rl_report import build_report, report_markdown

    results = {}
    for i, ds in enumerate(("hopper-medium", "walker2d-medium")):
        for a in (0.0, 0.2):
            for s in (1, 2, 3):
                results[(ds, a, s)] = {"normalized_score": 10.0 * i + s + a, "return_mean": 1.0, "b_hat": 0.1,
                                       "last_curve_normalized": 1.0, "curves": [{"real_normalized": [1.0]}]}
    rep = build_report(results, ("hopper-medium", "walker2d-medium"), (0.0, 0.2), (1, 2, 3), "smoke",
                       data_scores={"hopper-medium": None, "walker2d-medium": None})
    g = rep["aggregate"]["alpha=0.2"]
    assert g["n_runs"] == 6 and g["n_datasets"] == 2 and g["ci"] is not None
    assert re.search(r"ours alpha=0\.2: IQM [\d.]+ \[[\d.]+, [\d.]+\] \(6 runs, 2 datasets\)", report_markdown(rep))


# ------------------------------------------------------------------------------- logging


LIBRARY_PRINTS = {"src/wme/bench/d4rl.py"}
"""Library modules that still print: the D4RL grid's per-cell result line is that command's output on stdout."""


def test_library_code_logs_instead_of_printing():
    found = []
    for path in sorted((ROOT / "src" / "wme").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith("src/wme/cli/") or rel in LIBRARY_PRINTS:
            continue
        for i, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#")[0]
            if re.search(r"(?<![\w.])print\(|tqdm\.write\(", code):
                found.append(f"{rel}:{i}: {line.strip()}")
    assert not found, found


def test_the_cli_shows_library_log_records_as_one_line_each(capsys):
    import logging

    from wme.cli.conventions import setup_logging

    setup_logging()
    logging.getLogger("wme.datasets.build").info("rolling out hopper-medium")
    logging.getLogger("wme.cli").warning("fqe left out")
    err = capsys.readouterr().err.splitlines()
    assert err == ["wme: rolling out hopper-medium", "wme: note: fqe left out"]


def test_the_ope_report_shows_the_iqm_over_the_datasets():
    from wme.bench.ope.benchmark import aggregate_iqm
    from wme.bench.stats import iqm_stratified_bootstrap

    rng = np.random.default_rng(3)
    per = {ds: [{"abs_error_normalized": float(v), "spearman": float(w)} for v, w in zip(rng.uniform(0, 1, 3), rng.uniform(-1, 1, 3))]
           for ds in ("hopper-medium", "walker2d-medium")}
    summary = {"datasets": {ds: {"methods": {"erm": {"per_seed": ps}}} for ds, ps in per.items()}}
    agg = aggregate_iqm(summary)
    want = iqm_stratified_bootstrap({ds: [p["abs_error_normalized"] for p in ps] for ds, ps in per.items()})
    assert agg["erm"]["abs_error_normalized"] == want and agg["erm"]["spearman"]["n_runs"] == 6
