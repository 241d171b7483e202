"""What every verb shares: the typer app, the error wrapper and small option parsers.

Any TipsenseError becomes one line on stderr and a non-zero exit.
"""

from __future__ import annotations

import functools
import json

import typer

from ..errors import TipsenseError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Camera-based proprioception for soft robotic fingers (HSA in-finger cameras + OptiTrack).",
)


def user_errors(fn):
    """Turn TipsenseError into `error: ...` on stderr and its exit code, without a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except TipsenseError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(e.exit_code) from None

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
