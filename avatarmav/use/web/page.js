// The viewer page's controller (index.html): loads the export (its files, or the data the single-file page
// carries), draws it with viewer.js's AvatarViewer, and wires the controls: orbit, zoom and pan, the expression
// sliders, the driving sequence, live driving from the webcam (live.js), and the test hooks below. Each script of
// the page adds what it offers to one namespace, globalThis.avatarmav, and takes what it needs from there.
"use strict";

(() => {
const { AvatarViewer, viewPose, tensor, LiveDriver, LiveScores, ScoreMap } = globalThis.avatarmav;

// Page state: the orbit (yaw, pitch degrees about the canonical origin, relative to the pose drawn), the zoom
// (the camera's focal length scale) and pan (the principal point's shift, in image widths), the expression, the
// driving frame. Drag: orbit; shift-drag or the right button: pan; wheel or pinch: zoom.
// Test hooks (app/browser.py): ?yaw=10&pitch=-5&width=64&theta=0.5,0,1 sets the view; &report=1 draws once and
// posts the pixels to the server that serves the page, after &frame=K (the driving sequence's slider moved to
// K), &slide=I:V (slider I, counted from the first shown, moved to V), &live=S (the webcam driven for S seconds; its landmarks and
// results go along; &stills=K: with every K-th step's camera still and the face's square it scored) or &live_input=FILE (the landmarks of FILE beside the page, a JSON list of (478, 3) lists,
// driven).
const params = new URLSearchParams(location.search);
const state = { yaw: +(params.get("yaw") || 0), pitch: +(params.get("pitch") || 0),
                width: +(params.get("width") || 256), zoom: 1, panX: 0, panY: 0, pose: null };
const errors = [];
window.addEventListener("error", (e) => errors.push(String(e.message)));

async function load() {
  const embedded = document.getElementById("avatar-data");  // the single-file page carries its data
  if (embedded) {
    const bytes = Uint8Array.from(atob(embedded.textContent.trim()), (c) => c.charCodeAt(0));
    return [JSON.parse(document.getElementById("avatar-manifest").textContent), bytes.buffer];
  }
  const [manifest, bin] = await Promise.all([fetch("avatar.json").then((r) => r.json()),
                                              fetch("avatar.bin").then((r) => r.arrayBuffer())]);
  return [manifest, bin];
}

function flatPose(p) { return { rotation: p.rotation.flat(), translation: Array.from(p.translation), scale: p.scale }; }

async function main() {
  const [manifest, bin] = await load();
  const canvas = document.getElementById("stage");
  const viewer = new AvatarViewer(canvas, manifest, bin);
  const E = manifest.model.expression_dim;
  const theta = params.get("theta") ? params.get("theta").split(",").map(Number) : new Array(E).fill(0);
  while (theta.length < E) theta.push(0);
  state.pose = flatPose(manifest.mean_pose);
  viewer.setExpression(theta);
  const draw = () => {
    const t0 = performance.now();
    viewer.render(viewPose(state.pose, state.yaw, state.pitch), state.width, state);
    viewer.gl.readPixels(0, 0, 1, 1, viewer.gl.RGBA, viewer.gl.UNSIGNED_BYTE, new Uint8Array(4));  // waits for it
    document.getElementById("fps").textContent = `${(1000 / (performance.now() - t0)).toFixed(1)} fps`;
  };
  const ui = controls(canvas, viewer, manifest, bin, theta, draw);
  if (params.get("report")) return report(viewer, ui, draw);
  draw();
  if (params.get("webcam") && ui.live) document.getElementById("webcam").click();  // avatarmav view --webcam
}

function showError(e) { document.getElementById("live-status").textContent = String(e.message || e); }

// The controls; returns what the test hooks move: {sliders, scrub, live}
function controls(canvas, viewer, manifest, bin, theta, draw) {
  const pointers = new Map();
  let pinch = null;
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  canvas.addEventListener("pointerdown", (e) => {
    pointers.set(e.pointerId, [e.clientX, e.clientY, e.shiftKey || e.button === 2]);  // the last: panning
    canvas.setPointerCapture(e.pointerId);
    pinch = null;
  });
  const up = (e) => { pointers.delete(e.pointerId); pinch = null; };
  canvas.addEventListener("pointerup", up);
  canvas.addEventListener("pointercancel", up);
  canvas.addEventListener("pointermove", (e) => {
    const last = pointers.get(e.pointerId);
    if (!last) return;
    const rect = canvas.getBoundingClientRect(), dx = e.clientX - last[0], dy = e.clientY - last[1];
    pointers.set(e.pointerId, [e.clientX, e.clientY, last[2]]);
    if (pointers.size === 2) {  // pinch: zoom by the fingers' distance, pan by their midpoint
      const [a, b] = [...pointers.values()], distance = Math.hypot(a[0] - b[0], a[1] - b[1]);
      const middle = [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2];
      if (pinch) {
        state.zoom = Math.min(8, Math.max(0.25, state.zoom * distance / pinch.distance));
        state.panX += (middle[0] - pinch.middle[0]) / rect.width;
        state.panY += (middle[1] - pinch.middle[1]) / rect.width;
      }
      pinch = { distance, middle };
    } else if (last[2]) {
      state.panX += dx / rect.width; state.panY += dy / rect.width;
    } else {
      state.yaw = Math.max(-180, Math.min(180, state.yaw - dx * 0.3));
      state.pitch = Math.max(-90, Math.min(90, state.pitch + dy * 0.3));
    }
    draw();
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    state.zoom = Math.min(8, Math.max(0.25, state.zoom * Math.exp(-e.deltaY * 0.001)));
    draw();
  }, { passive: false });
  document.getElementById("reset").onclick = () => {
    Object.assign(state, { yaw: 0, pitch: 0, zoom: 1, panX: 0, panY: 0 });
    draw();
  };
  document.getElementById("resolution").onchange = (e) => { state.width = +e.target.value; draw(); };
  // Sliders: ARKit blendshapes by name when the export has the avatar's map from them (the ones that move most in
  // its video first; each starts at its neutral, use/semantic.py), else the first coefficients by number.
  const named = manifest.arkit ? new ScoreMap(manifest, bin) : null;
  const scores = named && named.neutral.slice();
  const sliders = [];
  const showExpression = (values) => {
    values.forEach((v, i) => { theta[i] = v; if (!named && sliders[i]) sliders[i].value = v; });
    viewer.setExpression(theta);
  };
  const box = document.getElementById("sliders");
  const shown = named ? manifest.arkit.sliders.slice(0, 8) : [...Array(Math.min(8, theta.length)).keys()];
  for (const i of shown) {
    const label = document.createElement("label");
    label.textContent = named ? manifest.arkit_names[i] : `expression ${i}`;
    const input = document.createElement("input");
    Object.assign(input, named ? { type: "range", min: 0, max: 1, step: 0.01, value: scores[i] }
                               : { type: "range", min: -3, max: 3, step: 0.05, value: theta[i] });
    input.oninput = () => {
      if (playback) playback.pause();
      if (named) {
        scores[i] = +input.value;
        named.theta(scores).forEach((v, k) => { theta[k] = v; });
      } else {
        theta[i] = +input.value;
      }
      viewer.setExpression(theta);
      draw();
    };
    label.appendChild(input);
    box.appendChild(label);
    sliders.push(input);
  }
  const playback = manifest.drive ? sequenceControls(viewer, manifest, bin, showExpression, draw) : null;
  const pause = () => { if (playback) playback.pause(); };
  const live = manifest.face ? liveControls(manifest, bin, named, showExpression, draw, pause) : null;
  return { sliders, scrub: document.getElementById("scrub"), live, theta };
}

// Play, pause and scrub the exported driving sequence (tensors drive.*), at its frame rate
function sequenceControls(viewer, manifest, bin, showExpression, draw) {
  const n = manifest.drive.frames, E = manifest.model.expression_dim;
  const get = (name) => tensor(manifest, bin, name).values;
  const rotations = get("drive.rotations"), translations = get("drive.translations"), scales = get("drive.scales");
  const expressions = get("drive.expressions");
  const scrub = document.getElementById("scrub"), button = document.getElementById("play");
  const label = document.getElementById("frame-label");
  document.getElementById("playback").hidden = false;
  scrub.max = n - 1;
  let playing = false, started = 0, first = 0;
  const show = (k) => {
    scrub.value = k;
    label.textContent = `frame ${k + 1} / ${n}`;
    state.pose = { rotation: Array.from(rotations.subarray(9 * k, 9 * k + 9)),
                   translation: Array.from(translations.subarray(3 * k, 3 * k + 3)), scale: scales[k] };
    showExpression(Array.from(expressions.subarray(E * k, E * k + E)));
    draw();
  };
  const tick = (now) => {  // the frame of the elapsed time: real-time playback, skipping frames when drawing is slower
    if (!playing) return;
    show((first + Math.floor((now - started) * manifest.drive.fps / 1000)) % n);
    requestAnimationFrame(tick);
  };
  const control = {
    play() {
      playing = true;
      button.textContent = "pause";
      started = performance.now();
      first = +scrub.value;
      requestAnimationFrame(tick);
    },
    pause() { playing = false; button.textContent = "play"; },
  };
  button.onclick = () => (playing ? control.pause() : control.play());
  scrub.oninput = () => { control.pause(); show(+scrub.value); };
  label.textContent = `${n} frames`;  // the page opens at the mean pose; play or scrub shows the sequence
  return control;
}

// Drive the avatar from the webcam: mediapipe's face mesh for the web (served beside the page in face_mesh/ by
// `avatarmav view RUN --webcam`, docs/export-format.md), each frame's landmarks through live.js's LiveDriver (the
// head's pose), and its ARKit blendshapes through LiveScores (the expression; where the export and the page have
// what they need, else the landmarks' transfer)
function liveControls(manifest, bin, scoreMap, showExpression, draw, onStart) {
  const driver = new LiveDriver(manifest, bin);
  // the expression from the ARKit blendshapes where the export has the avatar's map and the page its model
  const byScores = scoreMap && new LiveScores(scoreMap, manifest.arkit);
  const status = document.getElementById("live-status"), recalibrate = document.getElementById("recalibrate");
  document.getElementById("live").hidden = false;
  recalibrate.onclick = () => { driver.reset(); if (byScores) byScores.reset(); };
  const apply = (result) => { state.pose = result.pose; showExpression(result.theta); draw(); };
  const live = {
    driver, apply,
    // seconds: stop once the camera has run that long (the test hook); onFrame(landmarks, result, seconds, scores,
    // still, square): the camera's time when the still was taken, and the face's square the scores are of
    async start(seconds, onFrame) {
      onStart();
      if (typeof FaceMesh === "undefined") await loadScript("face_mesh/face_mesh.js").catch(() => {
        throw new Error("the face mesh is not served with this page: open it with `avatarmav view RUN --webcam` " +
                        "(docs/export-format.md, live driving)");
      });
      const video = document.createElement("video");
      Object.assign(video, { muted: true, playsInline: true });
      video.srcObject = await navigator.mediaDevices.getUserMedia({ video: true });
      await video.play();
      const mesh = new FaceMesh({ locateFile: (file) => "face_mesh/" + file });
      mesh.setOptions({ maxNumFaces: 1, refineLandmarks: true, minDetectionConfidence: 0.5,
                        minTrackingConfidence: 0.5 });
      let found = null;
      mesh.onResults((r) => { found = r.multiFaceLandmarks && r.multiFaceLandmarks[0]; });
      const scorer = byScores && await blendshapeScorer(manifest.arkit_names, manifest.arkit);
      const frame = document.createElement("canvas");  // one still of the camera per step: both models see it
      const side = scorer && manifest.arkit.face_square_size;  // the face's square of it, which scorer reads
      const square = Object.assign(document.createElement("canvas"), { width: side, height: side });
      recalibrate.hidden = false;
      while (seconds === undefined || video.currentTime < seconds) {
        const w = video.videoWidth, h = video.videoHeight, shown = video.currentTime;
        Object.assign(frame, { width: w, height: h });
        frame.getContext("2d").drawImage(video, 0, 0, w, h);
        await mesh.send({ image: frame });
        if (!found) { status.textContent = "no face in view"; continue; }
        const landmarks = found.map((p) => [p.x * w, p.y * h, p.z * w]);  // core/facemesh.py's pixels
        const scores = scorer && scorer(faceSquare(square, frame, landmarks, manifest.arkit));
        // the head's pose, and the expression through the face models unless the blendshapes give it
        const result = driver.step(landmarks, !(byScores && scores));
        if (byScores && scores) result.theta = byScores.step(scores);
        status.textContent = `driving: ${driver.count} frames seen`;
        apply(result);
        if (onFrame) onFrame(landmarks, result, shown, scores, frame, scorer && square);
      }
    },
  };
  const button = document.getElementById("webcam");
  button.onclick = () => {  // one camera loop at a time
    button.disabled = true;
    live.start().catch((e) => { button.disabled = false; showError(e); });
  };
  return live;
}

// ARKit's blendshapes of each webcam frame: mediapipe's Face Landmarker for the web (tasks_vision/, served by
// `avatarmav view RUN --webcam` with the model file preprocessing uses, docs/arkit.md), looking at the face's
// square `looks` times, each look where the one before found the face, as core/blendshapes.py does (then the scores
// of a frame barely depend on its framing or on the frames before it); a function of an image to the scores in
// `names`' order (tongueOut, which the model does not score, 0), or null when no face is found. Null when the page
// is served without it.
async function blendshapeScorer(names, info) {
  let vision;
  try {
    vision = await import(new URL("tasks_vision/vision_bundle.mjs", location.href).href);
  } catch (e) {
    return null;
  }
  const fileset = await vision.FilesetResolver.forVisionTasks(new URL("tasks_vision/wasm", location.href).href);
  const landmarker = await vision.FaceLandmarker.createFromOptions(fileset, {
    baseOptions: { modelAssetPath: "face_landmarker.task", delegate: "CPU" }, runningMode: "VIDEO", numFaces: 1,
    outputFaceBlendshapes: true });
  let time = 0;  // the looks' timestamps, look_ms apart: the model's temporal filter smooths nothing
  return (image) => {
    let result;
    for (let k = 0; k < info.looks; k++) result = landmarker.detectForVideo(image, (time += info.look_ms));
    if (!result.faceBlendshapes || !result.faceBlendshapes.length) return null;
    const found = Object.fromEntries(result.faceBlendshapes[0].categories.map((c) => [c.categoryName, c.score]));
    return names.map((name) => found[name] || 0);
  };
}

// Draws into the canvas `square` (face_square_size px) the square of a still the blendshapes are read from
// (core/blendshapes.py's face_square): face_square times the larger side of the landmarks' box around its centre,
// white outside the still; returns `square`
function faceSquare(square, still, landmarks, info) {
  const xs = landmarks.map((p) => p[0]), ys = landmarks.map((p) => p[1]);
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const side = info.face_square * Math.max(x1 - x0, y1 - y0), size = square.width;
  const context = square.getContext("2d");
  context.fillStyle = "white";
  context.fillRect(0, 0, size, size);
  context.drawImage(still, (x0 + x1 - side) / 2, (y0 + y1 - side) / 2, side, side, 0, 0, size, size);
  return square;
}

function loadScript(src) {
  return new Promise((resolve, reject) => {
    const script = Object.assign(document.createElement("script"), { src, onload: resolve, onerror: reject });
    document.head.appendChild(script);
  });
}

async function report(viewer, ui, draw) {
  const extra = {};
  if (params.get("frame") !== null) {
    ui.scrub.value = params.get("frame");
    ui.scrub.dispatchEvent(new Event("input"));
  }
  for (const move of params.getAll("slide")) {
    const [i, v] = move.split(":").map(Number);
    ui.sliders[i].value = v;
    ui.sliders[i].dispatchEvent(new Event("input"));
  }
  // &stills=K: every K-th live step also sends the camera's still and the face's square it scored, as PNGs
  const stills = +(params.get("stills") || 0);
  const record = (landmarks, r, time, scores, frame, square) => ({ landmarks, theta: r.theta,
    rotation: r.pose.rotation, translation: r.pose.translation, time, scores,
    ...(stills && square && extra.live.length % stills === 0 &&
        { still: frame.toDataURL("image/png"), square: square.toDataURL("image/png") }) });
  if (params.get("live_input")) {
    // a file beside the page only: a page's address must not make it fetch from anywhere else
    const input = new URL(params.get("live_input"), location.href);
    if (input.origin !== location.origin || !input.pathname.startsWith(new URL(".", location.href).pathname)) {
      throw new Error(`live_input must be a file beside the page, not ${input.href}`);
    }
    const frames = await fetch(input).then((r) => r.json());
    extra.live = frames.map((landmarks) => {
      const r = ui.live.driver.step(landmarks);
      ui.live.apply(r);
      return record(landmarks, r);
    });
  }
  if (params.get("live")) {
    extra.live = [];
    await ui.live.start(+params.get("live"), (...step) => extra.live.push(record(...step)));
  }
  draw();
  const frames = +(params.get("frames") || 0), t0 = performance.now();  // &frames=N: time N more draws
  for (let i = 0; i < frames; i++) draw();
  const msPerFrame = frames ? (performance.now() - t0) / frames : null;
  const pixels = viewer.pixels();
  let text = "";
  for (let i = 0; i < pixels.length; i += 8192) text += String.fromCharCode(...pixels.subarray(i, i + 8192));
  const resources = performance.getEntriesByType("resource").map((r) => r.name);
  extra.sliders = [...document.querySelectorAll("#sliders label")].map((label) => label.textContent);
  extra.theta = Array.from(ui.theta);
  const posted = await fetch("report", { method: "POST", body: JSON.stringify({
    width: viewer.canvas.width, height: viewer.canvas.height, rgba: btoa(text), errors, resources,
    ms_per_frame: msPerFrame, ...extra }) });
  // a refused report (too large) is said in a small one, not left for the caller to wait for
  if (!posted.ok) throw new Error(`the report was refused: ${posted.status} ${await posted.text()}`);
}

main().catch((e) => {
  errors.push(String(e.message || e));
  document.getElementById("error").textContent = String(e.message || e);
  if (params.get("report")) fetch("report", { method: "POST", body: JSON.stringify({ errors }) });
});
})();
