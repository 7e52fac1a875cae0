"""rewind_jax.files: every writer's atomic write (the target is its old self or its whole new self)."""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest

from rewind_jax.files import atomic_path, write_atomic, write_json_atomic


def test_atomic_path_replaces_on_success_and_keeps_old_on_error(tmp_path):
    path = tmp_path / "sub" / "a.bin"  # the folder is made
    with atomic_path(path) as tmp:
        assert os.path.dirname(tmp) == str(tmp_path / "sub") and tmp.endswith(".bin")
        with open(tmp, "wb") as f:
            f.write(b"first")
    assert path.read_bytes() == b"first"

    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                f.write(b"half")
            raise RuntimeError("disk full")
    assert path.read_bytes() == b"first"
    assert os.listdir(tmp_path / "sub") == ["a.bin"]  # no temporary left behind


def test_suffix_and_write_atomic(tmp_path):
    seen = []
    write_atomic(tmp_path / "x.npy", lambda tmp: (seen.append(tmp), np.save(tmp, np.arange(3))), suffix=".npy")
    assert seen[0].endswith(".npy")  # np.save would append .npy to any other name
    np.testing.assert_array_equal(np.load(tmp_path / "x.npy"), np.arange(3))


def test_write_json_atomic_options(tmp_path):
    p = tmp_path / "c.json"
    write_json_atomic(p, {"b": 1, "a": "é"})
    assert p.read_text() == '{\n  "a": "\\u00e9",\n  "b": 1\n}\n'
    write_json_atomic(p, {"b": 1, "a": "é"}, indent=None, sort_keys=False, ensure_ascii=False, newline=False)
    assert p.read_text() == '{"b": 1, "a": "é"}'
    with pytest.raises(TypeError):
        write_json_atomic(p, {"x": object()})
    assert json.loads(p.read_text()) == {"b": 1, "a": "é"}  # a failed dump keeps the old file
    assert os.listdir(tmp_path) == ["c.json"]
    write_json_atomic(p, {"x": np.float32(2.5)}, default=float)
    assert json.loads(p.read_text()) == {"x": 2.5}


def test_transitions_and_calibration_writes_are_atomic(tmp_path, monkeypatch):
    """Two writers that used to carry their own copy (labelled transitions; the Koch calibration, whose
    old '.tmp' file was left behind by a failed write)."""
    import h5py

    from rewind_jax.koch.bridge.calibration import default_calibration, load_calibration, save_calibration
    from rewind_jax.rl.labels import load_transitions, save_transitions

    n = 4
    arrays = {k: np.zeros((n, 2), np.float32) for k in ("obs", "actions", "next_obs")}
    arrays.update(rewards=np.arange(n, dtype=np.float32), dones=np.zeros(n, np.float32))
    path = str(tmp_path / "t.h5")
    save_transitions(path, arrays, {"reward_source": "sparse"})
    cal = default_calibration({"shoulder_pan": 1, "gripper": 6})
    save_calibration(tmp_path / "cal.json", cal, "follower")

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(h5py.Group, "create_dataset", boom)
    with pytest.raises(RuntimeError):
        save_transitions(path, {k: v + 1 for k, v in arrays.items()}, {"reward_source": "rewind"})
    monkeypatch.setattr(json, "dump", boom)
    with pytest.raises(RuntimeError):
        save_calibration(tmp_path / "cal.json", default_calibration({"shoulder_pan": 9, "gripper": 6}))
    monkeypatch.undo()

    got, info = load_transitions(path)
    np.testing.assert_array_equal(got["rewards"], arrays["rewards"])
    assert info == {"reward_source": "sparse"}
    assert load_calibration(tmp_path / "cal.json") == cal
    assert sorted(os.listdir(tmp_path)) == ["cal.json", "t.h5"]


def test_new_files_get_the_umask_mode_and_replaced_files_keep_theirs(tmp_path):
    """Not mkstemp's private 0o600: a new file as open(path, 'w') makes it, a replaced file with its own mode."""
    old = os.umask(0o022)
    try:
        write_atomic(tmp_path / "a.txt", lambda t: open(t, "w").write("x"))
        assert stat.S_IMODE(os.stat(tmp_path / "a.txt").st_mode) == 0o644
        os.chmod(tmp_path / "a.txt", 0o640)
        write_json_atomic(tmp_path / "a.txt", {"b": 1})
        assert stat.S_IMODE(os.stat(tmp_path / "a.txt").st_mode) == 0o640
        os.umask(0o077)
        with atomic_path(tmp_path / "c.bin") as t:
            open(t, "wb").write(b"y")
        assert stat.S_IMODE(os.stat(tmp_path / "c.bin").st_mode) == 0o600
    finally:
        os.umask(old)
