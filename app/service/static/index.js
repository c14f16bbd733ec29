// The index page of `bpda-slam serve` (docs/service.md): plain JavaScript over /api.
"use strict";

const RUN_POLL_MS = 1000;
const LOG_POLL_MS = 5000;
let lastRunStates = {};

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v);
  }
  for (const c of children) node.append(c instanceof Node ? c : String(c ?? ""));
  return node;
}

function describeError(detail) {
  if (Array.isArray(detail)) {
    return detail.map((d) => `${(d.loc || []).join(".")}: ${d.msg}`).join("; ");
  }
  return typeof detail === "string" ? detail : JSON.stringify(detail);
}

async function api(path, options = {}) {
  const res = await fetch(path, options);
  const text = await res.text();
  let body = null;
  try { body = text ? JSON.parse(text) : null; } catch { body = text; }
  if (!res.ok) {
    const detail = body && body.detail !== undefined ? describeError(body.detail) : text;
    throw new Error(`${res.status}: ${detail}`);
  }
  return body;
}

function fmt(v) {
  if (v === null || v === undefined) return "–";
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : v.toPrecision(4);
  return String(v);
}

function fmtSize(bytes) {
  if (bytes >= 1 << 20) return (bytes / (1 << 20)).toFixed(1) + " MiB";
  if (bytes >= 1 << 10) return (bytes / (1 << 10)).toFixed(1) + " KiB";
  return bytes + " B";
}

function metricCells(m) {
  m = m || {};
  return [
    el("td", { class: "num" }, fmt(m.ate_rmse)),
    el("td", { class: "num" }, fmt(m.landmark_f1)),
    el("td", { class: "num" }, fmt(m.association_accuracy)),
  ];
}

function setMessage(id, text, good) {
  const node = document.getElementById(id);
  node.textContent = text;
  node.className = "message " + (good ? "good" : "bad");
}

function showViewerLink(url) {
  const link = document.getElementById("viewer-link");
  link.href = url;
  link.hidden = false;
}

// Open a log in the viewer: the window is opened at once (inside the click, so that popup
// blockers allow it) and sent to the viewer once the server has switched it to this log.
async function openInViewer(name) {
  const win = window.open("", "bpda-viewer");
  if (win) win.document.body.textContent = `opening ${name} in the viewer…`;
  try {
    const status = await api(`/api/logs/${encodeURIComponent(name)}/open`, { method: "POST" });
    showViewerLink(status.url);
    setMessage("run-message", `viewer shows ${name}: ${status.url}`, true);
    if (win) win.location.href = status.url;
  } catch (err) {
    if (win) win.close();
    setMessage("run-message", `cannot open ${name}: ${err.message}`, false);
  }
}

// Two run logs of the same inputs side by side (docs/viewer.md "Two runs side by side"); the
// server refuses (409, with the reason) when their inputs differ.
async function openPair(event) {
  event.preventDefault();
  const a = document.getElementById("pair-a").value;
  const b = document.getElementById("pair-b").value;
  if (!a || !b) {
    setMessage("pair-message", "pick two run logs", false);
    return;
  }
  const win = window.open("", "bpda-viewer");
  if (win) win.document.body.textContent = `comparing ${a} and ${b} in the viewer…`;
  try {
    const status = await api("/api/viewer/pair", {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ a, b }),
    });
    showViewerLink(status.url);
    setMessage("pair-message", `viewer shows ${a} with ${b}: ${status.url}`, true);
    if (win) win.location.href = status.url;
  } catch (err) {
    if (win) win.close();
    setMessage("pair-message", `cannot compare ${a} and ${b}: ${err.message}`, false);
  }
}

function fillPairChoices(logs) {
  const names = logs.filter((l) => l.kind === "runlog" && l.frames).map((l) => l.name);
  ["pair-a", "pair-b"].forEach((id, k) => {
    const select = document.getElementById(id);
    const keep = select.value;
    select.replaceChildren(...names.map((n) => el("option", { value: n }, n)));
    if (names.includes(keep)) select.value = keep;
    else if (names.length > k) select.value = names[k];
  });
}

async function cancelRun(id) {
  try {
    await api(`/api/runs/${encodeURIComponent(id)}`, { method: "DELETE" });
  } catch (err) {
    setMessage("run-message", `cannot cancel ${id}: ${err.message}`, false);
  }
  refreshRuns();
}

function parseOverrides(text) {
  const out = {};
  for (const raw of text.split("\n")) {
    const line = raw.trim();
    if (!line) continue;
    const eq = line.indexOf("=");
    if (eq <= 0) throw new Error(`override ${JSON.stringify(line)}: expected key=value`);
    const key = line.slice(0, eq).trim();
    const value = line.slice(eq + 1).trim();
    try { out[key] = JSON.parse(value); } catch { out[key] = value; }
  }
  return out;
}

async function startRun(event) {
  event.preventDefault();
  let overrides;
  try {
    overrides = parseOverrides(document.getElementById("run-overrides").value);
  } catch (err) {
    setMessage("run-message", err.message, false);
    return;
  }
  const body = {
    dataset: document.getElementById("run-dataset").value.trim(),
    strategy: document.getElementById("run-strategy").value,
    overrides,
  };
  try {
    const run = await api("/api/runs", {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify(body),
    });
    setMessage("run-message", `started run ${run.id} (${run.state})`, true);
  } catch (err) {
    setMessage("run-message", err.message, false);
  }
  refreshRuns();
}

async function upload(event) {
  event.preventDefault();
  const file = document.getElementById("upload-file").files[0];
  if (!file) return;
  const form = new FormData();
  form.append("file", file);
  try {
    const info = await api("/api/logs", { method: "POST", body: form });
    setMessage("upload-message", `uploaded ${info.name} (${info.kind}, ${info.frames} frames)`, true);
    refreshLogs();
  } catch (err) {
    setMessage("upload-message", err.message, false);
  }
}

function runRow(r) {
  const p = r.progress;
  const bar = el("progress", { max: p.total || 1, value: p.done });
  const actions = el("td");
  if (r.state === "queued" || r.state === "running") {
    actions.append(el("button", { class: "cancel", onclick: () => cancelRun(r.id) }, "Cancel"));
  }
  if (r.state === "done") {
    actions.append(
      el("button", { class: "open", onclick: () => openInViewer(r.log) }, "Open in viewer"));
  }
  const state = el("td", { class: `state state-${r.state}` }, r.state);
  if (r.error) state.append(el("div", { class: "error" }, r.error));
  return el("tr", { id: `run-${r.id}`, "data-state": r.state, "data-log": r.log },
    el("td", {}, r.id), el("td", { class: "wrap" }, r.dataset), el("td", {}, r.strategy), state,
    el("td", { class: "progress" }, bar, ` ${p.done} / ${p.total ?? "?"}`),
    ...metricCells(r.metrics), actions);
}

async function refreshRuns() {
  let runs;
  try { runs = await api("/api/runs"); } catch { return; }
  const body = document.querySelector("#runs tbody");
  body.replaceChildren(...(runs.length ? runs.map(runRow)
    : [el("tr", { class: "empty" }, el("td", { colspan: 9 }, "no runs yet"))]));
  let finishedNow = false;
  for (const r of runs) {
    if (lastRunStates[r.id] && lastRunStates[r.id] !== r.state && r.state === "done") {
      finishedNow = true;
    }
    lastRunStates[r.id] = r.state;
  }
  if (finishedNow) {
    refreshLogs();
    refreshHealth();
  }
}

function logRow(l) {
  const actions = el("td");
  if (l.kind === "runlog" && l.frames) {
    actions.append(el("button", { class: "open", onclick: () => openInViewer(l.name) },
      "Open in viewer"), " ");
  }
  actions.append(el("a", { href: `/api/logs/${encodeURIComponent(l.name)}/download` },
    "download"));
  const kind = el("td", {}, l.kind);
  if (l.error) kind.append(el("div", { class: "error" }, l.error));
  return el("tr", { id: `log-${l.name}`, "data-kind": l.kind },
    el("td", { class: "wrap" }, l.name), kind, el("td", {}, l.strategy ?? "–"),
    el("td", { class: "wrap" }, l.dataset ?? "–"),
    el("td", { class: "num" }, fmt(l.frames)), ...metricCells(l.metrics),
    el("td", { class: "num" }, fmtSize(l.size)), el("td", {}, l.created), actions);
}

async function refreshLogs() {
  let logs;
  try { logs = await api("/api/logs"); } catch { return; }
  const body = document.querySelector("#logs tbody");
  body.replaceChildren(...(logs.length ? logs.map(logRow)
    : [el("tr", { class: "empty" }, el("td", { colspan: 11 }, "no logs yet"))]));
  fillPairChoices(logs);
  const options = document.getElementById("dataset-options");
  for (const opt of options.querySelectorAll("option.log")) opt.remove();
  for (const l of logs) {
    if (l.kind !== "invalid") options.append(el("option", { class: "log", value: l.name }));
  }
}

async function refreshHealth() {
  const node = document.getElementById("health");
  try {
    const h = await api("/api/health");
    const running = h.runs.running || 0;
    const queued = h.runs.queued || 0;
    node.textContent = `v${h.version} · logs: ${h.logs} · runs: ${running} running, ${queued} queued`
      + ` (at most ${h.max_runs} at once)`;
    if (h.viewer.url) showViewerLink(h.viewer.url);
  } catch (err) {
    node.textContent = `server unreachable (${err.message})`;
  }
}

async function loadChoices() {
  try {
    const [datasets, strategies] = await Promise.all([api("/api/datasets"), api("/api/strategies")]);
    const options = document.getElementById("dataset-options");
    for (const d of datasets) options.append(el("option", { value: d.name }, d.description));
    const select = document.getElementById("run-strategy");
    for (const s of strategies) select.append(el("option", { value: s }, s));
  } catch (err) {
    setMessage("run-message", `cannot load the data sets: ${err.message}`, false);
  }
}

document.getElementById("run-form").addEventListener("submit", startRun);
document.getElementById("upload-form").addEventListener("submit", upload);
document.getElementById("pair-form").addEventListener("submit", openPair);
loadChoices().then(refreshLogs);
refreshRuns();
refreshHealth();
setInterval(refreshRuns, RUN_POLL_MS);
setInterval(refreshLogs, LOG_POLL_MS);
setInterval(refreshHealth, LOG_POLL_MS);
