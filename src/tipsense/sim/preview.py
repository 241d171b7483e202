"""A grid of simulated camera frames across bend, lighting, wear, marker and load, for a person to judge."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..fsutil import atomic_file
from .kinematics import draw_build
from .loads import Scenario, apply as apply_load
from .renderer import CameraRenderer, Look, view_from_strains
from .shape import N_SEGMENTS, forward_kinematics, load_point, rest_strains
from .study import AMBIENT_COLOURS

BENDS_DEG = (0.0, 15.0, 30.0, 50.0, 70.0)
ROWS = (  # (label, look overrides)
    ("new, dark room, marker", dict(wear=0.0, ambient=0.03, marker=True)),
    ("new, lab lights, no marker", dict(wear=0.0, ambient=0.35, ambient_rgb=AMBIENT_COLOURS["fluorescent"], marker=False)),
    ("worn, daylight, marker", dict(wear=0.9, ambient=0.9, ambient_rgb=AMBIENT_COLOURS["daylight"], marker=True)),
    ("half worn, tungsten, no marker", dict(wear=0.5, ambient=0.6, ambient_rgb=AMBIENT_COLOURS["tungsten"], marker=False)),
)
LOAD_LOOK = dict(wear=0.0, ambient=0.35, ambient_rgb=AMBIENT_COLOURS["fluorescent"], marker=True)


def load_rows(build):
    """(label, scenario) rows: the same servo bends as above under each loaded condition."""
    n = (1.0, 0.0, 0.0)
    fk = forward_kinematics(rest_strains([15.0], build), build)
    depth = float((load_point(fk, np.array([N_SEGMENTS]), np.zeros(3)) @ np.array(n))[0])
    return (
        ("free (same look as the loads below)", Scenario()),
        ("contact: object stops the tip at 15 deg", Scenario("contact", "stop", 15.0, n, depth, N_SEGMENTS)),
        ("payload: 150 g at the tip", Scenario("payload", payload_g=150.0)),
        ("push: 2 N across the bending plane", Scenario("push", pushes=((0.0, 2.0, 0.0, 2.0, 0.0),))),
    )


def preview_grid(*, seed: int = 0, size=(480, 360), cam: str = "cam0") -> np.ndarray:
    """RGB uint8 grid: one row per condition, one column per bend angle (plus the flash at the end)."""
    from PIL import Image, ImageDraw

    build = draw_build(np.random.default_rng(seed), "A")
    w, h = size
    tw, th = w // 2, h // 2
    rows = []
    for r, (label, over) in enumerate(ROWS):
        look = Look(**{"dirt_seed": seed + r, **over})
        ren = CameraRenderer(build, cam, size, look, seed=seed + r)
        tiles = [ren.render_rest(b, 2.2 * b) for b in BENDS_DEG]
        tiles.append(ren.render_rest(15.0, 33.0, flash=1.0 if r % 2 == 0 else 0.5))
        small = []
        for i, t in enumerate(tiles):
            im = Image.fromarray(t).resize((tw, th), Image.BILINEAR)
            d = ImageDraw.Draw(im)
            text = f"bend {BENDS_DEG[i]:.0f} deg" if i < len(BENDS_DEG) else ("flash" if r % 2 == 0 else "flash going off")
            d.text((4, th - 14), text, fill=(255, 255, 0))
            if i == 0:
                d.text((4, 3), label, fill=(255, 255, 0))
            small.append(np.asarray(im))
        rows.append(np.concatenate(small, axis=1))
    look = Look(**{"dirt_seed": seed, **LOAD_LOOK})
    ren = CameraRenderer(build, cam, size, look, seed=seed)
    for label, scenario in load_rows(build):
        bends = np.array(BENDS_DEG)
        strains, *_ = apply_load(scenario, np.full(len(bends), 1.0), bends, build)  # mid-push for push
        views = view_from_strains(strains, build)
        small = []
        for i, b in enumerate(bends):
            im = Image.fromarray(ren.render(views[i], 2.2 * b)).resize((tw, th), Image.BILINEAR)
            d = ImageDraw.Draw(im)
            d.text((4, th - 14), f"servo bend {b:.0f} deg", fill=(255, 255, 0))
            if i == 0:
                d.text((4, 3), label, fill=(255, 255, 0))
            small.append(np.asarray(im))
        small.append(np.zeros_like(small[0]))
        rows.append(np.concatenate(small, axis=1))
    return np.concatenate(rows, axis=0)


def write_preview(out_png, *, seed: int = 0, size=(480, 360)) -> Path:
    """Write the preview grid as a PNG (atomically)."""
    from PIL import Image

    out_png = Path(out_png)
    grid = preview_grid(seed=seed, size=size)
    with atomic_file(out_png) as tmp:
        Image.fromarray(grid).save(tmp, format="PNG", optimize=True)
    return out_png
