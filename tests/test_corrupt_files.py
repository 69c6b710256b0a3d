"""Corrupt or mismatched saved files are refused with one message naming the file, and the CLI
exits non-zero without a traceback."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from wme.agents.sac import SACConfig, init_state, load_policy, make_spec, save_policy
from wme.agents.sac.agent import load_state, state_to_bytes
from wme.checked_io import CorruptFileError

SPEC = make_spec(11, [-1.0] * 3, [1.0] * 3, SACConfig(hidden_sizes=(8, 8)))


@pytest.fixture
def policy_dir(tmp_path):
    st = init_state(jax.random.PRNGKey(0), SPEC)
    save_policy(str(tmp_path / "pol"), SPEC, st.actor_params, {"step": 0})
    (tmp_path / "state.msgpack").write_bytes(state_to_bytes(st))
    return tmp_path


def test_truncated_garbled_and_foreign_policy_files(policy_dir):
    d = policy_dir / "pol"
    blob = (d / "policy.msgpack").read_bytes()
    (d / "policy.msgpack").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(CorruptFileError, match=r"pol/policy.msgpack: cannot be read as the actor"):
        load_policy(str(d))
    (d / "policy.msgpack").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CorruptFileError, match=r"pol/policy.msgpack: cannot be read as the actor"):
        load_policy(str(d))
    # a checkpoint of another architecture: the spec says 8x8, the file holds 16x16
    other = make_spec(11, [-1.0] * 3, [1.0] * 3, SACConfig(hidden_sizes=(16, 16)))
    save_policy(str(policy_dir / "other"), other, init_state(jax.random.PRNGKey(1), other).actor_params)
    (d / "policy.msgpack").write_bytes((policy_dir / "other" / "policy.msgpack").read_bytes())
    with pytest.raises(CorruptFileError, match=r"hidden_0.*has shape \(16,\), the actor .* needs \(8,\) \(a checkpoint of another architecture"):
        load_policy(str(d))
    (d / "sac_spec.json").write_text('{"spec": {"obs_dim": 11')
    with pytest.raises(CorruptFileError, match=r"pol/sac_spec.json: not valid JSON"):
        load_policy(str(d))


def test_truncated_sac_state(policy_dir):
    p = policy_dir / "state.msgpack"
    assert np.array_equal(np.asarray(load_state(str(p), SPEC).log_alpha), 0.0)
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(CorruptFileError, match=r"state.msgpack: cannot be read as a SAC state"):
        load_state(str(p), SPEC)


def test_cli_reports_a_corrupt_file_without_traceback(tmp_path):
    exe = str(Path(sys.executable).with_name("wme"))
    bad = tmp_path / "cut.hdf5"
    bad.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 50)
    res = subprocess.run([exe, "data", "info", str(bad)], capture_output=True, text=True)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr and str(bad) in res.stderr and "is the file complete?" in res.stderr
    # a missing policy folder for a command that needs it: one line, exit 2; --debug shows the traceback
    cmd = [exe, "data", "build", "hopper-medium", "--out", str(tmp_path / "o")]
    env = dict(__import__("os").environ, WME_SHIPPED_POLICIES=str(tmp_path / "nowhere"))
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert res.returncode == 2 and "Traceback" not in res.stderr and "no shipped behaviour policies" in res.stderr
    dbg = subprocess.run([exe, "--debug", *cmd[1:]], capture_output=True, text=True, env=env)
    assert dbg.returncode != 0 and "Traceback" in dbg.stderr


@pytest.mark.parametrize("bad", ["../outside", "a/b", "..", ".", "", "x\\y", 7])
def test_a_policy_name_from_checkpoints_json_that_leaves_its_directory_is_refused(tmp_path, bad):
    from wme.checked_io import CorruptFileError, read_checkpoint_index

    good = {"name": "step_00000500", "step": 500, "eval_return": 1.0}
    (tmp_path / "checkpoints.json").write_text(json.dumps([good]))
    assert read_checkpoint_index(tmp_path) == [good]
    (tmp_path / "checkpoints.json").write_text(json.dumps([good, {**good, "name": bad}]))
    with pytest.raises(CorruptFileError, match=r"checkpoints.json: the name .* is not a plain file name"):
        read_checkpoint_index(tmp_path)
