"""Atomic outputs: everything is written under a temporary sibling and renamed into place, so a
failed or interrupted command never leaves a half-written folder or file behind."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from .errors import InputError, OutputExistsError


def _umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old


def _publish(tmp: Path, final: Path, mode: int) -> None:
    # mkdtemp/mkstemp create owner-only (0700/0600) paths; give the result the permissions a
    # plain mkdir/open would have, so a dataset or report is as readable as any other file.
    os.chmod(tmp, mode & ~_umask())
    os.replace(tmp, final)


@contextlib.contextmanager
def atomic_dir(final: str | Path, *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a fresh temporary folder that becomes ``final`` when the block ends without error."""
    final = Path(final)
    if final.exists() and not overwrite:
        raise OutputExistsError(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists():  # only reachable with overwrite=True
        shutil.rmtree(final) if final.is_dir() else final.unlink()
    _publish(tmp, final, 0o777)


@contextlib.contextmanager
def atomic_file(final: str | Path, *, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``final``; it is renamed onto ``final`` on success."""
    final = Path(final)
    if final.exists() and not overwrite:
        raise OutputExistsError(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=f".tmp{final.suffix}", dir=final.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _publish(tmp, final, 0o666)


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_file(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def read_json(path: str | Path, *, missing: str) -> object:
    """Parse a JSON file written by tipsense or a user. A missing file raises InputError with
    ``missing`` as the explanation; invalid JSON raises one naming the line and column."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, f"missing: {missing}")
    try:
        return json.loads(path.read_text(encoding="utf-8-sig"))  # -sig: editors on Windows add a BOM
    except json.JSONDecodeError as e:
        raise InputError(path, f"not valid JSON: {e.msg}", line=e.lineno, column=e.colno) from None
    except UnicodeDecodeError as e:
        raise InputError(path, f"not UTF-8 text (byte {e.start})") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None
