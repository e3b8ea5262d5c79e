// Live driving in the page: one webcam frame's face-mesh landmarks -> the avatar's head pose and expression,
// the same computation as use/live.py (LiveDriver, its reference: the tests hold one to the other) and so as
// `render --drive`'s transfer (use/transfer.py, transfer_shapes): rigid alignment onto the avatar's neutral,
// the driver's neutral and mean pose as running means, projection onto the avatar's face model with its prior
// and the openness signals, clipping to the avatar's own range. Numbers are doubles, as numpy's.
"use strict";

(() => {
const { tensor, multiply, transposed } = globalThis.avatarmav;  // viewer.js

// ------------------------------------------------------------------------------------------ small linear algebra
function jacobiEigen(a, n) {  // symmetric n x n (row-major array) -> {values, vectors (columns, row-major)}
  a = a.slice();
  const v = new Array(n * n).fill(0);
  for (let i = 0; i < n; i++) v[i * n + i] = 1;
  for (let sweep = 0; sweep < 100; sweep++) {
    let off = 0;
    for (let p = 0; p < n; p++) for (let q = p + 1; q < n; q++) off += a[p * n + q] * a[p * n + q];
    if (off < 1e-30) break;
    for (let p = 0; p < n; p++) for (let q = p + 1; q < n; q++) {
      const apq = a[p * n + q];
      if (Math.abs(apq) < 1e-300) continue;
      const theta = (a[q * n + q] - a[p * n + p]) / (2 * apq);
      const t = Math.sign(theta || 1) / (Math.abs(theta) + Math.sqrt(theta * theta + 1));
      const c = 1 / Math.sqrt(t * t + 1), s = t * c;
      for (let k = 0; k < n; k++) {  // columns p, q
        const akp = a[k * n + p], akq = a[k * n + q];
        a[k * n + p] = c * akp - s * akq; a[k * n + q] = s * akp + c * akq;
      }
      for (let k = 0; k < n; k++) {  // rows p, q
        const apk = a[p * n + k], aqk = a[q * n + k];
        a[p * n + k] = c * apk - s * aqk; a[q * n + k] = s * apk + c * aqk;
      }
      for (let k = 0; k < n; k++) {
        const vkp = v[k * n + p], vkq = v[k * n + q];
        v[k * n + p] = c * vkp - s * vkq; v[k * n + q] = s * vkp + c * vkq;
      }
    }
  }
  return { values: Array.from({ length: n }, (_, i) => a[i * n + i]), vectors: v };
}

function principalVector(a, n) {  // the eigenvector of the largest eigenvalue
  const { values, vectors } = jacobiEigen(a, n);
  let k = 0;
  for (let i = 1; i < n; i++) if (values[i] > values[k]) k = i;
  return Array.from({ length: n }, (_, i) => vectors[i * n + k]);
}

function rotationOfQuaternion([w, x, y, z]) {  // row-major 3x3 (use/live.py, rotation_of)
  return [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
          2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
          2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)];
}

function quaternionOf(r) {  // row-major 3x3 -> (w, x, y, z), w >= 0 (use/live.py, quaternion)
  const q = [1 + r[0] + r[4] + r[8], 1 + r[0] - r[4] - r[8], 1 - r[0] + r[4] - r[8], 1 - r[0] - r[4] + r[8]];
  let k = 0;
  for (let i = 1; i < 4; i++) if (q[i] > q[k]) k = i;
  const pairs = [[r[7] - r[5], r[2] - r[6], r[3] - r[1]], [r[7] - r[5], r[1] + r[3], r[2] + r[6]],
                 [r[2] - r[6], r[1] + r[3], r[5] + r[7]], [r[3] - r[1], r[2] + r[6], r[5] + r[7]]];
  const out = new Array(4);
  out[k] = q[k];
  let j = 0;
  for (let i = 0; i < 4; i++) if (i !== k) out[i] = pairs[k][j++];
  const norm = Math.hypot(...out), sign = out[0] >= 0 ? 1 : -1;
  return out.map((v) => sign * v / norm);
}

function times(m, v) { return [0, 1, 2].map((r) => m[r * 3] * v[0] + m[r * 3 + 1] * v[1] + m[r * 3 + 2] * v[2]); }

// The similarity dst ~ s R src + t of (P, 3) point lists (capture/tracking.py's umeyama, by Horn's quaternion)
function similarity(src, dst) {
  const n = src.length, ms = [0, 0, 0], md = [0, 0, 0];
  for (let i = 0; i < n; i++) for (let c = 0; c < 3; c++) { ms[c] += src[i][c] / n; md[c] += dst[i][c] / n; }
  const S = new Array(9).fill(0);
  let varSrc = 0;
  for (let i = 0; i < n; i++) {
    const a = [0, 1, 2].map((c) => src[i][c] - ms[c]), b = [0, 1, 2].map((c) => dst[i][c] - md[c]);
    for (let r = 0; r < 3; r++) for (let c = 0; c < 3; c++) S[r * 3 + c] += a[r] * b[c];
    varSrc += a[0] * a[0] + a[1] * a[1] + a[2] * a[2];
  }
  const [xx, xy, xz, yx, yy, yz, zx, zy, zz] = S;
  const N = [xx + yy + zz, yz - zy, zx - xz, xy - yx,
             yz - zy, xx - yy - zz, xy + yx, zx + xz,
             zx - xz, xy + yx, -xx + yy - zz, yz + zy,
             xy - yx, zx + xz, yz + zy, -xx - yy + zz];
  const R = rotationOfQuaternion(principalVector(N, 4));
  let dot = 0;
  for (let i = 0; i < n; i++) {
    const turned = times(R, [0, 1, 2].map((c) => src[i][c] - ms[c]));
    for (let r = 0; r < 3; r++) dot += (dst[i][r] - md[r]) * turned[r];
  }
  const s = dot / varSrc, turnedMean = times(R, ms);
  const t = [0, 1, 2].map((r) => md[r] - s * turnedMean[r]);
  return { s, R, t };
}

function choleskySolve(a, b, n) {  // a: SPD n x n row-major, b: n
  const L = new Array(n * n).fill(0);
  for (let i = 0; i < n; i++) for (let j = 0; j <= i; j++) {
    let sum = a[i * n + j];
    for (let k = 0; k < j; k++) sum -= L[i * n + k] * L[j * n + k];
    L[i * n + j] = i === j ? Math.sqrt(Math.max(sum, 1e-300)) : sum / L[j * n + j];
  }
  const y = new Array(n);
  for (let i = 0; i < n; i++) {
    let sum = b[i];
    for (let k = 0; k < i; k++) sum -= L[i * n + k] * y[k];
    y[i] = sum / L[i * n + i];
  }
  const x = new Array(n);
  for (let i = n - 1; i >= 0; i--) {
    let sum = y[i];
    for (let k = i + 1; k < n; k++) sum -= L[k * n + i] * x[k];
    x[i] = sum / L[i * n + i];
  }
  return x;
}

// ------------------------------------------------------------------------------------------ the driver
class LiveDriver {
  // manifest.face and the tensors face.* and transfer.* (docs/export-format.md), the avatar's mean pose
  constructor(manifest, bin) {
    const get = (name) => tensor(manifest, bin, name);
    this.face = manifest.face; this.meanPose = manifest.mean_pose;
    this.E = manifest.model.expression_dim;
    this.neutral = Float64Array.from(get("face.neutral").values);
    this.basis = Float64Array.from(get("face.basis").values);
    for (const name of ["mean", "prior", "neutral_signals", "signal_low", "signal_high", "low", "high"])
      this[name] = Array.from(get("transfer." + name).values);
    const E = this.E, V = this.neutral.length;
    this.gram = new Array(E * E).fill(0);
    for (let a = 0; a < E; a++) for (let b = a; b < E; b++) {
      let sum = 0;
      for (let i = 0; i < V; i++) sum += this.basis[a * V + i] * this.basis[b * V + i];
      this.gram[a * E + b] = this.gram[b * E + a] = sum;
    }
    this.avatarSize = faceSize(this.neutral);
    this.reset();
  }

  reset() {  // the next frames define the driver's neutral and mean pose afresh
    this.count = 0;
    this.shapeSum = new Float64Array(this.neutral.length);
    this.quaternionMoment = new Array(16).fill(0);
    this.centreSum = [0, 0];
    this.sizeSum = 0;
  }

  // eyes' and mouth's openness, gaze in x and y of a flat (478 * 3) shape (capture/tracking.py, expression_signals)
  signals(shape) {
    const f = this.face, d = (a, b) => Math.hypot(shape[3 * a] - shape[3 * b], shape[3 * a + 1] - shape[3 * b + 1]);
    const eye = (k) => f.lid_pairs[k].reduce((s, [u, l]) => s + d(u, l), 0) / f.lid_pairs[k].length /
      d(f.eye_corners[k][0], f.eye_corners[k][1]);
    const gap = f.inner_lip_pairs.reduce((s, [u, l]) => s + d(u, l), 0) / f.inner_lip_pairs.length;
    const gaze = [0, 0];
    for (let k = 0; k < 2; k++) {
      const [a, b] = f.eye_corners[k], width = d(a, b), iris = f.iris_centres[k];
      for (let c = 0; c < 2; c++) {
        gaze[c] += 0.5 * (shape[3 * iris + c] - 0.5 * (shape[3 * a + c] + shape[3 * b + c])) / width;
      }
    }
    return [eye(0), eye(1), gap / d(f.mouth_corners[0], f.mouth_corners[1]), gaze[0], gaze[1]];
  }

  shapeOf(theta) {
    const V = this.neutral.length, out = Float64Array.from(this.neutral);
    for (let e = 0; e < this.E; e++) {
      if (theta[e] !== 0) for (let i = 0; i < V; i++) out[i] += theta[e] * this.basis[e * V + i];
    }
    return out;
  }

  // The avatar's coefficients for an aligned driver shape (use/transfer.py, transfer_shapes and _fit_frames)
  transfer(aligned, driverNeutral) {
    const E = this.E, V = aligned.length, f = this.face;
    const scale = this.avatarSize / faceSize(driverNeutral);
    const deform = aligned.map((v, i) => scale * (v - driverNeutral[i]));
    const driven = this.signals(aligned), rest = this.signals(driverNeutral);
    const wanted = driven.map((v, k) => Math.min(Math.max(this.neutral_signals[k] + v - rest[k], this.signal_low[k]),
                                                 this.signal_high[k]));
    const deformB = new Array(E).fill(0);
    for (let e = 0; e < E; e++) for (let i = 0; i < V; i++) deformB[e] += deform[i] * this.basis[e * V + i];
    let theta = this.mean.slice();
    for (let step = 0; step < f.steps; step++) {
      const shape = this.shapeOf(theta), signals = this.signals(shape);
      const jac = [];  // (E, signals) forward differences
      for (let e = 0; e < E; e++) {
        const moved = shape.map((v, i) => v + f.signal_step * this.basis[e * V + i]);
        jac.push(this.signals(moved).map((v, k) => (v - signals[k]) / f.signal_step));
      }
      const normal = new Array(E * E), rhs = new Array(E);
      for (let a = 0; a < E; a++) {
        for (let b = 0; b < E; b++) {
          let jj = 0;
          for (let k = 0; k < wanted.length; k++) jj += jac[a][k] * jac[b][k];
          normal[a * E + b] = this.gram[a * E + b] + this.prior[a * E + b] + f.signal_weight * jj;
        }
        let r = deformB[a], p = 0, w = 0;
        for (let b = 0; b < E; b++) {
          r -= theta[b] * this.gram[b * E + a];
          p += (theta[b] - this.mean[b]) * this.prior[b * E + a];
        }
        for (let k = 0; k < wanted.length; k++) w += jac[a][k] * (wanted[k] - signals[k]);
        rhs[a] = r + f.signal_weight * w - p;
      }
      const delta = choleskySolve(normal, rhs, E);
      theta = theta.map((v, e) => v + delta[e]);
    }
    return theta.map((v, e) => Math.min(Math.max(v, this.low[e]), this.high[e]));
  }

  // One frame's (478, 3) landmarks in camera-image pixels -> {pose, theta, aligned} (use/live.py, LiveDriver.step);
  // without `expression` theta is null (another source gives it: the transfer is the costly part)
  step(landmarks, expression = true) {
    const stable = this.face.stable;
    const neutral = (i) => [this.neutral[3 * i], this.neutral[3 * i + 1], this.neutral[3 * i + 2]];
    const { s, R, t } = similarity(stable.map((i) => landmarks[i]), stable.map(neutral));
    const aligned = new Float64Array(landmarks.length * 3);
    landmarks.forEach((p, i) => times(R, p).forEach((v, r) => { aligned[3 * i + r] = s * v + t[r]; }));
    const head = transposed(R);  // canonical -> camera
    const centre = times(head, t).slice(0, 2).map((v) => -v / s);
    const size = 1 / s, q = quaternionOf(head);
    this.count += 1;
    aligned.forEach((v, i) => { this.shapeSum[i] += v; });
    for (let a = 0; a < 4; a++) for (let b = 0; b < 4; b++) this.quaternionMoment[a * 4 + b] += q[a] * q[b];
    this.centreSum[0] += centre[0]; this.centreSum[1] += centre[1];
    this.sizeSum += size;
    const theta = expression ? this.transfer(aligned, this.shapeSum.map((v) => v / this.count)) : null;
    return { pose: this.pose(head, centre, size), theta, aligned };
  }

  pose(head, centre, size) {
    const meanRotation = rotationOfQuaternion(principalVector(this.quaternionMoment, 4));
    const meanSize = this.sizeSum / this.count, avatar = this.meanPose;
    const rotation = multiply(multiply(head, transposed(meanRotation)), avatar.rotation.flat());
    const translation = avatar.translation.slice();
    for (let r = 0; r < 2; r++) {
      translation[r] += (centre[r] - this.centreSum[r] / this.count) / meanSize * avatar.scale;
    }
    translation[2] *= meanSize / size;  // a larger face is a nearer one
    return { rotation, translation, scale: avatar.scale };
  }
}

function faceSize(shape) {  // RMS distance of the points from their centroid (use/transfer.py, _face_size)
  const n = shape.length / 3, c = [0, 0, 0];
  for (let i = 0; i < n; i++) for (let k = 0; k < 3; k++) c[k] += shape[3 * i + k] / n;
  let sum = 0;
  for (let i = 0; i < n; i++) for (let k = 0; k < 3; k++) sum += (shape[3 * i + k] - c[k]) ** 2;
  return Math.sqrt(sum / n);
}

// ------------------------------------------------------------------------------------------ ARKit blendshapes
// An avatar's coefficients from ARKit scores and its own calibration (tensors arkit.*; use/semantic.py's ScoreMap
// and Calibration, the reference): theta = mean + (features - feature_mean) @ weights, clipped to [low, high],
// the features the scores and their square roots.
class ScoreMap {
  constructor(manifest, bin) {
    const get = (name) => Array.from(tensor(manifest, bin, `arkit.${name}`).values);
    this.featureMean = get("feature_mean"); this.weights = get("weights"); this.mean = get("mean");
    this.low = get("low"); this.high = get("high"); this.neutral = get("neutral");
    this.below = get("below"); this.above = get("above");
  }

  theta(scores) {  // 52 scores -> E coefficients
    const E = this.mean.length, features = [...scores, ...scores.map((s) => Math.sqrt(Math.max(0, s)))];
    return this.mean.map((m, k) => {
      let v = m;
      for (let j = 0; j < features.length; j++) v += (features[j] - this.featureMean[j]) * this.weights[j * E + k];
      return Math.min(this.high[k], Math.max(this.low[k], v));
    });
  }
}

// A webcam's scores, one frame at a time, into the avatar's coefficients (use/semantic.py, LiveScores): each frame
// calibrated by the frames seen since the start or the last reset (at most manifest.arkit.live_window)
class LiveScores {
  constructor(scoreMap, info) { this.map = scoreMap; this.info = info; this.reset(); }

  reset() { this.seen = []; }

  step(scores) {  // 52 scores -> E coefficients
    this.seen.push(scores);
    if (this.seen.length > this.info.live_window) this.seen.shift();
    const [low, high] = this.info.spread_percentiles;
    const mine = scores.map((score, j) => {
      const column = this.seen.map((frame) => frame[j]).sort((a, b) => a - b);
      const neutral = percentile(column, 50), offset = score - neutral, floor = this.info.min_spread;
      const value = this.map.neutral[j] + (offset > 0
        ? offset / Math.max(percentile(column, high) - neutral, floor) * this.map.above[j]
        : offset / Math.max(neutral - percentile(column, low), floor) * this.map.below[j]);
      return Math.min(1, Math.max(0, value));
    });
    return this.map.theta(mine);
  }
}

function percentile(sorted, p) {  // numpy's percentile (linear) of a sorted list
  const x = (sorted.length - 1) * p / 100, i = Math.floor(x), f = x - i;
  return i + 1 < sorted.length ? sorted[i] + f * (sorted[i + 1] - sorted[i]) : sorted[i];
}

Object.assign(globalThis.avatarmav, { LiveDriver, LiveScores, ScoreMap });
})();
