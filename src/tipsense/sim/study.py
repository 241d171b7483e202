"""A simulated study: several takes spread over finger builds, lighting conditions and wear levels."""

from __future__ import annotations

import json
import math
import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..cpu import usable_cores
from ..errors import TipsenseError
from ..fsutil import atomic_dir
from .kinematics import draw_build
from .loads import CONDITIONS
from .recorder import FPS, Look, plan_session, record_session

N_BUILDS = 3
AMBIENT_COLOURS = {
    "tungsten": (1.0, 0.78, 0.55),
    "fluorescent": (0.92, 1.0, 0.95),
    "daylight": (0.9, 0.95, 1.0),
    "led-warm": (1.0, 0.88, 0.72),
}


# The Look fields a caller may override for every take (``simulate_study(look=...)``), each with the
# range the renderer makes sense of. Far outside the drawn ranges on purpose is allowed (that is the
# knob's point: a room much brighter than any default study's 0..1.2); nonsense (negative light,
# wear beyond worn out) is not.
LOOK_OVERRIDE_RANGES = {
    "wear": (0.0, 1.0),
    "ambient": (0.0, math.inf),
    "led_power": (0.0, math.inf),
    "flicker": (0.0, 1.0),
    "flicker_phase": (-math.inf, math.inf),
    "mains_hz": (1.0, math.inf),
    "exposure_s": (1e-5, 1 / FPS),
    "noise": (0.0, math.inf),
}


def check_look_overrides(look: dict | None) -> dict[str, float]:
    """The overrides as floats; a TipsenseError naming the key for an unknown key, a non-number or a value out of range."""
    if look is None:
        return {}
    if not isinstance(look, dict):
        raise TipsenseError(f"look overrides must be a dict of field -> number, not {type(look).__name__}")
    checked = {}
    for key, value in look.items():
        if key not in LOOK_OVERRIDE_RANGES:
            raise TipsenseError(f"look override {key!r}: unknown; one of {', '.join(LOOK_OVERRIDE_RANGES)}")
        # bool is an int subclass, but True as a light level is a caller's mistake, not a number
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise TipsenseError(f"look override {key!r}: {value!r} is not a finite number")
        lo, hi = LOOK_OVERRIDE_RANGES[key]
        if not lo <= value <= hi:
            raise TipsenseError(f"look override {key!r}: {value} is outside [{lo:g}, {hi:g}]")
        checked[key] = float(value)
    return checked


def draw_look(rng: np.random.Generator, *, wear: float, marker: bool) -> Look:
    colour = list(AMBIENT_COLOURS)[rng.integers(len(AMBIENT_COLOURS))]
    mains = float(rng.choice([50.0, 60.0])) * (1 + rng.uniform(-3e-4, 3e-4))
    return Look(
        wear=wear,
        ambient=float(rng.choice([rng.uniform(0.0, 0.1), rng.uniform(0.1, 0.5), rng.uniform(0.5, 1.2)])),
        ambient_rgb=AMBIENT_COLOURS[colour],
        mains_hz=mains,
        flicker=float(rng.uniform(0.03, 0.3)),
        flicker_phase=float(rng.uniform(0, 2 * np.pi)),
        led_power=float(rng.uniform(0.85, 1.15)),
        exposure_s=float(np.round(rng.uniform(0.008, 0.03), 4)),
        noise=float(rng.uniform(0.0002, 0.0007)),
        marker=marker,
        dirt_seed=int(rng.integers(2**31)),
    )


def simulate_study(out, *, trajectories: int, seconds: float, marker: bool = True, seed: int = 0,
                   size=(480, 360), progress: bool = True, conditions=("free",),
                   look: dict | None = None, workers: int | None = 1) -> list[Path]:
    """Write ``out/study.json`` and one raw session per trajectory (``out/s000`` ...); returns their paths.

    Take i is recorded under ``conditions[i % len(conditions)]`` (free, contact, payload, push), so
    every condition gets its share of takes and of builds. The CLI's default is the mix of all four;
    here it is free takes only, so callers that predate loads get the studies they expect.

    ``look`` overrides fields of every take's ``Look`` (keys of ``LOOK_OVERRIDE_RANGES``, e.g.
    ``{"ambient": 4.0}``), to record conditions unlike any default study. Everything else is drawn
    exactly as without it, so the same seed gives the same motion, timing and noise.

    ``workers``: takes recorded at once, each in its own process (None: one per CPU core). Every
    take draws from its own generator and encodes on one thread, so the bytes do not depend on it.
    The worker processes are spawned, so a script that asks for more than one must keep its own
    work under ``if __name__ == "__main__":``, as multiprocessing requires.
    """
    overrides = check_look_overrides(look)
    conditions = tuple(conditions)
    bad = [c for c in conditions if c not in CONDITIONS]
    if bad or not conditions:
        raise TipsenseError(f"conditions {conditions}: each must be one of {', '.join(CONDITIONS)}")
    out = Path(out)
    w, h = size
    if w % 2 or h % 2 or w < 16 or h < 16:
        raise TipsenseError(f"--size {w}x{h}: width and height must be even and at least 16 (H.264 4:2:0)")
    if trajectories < 1 or seconds <= 0:
        raise TipsenseError("need at least one trajectory and a positive length")
    root = np.random.default_rng(seed)
    n_builds = min(N_BUILDS, trajectories)
    builds = [draw_build(root, "ABCDEFGH"[i]) for i in range(n_builds)]
    max_wear = root.uniform(0.5, 1.0, n_builds)  # how far each finger degrades over the study
    per_build = [sum(1 for i in range(trajectories) if i % n_builds == b) for b in range(n_builds)]
    names = [f"s{i:03d}" for i in range(trajectories)]
    total_frames = 0
    plans = []
    for i, name in enumerate(names):
        rng = np.random.default_rng([seed, i])
        b = i % n_builds
        k = i // n_builds
        wear = float(max_wear[b] * k / max(1, per_build[b] - 1) * 0.95 + rng.uniform(0, 0.05))
        # The take's wear is one number: the camera's look and the tube's mechanics (plan.wear) agree.
        wear = overrides.get("wear", wear)
        take_look = replace(draw_look(rng, wear=wear, marker=marker), **overrides)
        plan = plan_session(name, seconds, wear, take_look, rng, conditions[i % len(conditions)], builds[b])
        plans.append((plan, builds[b], rng))
        total_frames += 2 * int((plan.end_s - plan.cam_start_s) * FPS)

    with atomic_dir(out) as tmp, _progress(progress, total_frames) as advance:
        jobs = [(tmp / plan.name, plan, build, (w, h), rng) for plan, build, rng in plans]
        n_workers = min(len(jobs), usable_cores() if workers is None else max(1, int(workers)))
        if n_workers == 1:
            for job in jobs:
                job[0].mkdir()
                record_session(*job, advance)
        else:
            _record_in_processes(jobs, n_workers, advance)
        study = {
            "schema": "tipsense.study/1",
            "created_by": "tipsense simulate",
            "seed": seed,
            "size": {"width": w, "height": h},
            "look_overrides": overrides,
            "sessions": [{"name": p.name, "build": b.name, "marker": marker, "condition": p.scenario.condition}
                         for p, b, _ in plans],
        }
        (tmp / "study.json").write_text(json.dumps(study, indent=2) + "\n", encoding="utf-8")
    return [out / n for n in names]


# A worker reports its frames to the progress bar in batches: one message per frame would cost
# an inter-process round trip each.
_PROGRESS_BATCH = 32


def _record_job(index: int, job, messages) -> None:
    """One take, in a worker process; reports ("frames", index, n), then ("done", index, None) or
    ("error", index, message)."""
    try:
        job[0].mkdir()
        pending = [0]

        def advance(n: int) -> None:
            pending[0] += n
            if pending[0] >= _PROGRESS_BATCH:
                messages.put(("frames", index, pending[0]))
                pending[0] = 0

        record_session(*job, advance)
        messages.put(("frames", index, pending[0]))
        messages.put(("done", index, None))
    except BaseException as e:  # reported as text: not every exception survives pickling
        messages.put(("error", index, f"{type(e).__name__}: {e}"))


def _record_worker(tasks, messages) -> None:
    """A worker process (top level, so that it can be sent there): takes from ``tasks`` until None,
    saying which take it starts and with which process id."""
    while (item := tasks.get()) is not None:
        messages.put(("start", item[0], os.getpid()))
        _record_job(*item, messages)


def _record_in_processes(jobs: list, workers: int, advance) -> None:
    """Record the takes in ``workers`` processes, feeding their frame counts to ``advance``. A take
    that fails, or whose process dies (killed for memory, say), is an error naming it; on any
    error, Ctrl-C or SIGTERM the other processes are stopped at once, and the caller's temporary
    folder goes. (multiprocessing.Pool would wait for ever on a task whose worker was killed.)"""
    import multiprocessing
    import queue as queue_mod

    ctx = multiprocessing.get_context("spawn")  # no fork of a process that may hold torch's threads
    tasks, messages = ctx.Queue(), ctx.Queue()
    for item in enumerate(jobs):
        tasks.put(item)
    for _ in range(workers):
        tasks.put(None)
    procs = [ctx.Process(target=_record_worker, args=(tasks, messages), daemon=True) for _ in range(workers)]
    on = {}  # process id -> the take it is recording
    done = 0
    try:
        for proc in procs:
            proc.start()
        while done < len(jobs):
            # a worker exits cleanly only after its last take's "done"; one that was killed did not
            for proc in procs:
                if proc.exitcode not in (None, 0):
                    name = jobs[on[proc.pid]][1].name if proc.pid in on else "a take"
                    raise TipsenseError(f"{name}: the process recording it died (exit code {proc.exitcode})")
            try:
                kind, index, value = messages.get(timeout=0.2)
            except queue_mod.Empty:
                continue
            if kind == "start":
                on[value] = index
            elif kind == "frames":
                advance(value)
            elif kind == "done":
                done += 1
            else:
                raise TipsenseError(f"{jobs[index][1].name}: {value}")
        for proc in procs:
            proc.join()
    finally:
        for proc in procs:
            if proc.is_alive():
                proc.terminate()
        for proc in procs:
            if proc.pid is not None:
                proc.join()


class _progress:
    """A rich progress bar over camera frames (silent when disabled)."""

    def __init__(self, enabled: bool, total: int):
        self.enabled, self.total = enabled, total

    def __enter__(self):
        if not self.enabled:
            return lambda n: None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self._p = Progress(TextColumn("simulating"), BarColumn(), MofNCompleteColumn(), TextColumn("frames"),
                           TimeRemainingColumn())
        self._p.__enter__()
        task = self._p.add_task("frames", total=self.total)
        return lambda n: self._p.advance(task, n)

    def __exit__(self, *exc):
        if self.enabled:
            self._p.__exit__(*exc)
