"""The CPU cores this process may run on (its affinity mask, which a container or taskset may
narrow below the machine's count), for choosing worker and thread counts."""

from __future__ import annotations

import os


def usable_cores() -> int:
    """Cores this process may run on: its affinity where the platform has one, else the machine's."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1
