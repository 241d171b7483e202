"""What every verb shares: the typer app, the error wrapper and small option parsers.

Any TipsenseError becomes one line on stderr and a non-zero exit; so do an OSError that names a
file (the user's disk or permissions, e.g. a full disk while a library writes) and SIGTERM.
"""

from __future__ import annotations

import contextlib
import functools
import json
import signal
import threading

import typer

from ..errors import Interrupted, TipsenseError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Camera-based proprioception for soft robotic fingers (HSA in-finger cameras + OptiTrack).",
)


def _raise_interrupted(signum, frame):
    # Further SIGTERMs are ignored so that they cannot cut the cleanup this one starts short.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Interrupted()


@contextlib.contextmanager
def sigterm_unwinds():
    """While the block runs, SIGTERM raises errors.Interrupted (as Ctrl-C raises KeyboardInterrupt),
    so every atomic output on the way removes its temporary folder before the process exits."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return
    old = signal.signal(signal.SIGTERM, _raise_interrupted)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def os_error_line(e: OSError) -> str | None:
    """One line for an OSError caused by the user's files or disk (it names a file, or it is a
    full or read-only disk); None for one that is a bug and deserves its traceback."""
    from ..fsutil import write_failure

    reason = write_failure(e)
    if e.filename is not None:
        return f"{e.filename}: {reason or e.strerror or e}"
    return reason


def user_errors(fn):
    """Turn TipsenseError into `error: ...` on stderr and its exit code, without a traceback;
    likewise an OSError naming a file, and SIGTERM (exit 143, after the cleanup)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            with sigterm_unwinds():
                return fn(*args, **kwargs)
        except TipsenseError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(e.exit_code) from None
        except Interrupted:
            typer.echo("error: terminated (SIGTERM); unfinished output removed", err=True)
            raise typer.Exit(Interrupted.exit_code) from None
        except KeyboardInterrupt:
            typer.echo("error: interrupted (Ctrl-C); unfinished output removed", err=True)
            raise typer.Exit(128 + 2) from None
        except OSError as e:
            line = os_error_line(e)
            if line is None:
                raise
            typer.echo(f"error: {line}", err=True)
            raise typer.Exit(TipsenseError.exit_code) from None

    return wrapper


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected WIDTHxHEIGHT such as 480x360, got {text!r}") from None
    if w < 16 or h < 16:
        raise typer.BadParameter("size must be at least 16x16")
    return w, h


def print_json(obj) -> None:
    typer.echo(json.dumps(obj, default=float))
