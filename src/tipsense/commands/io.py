"""Verbs that read a lab's files: inspect."""

from __future__ import annotations

from pathlib import Path

import typer

from .common import app, parse_size, print_json, user_errors  # noqa: F401
