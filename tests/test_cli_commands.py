"""Every ``wme`` command, run as the installed console script in a subprocess on smoke-size input
(exit status, printed lines and output files checked), and at least one bad input per command
(exit status 2, one line on stderr naming the problem, no traceback).

Commands whose subprocess run lives in another module, beside that module's other checks of the
same results (so the work is done once):

  data build          tests/test_build.py::test_cli_data_build_out_and_errors
  data behaviour      tests/test_behaviour_resume.py::test_sigkill_at_the_write_points_of_a_behaviour_run_then_resume
  evaluate pendulum   tests/test_bench_pendulum.py::test_cli_on_the_finished_study
  train, bench d4rl   tests/test_optimization.py::test_cli_train_and_bench_resume_finished_cells
  (bench d4rl on Ray: tests/test_optimization.py::test_ray_backend_against_a_local_ray_instance)

Here: data info, data list, model fit (and its --out replaced whole, also when killed), demo, bench ope
(its Ray dispatch against a stand-in for Ray: the suite's one real Ray instance is the bench d4rl one), and
the bad inputs of every command. The bad inputs call
:func:`wme.cli.main` in this process: it returns the status the console script exits with
(``sys.exit(main())``) and prints the same stderr, and none of them gets as far as any JAX work, so
a subprocess each would only add the script's ~2 s start-up. That the script itself exits 2 with
one line, and shows the traceback under ``--debug``, is checked in subprocesses by
tests/test_corrupt_files.py::test_cli_reports_a_corrupt_file_without_traceback and
tests/test_build.py::test_cli_data_build_out_and_errors.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wme import cli
from wme.data import cache, load

EXE = str(Path(sys.executable).with_name("wme"))


def _wme(*args, root, timeout=600):
    """Run the installed ``wme`` with WME_DATA_DIR = ``root``; (exit status, stdout, stderr)."""
    env = {**os.environ, "WME_DATA_DIR": str(root)}
    res = subprocess.run([EXE, *map(str, args)], capture_output=True, text=True, env=env, timeout=timeout)
    return res.returncode, res.stdout, res.stderr


@pytest.fixture(scope="module")
def hopper_medium(smoke_cache):
    """(cache root, path, Dataset) of the smoke hopper-medium build (400 rows) in the shared cache
    (built there by the smoke_cache fixture)."""
    root = smoke_cache[0]
    mp = pytest.MonkeyPatch()
    mp.setenv("WME_DATA_DIR", str(root))
    path = cache.dataset_path("hopper-medium")
    yield root, path, load(path)
    mp.undo()


# ------------------------------------------------------------------------------ good inputs


def test_data_info_and_list(hopper_medium):
    root, path, data = hopper_medium
    rc, out, err = _wme("data", "info", "hopper-medium", root=root)
    assert rc == 0, err
    lines = out.splitlines()
    assert lines[0] == "hopper-medium"
    assert f"transitions : {data.size}" in lines and f"episodes    : {data.num_episodes}" in lines
    assert "obs_dim     : 11" in lines and "act_dim     : 3" in lines
    assert "meta.task: hopper" in lines and f"meta.source: {path}" in lines
    rc, out, err = _wme("data", "list", root=root)
    assert rc == 0, err
    lines = out.splitlines()
    assert lines[0] == f"dataset cache: {root}"
    row = [x for x in lines if x.startswith("hopper-medium ")]
    assert len(row) == 1, out
    card = json.loads((root / "hopper-medium.card.json").read_text())
    assert card["size"] == data.size == 400 and card["episodes"] == data.num_episodes
    assert f"{data.size:>8} rows {data.num_episodes:>5} episodes" in row[0]
    assert f"return {card['return_mean']:9.1f}" in row[0]


def test_model_fit(hopper_medium, tmp_path):
    from wme import models

    root, _, data = hopper_medium
    out = tmp_path / "model"
    rc, stdout, err = _wme("model", "fit", "hopper-medium", "--preset", "mopo", "--model.num_members", 2,
                           "--model.num_elites", 1, "--model.hidden_sizes", 8, "--model.max_epochs", 2,
                           "--out", out, root=root)
    assert rc == 0, err
    assert stdout.rstrip().endswith(f"saved model to {out}")
    fit = json.loads((out / "fit.json").read_text())
    assert json.loads(stdout.split("saved model to")[0]) == fit
    train, holdout = data.split_by_episodes(holdout_fraction=0.1, seed=0)  # the command's defaults
    assert fit["data"] == "hopper-medium"
    assert (fit["train_rows"], fit["test_rows"], fit["test_episodes"]) == (train.size, holdout.size,
                                                                           holdout.num_episodes)
    assert fit["train_rows"] + fit["test_rows"] == 400
    assert len(fit["test_nll_per_member"]) == 2 and all(math.isfinite(v) for v in fit["test_nll_per_member"])
    assert fit["fit"]["epochs"] == 2 and len(fit["fit"]["elites"]) == 1
    assert fit["fit"]["num_train"] + fit["fit"]["num_holdout"] == train.size
    model = models.load_model(str(out))  # the saved model is the 2-member ensemble it describes
    assert model.config.num_members == 2 and model.config.hidden_sizes == (8,)
    np.testing.assert_allclose(np.asarray(models.evaluate_nll(model, holdout)), fit["test_nll_per_member"],
                               rtol=1e-5)


def test_model_fit_out_is_replaced_whole_also_when_killed(hopper_medium, tmp_path, capsys, monkeypatch):
    """``wme model fit --out`` over an earlier model: killed after writing, before the swap (``WME_FAULT``), the
    earlier model is there whole; the re-run replaces it whole; a directory of other files is refused."""
    from wme.rundir import sha256_file

    root = hopper_medium[0]
    out = tmp_path / "model"
    args = ["model", "fit", "hopper-medium", "--preset", "mopo", "--model.num_members", 2, "--model.num_elites", 1,
            "--model.hidden_sizes", 8, "--out", out]
    rc, _, err = _wme(*args, "--model.max_epochs", 1, root=root)
    assert rc == 0, err
    first = {f: sha256_file(out / f) for f in ("config.json", "state.msgpack", "fit.json")}
    env = {**os.environ, "WME_DATA_DIR": str(root), "WME_FAULT": "publish:1"}
    res = subprocess.run([EXE, *map(str, args), "--model.max_epochs", "2"], env=env, capture_output=True, text=True)
    assert res.returncode == -9, res.stderr[-2000:]
    assert {f: sha256_file(out / f) for f in first} == first  # the old model, whole
    rc, _, err = _wme(*args, "--model.max_epochs", 2, root=root)
    assert rc == 0, err
    assert json.loads((out / "fit.json").read_text())["fit"]["epochs"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]  # no temporaries left
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    monkeypatch.setenv("WME_DATA_DIR", str(root))
    rc = cli.main([str(a) for a in args[:-1]] + [str(tmp_path / "mine")])  # refused before any work
    err = capsys.readouterr().err
    assert rc == 2 and "holds other files than a saved model (notes.txt)" in err, err
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_demo(tmp_path):
    rc, out, err = _wme("demo", "--max-epochs", 2, root=tmp_path)
    assert rc == 0, err
    lines = out.splitlines()
    assert "pendulum offline data: 2000 transitions, 10 episodes (random torque)" in lines
    assert "model: 1 hidden layer x 8 tanh, 2 epochs (early stop: False)" in lines
    nll = [x for x in lines if x.startswith("held-out NLL")]
    assert len(nll) == 1
    before, after = (float(v) for v in nll[0].split("untrained ")[1].split(" nats")[0].split(" -> fitted "))
    assert math.isfinite(after) and after < before
    assert lines[-1].startswith("done in ")


class _FakeRay:
    """Stands in for the ray module (the suite's one real Ray instance is in
    tests/test_optimization.py::test_ray_backend_against_a_local_ray_instance): ``@ray.remote`` tasks run at
    once in this process; init addresses and task arguments are recorded."""

    def __init__(self):
        self.inits, self.calls = [], []

    def is_initialized(self):
        return bool(self.inits)

    def init(self, address=None, **kw):
        self.inits.append(address)

    def remote(self, fn):
        fake = self

        class Task:
            def remote(self, *args):
                fake.calls.append(args)
                return fn(*args)

        return Task()

    def get(self, ref):
        return ref


def test_bench_ope_ray_backend_sends_one_task_per_cell(smoke_cache, tmp_path, monkeypatch):
    """``backend="ray"``: one remote task per (dataset, seed) cell, on the Ray at the given address, each a
    :meth:`seed_run` of that cell in the worker; the records come back keyed by cell."""
    from wme.bench.ope import cells as C

    monkeypatch.setenv("WME_DATA_DIR", str(smoke_cache[0]))
    fake = _FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    ran = []
    monkeypatch.setattr(C._Runner, "seed_run", lambda self, name, task, data, pols, seed:
                        ran.append((name, task, data.size, len(pols), seed)) or {"cell": (name, seed)})
    from wme.bench import ope

    cfg = ope.ope_preset("smoke", methods=("erm",))
    jobs = [("hopper-medium", "hopper", cache.dataset_path("hopper-medium"), {}, [{"name": "p"}] * 3, None)]
    got = C._run_ray(cfg, tmp_path, jobs, "ray://head:10001")
    assert fake.inits == ["ray://head:10001"]
    assert got == {("hopper-medium", s): {"cell": ("hopper-medium", s)} for s in cfg.seeds}
    assert ran == [("hopper-medium", "hopper", 400, 3, s) for s in cfg.seeds]


def test_bench_ope(ope_smoke_run):
    """``wme bench ope --preset smoke --methods erm`` end to end (local backend; the session's run of it, see
    conftest): the summary, the printed table and the files."""
    from wme.bench import ope

    out, stdout = ope_smoke_run["out"], ope_smoke_run["stdout"]
    cfg = ope.ope_preset("smoke", methods=("erm",))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["methods"] == ["erm"] and summary["config"]["num_policies"] == cfg.num_policies
    assert summary["command"].startswith("wme bench ope --preset smoke --methods erm")
    assert list(summary["datasets"]) == ["hopper-medium"]
    d = summary["datasets"]["hopper-medium"]
    assert d["card"]["size"] == 400 and len(d["policies"]) == len(d["true_returns"]) == cfg.num_policies
    assert list(d["methods"]) == ["erm"]
    est = np.asarray(d["methods"]["erm"]["estimates"])
    assert est.shape == (len(cfg.seeds), cfg.num_policies) and np.all(np.isfinite(est))
    m = ope.ope_metrics(est[0], d["true_returns"])
    assert d["methods"]["erm"]["abs_error"]["mean"] == pytest.approx(m["abs_error"])
    printed = [x for x in stdout.splitlines() if x.startswith("hopper-medium ")]
    assert len(printed) == 1 and f"|err| {m['abs_error']:8.1f}" in printed[0]
    assert f"wrote {out / 'summary.json'}, report.md and scatter.png" in stdout
    assert "hopper-medium" in (out / "report.md").read_text()
    assert (out / "scatter.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

# ------------------------------------------------------------------------------ bad inputs


PARSE_ERRORS = {
    "data behaviour task": (["data", "behaviour", "hoppr"], "invalid choice 'hoppr' for argument 'task'",
                            "Expected one of ('halfcheetah', 'hopper', 'walker2d')"),
    "train missing alpha": (["train", "--dataset", "hopper-medium"], "wme train: missing required option(s): --alpha"),
    "train bad int": (["train", "--dataset", "x", "--alpha", 0, "--mstep_steps", "abc"],
                      "Error parsing --mstep-steps: invalid literal for int()"),
    "train bad bool": (["train", "--dataset", "x", "--alpha", 0, "--penalty-one-minus-gamma", "maybe"],
                       "expected a boolean (true/false, yes/no, 1/0), got 'maybe'"),
    "train unknown option": (["train", "--dataset", "x", "--alpha", 0, "--mstep-stepz", 3], "--mstep-stepz"),
    "bench ope method": (["bench", "ope", "--methods", "magic"], "magic"),
}
"""Command lines tyro refuses while parsing: exit 2, one line ``wme: error: ...`` naming the option, no traceback."""


@pytest.mark.parametrize("case", sorted(PARSE_ERRORS))
def test_parse_errors_exit_2_with_the_option_named(case, empty_cache, capsys):
    argv, *fragments = PARSE_ERRORS[case]
    rc = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2, (argv, err)
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("wme: error: wme "), err  # one line, not tyro's frame
    text = lines[0]
    for f in fragments:
        assert f in text, (f, text)
    assert not (empty_cache / "cache").exists()


def _refused(argv, capsys, *fragments):
    """``wme ARGV`` exits 2 with one error line naming the problem (argparse's usage lines may come
    first) and no traceback; returns that line."""
    try:
        rc = cli.main([str(a) for a in argv])
    except SystemExit as e:  # argparse: usage, then its error line
        rc = e.code
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2, (argv, err)
    assert "Traceback" not in err and lines, err
    msg = lines[-1]
    assert msg.startswith("wme") and "error: " in msg, err
    assert all(x.startswith(("usage: ", " ")) for x in lines[:-1]), err  # nothing else on stderr
    for f in fragments:
        assert f in msg, (f, msg)
    return msg


@pytest.fixture
def empty_cache(tmp_path, monkeypatch):
    """An empty WME_DATA_DIR (nothing a wrongly accepted input writes lands in ~/.cache/wme)."""
    monkeypatch.setenv("WME_DATA_DIR", str(tmp_path / "cache"))
    return tmp_path


def test_data_info_refuses_a_missing_file(empty_cache, capsys):
    # a missing dataset is one line naming it (a dataset that loads with problems lists them, one per line)
    missing = empty_cache / "nowhere.hdf5"
    assert cli.main(["data", "info", str(missing)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"{missing}: not found (no dataset file {missing}")


BAD = {
    "data build": (["data", "build", "hopper-medium", "--size", -5, "--no-train"], "size must be positive, got -5"),
    "data behaviour": (["data", "behaviour", "hopper", "--preset", "smoke", "--steps", -5],
                       "--steps must be a positive number of environment steps, got -5"),
    "model fit": (["model", "fit", "{tmp}/nowhere.hdf5"], "no dataset file {tmp}/nowhere.hdf5"),
    "model fit corrupt": (["model", "fit", "{tmp}/cut.hdf5"], "could not read {tmp}/cut.hdf5 as HDF5",
                          "is the file complete?"),
    "evaluate pendulum": (["evaluate", "pendulum", "--preset", "huge", "--out", "{tmp}/p"],
                          "argument --preset: invalid choice: 'huge'"),
    "train alpha": (["train", "--dataset", "hopper-medium", "--alpha", -1, "--preset", "smoke", "--out", "{tmp}/t"],
                    "alpha must be finite and >= 0", "got -1.0"),
    "train gamma": (["train", "--dataset", "hopper-medium", "--alpha", 0, "--gamma", 1.5, "--preset", "smoke",
                     "--out", "{tmp}/t"], "gamma must be in (0, 1), got 1.5"),
    "train dataset": (["train", "--dataset", "hopper-great", "--alpha", 0, "--preset", "smoke", "--out", "{tmp}/t"],
                      "no dataset found for 'hopper-great'"),
    "bench ope dataset": (["bench", "ope", "--preset", "smoke", "--datasets", "hopper-great", "--out", "{tmp}/o"],
                          "unknown dataset name 'hopper-great'"),
    "bench ope seeds": (["bench", "ope", "--preset", "smoke", "--seeds", 0, "--out", "{tmp}/o"],
                        "--seeds must be >= 1", "got 0"),
    "bench d4rl": (["bench", "d4rl", "--datasets", "hopper-medium", "--preset", "smoke", "--seeds", 0,
                    "--out", "{tmp}/d"], "--seeds must be >= 1", "got 0"),
    "bench d4rl preset": (["bench", "d4rl", "--preset", "huge"], "argument --preset: invalid choice: 'huge'"),
    "bench d4rl dataset": (["bench", "d4rl", "--datasets", "hopper-great", "--preset", "smoke", "--out", "{tmp}/d"],
                           "no dataset found for 'hopper-great'"),
    "bench d4rl alpha": (["bench", "d4rl", "--datasets", "{tmp}/cut.hdf5", "--alphas", -0.5, "--preset", "smoke",
                          "--out", "{tmp}/d"], "alpha must be finite and >= 0", "got -0.5"),
    "demo": (["demo", "--max-epochs", 0], "--max-epochs must be >= 1, got 0"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_exits_2_with_one_line(case, empty_cache, capsys):
    argv, *fragments = BAD[case]
    (empty_cache / "cut.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 50)  # a truncated HDF5 file
    fill = lambda s: s.replace("{tmp}", str(empty_cache)) if isinstance(s, str) else s  # noqa: E731
    _refused([fill(a) for a in argv], capsys, *map(fill, fragments))
    assert not (empty_cache / "cache").exists()  # refused before building or training anything


def test_data_list_names_a_corrupt_card(empty_cache, capsys):
    cache = empty_cache / "cache"
    cache.mkdir()
    (cache / "hopper-medium.card.json").write_text('{"name": "hopper-medium", "si')
    msg = _refused(["data", "list"], capsys, f"{cache / 'hopper-medium.card.json'}: not valid JSON (dataset card")
    assert "truncated or garbled" in msg
