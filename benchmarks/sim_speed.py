"""Simulator speed: camera frames of a loaded finger rendered AND H.264-encoded per second on one core at 480x360.

Prints human-readable lines, then one JSON line. The baseline in the same process is encoding
alone (a constant frame), so the ratio shows what the renderer costs on top of the encoder. The
take is a servo sweep with pushes across and in the bending plane, each frame drawn from the shapes
over its readout and exposure (the rolling shutter, as the recorder draws every take), blurred
along each pixel's motion where the picture moves (motion blur, as many taps as that motion needs).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("LP_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def main(n_frames: int = 300, size=(480, 360)) -> dict:
    import torch

    torch.set_num_threads(1)
    from tipsense.io.videowrite import VideoWriter
    from tipsense.sim.kinematics import draw_build
    from tipsense.sim.render import CameraRenderer, Look, still_shapes
    from tipsense.sim.render.exposure import take_shapes
    from tipsense.sim.shape import rest_strains, solve_statics

    build = draw_build(np.random.default_rng(0), "A")
    seconds = n_frames / 30

    def bend_at(t):
        return 35 + 30 * np.sin(2 * np.pi * 3 * t / seconds)

    def shape_at(t):  # the recorder's seam: loaded strains at any host times
        push = np.stack([1.5 * np.sin(9 * t / seconds), 1.2 * np.cos(7 * t / seconds), np.zeros_like(t)], 1)
        return (solve_statics(rest_strains(bend_at(t), build), push, build),)

    t = np.arange(n_frames) / 30
    exposure = 0.02
    t0, c0 = time.perf_counter(), time.process_time()
    ren = CameraRenderer(build, "cam0", size, Look(ambient=0.4, exposure_s=exposure), seed=0)
    first_setup_s = time.perf_counter() - t0  # the process's first: the GL context and the shaders too
    t0 = time.perf_counter()
    CameraRenderer(build, "cam1", size, Look(ambient=0.7, wear=0.5, marker=False), seed=1).close()
    setup_s = time.perf_counter() - t0  # what every later take costs per camera
    t0 = time.perf_counter()
    shapes = take_shapes(shape_at, lambda x: 2.2 * bend_at(x), t, exposure, build, "cam0", size[0])
    shapes_ms = (time.perf_counter() - t0) / n_frames * 1000
    taps = np.array([s.blur_taps for s in shapes])
    still = still_shapes(shape_at(np.array([0.3]))[0][0], 60.0, build, "cam0")
    with tempfile.TemporaryDirectory() as tmp:
        frame = ren.render(shapes[0])
        t0 = time.perf_counter()
        with VideoWriter(Path(tmp) / "enc.mp4", *size, 30) as vw:
            for k in range(n_frames):
                vw.write(frame, k / 30)
        enc_fps = n_frames / (time.perf_counter() - t0)
        c0 = time.process_time()
        for k in range(n_frames):
            ren.render(still)
        still_fps = n_frames / (time.process_time() - c0)
        c0 = time.process_time()
        for k in range(n_frames):
            ren.render(shapes[k])
        render_fps = n_frames / (time.process_time() - c0)
        t0, c0 = time.perf_counter(), time.process_time()
        with VideoWriter(Path(tmp) / "sim.mp4", *size, 30) as vw:
            for k in range(n_frames):
                vw.write(ren.render(shapes[k], flicker=1.0), k / 30)
        fps = n_frames / (time.perf_counter() - t0)
        # CPU time of this process: on a machine shared with other jobs, wall time counts their turns too
        fps_cpu = n_frames / (time.process_time() - c0)
    ren.close()
    print(f"renderer setup, first in a process (GL context, shaders, then per camera): {first_setup_s:.2f} s")
    print(f"renderer setup, each later take, per camera: {setup_s:.2f} s")
    print(f"shapes per frame (tube frames at {shapes[0].data.shape[0]} instants): {shapes_ms:.2f} ms")
    print(f"motion blur taps a frame allows (each pixel takes what its own motion needs): mean {taps.mean():.2f}, "
          f"{np.mean(taps == 1):.0%} of frames one (still)")
    print(f"encode only (baseline): {enc_fps:.1f} frames/s")
    print(f"render only, a still finger (no blur, no rolling shutter), CPU time: {still_fps:.1f} frames/s")
    print(f"render only, the loaded take, CPU time: {render_fps:.1f} frames/s")
    print(f"render + encode: {fps:.1f} frames/s at {size[0]}x{size[1]} on one core (target >= 60)")
    print(f"render + encode by this process's CPU time: {fps_cpu:.1f} frames/s")
    print(f"render+encode / encode-only ratio: {fps / enc_fps:.2f}")
    out = {"benchmark": "sim_speed", "width": size[0], "height": size[1], "frames": n_frames,
           "fps_render_encode": round(fps, 1), "fps_render_encode_cpu_time": round(fps_cpu, 1),
           "fps_render_cpu_time": round(render_fps, 1), "fps_render_still_cpu_time": round(still_fps, 1),
           "fps_encode_baseline": round(enc_fps, 1), "ratio_vs_encode": round(fps / enc_fps, 3),
           "shapes_ms_per_frame": round(shapes_ms, 2), "mean_blur_taps": round(float(taps.mean()), 2),
           "setup_s": round(setup_s, 2), "setup_first_in_process_s": round(first_setup_s, 2), "target_fps": 60}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 300)
