"""The crash windows of ``wme.rundir``'s primitives, closed: a directory replaced by
:func:`~wme.rundir.publish_dir` is at every moment the old complete one or the new one (also in the
fallback without an atomic exchange, recovered on read), temporary names are unique, and single files
are replaced whole. Kills are real SIGKILLs of a child process at the named fault points."""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from wme import rundir
from wme.rundir import atomic_path, publish_dir, publish_stage, recover_dir, remove_temporaries, validate_stage

_CHILD = textwrap.dedent("""
    import sys
    from pathlib import Path
    from wme import rundir
    if sys.argv[2] == "fallback":
        rundir._exchange_available = False
    def write(tmp):
        (tmp / "a.txt").write_text("new a")
        (tmp / "b.txt").write_text("new b")
    rundir.publish_stage(Path(sys.argv[1]), write, version="new")
""")


def _old(final: Path):
    publish_stage(final, lambda tmp: ((tmp / "a.txt").write_text("old a"), (tmp / "b.txt").write_text("old b")),
                  version="old")


def _publish_killed(final: Path, mode: str, fault: str) -> None:
    env = {**os.environ, "WME_FAULT": fault}
    res = subprocess.run([sys.executable, "-c", _CHILD, str(final), mode], env=env, capture_output=True, text=True)
    assert res.returncode == -signal.SIGKILL, res.stderr[-2000:]


@pytest.mark.parametrize("mode", ["exchange", "fallback"])
@pytest.mark.parametrize("fault", ["publish:1", "publish_swap:1"])
def test_a_kill_while_a_directory_is_replaced_leaves_the_old_or_the_new_one(tmp_path, mode, fault):
    (tmp_path / "x").mkdir()
    (tmp_path / "y").mkdir()
    if mode == "exchange" and not rundir._exchange(tmp_path / "x", tmp_path / "y"):
        mode = "fallback"  # this file system has no atomic exchange: the child falls back by itself
    for p in ("x", "y"):
        (tmp_path / p).rmdir()
    final = tmp_path / "policy"
    _old(final)
    _publish_killed(final, mode, fault)
    if mode == "fallback" and fault == "publish_swap:1":
        assert not final.exists()  # the moment the fallback has: the old directory is aside, recoverable
        assert list(tmp_path.glob(".old-policy-*"))
    man = validate_stage(final)  # recovers on read
    expect = "new" if (mode, fault) == ("exchange", "publish_swap:1") else "old"
    assert man["version"] == expect
    assert (final / "a.txt").read_text() == f"{expect} a" and (final / "b.txt").read_text() == f"{expect} b"
    remove_temporaries(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy"]
    # and the next publication completes over what the kill left
    publish_stage(final, lambda tmp: (tmp / "a.txt").write_text("third"), version="third")
    assert validate_stage(final)["version"] == "third"


def test_remove_temporaries_puts_back_a_directory_renamed_aside(tmp_path):
    final = tmp_path / "stage"
    _old(final)
    _publish_killed(final, "fallback", "publish_swap:1")
    remove_temporaries(tmp_path)
    assert validate_stage(final)["version"] == "old"
    assert not list(tmp_path.glob(".old-*")) and not list(tmp_path.glob(".tmp-*"))


def test_recover_dir_keeps_a_complete_final_and_drops_leftovers(tmp_path):
    final = tmp_path / "d"
    _old(final)
    (tmp_path / ".old-d-abc").mkdir()
    recover_dir(final)
    assert validate_stage(final)["version"] == "old" and not (tmp_path / ".old-d-abc").exists()


def test_temporary_names_are_unique_and_an_error_leaves_the_old_file(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("old")
    with atomic_path(path) as t1, atomic_path(path) as t2:  # two writers of one file at once
        assert t1 != t2 and Path(t1).parent == path.parent and Path(t1).name.startswith(".tmp-x.json-")
        Path(t1).write_text("one")
        Path(t2).write_text("two")
    assert path.read_text() == "one"  # the last to finish wins, whole
    with pytest.raises(RuntimeError):
        with atomic_path(path) as t:
            Path(t).write_text("half")
            raise RuntimeError
    assert path.read_text() == "one" and sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]


def test_a_directory_published_by_another_process_meanwhile_is_replaced(tmp_path, monkeypatch):
    """Two publishers of one new directory: the second finds it there at its rename and swaps instead."""
    final = tmp_path / "d"
    real = rundir.fsync_tree

    def racing(root):
        real(root)
        if not final.exists():
            monkeypatch.setattr(rundir, "fsync_tree", real)
            _old(final)  # another process publishes first, between our check and our rename
    monkeypatch.setattr(rundir, "fsync_tree", racing)
    publish_stage(final, lambda tmp: (tmp / "a.txt").write_text("mine"), version="mine")
    assert validate_stage(final)["version"] == "mine"


def test_a_kill_before_a_single_file_replace_keeps_the_old_file(tmp_path):
    path = tmp_path / "summary.json"
    path.write_text(json.dumps({"v": "old"}))
    code = ("import sys; from wme.jsonio import write_json_atomic; "
            "write_json_atomic(sys.argv[1], {'v': 'new'})")
    res = subprocess.run([sys.executable, "-c", code, str(path)], env={**os.environ, "WME_FAULT": "replace:1"},
                         capture_output=True, text=True)
    assert res.returncode == -signal.SIGKILL, res.stderr[-2000:]
    assert json.loads(path.read_text()) == {"v": "old"}
    remove_temporaries(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_published_files_and_directories_get_the_umask_permissions(tmp_path):
    """Unlike tempfile's private 0600 / 0700, what is published is as readable as a plainly written file."""
    umask = os.umask(0o022)
    try:
        from wme.jsonio import write_json_atomic

        write_json_atomic(tmp_path / "a.json", {"x": 1})
        publish_dir(tmp_path / "d", lambda tmp: (tmp / "f").write_text("x"))
        assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644
        assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755
    finally:
        os.umask(umask)
