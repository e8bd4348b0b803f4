// dlo-data viewer: lists served datasets and episodes, plays one episode on a 2D canvas (top
// view of the table), and draws the dataset's action split and delta histograms. Plain DOM and
// canvas, no external code, so it works on a lab network without internet.
"use strict";

const COLORS = {
  rope: "#e07b00", ghost: "#cbd5e1", point: "#9a4f00",
  left: "#1d4ed8", right: "#c026d3", // also the PNG/GIF views (views/draw.py) and MCAP markers grid: "#eef2f7", axis: "#94a3b8", text: "#334155",
};
const PAGE = 500;

const state = {
  datasets: [], dataset: null, offset: 0, total: 0,
  episode: null, step: 0, playing: false, lastFrame: 0, view: null,
};
// Exposed for tests and for poking at data from the browser console.
window.dloViewer = state;

const $ = (id) => document.getElementById(id);

async function getJSON(path) {
  const r = await fetch(path, { credentials: "same-origin" });
  if (!r.ok) {
    let msg = r.statusText;
    try { msg = (await r.json()).error || msg; } catch (e) { /* not JSON */ }
    throw new Error(`${path}: ${r.status} ${msg}`);
  }
  return r.json();
}

function dsPath(id) { return id.split("/").map(encodeURIComponent).join("/"); }

function decode(a) {
  if (Array.isArray(a)) return { data: a.flat(Infinity), shape: null };
  const bin = atob(a.data);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  const T = { float32: Float32Array, float64: Float64Array, int16: Int16Array,
              int32: Int32Array, int64: BigInt64Array, uint8: Uint8Array }[a.dtype];
  let data = new T(bytes.buffer);
  if (a.dtype === "int64") data = Array.from(data, Number);
  return { data, shape: a.shape };
}

function setStatus(text) {
  const s = $("status");
  s.textContent = text;
  s.dataset.step = String(state.step);
  s.dataset.episode = state.episode ? String(state.episode.id) : "";
  s.dataset.playing = String(state.playing);
}

// ---------------------------------------------------------------- datasets and episode list
async function loadDatasets() {
  const { datasets } = await getJSON("/api/datasets");
  state.datasets = datasets;
  const sel = $("dataset");
  sel.innerHTML = "";
  for (const d of datasets) {
    const o = document.createElement("option");
    o.value = d.id;
    o.textContent = d.error ? `${d.id} (error)` : `${d.id} (${d.episodes} episodes)`;
    sel.appendChild(o);
  }
  const wanted = new URLSearchParams(location.hash.slice(1)).get("dataset");
  if (wanted && datasets.some((d) => d.id === wanted)) sel.value = wanted;
  if (datasets.length) await selectDataset(sel.value);
  else $("dataset-info").textContent = "no datasets under the served folders";
}

function fillFacet(select, counts) {
  const keep = select.value;
  select.innerHTML = '<option value="">all</option>';
  for (const [k, n] of Object.entries(counts)) {
    const o = document.createElement("option");
    o.value = k;
    o.textContent = `${k} (${n})`;
    select.appendChild(o);
  }
  if (keep && keep in counts) select.value = keep;
}

async function selectDataset(id) {
  state.dataset = state.datasets.find((d) => d.id === id) || null;
  state.offset = 0;
  $("f-source").value = "";
  $("f-rope").value = "";
  if (!state.dataset) return;
  const d = state.dataset;
  $("dataset-info").textContent = d.error ? d.error
    : `${d.episodes} episodes, ${d.transitions} transitions, ${d.shards} shard(s), ` +
      `schema ${d.schema_version}`;
  await Promise.all([loadEpisodes(), loadStats()]);
  const wanted = Number(new URLSearchParams(location.hash.slice(1)).get("episode"));
  if (Number.isFinite(wanted) && new URLSearchParams(location.hash.slice(1)).has("episode")) {
    await loadEpisode(wanted, true);
  } else {
    // nothing asked for: show the first listed episode (paused), not an empty canvas
    const first = document.querySelector("#episodes tbody tr");
    if (first) await loadEpisode(Number(first.dataset.episode), false);
  }
}

async function loadEpisodes() {
  const q = new URLSearchParams({ offset: state.offset, limit: PAGE });
  if ($("f-source").value) q.set("source", $("f-source").value);
  if ($("f-rope").value) q.set("rope", $("f-rope").value);
  const res = await getJSON(`/api/datasets/${dsPath(state.dataset.id)}/episodes?${q}`);
  state.total = res.total;
  fillFacet($("f-source"), res.facets.source);
  fillFacet($("f-rope"), res.facets.rope);
  const body = $("episodes").querySelector("tbody");
  body.innerHTML = "";
  for (const e of res.episodes) {
    const tr = document.createElement("tr");
    tr.dataset.episode = e.id;
    for (const v of [e.id, e.transitions, e.source, e.rope_id]) {
      const td = document.createElement("td");
      td.textContent = v;
      tr.appendChild(td);
    }
    tr.addEventListener("click", () => loadEpisode(e.id, true));
    body.appendChild(tr);
  }
  $("episode-count").textContent = `${res.total} episode(s) match`;
  const last = Math.min(state.offset + PAGE, res.total);
  $("page-info").textContent = res.total ? `${state.offset + 1}-${last}` : "";
  $("prev-page").disabled = state.offset === 0;
  $("next-page").disabled = last >= res.total;
}

// ---------------------------------------------------------------- one episode
async function loadEpisode(id, autoplay) {
  const url = `/api/datasets/${dsPath(state.dataset.id)}/episodes/${id}?encoding=base64`;
  const ticket = (state.loadTicket = (state.loadTicket || 0) + 1);
  const e = await getJSON(url);
  if (ticket !== state.loadTicket) return; // a later choice (a click) wins over this load
  const states = decode(e.states).data;
  const active = decode(e.active).data;
  const index = decode(e.index).data;
  const delta = decode(e.delta).data;
  const T = e.transitions;
  state.episode = { id: e.id, T, states, active, index, delta, source: e.source,
                    rope: e.rope_id, n: states.length / ((T + 1) * 3) };
  state.view = fitView(state.episode);
  state.step = 0;
  for (const tr of document.querySelectorAll("#episodes tbody tr")) {
    tr.classList.toggle("selected", Number(tr.dataset.episode) === e.id);
  }
  $("step").max = String(T);
  $("step").value = "0";
  $("step").disabled = false;
  $("play").disabled = false;
  history.replaceState(null, "", `#dataset=${encodeURIComponent(state.dataset.id)}&episode=${e.id}`);
  draw();
  if (autoplay) play(true);
}

function point(ep, t, i) {
  const o = (t * ep.n + i) * 3;
  return [ep.states[o], ep.states[o + 1]];
}

function target(ep, t, hand) {
  const i = ep.index[t * 2 + hand];
  const [x, y] = point(ep, t, i);
  const o = (t * 2 + hand) * 2;
  return { i, x, y, tx: x + ep.delta[o], ty: y + ep.delta[o + 1] };
}

function fitView(ep) {
  let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
  const grow = (x, y) => {
    x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
  };
  for (let t = 0; t <= ep.T; t++) for (let i = 0; i < ep.n; i++) grow(...point(ep, t, i));
  for (let t = 0; t < ep.T; t++) {
    for (let h = 0; h < 2; h++) if (ep.active[t * 2 + h]) { const g = target(ep, t, h); grow(g.tx, g.ty); }
  }
  const c = $("rope");
  const pad = 36;
  const span = Math.max(x1 - x0, y1 - y0, 0.05);
  const scale = Math.min(c.width - 2 * pad, c.height - 2 * pad) / span;
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  // Table frame: x to the right, y up (canvas y grows downwards).
  return { scale, px: (x) => c.width / 2 + (x - cx) * scale, py: (y) => c.height / 2 - (y - cy) * scale };
}

function polyline(ctx, ep, t, v) {
  ctx.beginPath();
  for (let i = 0; i < ep.n; i++) {
    const [x, y] = point(ep, t, i);
    if (i === 0) ctx.moveTo(v.px(x), v.py(y)); else ctx.lineTo(v.px(x), v.py(y));
  }
  ctx.stroke();
}

function arrow(ctx, x0, y0, x1, y1, color) {
  ctx.strokeStyle = color;
  ctx.fillStyle = color;
  ctx.lineWidth = 2.5;
  ctx.beginPath(); ctx.moveTo(x0, y0); ctx.lineTo(x1, y1); ctx.stroke();
  const a = Math.atan2(y1 - y0, x1 - x0), h = 9;
  ctx.beginPath();
  ctx.moveTo(x1, y1);
  ctx.lineTo(x1 - h * Math.cos(a - 0.45), y1 - h * Math.sin(a - 0.45));
  ctx.lineTo(x1 - h * Math.cos(a + 0.45), y1 - h * Math.sin(a + 0.45));
  ctx.closePath(); ctx.fill();
}

function drawGrid(ctx, v, c) {
  ctx.strokeStyle = COLORS.grid;
  ctx.lineWidth = 1;
  const stepPx = 0.05 * v.scale; // 5 cm grid
  if (stepPx < 8) return;
  for (let x = c.width / 2 % stepPx; x < c.width; x += stepPx) {
    ctx.beginPath(); ctx.moveTo(x, 0); ctx.lineTo(x, c.height); ctx.stroke();
  }
  for (let y = c.height / 2 % stepPx; y < c.height; y += stepPx) {
    ctx.beginPath(); ctx.moveTo(0, y); ctx.lineTo(c.width, y); ctx.stroke();
  }
  ctx.fillStyle = COLORS.axis;
  ctx.font = "11px 'Liberation Sans', Arial, sans-serif";
  ctx.fillText("grid 5 cm, top view (x right, y up)", 8, c.height - 8);
}

function draw() {
  const c = $("rope"), ctx = c.getContext("2d"), ep = state.episode, v = state.view;
  ctx.clearRect(0, 0, c.width, c.height);
  if (!ep) return;
  drawGrid(ctx, v, c);
  const t = state.step;
  ctx.lineJoin = "round"; ctx.lineCap = "round";
  if (t < ep.T) {
    ctx.strokeStyle = COLORS.ghost; ctx.lineWidth = 3; polyline(ctx, ep, t + 1, v);
  }
  ctx.strokeStyle = COLORS.rope; ctx.lineWidth = 6; polyline(ctx, ep, t, v);
  ctx.fillStyle = COLORS.point;
  for (let i = 0; i < ep.n; i++) {
    const [x, y] = point(ep, t, i);
    ctx.beginPath(); ctx.arc(v.px(x), v.py(y), 1.6, 0, 2 * Math.PI); ctx.fill();
  }
  const [hx, hy] = point(ep, t, 0);
  ctx.fillStyle = COLORS.text; ctx.font = "11px 'Liberation Sans', Arial, sans-serif";
  ctx.fillText("0", v.px(hx) + 6, v.py(hy) - 6);
  const words = [];
  if (t < ep.T) {
    for (let h = 0; h < 2; h++) {
      const name = h === 0 ? "left" : "right";
      if (!ep.active[t * 2 + h]) { words.push(`${name}: idle`); continue; }
      const g = target(ep, t, h), col = h === 0 ? COLORS.left : COLORS.right;
      arrow(ctx, v.px(g.x), v.py(g.y), v.px(g.tx), v.py(g.ty), col);
      ctx.fillStyle = col;
      ctx.beginPath(); ctx.arc(v.px(g.x), v.py(g.y), 5.5, 0, 2 * Math.PI); ctx.fill();
      ctx.fillStyle = "#fff"; ctx.font = "bold 8px 'Liberation Sans', Arial, sans-serif";
      ctx.fillText(h === 0 ? "L" : "R", v.px(g.x) - 2.5, v.py(g.y) + 3);
      const mm = Math.hypot(g.tx - g.x, g.ty - g.y) * 1000;
      words.push(`${name}: segment ${g.i}, |δ| ${mm.toFixed(1)} mm`);
    }
  } else {
    words.push("final state");
  }
  $("action").textContent = words.join("  ·  ");
  $("step").value = String(t);
  setStatus(`episode ${ep.id} (${ep.source}, ${ep.rope}): step ${t} / ${ep.T}`);
}

function play(on) {
  state.playing = on;
  $("play").textContent = on ? "pause" : "play";
  setStatus($("status").textContent);
  if (on) requestAnimationFrame(tick);
}

function tick(now) {
  if (!state.playing || !state.episode) return;
  const fps = Math.max(1, Math.min(60, Number($("fps").value) || 4));
  if (now - state.lastFrame >= 1000 / fps) {
    state.lastFrame = now;
    state.step = state.step >= state.episode.T ? 0 : state.step + 1;
    draw();
  }
  requestAnimationFrame(tick);
}

// ---------------------------------------------------------------- statistics charts
function bars(canvas, labels, values, colors, title) {
  const ctx = canvas.getContext("2d"), W = canvas.width, H = canvas.height;
  ctx.clearRect(0, 0, W, H);
  const left = 40, bottom = 22, top = 10;
  const max = Math.max(1, ...values);
  const bw = (W - left - 8) / Math.max(values.length, 1);
  ctx.strokeStyle = COLORS.axis; ctx.lineWidth = 1;
  ctx.beginPath(); ctx.moveTo(left, top); ctx.lineTo(left, H - bottom); ctx.lineTo(W - 4, H - bottom); ctx.stroke();
  ctx.font = "10px 'Liberation Sans', Arial, sans-serif"; ctx.fillStyle = COLORS.text;
  ctx.fillText(String(max), 2, top + 8);
  ctx.fillText("0", 28, H - bottom);
  values.forEach((v, k) => {
    const h = (v / max) * (H - bottom - top);
    ctx.fillStyle = Array.isArray(colors) ? colors[k % colors.length] : colors;
    ctx.fillRect(left + k * bw + 1, H - bottom - h, Math.max(bw - 2, 1), h);
  });
  ctx.fillStyle = COLORS.text;
  const every = Math.ceil(labels.length / 8);
  labels.forEach((l, k) => {
    if (k % every === 0) ctx.fillText(l, left + k * bw + 1, H - 6);
  });
  if (title) { ctx.fillStyle = COLORS.axis; ctx.fillText(title, W - 150, top + 8); }
}

async function loadStats() {
  const s = await getJSON(`/api/datasets/${dsPath(state.dataset.id)}/stats`);
  const split = s.action_split || {};
  const keys = ["left", "right", "both"];
  const total = keys.reduce((a, k) => a + (split[k] || 0), 0) || 1;
  bars($("split"), keys.map((k) => `${k} ${((100 * (split[k] || 0)) / total).toFixed(0)}%`),
       keys.map((k) => split[k] || 0), [COLORS.left, COLORS.right, "#7c3aed"]);
  const dm = s.delta_magnitude_mm;
  if (dm) {
    bars($("delta-hist"), dm.counts.map((_, k) => dm.edges[k].toFixed(0)), dm.counts, "#0f766e",
         `mean ${dm.mean.toFixed(1)} mm`);
  } else {
    bars($("delta-hist"), [], [], "#0f766e", "no stats in manifest");
  }
  const gh = s.grasp_index_hist || [];
  bars($("grasp-hist"), gh.map((_, k) => String(k)), gh, "#64748b");
}

// ---------------------------------------------------------------- wiring
function wire() {
  $("dataset").addEventListener("change", (ev) => selectDataset(ev.target.value));
  for (const id of ["f-source", "f-rope"]) {
    $(id).addEventListener("change", () => { state.offset = 0; loadEpisodes(); });
  }
  $("prev-page").addEventListener("click", () => { state.offset = Math.max(0, state.offset - PAGE); loadEpisodes(); });
  $("next-page").addEventListener("click", () => { state.offset += PAGE; loadEpisodes(); });
  $("play").addEventListener("click", () => play(!state.playing));
  $("step").addEventListener("input", (ev) => { play(false); state.step = Number(ev.target.value); draw(); });
  // Keyboard: space plays/pauses, arrows step through the episode.
  document.addEventListener("keydown", (ev) => {
    if (!state.episode || ["INPUT", "SELECT"].includes(document.activeElement.tagName)) return;
    if (ev.key === " ") { ev.preventDefault(); play(!state.playing); }
    if (ev.key === "ArrowRight" || ev.key === "ArrowLeft") {
      play(false);
      const d = ev.key === "ArrowRight" ? 1 : -1;
      state.step = Math.max(0, Math.min(state.episode.T, state.step + d));
      draw();
    }
  });
}

wire();
loadDatasets().catch((err) => {
  $("dataset-info").textContent = String(err.message || err);
  setStatus("error: " + (err.message || err));
});
