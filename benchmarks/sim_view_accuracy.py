"""How closely the rasteriser's picture geometry matches ray casting the same loaded tube exactly,
how much of the picture the base takes, and how much TipNet's grey input changes with the bend.

Fidelity: for each shape, the rasteriser's fields (``CameraRenderer.fields``: what each pixel sees,
s mm along the tube or the socket top) against rays sphere-traced from the same camera through the
same lens into the tube whose centre line is sampled every 0.05 mm (a k-d tree gives the distance to
it, and s between samples follows the tangent), on every 4th pixel of each 4th row: the median and 90th percentile |s| error where both see the
wall (in mm, and the 90th percentile in pixels: the error over the change of s per pixel there), and the share of pixels where one sees the socket and the other the wall. The rasteriser bends
a mesh (at 480 px wide 2 mm rows at most and 64 columns, coarser for smaller pictures) along 48 centre-line stations and interpolates across each
triangle in the picture, so this is what those shortcuts cost. Prints one line per shape, then one
JSON line.
"""

from __future__ import annotations

import json
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("LP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

HIT_MM = 2e-3
MAX_STEPS = 300
STEP_PX = 4


def _lens_rays(width: int, height: int, build, cam: str, step: int = STEP_PX):
    """Pixel rows, columns and unit ray directions (N, 3) in the camera frame, the renderer's lens inverted."""
    from tipsense.sim.render.camera import _tilt
    from tipsense.sim.render.lens import LENS_K1, focal_px

    rows, cols = np.mgrid[step // 2:height:step, step // 2:width:step]
    px, py = cols + 0.5 - width / 2, rows + 0.5 - height / 2
    r = np.hypot(px, py) / focal_px(width)
    th = r.copy()
    for _ in range(8):  # Newton: invert r = th (1 + k1 th^2)
        th -= (th * (1 + LENS_K1 * th**2) - r) / (1 + 3 * LENS_K1 * th**2)
    phi = np.arctan2(py, px)
    d = np.stack([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.cos(th)], -1).reshape(-1, 3)
    return rows.ravel(), cols.ravel(), d @ _tilt(build, cam).T


def exact_fields(strains, build, cam: str, width: int, height: int):
    """Sphere-traced (s mm, base bool) at the benchmark's pixels for one (S, 3) shape of ``cam``'s tube."""
    from scipy.spatial import cKDTree

    from tipsense.sim.render.exposure import CAMERA_TUBE
    from tipsense.sim.shape import tube_frames

    n_st = int(np.ceil(build.length_mm / 0.05)) + 1
    R, p, _ = tube_frames(np.asarray(strains, float)[None], build, n_st)
    tube = CAMERA_TUBE[cam]
    line, top_R = p[0, tube], R[0, tube, -1]
    s_rest = np.linspace(0, build.length_mm, n_st)
    tree = cKDTree(line)
    N, Y, T = top_R[:, 0], top_R[:, 1], top_R[:, 2]
    (ox, oy), _, roll_deg = build.mount(cam)
    roll = np.radians(roll_deg)
    xc = np.cos(roll) * N - np.sin(roll) * Y
    basis = np.stack([xc, np.cross(-T, xc), -T], 1)
    origin = line[-1] + ox * N + oy * Y
    rows, cols, rays = _lens_rays(width, height, build, cam)
    d = rays @ basis.T
    r_in = build.inner_radius_mm
    t = np.zeros(len(d))
    going = np.arange(len(d))
    for _ in range(MAX_STEPS):
        q = origin + t[going, None] * d[going]
        dist, _ = tree.query(q)
        sdf = np.minimum(r_in - dist, q[:, 2])
        t[going] += np.maximum(sdf, 0)
        going = going[sdf > HIT_MM]
        if not len(going):
            break
    q = origin + t[:, None] * d
    dist, idx = tree.query(q)
    base = q[:, 2] < (r_in - dist) + 1e-3
    # between samples: along the tangent there, in rest length (the tube stretches a little as it bends)
    arc = np.linalg.norm(np.diff(line, axis=0), axis=1).sum() / build.length_mm
    along = np.einsum("ij,ij->i", q - line[idx], R[0, tube, idx, :, 2]) / arc
    s = np.where(base, -(r_in - np.hypot(q[:, 0], q[:, 1] - line[0, 1])), s_rest[idx] + along)
    return rows, cols, s, base


def fidelity(size=(480, 360)) -> list:
    from tipsense.sim.kinematics import draw_build
    from tipsense.sim.render import CameraRenderer, Look, still_shapes
    from tipsense.sim.shape import rest_strains, solve_statics

    build = draw_build(np.random.default_rng(0), "A")
    cases = {"free 23 deg": (23.0, (0, 0, 0), 0.0), "free 47 deg": (47.0, (0, 0, 0), 0.0),
             "push in plane 1.5 N at 23 deg": (23.0, (1.5, 0, 0), 0.0), "push across 2 N at 23 deg": (23.0, (0, 2.0, 0), 0.0),
             "push diagonal 2 N at 40 deg": (40.0, (-1.4, 1.4, 0), 0.0), "contact-like -2.5 N at 55 deg": (55.0, (-2.5, 0, 0), 0.0),
             "twist 80 N mm at 30 deg": (30.0, (0, 0, 0), 80.0)}
    rows_out = []
    for cam in ("cam0", "cam1"):
        with CameraRenderer(build, cam, size, Look()) as ren:
            for name, (bend, force, torque) in cases.items():
                k = solve_statics(rest_strains([bend], build), np.array([force], float), build,
                                  torque=np.array([[0.0, 0.0, torque]]))[0]
                f = ren.fields(still_shapes(k, 0.0, build, cam))
                rows, cols, s, base = exact_fields(k, build, cam, *size)
                fast_s, fast_base = f["s"][rows, cols], f["base"][rows, cols]
                wall = ~base & ~fast_base
                err = np.abs(fast_s - s)[wall]
                # in pixels: the error over how much s changes from one pixel to the next there (the
                # samples are a regular grid, STEP_PX apart); a mm near the lens is many pixels, at the base few
                grid = (len(np.unique(rows)), len(np.unique(cols)))
                g_r, g_c = np.gradient(np.where(base, np.nan, s).reshape(grid))
                mm_per_px = (np.hypot(g_r, g_c).ravel() / STEP_PX)[wall]
                err_px = (err / mm_per_px)[np.isfinite(mm_per_px) & (mm_per_px > 0)]
                rows_out.append({"camera": cam, "shape": name, "median_s_err_mm": round(float(np.median(err)), 4),
                                 "p90_s_err_mm": round(float(np.percentile(err, 90)), 3),
                                 "p90_err_px": round(float(np.percentile(err_px, 90)), 3),
                                 "base_wall_mismatch": round(float(np.mean(base != fast_base)), 4)})
                print(rows_out[-1])
    return rows_out


def base_visible(size=(480, 360)) -> list:
    """How much of the image the base (and a marker disc of radius 6.5 mm on it) takes, by bend, three builds."""
    from tipsense.sim.kinematics import draw_build
    from tipsense.sim.render import CameraRenderer, Look, still_shapes
    from tipsense.sim.shape import rest_strains

    visible = []
    for seed in range(3):
        b = draw_build(np.random.default_rng(seed), "A")
        with CameraRenderer(b, "cam0", size, Look()) as r:
            for bend in range(0, 71, 10):
                f = r.fields(still_shapes(rest_strains([float(bend)], b)[0], 0.0, b, "cam0"))
                marker = f["base"] & (f["s"] < -(b.inner_radius_mm - 6.5))
                visible.append({"build_seed": seed, "bend_deg": bend, "base_pct": round(100 * float(f["base"].mean()), 2),
                                "marker_pct": round(100 * float(marker.mean()), 2)})
    for bend in range(0, 71, 10):
        rs = [x for x in visible if x["bend_deg"] == bend]
        print(f"bend {bend:2d} deg: base {min(x['base_pct'] for x in rs):.1f}-{max(x['base_pct'] for x in rs):.1f} % "
              f"of the image, marker {min(x['marker_pct'] for x in rs):.2f}-{max(x['marker_pct'] for x in rs):.2f} %")
    return visible


def _mean_grey(render, small, repeats: int) -> np.ndarray:
    """TipNet's grey input (``luma_small``, as prepare and the live estimator reduce a frame) of
    ``render()``, averaged over ``repeats`` renders so that sensor noise cancels."""
    from tipsense.prepare.reduce import luma_small

    return np.mean([luma_small(render(), small).astype(np.float32) for _ in range(repeats)], 0)


def _moved(a: np.ndarray, b: np.ndarray, sd: float) -> float:
    """The mean |change| from image a to b, in units of the images' standard deviation."""
    return round(float(np.abs(b - a).mean()) / sd, 4)


def image_change_by_bend(size=(480, 360), step_deg: float = 5.0, top_deg: float = 80.0, repeats: int = 6) -> dict:
    """How much the grey image TipNet reads (``tipsense.preprocess.luma_small``, as prepare and the
    live estimator reduce a frame) changes per step of bend, free finger, build A, default look: the
    mean |change| between frames ``step_deg`` apart, in units of the images' standard deviation,
    each a mean of ``repeats`` renders so that sensor noise cancels; and the same between two such
    means at one bend (the noise floor). Even steps out to the largest bends mean the camera does
    not go blind there: under-reach is not for want of signal."""
    from tipsense.prepare.reduce import luma_size
    from tipsense.sim.kinematics import draw_build
    from tipsense.sim.render import CameraRenderer, Look

    small = luma_size(*size)
    with CameraRenderer(draw_build(np.random.default_rng(0), "A"), "cam0", size, Look()) as ren:
        def grey(bend: float) -> np.ndarray:
            return _mean_grey(lambda: ren.render_rest(bend, 0.0), small, repeats)

        bends = np.arange(0.0, top_deg + step_deg / 2, step_deg)
        images = [grey(float(b)) for b in bends]
        mid = len(bends) // 2  # a second set of renders at one bend against the first
        again = grey(float(bends[mid]))
    sd = float(np.std(np.stack(images)))
    steps = [{"from_deg": float(a), "to_deg": float(b), "mean_abs_change_sd": _moved(images[i], images[i + 1], sd)}
             for i, (a, b) in enumerate(zip(bends[:-1], bends[1:]))]
    floor = _moved(images[mid], again, sd)
    for c in steps:
        print(f"bend {c['from_deg']:2.0f} -> {c['to_deg']:2.0f} deg: TipNet's grey input moves "
              f"{c['mean_abs_change_sd']:.3f} image sd (noise floor {floor:.3f})")
    return {"step_deg": step_deg, "noise_floor_sd": floor, "steps": steps}


def image_change_by_twist(size=(480, 360), bend_deg: float = 30.0, top_deg: float = 5.0, repeats: int = 6) -> dict:
    """The same measure for the tip's twist about its axis, 1 degree a step, at ``bend_deg`` of bend,
    for each camera: is the twist in the pictures at all (issue 26), beside a degree of bend?"""
    from tipsense.prepare.reduce import luma_size
    from tipsense.sim.kinematics import draw_build
    from tipsense.sim.render import CameraRenderer, Look, still_shapes
    from tipsense.sim.shape import rest_strains

    small = luma_size(*size)
    build = draw_build(np.random.default_rng(0), "A")
    rest = rest_strains([bend_deg], build)[0]
    twists = np.arange(0.0, top_deg + 0.5, 1.0)
    out = {"bend_deg": bend_deg, "cameras": {}}
    for cam in ("cam0", "cam1"):
        with CameraRenderer(build, cam, size, Look()) as ren:
            def grey(strains) -> np.ndarray:
                shapes = still_shapes(strains, 0.0, build, cam)
                return _mean_grey(lambda: ren.render(shapes), small, repeats)

            images = [grey(rest + np.array([0.0, 0.0, np.radians(t) / build.length_mm])) for t in twists]
            again = grey(rest)
            bent = grey(rest_strains([bend_deg + 1.0], build)[0])
        sd = float(np.std(np.stack(images)))
        per_deg = [_moved(a, b, sd) for a, b in zip(images[:-1], images[1:])]
        floor, bend_step = _moved(images[0], again, sd), _moved(images[0], bent, sd)
        out["cameras"][cam] = {"per_twist_deg_sd": per_deg, "per_bend_deg_sd": bend_step, "noise_floor_sd": floor}
        print(f"{cam} at {bend_deg:.0f} deg of bend: each degree of twist moves TipNet's grey input "
              f"{min(per_deg):.3f}-{max(per_deg):.3f} image sd, a degree of bend {bend_step:.3f} (noise floor {floor:.3f})")
    return out


def main(size=(480, 360)) -> dict:
    out = {"benchmark": "sim_view_accuracy", "width": size[0], "height": size[1], "cases": fidelity(size),
           "base_visible": base_visible(size), "image_change": image_change_by_bend(size),
           "twist_change": image_change_by_twist(size)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
