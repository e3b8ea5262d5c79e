// The avatarmav viewer: draws an exported avatar (docs/export-format.md) with WebGL2, the same image as the
// Python renderer (avatar/render.py, fast path) for the same camera, pose and expression: rays through pixel
// centres into canonical space (docs/conventions.md), bin-centre samples between the ray's entry into and exit
// from the canonical box, the occupancy grid's two skips, motion offsets, the appearance, alpha compositing
// over white front to back, a ray dropped once its transmittance is below a threshold after a segment of samples
// (the manifest's early_stop, as the Python renderer's).
"use strict";

(() => {
const WEIGHTS_WIDTH = 4096;  // texels per row of the MLP weights' texture

// ------------------------------------------------------------------------------------------ reading an export
function tensor(manifest, bin, name) {
  const e = manifest.tensors[name];
  if (!e) throw new Error(`the export has no tensor ${name}`);
  const count = e.shape.reduce((a, b) => a * b, 1);
  const bytes = new Uint8Array(bin, e.offset, e.length);
  let values;
  if (e.dtype === "float32") {
    values = new Float32Array(bin.slice(e.offset, e.offset + e.length));
  } else if (e.dtype === "bits") {
    values = new Float32Array(count);
    for (let i = 0; i < count; i++) values[i] = (bytes[i >> 3] >> (7 - (i & 7))) & 1;
  } else {
    const q = e.dtype === "uint8" ? bytes : new Uint16Array(bin.slice(e.offset, e.offset + e.length));
    const levels = e.dtype === "uint8" ? 255 : 65535;
    const rows = e.shape[0], per = count / rows;
    values = new Float32Array(count);
    for (let r = 0; r < rows; r++) {
      const span = e.high[r] > e.low[r] ? e.high[r] - e.low[r] : 1;
      for (let i = 0; i < per; i++) values[r * per + i] = e.low[r] + q[r * per + i] * (span / levels);
    }
  }
  return { shape: e.shape, values };
}

// level k of a (C, n, n, n) grid: every 2^k-th vertex (grids.py, _level)
function level(grid, channels, n, k) {
  const s = 1 << k, m = (n - 1) / s + 1, out = new Float32Array(channels * m * m * m);
  for (let c = 0; c < channels; c++)
    for (let z = 0; z < m; z++)
      for (let y = 0; y < m; y++)
        for (let x = 0; x < m; x++)
          out[((c * m + z) * m + y) * m + x] = grid[((c * n + z * s) * n + y * s) * n + x * s];
  return { values: out, size: m };
}

// ------------------------------------------------------------------------------------------ the shader
function glslFloat(x) { const s = String(x); return /[.e]/.test(s) ? s : `${s}.0`; }  // a GLSL float literal

function fragmentSource(m, stop) {  // stop: the manifest's early_stop
  const L = m.interp_levels, F = m.n_freqs, H = m.mlp_width;
  const FD = m.motion_freqs ?? F;                  // f_d's frequencies (sum; exports before 2026-12-25: F)
  const A = m.appearance_channels * L;            // appearance features
  const AE = A * (1 + 2 * F);                     // ... encoded
  const concat = m.motion === "concat";
  const MC = concat ? m.expression_dim * m.motion_channels : m.motion_channels;  // motion grid channels
  const MF = MC * L;                               // motion features
  const MFE = concat ? MF : MF * (1 + 2 * FD);     // f_d's input (sum: encoded)
  const MG = Math.ceil(MC / 4);                    // RGBA groups of motion channels
  const AG = Math.ceil(m.appearance_channels / 4);
  return `#version 300 es
precision highp float;
precision highp int;
precision highp sampler3D;
precision highp sampler2D;
out vec4 colour;
uniform vec2 size;            // image width, height (pixels)
uniform vec4 intr;            // fx, fy, cx, cy
uniform mat3 rotation;        // canonical -> camera
uniform vec3 translation;
uniform float scale;
uniform vec3 boxMin, boxMax;
uniform int samples;
uniform float densityShift, offsetScale;
uniform sampler3D occupied, appearanceCells;
uniform int occupancyRes;
uniform bool occupancyActive;
uniform sampler3D app0, app1, app2, mot0, mot1, mot2;  // levels; channels in RGBA groups along z
uniform int appSize[3], motSize[3];
uniform float motionWeights[${MG * 4}];
uniform sampler2D weights;    // every MLP's matrices, row after row (texelFetch)
uniform int fdW0, fdB0, fdW1, fdB1, faW0, faB0, faW1, faB1, faWidth;  // offsets in 'weights'
uniform float faBias[${H}];   // F_a's first bias with the frame's expression through its columns

float wt(int i) { return texelFetch(weights, ivec2(i % ${WEIGHTS_WIDTH}, i / ${WEIGHTS_WIDTH}), 0).r; }

vec4 corners(sampler3D t, int n, int group, vec3 p) {  // trilinear, align_corners, zero outside: p in [-1, 1]
  vec3 q = (p + 1.0) * 0.5 * float(n - 1);
  vec3 b = min(floor(q), vec3(float(n - 2)));
  vec3 f = q - b;
  ivec3 i = ivec3(b);
  i.z += group * n;
  vec4 r = vec4(0.0);
  for (int dz = 0; dz < 2; dz++) for (int dy = 0; dy < 2; dy++) for (int dx = 0; dx < 2; dx++) {
    float w = (dx == 1 ? f.x : 1.0 - f.x) * (dy == 1 ? f.y : 1.0 - f.y) * (dz == 1 ? f.z : 1.0 - f.z);
    r += w * texelFetch(t, i + ivec3(dx, dy, dz), 0);
  }
  return r;
}

bool inside(vec3 p) { return max(max(abs(p.x), abs(p.y)), abs(p.z)) <= 1.0; }

bool cell(sampler3D t, vec3 pc) {  // canonical point in a set cell of an occupancy mask
  vec3 c = floor((pc - boxMin) / ((boxMax - boxMin) / float(occupancyRes)));
  if (any(lessThan(c, vec3(0.0))) || any(greaterThanEqual(c, vec3(float(occupancyRes))))) return false;
  return texelFetch(t, ivec3(c), 0).r > 0.5;
}

void encode(inout float x[${Math.max(AE, MFE, 1)}], int d, int f) {  // gamma of f frequencies in place:
  for (int k = 0; k < f; k++) for (int j = 0; j < d; j++) {                // [x, sin 2^k x, cos 2^k x]
    float a = x[j] * float(1 << k);
    x[d + k * d + j] = sin(a);
    x[d + f * d + k * d + j] = cos(a);
  }
}

vec3 offsets(vec3 pn) {
  float x[${Math.max(AE, MFE, 1)}];
  if (!inside(pn)) { for (int i = 0; i < ${MF}; i++) x[i] = 0.0; }
  else for (int g = 0; g < ${MG}; g++) {
    vec4 v0 = corners(mot0, motSize[0], g, pn), v1 = corners(mot1, motSize[1], g, pn),
         v2 = corners(mot2, motSize[2], g, pn);
    vec4 lv[3] = vec4[3](v0, v1, v2);
    for (int l = 0; l < ${L}; l++) for (int c = 0; c < 4; c++) {
      int ch = g * 4 + c;
      if (ch < ${MC}) x[l * ${MC} + ch] = lv[l][c] * motionWeights[ch];
    }
  }
  ${concat ? "" : `encode(x, ${MF}, ${FD});`}
  float h[${H}];
  for (int j = 0; j < ${H}; j++) {
    float s = wt(fdB0 + j);
    for (int i = 0; i < ${MFE}; i++) s += wt(fdW0 + j * ${MFE} + i) * x[i];
    h[j] = max(s, 0.0);
  }
  vec3 o;
  for (int j = 0; j < 3; j++) {
    float s = wt(fdB1 + j);
    for (int i = 0; i < ${H}; i++) s += wt(fdW1 + j * ${H} + i) * h[i];
    o[j] = s;
  }
  return o * offsetScale;
}

vec4 shade(vec3 wn, float rayPart[${H}]) {  // raw F_a output at warped normalised points
  float x[${Math.max(AE, MFE, 1)}];
  if (!inside(wn)) { for (int i = 0; i < ${A}; i++) x[i] = 0.0; }
  else for (int g = 0; g < ${AG}; g++) {
    vec4 lv[3] = vec4[3](corners(app0, appSize[0], g, wn), corners(app1, appSize[1], g, wn),
                         corners(app2, appSize[2], g, wn));
    for (int l = 0; l < ${L}; l++) for (int c = 0; c < 4; c++) {
      int ch = g * 4 + c;
      if (ch < ${m.appearance_channels}) x[l * ${m.appearance_channels} + ch] = lv[l][c];
    }
  }
  encode(x, ${A}, ${F});
  float h[${H}];
  for (int j = 0; j < ${H}; j++) {
    float s = rayPart[j];
    for (int i = 0; i < ${AE}; i++) s += wt(faW0 + j * faWidth + i) * x[i];
    h[j] = max(s, 0.0);
  }
  vec4 raw;
  for (int j = 0; j < 4; j++) {
    float s = wt(faB1 + j);
    for (int i = 0; i < ${H}; i++) s += wt(faW1 + j * ${H} + i) * h[i];
    raw[j] = s;
  }
  return raw;
}

void main() {
  vec2 uv = vec2(gl_FragCoord.x, size.y - gl_FragCoord.y);  // pixel centre, image rows from the top
  vec3 dc = normalize(vec3((uv.x - intr.z) / intr.x, (uv.y - intr.w) / intr.y, 1.0));
  vec3 o = transpose(rotation) * (-translation) / scale;     // camera centre in canonical space
  vec3 d = transpose(rotation) * dc;
  vec3 inv = 1.0 / mix(d, vec3(1e-12), equal(d, vec3(0.0)));
  vec3 t0 = (boxMin - o) * inv, t1 = (boxMax - o) * inv;
  vec3 lo = min(t0, t1), hi = max(t0, t1);
  float near = max(max(max(lo.x, lo.y), lo.z), 0.0), far = min(min(hi.x, hi.y), hi.z);
  if (!(far > near)) { colour = vec4(1.0); return; }
  // the ray's direction through F_a's first layer, once per ray (eq. 7: gamma(d) enters as a bias)
  float de[${3 * (1 + 2 * F)}];
  de[0] = d.x; de[1] = d.y; de[2] = d.z;
  for (int k = 0; k < ${F}; k++) for (int j = 0; j < 3; j++) {
    float a = de[j] * float(1 << k);
    de[3 + k * 3 + j] = sin(a);
    de[3 + ${F} * 3 + k * 3 + j] = cos(a);
  }
  float rayPart[${H}];
  for (int j = 0; j < ${H}; j++) {
    float s = faBias[j];
    for (int i = 0; i < ${3 * (1 + 2 * F)}; i++) s += wt(faW0 + j * faWidth + ${AE} + i) * de[i];
    rayPart[j] = s;
  }
  float bin = (far - near) / float(samples);
  vec3 toNorm = 2.0 / (boxMax - boxMin);
  vec3 rgb = vec3(0.0);
  float T = 1.0;
  for (int s = 0; s < samples; s++) {
    vec3 pc = o + (near + (float(s) + 0.5) * bin) * d;
    if (!occupancyActive || cell(occupied, pc)) {
      vec3 pn = (pc - boxMin) * toNorm - 1.0;
      vec3 off = offsets(pn);
      if (!occupancyActive || cell(appearanceCells, pc + off)) {
        vec3 wn = pn + off * toNorm;
        vec4 raw = shade(wn, rayPart);
        float z = raw.w + densityShift;
        float sigma = inside(wn) ? (z > 20.0 ? z : log(1.0 + exp(z))) : 0.0;  // softplus, as PyTorch's
        float alpha = 1.0 - exp(-sigma * bin);
        rgb += T * alpha / (1.0 + exp(-raw.xyz));  // sigmoid colour
        T *= 1.0 - alpha;
      }
    }
    if ((s + 1) % ${stop.segment} == 0 && T <= ${glslFloat(stop.min_transmittance)}) break;
  }
  colour = vec4(rgb + T, 1.0);
}`;
}

// ------------------------------------------------------------------------------------------ the host side
function rotationAbout(axis, angle) {  // Rodrigues for a unit axis: row-major 3x3
  const [x, y, z] = axis, c = Math.cos(angle), s = Math.sin(angle), t = 1 - c;
  return [t * x * x + c, t * x * y - s * z, t * x * z + s * y,
          t * x * y + s * z, t * y * y + c, t * y * z - s * x,
          t * x * z - s * y, t * y * z + s * x, t * z * z + c];
}

function multiply(a, b) {  // row-major 3x3 products
  const out = new Array(9).fill(0);
  for (let i = 0; i < 3; i++) for (let j = 0; j < 3; j++) for (let k = 0; k < 3; k++) out[i * 3 + j] += a[i * 3 + k] * b[k * 3 + j];
  return out;
}

function transposed(a) { return [a[0], a[3], a[6], a[1], a[4], a[7], a[2], a[5], a[8]]; }

// The pose seen from a camera orbiting the canonical origin (use/poses.py, view_pose): degrees
function viewPose(mean, yawDegrees, pitchDegrees) {
  const orbit = multiply(rotationAbout([0, 1, 0], yawDegrees * Math.PI / 180),
                         rotationAbout([1, 0, 0], -pitchDegrees * Math.PI / 180));
  return { rotation: multiply(mean.rotation.flat(), transposed(orbit)), translation: mean.translation,
           scale: mean.scale };
}

class AvatarViewer {
  constructor(canvas, manifest, bin) {
    const gl = canvas.getContext("webgl2", { preserveDrawingBuffer: true, antialias: false });
    if (!gl) throw new Error("this browser has no WebGL2");
    this.gl = gl; this.canvas = canvas; this.m = manifest.model; this.manifest = manifest;
    const m = this.m;
    if (m.mlp_depth !== 1) throw new Error(`the viewer draws MLPs of one hidden layer, this avatar has ${m.mlp_depth}`);
    this.program = this.compile(fragmentSource(m, manifest.early_stop));
    gl.useProgram(this.program);
    this.quad();
    this.loadTensors(manifest, bin);
  }

  compile(fragment) {
    const gl = this.gl;
    const shader = (type, source) => {
      const s = gl.createShader(type);
      gl.shaderSource(s, source);
      gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error("shader: " + gl.getShaderInfoLog(s));
      return s;
    };
    const p = gl.createProgram();
    gl.attachShader(p, shader(gl.VERTEX_SHADER, `#version 300 es
in vec2 corner; void main() { gl_Position = vec4(corner, 0.0, 1.0); }`));
    gl.attachShader(p, shader(gl.FRAGMENT_SHADER, fragment));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error("program: " + gl.getProgramInfoLog(p));
    return p;
  }

  quad() {
    const gl = this.gl, buffer = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-1, -1, 1, -1, -1, 1, 1, 1]), gl.STATIC_DRAW);
    const where = gl.getAttribLocation(this.program, "corner");
    gl.enableVertexAttribArray(where);
    gl.vertexAttribPointer(where, 2, gl.FLOAT, false, 0, 0);
  }

  uniform(name) { return this.gl.getUniformLocation(this.program, name); }

  texture3d(unit, name, values, channels, n, groups) {  // (C, n, n, n) -> RGBA groups stacked along z
    const gl = this.gl, data = new Float32Array(n * n * n * groups * 4);
    for (let c = 0; c < channels; c++) {
      const g = c >> 2, k = c & 3;
      for (let i = 0; i < n * n * n; i++) {
        const z = Math.floor(i / (n * n)), rest = i % (n * n);
        data[(((g * n + z) * n * n) + rest) * 4 + k] = values[c * n * n * n + i];
      }
    }
    const t = this.textures[name] || gl.createTexture();
    this.textures[name] = t;
    gl.activeTexture(gl.TEXTURE0 + unit);
    gl.bindTexture(gl.TEXTURE_3D, t);
    gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    gl.texImage3D(gl.TEXTURE_3D, 0, gl.RGBA32F, n, n, n * groups, 0, gl.RGBA, gl.FLOAT, data);
    gl.uniform1i(this.uniform(name), unit);
  }

  mask(unit, name, values, r) {
    const gl = this.gl, t = gl.createTexture();
    gl.activeTexture(gl.TEXTURE0 + unit);
    gl.bindTexture(gl.TEXTURE_3D, t);
    gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    gl.texImage3D(gl.TEXTURE_3D, 0, gl.R32F, r, r, r, 0, gl.RED, gl.FLOAT, values);
    gl.uniform1i(this.uniform(name), unit);
  }

  loadTensors(manifest, bin) {
    const gl = this.gl, m = this.m, L = m.interp_levels;
    if (L !== 3) throw new Error(`the viewer draws 3 interpolation levels, this avatar has ${L}`);
    this.textures = {};
    const get = (name) => tensor(manifest, bin, name);
    const app = get("appearance"), na = app.shape[1];
    this.appSizes = [];
    for (let k = 0; k < 3; k++) {
      const lv = level(app.values, m.appearance_channels, na, k);
      this.texture3d(k, "app" + k, lv.values, m.appearance_channels, lv.size, Math.ceil(m.appearance_channels / 4));
      this.appSizes.push(lv.size);
    }
    gl.uniform1iv(this.uniform("appSize"), this.appSizes);
    this.basis = get("motion.basis");
    this.mean = m.motion === "sum" ? get("motion.mean") : null;
    const r = m.occupancy_resolution;
    this.mask(6, "occupied", get("occupancy.occupied").values, r);
    this.mask(7, "appearanceCells", get("occupancy.appearance").values, r);
    gl.uniform1i(this.uniform("occupancyRes"), r);
    gl.uniform1i(this.uniform("occupancyActive"), manifest.occupancy_active ? 1 : 0);
    // every MLP matrix into one float texture, row-major, at known offsets
    const fd = "motion.f_d.layers";
    const parts = [[`${fd}.0.weight`, "fdW0"], [`${fd}.0.bias`, "fdB0"], [`${fd}.1.weight`, "fdW1"],
                   [`${fd}.1.bias`, "fdB1"], ["f_a.layers.0.weight", "faW0"], ["f_a.layers.0.bias", "faB0"],
                   ["f_a.layers.1.weight", "faW1"], ["f_a.layers.1.bias", "faB1"]];
    let total = 0;
    const loaded = parts.map(([name, uniform]) => { const t = get(name); const at = total; total += t.values.length; return [t, uniform, at]; });
    const width = WEIGHTS_WIDTH, rows = Math.ceil(total / width), data = new Float32Array(width * rows);
    for (const [t, uniform, at] of loaded) { data.set(t.values, at); gl.uniform1i(this.uniform(uniform), at); }
    this.faW0 = loaded[4][0]; this.faB0 = loaded[5][0];
    gl.uniform1i(this.uniform("faWidth"), this.faW0.shape[1]);
    const t = gl.createTexture();
    gl.activeTexture(gl.TEXTURE8);
    gl.bindTexture(gl.TEXTURE_2D, t);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.R32F, width, rows, 0, gl.RED, gl.FLOAT, data);
    gl.uniform1i(this.uniform("weights"), 8);
    gl.uniform3fv(this.uniform("boxMin"), manifest.bbox_min);
    gl.uniform3fv(this.uniform("boxMax"), manifest.bbox_max);
    gl.uniform1f(this.uniform("densityShift"), m.density_shift);
    gl.uniform1f(this.uniform("offsetScale"), m.motion === "sum" ? m.sum_offset_scale : 1.0);
    gl.uniform1i(this.uniform("samples"), manifest.samples_per_ray);
    this.expression = null;
  }

  setExpression(theta) {  // the motion grid of this expression (sum: blended once here) and F_a's frame bias
    const gl = this.gl, m = this.m, E = m.expression_dim, C = m.motion_channels;
    const n = this.basis.shape[this.basis.shape.length - 1], cells = n * n * n;
    let grid, channels, weights;
    if (m.motion === "sum") {
      grid = Float32Array.from(this.mean.values);
      for (let e = 0; e < E; e++) if (theta[e] !== 0)
        for (let i = 0; i < C * cells; i++) grid[i] += theta[e] * this.basis.values[e * C * cells + i];
      channels = C; weights = new Array(C).fill(1);
    } else {
      grid = this.basis.values; channels = E * C;
      weights = []; for (let e = 0; e < E; e++) for (let c = 0; c < C; c++) weights.push(theta[e]);
    }
    const groups = Math.ceil(channels / 4);
    if (m.motion === "sum" || !this.motionLoaded) {  // the concat basis never changes: only its weights do
      const sizes = [];
      for (let k = 0; k < 3; k++) {
        const lv = level(grid, channels, n, k);
        this.texture3d(3 + k, "mot" + k, lv.values, channels, lv.size, groups);
        sizes.push(lv.size);
      }
      gl.uniform1iv(this.uniform("motSize"), sizes);
      this.motionLoaded = true;
    }
    const padded = new Float32Array(groups * 4); padded.set(weights);
    gl.uniform1fv(this.uniform("motionWeights"), padded);
    const H = m.mlp_width, width = this.faW0.shape[1], first = width - E, bias = new Float32Array(H);
    for (let j = 0; j < H; j++) {
      let s = this.faB0.values[j];
      for (let e = 0; e < E; e++) s += this.faW0.values[j * width + first + e] * theta[e];
      bias[j] = s;
    }
    gl.uniform1fv(this.uniform("faBias"), bias);
    this.expression = theta;
  }

  // Draw the avatar at a pose ({rotation: row-major 9, translation: 3, scale}) through the camera at a width,
  // zoomed (focal length times view.zoom) and panned (principal point moved by view.panX, panY image widths)
  render(pose, width, view = { zoom: 1, panX: 0, panY: 0 }) {
    const gl = this.gl, cam = this.manifest.camera, s = width / cam.width;
    const height = Math.round(width * cam.height / cam.width), t = height / cam.height;
    this.canvas.width = width; this.canvas.height = height;
    gl.viewport(0, 0, width, height);
    gl.uniform2f(this.uniform("size"), width, height);
    gl.uniform4f(this.uniform("intr"), cam.fx * s * view.zoom, cam.fy * t * view.zoom, cam.cx * s + view.panX * width,
                 cam.cy * t + view.panY * width);
    gl.uniformMatrix3fv(this.uniform("rotation"), true, pose.rotation);  // row-major given: transposed in
    gl.uniform3fv(this.uniform("translation"), pose.translation);
    gl.uniform1f(this.uniform("scale"), pose.scale);
    gl.drawArrays(gl.TRIANGLE_STRIP, 0, 4);
  }

  pixels() {  // RGBA, rows from the top
    const gl = this.gl, w = this.canvas.width, h = this.canvas.height, data = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, data);
    const out = new Uint8Array(w * h * 4);
    for (let y = 0; y < h; y++) out.set(data.subarray((h - 1 - y) * w * 4, (h - y) * w * 4), y * w * 4);
    return out;
  }
}

Object.assign(globalThis.avatarmav ??= {}, { AvatarViewer, viewPose, tensor, multiply, transposed });
})();
