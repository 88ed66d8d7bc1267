// DexKnot first-frame annotation page (no external resources; served by dexknot.annotate.server).
"use strict";

const N = 10;
const HIT_RADIUS = 9;  // canvas px within which a press grabs an existing point
const canvas = document.getElementById("frame");
const ctx = canvas.getContext("2d");
const el = (id) => document.getElementById(id);

const app = {
  recordings: [], names: [], index: 0, current: null, points: [], proposal: null,
  history: [], rgb: null, depth: null, showDepth: false, missing: new Set(), drag: null,
  box: null, boxStart: null, encoder: null,
};

function describe(name) {
  const [handle, ...rest] = name.split("_");
  const part = rest.join(" ").replace("outer 1", "near the outer pin").replace("inner 1", "near the inner pin")
    .replace("outer 2", "outer part").replace("inner 2", "inner part");
  return `${handle} handle, ${part}`;
}

async function api(path, body) {
  const options = body === undefined ? {} : {method: "POST", headers: {"Content-Type": "application/json"},
                                              body: JSON.stringify(body)};
  const response = await fetch(path, options);
  const data = await response.json();
  if (!response.ok) throw new Error(data.error || response.statusText);
  return data;
}

function loadImage(src) {
  return new Promise((resolve, reject) => {
    const image = new Image();
    image.onload = () => resolve(image);
    image.onerror = () => reject(new Error(`cannot load ${src}`));
    image.src = src;
  });
}

function setStatus(text) { el("status").textContent = text; }

function updateProgress(done, total, effort) {
  const proposals = effort && effort.n_recordings_proposed ?
    ` (proposals: ${effort.n_accepted} points accepted, ${effort.n_moved} moved)` : "";
  el("progress").textContent = `${done} of ${total} recordings annotated${proposals}`;
}

function nextUnplaced() { return app.points.findIndex((p) => p === null); }

function attention(i) {
  const p = app.proposal;
  return Boolean(p && p.low_similarity && p.low_similarity[i] && app.points[i] &&
    p.keypoints[i][0] === app.points[i][0] && p.keypoints[i][1] === app.points[i][1]);
}

function renderLegend() {
  const legend = el("legend");
  legend.innerHTML = "";
  const next = nextUnplaced();
  app.names.forEach((name, i) => {
    const item = document.createElement("li");
    item.textContent = `${name}: ${describe(name)}`;
    item.className = `${i < N / 2 ? "left" : "right"}${i === next ? " next" : ""}` +
      `${app.points[i] ? " placed" : ""}${attention(i) ? " attention" : ""}`;
    legend.appendChild(item);
  });
}

function draw() {
  if (!app.rgb) return;
  ctx.globalAlpha = 1;
  ctx.drawImage(app.rgb, 0, 0);
  if (app.showDepth && app.depth) {
    ctx.globalAlpha = 0.55;
    ctx.drawImage(app.depth, 0, 0);
    ctx.globalAlpha = 1;
  }
  if (app.box) {
    ctx.setLineDash([6, 4]);
    ctx.lineWidth = 2;
    ctx.strokeStyle = "#ffe14d";
    ctx.strokeRect(app.box[0] + 0.5, app.box[1] + 0.5, app.box[2] - app.box[0], app.box[3] - app.box[1]);
    ctx.setLineDash([]);
  }
  app.points.forEach((p, i) => {
    if (!p) return;
    const [x, y] = [p[0] + 0.5, p[1] + 0.5];
    const proposed = app.proposal && app.proposal.keypoints &&
      app.proposal.keypoints[i][0] === p[0] && app.proposal.keypoints[i][1] === p[1];
    ctx.lineWidth = 2;
    ctx.strokeStyle = i < N / 2 ? "#3d8bff" : "#ff8a1f";
    ctx.fillStyle = ctx.strokeStyle;
    ctx.beginPath();
    ctx.arc(x, y, 5, 0, 2 * Math.PI);
    if (proposed) ctx.stroke(); else ctx.fill();
    if (attention(i)) {
      ctx.setLineDash([3, 3]);
      ctx.strokeStyle = "#ff3030";
      ctx.beginPath();
      ctx.arc(x, y, 10, 0, 2 * Math.PI);
      ctx.stroke();
      ctx.setLineDash([]);
    }
    if (app.missing.has(i)) {
      ctx.strokeStyle = "#ff00ff";
      ctx.strokeRect(x - 8, y - 8, 16, 16);
    }
    ctx.font = "bold 13px system-ui, sans-serif";
    ctx.lineWidth = 3;
    ctx.strokeStyle = "#000";
    ctx.strokeText(String(i + 1), x + 7, y - 7);
    ctx.fillStyle = "#fff";
    ctx.fillText(String(i + 1), x + 7, y - 7);
  });
  renderLegend();
}

async function checkDepth() {
  if (!app.current) return;
  const result = await api(`/api/recording/${encodeURIComponent(app.current.id)}/check`, {keypoints: app.points});
  app.missing = new Set(result.missing_depth);
  el("warning").textContent = app.missing.size ?
    `No depth under keypoint ${[...app.missing].map((i) => i + 1).join(", ")}: move it onto the bag surface ` +
    "(it has no 3-D position until tracked onto valid depth)." : "";
  draw();
}

function changed() { draw(); checkDepth().catch((error) => setStatus(error.message)); }

function pushHistory() { app.history.push(app.points.map((p) => (p ? [...p] : null))); }

async function show(index) {
  app.index = (index + app.recordings.length) % app.recordings.length;
  const entry = app.recordings[app.index];
  setStatus(`loading ${entry.id} ...`);
  const id = encodeURIComponent(entry.id);
  const info = await api(`/api/recording/${id}`);
  [app.rgb, app.depth] = await Promise.all([loadImage(`/api/recording/${id}/rgb.png`),
                                            loadImage(`/api/recording/${id}/depth.png`)]);
  canvas.width = info.width;
  canvas.height = info.height;
  app.current = info;
  app.proposal = info.proposal && info.proposal.keypoints ? info.proposal : null;
  const start = info.annotations ? info.annotations.keypoints : app.proposal ? app.proposal.keypoints : null;
  app.points = start ? start.map((p) => [p[0], p[1]]) : new Array(N).fill(null);
  app.history = [];
  app.missing = new Set();
  app.box = info.annotations && info.annotations.box ? [...info.annotations.box] : null;
  el("recording-name").textContent = `${info.id} (${info.bag_id}, ${info.deformation}) ` +
    `${app.index + 1}/${app.recordings.length}`;
  const note = info.annotations ? "saved annotation loaded for editing" :
    app.proposal ? "proposed by the encoder: confirm or drag, then save" :
    info.proposal && info.proposal.error ? `no proposal: ${info.proposal.error}` : "click to place keypoint 1";
  setStatus(note);
  changed();
}

function canvasPoint(event) {
  const rect = canvas.getBoundingClientRect();
  const u = (event.clientX - rect.left) * (canvas.width / rect.width) - 0.5;
  const v = (event.clientY - rect.top) * (canvas.height / rect.height) - 0.5;
  return [Math.round(Math.min(Math.max(u, 0), canvas.width - 1) * 100) / 100,
          Math.round(Math.min(Math.max(v, 0), canvas.height - 1) * 100) / 100];
}

canvas.addEventListener("mousedown", (event) => {
  const [u, v] = canvasPoint(event);
  if (event.shiftKey) {
    app.boxStart = [u, v];
    app.box = [u, v, u, v];
    return;
  }
  let nearest = -1;
  let best = HIT_RADIUS;
  app.points.forEach((p, i) => {
    if (p && Math.hypot(p[0] - u, p[1] - v) <= best) { best = Math.hypot(p[0] - u, p[1] - v); nearest = i; }
  });
  pushHistory();
  if (nearest >= 0) {
    app.drag = nearest;
    return;
  }
  const next = nextUnplaced();
  if (next < 0) {
    app.history.pop();
    setStatus("all 10 keypoints placed: drag one to move it, or save");
    return;
  }
  app.points[next] = [u, v];
  changed();
});

canvas.addEventListener("mousemove", (event) => {
  if (app.boxStart) {
    const [u, v] = canvasPoint(event);
    const [u0, v0] = app.boxStart;
    app.box = [Math.min(u0, u), Math.min(v0, v), Math.max(u0, u), Math.max(v0, v)];
    draw();
    return;
  }
  if (app.drag === null) return;
  app.points[app.drag] = canvasPoint(event);
  draw();
});

async function proposeFromBox() {
  if (!app.encoder) { setStatus("box kept (saved with the annotation); start with --encoder for proposals"); return; }
  setStatus("proposing from the box ...");
  try {
    const result = await api(`/api/recording/${encodeURIComponent(app.current.id)}/propose`, {box: app.box});
    pushHistory();
    app.proposal = result.proposal;
    app.points = result.proposal.keypoints.map((p) => [p[0], p[1]]);
    setStatus("proposed from the box: confirm or drag, then save");
    changed();
  } catch (error) {
    setStatus(`no proposal: ${error.message}`);
  }
}

window.addEventListener("mouseup", () => {
  if (app.boxStart) {
    app.boxStart = null;
    if (app.box[2] - app.box[0] < 2 || app.box[3] - app.box[1] < 2) { app.box = null; draw(); return; }
    draw();
    proposeFromBox();
    return;
  }
  if (app.drag === null) return;
  app.drag = null;
  changed();
});

function undo() {
  if (!app.history.length) { setStatus("nothing to undo"); return; }
  app.points = app.history.pop();
  changed();
}

async function save() {
  if (nextUnplaced() >= 0) {
    setStatus(`place all 10 keypoints before saving (next: ${nextUnplaced() + 1})`);
    return;
  }
  try {
    const body = app.box ? {keypoints: app.points, box: app.box} : {keypoints: app.points};
    const result = await api(`/api/recording/${encodeURIComponent(app.current.id)}/save`, body);
    app.recordings[app.index].done = true;
    app.current.annotations = {keypoints: app.points};
    updateProgress(result.done, result.total, result.effort);
    const effort = result.proposal ? ` (${result.proposal.n_accepted} proposals accepted, ` +
      `${result.proposal.n_moved} moved)` : "";
    setStatus(`saved ${result.saved}${effort}`);
  } catch (error) {
    setStatus(`not saved: ${error.message}`);
  }
}

function toggleDepth(value) {
  app.showDepth = value === undefined ? !app.showDepth : value;
  el("depth-toggle").checked = app.showDepth;
  draw();
}

el("prev").onclick = () => show(app.index - 1);
el("next").onclick = () => show(app.index + 1);
el("skip").onclick = () => show(app.index + 1);
el("undo").onclick = undo;
el("save").onclick = save;
el("depth-toggle").onchange = (event) => toggleDepth(event.target.checked);

window.addEventListener("keydown", (event) => {
  const key = event.key.toLowerCase();
  if ((event.ctrlKey || event.metaKey) && key === "z") { event.preventDefault(); undo(); return; }
  if ((event.ctrlKey || event.metaKey) && key === "s") { event.preventDefault(); save(); return; }
  if (event.ctrlKey || event.metaKey || event.altKey) return;
  if (key === "n" || key === "arrowright" || key === "k") show(app.index + 1);
  else if (key === "p" || key === "arrowleft") show(app.index - 1);
  else if (key === "z") undo();
  else if (key === "s") save();
  else if (key === "d") toggleDepth();
});

(async () => {
  const state = await api("/api/state");
  app.recordings = state.recordings;
  app.names = state.keypoint_names;
  app.encoder = state.encoder;
  updateProgress(state.done, state.total, state.effort);
  const first = app.recordings.findIndex((r) => !r.done);
  await show(first < 0 ? 0 : first);
})().catch((error) => setStatus(error.message));
