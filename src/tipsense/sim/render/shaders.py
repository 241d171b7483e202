"""GLSL of the twin's cameras. The vertex shader bends the static (s, theta) mesh onto the tube's
centre line at the time its picture row is exposed (rolling shutter), projects it through the
camera's fish-eye lens, lights it by the six LEDs around the lens and says how far it moves over
the exposure; the fragment shaders draw the lattice (a distance-field tile, opened by the local
strain), the holes and the socket's paint; a last pass averages each pixel along its motion (motion
blur), adds the sensor's noise and applies the tone curve."""

VERTEX = """
#version 330
uniform sampler2D frames;  // (M stations, 3 K rows) per instant k: (position, socket turn), (x axis, kx), (y axis, ky)
uniform int n_st;
uniform int n_t;
uniform float dt_s;        // time between shape instants
uniform vec3 top_p[8];     // the top of the tube (the camera's mount) at each instant: position and axes
uniform vec3 top_x[8];
uniform vec3 top_y[8];
uniform float exposure;    // s each row is exposed
uniform float readout;     // s from the first picture row to the last
uniform float tube_len;
uniform float r_in;
uniform vec2 base_xy;      // the tube's base centre in B
uniform vec2 size;
uniform float focal;
uniform float lens_k1;
uniform mat3 tilt_t;       // camera frame -> lens frame
uniform vec2 cam_off;      // camera offset in the top's cross-section (along the top's x, y)
uniform float roll;
uniform float solid_end;   // rigid rings at both ends of the tube
uniform float hand;        // +1 / -1: the two tubes' lattices are mirrored
uniform vec3 dirt[4];      // plane waves of dirt on the unrolled tube: (turns, 1/mm, phase)
uniform int n_dirt;
uniform vec3 leds[6];      // in the top's frame
uniform float led_gain;
// room light over each row's exposure (rows start readout * row / h after the frame), the flood light
uniform int timed;         // 0: one flicker factor and flash fraction for the whole frame (below)
uniform float flicker_now;
uniform float flash_now;
uniform float ambient;
uniform float flicker_amp;
uniform float flicker_w;   // rad/s: lamps flicker at twice the mains frequency
uniform float flicker_ph;  // phase at the frame's start
uniform vec2 flash_span;   // on, off: s from the frame's start

in vec3 in_vert;           // wall: (s, theta, 0); socket top: (radius, theta, 1)
out vec2 v_mat;            // material coordinates: s (mm; on the socket, minus the distance from the rim), angle (rad)
out float v_strain;        // what opens the lattice's slits: its shear (times its hand) plus the bend's stretch
out float v_light;         // LED light reaching the point, times the lens's vignetting
out float v_vig;
out float v_dirt;
out vec2 v_motion;         // px the point moves over its row's exposure
out float v_room;          // room light through the slits (with flicker and the flash)
out float v_flash;         // the flood light through the thin wall
flat out float v_kind;

vec4 texel(int m, int k, int row) { return texelFetch(frames, ivec2(m, 3 * k + row), 0); }

// the tube at rest arc length s and instant k (linear between stations): position + turn, x axis + kx, y axis + ky
void station(float s, int k, out vec4 p, out vec4 x, out vec4 y) {
    float fs = clamp(s / tube_len, 0.0, 1.0) * float(n_st - 1);
    int m0 = min(int(floor(fs)), n_st - 2);
    float b = fs - float(m0);
    p = mix(texel(m0, k, 0), texel(m0 + 1, k, 0), b);
    x = mix(texel(m0, k, 1), texel(m0 + 1, k, 1), b);
    y = mix(texel(m0, k, 2), texel(m0 + 1, k, 2), b);
}

// the share of the socket's turn the lattice carries at s: all of it over the bottom ring, none over
// the top ring, in between a raised-cosine ramp (the lattice is held by the rigid rings at both ends)
float turn_share(float s) {
    float x = clamp((s - solid_end) / (tube_len - 2.0 * solid_end), 0.0, 1.0);
    return 0.5 + 0.5 * cos(3.14159265 * x);
}
float turn_share_rate(float s) {
    float span = tube_len - 2.0 * solid_end;
    float x = (s - solid_end) / span;
    return (x <= 0.0 || x >= 1.0) ? 0.0 : -0.5 * 3.14159265 * sin(3.14159265 * x) / span;
}

struct Seen { vec3 top; vec3 n; vec2 pix; float th; float dist; vec4 p; vec4 x; vec4 y; };

Seen see(float tau) {
    Seen o;
    float ft = clamp(tau / max(dt_s, 1e-9), 0.0, float(n_t - 1));
    int k0 = min(int(floor(ft)), max(n_t - 2, 0));
    int k1 = min(k0 + 1, n_t - 1);
    float a = ft - float(k0);
    vec3 world, n;
    if (in_vert.z < 0.5) {
        vec4 p0, x0, y0, p1, x1, y1;
        station(in_vert.x, k0, p0, x0, y0);
        if (k1 != k0) {
            station(in_vert.x, k1, p1, x1, y1);
            p0 = mix(p0, p1, a); x0 = mix(x0, x1, a); y0 = mix(y0, y1, a);
        }
        o.p = p0; o.x = x0; o.y = y0;
        vec3 radial = cos(in_vert.y) * o.x.xyz + sin(in_vert.y) * o.y.xyz;
        world = o.p.xyz + r_in * radial;
        n = -radial;
    } else {
        o.p = mix(texel(0, k0, 0), texel(0, k1, 0), a);
        o.x = vec4(0.0); o.y = vec4(0.0);
        world = vec3(base_xy + in_vert.x * vec2(cos(in_vert.y), sin(in_vert.y)), 0.0);
        n = vec3(0.0, 0.0, 1.0);
    }
    vec3 pt = mix(top_p[k0], top_p[k1], a);
    vec3 N = normalize(mix(top_x[k0], top_x[k1], a));
    vec3 Y = normalize(mix(top_y[k0], top_y[k1], a));
    vec3 T = cross(N, Y);
    vec3 cam = pt + cam_off.x * N + cam_off.y * Y;
    vec3 xc = cos(roll) * N - sin(roll) * Y;
    vec3 zc = -T;
    vec3 yc = cross(zc, xc);
    vec3 d = world - cam;
    vec3 dl = tilt_t * vec3(dot(d, xc), dot(d, yc), dot(d, zc));
    float rxy = length(dl.xy);
    o.th = atan(rxy, dl.z);
    float r = focal * o.th * (1.0 + lens_k1 * o.th * o.th);
    o.pix = 0.5 * size + r * dl.xy / max(rxy, 1e-9);
    o.dist = length(d);
    vec3 rel = world - pt;
    o.top = vec3(dot(rel, N), dot(rel, Y), dot(rel, T));
    o.n = vec3(dot(n, N), dot(n, Y), dot(n, T));
    return o;
}

float led_light(vec3 q, vec3 n) {
    float e = 0.0;
    for (int i = 0; i < 6; ++i) {
        vec3 l = leds[i] - q;
        float d2 = dot(l, l);
        float d = sqrt(d2);
        float emit = max(l.z / d, 0.0);           // each LED shines down the tube (Lambertian)
        float inc = max(dot(n, l) / d, 0.0);
        e += emit * (0.25 + 0.75 * inc) / (d2 + 16.0);  // 0.25: what the dull wall scatters around; 4 mm: the LED's size
    }
    return led_gain * e;
}

void main() {
    float tau = 0.5 * (readout + exposure);
    Seen o = see(tau);
    v_motion = vec2(0.0);
    if (n_t > 1) {
        // rolling shutter: a point is drawn where it is in the middle of its row's exposure, and its
        // row follows from where it is then: one fixed-point step from the middle of the frame
        tau = readout * clamp(o.pix.y / size.y, 0.0, 1.0) + 0.5 * exposure;
        o = see(tau);
        // motion blur: where it is at the end of that exposure; the picture is averaged along the way
        v_motion = 2.0 * (see(tau + 0.5 * exposure).pix - o.pix);
    }
    v_kind = in_vert.z;
    float vig = cos(min(length(o.pix - 0.5 * size) / focal, 1.45));
    v_vig = vig * vig;
    v_light = led_light(o.top, o.n) * v_vig;
    float flicker = flicker_now, flash = flash_now;
    if (timed == 1) {
        // rolling shutter: each row sees its own part of the lamps' flicker (bands across the picture)
        // and of the flash (prepare reads the flash's edge band by band, prepare/sync.py)
        float t0 = readout * clamp(o.pix.y / size.y, 0.0, 1.0);
        flicker = 1.0 + flicker_amp * (sin(flicker_ph + flicker_w * (t0 + exposure)) - sin(flicker_ph + flicker_w * t0))
                  / (flicker_w * exposure);
        flash = clamp(min(t0 + exposure, flash_span.y) - max(t0, flash_span.x), 0.0, exposure) / exposure;
    }
    v_room = ambient * flicker * 0.2 + flash * 2.0;
    v_flash = flash * 0.9;
    float turn = o.p.w;
    if (in_vert.z < 0.5) {
        float s = in_vert.x;
        // the lattice is turned by its share of the socket's turn; its shear is the rate of that turn
        v_mat = vec2(s, in_vert.y - turn * turn_share(s));
        float shear = r_in * turn * turn_share_rate(s);
        float stretch = r_in * (-o.y.w * cos(in_vert.y) + o.x.w * sin(in_vert.y));  // bending stretches the outside
        v_strain = hand * shear + stretch;
    } else {
        v_mat = vec2(in_vert.x - r_in, in_vert.y - turn);
        v_strain = 0.0;
    }
    float dv = 0.0;
    for (int i = 0; i < n_dirt; ++i)
        dv += cos(dirt[i].x * v_mat.y + 6.2831853 * dirt[i].y * v_mat.x + dirt[i].z);
    v_dirt = pow(clamp(dv / 3.0, 0.0, 1.0), 2.0);
    float ndc_z = clamp(o.dist / 400.0, 0.0, 1.0) * 2.0 - 1.0;
    if (o.th > 1.5) ndc_z = 2.0;  // beyond the lens's reach (and outside the picture): clipped
    gl_Position = vec4(o.pix / size * 2.0 - 1.0, ndc_z, 1.0);
}
"""

_FRAGMENT_HEAD = """
#version 330
uniform int mode;              // 0: light reaching the sensor; 1: fields (s, angle, socket or wall, LED light)
uniform float r_in;

in vec2 v_mat;
in float v_strain;
in float v_light;              // LED light times the lens's vignetting
in float v_vig;
in float v_dirt;
in vec2 v_motion;
in float v_room;
in float v_flash;
flat in float v_kind;
// mode 0 writes (LED-lit light plus the flood light, room light through the slits, motion x, y): the
// room light's colour is applied in the last pass, so one target holds all of it
out vec4 frag;

const float PI = 3.14159265;
"""

WALL_FRAGMENT = _FRAGMENT_HEAD + """
uniform sampler2D tile;        // one period of the lattice: distance (mm) to the nearest slit's centre segment, print layers
uniform float tube_len;
uniform float phase;           // the lattice's angular phase on this build
uniform float wear;
uniform float solid_end;
uniform vec2 tile_mm;          // the tile's period around and along the tube
uniform float slit_len;
uniform float slit_w;          // unstrained
uniform float open_per_strain;
uniform float min_opening;
uniform float layer_mm;        // print layers
uniform float hole_r;
uniform float hole_from_end;
uniform float strip_mm;        // the constraint strip: no slits within this of angle 0

void main() {
    float s = v_mat.x, alpha = v_mat.y;
    if (mode == 1) {
        frag = vec4(s, alpha, 0.0, v_light);
        return;
    }
    float u = (alpha + phase) * r_in;
    float fs = fwidth(s);
    float fw = clamp(max(fwidth(u), fs), 0.01, 6.0);  // the pixel's footprint on the wall, mm
    float open = 0.0;
    vec2 t = texture(tile, vec2(u, s) / tile_mm).rg;
    if (s > solid_end && s < tube_len - solid_end) {
        float strip = abs(mod(alpha + PI, 2.0 * PI) - PI) * r_in;
        if (strip > strip_mm) {
            float w = slit_w * max(1.0 + open_per_strain * v_strain, min_opening);
            float d = t.r;
            float coverage = slit_len * w / (tile_mm.x * tile_mm.y * 0.5);
            float fade = clamp((fw - w) / (2.0 * w), 0.0, 1.0);  // far away: the average, no moire
            open = mix(clamp(0.5 - (d - 0.5 * w) / fw, 0.0, 1.0), coverage, fade);
        }
    } else {
        // a few round holes in each solid end (the top ring's turned by half a step)
        float top = s > 0.5 * tube_len ? 1.0 : 0.0;
        float hu = 0.5 * PI * r_in;
        float du = mod(u + 0.5 * hu * top, hu) - 0.5 * hu;
        float hd = length(vec2(du, s - mix(hole_from_end, tube_len - hole_from_end, top))) - hole_r;
        open = clamp(0.5 - hd / fw, 0.0, 1.0);
    }
    float layers = 1.0 + 0.12 * t.g * clamp(1.0 - fs / (0.8 * layer_mm), 0.0, 1.0);
    open *= 1.0 - 0.45 * wear * (0.5 + v_dirt);  // dirt and debris clog the slits
    float albedo = (0.02 + 0.02 * wear + 0.05 * wear * v_dirt) * layers * (1.0 - open);
    float leak = open + 0.015 * (1.0 - open);  // the thin resin glows a little in room light
    frag = vec4(albedo * v_light + v_flash, leak * v_vig * v_room, v_motion);
}
"""

SOCKET_FRAGMENT = _FRAGMENT_HEAD + """
uniform sampler2D socket_tex;  // the socket top's albedo, in its own frame
uniform float socket_half;

void main() {
    float s = v_mat.x, alpha = v_mat.y;
    if (mode == 1) {
        frag = vec4(s, alpha, 1.0, v_light);
        return;
    }
    vec2 xy = (s + r_in) * vec2(cos(alpha), sin(alpha));
    float albedo = texture(socket_tex, xy / (2.0 * socket_half) + 0.5).r;
    frag = vec4(albedo * v_light + v_flash, 0.01 * v_vig * v_room, v_motion);
}
"""

QUAD_VERTEX = """
#version 330
in vec2 in_pos;
void main() { gl_Position = vec4(in_pos, 0.0, 1.0); }
"""

TONE = """
#version 330
uniform sampler2D src;        // (LED-lit light and flood light, room light, motion x, y in px over the exposure)
uniform vec3 room_rgb;        // the colour of the room's light
uniform int taps;             // at most this many instants of the exposure averaged (1: a still picture)
uniform float px_per_tap;     // and one more per this much of the pixel's own motion
uniform sampler2D noise;      // unit normal draws, twice the picture each way (read at an offset per frame)
uniform ivec2 noise_off;
uniform float noise_sigma;
uniform sampler2D tone;       // the tone curve: 8-bit output of signals 0 .. 4 in even steps
out vec4 frag;
void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    vec4 here = texelFetch(src, p, 0);
    vec2 light = here.xy;
    // motion blur: the light along the pixel's path over the exposure, averaged; the taps follow the
    // pixel's own motion (the top of the tube moves with the camera, the base sweeps across), so a
    // pixel that moves under a quarter of a pixel is read once
    float moved = length(here.zw);
    int n = moved < 0.25 ? 1 : min(taps, int(ceil(moved / px_per_tap)) + 1);
    if (n > 1) {
        vec2 size = vec2(textureSize(src, 0));
        light = vec2(0.0);
        for (int i = 0; i < n; ++i)
            light += texture(src, (gl_FragCoord.xy + ((float(i) + 0.5) / float(n) - 0.5) * here.zw) / size).xy;
        light /= float(n);
    }
    vec3 x = light.x + light.y * room_rgb;
    x += noise_sigma * texelFetch(noise, p + noise_off, 0).rgb;
    int top = textureSize(tone, 0).x - 1;
    ivec3 i = clamp(ivec3(x * (float(top) / 4.0) + 0.5), 0, top);
    frag = vec4(texelFetch(tone, ivec2(i.r, 0), 0).r, texelFetch(tone, ivec2(i.g, 0), 0).r,
                texelFetch(tone, ivec2(i.b, 0), 0).r, 1.0);
}
"""
