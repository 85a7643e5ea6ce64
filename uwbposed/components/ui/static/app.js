// uwbposed live view. Plain JavaScript, no build step, no network beyond the daemon itself.
// Data comes as Server-Sent Events: `hello` (layout and the last 30 s), `frame` (one per frame),
// `status` (robots and counters, ~2 Hz).
"use strict";

const PAIR_COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
                     "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];
const POSTURE_COLORS = {
  standby: "#8a94a3", up: "#2f6fd6", down: "#1b3f86", takeoff: "#1f9d55", land: "#d64545",
  left: "#e07b00", right: "#8e44ad", forward: "#138a8a", backward: "#8c564b",
};
// Where the TIERS nodes are worn: 2,3 wrists; 4,5 ankles; 6 belly.
const NODE_PLACES = {
  2: {x: 62, y: 150, where: "wrist"}, 3: {x: 338, y: 150, where: "wrist"},
  6: {x: 200, y: 215, where: "belly"},
  4: {x: 142, y: 400, where: "ankle"}, 5: {x: 258, y: 400, where: "ankle"},
};
// Where along a pair's line its distance tag sits (the two diagonals cross at the belly).
const TAG_AT = {"2-5": 0.33, "3-4": 0.33, "2-6": 0.45, "3-6": 0.45};

const token = new URLSearchParams(location.search).get("token");
const withToken = (path) => token ? `${path}${path.includes("?") ? "&" : "?"}token=${encodeURIComponent(token)}` : path;
const $ = (id) => document.getElementById(id);

// Exposed for whoever wants to look inside (and the browser test).
const ui = window.uwbposedUi = {
  hello: null, status: null, frame: null, frames: 0,
  history: [],          // [t, distances, posture] over the last history_s
  postureChanges: [],   // [t, posture] each time the debounced posture changed
};

function text(el, value) {
  const s = String(value);
  if (el.textContent !== s) el.textContent = s;
}

function fmtAge(age) {
  if (age === null || age === undefined) return "—";
  return age < 10 ? `${age.toFixed(2)} s` : `${age.toFixed(0)} s`;
}

// Log time (unix s) as the time of day it was recorded, to the tenth.
function fmtClock(t) {
  const d = new Date(t * 1000);
  const pad = (n) => String(n).padStart(2, "0");
  return `${pad(d.getHours())}:${pad(d.getMinutes())}:${pad(d.getSeconds())}.${Math.floor((t % 1) * 10)}`;
}

function fmtM(d) { return d === null || d === undefined ? "—" : `${d.toFixed(2)} m`; }

function svg(tag, attrs, parent) {
  const el = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, v);
  if (parent) parent.appendChild(el);
  return el;
}

// ---- body diagram and pair table --------------------------------------------------------------
let pairEls = [];
let nodeEls = {};

function nodePlaces(nodes) {
  const known = nodes.every((n) => NODE_PLACES[n]);
  if (known) return NODE_PLACES;
  const out = {};  // an unknown layout: put the nodes on a circle
  nodes.forEach((n, i) => {
    const a = -Math.PI / 2 + (2 * Math.PI * i) / nodes.length;
    out[n] = {x: 200 + 150 * Math.cos(a), y: 225 + 170 * Math.sin(a), where: ""};
  });
  return out;
}

function buildBody(hello) {
  const root = $("body");
  root.innerHTML = "";
  const places = nodePlaces(hello.nodes);
  if (places === NODE_PLACES) {
    // A plain silhouette, arms out, so the nodes are where they are worn.
    svg("circle", {cx: 200, cy: 52, r: 30, class: "head"}, root);
    svg("path", {class: "silhouette",
      d: "M200 90 L200 260 M200 112 L130 130 L62 150 M200 112 L270 130 L338 150 M200 260 L170 330 L142 400 M200 260 L230 330 L258 400"},
      root);
  }
  pairEls = hello.pairs.map(([a, b], i) => {
    const pa = places[a], pb = places[b];
    const color = PAIR_COLORS[i % PAIR_COLORS.length];
    const line = svg("line", {x1: pa.x, y1: pa.y, x2: pb.x, y2: pb.y, class: "pair", stroke: color}, root);
    return {line, color, a, b, at: TAG_AT[`${a}-${b}`] ?? 0.5, pa, pb};
  });
  // Tags after the lines, so they sit on top.
  for (const p of pairEls) {
    const x = p.pa.x + (p.pb.x - p.pa.x) * p.at, y = p.pa.y + (p.pb.y - p.pa.y) * p.at;
    const g = svg("g", {class: "tag", transform: `translate(${x.toFixed(1)},${y.toFixed(1)})`}, root);
    svg("rect", {x: -27, y: -11, width: 54, height: 22, rx: 6}, g);
    p.tagText = svg("text", {"text-anchor": "middle", "dominant-baseline": "central", y: 1}, g);
    p.tagText.textContent = "—";
    p.tag = g;
  }
  nodeEls = {};
  for (const n of hello.nodes) {
    const pl = places[n];
    const g = svg("g", {class: "node", transform: `translate(${pl.x},${pl.y})`}, root);
    svg("circle", {r: 16}, g);
    const t = svg("text", {"text-anchor": "middle", "dominant-baseline": "central", y: 1}, g);
    t.textContent = String(n);
    if (pl.where) {
      const w = svg("text", {class: "where", "text-anchor": "middle", y: pl.y > 300 ? 32 : -24}, g);
      w.textContent = pl.where;
    }
    nodeEls[n] = g;
  }
  const tbody = $("pairs").querySelector("tbody");
  tbody.innerHTML = "";
  for (const p of pairEls) {
    const tr = document.createElement("tr");
    tr.innerHTML = `<td><span class="swatch" style="background:${p.color}"></span>${p.a}–${p.b}</td><td>—</td><td>—</td>`;
    tbody.appendChild(tr);
    p.row = tr;
  }
  $("legend").innerHTML = pairEls.map((p) =>
    `<span><span class="swatch" style="background:${p.color}"></span>${p.a}–${p.b}</span>`).join("");
}

function showRanges(d, age) {
  const staleS = ui.hello ? ui.hello.stale_s : 0.3;
  const staleNodes = new Set();
  pairEls.forEach((p, i) => {
    const stale = age[i] === null || age[i] > staleS;
    p.line.classList.toggle("stale", stale);
    p.tag.classList.toggle("stale", stale);
    p.row.classList.toggle("stale", stale);
    text(p.tagText, d[i] === null ? "—" : d[i].toFixed(2));
    text(p.row.children[1], fmtM(d[i]));
    text(p.row.children[2], stale ? `${fmtAge(age[i])} stale` : fmtAge(age[i]));
    if (stale) { staleNodes.add(p.a); staleNodes.add(p.b); }
  });
  // A node is marked when every pair it is in is stale (it is off, or out of range).
  for (const [n, g] of Object.entries(nodeEls)) {
    const mine = pairEls.filter((p) => p.a === Number(n) || p.b === Number(n));
    g.classList.toggle("stale", mine.length > 0 && mine.every((p) => p.line.classList.contains("stale")));
  }
}

// ---- posture ---------------------------------------------------------------------------------
function showPosture(f) {
  const el = $("posture");
  const p = f.posture;
  if (el.dataset.posture !== (p ?? "")) {
    el.dataset.posture = p ?? "";
    el.textContent = p ?? (ui.hello && !ui.hello.model ? "no model" : "unsure");
    el.classList.toggle("unsure", !p);
    el.style.setProperty("--posture-color", POSTURE_COLORS[p] ?? "");
  }
  text($("label"), f.label ?? "—");
  text($("confidence"), f.confidence === null ? "—" : `${(f.confidence * 100).toFixed(0)} %`);
  $("confidence-bar").style.width = `${((f.confidence ?? 0) * 100).toFixed(1)}%`;
  text($("frame-t"), fmtClock(f.t));
  const since = ui.postureChanges.length ? ui.postureChanges[ui.postureChanges.length - 1][0] : f.t;
  text($("posture-since"), `for ${(f.t - since).toFixed(1)} s`);
}

// ---- status: robots, counters, override -------------------------------------------------------
function showStatus(s) {
  const src = s.source || {};
  let where = src.replay ? `replay ${src.replay}${src.speed ? ` ×${src.speed}` : " (flat out)"}` : "live";
  if (src.finished) where += " — finished";
  if (s.remote) where = `following ${s.remote.wearer}'s ${s.remote.take}${s.remote.alive ? "" : " — not there"}`;
  // A live source that delivers no lines (the listener's port or node 1's gate lost): the robots
  // are held safe by their fail-safe meanwhile.
  if (src.fault) where += ` — source down: ${src.fault}`;
  text($("source"), where);
  $("source").classList.toggle("fault", Boolean(src.fault));
  // Which model is running, and which uwbposed: the file's name and the start of its sha256 (all in the tooltip).
  const m = s.model;
  text($("model"), `${m ? `model ${m.path.split("/").pop()} ${(m.sha256 || "").slice(0, 12)}` : "no model"} · uwbposed ${s.version}`);
  const tip = m ? `${m.path}\nsha256 ${m.sha256}\nclasses ${m.classes.join(", ")}` : "";
  if ($("model").title !== tip) $("model").title = tip;

  const ov = $("override");
  ov.hidden = !s.override;
  if (s.override) text(ov, `Override: ${s.override.toUpperCase()} — robots held until resume`);
  for (const c of ["hover", "land"]) $(`btn-${c}`).classList.toggle("active", s.override === c);
  // Arming: the robots' gate. Disarmed, every robot holds its safe state and the card says what works.
  const arm = s.arming;
  $("arming").hidden = !arm;
  $("btn-arm").hidden = !arm;
  $("btn-disarm").hidden = !arm || !arm.armed;
  if (arm) {
    $("arming").classList.toggle("armed", arm.armed);
    const cal = arm.calibration ? ` · calibration standby ${fmtSigned(arm.calibration.standby)}` : "";
    text($("arming"), arm.armed
      ? `Armed (${arm.how === "operator" ? "by the operator" : "on the wearer's standby"})${cal}`
      : `Not armed — ${s.waiting || "robots hold their safe state"}`);
  }
  // The model's stance baseline (its ankle range in standby), if it has one.
  const st = s.stance;
  const off = s.body && !s.body.on_body;  // ranges shorter than any body gives
  const down = Boolean(src.fault);
  $("stance").hidden = (!st && !off) || down;
  if (off) {
    text($("stance"), "Nodes: not on a body (ranges too short) — robots wait until they are worn");
  } else if (st) {
    const ankles = `ankles ${st.anchor_m === null ? "—" : st.anchor_m.toFixed(2)} m apart in standby`;
    text($("stance"), st.taking ? `Stance: being taken (${st.anchor_s} s)` : `Stance: ${ankles}`);
  }

  const counters = [
    ["lines", s.lines], ["samples", s.samples], ["frames", s.frames],
    ["incomplete frames", s.incomplete_frames],
    ["garbage lines", Object.values(s.skipped || {}).reduce((a, b) => a + b, 0)],
  ];
  if (src.gate) counters.push(["gate: cycles released", src.gate.releases], ["gate: waits for 's'", src.gate.waits]);
  if (s.ui && s.ui.dropped) counters.push(["events dropped (slow viewer)", s.ui.dropped]);
  if (s.remote) counters.unshift(["remote messages taken", s.remote.received]);
  $("counters").innerHTML = counters.map(([k, v]) => `<tr><td>${k}</td><td>${v ?? "—"}</td></tr>`).join("");
  const garbage = Object.entries({...(s.skipped || {}), ...(s.remote ? s.remote.refused : {})}).sort((a, b) => b[1] - a[1]);
  $("garbage").innerHTML = garbage.length
    ? garbage.map(([k, v]) => `<tr><td>${escapeHtml(k)}</td><td>${v}</td></tr>`).join("")
    : `<tr><td class="muted">none</td></tr>`;

  // Between frames (or when they stop) the pair ages still move: show them from here.
  if (s.ranges && (!ui.frame || s.t > ui.frame.t)) showRanges(s.ranges.d, s.ranges.age);
  showRobots(s);
  showWearers(s);
}

// Every wearer whose liveliness token this daemon's Zenoh sessions see.
function showWearers(s) {
  const seen = s.wearers_seen || [];
  const mine = s.remote ? "followed" : "here";
  $("wearers").innerHTML = seen.length
    ? seen.map((w) => `<li>${escapeHtml(w)}${w === s.wearer ? ` <span class="muted">(${mine})</span>` : ""}</li>`).join("")
    : `<li class="muted">none seen</li>`;
}

function escapeHtml(v) {
  return String(v).replace(/[&<>"']/g, (c) => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c]));
}

// Robot status keys shown with their own words and units; other simple values are listed as they come.
const ROBOT_FACTS = [
  ["flight", "flight", ""], ["battery", "battery", " %"], ["height_cm", "height", " cm"], ["height", "height", " cm"],
  ["tof_cm", "ToF", " cm"], ["state_age_s", "state age", " s"],
];
const ROBOT_HIDDEN = new Set(["connected", "action", "errors", "fail_safe", "last_error", "waiting", "state_packets", "motor_time_s",
                              ...ROBOT_FACTS.map(([k]) => k)]);

function fmtSigned(x) {
  return `${x >= 0 ? "+" : ""}${Number(x).toFixed(2)}`;
}

function fact(label, value) {
  return `<span>${escapeHtml(label)} <b>${escapeHtml(value)}</b></span>`;
}

function showRobots(s) {
  const robots = Object.entries(s.robots || {});
  const failed = Object.entries(s.failed_robots || {});
  if (!robots.length && !failed.length) {
    $("robots").innerHTML = `<div class="muted">no robot configured</div>`;
    return;
  }
  const now = s.t;
  const html = robots.map(([name, r]) => {
    const link = r.connected ? `<span class="pill pill-ok">link up</span>` : `<span class="pill pill-down">link down</span>`;
    const safe = r.waiting ? `<span class="pill pill-warn" title="${escapeHtml(r.waiting)}">waiting</span>` : "";
    const facts = [fact("commands", (s.commands || {})[name] ?? 0), fact("errors", r.errors)];
    for (const [key, label, unit] of ROBOT_FACTS) {
      if (r[key] !== undefined && r[key] !== null) facts.push(fact(label, `${r[key]}${unit}`));
    }
    for (const [k, v] of Object.entries(r)) {
      if (!ROBOT_HIDDEN.has(k) && v !== null && typeof v !== "object") facts.push(fact(k.replaceAll("_", " "), v));
    }
    const recent = ((s.recent_commands || {})[name] || []).slice().reverse().map(([t, cmd, n]) =>
      `<li><span class="when">${fmtAgo(now - t)}</span><span>${escapeHtml(cmd)}</span>` +
      `${n > 1 ? `<span class="times">×${n}</span>` : ""}</li>`).join("");
    return `<div class="robot" data-robot="${escapeHtml(name)}">
      <div class="robot-head"><span class="robot-name">${escapeHtml(name)}</span>${safe}${link}</div>
      <div class="robot-action">${escapeHtml(r.action ?? "—")}</div>
      ${r.waiting ? `<div class="robot-waiting">holds its safe state: ${escapeHtml(r.waiting)}</div>` : ""}
      <div class="facts">${facts.join("")}</div>
      ${r.last_error ? `<div class="error">${escapeHtml(r.last_error)}</div>` : ""}
      <ol>${recent}</ol></div>`;
  }).concat(failed.map(([name, err]) => `<div class="robot"><div class="robot-head">
      <span class="robot-name">${escapeHtml(name)}</span><span class="pill pill-down">failed to start</span></div>
      <div class="error">${escapeHtml(err)}</div></div>`)).join("");
  $("robots").innerHTML = html;
}

function fmtAgo(dt) {
  if (!(dt >= 0)) return "";
  if (dt < 0.05) return "now";
  return dt < 60 ? `−${dt.toFixed(1)} s` : `−${(dt / 60).toFixed(0)} min`;
}

// ---- the 30 s plot ----------------------------------------------------------------------------
let plotDirty = false;

function pushHistory(t, d, posture) {
  ui.history.push([t, d, posture]);
  const horizon = t - (ui.hello ? ui.hello.history_s : 30);
  let drop = 0;
  while (drop < ui.history.length && ui.history[drop][0] < horizon) drop++;
  if (drop) ui.history.splice(0, drop);
  if (!plotDirty) { plotDirty = true; requestAnimationFrame(drawPlot); }
}

function drawPlot() {
  plotDirty = false;
  const canvas = $("plot");
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr);
  }
  const g = canvas.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, w, h);
  const span = ui.hello ? ui.hello.history_s : 30;
  const hist = ui.history;
  const left = 44, right = 12, top = 8, strip = 30, bottom = 22;
  const plotH = h - top - strip - bottom - 8;
  const tEnd = hist.length ? hist[hist.length - 1][0] : 0, tStart = tEnd - span;
  let maxD = 2;
  for (const [, d] of hist) for (const v of d) if (v !== null && v > maxD) maxD = v;
  maxD = Math.ceil(maxD * 2) / 2;
  const X = (t) => left + ((t - tStart) / span) * (w - left - right);
  const Y = (v) => top + plotH - (v / maxD) * plotH;

  g.font = "12px system-ui, sans-serif";
  g.strokeStyle = "#e6e9ef"; g.fillStyle = "#6b7482"; g.lineWidth = 1;
  const step = maxD > 6 ? 2 : maxD > 3 ? 1 : 0.5;
  g.textAlign = "right"; g.textBaseline = "middle";
  for (let v = 0; v <= maxD + 1e-9; v += step) {
    g.beginPath(); g.moveTo(left, Y(v)); g.lineTo(w - right, Y(v)); g.stroke();
    g.fillText(`${v} m`, left - 6, Y(v));
  }
  g.textAlign = "center"; g.textBaseline = "top";
  for (let s = 0; s <= span; s += 5) {
    const x = X(tEnd - s);
    g.beginPath(); g.moveTo(x, top); g.lineTo(x, top + plotH); g.stroke();
    g.fillText(s === 0 ? "now" : `−${s} s`, x, top + plotH + strip + 12);
  }
  if (!hist.length) return;

  g.lineWidth = 1.6;
  pairEls.forEach((p, i) => {
    g.strokeStyle = p.color;
    g.beginPath();
    let pen = false, lastT = -Infinity;
    for (const [t, d] of hist) {
      const v = d[i];
      // A gap of missing frames is left open rather than bridged by a straight line.
      if (v === null || t - lastT > 0.5) pen = false;
      if (v !== null) { if (pen) g.lineTo(X(t), Y(v)); else g.moveTo(X(t), Y(v)); pen = true; }
      lastT = t;
    }
    g.stroke();
  });

  // The debounced posture as a band of colour under the ranges.
  const y0 = top + plotH + 6;
  g.textAlign = "center"; g.textBaseline = "middle"; g.font = "600 12px system-ui, sans-serif";
  let i = 0;
  while (i < hist.length) {
    const p = hist[i][2];
    let j = i;
    while (j + 1 < hist.length && hist[j + 1][2] === p && hist[j + 1][0] - hist[j][0] < 0.5) j++;
    const x1 = X(hist[i][0]), x2 = Math.max(X(hist[j][0]) + 2, x1 + 2);
    g.fillStyle = p ? POSTURE_COLORS[p] ?? "#999" : "#e3e6eb";
    g.fillRect(x1, y0, x2 - x1, strip - 8);
    const label = p ?? "unsure";
    if (x2 - x1 > g.measureText(label).width + 8) {
      g.fillStyle = p ? "#fff" : "#6b7482";
      g.fillText(label, (x1 + x2) / 2, y0 + (strip - 8) / 2);
    }
    i = j + 1;
  }
}

window.addEventListener("resize", () => requestAnimationFrame(drawPlot));

// ---- the event stream ---------------------------------------------------------------------------
function setLink(ok, label) {
  const el = $("link");
  el.className = `pill ${ok ? "pill-ok" : "pill-down"}`;
  text(el, label);
}

function connect() {
  const es = new EventSource(withToken("api/events"));
  es.onopen = () => setLink(true, "connected");
  es.onerror = () => {
    setLink(false, "disconnected — retrying");
    // A refusal (503: the server is at its connection limit) closes the stream for good: retry.
    if (es.readyState === EventSource.CLOSED) setTimeout(connect, 5000);
  };
  es.addEventListener("hello", (e) => {
    const hello = JSON.parse(e.data);
    ui.hello = hello;
    buildBody(hello);
    ui.history = hello.history.map(([t, d, , , p]) => [t, d, p]);
    // Opened late (or after a replay's end): show where things stand from the history.
    ui.postureChanges = [];
    hello.history.forEach(([t, , , , p], i) => {
      if (i === 0 || p !== hello.history[i - 1][4]) ui.postureChanges.push([t, p]);
    });
    const last = hello.history[hello.history.length - 1];
    if (last) {
      ui.frame = {t: last[0], d: last[1], label: last[2], confidence: last[3], posture: last[4]};
      showPosture(ui.frame);
    }
    if (ui.history.length) pushHistory(...ui.history.pop());
    else requestAnimationFrame(drawPlot);
  });
  es.addEventListener("frame", (e) => {
    const f = JSON.parse(e.data);
    const last = ui.frame;
    ui.frame = f;
    ui.frames += 1;
    if (!last || last.posture !== f.posture) ui.postureChanges.push([f.t, f.posture]);
    showPosture(f);
    showRanges(f.d, f.age);
    pushHistory(f.t, f.d, f.posture);
  });
  es.addEventListener("status", (e) => {
    const s = JSON.parse(e.data);
    ui.status = s;
    showStatus(s);
  });
}

// ---- override buttons ---------------------------------------------------------------------------
for (const btn of document.querySelectorAll("button[data-command]")) {
  btn.addEventListener("click", async () => {
    const cmd = btn.dataset.command;
    const out = $("override-result");
    try {
      const r = await fetch(`api/override/${cmd}`, {
        method: "POST", headers: token ? {Authorization: `Bearer ${token}`} : {},
      });
      // 401: the page was opened without the token (open the URL `uwbposed ctl ui-url` prints).
      if (!r.ok) throw new Error(await r.text());
      text(out, cmd === "resume" ? "Resumed: postures drive the robots again." : `Sent ${cmd}: robots held until resume.`);
    } catch (err) {
      text(out, `Failed: ${err.message}`);
    }
  });
}

for (const cmd of ["arm", "disarm"]) {
  $(`btn-${cmd}`).addEventListener("click", async () => {
    const out = $("override-result");
    if (cmd === "arm") text(out, "Arming: the wearer stands still in standby for 3 s…");
    try {
      const r = await fetch(`api/${cmd}`, {method: "POST", headers: token ? {Authorization: `Bearer ${token}`} : {}});
      const body = await r.text();
      let reply;
      try { reply = JSON.parse(body); } catch { throw new Error(body); }
      if (!reply.ok) throw new Error(reply.error);
      text(out, cmd === "arm"
        ? `Armed: the robots follow the wearer (calibration standby ${fmtSigned(reply.calibration.standby)}).`
        : "Disarmed: the robots hold their safe state until the wearer is armed again.");
    } catch (err) {
      text(out, `Failed: ${err.message}`);
    }
  });
}

connect();
