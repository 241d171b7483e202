"""Atomic outputs: everything is written under a temporary sibling and renamed into place, so a
failed or interrupted command never leaves a half-written folder or file behind."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

from .errors import InputError, OutputError, OutputExistsError, StoppedByUser

# errno values that mean "the output cannot be written there": the user's disk or permissions,
# not a bug. Reported as one line naming the file, after the partial output is removed.
WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EACCES, errno.EPERM, errno.EROFS})
_ERRNO_IN_TEXT = re.compile(r"\[errno (\d+)\]", re.IGNORECASE)  # pyarrow puts it only in the message


def write_failure(e: OSError) -> str | None:
    """Why ``e`` means the output cannot be written (e.g. "No space left on device"), else None."""
    code = e.errno
    if code not in WRITE_ERRNOS:
        m = _ERRNO_IN_TEXT.search(str(e))
        code = int(m.group(1)) if m else None
    return os.strerror(code) if code in WRITE_ERRNOS else None


def _shown_path(filename, tmp: Path, final: Path) -> Path:
    """The user's name for a path inside the temporary output (``final/x``, not ``.final.tmp/x``)."""
    if filename is None:
        return final
    p = Path(os.fsdecode(filename))
    if p == tmp:
        return final
    try:
        return final / p.relative_to(tmp)
    except ValueError:
        return p


def _output_error(e: OSError, tmp: Path, final: Path) -> OutputError | None:
    reason = write_failure(e)
    if reason is None:
        return None
    return OutputError(_shown_path(e.filename, tmp, final), f"cannot write: {reason} (the partial output was removed)")


def check_output_path(final: str | Path, *, overwrite: bool = False) -> None:
    """Raise the error that atomic_dir / atomic_file would give for ``final`` (already there, or a
    file where a folder above it must be), without creating anything: a verb can call it before
    minutes of work. A file in the way would otherwise surface as a bare FileExistsError or
    NotADirectoryError from mkdir."""
    final = Path(final)
    if final.exists() and not overwrite:
        raise OutputExistsError(final)
    for parent in final.parents:
        if parent.exists() or parent.is_symlink():
            if not parent.is_dir():
                raise OutputError(final, f"cannot create: {parent} is a file, not a folder")
            break


def _make_parent(final: Path) -> None:
    """Create ``final``'s folder, or say in one line why it cannot be (read-only or full disk)."""
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(final, f"cannot create its folder: {e.strerror or e}") from None


def _make_temp(final: Path, make: Callable):
    """``make()`` (mkdtemp / mkstemp beside ``final``), a one-line OutputError when it fails."""
    try:
        return make()
    except OSError as e:
        raise OutputError(final, f"cannot write here: {e.strerror or e}") from None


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
    check_output_path(final, overwrite=overwrite)
    _make_parent(final)
    tmp = Path(_make_temp(final, lambda: tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent)))
    try:
        yield tmp
        if final.exists():  # only reachable with overwrite=True
            shutil.rmtree(final) if final.is_dir() else final.unlink()
        _publish(tmp, final, 0o777)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        err = _output_error(e, tmp, final)
        if err is None:
            raise
        raise err from None
    except BaseException:  # any failure, Ctrl-C, SIGTERM (errors.Interrupted): nothing half-written
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@contextlib.contextmanager
def atomic_file(final: str | Path, *, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``final``; it is renamed onto ``final`` on success."""
    final = Path(final)
    check_output_path(final, overwrite=overwrite)
    _make_parent(final)
    fd, name = _make_temp(final, lambda: tempfile.mkstemp(prefix=f".{final.stem}.", suffix=f".tmp{final.suffix}", dir=final.parent))
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        _publish(tmp, final, 0o666)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        err = _output_error(e, tmp, final)
        if err is None:
            raise
        raise err from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class KeepOnCtrlC:
    """Work that can be continued later, such as a training run with a checkpoint: Ctrl-C inside
    ``guard(work)`` ends the block normally when ``work/marker`` exists, so an enclosing atomic_dir
    publishes the folder instead of deleting it; ``raise_if_stopped`` then says where it is.
    Without the marker yet (nothing to continue from), Ctrl-C unwinds and removes everything."""

    def __init__(self, marker: str):
        self.marker = marker
        self.stopped = False

    @contextlib.contextmanager
    def guard(self, work: Path | None) -> Iterator[None]:
        try:
            yield
        except KeyboardInterrupt:
            if work is None or not (Path(work) / self.marker).is_file():
                raise
            self.stopped = True

    def raise_if_stopped(self, final: str | Path, hint: str) -> None:
        if not self.stopped:
            return
        state = read_json(Path(final) / self.marker, missing="the kept state")
        at = f", epoch {state['epoch']}" if isinstance(state, dict) and "epoch" in state else ""
        raise StoppedByUser(f"{final}: interrupted (Ctrl-C); its last checkpoint ({self.marker}{at}) is kept there; {hint}")


def open_npy_memmap(path: str | Path, dtype, shape: tuple[int, ...]):
    """A new .npy file memory-mapped for writing, its disk space reserved now: a sparse memmap on
    a full disk dies of SIGBUS at some later page write (no cleanup, no message); reserving the
    blocks turns that into ENOSPC here, an OSError that atomic_dir reports in one line."""
    from numpy.lib.format import open_memmap

    m = open_memmap(path, mode="w+", dtype=dtype, shape=shape)
    fd = os.open(path, os.O_RDWR)
    try:
        os.posix_fallocate(fd, 0, os.fstat(fd).st_size)
    except OSError as e:
        del m
        raise OSError(e.errno, e.strerror, str(path)) from None
    finally:
        os.close(fd)
    return m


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
