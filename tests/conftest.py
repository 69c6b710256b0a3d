"""Session-wide fixtures: one smoke Hopper behaviour run (and its datasets) in one cache,
shared by every test module that needs trained-here data, instead of one run per module."""

import pytest


@pytest.fixture(scope="session")
def smoke_cache(tmp_path_factory):
    """(cache root, smoke behaviour run dir): ``WME_DATA_DIR`` points at the root for the session's
    users of this fixture; the smoke run (1,500 SAC steps on Hopper-v5) is trained once."""
    from wme.datasets.behaviour import ensure_behaviour_run

    root = tmp_path_factory.mktemp("wme_cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("WME_DATA_DIR", str(root))
    run = ensure_behaviour_run("hopper", "smoke", progress=False)
    yield root, run
    mp.undo()


@pytest.fixture
def in_smoke_cache(smoke_cache, monkeypatch):
    """Function-scoped: WME_DATA_DIR set to the shared smoke cache."""
    monkeypatch.setenv("WME_DATA_DIR", str(smoke_cache[0]))
    return smoke_cache
