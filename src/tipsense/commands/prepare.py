"""Verb that turns raw sessions into a dataset: prepare."""

from __future__ import annotations

from pathlib import Path

import typer

from .common import app, parse_size, print_json, user_errors  # noqa: F401
