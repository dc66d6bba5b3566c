// treecore WebGL2 billboard viewer (paper §6 "View-dependent rendering"): plain JS, no build step.
//
// It reproduces the CPU compositor (treecore/render/billboards.py, treecore/render/_kernels.py):
// * one camera-facing square billboard per cell, edge = the cell's (or the "area" rule), its
//   footprint the bounding rectangle of its 4 projected corners, covering the pixels whose
//   centres lie in it (at least the pixel under its middle);
// * the two input views closest in direction to the new view, seen from the tree centre, with
//   the unstructured lumigraph's weights (k = 2, angle penalties) over the three closest views
//   that have a texture for the cell;
// * texel filtering: bilinear where magnified; where minified, the box filter of the pixel's
//   footprint over the texels taken as intervals of half-width max(0.5 (1 - w e),
//   spread * min(1, 2 (1 - w))), w the larger view weight, e the pixel match of that view (0 at
//   an input view at its textures' size: the texels that sampled the pixel), in premultiplied
//   RGBA; the two samples blended premultiplied, their alpha (1 - blend) (w_a a_a + w_b a_b)
//   + blend a_a^w_a a_b^w_b (render/_kernels._blend; URL parameter blend, default 0.5);
// * cells back to front (camera depth of the centre), premultiplied "over".
// Levels of detail (treecore/lod.py): from the coarsest level down, a coarse cell stands for its
// descendants when its projected edge fx * edge / depth is at most texel_px * M pixels.
// The volume guide (treecore/render/guide.py, the CPU renders' default): between the input views
// the billboards' alpha becomes (1 - s) alpha + s alpha_volume, s = guide * 2 (1 - w), the volume
// traced per pixel through the finest cells (GUIDE_FS); URL parameter guide (default the
// bundle's, 0.5; 0: the billboards alone), key G.
'use strict';

(function () {
  const body = document.body;
  const DATA = body.dataset.data || 'data/';
  const q = new URLSearchParams(location.search);
  const token = q.get('token');
  const canvas = document.getElementById('view');
  const statsEl = document.getElementById('stats');
  const errorEl = document.getElementById('error');
  if (q.get('hud') === '0') body.classList.add('bare');

  const api = { ready: null, frames: 0, stats: {}, error: null };
  window.treecoreViewer = api;

  function fail(err) {
    const msg = (err && err.message) ? err.message : String(err);
    api.error = msg;
    body.dataset.error = msg;
    errorEl.textContent = msg;
    console.error(err);
  }

  function fetchData(name) {
    const headers = token ? { Authorization: 'Bearer ' + token } : {};
    return fetch(DATA + name, { headers }).then((r) => {
      if (!r.ok) throw new Error(`${name}: HTTP ${r.status}`);
      return r;
    });
  }

  function num(name, def) {
    const v = q.get(name);
    if (v === null || v === '') return def;
    const x = Number(v);
    if (!Number.isFinite(x)) throw new Error(`URL parameter ${name}=${v}: not a number`);
    return x;
  }

  function parseBg(text) {
    if (!text) return [0.86, 0.89, 0.93];
    if (text[0] === '#' && text.length === 7) {
      return [1, 3, 5].map((i) => parseInt(text.slice(i, i + 2), 16) / 255);
    }
    const parts = text.split(',').map(Number);
    if (parts.length !== 3 || !parts.every((v) => Number.isFinite(v) && v >= 0 && v <= 1)) {
      throw new Error(`URL parameter bg=${text}: expected r,g,b in [0, 1] or #rrggbb`);
    }
    return parts;
  }

  // ------------------------------------------------------------------ small vector helpers
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  const norm = (a) => Math.sqrt(dot(a, a));
  const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];

  // A camera as treecore.camera.Camera: right/up/back axes (OpenGL), eye, pinhole intrinsics.
  // P0..P2 are the rows of cv_from_world (OpenCV axes: x right, y down, z forward).
  function makeCamera(right, up, back, eye, fx, fy, cx, cy, width, height) {
    const P0 = [right[0], right[1], right[2], -dot(right, eye)];
    const P1 = [-up[0], -up[1], -up[2], dot(up, eye)];
    const P2 = [-back[0], -back[1], -back[2], dot(back, eye)];
    return { right, up, back, eye, fx, fy, cx, cy, width, height, P0, P1, P2 };
  }

  // treecore.camera.look_at
  function lookAt(eye, target, worldUp, width, height, fovXRad) {
    let back = sub(eye, target);
    const n = norm(back);
    if (!(n > 0)) throw new Error('eye and target coincide');
    back = scale(back, 1 / n);
    let right = cross(worldUp, back);
    if (norm(right) < 1e-9) right = cross(Math.abs(back[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0], back);
    right = scale(right, 1 / norm(right));
    const trueUp = cross(back, right);
    const focal = 0.5 * width / Math.tan(0.5 * fovXRad);
    return makeCamera(right, trueUp, back, eye, focal, focal, width / 2, height / 2, width, height);
  }

  // treecore.bundle.orbit_camera: azimuth about the bundle's up from e1 towards e2
  function orbitCamera(h, orbit, width, height) {
    const az = orbit.az * Math.PI / 180;
    const el = Math.min(Math.max(orbit.el, -89), 89) * Math.PI / 180;
    const c = h.centre, d = orbit.dist, [e1, e2, up] = h.orbit_axes;
    const a = d * Math.cos(el) * Math.cos(az), b = d * Math.cos(el) * Math.sin(az), z = d * Math.sin(el);
    const eye = [0, 1, 2].map((i) => c[i] + a * e1[i] + b * e2[i] + z * up[i]);
    return lookAt(eye, c, up, width, height, orbit.fov !== null ? orbit.fov * Math.PI / 180
                                                                : fitFovX(h, width, height));
  }

  // treecore.bundle.OrbitDefaults.focal: the widest horizontal field of view that shows
  // both the photos' horizontal and vertical ones (a square view of portrait photos)
  function fitFovX(h, width, height) {
    const t = (deg) => Math.tan(0.5 * deg * Math.PI / 180);
    const focal = Math.min(0.5 * width / t(h.default_fov_deg),
                           0.5 * height / t(h.default_fov_y_deg ?? h.default_fov_deg));
    return 2 * Math.atan(0.5 * width / focal);
  }

  // a nerfstudio frame {transform_matrix, fl_x, fl_y, cx, cy} (camera-to-world, OpenGL axes)
  function frameCamera(f, width, height) {
    const m = f.transform_matrix;
    const col = (j) => [m[0][j], m[1][j], m[2][j]];
    const sx = width / (f.w || width), sy = height / (f.h || height);
    return makeCamera(col(0), col(1), col(2), col(3), f.fl_x * sx, (f.fl_y || f.fl_x) * sy,
                      (f.cx !== undefined ? f.cx : (f.w || width) / 2) * sx,
                      (f.cy !== undefined ? f.cy : (f.h || height) / 2) * sy, width, height);
  }

  // ------------------------------------------------------------------ shaders
  // Per cell: centre xyz and half edge; the blend weights of the two views (0: unused); per view
  // its RGB and alpha tiles (x | layer << 16, y). "instanced": one instanced quad per cell, the
  // cell data as instance attributes. "pulled": the same quad as 2 triangles per cell of one
  // plain draw, the cell data read from data textures (vertex pulling): SwiftShader (software
  // GL) pays per instance, so this path is its fast one.
  const VS = (pulled) => `#version 300 es
precision highp float;
precision highp int;
${pulled ? `
uniform highp sampler2D u_cellF;          // 2 texels per cell: (centre, half edge), (wa, wb, match, -)
uniform highp isampler2D u_cellI;         // 2 texels per cell: tiles of view A, of view B
const int CORNER[6] = int[6](0, 1, 2, 2, 1, 3);
` : `
layout(location = 0) in vec2 a_corner;
layout(location = 1) in vec4 a_cell;
layout(location = 2) in vec3 a_w;
layout(location = 3) in ivec4 a_ta;
layout(location = 4) in ivec4 a_tb;
`}uniform vec4 u_P0, u_P1, u_P2;            // cv_from_world rows
uniform vec4 u_intr;                      // fx fy cx cy
uniform vec3 u_right, u_up, u_eye;
uniform vec2 u_size;                      // width, height (pixels)
uniform bool u_area;                      // "area" billboard rule
flat out vec4 v_rect;
flat out vec3 v_w;
flat out ivec4 v_ta, v_tb;
void main() {
${pulled ? `
  int cell = gl_VertexID / 6;
  int kc = CORNER[gl_VertexID - 6 * cell];
  vec2 a_corner = vec2(float(kc & 1), float(kc >> 1));
  ivec2 t0 = ivec2((2 * cell) & 4095, (2 * cell) >> 12), t1 = t0 + ivec2(1, 0);
  vec4 a_cell = texelFetch(u_cellF, t0, 0);
  vec3 a_w = texelFetch(u_cellF, t1, 0).xyz;
  ivec4 a_ta = texelFetch(u_cellI, t0, 0);
  ivec4 a_tb = texelFetch(u_cellI, t1, 0);
` : ''}
  vec3 c = a_cell.xyz;
  float hb = a_cell.w;
  if (u_area) {
    vec3 d = u_eye - c;
    float n = length(d);
    if (n > 0.0) hb *= sqrt((abs(d.x) + abs(d.y) + abs(d.z)) / n);
  }
  float u0 = 1e30, u1 = -1e30, v0 = 1e30, v1 = -1e30;
  bool ok = true;
  for (int k = 0; k < 4; k++) {
    float sx = (k & 1) == 0 ? -1.0 : 1.0;
    float sy = (k & 2) == 0 ? -1.0 : 1.0;
    vec4 p = vec4(c + hb * (sx * u_right + sy * u_up), 1.0);
    float zc = dot(u_P2, p);
    if (zc <= 0.0) { ok = false; zc = 1.0; }
    float u = u_intr.x * (dot(u_P0, p) / zc) + u_intr.z;
    float v = u_intr.y * (dot(u_P1, p) / zc) + u_intr.w;
    u0 = min(u0, u); u1 = max(u1, u); v0 = min(v0, v); v1 = max(v1, v);
  }
  ok = ok && u1 > 0.0 && u0 < u_size.x && v1 > 0.0 && v0 < u_size.y;
  ok = ok && (u1 - u0) < 4.0 * u_size.x + 16.0 && (v1 - v0) < 4.0 * u_size.y + 16.0;
  // pixels whose centres lie in [lo, hi), at least the one under the middle (_pixel_range)
  float ja = floor(u0 + 0.5), jb = floor(u1 + 0.5);
  if (jb <= ja) { ja = floor(0.5 * (u0 + u1)); jb = ja + 1.0; }
  float ia = floor(v0 + 0.5), ib = floor(v1 + 0.5);
  if (ib <= ia) { ia = floor(0.5 * (v0 + v1)); ib = ia + 1.0; }
  ja = max(ja, 0.0); jb = min(jb, u_size.x); ia = max(ia, 0.0); ib = min(ib, u_size.y);
  ok = ok && jb > ja && ib > ia && (a_w.x > 0.0 || a_w.y > 0.0);
  if (!ok) { gl_Position = vec4(2.0, 2.0, 2.0, 1.0); return; }
  float px = mix(ja, jb, a_corner.x), py = mix(ia, ib, a_corner.y);
  gl_Position = vec4(2.0 * px / u_size.x - 1.0, 1.0 - 2.0 * py / u_size.y, 0.0, 1.0);
  v_rect = vec4(u0, u1, v0, v1);
  v_w = a_w;
  v_ta = a_ta;
  v_tb = a_tb;
}`;

  const FS = `#version 300 es
precision highp float;
precision highp int;
precision highp sampler2DArray;
uniform sampler2DArray u_rgb;             // RGB8 atlas pages (every level)
uniform sampler2DArray u_alpha;           // R8 atlas pages
uniform int u_M;                          // texture size M
uniform float u_height;
uniform bool u_areaFilter;
uniform float u_spread;
uniform float u_blend;
flat in vec4 v_rect;
flat in vec3 v_w;
flat in ivec4 v_ta, v_tb;
out vec4 o_color;
// 1-D texel taps of _kernels._taps without arrays: the weight of texel k, for k in [lo, hi].
// Magnified (or filter "bilinear"): bilinear at texel centres k + 0.5, clamp to edge. Minified:
// the box filter of the pixel's footprint [s - sc/2, s + sc/2) over the texels taken as intervals
// of half-width sp around their centres (sp 0: the texels whose centres are in the footprint),
// the texture extended by repeating its edge texels (e0, e1: the weight beyond each edge),
// normalised.
struct Taps { int lo; int hi; bool box; float a; int k0; int k1; float s0; float s1; float sp;
              float e0; float e1; float inv; };
float boxWeight(Taps t, int k) {
  float c = float(k) + 0.5;
  if (t.sp > 0.0) return max(min(c + t.sp, t.s1) - max(c - t.sp, t.s0), 0.0);
  return (t.s0 <= c && c < t.s1) ? 1.0 : 0.0;
}
Taps taps(float s, float sc, float sp) {
  Taps t;
  int size = u_M;
  t.box = u_areaFilter && sc > 1.0;
  if (!t.box) {
    float fs = s - 0.5; float f0 = floor(fs); t.a = fs - f0; int k = int(f0);
    t.k0 = clamp(k, 0, size - 1); t.k1 = clamp(k + 1, 0, size - 1);
    t.lo = min(t.k0, t.k1); t.hi = max(t.k0, t.k1);
    return t;
  }
  t.s0 = s - 0.5 * sc; t.s1 = s + 0.5 * sc; t.sp = sp;
  int first = int(ceil(t.s0 - 0.5 - sp)), last = int(ceil(t.s1 - 0.5 + sp)) - 1;
  t.e0 = 0.0; t.e1 = 0.0;
  for (int k = first; k < 0; k++) t.e0 += boxWeight(t, k);
  for (int k = max(first, size); k <= last; k++) t.e1 += boxWeight(t, k);
  t.lo = clamp(first, 0, size - 1);
  t.hi = clamp(last, 0, size - 1);
  float total = t.e0 + t.e1;
  for (int k = t.lo; k <= t.hi; k++) total += boxWeight(t, k);
  if (total <= 0.0) {           // nothing overlaps: the nearest texel, as a bilinear tap of weight 1
    t.box = false; t.a = 0.0; t.k0 = clamp(int(floor(s)), 0, size - 1); t.k1 = t.k0;
    t.lo = t.k0; t.hi = t.k0;
    return t;
  }
  t.inv = 1.0 / total;
  return t;
}
float tapWeight(Taps t, int k) {
  if (!t.box) return (k == t.k0 ? 1.0 - t.a : 0.0) + (k == t.k1 ? t.a : 0.0);
  float w = boxWeight(t, k);
  if (k == 0) w += t.e0;
  if (k == u_M - 1) w += t.e1;
  return w * t.inv;
}
vec4 filtered(ivec4 t, Taps tr, Taps tc) {
  if (t.z < 0) return vec4(0.0);   // a clear texture (no slot): it blends as zeros
  ivec3 rb = ivec3(t.x & 0xFFFF, t.y, t.x >> 16);
  ivec3 ab = ivec3(t.z & 0xFFFF, t.w, t.z >> 16);
  vec4 acc = vec4(0.0);
  for (int y = tr.lo; y <= tr.hi; y++) {
    float wy = tapWeight(tr, y);
    for (int x = tc.lo; x <= tc.hi; x++) {
      float a = texelFetch(u_alpha, ab + ivec3(x, y, 0), 0).r;
      float k = wy * tapWeight(tc, x) * a;
      if (k == 0.0) continue;
      acc.rgb += k * texelFetch(u_rgb, rb + ivec3(x, y, 0), 0).rgb;
      acc.a += k;
    }
  }
  return acc;
}
void main() {
  float j = floor(gl_FragCoord.x);
  float i = u_height - 1.0 - floor(gl_FragCoord.y);
  float su = float(u_M) / max(v_rect.y - v_rect.x, 1e-12);
  float sv = float(u_M) / max(v_rect.w - v_rect.z, 1e-12);
  float wn = max(v_w.x, v_w.y);   // texels are points only on an input view's own pixels
  float sp = max(0.5 * (1.0 - wn * v_w.z), u_spread * min(1.0, 2.0 * (1.0 - wn)));
  Taps tc = taps((j + 0.5 - v_rect.x) * su, su, sp);
  Taps tr = taps((i + 0.5 - v_rect.z) * sv, sv, sp);
  vec4 a = v_w.x > 0.0 ? filtered(v_ta, tr, tc) : vec4(0.0);
  vec4 b = v_w.y > 0.0 ? filtered(v_tb, tr, tc) : vec4(0.0);
  vec4 acc = v_w.x * a + v_w.y * b;
  if (acc.a <= 0.0) discard;
  if (v_w.x > 0.0 && v_w.y > 0.0 && u_blend > 0.0) {  // render/_kernels._blend
    float geo = pow(a.a, v_w.x) * pow(b.a, v_w.y);
    acc *= ((1.0 - u_blend) * acc.a + u_blend * geo) / acc.a;
  }
  o_color = acc;
}`;

  const PRESENT_VS = `#version 300 es
void main() {
  vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
  gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}`;
  const PRESENT_FS = `#version 300 es
precision highp float;
uniform sampler2D u_img;
out vec4 o_color;
void main() { o_color = vec4(texelFetch(u_img, ivec2(gl_FragCoord.xy), 0).rgb, 1.0); }`;

  // The volume guide (treecore/render/guide.py): where the billboards cover a pixel or one of its
  // 8 neighbours, the ray through its centre is traced through the finest cells (Eq. 1/2 with the
  // sub-cell hull and density, render/_volume_kernels._render_volume, every finest cell crossed in
  // turn); alpha = (1 - share) a_billboards + share a_volume, the colour the billboards' (straight)
  // where their alpha > 1e-4, else the volume's; the result over the background.
  const GUIDE_FS = `#version 300 es
precision highp float;
precision highp int;
precision highp isampler3D;
precision highp usampler2D;
uniform sampler2D u_img;                  // the billboards, premultiplied, over transparent black
uniform isampler3D u_index;               // per finest cell (x, y, z): its row in the volume data, -1 empty
uniform highp sampler2D u_volF;           // 18 texels a cell: (t, phi, r, g), (b, -, -, -), 16 of density
uniform usampler2D u_volU;                // 4 texels a cell: its 16 hull words
uniform ivec3 u_lo, u_hi;                 // the occupied cells' bounding box, finest-cell indices
uniform bool u_weighted;
uniform float u_tFloor, u_share, u_height;
uniform vec3 u_bg, u_eyeG, u_right, u_up, u_back;   // eye in grid units; camera axes
uniform vec4 u_intr;                      // fx fy cx cy
out vec4 o_color;
const float EPS = 1e-5;                   // grid units (float32 rays; the CPU's float64 walk: 1e-7)
const int HULL_STEPS = 16;                // render/_volume_kernels.HULL_STEPS
vec4 fetchF(int k) { return texelFetch(u_volF, ivec2(k & 4095, k >> 12), 0); }
float density(int c, int unit) { return fetchF(18 * c + 2 + (unit >> 2))[unit & 3]; }
bool inHull(int c, ivec3 q) {
  int b = (q.x * 8 + q.y) * 8 + q.z;
  int k = 4 * c + (b >> 7);
  uint word = texelFetch(u_volU, ivec2(k & 4095, k >> 12), 0)[(b >> 5) & 3];
  return ((word >> uint(b & 31)) & 1u) != 0u;
}
// sum over HULL_STEPS midpoints of [s0, s0 + len) in the hull of cell c (lowest corner g) of the
// density factor there, times len / HULL_STEPS (render/_volume_kernels._hull_length)
float hullLength(vec3 o, vec3 d, float s0, float len, int c, ivec3 g) {
  float inside = 0.0;
  for (int q = 0; q < HULL_STEPS; q++) {
    vec3 f = o + d * (s0 + (float(q) + 0.5) / float(HULL_STEPS) * len) - vec3(g);
    ivec3 sc = clamp(ivec3(floor(f * 8.0)), 0, 7);
    if (inHull(c, sc)) inside += density(c, ((sc.x >> 1) * 4 + (sc.y >> 1)) * 4 + (sc.z >> 1));
  }
  return len * inside / float(HULL_STEPS);
}
vec4 traceVolume(vec3 o, vec3 d) {        // premultiplied RGB, alpha
  // the ray clipped to the occupied cells' box (traversal/_kernels._clip_to_box; outside it every
  // cell is empty, so the crossings are those of the whole grid)
  float sIn = 0.0, sOut = 1e30;
  vec3 lo = vec3(u_lo), hi = vec3(u_hi + 1);
  for (int a = 0; a < 3; a++) {
    if (d[a] == 0.0) { if (o[a] < lo[a] || o[a] > hi[a]) return vec4(0.0); continue; }
    float s0 = (lo[a] - o[a]) / d[a], s1 = (hi[a] - o[a]) / d[a];
    sIn = max(sIn, min(s0, s1)); sOut = min(sOut, max(s0, s1));
  }
  if (!(sIn < sOut)) return vec4(0.0);
  ivec3 g = clamp(ivec3(floor(o + d * (sIn + EPS))), u_lo, u_hi);
  ivec3 stp = ivec3(sign(d));
  float s = sIn, trans = 1.0;
  vec3 rgb = vec3(0.0);
  ivec3 span = u_hi - u_lo + 1;
  for (int it = 0; it < span.x + span.y + span.z + 3; it++) {
    vec3 exits = vec3(1e30);
    for (int a = 0; a < 3; a++) if (d[a] != 0.0) exits[a] = (float(g[a] + (d[a] > 0.0 ? 1 : 0)) - o[a]) / d[a];
    float sExit = min(min(min(exits.x, exits.y), exits.z), sOut);
    int c = texelFetch(u_index, g, 0).r;
    float len = sExit - s;
    if (c >= 0 && len > 0.0) {
      vec4 cell = fetchF(18 * c);
      float phi = cell.y;
      if (phi > 0.0) {                      // cells outside every silhouette are empty
        float le = hullLength(o, d, s, len, c, g) / phi;
        if (!u_weighted) le /= max(len, 1e-12);
        float tc = pow(max(cell.x, u_tFloor), le);
        float a = (1.0 - tc) * trans;
        rgb += a * vec3(cell.z, cell.w, fetchF(18 * c + 1).x);
        trans *= tc;
        if (trans < 1e-6) break;
      }
    }
    if (sExit >= sOut) break;
    int axis = exits.x <= exits.y && exits.x <= exits.z ? 0 : (exits.y <= exits.z ? 1 : 2);
    g[axis] += stp[axis];
    if (g[axis] < u_lo[axis] || g[axis] > u_hi[axis]) break;
    s = sExit;
  }
  return vec4(rgb, 1.0 - trans);
}
void main() {
  ivec2 p = ivec2(gl_FragCoord.xy), size = textureSize(u_img, 0);
  vec4 bb = texelFetch(u_img, p, 0);
  bool near = false;
  for (int dy = -1; dy <= 1; dy++) for (int dx = -1; dx <= 1; dx++) {
    ivec2 r = p + ivec2(dx, dy);
    if (all(greaterThanEqual(r, ivec2(0))) && all(lessThan(r, size)) && texelFetch(u_img, r, 0).a > 0.0) near = true;
  }
  float aB = clamp(bb.a, 0.0, 1.0);
  vec3 rgbB = aB > 1e-8 ? clamp(bb.rgb / aB, 0.0, 1.0) : vec3(0.0);
  float aV = 0.0;
  vec3 rgbV = vec3(0.0);
  if (near) {
    float j = gl_FragCoord.x - 0.5, i = u_height - gl_FragCoord.y - 0.5;   // pixel (column, row)
    vec3 d = normalize((j + 0.5 - u_intr.z) / u_intr.x * u_right - (i + 0.5 - u_intr.w) / u_intr.y * u_up - u_back);
    vec4 v = traceVolume(u_eyeG, d);
    aV = clamp(v.a, 0.0, 1.0);
    rgbV = aV > 1e-6 ? clamp(v.rgb / max(v.a, 1e-6), 0.0, 1.0) : vec3(0.0);
  }
  vec3 rgb = aB > 1e-4 ? rgbB : rgbV;
  float alpha = (1.0 - u_share) * aB + u_share * aV;
  o_color = vec4(rgb * alpha + (1.0 - alpha) * u_bg, 1.0);
}`;

  function compile(gl, vs, fs) {
    const prog = gl.createProgram();
    for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
      const sh = gl.createShader(type);
      gl.shaderSource(sh, src);
      gl.compileShader(sh);
      if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) throw new Error('shader: ' + gl.getShaderInfoLog(sh));
      gl.attachShader(prog, sh);
    }
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error('link: ' + gl.getProgramInfoLog(prog));
    const uni = {};
    const n = gl.getProgramParameter(prog, gl.ACTIVE_UNIFORMS);
    for (let k = 0; k < n; k++) {
      const info = gl.getActiveUniform(prog, k);
      uni[info.name] = gl.getUniformLocation(prog, info.name);
    }
    return { prog, uni };
  }

  // ------------------------------------------------------------------ data
  async function loadLevels(h) {
    const out = [];
    const [x0, y0, z0] = h.box_min;
    for (const lv of h.levels) {
      const buf = await (await fetchData(lv.table)).arrayBuffer();
      if (buf.byteLength !== lv.bytes) throw new Error(`${lv.table}: ${buf.byteLength} bytes, expected ${lv.bytes}`);
      const m = lv.cells, nv = h.n_views, o = lv.offsets;
      const coords = new Int32Array(buf, o.coords, 3 * m);
      const size = h.side / Math.pow(3, lv.level);
      const centres = new Float64Array(3 * m);
      for (let c = 0; c < m; c++) {     // Grid.centres: box_min + (coords + 0.5) * cell_size
        centres[3 * c] = x0 + (coords[3 * c] + 0.5) * size;
        centres[3 * c + 1] = y0 + (coords[3 * c + 1] + 0.5) * size;
        centres[3 * c + 2] = z0 + (coords[3 * c + 2] + 0.5) * size;
      }
      out.push({
        level: lv.level, m, cellSize: size, centres,
        parent: new Int32Array(buf, o.parent, m),
        rgbSlot: new Int32Array(buf, o.rgb_slot, nv * m),
        alphaSlot: new Int32Array(buf, o.alpha_slot, nv * m),
        valid: new Uint8Array(buf, o.valid, nv * m),
        atlas: lv.atlas, depth: new Float64Array(m), drawn: new Uint8Array(m), covered: new Uint8Array(m),
        // focal length (pixels) at which each view's textures were sampled; NaN: unknown
        focal: Float64Array.from(h.views, (v, k) => {
          const s = (lv.working_scale || [])[k];
          return s > 0 ? Math.sqrt(v.fx * (v.fy || v.fx)) * s : NaN;
        }),
      });
    }
    return out;
  }

  async function decode(url) {
    const blob = await (await fetchData(url)).blob();
    return createImageBitmap(blob, { premultiplyAlpha: 'none', colorSpaceConversion: 'none' });
  }

  // Every level's pages of one kind into one TEXTURE_2D_ARRAY; returns the layer of each page.
  async function uploadAtlas(gl, levels, kind) {
    const pages = [];
    for (const lv of levels) {
      lv.atlas[kind].layer0 = pages.length;
      for (const pg of lv.atlas[kind].pages) pages.push(pg);
    }
    const w = Math.max(1, ...pages.map((p) => p.width));
    const hgt = Math.max(1, ...pages.map((p) => p.height));
    const tex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D_ARRAY, tex);
    const internal = kind === 'rgb' ? gl.RGB8 : gl.R8;
    const format = kind === 'rgb' ? gl.RGB : gl.RED;
    gl.texStorage3D(gl.TEXTURE_2D_ARRAY, 1, internal, w, hgt, Math.max(1, pages.length));
    for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) gl.texParameteri(gl.TEXTURE_2D_ARRAY, p, gl.NEAREST);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.pixelStorei(gl.UNPACK_COLORSPACE_CONVERSION_WEBGL, gl.NONE);
    gl.pixelStorei(gl.UNPACK_PREMULTIPLY_ALPHA_WEBGL, false);
    gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false);
    const bitmaps = await Promise.all(pages.map((p) => decode(p.url)));
    bitmaps.forEach((bmp, layer) => {
      gl.texSubImage3D(gl.TEXTURE_2D_ARRAY, 0, 0, 0, layer, bmp.width, bmp.height, 1, format,
                       gl.UNSIGNED_BYTE, bmp);
      bmp.close();
    });
    return tex;
  }

  // The volume guide's model (viewer/data.volume_blob): the finest cells' index as a 3-D texture,
  // their transparency, hull fraction, colour and density factors and their hull words as data
  // textures. Returns null with a reason where this GPU cannot hold them.
  async function loadVolume(gl, v) {
    const n = v.cells_per_axis, m = v.cells;
    if (n > gl.getParameter(gl.MAX_3D_TEXTURE_SIZE)) return { reason: `${n}^3 cells exceed this GPU's 3-D textures` };
    const rowsF = Math.ceil(18 * m / 4096), rowsU = Math.ceil(4 * m / 4096);
    if (rowsF > gl.getParameter(gl.MAX_TEXTURE_SIZE)) return { reason: `${m} cells exceed this GPU's textures` };
    const buf = await (await fetchData(v.file)).arrayBuffer();
    if (buf.byteLength !== v.bytes) throw new Error(`${v.file}: ${buf.byteLength} bytes, expected ${v.bytes}`);
    const o = v.offsets;
    const coords = new Int32Array(buf, o.coords, 4 * m), cell = new Float32Array(buf, o.cell, 8 * m);
    const hull = new Uint32Array(buf, o.hull, 16 * m), dens = new Float32Array(buf, o.density, 64 * m);
    const index = new Int32Array(n * n * n).fill(-1);
    const lo = [n - 1, n - 1, n - 1], hi = [0, 0, 0];
    for (let c = 0; c < m; c++) {
      index[(coords[4 * c + 2] * n + coords[4 * c + 1]) * n + coords[4 * c]] = c;
      for (let a = 0; a < 3; a++) { lo[a] = Math.min(lo[a], coords[4 * c + a]); hi[a] = Math.max(hi[a], coords[4 * c + a]); }
    }
    const fdata = new Float32Array(4 * 4096 * rowsF);
    for (let c = 0; c < m; c++) {
      fdata.set(cell.subarray(8 * c, 8 * c + 8), 72 * c);
      fdata.set(dens.subarray(64 * c, 64 * c + 64), 72 * c + 8);
    }
    const udata = new Uint32Array(4 * 4096 * rowsU);
    udata.set(hull);
    const texIndex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_3D, texIndex);
    gl.texStorage3D(gl.TEXTURE_3D, 1, gl.R32I, n, n, n);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texSubImage3D(gl.TEXTURE_3D, 0, 0, 0, 0, n, n, n, gl.RED_INTEGER, gl.INT, index);
    for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) gl.texParameteri(gl.TEXTURE_3D, p, gl.NEAREST);
    const data2d = (internal, format, type, rows, arr) => {
      const t = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, t);
      gl.texStorage2D(gl.TEXTURE_2D, 1, internal, 4096, rows);
      gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, 4096, rows, format, type, arr);
      for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) gl.texParameteri(gl.TEXTURE_2D, p, gl.NEAREST);
      return t;
    };
    return { reason: null, lo, hi, texIndex, texF: data2d(gl.RGBA32F, gl.RGBA, gl.FLOAT, rowsF, fdata),
             texU: data2d(gl.RGBA32UI, gl.RGBA_INTEGER, gl.UNSIGNED_INT, rowsU, udata) };
  }

  // ------------------------------------------------------------------ the viewer
  async function main() {
    const h = await (await fetchData('header.json')).json();
    if (h.format !== 'treecore-viewer' || h.version !== 1) throw new Error(`unknown viewer data ${h.format} ${h.version}`);
    const state = {
      orbit: { az: num('az', h.default_azimuth_deg ?? 30), el: num('el', h.default_elevation_deg ?? 15),
               dist: num('dist', h.default_distance), fov: num('fov', null) },
      frame: q.get('camera') ? JSON.parse(q.get('camera')) : null,
      lod: q.get('lod') !== '0',
      texelPx: num('texel', h.texel_px),
      areaFilter: (q.get('filter') || 'area') !== 'bilinear',
      spread: Math.min(Math.max(num('spread', 1.0), 0.0), 4.0),
      blend: Math.min(Math.max(num('blend', 0.5), 0.0), 1.0),  // render.billboards.ALPHA_BLEND
      guide: Math.min(Math.max(num('guide', h.volume ? h.volume.guide : 0.0), 0.0), 1.0),  // RenderParams.guide
      perCell: q.get('views') === 'cell',
      bg: parseBg(q.get('bg')),
      fixedSize: q.has('w') || q.has('h'),
      width: Math.round(num('w', 0)), height: Math.round(num('h', 0)),
    };
    if (!['area', 'bilinear'].includes(q.get('filter') || 'area')) throw new Error(`filter=${q.get('filter')}: one of area, bilinear`);
    const home = JSON.parse(JSON.stringify(state.orbit));
    const gl = canvas.getContext('webgl2', { antialias: false, alpha: false, depth: false, stencil: false,
                                              premultipliedAlpha: false, preserveDrawingBuffer: true });
    if (!gl) throw new Error('WebGL2 is not available in this browser');
    const floatFb = q.get('fb') !== '8' && gl.getExtension('EXT_color_buffer_float');
    const float32Blend = floatFb && gl.getExtension('EXT_float_blend');

    const levels = await loadLevels(h);
    const texRgb = await uploadAtlas(gl, levels, 'rgb');
    const texAlpha = await uploadAtlas(gl, levels, 'alpha');
    const M = h.texture_size;
    const nv = h.n_views;
    const eyes = h.views.map((v) => v.eye);
    const tc = h.tree_centre;
    const totalCells = levels.reduce((s, lv) => s + lv.m, 0);

    const dbg = gl.getExtension('WEBGL_debug_renderer_info');
    const renderer = String(dbg ? gl.getParameter(dbg.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER));
    const drawMode = q.get('draw') || (/swiftshader/i.test(renderer) ? 'pulled' : 'instanced');
    if (!['instanced', 'pulled'].includes(drawMode)) throw new Error(`draw=${drawMode}: one of instanced, pulled`);
    const pulled = drawMode === 'pulled';
    const draw = compile(gl, VS(pulled), FS);
    const present = compile(gl, PRESENT_VS, PRESENT_FS);
    // the volume guide needs the bundle's volume (sub-cell hull and density fit) and a float
    // target; the billboards are drawn alone until volume.bin has arrived (368 bytes a cell)
    let vol = { reason: !h.volume ? 'the bundle has no sub-cell density fit' : !floatFb ? 'no float framebuffer'
      : 'loading the volume' };
    let guideProg = null;
    const volumeLoad = h.volume && floatFb ? loadVolume(gl, h.volume) : null;
    let share = 0;                    // the volume's share of the coverage in this frame
    // the cells' data in draw order: 8 floats (centre, half edge, wa, wb, -, -) and 8 ints
    // (tiles of view A, view B) per cell, capacity rounded to whole rows of the data textures
    const DATA_W = 4096;
    const cap = Math.ceil(2 * Math.max(totalCells, 1) / DATA_W) * DATA_W / 2;
    const instF = new Float32Array(8 * cap);
    const instI = new Int32Array(8 * cap);
    const vao = gl.createVertexArray();
    gl.bindVertexArray(vao);
    let bufF = null, bufI = null, texF = null, texI = null;
    if (pulled) {
      const rows = 2 * cap / DATA_W;
      texF = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, texF);
      gl.texStorage2D(gl.TEXTURE_2D, 1, gl.RGBA32F, DATA_W, rows);
      texI = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, texI);
      gl.texStorage2D(gl.TEXTURE_2D, 1, gl.RGBA32I, DATA_W, rows);
      for (const t of [texF, texI]) {
        gl.bindTexture(gl.TEXTURE_2D, t);
        for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) gl.texParameteri(gl.TEXTURE_2D, p, gl.NEAREST);
      }
    } else {
      const quad = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, quad);
      gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([0, 0, 1, 0, 0, 1, 1, 1]), gl.STATIC_DRAW);
      gl.enableVertexAttribArray(0);
      gl.vertexAttribPointer(0, 2, gl.FLOAT, false, 0, 0);
      bufF = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, bufF);
      gl.bufferData(gl.ARRAY_BUFFER, instF.byteLength, gl.DYNAMIC_DRAW);
      gl.enableVertexAttribArray(1); gl.vertexAttribPointer(1, 4, gl.FLOAT, false, 32, 0);
      gl.enableVertexAttribArray(2); gl.vertexAttribPointer(2, 3, gl.FLOAT, false, 32, 16);
      bufI = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, bufI);
      gl.bufferData(gl.ARRAY_BUFFER, instI.byteLength, gl.DYNAMIC_DRAW);
      gl.enableVertexAttribArray(3); gl.vertexAttribIPointer(3, 4, gl.INT, 32, 0);
      gl.enableVertexAttribArray(4); gl.vertexAttribIPointer(4, 4, gl.INT, 32, 16);
      for (let a = 1; a <= 4; a++) gl.vertexAttribDivisor(a, 1);
    }
    function upload(n) {
      if (pulled) {
        const rows = Math.ceil(2 * Math.max(n, 1) / DATA_W);
        gl.bindTexture(gl.TEXTURE_2D, texF);
        gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, DATA_W, rows, gl.RGBA, gl.FLOAT, instF, 0);
        gl.bindTexture(gl.TEXTURE_2D, texI);
        gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, DATA_W, rows, gl.RGBA_INTEGER, gl.INT, instI, 0);
      } else {
        gl.bindBuffer(gl.ARRAY_BUFFER, bufF);
        gl.bufferSubData(gl.ARRAY_BUFFER, 0, instF, 0, 8 * n);
        gl.bindBuffer(gl.ARRAY_BUFFER, bufI);
        gl.bufferSubData(gl.ARRAY_BUFFER, 0, instI, 0, 8 * n);
      }
    }

    let fbo = null, fboTex = null, fboW = 0, fboH = 0;
    function ensureTarget(w, hh) {
      if (!floatFb || (fbo && fboW === w && fboH === hh)) return;
      if (fbo) { gl.deleteFramebuffer(fbo); gl.deleteTexture(fboTex); }
      fboTex = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, fboTex);
      gl.texStorage2D(gl.TEXTURE_2D, 1, float32Blend ? gl.RGBA32F : gl.RGBA16F, w, hh);
      for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) gl.texParameteri(gl.TEXTURE_2D, p, gl.NEAREST);
      fbo = gl.createFramebuffer();
      gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
      gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, fboTex, 0);
      if (gl.checkFramebufferStatus(gl.FRAMEBUFFER) !== gl.FRAMEBUFFER_COMPLETE) throw new Error('float framebuffer incomplete');
      gl.bindFramebuffer(gl.FRAMEBUFFER, null);
      fboW = w; fboH = hh;
    }

    function currentCamera() {
      let w = state.width, hh = state.height;
      if (!state.fixedSize) {
        const dpr = window.devicePixelRatio || 1;
        w = Math.max(16, Math.round(window.innerWidth * dpr));
        hh = Math.max(16, Math.round(window.innerHeight * dpr));
      } else {
        if (!(w > 0)) w = hh; if (!(hh > 0)) hh = w;
      }
      if (canvas.width !== w || canvas.height !== hh) {
        canvas.width = w; canvas.height = hh;
        const dpr = state.fixedSize ? 1 : (window.devicePixelRatio || 1);
        canvas.style.width = (w / dpr) + 'px'; canvas.style.height = (hh / dpr) + 'px';
      }
      return state.frame ? frameCamera(state.frame, w, hh) : orbitCamera(h, state.orbit, w, hh);
    }

    // Level of detail: the cells to draw (treecore.lod.select_cells)
    function selectCells(cam) {
      const limit = state.texelPx * M;
      const P2 = cam.P2;
      for (let k = levels.length - 1; k >= 0; k--) {
        const lv = levels[k], above = k + 1 < levels.length ? levels[k + 1] : null;
        const c = lv.centres, depth = lv.depth;
        for (let i = 0; i < lv.m; i++) {
          depth[i] = P2[0] * c[3 * i] + P2[1] * c[3 * i + 1] + P2[2] * c[3 * i + 2] + P2[3];
          const covered = above !== null && lv.parent[i] >= 0 &&
            (above.covered[lv.parent[i]] || above.drawn[lv.parent[i]]) ? 1 : 0;
          lv.covered[i] = covered;
          if (k === 0) lv.drawn[i] = state.lod || levels.length === 1 ? (covered ? 0 : 1) : 1;
          else if (!state.lod) lv.drawn[i] = 0;
          else lv.drawn[i] = !covered && depth[i] > 0 && cam.fx * lv.cellSize / depth[i] <= limit ? 1 : 0;
        }
      }
    }

    // The two closest views and their weights (render/_kernels._choose_views)
    const ang = new Float64Array(nv), viewOrder = new Int32Array(nv);
    function unit(v) { const n = norm(v); return n > 0 ? scale(v, 1 / n) : v; }
    function viewAngles(origin, eye) {
      const nd = unit(sub(eye, origin));
      for (let v = 0; v < nv; v++) {
        const d = unit(sub(eyes[v], origin));
        ang[v] = Math.acos(Math.min(Math.max(dot(nd, d), -1), 1));
      }
    }
    function sortViews() {
      for (let v = 0; v < nv; v++) viewOrder[v] = v;
      viewOrder.sort((a, b) => (ang[a] - ang[b]) || (a - b));
    }
    const pick = { v0: -1, v1: -1, w0: 0, w1: 0 };
    // lv null: every view counts (as render/guide.midway asks of _choose_views)
    function choose(lv, c) {
      let b0 = -1, b1 = -1, b2 = -1;
      for (let k = 0; k < nv; k++) {
        const v = viewOrder[k];
        if (lv && !lv.valid[v * lv.m + c]) continue;
        if (b0 < 0) b0 = v; else if (b1 < 0) b1 = v; else { b2 = v; break; }
      }
      pick.v0 = b0; pick.v1 = b1; pick.w0 = 0; pick.w1 = 0;
      if (b0 < 0) return false;
      const a0 = ang[b0];
      if (b1 < 0 || a0 < 1e-7) { pick.w0 = 1; pick.v1 = -1; return true; }
      const a1 = ang[b1];
      let r0, r1;
      if (b2 < 0) { r0 = 1 / a0; r1 = 1 / a1; } else {
        const a2 = ang[b2];
        r0 = Math.max(1 - a0 / a2, 0) / a0; r1 = Math.max(1 - a1 / a2, 0) / a1;
      }
      const s = r0 + r1;
      if (s <= 0) { pick.w0 = 0.5; pick.w1 = 0.5; } else { pick.w0 = r0 / s; pick.w1 = r1 / s; }
      return true;
    }

    function tile(atlas, slot) {          // slot -> (x | layer << 16, y) in the texture array
      const r = slot % atlas.per_page;
      const layer = atlas.layer0 + Math.floor(slot / atlas.per_page);
      return [((r % atlas.columns) * M) | (layer << 16), Math.floor(r / atlas.columns) * M];
    }

    const candLevel = new Uint8Array(totalCells), candIndex = new Int32Array(totalCells);
    const candDepth = new Float64Array(totalCells);
    let order = new Uint32Array(totalCells);
    let nDraw = 0;
    const levelCounts = {};

    // render/billboards.pixel_match: how closely the camera's pixels match each view's textures'
    const MATCH_OCTAVES = 0.25;
    function pixelMatch(lv, cam, v) {
      const oct = Math.abs(Math.log2(Math.sqrt(cam.fx * cam.fy) / lv.focal[v]));
      return Number.isFinite(oct) ? Math.min(Math.max(1 - oct / MATCH_OCTAVES, 0), 1) : 0;
    }

    // render/guide.midway: 2 (1 - w), w the larger weight of the two input views closest in
    // direction from the tree centre (every view counts), so 0 at an input view, 1 midway
    function midway(cam) {
      viewAngles(tc, cam.eye); sortViews();
      if (!choose(null, 0)) return 0;
      return Math.min(Math.max(2 * (1 - Math.max(pick.w0, pick.w1)), 0), 1);
    }

    function prepare(cam) {
      share = guideProg && state.guide > 0 ? state.guide * midway(cam) : 0;
      selectCells(cam);
      if (!state.perCell) { viewAngles(tc, cam.eye); sortViews(); }
      let n = 0;
      for (let k = 0; k < levels.length; k++) {
        const lv = levels[k];
        let cnt = 0;
        for (let i = 0; i < lv.m; i++) {
          if (!lv.drawn[i]) continue;
          candLevel[n] = k; candIndex[n] = i; candDepth[n] = lv.depth[i]; n++; cnt++;
        }
        levelCounts[lv.level] = cnt;
      }
      const ord = order.subarray(0, n);
      for (let i = 0; i < n; i++) ord[i] = i;
      ord.sort((a, b) => (candDepth[b] - candDepth[a]) || (a - b));   // back to front, stable
      let w = 0;
      for (let r = 0; r < n; r++) {
        const t = ord[r];
        const lv = levels[candLevel[t]], c = candIndex[t];
        if (state.perCell) {
          viewAngles([lv.centres[3 * c], lv.centres[3 * c + 1], lv.centres[3 * c + 2]], cam.eye);
          sortViews();
        }
        if (!choose(lv, c)) continue;
        const base = w * 8;
        instF[base] = lv.centres[3 * c]; instF[base + 1] = lv.centres[3 * c + 1];
        instF[base + 2] = lv.centres[3 * c + 2]; instF[base + 3] = 0.5 * lv.cellSize;
        const views = [[pick.v0, pick.w0], [pick.v1, pick.w1]];
        instF[base + 6] = pixelMatch(lv, cam, pick.w0 >= pick.w1 ? pick.v0 : pick.v1);
        for (let s = 0; s < 2; s++) {
          const [v, wt] = views[s];
          const o = base + 4 * s;
          const as = v >= 0 ? lv.alphaSlot[v * lv.m + c] : -1;
          const rs = v >= 0 ? lv.rgbSlot[v * lv.m + c] : -1;
          if (as >= 0 && rs >= 0 && wt > 0) {
            const [rx, ry] = tile(lv.atlas.rgb, rs), [ax, ay] = tile(lv.atlas.alpha, as);
            instI[o] = rx; instI[o + 1] = ry; instI[o + 2] = ax; instI[o + 3] = ay;
            instF[base + 4 + s] = wt;
          } else if (v >= 0 && wt > 0 && lv.valid[v * lv.m + c]) {
            // the view has the texture, with no texel above 0, so no slot: zeros in the blend
            // (render/_kernels.CLEAR_SLOT)
            instI[o] = 0; instI[o + 1] = 0; instI[o + 2] = -1; instI[o + 3] = 0;
            instF[base + 4 + s] = wt;
          } else {
            instI[o] = 0; instI[o + 1] = 0; instI[o + 2] = 0; instI[o + 3] = 0;
            instF[base + 4 + s] = 0;
          }
        }
        w++;
      }
      nDraw = w;
      upload(w);
    }

    function drawFrame(cam) {
      const [br, bgc, bb] = state.bg;
      const W = cam.width, H = cam.height;
      ensureTarget(W, H);
      gl.bindFramebuffer(gl.FRAMEBUFFER, floatFb ? fbo : null);
      gl.viewport(0, 0, W, H);
      gl.disable(gl.DEPTH_TEST);
      if (share > 0) gl.clearColor(0, 0, 0, 0);   // the guide needs the billboards' own alpha
      else gl.clearColor(br, bgc, bb, 1);   // "over" is associative: compositing onto the background
      gl.clear(gl.COLOR_BUFFER_BIT);
      gl.useProgram(draw.prog);
      const u = draw.uni;
      gl.uniform4f(u.u_P0, ...cam.P0); gl.uniform4f(u.u_P1, ...cam.P1); gl.uniform4f(u.u_P2, ...cam.P2);
      gl.uniform4f(u.u_intr, cam.fx, cam.fy, cam.cx, cam.cy);
      gl.uniform3f(u.u_right, ...cam.right); gl.uniform3f(u.u_up, ...cam.up); gl.uniform3f(u.u_eye, ...cam.eye);
      gl.uniform2f(u.u_size, W, H);
      gl.uniform1i(u.u_area, h.billboard === 'area' ? 1 : 0);
      gl.uniform1i(u.u_M, M);
      gl.uniform1f(u.u_height, H);
      gl.uniform1i(u.u_areaFilter, state.areaFilter ? 1 : 0);
      gl.uniform1f(u.u_spread, state.spread);
      gl.uniform1f(u.u_blend, state.blend);
      gl.activeTexture(gl.TEXTURE0); gl.bindTexture(gl.TEXTURE_2D_ARRAY, texRgb); gl.uniform1i(u.u_rgb, 0);
      gl.activeTexture(gl.TEXTURE1); gl.bindTexture(gl.TEXTURE_2D_ARRAY, texAlpha); gl.uniform1i(u.u_alpha, 1);
      if (pulled) {
        gl.activeTexture(gl.TEXTURE2); gl.bindTexture(gl.TEXTURE_2D, texF); gl.uniform1i(u.u_cellF, 2);
        gl.activeTexture(gl.TEXTURE3); gl.bindTexture(gl.TEXTURE_2D, texI); gl.uniform1i(u.u_cellI, 3);
      }
      gl.enable(gl.BLEND);
      gl.blendFunc(gl.ONE, gl.ONE_MINUS_SRC_ALPHA);        // premultiplied over
      gl.bindVertexArray(vao);
      if (nDraw && pulled) gl.drawArrays(gl.TRIANGLES, 0, 6 * nDraw);
      else if (nDraw) gl.drawArraysInstanced(gl.TRIANGLE_STRIP, 0, 4, nDraw);
      gl.disable(gl.BLEND);
      if (floatFb && share > 0) {
        gl.bindFramebuffer(gl.FRAMEBUFFER, null);
        gl.useProgram(guideProg.prog);
        const g = guideProg.uni, v = h.volume, cs = h.side / v.cells_per_axis;
        gl.activeTexture(gl.TEXTURE0); gl.bindTexture(gl.TEXTURE_2D, fboTex); gl.uniform1i(g.u_img, 0);
        gl.activeTexture(gl.TEXTURE1); gl.bindTexture(gl.TEXTURE_3D, vol.texIndex); gl.uniform1i(g.u_index, 1);
        gl.activeTexture(gl.TEXTURE2); gl.bindTexture(gl.TEXTURE_2D, vol.texF); gl.uniform1i(g.u_volF, 2);
        gl.activeTexture(gl.TEXTURE3); gl.bindTexture(gl.TEXTURE_2D, vol.texU); gl.uniform1i(g.u_volU, 3);
        gl.uniform3i(g.u_lo, ...vol.lo); gl.uniform3i(g.u_hi, ...vol.hi);
        gl.uniform1i(g.u_weighted, v.weighted ? 1 : 0);
        gl.uniform1f(g.u_tFloor, v.t_floor); gl.uniform1f(g.u_share, share); gl.uniform1f(g.u_height, H);
        gl.uniform3f(g.u_bg, br, bgc, bb);
        gl.uniform3f(g.u_eyeG, ...[0, 1, 2].map((a) => (cam.eye[a] - h.box_min[a]) / cs));
        gl.uniform3f(g.u_right, ...cam.right); gl.uniform3f(g.u_up, ...cam.up); gl.uniform3f(g.u_back, ...cam.back);
        gl.uniform4f(g.u_intr, cam.fx, cam.fy, cam.cx, cam.cy);
        gl.drawArrays(gl.TRIANGLES, 0, 3);
      } else if (floatFb) {
        gl.bindFramebuffer(gl.FRAMEBUFFER, null);
        gl.useProgram(present.prog);
        gl.activeTexture(gl.TEXTURE0); gl.bindTexture(gl.TEXTURE_2D, fboTex);
        gl.uniform1i(present.uni.u_img, 0);
        gl.drawArrays(gl.TRIANGLES, 0, 3);
      }
    }

    const px1 = new Uint8Array(4);
    const history = [];
    let dirty = true, lastKey = '';
    function frame() {
      const t0 = performance.now();
      const cam = currentCamera();
      const key = JSON.stringify([cam.P0, cam.P1, cam.P2, cam.fx, cam.width, cam.height, state.lod,
                                  state.texelPx, state.perCell]);
      if (key !== lastKey) { prepare(cam); lastKey = key; }
      const t1 = performance.now();
      drawFrame(cam);
      gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px1);   // waits for the GPU: true frame time
      const t2 = performance.now();
      api.frames++;
      const s = { frame_ms: t2 - t0, prepare_ms: t1 - t0, draw_ms: t2 - t1, cells: nDraw,
                  width: cam.width, height: cam.height, levels: { ...levelCounts },
                  framebuffer: floatFb ? (float32Blend ? 'RGBA32F' : 'RGBA16F') : 'RGBA8',
                  draw: drawMode, renderer, guide: share, guide_off: vol.reason };
      history.push(s.frame_ms); if (history.length > 30) history.shift();
      const mean = history.reduce((a, b) => a + b, 0) / history.length;
      api.stats = s;
      const lvText = Object.entries(levelCounts).filter(([, n]) => n > 0).reverse()
        .map(([l, n]) => `L${l}:${n}`).join(' ');
      statsEl.textContent = `frame ${s.frame_ms.toFixed(1)} ms (mean ${mean.toFixed(1)}; views+sort ` +
        `${s.prepare_ms.toFixed(1)}, GPU ${s.draw_ms.toFixed(1)})\n${nDraw} billboards [${lvText}] ` +
        `${cam.width}x${cam.height} LOD ${state.lod ? 'on' : 'off'} filter ${state.areaFilter ? 'area' : 'bilinear'} ` +
        `draw ${drawMode} guide ${vol.reason ? 'off (' + vol.reason + ')' : share.toFixed(2)}`;
      return s;
    }
    function schedule() {
      if (dirty) return;
      dirty = true;
      requestAnimationFrame(() => { dirty = false; try { frame(); } catch (e) { fail(e); } });
    }
    function changed() {
      if (!state.frame) {
        const p = new URLSearchParams(location.search);
        for (const [k, v] of [['az', state.orbit.az], ['el', state.orbit.el], ['dist', state.orbit.dist]]) {
          p.set(k, Number(v.toFixed(4)));
        }
        history.length = 0;
        window.history.replaceState(null, '', '?' + p.toString());
      }
      schedule();
    }

    // orbit and zoom
    let drag = null;
    canvas.addEventListener('pointerdown', (e) => {
      drag = { x: e.clientX, y: e.clientY };
      canvas.setPointerCapture(e.pointerId);
      canvas.classList.add('dragging');
      if (state.frame) {    // leave the given camera for the orbit closest to it
        const cam = currentCamera(), d = sub(cam.eye, h.centre), r = norm(d);
        const [e1, e2, up] = h.orbit_axes;
        state.orbit.dist = r;
        state.orbit.az = Math.atan2(dot(d, e2), dot(d, e1)) * 180 / Math.PI;
        state.orbit.el = Math.asin(Math.min(1, Math.max(-1, dot(d, up) / r))) * 180 / Math.PI;
        state.orbit.fov = 2 * Math.atan(0.5 * cam.width / cam.fx) * 180 / Math.PI;
        state.frame = null;
      }
    });
    canvas.addEventListener('pointermove', (e) => {
      if (!drag) return;
      state.orbit.az -= (e.clientX - drag.x) * 0.4;
      state.orbit.el = Math.min(89, Math.max(-89, state.orbit.el + (e.clientY - drag.y) * 0.4));
      drag = { x: e.clientX, y: e.clientY };
      changed();
    });
    const endDrag = () => { drag = null; canvas.classList.remove('dragging'); };
    canvas.addEventListener('pointerup', endDrag);
    canvas.addEventListener('pointercancel', endDrag);
    canvas.addEventListener('wheel', (e) => {
      e.preventDefault();
      state.frame = null;
      state.orbit.dist = Math.min(Math.max(state.orbit.dist * Math.exp(e.deltaY * 0.001), 0.05 * h.side), 500 * h.side);
      changed();
    }, { passive: false });
    window.addEventListener('keydown', (e) => {
      if (e.key === 'l' || e.key === 'L') { state.lod = !state.lod; schedule(); }
      else if (e.key === 'f' || e.key === 'F') { state.areaFilter = !state.areaFilter; lastKey = ''; schedule(); }
      else if (e.key === 'g' || e.key === 'G') {
        state.guide = state.guide > 0 ? 0 : (h.volume ? h.volume.guide : 0); lastKey = ''; schedule();
      }
      else if (e.key === 'r' || e.key === 'R') { state.frame = null; Object.assign(state.orbit, home); changed(); }
    });
    window.addEventListener('resize', () => schedule());

    // for tests and benchmarks
    api.header = h;
    api.state = state;
    api.render = () => { lastKey = ''; return frame(); };
    api.setOrbit = (o) => { state.frame = null; Object.assign(state.orbit, o); return api.render(); };
    api.benchmark = (n = 30, stepDeg = 3) => {
      const times = [];
      for (let k = 0; k < n; k++) { state.frame = null; state.orbit.az += stepDeg; times.push(frame().frame_ms); }
      const sorted = [...times].sort((a, b) => a - b);
      return { frames: n, median_ms: sorted[Math.floor(n / 2)], mean_ms: times.reduce((a, b) => a + b, 0) / n,
               min_ms: sorted[0], max_ms: sorted[n - 1], cells: nDraw, width: canvas.width, height: canvas.height,
               framebuffer: api.stats.framebuffer, draw: drawMode, renderer };
    };
    dirty = false;
    frame();
    if (volumeLoad) {
      vol = await volumeLoad;
      if (!vol.reason) guideProg = compile(gl, PRESENT_VS, GUIDE_FS);
      lastKey = '';
      frame();
    }
    body.dataset.ready = '1';
  }

  api.ready = main().catch(fail);
})();
