// Tablet page: choose path / route / profile / lane width / heading band, Start, Cancel (always on screen),
// Reset after a fault; the live state in the operator's words, a map of the path, the lane, the
// robot, its trail and the next target; the technical figures behind "Details"; audio cues on
// start, destination reached and "turn the part" (shown in the header while the heading band holds the
// robot at a bend: status turn_cue).
//
// Link: values are shown only while fresh statuses arrive (common.js: the loop's stamp advancing
// within ui.link_timeout_s). Otherwise a full-screen "no link" banner covers the page, every value
// is blanked and every command is disabled until a fresh status returns.
//
// Token: open the page once as /tablet#token=SECRET (the fragment never reaches the server or
// its logs); the page stores it in localStorage and removes it from the address bar. It can
// also be typed under "Token".
"use strict";

const TOKEN_KEY = "iiwa-comanip-token";
const $ = (id) => document.getElementById(id);
const RAD2DEG = 180 / Math.PI;
const STARTABLE = ["IDLE", "ARRIVED", "CANCELLED"];
const STATE_TEXT = {
  IDLE: ["Ready", "Choose a path and press Start."],
  COMANIPULATING: ["Carrying", "Push the part where you want to go."],
  ARRIVED: ["Arrived", "Destination reached."],
  CANCELLED: ["Cancelled", "Press Start to go again."],
  FAULT: ["Stopped", "A fault stopped the robot."],
  TEACHING: ["Teaching", "The robot is recording a path."],
  UNKNOWN: ["…", "Waiting for the robot…"],
};
const TURN_TEXT = {     // status turn_cue: [the cue, the hint]
  left: ["⟲ Turn the part left", "The robot waits: turn the part counter-clockwise."],
  right: ["⟳ Turn the part right", "The robot waits: turn the part clockwise."],
};
const RESIDUAL_LIMIT_N = 1.5;   // arm team: above this at rest with nobody touching, calibrate the arm

const ui = {
  cfg: {},            // /api/ui-config
  link: "down",       // "up" | "stale" | "down" (common.js)
  latest: null,       // the last status received (shown only while the link is up)
  ready: false,       // lists loaded
  laneTouched: false, // the operator changed the lane width: send it; otherwise the daemon's default
  seenProfile: null,  // the status' profile last copied into the select
  stream: null,
};

// ---------------------------------------------------------------- token
(function takeTokenFromFragment() {
  const m = /(?:^#|&)token=([^&]+)/.exec(location.hash);
  if (m) {
    localStorage.setItem(TOKEN_KEY, decodeURIComponent(m[1]));
    history.replaceState(null, "", location.pathname + location.search);
  }
})();
const token = () => localStorage.getItem(TOKEN_KEY) || "";
$("token-toggle").onclick = () => {
  $("token-panel").classList.toggle("hidden");
  $("token").value = token();
};
$("token-save").onclick = () => {
  localStorage.setItem(TOKEN_KEY, $("token").value.trim());
  $("token-panel").classList.add("hidden");
  say("Token saved.");
};

function say(text) { $("message").textContent = text; }

// ---------------------------------------------------------------- audio cues (WebAudio)
let audio = null;
function unlockAudio() {
  if (!audio && (window.AudioContext || window.webkitAudioContext)) {
    audio = new (window.AudioContext || window.webkitAudioContext)();
  }
  if (audio && audio.state === "suspended") audio.resume().catch(() => {});
}
document.addEventListener("pointerdown", unlockAudio, { capture: true });

const CUES = {
  start: [[660, 0.0, 0.15], [880, 0.18, 0.2]],                  // rising pair
  turn: [[587, 0.0, 0.1], [784, 0.12, 0.1], [587, 0.24, 0.1], [784, 0.36, 0.16]],  // turn the part
  arrived: [[523, 0.0, 0.18], [659, 0.2, 0.18], [784, 0.4, 0.35]], // C-E-G chime
};
function playCue(kind) {
  const played = document.body.dataset.cues ? document.body.dataset.cues.split(",") : [];
  played.push(kind);
  document.body.dataset.cues = played.join(",");
  if (!audio) return;
  const t0 = audio.currentTime + 0.02;
  for (const [freq, at, dur] of CUES[kind]) {
    const osc = audio.createOscillator();
    const gain = audio.createGain();
    osc.frequency.value = freq;
    gain.gain.setValueAtTime(0.0001, t0 + at);
    gain.gain.exponentialRampToValueAtTime(0.4, t0 + at + 0.02);
    gain.gain.exponentialRampToValueAtTime(0.0001, t0 + at + dur);
    osc.connect(gain).connect(audio.destination);
    osc.start(t0 + at);
    osc.stop(t0 + at + dur + 0.05);
  }
}

// null until the first fresh status (again after a lost link): events from before are not replayed
let lastEventSeq = null;
function handleEvents(events) {
  if (!Array.isArray(events)) return;
  let maxSeq = lastEventSeq === null ? -1 : lastEventSeq;
  for (const ev of events) {
    if (!ev || typeof ev.seq !== "number") continue;
    if (lastEventSeq !== null && ev.seq > lastEventSeq && CUES[ev.kind]) playCue(ev.kind);
    if (ev.seq > maxSeq) maxSeq = ev.seq;
  }
  lastEventSeq = maxSeq;
}

// ---------------------------------------------------------------- commands
let pendingId = null;
async function command(kind, body) {
  if (ui.link !== "up") {
    say("No link to the robot: nothing was sent.");
    return;
  }
  if (!token()) {
    say("No token: tap Token and enter the operator token.");
    $("token-panel").classList.remove("hidden");
    return;
  }
  let r;
  try {
    r = await fetch("/api/" + kind, {
      method: "POST",
      headers: { "Authorization": "Bearer " + token(), "Content-Type": "application/json" },
      body: JSON.stringify(body || {}),
    });
  } catch (e) {
    say(kind + ": no connection to the robot");
    return;
  }
  let data = {};
  try { data = await r.json(); } catch (e) { /* not JSON */ }
  if (r.status === 202) {
    pendingId = data.id;
    say(kind + " sent…");
  } else {
    say(kind + " not sent: " + (data.error || "HTTP " + r.status));
    if (r.status === 401) $("token-panel").classList.remove("hidden");
  }
}

$("start").onclick = () => {
  const body = { path: $("path").value, route: $("route").value, profile: $("profile").value || null };
  if (ui.laneTouched) {
    const d = Number($("lane").value);
    const max = isNum(ui.cfg.max_lane_half_width_m) ? ui.cfg.max_lane_half_width_m : 3;
    if (!(isNum(d) && d > 0 && d <= max)) {
      say("Lane half width: a number of metres above 0 and up to " + max + ".");
      return;
    }
    body.lane_half_width_m = d;
  }
  // heading band: sent only when filled in (empty: the path file's, else the daemon's default; 0: off)
  const band = $("band").value.trim();
  if (band !== "") {
    const deg = Number(band);
    if (!(isNum(deg) && deg >= 0 && deg < 180)) {
      say("Heading band: a number of degrees from 0 (off) to below 180, or empty for the path's default.");
      return;
    }
    body.heading_band_deg = deg;
  }
  command("start", body);
};
$("cancel").onclick = () => command("cancel");
$("reset").onclick = () => command("reset");
$("profile").onchange = () => {
  if (ui.latest && ui.latest.state === "COMANIPULATING") command("profile", { profile: $("profile").value });
  render(ui.latest);
};
$("lane").addEventListener("input", () => { ui.laneTouched = true; drawMap(ui.latest); });
$("path").onchange = () => drawMap(ui.latest);
$("route").onchange = () => drawMap(ui.latest);

// ---------------------------------------------------------------- details sheet
function openDetails(on) {
  $("details").classList.toggle("hidden", !on);
  if (on) renderDetails(ui.link === "up" && ui.latest ? ui.latest : {});
}
$("details-open").onclick = () => openDetails($("details").classList.contains("hidden"));
$("details-close").onclick = () => openDetails(false);
$("fault-details").onclick = () => openDetails(true);

// head: column titles (null: none); a row with fewer cells than columns spans its last cell to the end;
// numeric: columns from the second on are right-aligned numbers
function table(head, rows, numeric) {
  const t = document.createElement("table");
  const width = head ? head.length : Math.max(...rows.map((r) => r.cells.length));
  if (head) {
    const tr = t.insertRow();
    head.forEach((h, i) => {
      const th = document.createElement("th");
      th.textContent = h;
      if (numeric && i > 0) th.className = "num";
      tr.appendChild(th);
    });
  }
  for (const row of rows) {
    const r = t.insertRow();
    row.cells.forEach((c, i) => {
      const td = r.insertCell();
      td.textContent = c;
      if (i === row.cells.length - 1 && row.cells.length < width) td.colSpan = width - i;
      else if (numeric && i > 0) td.className = "num";
    });
    if (row.bad) r.className = "bad";
  }
  return t;
}
function fill(id, content) {
  const el = $(id);
  el.textContent = "";
  if (typeof content === "string") el.textContent = content; else el.appendChild(content);
}

function renderDetails(st) {
  if (!st.state) {          // no status (no link): nothing to show
    for (const id of ["d-faults", "d-forces", "d-residual", "d-loop", "d-inputs", "d-controller"]) fill(id, "–");
    return;
  }
  const faults = Array.isArray(st.faults) ? st.faults : [];
  fill("d-faults", faults.length === 0 ? "none" : table(["code", "message", "at"],
    faults.map((f) => ({ cells: [f.code || "?", f.message || "", fmt(f.t_s, 1, "s")], bad: true }))));
  const forces = st.forces && typeof st.forces === "object" ? Object.entries(st.forces) : [];
  fill("d-forces", forces.length === 0 ? "–" : table(["arm", "fx", "fy", "fz", "|F|"],
    forces.map(([arm, f]) => ({ cells: [arm, ...[0, 1, 2].map((i) => fmt(f && f[i], 1)),
                                        fmt(Array.isArray(f) ? Math.hypot(f[0], f[1], f[2]) : NaN, 1)] })), true));
  const res = st.arm_residual && typeof st.arm_residual === "object" ? Object.entries(st.arm_residual) : [];
  fill("d-residual", res.length === 0 ? "–" : table(["arm", "fx", "fy", "fz", "|F|", "samples"],
    res.map(([arm, r]) => (r ? {
      cells: [arm, ...[0, 1, 2].map((i) => fmt(r.force_n && r.force_n[i], 2)), fmt(r.force_norm_n, 2),
              String(r.samples)],
      bad: isNum(r.force_norm_n) && r.force_norm_n > RESIDUAL_LIMIT_N,
    } : { cells: [arm, "none: the robot is not at rest"] })), true));
  const lp = st.loop;
  fill("d-loop", !lp ? "–" : table(null, [
    { cells: ["rate", fmt(lp.rate_hz, 0, "Hz")] },
    { cells: ["lateness p50 / p99 / max", fmt(lp.p50_us, 0) + " / " + fmt(lp.p99_us, 0) + " / " + fmt(lp.max_us, 0) + " µs"] },
    { cells: ["overruns", String(lp.overruns)], bad: lp.overruns > 0 },
    { cells: ["skipped ticks", String(lp.skipped)] },
  ], true));
  const inputs = st.inputs && typeof st.inputs === "object" ? Object.entries(st.inputs) : [];
  fill("d-inputs", inputs.length === 0 ? "–" : table(["input", "received", "accepted", "refused"],
    inputs.map(([name, c]) => inputRow(name, c || {}))));
  const p = st.pose || {};
  const tw = st.twist || {};
  const ctl = [
    { cells: ["state", String(st.state || "–")] },
    { cells: ["reason", String(st.reason || "–")] },
    { cells: ["pose x, y, yaw", fmt(p.x, 3) + ", " + fmt(p.y, 3) + " m, " + fmt(p.yaw * RAD2DEG, 1) + "°"] },
    { cells: ["twist vx, vy, wz", fmt(tw.vx, 3) + ", " + fmt(tw.vy, 3) + " m/s, " + fmt(tw.wz, 3) + " rad/s"] },
    { cells: ["deviation", fmt(st.deviation_m, 3, "m")] },
    { cells: ["stamp", fmt(st.stamp, 2, "s")] },
  ];
  if (typeof st.healthy === "boolean") ctl.push({ cells: ["inputs healthy", String(st.healthy)], bad: !st.healthy });
  fill("d-controller", table(null, ctl));
}

// An input's counters (status["inputs"][name], e.g. the arm link's): what came, what was taken, and
// each reason of refusal that happened (aggregates and informational counters left out: resync_pending
// counts the first datagrams of every stream, held until it has shown its continuity).
const INFO_COUNTERS = /^(received|accepted(_.*)?|rejected|malformed|resyncs|resync_pending|clock_relearns)$/;
function inputRow(name, c) {
  const accepted = isNum(c.accepted) ? c.accepted
    : Object.entries(c).filter(([k]) => k.startsWith("accepted_")).reduce((a, [, v]) => a + v, 0);
  const refused = Object.entries(c).filter(([k, v]) => !INFO_COUNTERS.test(k) && isNum(v) && v > 0)
    .map(([k, v]) => k.replace(/_/g, " ") + " " + v);
  return { cells: [name, isNum(c.received) ? String(c.received) : "–", String(accepted),
                   refused.length ? refused.join(", ") : "none"], bad: refused.length > 0 };
}

// ---------------------------------------------------------------- live values, operator words
function profileInfo(name) {
  const info = ui.cfg.profile_info || {};
  return info[name] || null;
}

function renderPush(st) {
  const forces = st.forces && typeof st.forces === "object" ? Object.values(st.forces) : [];
  const valid = forces.filter((f) => Array.isArray(f) && f.length >= 3 && f.every(isNum));
  const bar = $("push-bar");
  bar.className = "fill";
  bar.style.width = "0";
  for (const m of ["push-min", "push-max"]) $(m).style.display = "none";
  if (valid.length === 0) { $("v-push").textContent = "–"; $("v-push-hint").textContent = "–"; return; }
  // the push in the floor plane is what moves the platform (the arms' sum, eq. 5-6); z is the part's weight
  const fx = valid.reduce((a, f) => a + f[0], 0);
  const fy = valid.reduce((a, f) => a + f[1], 0);
  const n = Math.hypot(fx, fy);
  const strongest = Math.max(...valid.map((f) => Math.hypot(f[0], f[1], f[2])));
  $("v-push").textContent = n < 0.5 ? "none" : n.toFixed(0) + " N " + directionWord(Math.atan2(fy, fx), PUSH_WORDS);
  const p = profileInfo(st.profile || $("profile").value);
  const limit = ui.cfg.max_arm_force_n;
  const hard = isNum(limit) && strongest >= 0.8 * limit;
  let hint = "–";
  if (p) {
    const full = 1.25 * p.max_force_n;
    bar.style.width = (100 * Math.min(1, n / full)) + "%";
    $("push-min").style.left = (100 * p.min_force_n / full) + "%";
    $("push-max").style.left = (100 * p.max_force_n / full) + "%";
    for (const m of ["push-min", "push-max"]) $(m).style.display = "block";
    if (n < p.min_force_n) hint = "the robot moves when you push more than " + p.min_force_n.toFixed(0) + " N";
    else if (n < p.max_force_n) { bar.classList.add("moving"); hint = "moving; full speed at " + p.max_force_n.toFixed(0) + " N"; }
    else { bar.classList.add("full"); hint = "full speed (" + p.max_speed_m_s.toFixed(1) + " m/s): pushing harder does not help"; }
  }
  if (hard) {
    bar.classList.add("hard");
    hint = "very hard push: the robot stops at " + limit.toFixed(0) + " N on one arm";
  }
  $("v-push-hint").textContent = hint;
}

function cm(m) { return Math.abs(m) < 1 ? (100 * m).toFixed(0) + " cm" : m.toFixed(2) + " m"; }

function render(st) {
  const live = ui.link === "up" && st;
  if (!live) st = {};
  const state = st.state || "UNKNOWN";
  document.body.dataset.state = live ? state : "UNKNOWN";
  const words = STATE_TEXT[state] || [state, ""];
  $("state").textContent = live ? words[0] : "NO LINK";
  $("state").dataset.code = state;
  // turn the part: the heading band holds the robot at a bend until the operator turns the part
  const turn = live && state === "COMANIPULATING" && TURN_TEXT[st.turn_cue] ? st.turn_cue : "";
  $("turn-cue").classList.toggle("hidden", !turn);
  $("turn-cue").dataset.direction = turn;
  $("turn-cue").textContent = turn ? TURN_TEXT[turn][0] : "";
  $("hint").textContent = !live ? "No link to the robot." : turn ? TURN_TEXT[turn][1] : words[1];
  $("v-path").textContent = st.path ? st.path + " (" + (st.route || "?") + ", " + (st.profile || "?") + ")" : "–";

  const pct = isNum(st.progress_pct) ? st.progress_pct : null;
  const g = st.path ? geometry[st.path] : null;
  let progress = fmt(pct, 0, "%");
  if (pct !== null && g && state === "COMANIPULATING") {
    progress += " · " + (g.length_m * Math.max(0, 1 - pct / 100)).toFixed(1) + " m to go";
  }
  $("v-progress").textContent = progress;
  $("progress-bar").style.width = (pct === null ? 0 : Math.max(0, Math.min(100, pct))) + "%";

  renderPush(st);
  const sp = st.movement && st.movement.speed_m_s;
  $("v-speed").textContent = !isNum(sp) ? "–" : sp < 0.02 ? "standing still" : fmt(sp, 2, "m/s");

  const devBar = $("deviation-bar");
  devBar.className = "fill";
  devBar.style.width = "0";
  if (st.path && isNum(st.deviation_m) && isNum(st.lane_half_width_m) && st.lane_half_width_m > 0) {
    const f = st.deviation_m / st.lane_half_width_m;
    $("v-deviation").textContent = cm(st.deviation_m) + " of " + cm(st.lane_half_width_m) + " allowed";
    devBar.style.width = (100 * Math.min(1, f)) + "%";
    if (f > 0.9) devBar.classList.add("over"); else if (f > 0.6) devBar.classList.add("warn");
  } else {
    $("v-deviation").textContent = "–";
  }
  const a = st.arrow;
  $("v-next").textContent = state === "COMANIPULATING" && a && isNum(a.angle_rad) && isNum(a.distance_m)
    ? a.distance_m.toFixed(1) + " m " + directionWord(a.angle_rad, TARGET_WORDS) : "–";

  // faults: the operator's words; code and message under Details
  const fault = Array.isArray(st.faults) && st.faults.length ? st.faults[0] : null;
  $("fault-card").classList.toggle("hidden", !fault);
  if (fault) {
    $("fault-title").textContent = fault.title || "Robot stopped";
    $("fault-what").textContent = fault.what_happened || "The robot stopped because of a fault.";
    $("fault-todo").textContent = fault.what_to_do || "Press Reset. If it does not clear, call maintenance.";
  }
  if (!live || !$("details").classList.contains("hidden")) renderDetails(st);   // built only when seen

  // the profile select follows the robot's profile when that changes (not while the operator chooses)
  const prof = $("profile");
  if (live && st.profile && st.profile !== ui.seenProfile && document.activeElement !== prof &&
      Array.from(prof.options).some((o) => o.value === st.profile)) {
    prof.value = st.profile;
    ui.seenProfile = st.profile;
  }
  setControls(live ? state : null);
  drawMap(live ? st : null);
}

function setControls(state) {
  const live = state !== null;
  $("start").disabled = !live || !ui.ready || !STARTABLE.includes(state);
  $("reset").disabled = !live || state !== "FAULT";
  $("cancel").disabled = !live;
  $("profile").disabled = !live;
}

function onStatus(st, link) {
  ui.latest = st;
  if (link !== "up") return;
  render(st);
  const res = st.last_command_result;
  if (res && res.id === pendingId) {
    say(res.accepted ? res.kind + " accepted" : res.kind + " refused: " + res.reason);
    pendingId = null;
  }
  handleEvents(st.events);
}

function onLink(state) {
  const was = ui.link;
  ui.link = state;
  document.body.dataset.link = state;
  $("link").textContent = state === "up" ? "live" : state === "stale" ? "not updating" : "no link";
  $("nolink-why").textContent = state === "stale"
    ? "The robot's status has stopped updating."
    : "This screen is not connected to the robot.";
  if (state !== "up") {
    lastEventSeq = null;        // cues that happen meanwhile are not played late
    pendingId = null;
    render(null);
  } else if (was === "down" && ui.ready) {
    loadLists();                // the daemon may have restarted with another config
  }
}

setInterval(() => {
  if (ui.link === "up" || !ui.stream) return;
  const ago = ui.stream.freshAgoMs();
  const next = ui.link === "down" ? "Reconnecting…" : "Waiting for the robot…";
  $("nolink-age").textContent = isFinite(ago) ? "Last update " + Math.round(ago / 1000) + " s ago. " + next : next;
}, 500);

// ---------------------------------------------------------------- map
// Map frame, REP-103: x right, y up on the screen (SVG y points down: (x, y) is drawn at (x, -y)).
const geometry = {};      // path name -> {poses: [[x, y, yaw]...], length_m}
const requested = {};
const map = { trail: [], trailKey: "", lastState: null, box: null, shown: "", drawn: "" };

function ensurePath(name) {
  if (!name || geometry[name] || requested[name]) return;
  requested[name] = true;
  getJson("/api/paths/" + encodeURIComponent(name))
    .then((g) => { geometry[name] = g; drawMap(ui.latest && ui.link === "up" ? ui.latest : null); })
    .catch(() => { requested[name] = false; });
}

function pts(list) { return list.map((p) => p[0].toFixed(3) + "," + (-p[1]).toFixed(3)).join(" "); }

function laneValue() {
  const d = Number($("lane").value);
  return isNum(d) && d > 0 ? d : ui.cfg.default_lane_half_width_m;
}

function setVisible(id, on) { $(id).classList.toggle("hidden", !on); }

function fitMap(poses, extra, pad) {
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (const p of poses.concat(extra)) {
    x0 = Math.min(x0, p[0]); x1 = Math.max(x1, p[0]); y0 = Math.min(y0, p[1]); y1 = Math.max(y1, p[1]);
  }
  if (!isFinite(x0)) return;
  x0 -= pad; x1 += pad; y0 -= pad; y1 += pad;
  const b = map.box;
  // keep the view while everything is inside it (no jitter); refit when the path or the box changes
  if (b && b.key === map.shown && x0 >= b.x0 && x1 <= b.x1 && y0 >= b.y0 && y1 <= b.y1) return;
  const grow = map.box && map.box.key === map.shown ? 1.0 : 0.0;   // leave room when the robot pushes out
  const mx = grow * 0.15 * (x1 - x0), my = grow * 0.15 * (y1 - y0);
  map.box = { key: map.shown, x0: x0 - mx, x1: x1 + mx, y0: y0 - my, y1: y1 + my };
  const B = map.box;
  $("map").setAttribute("viewBox", [B.x0, -B.y1, B.x1 - B.x0, B.y1 - B.y0].map((v) => v.toFixed(3)).join(" "));
  // scale bar: 1, 2 or 5 x 10^k metres, about a fifth of the width, at the bottom left
  const span = Math.max(B.x1 - B.x0, B.y1 - B.y0);
  const raw = (B.x1 - B.x0) / 5;
  const k = Math.pow(10, Math.floor(Math.log10(raw)));
  const len = [1, 2, 5, 10].map((m) => m * k).filter((m) => m <= raw).pop() || k;
  const sx = B.x0 + span / 30, sy = -B.y0 - span / 30;
  const bar = $("map-scale-bar");
  bar.setAttribute("x1", sx); bar.setAttribute("x2", sx + len); bar.setAttribute("y1", sy); bar.setAttribute("y2", sy);
  const text = $("map-scale-text");
  text.setAttribute("x", sx); text.setAttribute("y", sy - span / 60);
  text.setAttribute("font-size", (span / 28).toFixed(3));
  text.textContent = (len >= 1 ? len.toFixed(0) : len.toFixed(1)) + " m";
  for (const id of ["map-start", "map-end", "map-target"]) $(id).setAttribute("r", (span / 70).toFixed(3));
}

function drawMap(st) {
  const live = !!st && ui.link === "up";
  const name = (live && st.path) || $("path").value;
  const reverse = live && st.path ? st.route === "reverse" : $("route").value === "reverse";
  const d = live && st.path && isNum(st.lane_half_width_m) ? st.lane_half_width_m : laneValue();
  const g = geometry[name];
  if (!g) ensurePath(name);
  const poses = g ? g.poses : [];
  map.shown = name || "";
  const drawn = [g ? name : "", reverse, d].join("|");
  if (drawn !== map.drawn) {        // a path of thousands of poses is not redrawn 20 times a second
    map.drawn = drawn;
    $("map-path").setAttribute("points", pts(poses));
    $("map-path").dataset.name = g ? name : "";
    $("map-lane").setAttribute("points", pts(poses));
    $("map-lane").setAttribute("stroke-width", isNum(d) ? (2 * d).toFixed(4) : "0");
    $("map-lane").dataset.halfWidthM = isNum(d) ? String(d) : "";
    const ends = reverse ? [poses[poses.length - 1], poses[0]] : [poses[0], poses[poses.length - 1]];
    for (const [id, p] of [["map-start", ends[0]], ["map-end", ends[1]]]) {
      setVisible(id, !!p);
      if (p) { $(id).setAttribute("cx", p[0]); $(id).setAttribute("cy", -p[1]); }
    }
  }

  const pose = live && st.pose && isNum(st.pose.x) && isNum(st.pose.y) && isNum(st.pose.yaw) ? st.pose : null;
  const extra = [];
  // trail: where the robot went on this mission (restarted at each Start)
  const key = live ? (st.path || "") + "/" + (st.route || "") : map.trailKey;
  let trailChanged = false;
  if (live && (key !== map.trailKey || (st.state === "COMANIPULATING" && map.lastState !== "COMANIPULATING"))) {
    map.trail = [];
    map.trailKey = key;
    trailChanged = true;
  }
  if (live) map.lastState = st.state;
  if (pose) {
    const last = map.trail[map.trail.length - 1];
    if (!last || Math.hypot(pose.x - last[0], pose.y - last[1]) >= 0.02) {
      map.trail.push([pose.x, pose.y]);
      if (map.trail.length > 4000) map.trail.splice(0, map.trail.length - 4000);
      trailChanged = true;
    }
    extra.push([pose.x, pose.y]);
  }
  if (trailChanged) $("map-trail").setAttribute("points", pts(map.trail));
  setVisible("map-trail", !!pose);

  const robot = $("map-robot");
  setVisible("map-robot", !!pose);
  if (pose) {
    const fp = ui.cfg.footprint || { length_m: 1.0, width_m: 0.7 };
    const L = fp.length_m, W = fp.width_m;
    const fr = $("map-footprint");
    fr.setAttribute("x", -L / 2); fr.setAttribute("y", -W / 2); fr.setAttribute("width", L); fr.setAttribute("height", W);
    $("map-front").setAttribute("points", [[L / 2, 0], [L / 2 - 0.35 * L, -0.3 * W], [L / 2 - 0.35 * L, 0.3 * W]]
      .map((p) => p[0].toFixed(3) + "," + p[1].toFixed(3)).join(" "));
    robot.setAttribute("transform", "translate(" + pose.x.toFixed(3) + "," + (-pose.y).toFixed(3) + ") rotate(" +
                       (-pose.yaw * RAD2DEG).toFixed(2) + ")");
    robot.dataset.x = pose.x; robot.dataset.y = pose.y; robot.dataset.yawDeg = (pose.yaw * RAD2DEG).toFixed(3);
    const r = Math.hypot(L, W) / 2;
    extra.push([pose.x - r, pose.y - r], [pose.x + r, pose.y + r]);
  }
  // next target: eq. 28's D back in the map frame, map_T_target = map_H_base * D
  const a = live && st.state === "COMANIPULATING" ? st.arrow : null;
  const target = pose && a && isNum(a.angle_rad) && isNum(a.distance_m)
    ? [pose.x + a.distance_m * Math.cos(pose.yaw + a.angle_rad), pose.y + a.distance_m * Math.sin(pose.yaw + a.angle_rad)]
    : null;
  setVisible("map-target", !!target);
  setVisible("map-target-line", !!target);
  if (target) {
    const t = $("map-target");
    t.setAttribute("cx", target[0]); t.setAttribute("cy", -target[1]);
    t.dataset.x = target[0]; t.dataset.y = target[1];
    const l = $("map-target-line");
    l.setAttribute("x1", pose.x); l.setAttribute("y1", -pose.y); l.setAttribute("x2", target[0]); l.setAttribute("y2", -target[1]);
    extra.push(target);
  }
  fitMap(poses, extra, (isNum(d) ? d : 0.25) + 0.5);
}

// ---------------------------------------------------------------- lists and start-up
function fillSelect(sel, names, label) {
  const keep = sel.value;
  sel.textContent = "";
  for (const n of names) {
    const o = document.createElement("option");
    o.value = n; o.textContent = label ? label(n) : n;
    sel.appendChild(o);
  }
  if (names.includes(keep)) sel.value = keep;
}

function loadLists() {
  return Promise.all([getJson("/api/paths"), getJson("/api/profiles"), getJson("/api/ui-config")])
    .then(([p, pr, cfg]) => {
      const first = !ui.ready;
      ui.cfg = cfg;
      fillSelect($("path"), p.paths);
      fillSelect($("profile"), pr.profiles, (n) => {
        const info = (cfg.profile_info || {})[n];
        return info ? n + " · " + info.max_speed_m_s.toFixed(1) + " m/s" : n;
      });
      if (first && cfg.default_profile && pr.profiles.includes(cfg.default_profile)) $("profile").value = cfg.default_profile;
      const lane = $("lane");
      lane.max = String(cfg.max_lane_half_width_m);
      if (isNum(cfg.default_lane_half_width_m)) {
        $("lane-label").textContent = "Lane half width [m] (default " + cfg.default_lane_half_width_m + ")";
        if (!ui.laneTouched) lane.value = String(cfg.default_lane_half_width_m);
      }
      ui.ready = true;
      document.body.dataset.ready = "true";
      render(ui.link === "up" ? ui.latest : null);
    })
    .catch((e) => say("Cannot load the lists: " + e.message));
}

render(null);
loadLists().finally(() => {
  const timeout = isNum(ui.cfg.link_timeout_s) ? 1000 * ui.cfg.link_timeout_s : 1000;
  ui.stream = connectStatusStream(onStatus, onLink, timeout);
});
