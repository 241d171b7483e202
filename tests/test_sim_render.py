"""The twin's pictures: each camera sees its own tube, so the two views agree (mirrored lattices) for
an in-plane bend and part in opposite ways under twist or an out-of-plane bend; the socket turns in
the picture as the tip twists; the lattice shears with the servo, the two tubes in opposite senses;
rolling shutter and motion blur follow the finger's motion over a frame."""

from __future__ import annotations

import numpy as np
import pytest

from tipsense.sim.kinematics import Build
from tipsense.sim.render import CameraRenderer, Look, still_shapes
from tipsense.sim.render.exposure import READOUT_S, take_shapes
from tipsense.sim.shape import rest_strains

# a build with the camera mounted straight and no secondary deformations: its two tubes are mirror images
BUILD = Build("T", y_drift_mm=0.0, twist_deg=0.0, pattern_phase=0.0)
LOOK = Look(ambient=0.3, noise=0.0, flicker=0.0, marker=False)
SIZE = (320, 240)


@pytest.fixture(scope="module")
def cameras():
    rens = {cam: CameraRenderer(BUILD, cam, SIZE, LOOK) for cam in ("cam0", "cam1")}
    yield rens
    for ren in rens.values():
        ren.close()


def _strains(kx=0.0, ky=0.0, kz=0.0):
    k = np.zeros((2, 3))
    k[:] = (kx, ky, kz)
    return k


def _fields(cameras, strains, socket=0.0):
    return {cam: ren.fields(still_shapes(strains, socket, BUILD, cam)) for cam, ren in cameras.items()}


def _base_centre(f):
    rows, cols = np.nonzero(f["base"])
    return np.array([cols.mean(), rows.mean()])


def test_in_plane_bend_gives_both_cameras_the_same_view_with_mirrored_lattices(cameras):
    strains = rest_strains([30.0], BUILD)[0]
    f = _fields(cameras, strains)
    wall = ~f["cam0"]["base"] & ~f["cam1"]["base"]
    assert np.median(np.abs(f["cam0"]["s"] - f["cam1"]["s"])[wall]) < 0.02  # mm along the tube
    assert np.mean(f["cam0"]["base"] != f["cam1"]["base"]) < 0.002
    img = {cam: ren.render(still_shapes(strains, 0.0, BUILD, cam)).astype(float) for cam, ren in cameras.items()}
    # the tubes' lattices are mirror images (one left-, one right-handed): the camera's y axis is the
    # body's -y, so cam1's picture is cam0's turned upside down, and not cam0's as it is
    mirrored = np.abs(img["cam1"] - img["cam0"][::-1])[wall].mean()
    same = np.abs(img["cam1"] - img["cam0"])[wall].mean()
    assert mirrored < 0.25 * same and same > 5, (mirrored, same)


def test_twist_and_out_of_plane_bend_move_the_two_views_in_opposite_ways(cameras):
    straight = _fields(cameras, _strains())
    centre = {cam: _base_centre(f) for cam, f in straight.items()}
    # a twist carries each tube's top (and camera) sideways, the two in opposite directions
    twisted = _fields(cameras, _strains(kz=0.25 / BUILD.length_mm))
    shift = {cam: _base_centre(f)[0] - centre[cam][0] for cam, f in twisted.items()}
    assert shift["cam0"] * shift["cam1"] < 0 and min(abs(v) for v in shift.values()) > 1.0, shift
    # an in-plane bend moves both views alike
    bent = _fields(cameras, _strains(ky=0.2 / BUILD.length_mm))
    shift = {cam: _base_centre(f)[0] - centre[cam][0] for cam, f in bent.items()}
    assert shift["cam0"] * shift["cam1"] > 0 and abs(shift["cam0"] - shift["cam1"]) < 0.1 * abs(shift["cam0"]), shift
    # bending toward -y puts cam0's tube on the inside: shorter, so it sees its socket bigger, and
    # cam1 smaller; the other way round when bent toward +y; in plane both see the same
    def area_gap(f):
        return f["cam0"]["base"].sum() - f["cam1"]["base"].sum()

    toward_minus_y = area_gap(_fields(cameras, _strains(kx=0.2 / BUILD.length_mm)))
    toward_plus_y = area_gap(_fields(cameras, _strains(kx=-0.2 / BUILD.length_mm)))
    in_plane = area_gap(bent)
    assert toward_minus_y > 20 and toward_plus_y < -20 and abs(in_plane) < 5, (toward_minus_y, toward_plus_y, in_plane)


def _socket_turn_in_picture(f):
    """How far the socket top is turned in the picture (rad): the picture angle of each of its pixels
    about their centre, plus (the camera's y is the body's -y) its angle in the socket's own frame."""
    rows, cols = np.nonzero(f["base"])
    ang = np.arctan2(rows - rows.mean(), cols - cols.mean()) + f["angle"][rows, cols]
    return float(np.angle(np.mean(np.exp(1j * ang))))


def test_the_socket_turns_in_the_picture_as_the_tip_twists(cameras):
    straight = _fields(cameras, _strains())
    tau = 0.25  # rad of twist from the base to the top
    twisted = _fields(cameras, _strains(kz=tau / BUILD.length_mm))
    for cam in cameras:
        turn = np.angle(np.exp(1j * (_socket_turn_in_picture(twisted[cam]) - _socket_turn_in_picture(straight[cam]))))
        assert turn == pytest.approx(tau, rel=0.1), (cam, turn)


def test_the_lattice_shears_with_the_servo_in_opposite_senses_and_opens_in_both(cameras):
    strains = _strains()
    rest, turned = _fields(cameras, strains, 0.0), _fields(cameras, strains, 60.0)
    dark = Look(ambient=1.0, noise=0.0, flicker=0.0, marker=False, led_power=0.0)  # only room light through the slits
    for cam in cameras:
        wall = ~rest[cam]["base"]
        s = rest[cam]["s"]
        d_angle = np.angle(np.exp(1j * (turned[cam]["angle"] - rest[cam]["angle"])))
        near_socket = wall & (s > 5) & (s < 15)  # the bottom ring turns with the socket, the top ring not at all
        near_top = wall & (s > 85) & (s < 95)
        sense = 1.0 if cam == "cam0" else -1.0
        assert np.median(d_angle[near_socket]) == pytest.approx(-sense * np.radians(60.0), abs=1e-3)
        assert np.abs(d_angle[near_top]).max() < 1e-4
        with CameraRenderer(BUILD, cam, SIZE, dark) as ren:
            light = [ren.render(still_shapes(strains, a, BUILD, cam)).astype(float)[wall & (s > 25) & (s < 75)].mean()
                     for a in (0.0, 60.0)]
        assert light[1] > light[0] + 5, (cam, light)


def test_rolling_shutter_draws_late_rows_from_the_later_shape_and_motion_blurs_the_picture(cameras):
    ren = cameras["cam0"]
    rate = 6.0  # rad/s of twist: the picture turns fast

    def shape_at(t):
        return (np.repeat(_strains(kz=1.0 / BUILD.length_mm)[None], len(t), 0) * (rate * t)[:, None, None],)

    exposure = 0.02
    frame = take_shapes(shape_at, lambda t: np.zeros_like(t), np.array([0.5]), exposure, BUILD, "cam0", SIZE[0])[0]
    assert frame.blur_taps > 1
    moving = ren.fields(frame)
    h = SIZE[1]
    for rows, when in ((slice(0, h // 8), 0.5 + READOUT_S / 16), (slice(h - h // 8, h), 0.5 + READOUT_S * 15 / 16)):
        early = ren.fields(still_shapes(shape_at(np.array([0.5 + exposure / 2]))[0][0], 0.0, BUILD, "cam0"))
        late = ren.fields(still_shapes(shape_at(np.array([0.5 + READOUT_S + exposure / 2]))[0][0], 0.0, BUILD, "cam0"))
        at = ren.fields(still_shapes(shape_at(np.array([when + exposure / 2]))[0][0], 0.0, BUILD, "cam0"))
        wall = ~moving["base"][rows]

        def err(f):
            return np.median(np.abs(np.angle(np.exp(1j * (f["angle"][rows] - moving["angle"][rows]))))[wall])

        assert err(at) < 0.3 * max(err(early), err(late)), (err(at), err(early), err(late))
    # blurred along the motion: less fine detail than the picture of the finger held at mid-exposure
    blurred = ren.render(frame).astype(float).mean(2)
    sharp = ren.render(still_shapes(shape_at(np.array([0.5 + (READOUT_S + exposure) / 2]))[0][0], 0.0, BUILD, "cam0"))
    sharp = sharp.astype(float).mean(2)
    assert np.abs(np.diff(blurred, axis=1)).mean() < 0.85 * np.abs(np.diff(sharp, axis=1)).mean()
    # a finger held still: the same picture as the still shape, no blur
    still = take_shapes(lambda t: (np.repeat(_strains()[None], len(t), 0),), lambda t: np.zeros_like(t),
                        np.array([0.5]), exposure, BUILD, "cam0", SIZE[0])[0]
    assert still.blur_taps == 1
    np.testing.assert_allclose(ren.render(still).astype(int), ren.render(still_shapes(_strains(), 0.0, BUILD, "cam0")), atol=1)


def test_rolling_shutter_bands_the_lamps_flicker_and_the_flash_across_the_rows(cameras):
    from tipsense.sim.render.exposure import take_shapes as shapes_of

    exposure = 0.004  # short: a 100 Hz flicker is not averaged away
    look = Look(ambient=1.0, noise=0.0, flicker=0.3, marker=False, led_power=0.0, exposure_s=exposure, mains_hz=50.0)
    frame = shapes_of(lambda t: (np.repeat(_strains()[None], len(t), 0),), lambda t: np.zeros_like(t),
                      np.array([1.0]), exposure, BUILD, "cam0", SIZE[0])[0]
    h = SIZE[1]
    with CameraRenderer(BUILD, "cam0", SIZE, look) as ren:
        wall = ~ren.fields(frame)["base"]
        banded = ren.render(frame, at=1.0).astype(float).mean(2)
        flat = ren.render(frame).astype(float).mean(2)  # one flicker factor for the whole frame
        lit = ren.render(frame, at=1.0, flash_on_off=(0.5, 5.0)).astype(float).mean(2)
        # the flash goes off half way through the readout: the rows read before still saw it
        going = ren.render(frame, at=1.0, flash_on_off=(0.5, 1.0 + 0.5 * READOUT_S)).astype(float).mean(2)
    w = 2 * np.pi * 100.0  # lamps flicker at twice the mains frequency
    rows = np.arange(h)
    t0 = READOUT_S * (rows + 0.5) / h
    expected = 1 + 0.3 * (np.sin(w * (1.0 + t0 + exposure)) - np.sin(w * (1.0 + t0))) / (w * exposure)
    ratio = np.array([banded[r][wall[r]].mean() / max(flat[r][wall[r]].mean(), 1e-6) if wall[r].sum() > 20 else np.nan
                      for r in rows])
    ok = np.isfinite(ratio) & (flat.mean(1) > 20)
    assert np.corrcoef(ratio[ok], expected[ok])[0, 1] > 0.9  # the bands follow the flicker at each row's time
    assert np.nanmax(ratio) - np.nanmin(ratio) > 0.2
    top, bottom = slice(0, h // 4), slice(h - h // 4, h)
    assert lit[top].mean() > 200 and lit[bottom].mean() > 200  # the flash lights the whole frame
    assert going[top].mean() > 200 and going[bottom].mean() < 0.5 * lit[bottom].mean()


def test_a_small_pictures_coarser_mesh_sees_what_the_full_size_mesh_sees():
    """A 96x72 picture is drawn from a coarser mesh than a 480x360 one; each of its pixels must still
    see the point of the tube that the same ray sees in the full-size picture (pixel (r, c) at 96 px
    is pixel (5r + 2, 5c + 2) at 480 px), to well under one of its own pixels."""
    strains = _strains(kx=0.9 / BUILD.length_mm, ky=0.3 / BUILD.length_mm, kz=0.1 / BUILD.length_mm)
    shapes = still_shapes(strains, 30.0, BUILD, "cam0")
    with CameraRenderer(BUILD, "cam0", (96, 72), LOOK) as small, CameraRenderer(BUILD, "cam0", (480, 360), LOOK) as full:
        coarse, fine = small.fields(shapes), full.fields(shapes)
    fine_s, fine_base = fine["s"][2::5, 2::5], fine["base"][2::5, 2::5]
    assert np.mean(coarse["base"] != fine_base) < 0.01
    wall = ~coarse["base"] & ~fine_base
    # mm of s from one small pixel to the next, where the wall is seen: the error in those pixels
    g_r, g_c = np.gradient(np.where(fine_base, np.nan, fine_s))
    per_px = np.hypot(g_r, g_c)
    ok = wall & np.isfinite(per_px) & (per_px > 0)
    err_px = np.abs(coarse["s"] - fine_s)[ok] / per_px[ok]
    assert ok.sum() > 3000
    assert np.percentile(err_px, 90) < 0.5, np.percentile(err_px, 90)


def test_each_camera_has_its_own_mounting():
    """Each camera is glued into the top piece on its own: a drawn build tilts, shifts and rolls each
    its own way, and a camera's picture follows its own mounting alone."""
    from dataclasses import replace

    from tipsense.sim.kinematics import draw_build

    drawn = draw_build(np.random.default_rng(0), "A")
    assert drawn.mount("cam0") != drawn.mount("cam1")
    assert drawn.mount("cam0") == (drawn.cam_offset_mm, drawn.cam_tilt_deg, drawn.cam_roll_deg)
    tilted = replace(BUILD, cam1_tilt_deg=(2.0, -1.5), cam1_roll_deg=4.0, cam1_offset_mm=(0.3, -0.2))
    shape = _strains(kx=0.004)
    pictures = {}
    for name, build in (("straight", BUILD), ("tilted", tilted)):
        for cam in ("cam0", "cam1"):
            with CameraRenderer(build, cam, SIZE, LOOK) as ren:
                pictures[name, cam] = ren.render(still_shapes(shape, 0.0, build, cam)).astype(int)
    np.testing.assert_array_equal(pictures["straight", "cam0"], pictures["tilted", "cam0"])
    assert np.abs(pictures["straight", "cam1"] - pictures["tilted", "cam1"]).mean() > 2.0
