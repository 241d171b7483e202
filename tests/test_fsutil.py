"""Atomic outputs: all or nothing, and as readable as anything else the user writes."""

from __future__ import annotations

import os
import stat

import pytest

from tipsense.errors import InputError, OutputExistsError
from tipsense.fsutil import atomic_dir, atomic_file, read_json


def test_atomic_dir_appears_whole_with_normal_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        with atomic_dir(tmp_path / "ds") as work:
            (work / "a.txt").write_text("x")
            assert not (tmp_path / "ds").exists()  # nothing visible until the block ends
        with atomic_file(tmp_path / "r.md") as tmp:
            tmp.write_text("# r")
    finally:
        os.umask(old)
    assert (tmp_path / "ds" / "a.txt").read_text() == "x"
    assert stat.S_IMODE((tmp_path / "ds").stat().st_mode) == 0o755
    assert stat.S_IMODE((tmp_path / "r.md").stat().st_mode) == 0o644


def test_atomic_dir_leaves_nothing_on_failure_and_never_overwrites(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_dir(tmp_path / "ds") as work:
            (work / "half.npy").write_bytes(b"\0")
            raise RuntimeError("stage failed")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "ds").mkdir()
    with pytest.raises(OutputExistsError):
        with atomic_dir(tmp_path / "ds"):
            pass


def test_read_json_names_the_file_and_the_problem(tmp_path):
    with pytest.raises(InputError, match=r"model\.json: missing: a model folder"):
        read_json(tmp_path / "model.json", missing="a model folder needs model.json")
    (tmp_path / "bad.json").write_text('{\n  "a": 1,\n}\n')
    with pytest.raises(InputError, match=r"bad\.json:3:1: not valid JSON"):
        read_json(tmp_path / "bad.json", missing="")
    (tmp_path / "latin.json").write_bytes('{"notes": "caf\xe9"}'.encode("latin-1"))
    with pytest.raises(InputError, match=r"latin\.json: not UTF-8"):
        read_json(tmp_path / "latin.json", missing="")


def test_ctrl_c_keeps_resumable_work_and_unwinds_the_rest(tmp_path):
    from tipsense.errors import StoppedByUser
    from tipsense.fsutil import KeepOnCtrlC

    keep = KeepOnCtrlC("checkpoint.json")
    with pytest.raises(KeyboardInterrupt):  # nothing to continue from yet: all removed
        with atomic_dir(tmp_path / "a") as work, keep.guard(work):
            (work / "split.json").write_text("{}")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == [] and not keep.stopped
    with atomic_dir(tmp_path / "b") as work, keep.guard(work):
        (work / "checkpoint.json").write_text('{"epoch": 3}')
        raise KeyboardInterrupt
    assert keep.stopped and (tmp_path / "b" / "checkpoint.json").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["b"]
    with pytest.raises(StoppedByUser, match=r"b: interrupted \(Ctrl-C\); its last checkpoint \(checkpoint.json, epoch 3\) is kept there; go on"):
        keep.raise_if_stopped(tmp_path / "b", "go on")
