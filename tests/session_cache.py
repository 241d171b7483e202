"""Folders the tests build once per test session and share between the pytest-xdist workers (a
simulated study, its prepared dataset, a trained run): the first worker to ask builds the folder
under a file lock while the other waits, then both read it. Tests treat them as read-only."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Callable

from filelock import FileLock


def shared_root(tmp_path_factory) -> Path:
    """The session's temporary folder that every worker sees: a worker's own base folder sits in it."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def built_once(tmp_path_factory, name: str, build: Callable[[Path], None]) -> Path:
    """``root/shared/name``, made by ``build(folder)`` unless a worker made it already. A build that
    failed half-way leaves no record, so the next one starts again from nothing."""
    folder = shared_root(tmp_path_factory) / "shared" / name
    folder.parent.mkdir(parents=True, exist_ok=True)
    done = folder.with_name(name + ".done")
    with FileLock(str(folder) + ".lock"):
        if not done.exists():
            if folder.exists():
                shutil.rmtree(folder)
            folder.mkdir()
            build(folder)
            done.touch()
    return folder
