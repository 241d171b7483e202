"""What the rasteriser draws, made once per camera: the tube wall as a static mesh in (rest arc length
s, angle theta) that the vertex shader bends onto the tube's centre line, the socket top at the far end
as a disc, and the socket's paint (marker, slot, holes, its number) as a texture in its own turning frame."""

from __future__ import annotations

import numpy as np

from .look import Look

# The mesh is as fine as a picture of FULL_WIDTH pixels needs and coarser for smaller pictures, so
# that its error stays a fraction of a pixel at every size (`benchmarks/sim_view_accuracy.py`: 90 % of
# pixels within 0.24 px at 480x360, 0.28 px at 160x120, 0.18 px at 96x72); on llvmpipe a small
# picture's time goes to the vertices, so a 96x72 frame takes half the time of the fine mesh's.
FULL_WIDTH = 480
WALL_COLUMNS = 64  # mesh columns around the tube (the slits are drawn per pixel, not by the mesh)
SMALL_WALL_COLUMNS = 32  # below SMALL_WIDTH pixels across
SMALL_WIDTH = 240
ANGLE_STEP_RAD = 0.03  # a mesh row spans at most about this angle as seen from the camera of the straight tube
MAX_ROW_MM = 2.0  # and at most this much of the tube (bends and the lattice's shear vary along it)
MAX_COARSE_ROW_MM = 6.0  # the longest row of a small picture's mesh
BASE_RINGS = 12
SOCKET_TEXELS = 256
TILE_TEXELS = 128
# the lattice, held against the reference photo: staggered rows of long thin slits slanted along a
# helix (mirrored on the two tubes), solid rings at both ends with four round holes each
SLITS_AROUND = 10
ROW_PITCH_MM = 2.25  # two rows make the tile's period along the tube: 9 print layers of 0.5 mm
SLIT_LENGTH_MM = 5.0
SLIT_WIDTH_MM = 0.5  # unstrained
SLIT_SLANT_DEG = 17.0  # from the circumferential direction
PRINT_LAYER_MM = 0.5
# how the slits open with the local strain (the lattice's shear as the servo turns its socket, times
# the tube's hand, plus the stretch of the wall on the outside of a bend): an HSA's slits open as it
# is twisted toward extension and close the other way; at a strain of 0.3 (about the servo's 120
# degrees over the lattice) they are 1.45 times as wide. Not fitted to a real HSA (docs/twin.md says
# why 1.5 and not 3). They turn with the shear itself: the lattice is drawn in material coordinates
# that the socket's turn shears (see the vertex shader).
OPEN_PER_STRAIN = 1.5
MIN_OPENING = 0.15


def wall_rows(length_mm: float, r_in: float, width: int = FULL_WIDTH) -> np.ndarray:
    """Rest arc lengths (mm) of the mesh rows, base to top: fine near the camera, where the wall
    spans a wide angle, so that the camera's fish-eye projection of each triangle stays close to a
    straight-edged one; rows span as many pixels at any picture ``width`` as at FULL_WIDTH."""
    coarse = max(1.0, FULL_WIDTH / width)
    step, longest = ANGLE_STEP_RAD * coarse, min(MAX_ROW_MM * coarse, MAX_COARSE_ROW_MM)
    rows, s = [length_mm], length_mm
    while s > 0:
        d = length_mm - s
        s -= float(np.clip(step * (d * d + r_in * r_in) / r_in, 0.1, longest))
        rows.append(max(s, 0.0))
    return np.array(rows[::-1])


def tube_mesh(length_mm: float, r_in: float, width: int = FULL_WIDTH):
    """(V, 3) float32 vertices and (T, 3) int32 triangles of the wall, then of the socket top, for a
    picture ``width`` pixels across.

    A wall vertex is (s mm, theta rad, 0), theta from 0 to 2 pi with the seam's column doubled (so the
    angle never jumps inside a triangle); a socket vertex is (radius mm, theta, 1)."""
    s = wall_rows(length_mm, r_in, width)
    th = np.linspace(0.0, 2 * np.pi, (WALL_COLUMNS if width >= SMALL_WIDTH else SMALL_WALL_COLUMNS) + 1)
    S, TH = np.meshgrid(s, th, indexing="ij")
    wall = np.stack([S, TH, np.zeros_like(S)], -1).reshape(-1, 3)
    nr, nc = len(s), len(th)
    rr, cc = np.meshgrid(np.arange(nr - 1), np.arange(nc - 1), indexing="ij")
    a = (rr * nc + cc).ravel()
    quads = np.stack([a, a + 1, a + nc, a + 1, a + nc + 1, a + nc], 1).reshape(-1, 3)
    rho = np.linspace(0.0, r_in + 0.5, BASE_RINGS + 1)  # a little past the wall: no gap at the corner
    R, TB = np.meshgrid(rho, th, indexing="ij")
    base = np.stack([R, TB, np.ones_like(R)], -1).reshape(-1, 3)
    rr, cc = np.meshgrid(np.arange(BASE_RINGS), np.arange(nc - 1), indexing="ij")
    b = (rr * nc + cc).ravel() + len(wall)
    base_quads = np.stack([b, b + 1, b + nc, b + 1, b + nc + 1, b + nc], 1).reshape(-1, 3)
    verts = np.concatenate([wall, base]).astype(np.float32)
    return verts, quads.astype(np.int32), base_quads.astype(np.int32)


def lattice_tile(r_in: float, hand: float) -> tuple[np.ndarray, tuple[float, float]]:
    """(T, T, 2) float32: one period of the lattice (``SLITS_AROUND`` slits around, two staggered rows
    along; rows of texels run along the tube): the distance (mm) from each texel to the nearest slit's
    centre segment, so the shader can open the slits to any width, and the print layers' ripple (the
    period holds a whole number of layers); and the period (around, along) in mm."""
    pu, pv = 2 * np.pi * r_in / SLITS_AROUND, 2 * ROW_PITCH_MM
    c = (np.arange(TILE_TEXELS) + 0.5) / TILE_TEXELS
    u, v = np.meshgrid(c * pu, c * pv)
    b = hand * np.radians(SLIT_SLANT_DEG)
    half = SLIT_LENGTH_MM / 2
    best = np.full(u.shape, np.inf)
    for row in range(-1, 3):  # long slanted slits reach into the neighbouring rows and cells
        dv = v - (row + 0.5) * ROW_PITCH_MM
        for cell in range(-1, 2):
            du = u - (cell + 0.5 * (row % 2)) * pu
            along = du * np.cos(b) + dv * np.sin(b)
            across = -du * np.sin(b) + dv * np.cos(b)
            best = np.minimum(best, np.hypot(np.maximum(np.abs(along) - half, 0), across))
    layers = np.cos(2 * np.pi * v / PRINT_LAYER_MM)
    return np.stack([best, layers], -1).astype(np.float32), (pu, pv)


def _digit_mask(digit: str, size_px: int = 48) -> np.ndarray:
    """A hand-painted digit as a float mask (PIL's built-in font, scaled up)."""
    from PIL import Image, ImageDraw, ImageFont

    im = Image.new("L", (16, 16), 0)
    ImageDraw.Draw(im).text((4, 2), digit, fill=255, font=ImageFont.load_default())
    return np.asarray(im.resize((size_px, size_px), Image.BILINEAR), np.float32) / 255


def socket_albedo(x: np.ndarray, y: np.ndarray, cam: str, look: Look) -> np.ndarray:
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


def socket_texture(half_mm: float, cam: str, look: Look) -> np.ndarray:
    """(T, T) float32 albedo of the socket top over [-half_mm, half_mm]^2, texel centres, row = y."""
    c = ((np.arange(SOCKET_TEXELS) + 0.5) / SOCKET_TEXELS * 2 - 1) * half_mm
    x, y = np.meshgrid(c, c)
    return socket_albedo(x, y, cam, look).astype(np.float32)
