"""The newcomer's verb: demo, the whole chain on the simulator with a report."""

from __future__ import annotations

from pathlib import Path

import typer

from .common import app, parse_size, print_json, user_errors  # noqa: F401
