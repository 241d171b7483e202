"""What a tip camera sees inside its bent HSA tube, rendered fast enough to record studies.

Geometry: rays are sphere-traced once per build (cached) inside the tube bent as two constant
curvature segments, at a sixth of the output resolution, on a grid of (outer, inner) segment
bends in one plane, over a square that covers the image turned any way; a grid node is traced
when a take first needs it (``ViewGrid``). Each traced ray keeps where it lands on the unrolled
tube (material coordinate along the tube, negative on the base, and the angle around it) and how
much LED light reaches it there.

Per frame the view is built from the actual shape (see ``view_from_strains``): the four grid
nodes around its two segment bends are blended, which moves the landing points continuously
(one shape, never two images cross-faded), the map is turned to the shape's bending direction,
the wall is turned by the twist between each point and the camera, the base by the socket's angle
and the twist, and the result is upsampled and looked up in a material texture (slits, holes,
print layers, wear and dirt, the socket top) prefiltered for the pixel footprint at each place.
Light, room leak through the slits, flicker, flash and sensor noise follow, and a tone curve maps
light to 8-bit RGB.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import numpy as np

from .kinematics import Build
from .shape import N_SEGMENTS, segment_lengths

HFOV_DEG = 110.0  # wide-angle Pi camera lens (horizontal field of view)
LENS_K1 = -0.06  # barrel distortion of the f-theta lens: r = f * th * (1 + k1 th^2)
GRID_DEG = np.arange(-30.0, 70.1, 10.0)  # per-segment bends at which rays are traced (both segments)
MAX_DIVISOR = 6  # rays are traced at up to 1/6 of the output resolution and upsampled
# auxetic lattice, as in the reference photo: many long thin slits per row, slanted a little
N_SLITS_AROUND = 20
ROW_PITCH_MM = 2.2
SLIT_LENGTH_MM = 2.7
SLIT_WIDTH_MM = 0.45
SLIT_SLANT_DEG = 15.0  # from the circumferential direction; mirrored on the other tube
SOLID_END_MM = 13.0  # solid ring at each end of the tube, with a few round holes
LED_D0_MM = 15.0  # LED irradiance falls as 1 / (1 + (d / d0)^2)
LUT_OFFSET = 8192  # see CameraRenderer.__init__
TONE_GAIN = 12.0  # exposure: linear radiance -> sensor signal before the tone curve
ATLAS_SHIFT = 9
ATLAS_COLUMNS = 1 << ATLAS_SHIFT  # texels around the tube (a power of two: render wraps with a bit mask)
N_VIEW = 5  # view vector: outer bend, inner bend (rad, in the bending plane), bending direction, twists


@dataclass(frozen=True)
class Look:
    """Per-session appearance: lighting, wear and camera settings."""

    wear: float = 0.0  # 0 new .. 1 worn out: lower pattern contrast, dirt, clogged slits
    ambient: float = 0.3  # room light leaking through the slits (0 dark room .. 1 bright daylight)
    ambient_rgb: tuple = (1.0, 0.95, 0.85)
    mains_hz: float = 50.0
    flicker: float = 0.15  # relative modulation of room light at twice the mains frequency
    flicker_phase: float = 0.0
    led_power: float = 1.0
    exposure_s: float = 0.02
    noise: float = 0.0004  # sensor read noise, linear units (shows mostly in the shadows after the tone curve)
    marker: bool = True
    dirt_seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


# ----------------------------------------------------------------------------------------- view
def view_from_strains(strains: np.ndarray, build: Build) -> np.ndarray:
    """(N, 5) camera views of (N, S, 3) shapes: outer and inner segment bend (rad) along the bending
    direction, that direction (rad, azimuth in the camera's tube frame, 0 = +x), and the twist (rad)
    over the outer and the inner segment.

    Bends across the bending direction are dropped (the grid holds in-plane shapes only); they are
    the part of an out-of-plane load that does not lie along the summed bend.
    """
    strains = np.asarray(strains, float)
    lengths = segment_lengths(strains, build)
    rest_len = build.length_mm / strains.shape[1]
    outer, inner = strains[:, -1], strains[:, 0]
    # direction the centre line turns toward, in each segment's frame: k x z = (ky, -kx)
    b_out = np.stack([outer[:, 1], -outer[:, 0]], 1) * lengths[:, -1:]
    b_in = np.stack([inner[:, 1], -inner[:, 0]], 1) * lengths[:, :1]
    tw_out, tw_in = outer[:, 2] * rest_len, inner[:, 2] * rest_len
    # the inner segment's frame is turned by the outer segment's twist relative to the camera
    c, s = np.cos(-tw_out), np.sin(-tw_out)
    b_in = np.stack([c * b_in[:, 0] - s * b_in[:, 1], s * b_in[:, 0] + c * b_in[:, 1]], 1)
    total = b_out + b_in
    psi = np.where(np.hypot(total[:, 0], total[:, 1]) > 1e-9, np.arctan2(total[:, 1], total[:, 0]), 0.0)
    u = np.stack([np.cos(psi), np.sin(psi)], 1)
    return np.stack([np.sum(b_out * u, 1), np.sum(b_in * u, 1), psi, tw_out, tw_in], axis=1)


def in_plane_strains(theta_out: float, theta_in: float, build: Build) -> np.ndarray:
    """(S, 3) strains of the in-plane shape whose outer and inner segments bend by the given angles (rad)."""
    rest_len = build.length_mm / N_SEGMENTS
    k = np.zeros((N_SEGMENTS, 3))
    k[:, 1] = np.linspace(theta_in, theta_out, N_SEGMENTS) / rest_len
    # segment_lengths stretches a segment with its bend; the angle is over the stretched length
    k[:, 1] /= segment_lengths(k[None], build)[0] / rest_len
    return k


# -------------------------------------------------------------------------------------- tracing
def _camera_rays(px: np.ndarray, py: np.ndarray, f: float, build: Build) -> np.ndarray:
    """Unit ray directions in the camera frame for pixel offsets (px, py) from the image centre."""
    r = np.hypot(px, py) / f
    th = r.copy()
    for _ in range(6):  # Newton: invert r = th (1 + k1 th^2)
        th -= (th * (1 + LENS_K1 * th**2) - r) / (1 + 3 * LENS_K1 * th**2)
    th = np.minimum(th, np.radians(89.0))  # the square traced around the image reaches past the lens
    phi = np.arctan2(py, px)
    d = np.stack([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.cos(th)], axis=-1)
    tx, ty = np.radians(build.cam_tilt_deg)
    cx, sx, cy, sy = np.cos(tx), np.sin(tx), np.cos(ty), np.sin(ty)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return d.reshape(-1, 3) @ (ry @ rx).T


def _stack3(cols) -> np.ndarray:
    """(N, 3) C-ordered array of three (N,) columns."""
    out = np.empty((len(cols[0]), 3))
    for k in range(3):
        out[:, k] = cols[k]
    return out


def _rodrigues(axis: np.ndarray, angle: np.ndarray, sin=None, cos=None) -> np.ndarray:
    """(N, 3, 3) rotations about unit ``axis`` (3,) by ``angle`` (N,), or by the angles whose sines and
    cosines are given (computed already)."""
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    if sin is None:
        a = np.asarray(angle, float)
        sin, cos = np.sin(a), np.cos(a)
    KK, omc = K @ K, 1 - cos
    out = np.empty((len(sin), 3, 3))
    for i in range(3):  # entry by entry (whole columns), the arithmetic of eye + sin K + (1 - cos) K^2
        for j in range(3):
            out[:, i, j] = (float(i == j) + sin * K[i, j]) + omc * KK[i, j]
    return out


HIT_MM = 2e-3  # a ray has landed once it is this close to the wall or the base
MAX_STEPS = 100  # sphere-tracing steps; a ray still going after them stops where it is
SOLO_STEPS = 15  # steps each tube takes on its own; its slow rays then march with the other tubes'
POOL_CHUNK = 32768  # pooled rays marched together (their per-ray geometry stays in cache)
# the tracer's scalars of a segment (see _Centreline.trace_segs): all of them, or those left when the
# centre line lies in the x-z plane
_KEYS = {(False, True): ("cx", "cy", "cz", "ax", "ay", "az", "w0x", "w0y", "w0z", "w1x", "w1y", "w1z",
                         "px", "py", "pz", "ex", "ey", "ez", "inv_k"),
         (False, False): ("tx", "ty", "tz", "px", "py", "pz", "len"),
         (True, True): ("cx", "cz", "w0x", "w0z", "w1x", "w1z", "px", "pz", "ex", "ez", "inv_k"),
         (True, False): ("tx", "tz", "px", "pz", "len")}


def _distance(segs, qx, qy, qz) -> np.ndarray:
    """Distance from points (component arrays) to the centre line of segments ``segs``: the hot loop of
    the tracer, so written out per component with no frames computed. A segment's scalars are either
    one tube's (floats) or one per point (rows of pooled tubes): the same arithmetic."""
    best, end_d2 = None, None
    for s in segs:
        if s["arc"]:
            rx, ry, rz = qx - s["cx"], qy - s["cy"], qz - s["cz"]
            rb = rx * s["ax"] + ry * s["ay"] + rz * s["az"]
            px, py, pz = rx - rb * s["ax"], ry - rb * s["ay"], rz - rb * s["az"]
            # inside the arc's wedge: past the start and end radii
            inside = (((px * s["w0x"] + py * s["w0y"] + pz * s["w0z"]) >= 0)
                      & ((px * s["w1x"] + py * s["w1y"] + pz * s["w1z"]) >= 0))
            # an arc's start is the previous arc's end: the same point, the same squared distance
            d0 = (qx - s["px"]) ** 2 + (qy - s["py"]) ** 2 + (qz - s["pz"]) ** 2 if end_d2 is None else end_d2
            d1 = end_d2 = (qx - s["ex"]) ** 2 + (qy - s["ey"]) ** 2 + (qz - s["ez"]) ** 2
            d = np.sqrt(np.minimum(d0, d1))
            # hypot is the slowest call here (libm, not SIMD): only the points in the wedge take it
            ins = np.flatnonzero(inside)
            sx, sy, sz, inv_k = px[ins], py[ins], pz[ins], _at(s["inv_k"], ins)
            d[ins] = np.hypot(np.sqrt(sx * sx + sy * sy + sz * sz) - inv_k, rb[ins])
        else:
            rx, ry, rz = qx - s["px"], qy - s["py"], qz - s["pz"]
            sl = np.clip(rx * s["tx"] + ry * s["ty"] + rz * s["tz"], 0.0, s["len"])
            d = np.sqrt((rx - sl * s["tx"]) ** 2 + (ry - sl * s["ty"]) ** 2 + (rz - sl * s["tz"]) ** 2)
            end_d2 = None
        best = d if best is None else np.minimum(best, d)
    return best


def _distance_plane(segs, qx, qy, qz) -> np.ndarray:
    """``_distance`` for a centre line in the x-z plane (the grid's shapes). There every y component of
    the centre line and its frames is exactly 0 and an arc's binormal exactly (0, +-1, 0), so the terms
    they multiply are exact zeros, and dropping them leaves ``_distance``'s result bit for bit (x + 0
    is x, (y - 0)^2 is y^2, hypot ignores the sign of rb = +-y; a zero's sign is only squared or
    compared with >= 0). About half the arithmetic of the general case."""
    qy2 = qy * qy
    best, end_d2 = None, None
    for s in segs:
        if s["arc"]:
            rx, rz = qx - s["cx"], qz - s["cz"]
            inside = ((rx * s["w0x"] + rz * s["w0z"]) >= 0) & ((rx * s["w1x"] + rz * s["w1z"]) >= 0)
            d0 = ((qx - s["px"]) ** 2 + qy2) + (qz - s["pz"]) ** 2 if end_d2 is None else end_d2
            d1 = end_d2 = ((qx - s["ex"]) ** 2 + qy2) + (qz - s["ez"]) ** 2
            d = np.sqrt(np.minimum(d0, d1))
            ins = np.flatnonzero(inside)
            sx, sz = rx[ins], rz[ins]
            d[ins] = np.hypot(np.sqrt(sx * sx + sz * sz) - _at(s["inv_k"], ins), qy[ins])
        else:
            rx, rz = qx - s["px"], qz - s["pz"]
            sl = np.clip(rx * s["tx"] + rz * s["tz"], 0.0, s["len"])
            d = np.sqrt(((rx - sl * s["tx"]) ** 2 + qy2) + (rz - sl * s["tz"]) ** 2)
            end_d2 = None
        best = d if best is None else np.minimum(best, d)
    return best


def _at(x, idx):
    """A segment scalar at some points: a tube's float as it is, a pooled row taken there."""
    return x if np.ndim(x) == 0 else x[idx]


class _Centreline:
    """The tube's centre line for bending-only strains: constant-curvature arcs from the base."""

    def __init__(self, strains: np.ndarray, build: Build):
        k = np.array(strains, float)
        k[:, 2] = 0.0  # twist does not move a round tube's wall; it turns the texture (see render)
        self.lengths = segment_lengths(k[None], build)[0]
        self.rest_len = build.length_mm / len(k)
        self.segs = []
        R, p, s0 = np.eye(3), np.zeros(3), 0.0
        for ki, li in zip(k, self.lengths):
            kappa = float(np.hypot(ki[0], ki[1]))
            seg = {"R": R, "p": p, "kappa": kappa, "len": li, "s0": s0}
            if kappa > 1e-7:
                axis = R @ np.array([ki[0], ki[1], 0.0]) / kappa  # binormal
                seg["axis"] = axis
                seg["u0"] = -(R @ np.array([ki[1], -ki[0], 0.0]) / kappa)  # centre -> start point
                seg["c"] = p - seg["u0"] / kappa
                Rend = _rodrigues(axis, np.array([kappa * li]))[0] @ R
                pend = seg["c"] + (np.cos(kappa * li) * seg["u0"] + np.sin(kappa * li) * (R[:, 2])) / kappa
            else:
                Rend, pend = R, p + R[:, 2] * li
            seg["end"] = pend
            if kappa > 1e-7:
                seg["w0"] = np.cross(seg["axis"], seg["u0"])  # the start tangent
                seg["w1"] = np.cross((pend - seg["c"]) * kappa, seg["axis"])  # minus the end tangent
            self.segs.append(seg)
            R, p, s0 = Rend, pend, s0 + li
        self.top_R, self.top_p = R, p
        # what the tracer reads, as floats (see _KEYS): an arc's centre, binormal, wedge normals, start,
        # end and radius; a straight segment's tangent, start and length
        self.trace_segs = []
        for seg in self.segs:
            arc = seg["kappa"] > 1e-7
            vec = {"c": "c", "a": "axis", "w0": "w0", "w1": "w1", "p": "p", "e": "end"} if arc else \
                {"t": None, "p": "p"}
            s = {"arc": arc, "len": float(seg["len"])}
            for short, key in vec.items():
                v = seg["R"][:, 2] if key is None else seg[key]
                s.update({short + "xyz"[i]: float(v[i]) for i in range(3)})
            if arc:
                s["inv_k"] = 1 / seg["kappa"]
            self.trace_segs.append(s)
        # in the x-z plane (every grid shape): the y components are exact zeros and each binormal is
        # exactly (0, +-1, 0), which is what _distance_plane relies on; checked, not assumed
        zeros = {True: ("cy", "ax", "az", "w0y", "w1y", "py", "ey"), False: ("ty", "py")}
        self.planar = all(s[k] == 0 for s in self.trace_segs for k in zeros[s["arc"]]) and \
            all(abs(s["ay"]) == 1 for s in self.trace_segs if s["arc"])
        self.kinds = (self.planar,) + tuple(s["arc"] for s in self.trace_segs)  # shapes that pool together

    def distance(self, qx, qy, qz) -> np.ndarray:
        """Distance from points (component arrays) to the centre line."""
        return (_distance_plane if self.planar else _distance)(self.trace_segs, qx, qy, qz)

    def columns(self) -> np.ndarray:
        """The tracer's scalars as one column, in the rows ``_seg_rows`` reads back (for pooling)."""
        return np.array([s[k] for s in self.trace_segs for k in _KEYS[self.planar, s["arc"]]])

    def closest(self, q: np.ndarray):
        """Distance to the centre line, the material coordinate v (mm of unstretched tube) and the frame
        axes x, y (N, 3) at the closest point, for points q (N, 3).

        Written per component: numpy's (N, 3) broadcasts run an inner loop of 3 and cost several times
        the same arithmetic on whole columns. The dot products stay BLAS calls on (N, 3) arrays, as
        they were (a hand-written sum rounds differently)."""
        n, cand = len(q), []
        qc = [q[:, k] for k in range(3)]
        for i, seg in enumerate(self.segs):
            R = seg["R"]
            if seg["kappa"] > 1e-7:
                kap, c, ax = seg["kappa"], seg["c"], seg["axis"]
                r = _stack3([qc[k] - c[k] for k in range(3)])
                rb = r @ ax
                rp = _stack3([r[:, k] - rb * ax[k] for k in range(3)])
                phi = np.arctan2(rp @ R[:, 2], rp @ seg["u0"])
                phi_c = np.clip(phi, 0.0, kap * seg["len"])
                far = (phi < 0) & (phi < -(2 * np.pi - kap * seg["len"]) / 2)  # nearer the end across the gap
                phi_c = np.where(far, kap * seg["len"], phi_c)
                cos, sin = np.cos(phi_c), np.sin(phi_c)
                pt = [c[k] + (cos * seg["u0"][k] + sin * R[k, 2]) / kap for k in range(3)]
                s_loc = phi_c / kap
            else:
                s_loc = np.clip(_stack3([qc[k] - seg["p"][k] for k in range(3)]) @ R[:, 2], 0.0, seg["len"])
                pt = [seg["p"][k] + s_loc * R[k, 2] for k in range(3)]
                cos = sin = None
            dq = [qc[k] - pt[k] for k in range(3)]
            d = np.sqrt(dq[0] * dq[0] + dq[1] * dq[1] + dq[2] * dq[2])  # np.linalg.norm's sum, in its order
            v = i * self.rest_len + s_loc / (seg["len"] / self.rest_len)
            cand.append((d, v, pt, cos, sin))
        # the nearest segment of each point: a later one where it is strictly nearer
        win, best = np.zeros(n, int), cand[0][0]
        for i, (d, *_) in enumerate(cand[1:], 1):
            take = d < best
            win[take], best = i, np.where(take, d, best)
        v, pt, ax, ay = np.empty(n), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        for i, (seg, (d, v_i, pt_i, cos, sin)) in enumerate(zip(self.segs, cand)):
            at = np.flatnonzero(win == i)
            v[at] = v_i[at]
            for k in range(3):
                pt[at, k] = pt_i[k][at]
            if cos is None:
                ax[at], ay[at] = seg["R"][:, 0], seg["R"][:, 1]
            else:  # the frame only where this segment is the nearest (the matrices are most of the cost)
                Rot = _rodrigues(seg["axis"], None, sin[at], cos[at]) @ seg["R"]
                ax[at], ay[at] = Rot[:, :, 0], Rot[:, :, 1]
        return best, v, ax, ay, pt


def _camera_pose(cl: _Centreline, build: Build):
    """Camera axes (columns, in the tube's base frame) and position: on the top of the tube, looking down it."""
    T, N, Y = cl.top_R[:, 2], cl.top_R[:, 0], cl.top_R[:, 1]
    roll = np.radians(build.cam_roll_deg)
    xc = np.cos(roll) * N + np.sin(roll) * (-Y)
    yc = np.cross(-T, xc)
    ox, oy = build.cam_offset_mm
    return np.stack([xc, yc, -T], axis=1), cl.top_p + ox * N + oy * Y


def _seg_rows(kinds: tuple, G: np.ndarray) -> list:
    """Segments for ``_distance`` (``kinds[0]``: ``_distance_plane``) whose scalars are rows of G, one
    column per ray (``_Centreline.columns``)."""
    segs, r = [], 0
    for arc in kinds[1:]:
        keys = _KEYS[kinds[0], arc]
        segs.append({"arc": arc, **{k: G[r + i] for i, k in enumerate(keys)}})
        r += len(keys)
    return segs


def _march(S: np.ndarray, ids: np.ndarray, geometry, r_in: float, steps: int, t_hit: np.ndarray):
    """``steps`` sphere-tracing steps of the rays in S (rows: distance so far, direction x, y, z, then
    whatever ``geometry(S)`` reads: it returns the camera position and the distance to the centre line
    as a function). A ray that lands leaves its distance in t_hit[id]; returns S and the ids of the
    rays still going."""
    p0, dist = geometry(S)
    for _ in range(steps):
        ta = S[0]
        qx, qy, qz = p0[0] + ta * S[1], p0[1] + ta * S[2], p0[2] + ta * S[3]
        sdf = np.minimum(r_in - dist(qx, qy, qz), qz)
        go = sdf > HIT_MM
        if not go.all():
            stop = np.flatnonzero(~go)
            t_hit[ids[stop]] = ta[stop]
            keep = np.flatnonzero(go)
            S, ids, sdf = S[:, keep], ids[keep], sdf[keep]
            p0, dist = geometry(S)
        if not len(ids):
            break
        S[0] += sdf
    return S, ids


def _trace_t(cls: list, poses: list, rays_cam: np.ndarray, r_in: float) -> np.ndarray:
    """(K, N) distances to where rays (N, 3) (camera frame) land in each of K tubes (centre lines and
    camera poses): sphere tracing, ``MAX_STEPS`` steps at most.

    Each tube takes its first steps alone, with its geometry as floats. The few slow (grazing) rays
    left of all tubes then march together, with their tube's geometry one value per ray, so that the
    long tail of steps costs a few hundred numpy calls in all instead of a few hundred per tube. A ray
    sees the same arithmetic either way: the distances do not depend on the pooling."""
    n = len(rays_cam)
    t_hit = np.zeros(len(cls) * n)
    pools: dict = {}
    for k, (cl, (basis, p0)) in enumerate(zip(cls, poses)):
        # every ray starts at the camera: the first step is one distance, the same for all of them
        q0 = [np.array([c]) for c in p0]
        sdf0 = float(np.minimum(r_in - cl.distance(*q0), q0[2])[0])
        if not sdf0 > HIT_MM:
            continue  # all land where they start (t_hit is 0)
        S = np.empty((4, n))
        S[0] = sdf0
        S[1:] = (rays_cam @ basis.T).T
        S, ids = _march(S, np.arange(k * n, (k + 1) * n), lambda S, p0=p0, cl=cl: (p0, cl.distance), r_in,
                        SOLO_STEPS - 1, t_hit)
        if len(ids):
            geo = np.concatenate([p0, cl.columns()])
            pools.setdefault(cl.kinds, []).append((S, ids, geo))
    for kinds, parts in pools.items():
        S = np.concatenate([np.concatenate([s, np.repeat(geo[:, None], s.shape[1], 1)]) for s, _, geo in parts], 1)
        ids = np.concatenate([i for _, i, _ in parts])
        dist = _distance_plane if kinds[0] else _distance

        def geometry(S, dist=dist, kinds=kinds):  # rows 4-6: the camera position, then the segments
            return S[4:7], functools.partial(dist, _seg_rows(kinds, S[7:]))

        for a in range(0, len(ids), POOL_CHUNK):
            S_c, ids_c = _march(S[:, a : a + POOL_CHUNK].copy(), ids[a : a + POOL_CHUNK], geometry, r_in,
                                MAX_STEPS - SOLO_STEPS, t_hit)
            t_hit[ids_c] = S_c[0]  # still going after the last step: they stop where they are
    return t_hit.reshape(len(cls), n)


def _fields(cl: "_Centreline", basis: np.ndarray, p0: np.ndarray, rays_cam: np.ndarray, t: np.ndarray,
            r_in: float) -> np.ndarray:
    """(5, N) fields (see ``trace_fields``) where rays (camera frame) land at distances t."""
    d = rays_cam @ basis.T
    q = _stack3([p0[k] + t * d[:, k] for k in range(3)])  # per column: see _Centreline.closest
    dist, v, ax, ay, pt = cl.closest(q)
    on_base = q[:, 2] < (r_in - dist) + 1e-3
    rel = q - pt
    alpha = np.arctan2(np.einsum("ij,ij->i", rel, ay), np.einsum("ij,ij->i", rel, ax))
    base = np.flatnonzero(on_base)  # a few rays: their angle and radius on the base only
    alpha[base] = np.arctan2(q[base, 1], q[base, 0])
    v[base] = -(r_in - np.hypot(q[base, 0], q[base, 1]))
    span = np.maximum(dist, 1e-9)
    normal = _stack3([rel[:, k] / span for k in range(3)])
    normal[base] = (0.0, 0.0, 1.0)
    cos_inc = np.abs(np.einsum("ij,ij->i", normal, d))
    light = (0.25 + 0.75 * cos_inc) / (1 + (t / LED_D0_MM) ** 2)
    return np.stack([v, np.cos(alpha), np.sin(alpha), light, on_base.astype(float)])


def _trace_shapes(shapes, build: Build, rays_cam: np.ndarray):
    """(5, N) fields (see ``trace_fields``) for each (S, 3) shape, yielded in order."""
    cls = [_Centreline(k, build) for k in shapes]
    poses = [_camera_pose(cl, build) for cl in cls]
    t = _trace_t(cls, poses, rays_cam, build.inner_radius_mm)
    for k, (cl, (basis, p0)) in enumerate(zip(cls, poses)):
        yield _fields(cl, basis, p0, rays_cam, t[k], build.inner_radius_mm)


def trace_fields(strains: np.ndarray, build: Build, rays_cam: np.ndarray) -> np.ndarray:
    """Sphere-trace rays (camera frame) in the tube of the given (S, 3) shape: (5, N) fields
    v (material mm along the tube; on the base, minus the distance from the rim), cos and sin of the
    angle around the tube (0 toward the frame's +x, pi/2 toward +y; continuous onto the base), and
    the LED light reaching the hit point (incidence and distance falloff), and 1 where it is the base."""
    return next(_trace_shapes([strains], build, rays_cam))


def _divisor(width: int, height: int) -> int:
    for f in (MAX_DIVISOR, 4, 3, 2, 1):
        if width % f == 0 and height % f == 0 and width // f >= 8 and height // f >= 6:
            return f
    return 1


def _focal(width: int) -> float:
    return (width / 2) / np.radians(HFOV_DEG / 2)


def grid_nodes(th_out: float, th_in: float) -> list:
    """The grid nodes a view of outer and inner bends (rad) blends: [(weight > 0, (i, j)), ...]."""
    g = np.radians(GRID_DEG)
    fi = np.interp(th_out, g, np.arange(len(g)))
    fj = np.interp(th_in, g, np.arange(len(g)))
    i0, j0 = min(int(fi), len(g) - 2), min(int(fj), len(g) - 2)
    wi, wj = fi - i0, fj - j0
    return [(wk, ij) for wk, ij in zip([(1 - wi) * (1 - wj), (1 - wi) * wj, wi * (1 - wj), wi * wj],
                                       [(i0, j0), (i0, j0 + 1), (i0 + 1, j0), (i0 + 1, j0 + 1)]) if wk > 0]


class ViewGrid:
    """Traced fields of one build's grid of (outer, inner) segment bends at one image size, on the
    square that covers the image at any turn; shared by both cameras (their tubes bend alike).

    A node is traced the first time something needs it (``need``): a take that stays in part of the
    grid (a sweep without big loads visits a band of it) pays for that part only, and the nodes a
    renderer is told about up front are traced together (see ``_trace_t``). A node's fields do not
    depend on when, or with which other nodes, it was traced."""

    def __init__(self, build: Build, width: int, height: int):
        self.build = build
        f_div = _divisor(width, height)
        self.side = side = int(np.ceil(np.hypot(width, height) / f_div)) + 2
        c = (np.arange(side) + 0.5 - side / 2) * f_div
        px, py = np.meshgrid(c, c)
        self.rays = _camera_rays(px, py, _focal(width), build)
        n = len(GRID_DEG)
        self.fields = np.zeros((n, n, 5, side, side), np.float32)  # (G, G, 5, D, D); zeros until traced
        self.traced = np.zeros((n, n), bool)

    def need(self, nodes) -> None:
        """Trace the nodes (i, j) among ``nodes`` not traced yet, together."""
        todo = sorted({(int(i), int(j)) for i, j in nodes if not self.traced[i, j]})
        if not todo:
            return
        g = np.radians(GRID_DEG)
        shapes = [in_plane_strains(g[i], g[j], self.build) for i, j in todo]
        for (i, j), fields in zip(todo, _trace_shapes(shapes, self.build, self.rays)):
            self.fields[i, j] = fields.reshape(5, self.side, self.side)
            self.traced[i, j] = True


@functools.lru_cache(maxsize=8)
def _view_grid(build: Build, width: int, height: int) -> ViewGrid:
    return ViewGrid(build, width, height)


def view_grid(build: Build, width: int, height: int) -> np.ndarray:
    """(G, G, 5, D, D) float32 traced fields of every node of the build's grid (see ``ViewGrid``)."""
    grid = _view_grid(build, width, height)
    grid.need(np.argwhere(~grid.traced))
    return grid.fields


# -------------------------------------------------------------------------------------- texture
def _smooth_mask(sd, fw):
    return np.clip(0.5 - sd / fw, 0.0, 1.0)


def _footprint(v: np.ndarray, build: Build, width: int) -> np.ndarray:
    """Pixel footprint (mm) on the wall at material coordinate v, seen from the camera of the straight tube."""
    r_in = build.inner_radius_mm
    dist2 = (build.length_mm - v) ** 2 + r_in**2
    wall = dist2 / (_focal(width) * r_in)  # grazing: footprint grows with the square of the distance
    base = np.sqrt(build.length_mm**2 + np.maximum(v, -r_in) ** 2) / _focal(width)
    return np.where(v < 0, base, wall)


def _atlas_rows(build: Build, width: int) -> np.ndarray:
    """Material coordinates of the texture's rows: finer where the camera sees the wall up close."""
    v, rows = -build.inner_radius_mm, []
    while v < build.length_mm:
        rows.append(v)
        v += float(np.clip((0.4 if v < 0 else 0.7) * _footprint(np.array(v), build, width), 0.05, 0.5))
    return np.array(rows + [build.length_mm])


def _slit_distance(u, v, hand: float, r_in: float):
    """Signed distance (mm) to the nearest slit of the staggered, slanted lattice (negative inside);
    u, v in mm on the unrolled tube."""
    pu = 2 * np.pi * r_in / N_SLITS_AROUND
    b = np.radians(SLIT_SLANT_DEG) * hand
    half = (SLIT_LENGTH_MM - SLIT_WIDTH_MM) / 2
    best = np.full(u.shape, np.inf)
    row0 = np.floor(v / ROW_PITCH_MM)
    for dr in (-1, 0, 1):  # long slits reach into the neighbouring cells
        row = row0 + dr
        shift = (row % 2) * pu / 2
        dv = v - (row + 0.5) * ROW_PITCH_MM
        cell = np.round((u - shift) / pu)
        for dc in (-1, 0, 1):
            du = u - shift - (cell + dc) * pu
            a_ = du * np.cos(b) + dv * np.sin(b)
            b_ = -du * np.sin(b) + dv * np.cos(b)
            sd = np.hypot(np.maximum(np.abs(a_) - half, 0), b_) - SLIT_WIDTH_MM / 2
            best = np.minimum(best, sd)
    return best


@functools.lru_cache(maxsize=8)
def _wall_geometry(build: Build, cam: str, width: int):
    """Per build, camera and image width: atlas rows (mm), slit/hole openness prefiltered for the pixel
    footprint, and the material grid (v, alpha) it is sampled on."""
    r_in = build.inner_radius_mm
    rows = _atlas_rows(build, width)
    alpha = (np.arange(ATLAS_COLUMNS) + 0.5) * 2 * np.pi / ATLAS_COLUMNS
    v, a = np.meshgrid(rows, alpha, indexing="ij")
    fw = np.broadcast_to(np.clip(_footprint(rows, build, width), 0.03, 6.0)[:, None], v.shape)
    hand = -1.0 if cam == "cam0" else 1.0  # the two tubes are printed with mirrored handedness
    u = (a + build.pattern_phase) * r_in
    L = build.length_mm
    middle = (v > SOLID_END_MM) & (v < L - SOLID_END_MM)
    # the strip depends on the angle alone: worked out per column
    strip = np.broadcast_to(np.abs(np.angle(np.exp(1j * alpha))) * r_in < 3.0, v.shape)  # constraint strip on the inner side
    pu = 2 * np.pi * r_in / N_SLITS_AROUND
    fade = np.clip((fw - SLIT_WIDTH_MM) / (2 * SLIT_WIDTH_MM), 0, 1)  # far away: the average, no moire
    # the slits' distance field is the costly part: only rows that show slits need it (in the middle,
    # not faded all the way to the average: there the openness times 1 - fade = 0 is exactly 0)
    lattice = (rows > SOLID_END_MM) & (rows < L - SOLID_END_MM) & (fade[:, 0] < 1)
    sd = np.zeros(v.shape)
    sd[lattice] = _slit_distance(u[lattice], v[lattice], hand, r_in)
    slit = np.where(middle & ~strip, _smooth_mask(sd, fw), 0.0)
    coverage = (SLIT_LENGTH_MM * SLIT_WIDTH_MM) / (pu * ROW_PITCH_MM)
    slit = slit * (1 - fade) + np.where(middle & ~strip, coverage, 0.0) * fade
    hu = 2 * np.pi * r_in / 6  # solid ends: a few round holes
    for vc in (SOLID_END_MM / 2, L - SOLID_END_MM / 2):
        # a hole's mask is exactly 0 where its distance is past half the footprint (at most 3 mm): only
        # rows within its radius (1.5 mm) plus that, and a margin, are worked out
        near = np.abs(rows - vc) < 1.5 + 3.0 + 0.5
        hd = np.hypot(np.mod(u[near] + hu / 2 * (vc > L / 2), hu) - hu / 2, v[near] - vc) - 1.5
        slit[near] = np.maximum(slit[near], _smooth_mask(hd, fw[near]))
    slit = np.where(v < 0, 0.0, slit)
    return rows, v, a, fw, slit


def _digit_mask(digit: str, size_px: int = 48) -> np.ndarray:
    """A hand-painted digit as a float mask (PIL's built-in font, scaled up)."""
    from PIL import Image, ImageDraw, ImageFont

    im = Image.new("L", (16, 16), 0)
    ImageDraw.Draw(im).text((4, 2), digit, fill=255, font=ImageFont.load_default())
    return np.asarray(im.resize((size_px, size_px), Image.BILINEAR), np.float32) / 255


def _socket_albedo(x: np.ndarray, y: np.ndarray, cam: str, look: Look) -> np.ndarray:
    """Albedo of the socket top at (x, y) mm in the socket's own (turning) frame."""
    r = np.hypot(x, y)
    alb = np.full(r.shape, 0.10)
    alb[(r > 3.5) & (r < 5.5)] = 0.2  # boss around the socket's shaft
    alb[(np.abs(y) < 0.9) & (x > 5.5) & (x < 9.5)] = 0.025  # slot: shows the socket's rotation
    for sy in (-7.0, 7.0):
        alb[np.hypot(x, y - sy) < 1.3] = 0.02  # screw holes
    # outside the marker's disc: a hole ringed in white paint and the socket's number, as on the rig
    ring = np.abs(np.hypot(x + 8.0, y) - 1.3) < 0.35
    alb[ring] = 0.75
    alb[np.hypot(x + 8.0, y) < 0.9] = 0.02
    digit = _digit_mask("1" if cam == "cam0" else "2")
    n, size, cx, cy = digit.shape[0], 3.6, 3.2, -7.6
    gx = np.clip(((x - cx) / size + 0.5) * n, 0, n - 1).astype(int)
    gy = np.clip(((y - cy) / size + 0.5) * n, 0, n - 1).astype(int)
    inside = (np.abs(x - cx) < size / 2) & (np.abs(y - cy) < size / 2)
    alb = np.where(inside, np.maximum(alb, 0.75 * digit[n - 1 - gy, gx]), alb)
    if look.marker:
        alb[r < 6.5] = 0.9  # white cardboard disc (covers the shaft, not the digit or the ring)
    return alb * (1 - 0.3 * look.wear) + 0.05 * look.wear


def material_atlas(build: Build, cam: str, width: int, look: Look):
    """(rows mm, complex64 texture (R, C)): real part = LED-lit albedo (wall or socket), imaginary part =
    room light leaking in (through slits, the glowing thin resin, a little onto the base)."""
    rows, v, a, fw, slit = _wall_geometry(build, cam, width)
    rng = np.random.default_rng(look.dirt_seed)
    dirt = np.zeros_like(v)
    for _ in range(4 if look.wear > 0.02 else 0):  # blotchy dirt: a few random plane waves on the unrolled tube
        k = rng.integers(1, 6)
        fv = rng.uniform(0.03, 0.15)
        dirt += np.cos(k * a + 2 * np.pi * fv * v + rng.uniform(0, 2 * np.pi))
    dirt = np.clip(dirt / 3, 0, 1) ** 2
    # what depends on v alone or on the angle alone is worked out on one column or one row of the
    # (R, C) grid and broadcast: the same numbers at a fraction of the cost
    v1, a1, fw1 = v[:, :1], a[:1], fw[:, :1]
    albedo = 0.02 + 0.02 * look.wear + 0.05 * look.wear * dirt
    albedo = albedo * (1 + 0.12 * np.cos(2 * np.pi * v1 / 0.5) * (1 - np.clip(fw1 / 0.4, 0, 1)))  # print layers
    slit = slit * (1 - 0.45 * look.wear * (0.5 + dirt))  # dirt and debris clog the slits
    near_tip = np.exp(-np.clip(build.length_mm - v1, 0, None) / 10.0)
    ripple = 1 + 0.35 * np.cos(6 * (a1 - 0.3)) * near_tip  # six LEDs around the lens
    wall = albedo * (1 - slit) * ripple
    leak = slit + 0.015 * (1 - slit)  # the thin resin glows a little in room light
    base = v < 0
    r = np.maximum(build.inner_radius_mm + v[base], 0.0)
    sock = _socket_albedo(r * np.cos(a[base]), r * np.sin(a[base]), cam, look)
    wall[base] = sock
    leak[base] = 0.01
    return rows, (wall + 1j * leak).astype(np.complex64)


# ------------------------------------------------------------------------------------ rendering
def _wrap(d: np.ndarray, period: float) -> np.ndarray:
    return d - np.float32(period) * np.round(d / np.float32(period))


def _upsample_axis(m: np.ndarray, f: int, axis: int, angle: int | None, period: float) -> np.ndarray:
    """Pixel-centre aligned linear upsampling by an integer factor along ``axis`` (1 or 2) of a (C, h, w)
    stack, edges clamped; channel ``angle`` is periodic (``period``) and steps across the wrap the short way."""
    n = m.shape[axis]
    first, last = np.take(m, [0], axis=axis), np.take(m, [n - 1], axis=axis)
    pad = np.concatenate([first, m, last], axis=axis)
    diff = np.diff(pad, axis=axis)
    if angle is not None:
        diff[angle] = _wrap(diff[angle], period)
    shape = list(m.shape)
    shape.insert(axis + 1, f)
    out = np.empty(shape, np.float32)
    sl = [slice(None)] * 3
    for a in range(f):
        pos = (a + 0.5) / f - 0.5
        lo, wt = (0, pos + 1) if pos < 0 else (1, pos)
        sl[axis] = slice(lo, lo + n)
        dst = [slice(None)] * 4
        dst[axis + 1] = a
        np.multiply(diff[tuple(sl)], np.float32(wt), out=out[tuple(dst)])
        out[tuple(dst)] += pad[tuple(sl)]
    shape = list(m.shape)
    shape[axis] *= f
    return out.reshape(shape)


def upsample(m: np.ndarray, f: int, angle: int | None = None, period: float = 2 * np.pi) -> np.ndarray:
    """(C, h, w) -> (C, h f, w f) bilinear; columns first on the small map, then whole rows (the
    contiguous, cheap direction). Channel ``angle`` (of ``period``) is interpolated across the wrap."""
    if f == 1:
        return m
    return _upsample_axis(_upsample_axis(m, f, 2, angle, period), f, 1, angle, period)


class CameraRenderer:
    """Renders frames of one tip camera for one session (build, camera, size, look are fixed)."""

    def __init__(self, build: Build, cam: str, size: tuple[int, int], look: Look, seed: int = 0, views=None):
        """``views`` (optional, (N, 5) as ``view_from_strains``): what the take will render, so that the
        build's grid nodes it needs are traced here; any other node is traced when a frame first needs it."""
        self.build, self.cam, self.look = build, cam, look
        self.width, self.height = w, h = size
        self._grid = _view_grid(build, w, h)
        if views is not None:  # the take's views: trace the grid nodes they blend now, together
            self._grid.need({ij for v in np.asarray(views, float).reshape(-1, N_VIEW)
                             for _, ij in grid_nodes(v[0], v[1])})
        self.grid = self._grid.fields  # (G, G, 5, D, D), filled in as nodes are traced
        self.f_div = _divisor(w, h)
        self.lw, self.lh = w // self.f_div, h // self.f_div
        side = self.grid.shape[-1]
        xs = (np.arange(self.lw) + 0.5) * self.f_div - w / 2
        ys = (np.arange(self.lh) + 0.5) * self.f_div - h / 2
        self._px, self._py = (a.astype(np.float32).ravel() for a in np.meshgrid(xs, ys))
        self._side = side
        self.rows, atlas = material_atlas(build, cam, w, look)
        self._atlas = atlas.ravel()
        self._n_rows = len(self.rows)
        f = _focal(w)
        yy, xx = np.mgrid[0:h, 0:w]
        r = np.hypot(xx + 0.5 - w / 2, yy + 0.5 - h / 2) / f
        self._vignette = (np.cos(np.clip(r, 0, 1.45)) ** 2).astype(np.float32).ravel()
        rng = np.random.default_rng(seed)
        # the tone LUT takes every uint16: signal s sits at s + LUT_OFFSET, so negative noise and bright
        # flashes need no clipping pass (the LUT clamps at both ends)
        # drawn a plane at a time: the same stream as one (12, 3, h w) draw, in a small part of the memory
        # (a fresh process pays for every new page of the temporaries)
        self._noise = np.empty((12, 3, h * w), np.float32)
        for k in range(len(self._noise)):
            plane = rng.normal(0, look.noise, (3, h * w))
            plane *= 4095 / 4
            plane += LUT_OFFSET
            self._noise[k] = plane
        self._rng = rng
        x = np.clip((np.arange(65536) - LUT_OFFSET) / 4095 * 4, 0, 4)
        y = 1 - np.exp(-x * TONE_GAIN)  # soft highlight roll-off, then the sRGB curve of the ISP
        y = np.where(y <= 0.0031308, 12.92 * y, 1.055 * y ** (1 / 2.4) - 0.055)
        self._lut = np.round(255 * y).astype(np.uint8)
        self._lut_scale = 4095 / 4
        lyy, lxx = np.mgrid[0 : self.lh, 0 : self.lw]
        lr = np.hypot((lxx + 0.5) * self.f_div - w / 2, (lyy + 0.5) * self.f_div - h / 2) / f
        self._wall_gain_low = ((np.cos(np.clip(lr, 0, 1.45)) ** 2) * self._lut_scale * look.led_power).astype(np.float32)
        self._socket_sign = 1.0 if cam == "cam0" else -1.0  # the sockets counter-rotate
        self._buf = np.empty((3, h * w), np.float32)

    def low_res_fields(self, view) -> np.ndarray:
        """(3, lh, lw) fields at the traced resolution: v, the material angle around the tube (before the
        socket's turn) and the LED light."""
        th_out, th_in, psi = float(view[0]), float(view[1]), float(view[2])
        # turn the in-plane view to the bending direction: the image turns by -psi (camera y is -y)
        c, s = np.float32(np.cos(psi)), np.float32(np.sin(psi))
        xr = c * self._px - s * self._py
        yr = s * self._px + c * self._py
        side = self._side
        gx = np.clip(xr / np.float32(self.f_div) + np.float32(side / 2 - 0.5), 0, side - 1.001)
        gy = np.clip(yr / np.float32(self.f_div) + np.float32(side / 2 - 0.5), 0, side - 1.001)
        x0, y0 = gx.astype(np.int32), gy.astype(np.int32)
        ax, ay = gx - x0, gy - y0
        # only the part of the traced square this turn looks at is blended
        bx, by = int(x0.min()), int(y0.min())
        bw, bh = int(x0.max()) + 2 - bx, int(y0.max()) + 2 - by
        nodes = grid_nodes(th_out, th_in)
        self._grid.need([ij for _, ij in nodes])
        pairs = [(wk, self.grid[i, j, :, by : by + bh, bx : bx + bw]) for wk, (i, j) in nodes]
        # a pixel shows the base where most of the weight says so (the edge moves smoothly between nodes);
        # its coordinates blend only the nodes that agree, so a base point never mixes with a wall point
        base = sum(np.float32(wk) * nd[4] for wk, nd in pairs) > 0.5
        m = np.zeros((5, bh, bw), np.float32)
        norm = np.zeros((bh, bw), np.float32)
        for wk, nd in pairs:
            agree = np.where((nd[4] > 0.5) == base, np.float32(wk), np.float32(0))
            norm += agree
            m[:4] += agree * nd[:4]
        m[:4] /= np.maximum(norm, np.float32(1e-6))
        m[4] = base
        flat = m.reshape(5, -1)
        i00 = (y0 - by) * bw + (x0 - bx)
        out = (flat[:, i00] * ((1 - ax) * (1 - ay)) + flat[:, i00 + 1] * (ax * (1 - ay))
               + flat[:, i00 + bw] * ((1 - ax) * ay) + flat[:, i00 + bw + 1] * (ax * ay))
        v, ca, sa, light = out[:4]
        on_base = out[4] > 0.5
        if on_base.any():
            rays = _camera_rays(xr[on_base], yr[on_base], _focal(self.width), self.build).T
            v, ca, sa, light = self._base_exact(th_out, th_in, rays, on_base, v, ca, sa, light)
        # the angle around the tube in the material: plus the bending direction and the twist between
        # the point and the camera (outer segment over its part, then the inner segment)
        L, half = self.build.length_mm, self.build.length_mm / N_SEGMENTS
        tw_out, tw_in = float(view[3]), float(view[4])
        vv = np.clip(v, 0, L)
        twist = np.where(vv > half, tw_out * (L - vv) / half, tw_out + tw_in * (half - vv) / half)
        alpha = np.arctan2(sa, ca) + np.float32(psi) + twist
        return np.stack([v, alpha, light]).astype(np.float32).reshape(3, self.lh, self.lw)

    def _in_plane_pose(self, th_out: float, th_in: float):
        """Camera axes and position for the in-plane shape, in closed form (what ``_Centreline`` builds)."""
        b = self.build
        rest = b.length_mm / N_SEGMENTS
        R, p = np.eye(3), np.zeros(3)
        for th in (th_in, th_out):
            ln = rest * (1 + b.extension_per_rad * abs(th))
            x = ln * (1 - np.cos(th)) / th if abs(th) > 1e-9 else 0.0
            z = ln * np.sin(th) / th if abs(th) > 1e-9 else ln
            p = p + R @ np.array([x, 0.0, z])
            c, s = np.cos(th), np.sin(th)
            R = R @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        T, N, Y = R[:, 2], R[:, 0], R[:, 1]
        roll = np.radians(b.cam_roll_deg)
        xc = np.cos(roll) * N - np.sin(roll) * Y
        ox, oy = b.cam_offset_mm
        return np.stack([xc, np.cross(-T, xc), -T], axis=1), p + ox * N + oy * Y

    def _base_exact(self, th_out, th_in, rays, on_base, v, ca, sa, light):
        """Where the grid says a pixel sees the base, intersect its ray with the base plane for this very
        shape: the far end moves continuously with the bend instead of jumping between grid nodes."""
        basis, p0 = self._in_plane_pose(th_out, th_in)
        d = basis @ (rays / np.linalg.norm(rays, axis=0))
        t = -p0[2] / np.minimum(d[2], -1e-6)
        x, y = p0[0] + t * d[0], p0[1] + t * d[1]
        r = np.maximum(np.hypot(x, y), 1e-6)
        v, ca, sa, light = v.copy(), ca.copy(), sa.copy(), light.copy()
        v[on_base] = np.minimum(r - self.build.inner_radius_mm, -1e-3)
        ca[on_base], sa[on_base] = x / r, y / r
        light[on_base] = (0.25 + 0.75 * np.abs(d[2])) / (1 + (t / LED_D0_MM) ** 2)
        return v, ca, sa, light

    def render(self, view, socket_deg: float, *, flicker: float = 1.0, flash: float = 0.0) -> np.ndarray:
        """One RGB uint8 frame for a view (``view_from_strains``), the socket angle (deg), flicker
        factor and flash fraction."""
        h, w = self.height, self.width
        low = self.low_res_fields(view)
        v = low[0]
        # the socket turns with the servo (counter-rotating sockets); base angles turn with it
        alpha = low[1] - np.where(v < 0, np.float32(np.radians(socket_deg) * self._socket_sign), 0)
        # atlas column (plus whole turns, so truncation is floor; the bit mask wraps), row + 0.5 (rounds),
        # and the LED light times vignette and exposure, all upsampled together
        col = alpha * np.float32(ATLAS_COLUMNS / (2 * np.pi)) + np.float32(4 * ATLAS_COLUMNS)
        rows = np.interp(v, self.rows, np.arange(self._n_rows, dtype=np.float32)) + np.float32(0.5)
        lit = low[2] * self._wall_gain_low
        full = upsample(np.stack([rows, col, lit]).astype(np.float32), self.f_div, angle=1,
                        period=ATLAS_COLUMNS).reshape(3, -1)
        col = full[1].astype(np.int32)
        col &= ATLAS_COLUMNS - 1
        row = full[0].astype(np.int32)  # in range: interpolated between in-range rows
        row <<= ATLAS_SHIFT
        row |= col
        tex = self._atlas[row]
        look = self.look
        k = np.float32(self._lut_scale)
        wall = tex.real * full[2]
        leak = tex.imag * self._vignette
        amb = np.asarray(look.ambient_rgb, np.float32) * np.float32(k * (look.ambient * flicker * 0.2 + flash * 2.0))
        buf = self._buf  # planar (3, h*w): contiguous per-channel passes are much faster than HxWx3
        if flash > 0:
            wall += np.float32(flash * 0.9 * k)  # the flood light also shines through the thin wall
        for c in range(3):
            np.multiply(leak, amb[c], out=buf[c])
            buf[c] += wall
        buf += self._noise[self._rng.integers(len(self._noise))]  # carries the LUT's offset (see __init__)
        signal = buf.astype(np.uint16)
        rgb = np.empty((h * w, 3), np.uint8)
        for c in range(3):  # the tone curve, written straight into the interleaved frame
            np.take(self._lut, signal[c], out=rgb[:, c])
        return rgb.reshape(h, w, 3)

    def render_rest(self, bend_deg: float, socket_deg: float, **kw) -> np.ndarray:
        """A frame of the unloaded finger bent by ``bend_deg`` (total)."""
        from .shape import rest_strains

        return self.render(view_from_strains(rest_strains([bend_deg], self.build), self.build)[0], socket_deg, **kw)


def flicker_factor(t: np.ndarray, look: Look) -> np.ndarray:
    """Room light averaged over each exposure [t, t + exposure]: lamps flicker at twice mains."""
    w = 2 * np.pi * 2 * look.mains_hz
    e = look.exposure_s
    ph = look.flicker_phase
    mean_cos = (np.sin(w * (t + e) + ph) - np.sin(w * t + ph)) / (w * e)
    return 1 + look.flicker * mean_cos
