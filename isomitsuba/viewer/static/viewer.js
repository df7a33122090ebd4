// isomitsuba view: the page's side of the websocket protocol (see server.py).
// Requests are JSON objects with an increasing "id"; each frame says which request it
// reflects ("ack"), so the page can time a change to its image. window.viewer exposes
// the state, counters and timings to the browser tests and scripts/bench_viewer.py.
"use strict";

const $ = (id) => document.getElementById(id);
const canvas = $("view"), ctx = canvas.getContext("2d");
const viewer = window.viewer = {
  state: null, session: null, frames: 0, lastFrame: null, errors: [],
  sentAt: {}, sentKinds: [], isoLatencies: [], isoRenderMs: [], connected: false, closed: false, nextId: 1,
  selected: 0, send,
};

// ------------------------------------------------------------------ connection
const ws = new WebSocket(`ws://${location.host}/ws`);
ws.binaryType = "blob";
let pendingFrame = null;
ws.onopen = () => { viewer.connected = true; };
ws.onclose = () => {
  viewer.closed = true;
  showError("connection to the viewer closed (server stopped?); reload the page to reconnect");
};
ws.onmessage = (event) => {
  if (typeof event.data !== "string") { drawFrame(pendingFrame, event.data); return; }
  const msg = JSON.parse(event.data);
  if (msg.type === "state") applyState(msg);
  else if (msg.type === "frame") pendingFrame = msg;
  else if (msg.type === "error") showError(msg.message);
};

function send(request) {
  if (ws.readyState !== WebSocket.OPEN) return null;
  request.id = viewer.nextId++;
  viewer.sentAt[request.id] = performance.now();
  viewer.sentKinds.push(request.type);
  if (viewer.sentKinds.length > 200) viewer.sentKinds.splice(0, 100);   // bounded
  ws.send(JSON.stringify(request));
  return request.id;
}

// ------------------------------------------------------------------ frames
let drawing = Promise.resolve();
function drawFrame(meta, blob) {
  drawing = drawing.then(async () => {
    const image = await createImageBitmap(blob);
    ctx.imageSmoothingEnabled = true;
    ctx.drawImage(image, 0, 0, canvas.width, canvas.height);
    image.close();
    const now = performance.now();
    viewer.frames += 1;
    viewer.lastFrame = Object.assign({shownAt: now}, meta);
    for (const id of Object.keys(viewer.sentAt)) {         // keep the pending ones only
      if (meta.ack !== null && Number(id) < meta.ack && Number(id) !== isoPending) {
        delete viewer.sentAt[id];
      }
    }
    if (isoPending !== null && meta.ack !== null && meta.ack >= isoPending) {
      viewer.isoLatencies.push(now - viewer.sentAt[isoPending]);
      viewer.isoRenderMs.push(meta.render_ms);
      isoPending = null;
    }
    const rays = meta.rays_per_s / 1e6;
    $("stat-frame").textContent =
      `${meta.width}x${meta.height}  ${meta.spp}/${viewer.state.max_spp} spp  ` +
      `${meta.render_ms.toFixed(1)} ms  ${rays.toFixed(2)} Mrays/s (camera rays)`;
    $("export-note").textContent =
      `view.xml: isomitsuba render view.xml -o view.exr --passes ${meta.spp}` +
      " reproduces this image";
  }).catch((e) => showError(`could not show a frame: ${e}`));
}

// ------------------------------------------------------------------ errors
let errorTimer = null;
function showError(message) {
  viewer.errors.push(message);
  const box = $("error");
  box.textContent = message;
  box.hidden = false;
  clearTimeout(errorTimer);
  if (!viewer.closed) errorTimer = setTimeout(() => { box.hidden = true; }, 6000);
}

// ------------------------------------------------------------------ state
function applyState(state) {
  viewer.state = state;
  viewer.session = state.session;
  $("file").textContent = state.file;
  const [w, h] = state.size;
  if (canvas.width !== w || canvas.height !== h) {
    canvas.width = w; canvas.height = h;
    const scale = Math.min(1, 720 / Math.max(w, h));
    canvas.style.width = `${w * scale}px`; canvas.style.height = `${h * scale}px`;
  }
  if (viewer.selected >= state.surfaces.length) viewer.selected = 0;
  const [lo, hi] = state.range;
  const iso = $("iso");
  iso.min = lo; iso.max = hi; iso.step = (hi - lo) / 1000;
  iso.value = state.surfaces[viewer.selected].iso;
  $("iso-value").value = state.surfaces[viewer.selected].iso;
  $("range").textContent = `range ${lo} .. ${hi}`;
  drawHistogram(state);
  for (const [name, option] of Object.entries(state.options)) {
    const select = $(`opt-${name}`);
    select.replaceChildren(...option.choices.map((c) => new Option(c, c)));
    select.value = option.value;
    select.disabled = name === "shading" && state.integrator !== "isodirect";
  }
  $("opt-shadows").checked = state.shadows;
  $("opt-shadows").disabled = state.integrator !== "isodirect";
  $("follow").checked = state.follow;
  $("follow").disabled = state.lights === 0;
  buildSurfaces(state);
  for (const [id, name] of [["save-exr", "view.exr"], ["save-png", "view.png"],
                            ["export", "view.xml"]]) {
    $(id).href = `/session/${state.session}/${name}`;
  }
}

function drawHistogram(state) {
  const hist = $("histogram"), g = hist.getContext("2d");
  const counts = state.histogram, top = Math.log10(Math.max(...counts) + 1);
  g.clearRect(0, 0, hist.width, hist.height);
  g.fillStyle = "#6a8caf";
  const bw = hist.width / counts.length;
  counts.forEach((c, i) => {
    const bh = hist.height * Math.log10(c + 1) / top;
    g.fillRect(i * bw, hist.height - bh, Math.max(1, bw - 0.5), bh);
  });
  const [lo, hi] = state.range, box = $("suggestions");
  box.replaceChildren();
  g.strokeStyle = "#f0c040";
  const marks = state.suggestions.flatMap((s) => s.values.map((v) => ({v, how: s.how})))
    .sort((a, b) => a.v - b.v);
  const rowEnd = [];                                 // labels that would overlap: next row
  for (const {v, how} of marks) {
    const x = (v - lo) / (hi - lo) * hist.width;
    g.beginPath(); g.moveTo(x, 0); g.lineTo(x, hist.height); g.stroke();
    let row = rowEnd.findIndex((end) => x - 18 > end);
    if (row < 0) { row = rowEnd.length; rowEnd.push(0); }
    rowEnd[row] = x + 18;
    const b = document.createElement("button");
    b.type = "button"; b.className = "suggestion";
    b.textContent = v.toPrecision(3); b.title = how;
    b.style.left = `${x}px`; b.style.top = `${row * 17}px`;
    b.onclick = () => setIso(v);
    box.append(b);
  }
  box.style.height = `${17 * Math.max(1, rowEnd.length) + 2}px`;
}

const toLinear = (c) => (c <= 0.04045 ? c / 12.92 : ((c + 0.055) / 1.055) ** 2.4);
const toSrgb = (c) => (c <= 0.0031308 ? 12.92 * c : 1.055 * c ** (1 / 2.4) - 0.055);
function hexOf(rgb) {
  return "#" + rgb.map((c) => Math.round(255 * toSrgb(Math.min(1, Math.max(0, c))))
    .toString(16).padStart(2, "0")).join("");
}

function buildSurfaces(state) {
  const list = $("surfaces");
  list.replaceChildren(...state.surfaces.map((s, i) => {
    const li = document.createElement("li");
    li.className = i === viewer.selected ? "selected" : "";
    const pick = document.createElement("input");
    pick.type = "radio"; pick.name = "surface"; pick.checked = i === viewer.selected;
    pick.onchange = () => { viewer.selected = i; applyState(viewer.state); };
    const label = document.createElement("span");
    label.textContent = `${s.id}: iso ${Number(s.iso).toPrecision(4)}`;
    const colour = document.createElement("input");
    colour.type = "color"; colour.className = "colour";
    colour.value = s.colour ? hexOf(s.colour) : "#808080";
    colour.title = s.colour ? "diffuse colour" : "not a diffuse BSDF: a colour replaces it";
    colour.oninput = () => {
      const hex = colour.value;
      const rgb = [1, 3, 5].map((k) => toLinear(parseInt(hex.slice(k, k + 2), 16) / 255));
      send({type: "colour", surface: i, rgb});
    };
    const remove = document.createElement("button");
    remove.type = "button"; remove.className = "remove"; remove.textContent = "remove";
    remove.disabled = state.surfaces.length === 1;
    remove.onclick = () => send({type: "remove_surface", surface: i});
    li.append(pick, label, colour, remove);
    return li;
  }));
}

// ------------------------------------------------------------------ iso
let isoPending = null, isoQueued = null;
function setIso(value) {
  isoQueued = Number(value);
  $("iso").value = value; $("iso-value").value = value;
  setTimeout(flushIso, 10);          // coalesce slider events (timers also run in background tabs)
}
function flushIso() {
  if (isoQueued === null) return;
  const id = send({type: "iso", surface: viewer.selected, value: isoQueued});
  if (id !== null) isoPending = id;
  isoQueued = null;
}
$("iso").addEventListener("input", (e) => setIso(e.target.value));
$("iso-value").addEventListener("change", (e) => setIso(e.target.value));

// ------------------------------------------------------------------ camera
const pointers = new Map();
let drag = {op: null, dx: 0, dy: 0, scheduled: false}, pinch = null, stillTimer = null;
function queueCamera(op, dx, dy) {
  if (drag.op !== null && drag.op !== op) flushCamera();
  drag.op = op; drag.dx += dx; drag.dy += dy;
  if (!drag.scheduled) { drag.scheduled = true; setTimeout(flushCamera, 10); }
}
function flushCamera() {
  drag.scheduled = false;
  if (drag.op === null) return;
  send({type: "camera", op: drag.op, dx: drag.dx, dy: drag.dy});
  drag = {op: null, dx: 0, dy: 0, scheduled: drag.scheduled};
}
function still(delay) {
  clearTimeout(stillTimer);
  stillTimer = setTimeout(() => { flushCamera(); send({type: "still"}); }, delay);
}
canvas.addEventListener("contextmenu", (e) => e.preventDefault());
canvas.addEventListener("pointerdown", (e) => {
  try { canvas.setPointerCapture(e.pointerId); } catch (err) { /* synthetic pointer */ }
  pointers.set(e.pointerId, {x: e.clientX, y: e.clientY,
                             pan: e.button === 2 || e.shiftKey || e.button === 1});
  if (pointers.size === 2) {
    const [a, b] = [...pointers.values()];
    pinch = Math.hypot(a.x - b.x, a.y - b.y);
  }
  clearTimeout(stillTimer);
});
canvas.addEventListener("pointermove", (e) => {
  const p = pointers.get(e.pointerId);
  if (!p) return;
  const dx = e.clientX - p.x, dy = e.clientY - p.y;
  p.x = e.clientX; p.y = e.clientY;
  if (pointers.size === 2) {                       // pinch: zoom
    const [a, b] = [...pointers.values()];
    const d = Math.hypot(a.x - b.x, a.y - b.y);
    queueCamera("zoom", 0, 3 * (pinch - d));
    pinch = d;
  } else {
    queueCamera(p.pan ? "pan" : "orbit", dx, dy);
  }
});
function pointerEnd(e) {
  if (!pointers.delete(e.pointerId)) return;
  if (pointers.size < 2) pinch = null;
  if (pointers.size === 0) still(0);
}
canvas.addEventListener("pointerup", pointerEnd);
canvas.addEventListener("pointercancel", pointerEnd);
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  queueCamera("zoom", 0, e.deltaY);
  still(250);
}, {passive: false});

// ------------------------------------------------------------------ pickers
for (const name of ["method", "normals", "traversal", "shading"]) {
  $(`opt-${name}`).addEventListener("change", (e) =>
    send({type: "option", name, value: e.target.value}));
}
$("opt-shadows").addEventListener("change", (e) =>
  send({type: "option", name: "shadows", value: String(e.target.checked)}));
$("follow").addEventListener("change", (e) => send({type: "follow", value: e.target.checked}));
$("add-surface").addEventListener("click", () =>
  send({type: "add_surface", iso: Number($("iso").value)}));
$("open-form").addEventListener("submit", (e) => {
  e.preventDefault();
  send({type: "open", path: $("open-path").value});
});
