"""Session-wide set-up: one smoke Hopper behaviour run (and its datasets) in one cache, shared by
every test module that needs trained-here data, instead of one run per module; and one JAX
persistent compilation cache for the session, so the many ``wme`` subprocesses the CLI and
kill-and-resume tests start load the programs an earlier process compiled instead of compiling
them again (the same XLA executables: results are unchanged, only start-up is shorter); and the
lowest LLVM optimisation level for the session's XLA programs (see ``pytest_configure``)."""

import os
import shutil
import sys
import tempfile

import pytest

_OWN_CACHE = None


def pytest_configure(config):
    global _OWN_CACHE
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        _OWN_CACHE = tempfile.mkdtemp(prefix="wme-test-jax-cache-")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    # torch (d3rlpy's FQE, TD3+BC, IQL; SB3) on one thread: the suite runs one pytest-xdist worker per core, and
    # torch's default of one thread per core in each of them oversubscribes the cores (the FQE tests ran about
    # three times slower that way). Set before torch is imported, so the subprocesses inherit it too.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
    # compile the tests' many small XLA programs with LLVM's lowest optimisation level: compilation is
    # most of the suite's CPU time and the programs are small (about 25 % faster in all; XLA's CPU
    # backend does not use fast-math, so only speed changes, and every equality a test checks is
    # between runs of this same session). The library's own runs keep XLA's defaults.
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " --xla_backend_optimization_level=0").strip()
    if "jax" in sys.modules:  # imported before this hook: set the flags directly
        import jax

        jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# the slowest files first (measured with --durations), so that under pytest-xdist's loadfile
# distribution no worker is left alone with a long file at the end; the second file needs no smoke
# cache, so the second worker works while the first builds it
_HEAVY_FIRST = ("test_optimization.py", "test_bench_pendulum.py", "test_kill_resume.py", "test_cli_commands.py",
                "test_models.py", "test_evaluation.py", "test_ope.py", "test_sac.py", "test_behaviour_resume.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(_HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order kept otherwise


def pytest_unconfigure(config):
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


SMOKE_BUILD = dict(size=400, seed=0, source="train", behaviour_preset="smoke", progress=False)
"""The smoke datasets every user of :func:`smoke_cache` finds built: hopper-<kind> for each kind."""


@pytest.fixture(scope="session")
def smoke_cache(tmp_path_factory):
    """(cache root, smoke behaviour run dir): ``WME_DATA_DIR`` points at the root for the session's
    users of this fixture; the smoke run (1,500 SAC steps on Hopper-v5) and the smoke hopper
    datasets of :data:`SMOKE_BUILD` are built once per session. Under pytest-xdist the workers share
    one cache: the first to take the file lock builds it, the others find it built."""
    from filelock import FileLock

    from wme.data.names import KINDS
    from wme.datasets import build_dataset
    from wme.datasets.behaviour import ensure_behaviour_run

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    root = shared / "wme_cache"
    mp = pytest.MonkeyPatch()
    mp.setenv("WME_DATA_DIR", str(root))
    with FileLock(str(shared / "wme_cache.lock")):
        root.mkdir(exist_ok=True)
        run = ensure_behaviour_run("hopper", "smoke", progress=False)
        for kind in KINDS:
            build_dataset(f"hopper-{kind}", **SMOKE_BUILD)
    yield root, run
    mp.undo()


@pytest.fixture
def in_smoke_cache(smoke_cache, monkeypatch):
    """Function-scoped: WME_DATA_DIR set to the shared smoke cache."""
    monkeypatch.setenv("WME_DATA_DIR", str(smoke_cache[0]))
    return smoke_cache


def _shared_base(tmp_path_factory):
    """The session's temporary root that every pytest-xdist worker of this run shares."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@pytest.fixture(scope="session")
def ope_smoke_run(smoke_cache, tmp_path_factory):
    """{"out", "stdout"}: ``wme bench ope --preset smoke --methods erm --out OUT --no-progress`` on the smoke
    cache, run once per session (the first xdist worker to take the file lock runs it, the others read it). Its
    users (tests/test_cli_commands.py::test_bench_ope, and as the uninterrupted reference
    tests/test_kill_resume.py::test_ope_cell_killed_mid_cell_equals_an_uninterrupted_run) only read it."""
    import subprocess

    from filelock import FileLock

    shared = _shared_base(tmp_path_factory)
    out, done = shared / "ope_smoke", shared / "ope_smoke.stdout"
    with FileLock(str(shared / "ope_smoke.lock")):
        if not done.is_file():
            shutil.rmtree(out, ignore_errors=True)
            env = {**os.environ, "WME_DATA_DIR": str(smoke_cache[0])}
            env.pop("WME_FAULT", None)
            exe = os.path.join(os.path.dirname(sys.executable), "wme")
            res = subprocess.run([exe, "bench", "ope", "--preset", "smoke", "--methods", "erm", "--out", str(out),
                                  "--no-progress"], env=env, capture_output=True, text=True, timeout=1200)
            assert res.returncode == 0, res.stderr[-3000:]
            done.write_text(res.stdout)
    return {"out": out, "stdout": done.read_text()}
