"""What a tip camera sees inside its bent HSA tube, rendered fast enough to record studies.

Geometry is ray-traced once per build and camera (sphere tracing inside the arc-shaped tube, at a
reduced resolution and for a ladder of bend levels); per session the lattice texture, LED light,
wear and ambient leakage are evaluated on those hit maps at full resolution; per frame two bend
levels are blended, the rotating socket (and marker) at the far end is shaded, flicker, flash and
sensor noise are added and a tone curve maps light to 8-bit RGB.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import numpy as np

from .kinematics import Build, arc_point, shape

HFOV_DEG = 110.0  # wide-angle Pi camera lens (horizontal field of view)
LENS_K1 = -0.06  # barrel distortion of the f-theta lens: r = f * th * (1 + k1 th^2)
BEND_LEVELS_DEG = np.linspace(0.0, 100.0, 49)  # ray-hit maps are precomputed on this ladder
MAP_DIVISOR = 3  # hit maps are traced at 1/3 of the output resolution and interpolated
N_SLITS_AROUND = 12  # auxetic lattice: slits per row around the circumference
ROW_PITCH_MM = 3.6
SLIT_LENGTH_MM = 4.6
SLIT_WIDTH_MM = 0.75
SLIT_SLANT_DEG = 38.0
SOLID_END_MM = 13.0  # solid ring at each end of the tube, with a few round holes
LED_D0_MM = 15.0  # LED irradiance falls as 1 / (1 + (d / d0)^2)
TONE_GAIN = 12.0  # exposure: linear radiance -> sensor signal before the tone curve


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


def _camera_rays(width: int, height: int, mw: int, mh: int, build: Build):
    """Unit ray directions in the camera frame for an mw x mh grid spanning the full image."""
    f = (width / 2) / np.radians(HFOV_DEG / 2)
    xs = (np.arange(mw) + 0.5) * width / mw - width / 2
    ys = (np.arange(mh) + 0.5) * height / mh - height / 2
    px, py = np.meshgrid(xs, ys)
    r = np.hypot(px, py) / f
    th = r.copy()
    for _ in range(6):  # Newton: invert r = th (1 + k1 th^2)
        th -= (th * (1 + LENS_K1 * th**2) - r) / (1 + 3 * LENS_K1 * th**2)
    phi = np.arctan2(py, px)
    d = np.stack([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.cos(th)], axis=-1)
    tx, ty = np.radians(build.cam_tilt_deg)
    cx, sx, cy, sy = np.cos(tx), np.sin(tx), np.cos(ty), np.sin(ty)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return d.reshape(-1, 3) @ (ry @ rx).T


def _trace_level(build: Build, cam: str, bend_deg: float, rays_cam: np.ndarray) -> np.ndarray:
    """Sphere-trace all rays in the tube bent by ``bend_deg``; returns (8, N) hit fields."""
    ext, _, twist = shape(bend_deg, build)
    th = np.radians(bend_deg)
    s_len = build.length_mm * (1 + ext)
    r_in = build.inner_radius_mm
    y_t = (-1 if cam == "cam0" else 1) * build.spacing_mm / 2
    big = 1e7
    R = s_len / th if th > 1e-6 else big
    th_eff = s_len / R
    ex, ez = arc_point(s_len, th_eff, s_len)
    T = np.array([np.sin(th_eff), 0, np.cos(th_eff)])
    N = np.array([np.cos(th_eff), 0, -np.sin(th_eff)])
    Y = np.array([0.0, 1.0, 0.0])
    roll = np.radians(build.cam_roll_deg + twist)
    xc = np.cos(roll) * N + np.sin(roll) * (-Y)
    yc = np.cross(-T, xc)
    basis = np.stack([xc, yc, -T], axis=1)  # camera axes as columns, in B
    d = rays_cam @ basis.T
    ox, oy = build.cam_offset_mm
    p0 = np.array([ex, y_t, ez]) + ox * N + oy * Y
    t = np.zeros(len(d))
    active = np.arange(len(d))
    for _ in range(120):  # sphere tracing; converged rays drop out of the active set
        da = d[active]
        ta = t[active]
        X = p0[0] + ta * da[:, 0]
        Yp = p0[1] - y_t + ta * da[:, 1]
        Z = p0[2] + ta * da[:, 2]
        dist = np.hypot(R - np.hypot(R - X, Z), Yp)
        sdf = np.minimum(r_in - dist, Z)
        go = sdf > 2e-3
        t[active[go]] = ta[go] + sdf[go]
        active = active[go]
        if not len(active):
            break
    p = p0 + t[:, None] * d
    X, Yp, Z = p[:, 0], p[:, 1] - y_t, p[:, 2]
    dx = R - X
    rho = np.hypot(dx, Z)
    dr = R - rho
    dist = np.maximum(np.hypot(dr, Yp), 1e-9)
    is_base = (Z <= (r_in - dist) + 1e-3).astype(float)
    s = np.clip(np.arctan2(Z, dx) * R, 0.0, s_len)
    alpha = np.arctan2(Yp, dr)  # 0 toward the centre of curvature (+x when straight), pi/2 toward +y
    # incidence: wall normal is radial from the centre line; base normal is +z
    radial = np.stack([(rho - R) * (X - R) / rho, Yp, (rho - R) * Z / rho], axis=1) / dist[:, None]
    cos_wall = np.abs(np.einsum("ij,ij->i", radial, d))
    cos_inc = np.where(is_base > 0.5, np.abs(d[:, 2]), cos_wall)
    v_mat = s / (1 + ext)  # material coordinate: the lattice stretches with the tube
    # on the base, alpha stays continuous with the wall so interpolated maps have no seam
    return np.stack([is_base, v_mat, np.cos(alpha), np.sin(alpha), t, cos_inc, X, Yp])


@functools.lru_cache(maxsize=16)
def hit_maps(build: Build, cam: str, width: int, height: int) -> np.ndarray:
    """(levels, 8, mh, mw) float32 hit fields for every bend level (cached per build and camera)."""
    mw, mh = max(32, width // MAP_DIVISOR), max(24, height // MAP_DIVISOR)
    rays = _camera_rays(width, height, mw, mh, build)
    out = np.stack([_trace_level(build, cam, b, rays).reshape(8, mh, mw) for b in BEND_LEVELS_DEG])
    return out.astype(np.float32)


def _axis_weights(n_out: int, n_in: int):
    x = np.clip((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0, n_in - 1)
    i0 = np.minimum(x.astype(int), n_in - 2)
    return i0, (x - i0).astype(np.float32)


def _upsample(fields: np.ndarray, h: int, w: int) -> np.ndarray:
    """Bilinear, pixel-centre aligned upsampling of (C, mh, mw) maps to (C, h, w)."""
    y0, wy = _axis_weights(h, fields.shape[1])
    x0, wx = _axis_weights(w, fields.shape[2])
    rows = fields[:, y0, :] * (1 - wy)[None, :, None] + fields[:, y0 + 1, :] * wy[None, :, None]
    return rows[:, :, x0] * (1 - wx) + rows[:, :, x0 + 1] * wx


def _smooth_mask(sd, fw):
    return np.clip(0.5 - sd / fw, 0.0, 1.0)


def _wall_texture(v, alpha, fw, build: Build, cam: str, twist_deg: float, look: Look):
    """Slit (hole) mask and wall albedo on the unrolled tube at material coords (v mm, alpha rad)."""
    r_in = build.inner_radius_mm
    hand = -1.0 if cam == "cam0" else 1.0  # the two tubes are printed with mirrored handedness
    L = build.length_mm
    u = (alpha + build.pattern_phase) * r_in - np.radians(twist_deg) * r_in * v / L
    pu = 2 * np.pi * r_in / N_SLITS_AROUND
    row = np.floor(v / ROW_PITCH_MM)
    du = np.mod(u + (row % 2) * pu / 2, pu) - pu / 2
    dv = v - (row + 0.5) * ROW_PITCH_MM
    b = np.radians(SLIT_SLANT_DEG) * hand
    a_ = du * np.cos(b) + dv * np.sin(b)
    b_ = -du * np.sin(b) + dv * np.cos(b)
    sd = np.hypot(np.maximum(np.abs(a_) - (SLIT_LENGTH_MM - SLIT_WIDTH_MM) / 2, 0), b_) - SLIT_WIDTH_MM / 2
    middle = (v > SOLID_END_MM) & (v < L - SOLID_END_MM)
    strip = np.abs(np.angle(np.exp(1j * alpha))) * r_in < 3.0  # constraint strip on the inner side
    slit = np.where(middle & ~strip, _smooth_mask(sd, fw), 0.0)
    coverage = (SLIT_LENGTH_MM * SLIT_WIDTH_MM) / (pu * ROW_PITCH_MM)
    fade = np.clip((fw - SLIT_WIDTH_MM) / (2 * SLIT_WIDTH_MM), 0, 1)  # far away: the average, no moire
    slit = slit * (1 - fade) + np.where(middle & ~strip, coverage, 0.0) * fade
    # solid ends: a few round holes
    hu = 2 * np.pi * r_in / 6
    for vc in (SOLID_END_MM / 2, L - SOLID_END_MM / 2):
        hd = np.hypot(np.mod(u + hu / 2 * (vc > L / 2), hu) - hu / 2, v - vc) - 1.5
        slit = np.maximum(slit, _smooth_mask(hd, fw))
    rng = np.random.default_rng(look.dirt_seed)
    dirt = np.zeros_like(v)
    for _ in range(4 if look.wear > 0.02 else 0):  # blotchy dirt: a few random plane waves on the unrolled tube
        k = rng.integers(1, 6)
        fv = rng.uniform(0.03, 0.15)
        dirt += np.cos(k * alpha + 2 * np.pi * fv * v + rng.uniform(0, 2 * np.pi))
    dirt = np.clip(dirt / 3, 0, 1) ** 2
    albedo = 0.02 + 0.02 * look.wear + 0.05 * look.wear * dirt
    albedo = albedo * (1 + 0.12 * np.cos(2 * np.pi * v / 0.5) * (1 - np.clip(fw / 0.4, 0, 1)))  # print layers
    slit = slit * (1 - 0.45 * look.wear * (0.5 + dirt))  # dirt and debris clog the slits
    return slit, albedo


class CameraRenderer:
    """Renders frames of one tip camera for one session (build, camera, size, look are fixed)."""

    def __init__(self, build: Build, cam: str, size: tuple[int, int], look: Look, seed: int = 0):
        self.build, self.cam, self.look = build, cam, look
        self.width, self.height = w, h = size
        maps = hit_maps(build, cam, w, h)
        mh, mw = maps.shape[2:]
        n_lv = len(BEND_LEVELS_DEG)
        self.wall = np.empty((n_lv, h * w), np.float32)  # LED-lit wall radiance per level
        self.leak = np.empty((n_lv, h * w), np.float32)  # ambient leak through the slits per level
        self.base_idx, self.base_uv, self.base_light = [], [], []
        f = (w / 2) / np.radians(HFOV_DEG / 2)
        yy, xx = np.mgrid[0:h, 0:w]
        r = np.hypot(xx + 0.5 - w / 2, yy + 0.5 - h / 2) / f
        vignette = (np.cos(np.clip(r, 0, 1.45)) ** 2).ravel()
        pix_angle = 1.0 / f
        for i, bend in enumerate(BEND_LEVELS_DEG):
            full = _upsample(maps[i], h, w).reshape(8, -1)
            is_base, v, ca, sa, dist, ci, bu, bv = full
            alpha = np.arctan2(sa, ca)
            _, _, twist = shape(bend, build)
            fw = np.clip(dist * pix_angle / np.maximum(ci, 0.15), 0.12, 6.0)
            slit, albedo = _wall_texture(v, alpha, fw, build, cam, float(twist), look)
            near_tip = np.exp(-np.clip(build.length_mm - v, 0, None) / 10.0)
            ripple = 1 + 0.35 * np.cos(6 * (alpha - 0.3)) * near_tip  # six LEDs around the lens
            light = look.led_power * (0.25 + 0.75 * ci) / (1 + (dist / LED_D0_MM) ** 2) * vignette
            wall_w = np.clip(1 - is_base, 0, 1)
            self.wall[i] = (albedo * (1 - slit) * light * ripple * wall_w).astype(np.float32)
            glow = 0.015 * (1 - slit)  # the thin resin glows a little in room light
            self.leak[i] = ((slit + glow) * wall_w * vignette + 0.01 * is_base * vignette).astype(np.float32)
            sel = np.flatnonzero(is_base > 0.02)
            self.base_idx.append(sel)
            self.base_uv.append(np.stack([bu[sel], bv[sel]]).astype(np.float32))
            self.base_light.append((light[sel] * is_base[sel]).astype(np.float32))
        rng = np.random.default_rng(seed)
        self._noise = (rng.normal(0, look.noise, (12, 3, h * w)) * (4095 / 4)).astype(np.float32)
        self._rng = rng
        x = np.linspace(0, 4, 4096)
        y = 1 - np.exp(-x * TONE_GAIN)  # soft highlight roll-off, then the sRGB curve of the ISP
        y = np.where(y <= 0.0031308, 12.92 * y, 1.055 * y ** (1 / 2.4) - 0.055)
        self._lut = np.round(255 * y).astype(np.uint8)
        self._lut_scale = 4095 / 4
        self._socket_sign = 1.0 if cam == "cam0" else -1.0  # the sockets counter-rotate
        self._buf = np.empty((3, h * w), np.float32)

    def _base_albedo(self, uv: np.ndarray, socket_deg: float) -> np.ndarray:
        a = np.radians(socket_deg) * self._socket_sign
        u = np.cos(a) * uv[0] + np.sin(a) * uv[1]
        v = -np.sin(a) * uv[0] + np.cos(a) * uv[1]
        r = np.hypot(u, v)
        alb = np.full(r.shape, 0.10, np.float32)
        alb[(r > 3.5) & (r < 5.5)] = 0.2  # boss around the socket's shaft
        alb[(np.abs(v) < 0.9) & (u > 5.5) & (u < 9.5)] = 0.025  # slot: shows the socket's rotation
        for sx in (-7.0, 7.0):
            alb[np.hypot(u, v - sx) < 1.3] = 0.02  # screw holes
        if self.look.marker:
            alb[r < 6.5] = 0.9  # white cardboard disc
        return alb * (1 - 0.3 * self.look.wear) + 0.05 * self.look.wear

    def render(self, bend_deg: float, socket_deg: float, *, flicker: float = 1.0, flash: float = 0.0) -> np.ndarray:
        """One RGB uint8 frame for the given bend (deg), socket angle (deg), flicker factor and flash fraction."""
        h, w = self.height, self.width
        pos = np.interp(bend_deg, BEND_LEVELS_DEG, np.arange(len(BEND_LEVELS_DEG)))
        i0 = min(int(pos), len(BEND_LEVELS_DEG) - 2)
        f1 = float(pos - i0)
        wall = self.wall[i0] * (1 - f1) + self.wall[i0 + 1] * f1
        leak = self.leak[i0] * (1 - f1) + self.leak[i0 + 1] * f1
        for i, wt in ((i0, 1 - f1), (i0 + 1, f1)):
            if wt > 0 and len(self.base_idx[i]):
                wall[self.base_idx[i]] += wt * self.base_light[i] * self._base_albedo(self.base_uv[i], socket_deg)
        look = self.look
        k = np.float32(self._lut_scale)
        amb = np.asarray(look.ambient_rgb, np.float32) * np.float32(k * (look.ambient * flicker * 0.2 + flash * 2.0))
        buf = self._buf  # planar (3, h*w): contiguous per-channel passes are much faster than HxWx3
        wall *= k
        if flash > 0:
            wall += np.float32(flash * 0.9 * k)  # the flood light also shines through the thin wall
        for c in range(3):
            np.multiply(leak, amb[c], out=buf[c])
            buf[c] += wall
        buf += self._noise[self._rng.integers(len(self._noise))]
        np.clip(buf, 0, 4095, out=buf)
        planes = self._lut[buf.astype(np.uint16)]
        return np.stack([planes[0], planes[1], planes[2]], axis=-1).reshape(h, w, 3)


def flicker_factor(t: np.ndarray, look: Look) -> np.ndarray:
    """Room light averaged over each exposure [t, t + exposure]: lamps flicker at twice mains."""
    w = 2 * np.pi * 2 * look.mains_hz
    e = look.exposure_s
    ph = look.flicker_phase
    mean_cos = (np.sin(w * (t + e) + ph) - np.sin(w * t + ph)) / (w * e)
    return 1 + look.flicker * mean_cos
