"""One tip camera's frames, rasterised per frame from its own tube's shape (``FrameShapes``).

Set-up (per take and camera) uploads the static mesh, the socket's paint, the lattice tile, the
sensor's noise and the look; the shaders and the GL context are made once per process. A frame is
drawn once, each point where it is in the middle of its row's exposure, with how far it moves over
that exposure; a last pass averages each pixel along that motion, adds noise and the tone curve, and
the 8-bit RGB picture is read back.
"""

from __future__ import annotations

import numpy as np

from .exposure import BLUR_PX_PER_TAP, CAMERA_TUBE, FrameShapes, still_shapes
from .gl import gl_context
from .lens import LENS_K1, focal_px
from .look import Look
from .scene import (MIN_OPENING, OPEN_PER_STRAIN, PRINT_LAYER_MM, SLIT_LENGTH_MM, SLIT_WIDTH_MM, lattice_tile,
                    socket_texture, tube_mesh)
from .shaders import QUAD_VERTEX, SOCKET_FRAGMENT, TONE, VERTEX, WALL_FRAGMENT
from ..kinematics import Build
from ..shape import TUBE_SIDES, TUBE_STATIONS, rest_strains

TONE_GAIN = 12.0  # exposure: linear radiance -> sensor signal before the tone curve
TONE_STEPS = 4096  # the tone curve's table over signals 0 .. 4
LED_RING_MM = 7.5  # the six LEDs around the lens, on the round board (reference photo)
LED_GAIN = 50.0  # LED irradiance -> sensor signal: the straight tube about as bright as the previous twin's
# the tube's ends, as in the reference photo: solid rings with four round holes each, and the
# constraint strip that makes the HSA bend (no slits there)
ENDS = dict(solid_end=20.0, hole_r=1.1, hole_from_end=15.0, strip_mm=3.0)
MAX_INSTANTS = 8
_PROGRAMS: dict = {}  # per process; the renderer whose uniforms they hold is "owner"


def _programs(ctx):
    if "wall" not in _PROGRAMS:
        _PROGRAMS["wall"] = ctx.program(vertex_shader=VERTEX, fragment_shader=WALL_FRAGMENT)
        _PROGRAMS["socket"] = ctx.program(vertex_shader=VERTEX, fragment_shader=SOCKET_FRAGMENT)
        _PROGRAMS["tone"] = ctx.program(vertex_shader=QUAD_VERTEX, fragment_shader=TONE)
    return _PROGRAMS


def _set(prog, name: str, value) -> None:
    """A uniform by name; one the compiler optimised away is skipped. Arrays and matrices as float32."""
    if name not in prog:
        return
    if isinstance(value, np.ndarray):
        prog[name].write(value.astype(np.float32).tobytes())
    else:
        prog[name].value = value


def _tilt(build: Build, cam: str) -> np.ndarray:
    """The lens's tilt in ``cam``: camera frame = this @ lens frame."""
    tx, ty = np.radians(build.mount(cam)[1])
    cx, sx, cy, sy = np.cos(tx), np.sin(tx), np.cos(ty), np.sin(ty)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return ry @ rx


class CameraRenderer:
    """Renders frames of one tip camera for one session (build, camera, size, look are fixed).
    Use it as a context manager, or call ``close`` (its GL objects are freed there)."""

    def __init__(self, build: Build, cam: str, size: tuple[int, int], look: Look, seed: int = 0):
        import moderngl

        self.build, self.cam, self.look = build, cam, look
        self.width, self.height = w, h = size
        ctx = self.ctx = gl_context()
        progs = _programs(ctx)
        self._scenes = (progs["wall"], progs["socket"])  # the two share the vertex shader and its uniforms
        self._tone = progs["tone"]
        r_in = build.inner_radius_mm
        verts, wall_tris, socket_tris = tube_mesh(build.length_mm, r_in, w)
        self._objects = []
        vbo, wall_ibo, socket_ibo = (ctx.buffer(a.tobytes()) for a in (verts, wall_tris, socket_tris))
        self._vaos = [ctx.vertex_array(prog, [(vbo, "3f", "in_vert")], index_buffer=ibo, index_element_size=4)
                      for prog, ibo in zip(self._scenes, (wall_ibo, socket_ibo))]
        quad = ctx.buffer(np.array([-1, -1, 1, -1, -1, 1, 1, 1], np.float32).tobytes())
        self._tone_vao = ctx.vertex_array(self._tone, [(quad, "2f", "in_pos")])
        self._frames = ctx.texture((TUBE_STATIONS, 3 * MAX_INSTANTS), 4, dtype="f4")
        self._frames.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self._socket_half = r_in + 0.5
        sock = socket_texture(self._socket_half, cam, look)
        self._socket = ctx.texture(sock.shape[::-1], 1, sock.tobytes(), dtype="f4")
        self._socket.build_mipmaps()
        self._socket.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        self._socket.repeat_x = self._socket.repeat_y = False
        self._hand = -1.0 if cam == "cam0" else 1.0  # the two tubes are printed with mirrored lattices
        tile, self._tile_mm = lattice_tile(r_in, self._hand)
        self._tile = ctx.texture(tile.shape[1::-1], 2, tile.tobytes(), dtype="f4")
        self._tile.filter = (moderngl.LINEAR, moderngl.LINEAR)  # a distance field: linear at any footprint
        rng = np.random.default_rng(seed)
        # twice the picture each way, read at a random offset per frame (no wrapping needed)
        noise = rng.standard_normal((2 * h, 2 * w, 3)).astype(np.float16)
        self._noise = ctx.texture((2 * w, 2 * h), 3, noise.tobytes(), dtype="f2")
        self._noise.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self._rng = rng
        x = np.linspace(0.0, 4.0, TONE_STEPS)
        y = 1 - np.exp(-x * TONE_GAIN)  # soft highlight roll-off, then the sRGB curve of the ISP
        y = np.where(y <= 0.0031308, 12.92 * y, 1.055 * y ** (1 / 2.4) - 0.055)
        self._tone_lut = ctx.texture((TONE_STEPS, 1), 1, np.round(255 * y).astype(np.uint8).tobytes())
        self._tone_lut.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self._pass_tex = ctx.texture((w, h), 4, dtype="f2")  # half floats: ample for an 8-bit picture (see TONE)
        self._pass_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)  # the blur reads between pixels
        self._pass_tex.repeat_x = self._pass_tex.repeat_y = False
        self._depth = ctx.depth_renderbuffer((w, h))
        self._pass_fbo = ctx.framebuffer([self._pass_tex], self._depth)
        self._fields_tex = None
        self._out = ctx.renderbuffer((w, h), 4)
        self._out_fbo = ctx.framebuffer([self._out])
        for obj in (vbo, wall_ibo, socket_ibo, *self._vaos, quad, self._tone_vao, self._frames, self._socket,
                    self._tile, self._noise, self._tone_lut, self._pass_tex, self._depth, self._pass_fbo,
                    self._out, self._out_fbo):
            self._objects.append(obj)
        self._uniforms(seed=look.dirt_seed)

    def _uniforms(self, seed: int) -> None:
        b, look = self.build, self.look
        w, h = self.width, self.height
        side = TUBE_SIDES[CAMERA_TUBE[self.cam]]
        rng = np.random.default_rng(seed)
        dirt = np.zeros((4, 3))
        for i in range(4 if look.wear > 0.02 else 0):  # blotchy dirt: a few random plane waves on the unrolled tube
            dirt[i] = (rng.integers(1, 6), rng.uniform(0.03, 0.15), rng.uniform(0, 2 * np.pi))
        (ox, oy), _, roll_deg = b.mount(self.cam)
        leds = np.array([[ox + LED_RING_MM * np.cos(a), oy + LED_RING_MM * np.sin(a), 0.0]
                         for a in 0.3 + np.arange(6) * np.pi / 3])
        values = {"n_st": TUBE_STATIONS, "tube_len": float(b.length_mm), "r_in": float(b.inner_radius_mm),
                  "base_xy": (0.0, side * b.spacing_mm / 2), "size": (float(w), float(h)),
                  # numpy's rows are read as GLSL's columns: the lens tilt's transpose, lens <- camera
                  "focal": float(focal_px(w)), "lens_k1": LENS_K1, "tilt_t": _tilt(b, self.cam),
                  "cam_off": (float(ox), float(oy)), "roll": float(np.radians(roll_deg)),
                  "socket_half": float(self._socket_half), "hand": self._hand,
                  "phase": float(b.pattern_phase), "wear": float(look.wear), "dirt": dirt, "n_dirt": 4 if look.wear > 0.02 else 0,
                  "leds": leds, "led_gain": float(LED_GAIN * look.led_power),
                  "frames": 0, "socket_tex": 1, "tile": 3, "tile_mm": tuple(float(v) for v in self._tile_mm),
                  "slit_len": SLIT_LENGTH_MM, "slit_w": SLIT_WIDTH_MM, "open_per_strain": OPEN_PER_STRAIN,
                  "min_opening": MIN_OPENING, "layer_mm": PRINT_LAYER_MM, **{k: float(v) for k, v in ENDS.items()}}
        self._static = values
        self._claim()

    def _claim(self) -> None:
        """Make the shared programs hold this renderer's fixed uniforms (several renderers may be open
        at once in one process, e.g. both cameras of the preview)."""
        if _PROGRAMS.get("owner") is self:
            return
        _PROGRAMS["owner"] = self
        self._scene_uniforms(**self._static)
        _set(self._tone, "tone", 5)
        _set(self._tone, "src", 0)
        _set(self._tone, "noise", 2)
        _set(self._tone, "noise_sigma", float(self.look.noise))
        _set(self._tone, "px_per_tap", BLUR_PX_PER_TAP)
        _set(self._tone, "room_rgb", tuple(float(a) for a in self.look.ambient_rgb))

    def _scene_uniforms(self, **values) -> None:
        for prog in self._scenes:
            for name, value in values.items():
                _set(prog, name, value)

    # ------------------------------------------------------------------------------------ drawing
    def _upload(self, shapes: FrameShapes) -> None:
        self._claim()
        data = np.ascontiguousarray(shapes.data, np.float32)
        k = data.shape[0]
        if k > MAX_INSTANTS:
            raise ValueError(f"at most {MAX_INSTANTS} shape instants per frame, got {k}")
        self._frames.write(data.tobytes(), viewport=(0, 0, TUBE_STATIONS, 3 * k))
        top = np.zeros((3, MAX_INSTANTS, 3), np.float32)
        top[:, :k] = data[:, :, -1, :3].transpose(1, 0, 2)  # the top station: position, x and y axes
        self._scene_uniforms(top_p=top[0], top_x=top[1], top_y=top[2], n_t=k, dt_s=float(shapes.dt_s),
                             readout=float(shapes.readout_s) if k > 1 else 0.0, exposure=float(shapes.exposure_s))

    def _draw(self, mode: int) -> None:
        import moderngl

        ctx = self.ctx
        fbo = self._pass_fbo if mode == 0 else self._fields_fbo()
        fbo.use()
        # where nothing is drawn the fields say so (the tube covers every pixel)
        fbo.clear(*((0.0, 0.0, 0.0, 0.0) if mode == 0 else (-999.0, 0.0, -1.0, 0.0)), depth=1.0)
        ctx.enable(moderngl.DEPTH_TEST)
        self._frames.use(0)
        self._socket.use(1)
        self._tile.use(3)
        self._scene_uniforms(mode=mode)
        for vao in self._vaos:
            vao.render(moderngl.TRIANGLES)
        ctx.disable(moderngl.DEPTH_TEST)

    def render(self, shapes: FrameShapes, *, flicker: float = 1.0, flash: float = 0.0, at: float | None = None,
               flash_on_off: tuple[float, float] = (np.inf, np.inf)) -> np.ndarray:
        """One RGB uint8 (h, w, 3) frame of the shapes. ``at``: the frame's host time (the start of its
        first row's exposure); with it each row sees the room light's flicker (``Look``) over its own
        exposure, and the flash (``flash_on_off``, host times) too. Without
        it the whole frame takes the flicker factor ``flicker`` and the flash fraction ``flash``."""
        import moderngl

        look = self.look
        self._upload(shapes)
        timed = {"timed": 0, "flicker_now": float(flicker), "flash_now": float(flash)}
        if at is not None:
            w = 2 * np.pi * 2 * look.mains_hz
            timed = {"timed": 1, "flicker_amp": float(look.flicker), "flicker_w": float(w),
                     "flicker_ph": float(np.mod(w * at + look.flicker_phase, 2 * np.pi)),  # in float64 here
                     "flash_span": tuple(float(np.clip(x - at, -1.0, 1.0)) for x in flash_on_off)}
        self._scene_uniforms(ambient=float(look.ambient), **timed)
        self._draw(0)
        self._out_fbo.use()
        self._pass_tex.use(0)
        self._noise.use(2)
        self._tone_lut.use(5)
        _set(self._tone, "taps", max(int(shapes.blur_taps), 1) if shapes.data.shape[0] > 1 else 1)
        _set(self._tone, "noise_off", (int(self._rng.integers(self.width)), int(self._rng.integers(self.height))))
        self._tone_vao.render(moderngl.TRIANGLE_STRIP)
        raw = self._out_fbo.read(components=3, alignment=1)
        return np.frombuffer(raw, np.uint8).reshape(self.height, self.width, 3)

    def fields(self, shapes: FrameShapes) -> dict:
        """What each pixel sees, at the middle of the exposure: ``s`` (mm of rest length along the tube;
        on the socket top, minus the distance from the rim), ``angle`` (rad around the tube in the
        material, or in the socket's own frame), ``base`` (bool: the socket top) and ``light`` (LED)."""
        self._upload(shapes)
        self._draw(1)
        out = np.frombuffer(self._fields_tex.read(), np.float32).reshape(self.height, self.width, 4)
        return {"s": out[..., 0].copy(), "angle": out[..., 1].copy(), "base": out[..., 2] > 0.5,
                "light": out[..., 3].copy()}

    def _fields_fbo(self):
        """A full-precision target for ``fields``, made on first use (recording never needs it)."""
        if self._fields_tex is None:
            self._fields_tex = self.ctx.texture((self.width, self.height), 4, dtype="f4")
            self._fields = self.ctx.framebuffer([self._fields_tex], self._depth)
            self._objects += [self._fields_tex, self._fields]
        return self._fields

    def render_rest(self, bend_deg: float, socket_deg: float, **kw) -> np.ndarray:
        """A frame of the unloaded finger held still at ``bend_deg`` (total)."""
        return self.render(still_shapes(rest_strains([bend_deg], self.build)[0], socket_deg, self.build, self.cam), **kw)

    def close(self) -> None:
        for obj in self._objects:
            obj.release()
        self._objects = []
        if _PROGRAMS.get("owner") is self:
            del _PROGRAMS["owner"]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
