"use strict";
// A lap's page: scrub the frames (both eyes), the steering plot (recorded; on a simulated lap the noise-free
// expert's too; with checkpoints the MCN's
// pick, the hierarchy's and every servant's steering, the frames where the MCN is wrong shaded), the
// zone ribbon (drag a boundary, split, set a range's zone, exclude ranges), play at recorded speed,
// save the zone spec.
const NAME = decodeURIComponent(location.pathname.split("/").pop());
const API = "/api/laps/" + encodeURIComponent(NAME);
let lap = null, overlay = null, runs = [], exclude = [], exStart = null, cur = 0, playing = false;
let colors = {}, names = {};
const $ = id => document.getElementById(id);

function message(text, ok) { const m = $("message"); m.textContent = text || ""; m.classList.toggle("ok", !!ok); }

function frameUrl(i, eye) { return API + "/frame/" + i + "?eye=" + eye; }

function showFrame(i) {
  cur = Math.max(0, Math.min(lap.frames - 1, i | 0));
  $("scrub").value = cur;
  $("frame-label").textContent = "frame " + cur + " / " + (lap.frames - 1) + "   t = " +
    (lap.timestamp[cur] - lap.timestamp[0]).toFixed(2) + " s";
  for (const eye of ["left", "right"]) {
    const img = $(eye);
    img.dataset.want = cur;
    img.src = frameUrl(cur, eye);
  }
  const z = zoneAt(cur);
  let now = "recorded steering " + lap.steering[cur].toFixed(1) + "   zone " + z + " " + (names[z] || "");
  if (lap.expert_steering && lap.expert_steering[cur] != null) now += "   expert " + lap.expert_steering[cur].toFixed(1);
  if (overlay) {
    const t = overlay.task_id[cur];
    now += "   MCN: " + t + " " + (names[t] || "") + (overlay.wrong.includes(cur) ? " (wrong)" : "") +
      "   hierarchy " + overlay.steering[cur].toFixed(1) +
      "   p = [" + overlay.probs[cur].map(p => p.toFixed(2)).join(", ") + "]";
  }
  $("now").textContent = now;
  drawPlot();
  drawCursor();
}

for (const eye of ["left", "right"]) {
  $(eye).addEventListener("load", e => { e.target.dataset.shown = e.target.dataset.want; });
}

function zoneAt(i) {
  for (const r of exclude) if (i >= r.start && i < r.end) return -1;
  for (const r of runs) if (i >= r.start && i < r.end) return r.zone;
  return -1;
}

// --- the steering plot ---------------------------------------------------------------------------------
function drawPlot() {
  const c = $("plot"), g = c.getContext("2d"), W = c.width, H = c.height, n = lap.frames;
  g.clearRect(0, 0, W, H);
  const x = i => (i + 0.5) / n * W, y = v => H / 2 - v / 100 * (H / 2 - 6);
  if (overlay) {
    g.fillStyle = "rgba(220, 0, 0, 0.18)";
    for (const i of overlay.wrong) g.fillRect(i / n * W, 0, Math.max(1, W / n), H);
  }
  g.strokeStyle = "#bbb"; g.beginPath(); g.moveTo(0, H / 2); g.lineTo(W, H / 2); g.stroke();
  const line = (vals, color, width) => {
    g.strokeStyle = color; g.lineWidth = width; g.beginPath();
    let on = false;  // a null (not known) breaks the line
    vals.forEach((v, i) => {
      if (v == null) { on = false; return; }
      if (on) g.lineTo(x(i), y(v)); else g.moveTo(x(i), y(v));
      on = true;
    });
    g.stroke(); g.lineWidth = 1;
  };
  if (overlay) {
    for (const [tid, vals] of Object.entries(overlay.servants)) line(vals, colors[tid] + "99", 1);
    line(overlay.steering, "#0050ff", 2);
  }
  line(lap.steering, "#000", 2);
  if (lap.expert_steering) line(lap.expert_steering, "#00a050", 1);
  g.strokeStyle = "#d00"; g.beginPath(); g.moveTo(x(cur), 0); g.lineTo(x(cur), H); g.stroke();
}

function legend() {
  const items = [["recorded steering", "#000"]];
  if (lap.expert_steering) items.push(["noise-free expert (simulator)", "#00a050"]);
  if (overlay) {
    items.push(["hierarchy (MCN + SRNs)", "#0050ff"]);
    for (const t of lap.tasks) items.push([t.name + " servant", t.color]);
    items.push(["MCN wrong (" + overlay.wrong.length + " frames, accuracy " +
      (overlay.accuracy == null ? "-" : (100 * overlay.accuracy).toFixed(1) + "%") + ")", "rgba(220,0,0,0.35)"]);
  }
  $("legend").replaceChildren(...items.map(([t, c]) => el("span", {}, el("i", {style: "background:" + c}), t)));
}

// --- the zone ribbon -----------------------------------------------------------------------------------
function pct(i) { return (100 * i / lap.frames) + "%"; }

function drawRibbon() {
  const rb = $("ribbon");
  const kids = [];
  runs.forEach(r => kids.push(el("div", {class: "run", title: "zone " + r.zone + " " + (names[r.zone] || "") + " [" + r.start + ", " + r.end + ")",
    "data-zone": r.zone, style: "left:" + pct(r.start) + ";width:" + pct(r.end - r.start) + ";background:" + (colors[r.zone] || "#777")})));
  exclude.forEach(r => kids.push(el("div", {class: "excl", style: "left:" + pct(r.start) + ";width:" + pct(r.end - r.start)})));
  runs.slice(1).forEach((r, k) => {
    const h = el("div", {class: "handle", "data-boundary": k + 1, "data-frame": r.start, title: "drag: boundary at frame " + r.start,
      style: "left:" + pct(r.start)});
    h.addEventListener("pointerdown", ev => startDrag(ev, k + 1));
    kids.push(h);
  });
  kids.push(el("div", {class: "cursor", style: "left:" + pct(cur + 0.5)}));
  rb.replaceChildren(...kids);
  $("excludes").textContent = exclude.length ? "excluded: " + exclude.map(r => "[" + r.start + ", " + r.end + ")").join(" ") +
    " (saved as zone -1: hmt edit ... allow_unlabelled=true keeps them out of training)" : "";
}

function drawCursor() {
  const c = document.querySelector("#ribbon .cursor");
  if (c) c.style.left = pct(cur + 0.5);
}

function frameAt(clientX) {
  const r = $("ribbon").getBoundingClientRect();
  return Math.round((clientX - r.left) / r.width * lap.frames);
}

function startDrag(ev, k) {
  ev.preventDefault(); ev.stopPropagation();
  const move = e => {
    const lo = runs[k - 1].start + 1, hi = runs[k].end - 1;
    const f = Math.max(lo, Math.min(hi, frameAt(e.clientX)));
    runs[k - 1].end = runs[k].start = f;
    drawRibbon();
    $("status").textContent = "boundary at frame " + f + " (not saved)";
  };
  const up = () => { document.removeEventListener("pointermove", move); document.removeEventListener("pointerup", up); merge(); drawRibbon(); };
  document.addEventListener("pointermove", move);
  document.addEventListener("pointerup", up);
}

function merge() {  // neighbouring ranges of one zone become one range
  const out = [];
  for (const r of runs) {
    if (out.length && out[out.length - 1].zone === r.zone) out[out.length - 1].end = r.end; else out.push({...r});
  }
  runs = out;
}

function bindControls() {
  $("scrub").addEventListener("input", e => showFrame(+e.target.value));
  $("ribbon").addEventListener("pointerdown", e => { if (!e.target.classList.contains("handle")) showFrame(Math.min(lap.frames - 1, frameAt(e.clientX))); });
  $("split").addEventListener("click", () => {
    const k = runs.findIndex(r => cur > r.start && cur < r.end);
    if (k < 0) { $("status").textContent = "a boundary is already at frame " + cur; return; }
    const r = runs[k];
    runs.splice(k, 1, {start: r.start, end: cur, zone: r.zone}, {start: cur, end: r.end, zone: r.zone});
    drawRibbon();
  });
  $("set-zone").addEventListener("click", () => {
    const r = runs.find(r => cur >= r.start && cur < r.end);
    if (r) { r.zone = +$("zone-select").value; merge(); drawRibbon(); showFrame(cur); }
  });
  $("ex-start").addEventListener("click", () => { exStart = cur; $("status").textContent = "exclude from frame " + cur + " ..."; });
  $("ex-end").addEventListener("click", () => {
    if (exStart == null) { $("status").textContent = "press 'exclude from here' first"; return; }
    const a = Math.min(exStart, cur), b = Math.max(exStart, cur) + 1;
    exclude.push({start: a, end: b}); exStart = null; drawRibbon(); showFrame(cur);
  });
  $("undo-ex").addEventListener("click", () => { exclude = []; drawRibbon(); });
  $("save").addEventListener("click", save);
  $("play").addEventListener("click", () => (playing ? stop() : play()));
  document.addEventListener("keydown", e => {
    if (e.target.tagName === "INPUT" || e.target.tagName === "SELECT") return;
    if (e.key === "ArrowRight") showFrame(cur + 1);
    if (e.key === "ArrowLeft") showFrame(cur - 1);
    if (e.key === " ") { e.preventDefault(); playing ? stop() : play(); }
  });
}

async function save() {
  $("status").textContent = "saving ...";
  try {
    const r = await getJSON(API + "/zones", {method: "POST", headers: {"Content-Type": "application/json"},
      body: JSON.stringify({runs, exclude})});
    $("status").textContent = "saved " + r.saved + " (" + r.ranges.length + " ranges" +
      (r.excluded_frames ? ", " + r.excluded_frames + " frames excluded" : "") + "); hmt edit ... zone_spec=" + r.saved + " uses it";
    $("status").dataset.saved = "1";
    message("", true);
  } catch (e) {
    $("status").textContent = "not saved";
    message(e.message);
  }
}

// --- play at recorded speed ------------------------------------------------------------------------------
function play() {
  playing = true; $("play").textContent = "pause";
  if (cur >= lap.frames - 1) showFrame(0);
  const t0 = performance.now() / 1000, base = lap.timestamp[cur];
  const tick = () => {
    if (!playing) return;
    const target = base + performance.now() / 1000 - t0;
    let i = cur;
    while (i + 1 < lap.frames && lap.timestamp[i + 1] <= target) i++;
    if (i !== cur && $("left").complete) showFrame(i);
    if (i >= lap.frames - 1) { stop(); return; }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
}
function stop() { playing = false; $("play").textContent = "play"; }

async function load() {
  try {
    lap = await getJSON(API);
  } catch (e) { message(e.message); document.body.dataset.loaded = "1"; return; }
  for (const t of lap.tasks) { colors[t.id] = t.color; names[t.id] = t.name; }
  $("title").textContent = lap.name;
  $("info").textContent = lap.direction + "   " + lap.frames + " frames   " + lap.duration_s.toFixed(1) + " s   writer: " +
    lap.writer_state + "   zone spec: " + lap.zone_spec + (lap.spec_ranges ? " (this lap is labelled there)" : "");
  const msgs = [];
  if (lap.writer_state === "crashed") msgs.push("The writer died while recording this lap: its " + lap.frames +
    " committed frames are shown. Repair: " + lap.repair + " (or the repair button of the lap list)");
  if (lap.spec_error) msgs.push(lap.spec_error + " -- the log's zones are shown; saving is refused until the file is fixed");
  message(msgs.join("\n"));
  $("scrub").max = Math.max(0, lap.frames - 1);
  $("zone-select").replaceChildren(...lap.tasks.map(t => el("option", {value: t.id}, t.id + " " + t.name)), el("option", {value: -1}, "-1 unlabelled"));
  runs = lap.runs.map(r => ({...r}));
  bindControls();
  legend();
  drawRibbon();
  showFrame(0);
  document.body.dataset.loaded = "1";
  if (lap.overlay) {
    $("status").textContent = "running the checkpoints over the lap ...";
    try {
      overlay = await getJSON(API + "/overlay");
      $("status").textContent = "";
      legend(); showFrame(cur);
      document.body.dataset.overlay = "1";
    } catch (e) { message(e.message); }
  }
}
load();
