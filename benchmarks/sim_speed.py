"""Simulator speed: camera frames of a loaded finger rendered AND H.264-encoded per second on one core at 480x360.

Prints human-readable lines, then one JSON line. The baseline in the same process is encoding
alone (a constant frame), so the ratio shows what the renderer costs on top of the encoder.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def main(n_frames: int = 300, size=(480, 360)) -> dict:
    import torch

    torch.set_num_threads(1)
    from tipsense.io.videowrite import VideoWriter
    from tipsense.sim.kinematics import draw_build
    from tipsense.sim.renderer import CameraRenderer, Look, view_from_strains, view_grid
    from tipsense.sim.shape import rest_strains, solve_statics

    build = draw_build(np.random.default_rng(0), "A")
    # a loaded take: the servo sweeps while pushes across and in the bending plane come and go
    bends = 35 + 30 * np.sin(np.linspace(0, 6 * np.pi, n_frames))
    push = np.stack([1.5 * np.sin(np.linspace(0, 9, n_frames)), 1.2 * np.cos(np.linspace(0, 7, n_frames)),
                     np.zeros(n_frames)], 1)
    views = view_from_strains(solve_statics(rest_strains(bends, build), push, build), build)
    # the renderer is told the take's views, as the recorder does: its set-up traces the build's grid
    # nodes they need (the first take of a build traces them; a later one finds them cached)
    t0 = time.perf_counter()
    ren = CameraRenderer(build, "cam0", size, Look(ambient=0.4), seed=0, views=views)
    cold_s = time.perf_counter() - t0
    nodes = int(ren._grid.traced.sum())
    t0 = time.perf_counter()
    CameraRenderer(build, "cam1", size, Look(ambient=0.7, wear=0.5, marker=False), seed=1, views=views)
    setup_s = time.perf_counter() - t0  # what every later take of this build costs per camera
    with tempfile.TemporaryDirectory() as tmp:
        frame = ren.render(views[0], 40.0)
        t0 = time.perf_counter()
        with VideoWriter(Path(tmp) / "enc.mp4", *size, 30) as vw:
            for k in range(n_frames):
                vw.write(frame, k / 30)
        enc_fps = n_frames / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        for k in range(n_frames):
            ren.render(views[k], 2 * bends[k])
        render_fps = n_frames / (time.perf_counter() - t0)
        t0, c0 = time.perf_counter(), time.process_time()
        with VideoWriter(Path(tmp) / "sim.mp4", *size, 30) as vw:
            for k in range(n_frames):
                vw.write(ren.render(views[k], 2 * bends[k], flicker=1.0), k / 30)
        fps = n_frames / (time.perf_counter() - t0)
        # CPU time of this process: on a machine shared with other jobs, wall time counts their turns too
        fps_cpu = n_frames / (time.process_time() - c0)
    # a take that visits every node of a build's grid (or a caller that wants them all) traces all of them
    other = draw_build(np.random.default_rng(1), "B")
    t0 = time.perf_counter()
    view_grid(other, *size)
    grid_s = time.perf_counter() - t0
    n_all = ren._grid.traced.size
    print(f"renderer setup, first take of a build (traces the {nodes} of {n_all} grid nodes the take needs): {cold_s:.2f} s")
    print(f"tracing all {n_all} nodes of a build's grid: {grid_s:.2f} s")
    print(f"renderer setup, each later take of that build, per camera (texture atlas): {setup_s:.2f} s")
    print(f"encode only (baseline): {enc_fps:.1f} frames/s")
    print(f"render only: {render_fps:.1f} frames/s")
    print(f"render + encode: {fps:.1f} frames/s at {size[0]}x{size[1]} on one core (target >= 150)")
    print(f"render + encode by this process's CPU time: {fps_cpu:.1f} frames/s")
    print(f"render+encode / encode-only ratio: {fps / enc_fps:.2f}")
    out = {"benchmark": "sim_speed", "width": size[0], "height": size[1], "frames": n_frames,
           "fps_render_encode": round(fps, 1), "fps_render_encode_cpu_time": round(fps_cpu, 1), "fps_render": round(render_fps, 1),
           "fps_encode_baseline": round(enc_fps, 1), "ratio_vs_encode": round(fps / enc_fps, 3),
           "setup_s": round(setup_s, 2), "setup_first_take_of_build_s": round(cold_s, 2),
           "grid_nodes_traced_first_take": nodes, "trace_whole_grid_s": round(grid_s, 2), "target_fps": 150}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 300)
