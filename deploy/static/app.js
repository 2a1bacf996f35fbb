// Polls /api/state and draws it with charts.js (uPlot). /api/state holds the whole history the
// dashboard has (the cloud's metrics.jsonl with --logdir, and every message since it started), so a
// reload redraws the whole curve. Every chart's canvas gets data-points (points drawn), data-series
// and data-bands (points of a shaded std band), and <body> gets data-updates (successful polls),
// data-edges and data-xmin (the earliest time drawn, UNIX s), so a headless browser test can check
// that the charts hold data.
"use strict";

const POLL_MS = Number(new URLSearchParams(location.search).get("poll") || 2000);
const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
                 "#17becf", "#bcbd22", "#7f7f7f"];
const RAW_DASH = [5, 4];

// x: clock time (the dashboard's seconds + wall0), except returns: against env steps.
const charts = {
  uprate: new Chart(byId("c-uprate"), {logY: true, yFormat: v => fmtBytes(v) + "/s"}),
  uptotal: new Chart(byId("c-uptotal"), {logY: true, yFormat: fmtBytes}),
  savings: new Chart(byId("c-savings"), {yFormat: v => fmtNum(v) + "×", yMin: 0}),
  returns: new Chart(byId("c-returns"), {time: false, xFormat: fmtNum, yFormat: fmtNum}),
  down: new Chart(byId("c-down"), {logY: true, yFormat: fmtBytes}),
  version: new Chart(byId("c-version"), {yFormat: fmtNum}),
  updates: new Chart(byId("c-updates"), {yFormat: fmtNum, yMin: 0}),
  losses: new Chart(byId("c-losses"), {yFormat: fmtNum}),
  replay: new Chart(byId("c-replay"), {yFormat: fmtNum, yMin: 0}),
};

function byId(id) { return document.getElementById(id); }
function text(id, v) { byId(id).textContent = v; }
function num(v, f = fmtNum) { return v === null || v === undefined ? "–" : f(v); }

function edgeColours(edges) {
  const out = {};
  Object.keys(edges).sort().forEach((id, i) => { out[id] = PALETTE[i % PALETTE.length]; });
  return out;
}

// The state's x is seconds since the dashboard's wall0 (negative: from the cloud's metrics file).
let WALL0 = 0;
function wall(points) { return (points || []).map(([x, y]) => [WALL0 + x, y]); }

function perEdge(state, colours, key, opts = {}) {
  return Object.entries(state.edges).map(([id, e]) => Object.assign({
    name: `${id}${opts.suffix || ""}`, color: colours[id], points: wall(e.series[key]),
  }, opts.style || {}));
}

// The learner reports many diagnostics; draw the objectives (`*_loss`) in a fixed order, at most 8.
const LOSS_ORDER = ["model_loss", "reward_loss", "kl_loss", "image_loss", "swav_loss", "temp_loss",
                    "act_action_loss", "act_transition_loss", "tpc_loss", "actor_loss", "critic_loss"];
function pickLosses(names) {
  const objectives = names.filter(n => n.endsWith("_loss"));
  const pool = objectives.length ? objectives : names;
  const rank = n => (LOSS_ORDER.indexOf(n) + 1) || LOSS_ORDER.length + 1;
  return pool.sort((a, b) => rank(a) - rank(b) || a.localeCompare(b)).slice(0, 8);
}

function buildSeries(state) {
  const col = edgeColours(state.edges);
  WALL0 = state.wall0 || Date.now() / 1000 - state.now;
  const cs = Object.fromEntries(Object.entries(state.cloud.series).map(([k, pts]) => [k, wall(pts)]));
  const s = {};
  s.uprate = [...perEdge(state, col, "raw_rate", {suffix: " raw", style: {dash: RAW_DASH, width: 1.4}}),
              ...perEdge(state, col, "wire_rate", {suffix: " wire"})];
  s.uptotal = [...perEdge(state, col, "raw_bytes", {suffix: " raw", style: {dash: RAW_DASH, width: 1.4}}),
               ...perEdge(state, col, "wire_bytes", {suffix: " wire"})];
  s.savings = perEdge(state, col, "savings");
  s.down = [...perEdge(state, col, "weights_bytes", {suffix: " weights"}),
            ...perEdge(state, col, "wire_bytes", {suffix: " uplink", style: {dash: RAW_DASH, width: 1.2}})];

  // Train returns against the cloud's total env steps (its mean of the episodes received per
  // report); without a cloud curve, each edge's own episodes against its own env steps.
  s.returns = [];
  const curve = state.cloud.train_curve || [];
  if (curve.length) {
    s.returns.push({name: "train (cloud mean)", color: "#1f77b4", points: curve, mode: "both", radius: 2, width: 1.4});
  }
  if (!curve.length) {
    for (const [id, e] of Object.entries(state.edges)) {
      const train = e.returns.filter(r => !r[3]).map(r => [r[0], r[1]]);
      s.returns.push({name: `${id} train`, color: col[id], points: train, mode: "points", radius: 2.5});
    }
  }
  // [env_step, mean, std, episodes]: the cloud's eval records, or the edges' eval rows (state.py)
  const evalPts = (state.cloud.eval_curve || []).map(r => [r[0], r[1], r[2]]);
  s.returns.push({name: "eval (mean ± std)", color: "#111111", points: evalPts, mode: "both", width: 2.2,
                  radius: 3.5, band: true});
  // train.eval_full: the same eval episodes with every frame kept (P=1)
  const fullPts = state.cloud.eval_full_curve || [];
  if (fullPts.length) s.returns.push({name: "eval, every frame kept", color: "#d62728", points: fullPts,
                                      mode: "both", width: 1.8, radius: 3, dash: RAW_DASH});

  s.version = [{name: "cloud", color: "#111", points: cs.policy_version || [], width: 3},
               ...perEdge(state, col, "policy_version")];
  s.updates = [{name: "updates/s", color: "#9467bd", points: cs.updates_per_s || [], width: 2}];
  s.losses = pickLosses(Object.keys(cs).filter(k => k.startsWith("loss/")).map(k => k.slice(5)))
    .map((k, i) => ({name: k, color: PALETTE[i % PALETTE.length], points: cs["loss/" + k], width: 1.5}));
  s.replay = [];
  if (cs.replay_steps) s.replay.push({name: "replay steps", color: "#2ca02c", points: cs.replay_steps, width: 2});
  if (cs.replay_frames) s.replay.push({name: "kept frames", color: "#ff7f0e", points: cs.replay_frames, width: 2});
  const envKey = ["env_step", "env_steps"].find(k => cs[k]);
  if (envKey) s.replay.push({name: "env steps", color: "#1f77b4", points: cs[envKey], dash: RAW_DASH});
  return {series: s, colours: col};
}

function updateTiles(state) {
  const m = state.summary;
  text("run", state.run);
  text("t-env", num(m.env_steps));
  text("t-upd", num(m.updates));
  text("t-ups", num(m.updates_per_s));
  text("t-ver", num(m.policy_version));
  text("t-lag", m.lag_updates !== null && m.lag_updates !== undefined
    ? `${num(m.max_lag)} (${fmtNum(m.lag_updates)} upd)` : num(m.max_lag));
  text("t-replay", num(m.replay));
  text("t-save", m.savings ? fmtNum(m.savings) + "×" : "–");
  text("t-wire", m.wire_bytes ? fmtBytes(m.wire_bytes) : "–");
  text("t-raw", m.raw_bytes ? fmtBytes(m.raw_bytes) : "–");
  text("t-down", m.weights_bytes ? fmtBytes(m.weights_bytes) : "–");
  text("t-ret", num(m.train_return));
  text("t-eval", m.eval_return_std ? `${num(m.eval_return)} ± ${fmtNum(m.eval_return_std)}` : num(m.eval_return));
  text("t-live", `${m.edges_alive}/${m.edges_known}`);
  text("t-cloud", m.cloud_alive ? "up" : "down");
  updateStorage(m);
  const conn = byId("conn");
  conn.textContent = state.connected ? (state.note || `live · ${state.messages} messages`) : (state.note || "not connected");
  conn.className = "conn" + (state.connected ? " ok" : "");
}

// The cloud's disk: a red "storage full" badge while ingest answers `busy: storage full`, and the
// free bytes against cloud.min_free_bytes (the element is made here, next to the connection line).
function updateStorage(m) {
  let el = byId("storage");
  if (!el) {
    el = document.createElement("div");
    el.id = "storage";
    el.style.cssText = "margin-left:1em;padding:2px 8px;border-radius:4px;font-size:90%;";
    byId("conn").insertAdjacentElement("afterend", el);
  }
  const known = m.storage_free_bytes !== null && m.storage_free_bytes !== undefined;
  const free = known ? `${fmtBytes(m.storage_free_bytes)} free` +
    (m.storage_min_free_bytes ? ` (min ${fmtBytes(m.storage_min_free_bytes)})` : "") : "";
  el.dataset.full = m.storage_full ? "1" : "0";
  el.hidden = !known && !m.storage_full;
  el.textContent = m.storage_full ? `storage full · ingest paused${free ? " · " + free : ""}` : `disk ${free}`;
  el.title = m.storage_full ? "the cloud answers uploads `busy: storage full`; the edges keep their chunks and retry"
                            : "free bytes on the cloud's logdir filesystem (cloud.min_free_bytes)";
  el.style.background = m.storage_full ? "#d62728" : "transparent";
  el.style.color = m.storage_full ? "#fff" : "inherit";
  el.style.fontWeight = m.storage_full ? "bold" : "normal";
}

function updateTable(state, colours) {
  const version = state.cloud.counters.policy_version;
  const rows = Object.entries(state.edges).map(([id, e]) => {
    const c = e.counters;
    const train = e.returns.filter(r => !r[3]);
    const last = train.length ? train[train.length - 1][1] : null;
    const rate = (e.series.steps_per_s || []).slice(-1)[0];
    const lag = version !== undefined && c.policy_version !== undefined ? version - c.policy_version : null;
    const cells = [c.mask_period !== undefined ? `P=${c.mask_period}` : "–",
                   num(c.env_steps !== undefined ? c.env_steps : c.steps), rate ? fmtNum(rate[1]) : "–", num(c.episodes), num(last),
                   num(c.policy_version), num(lag), num(c.outbox_depth),
                   c.raw_bytes !== undefined ? fmtBytes(c.raw_bytes) : "–",
                   c.wire_bytes !== undefined ? fmtBytes(c.wire_bytes) : "–",
                   c.wire_bytes ? fmtNum(c.raw_bytes / c.wire_bytes) + "×" : "–",
                   c.weights_bytes !== undefined ? fmtBytes(c.weights_bytes) : "–"];
    const dot = `<span class="dot ${e.alive ? "on" : "off"}" title="${e.alive ? "alive" : "gone"}"></span>`;
    return `<tr data-edge="${id}"><td><span class="swatch" style="background:${colours[id]}"></span>${id}</td>` +
           `<td>${dot}</td>` + cells.map(v => `<td>${v}</td>`).join("") + "</tr>";
  });
  document.querySelector("#edges tbody").innerHTML = rows.join("") ||
    `<tr><td colspan="14">no edge has reported yet</td></tr>`;
}

function render(state) {
  const {series, colours} = buildSeries(state);
  let xmin = Infinity;
  for (const [name, chart] of Object.entries(charts)) {
    chart.draw(series[name]);
    if (name !== "returns") for (const s of series[name]) if (s.points.length) xmin = Math.min(xmin, s.points[0][0]);
  }
  document.body.dataset.xmin = Number.isFinite(xmin) ? xmin.toFixed(0) : "";
  updateTiles(state);
  updateTable(state, colours);
  document.body.dataset.edges = String(Object.keys(state.edges).length);
  document.body.dataset.updates = String(Number(document.body.dataset.updates) + 1);
  const files = (state.sources || []).map(h => `${h.records} records of ${h.path} from ${fmtClock(h.first)}`);
  text("foot", `run ${state.run} · ${state.messages} messages · dashboard up ${fmtTime(state.now)} · ` +
               (files.length ? `history: ${files.join(", ")} · ` : "") +
               `updated ${new Date().toLocaleTimeString()} · drag to zoom, double-click to reset`);
}

let last = null;
async function poll() {
  try {
    const resp = await fetch("/api/state", {cache: "no-store"});
    last = await resp.json();
    render(last);
  } catch (err) {
    const conn = byId("conn");
    conn.textContent = "dashboard server unreachable";
    conn.className = "conn";
  }
  setTimeout(poll, POLL_MS);
}
window.addEventListener("resize", () => last && render(last));
poll();
