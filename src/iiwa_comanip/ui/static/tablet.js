// Tablet page: choose path / route / profile / lane width, Start, Cancel (always on screen),
// Reset after a fault; live state; audio cues on start and destination reached.
//
// Token: open the page once as /tablet#token=SECRET (the fragment never reaches the server or
// its logs); the page stores it in localStorage and removes it from the address bar. It can
// also be typed under "Token".
"use strict";

const TOKEN_KEY = "iiwa-comanip-token";
const $ = (id) => document.getElementById(id);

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

let lastEventSeq = null; // null until the first status: events before page load are not replayed
function handleEvents(events) {
  if (!Array.isArray(events)) return;
  let maxSeq = lastEventSeq === null ? -1 : lastEventSeq;
  for (const ev of events) {
    if (typeof ev.seq !== "number") continue;
    if (lastEventSeq !== null && ev.seq > lastEventSeq && CUES[ev.kind]) playCue(ev.kind);
    if (ev.seq > maxSeq) maxSeq = ev.seq;
  }
  lastEventSeq = maxSeq;
}

// ---------------------------------------------------------------- commands
async function command(kind, body) {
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
let pendingId = null;

$("start").onclick = () => command("start", {
  path: $("path").value,
  route: $("route").value,
  profile: $("profile").value || null,
  lane_half_width_m: Number($("lane").value),
});
$("cancel").onclick = () => command("cancel");
$("reset").onclick = () => command("reset");
$("profile").onchange = () => {
  if (document.body.dataset.state === "COMANIPULATING") command("profile", { profile: $("profile").value });
};

// ---------------------------------------------------------------- live view
function forceText(f) {
  if (!Array.isArray(f) || f.length < 3) return "–";
  // the push in the floor plane is what moves the platform (fz carries the part's weight)
  const n = Math.hypot(f[0], f[1]);
  return fmt(n, 1, "N") + " in plane  (" + f.map((v) => fmt(v, 1)).join(", ") + ")";
}

function render(st) {
  const state = st.state || "UNKNOWN";
  document.body.dataset.state = state;
  $("state").textContent = state;
  $("v-path").textContent = st.path ? st.path + " (" + (st.route || "?") + ", " + (st.profile || "?") + ")" : "–";
  // the profile select shows the active profile (unless the operator is choosing one right now)
  const prof = $("profile");
  if (st.profile && document.activeElement !== prof && prof.value !== st.profile &&
      Array.from(prof.options).some((o) => o.value === st.profile)) prof.value = st.profile;
  const pct = typeof st.progress_pct === "number" ? st.progress_pct : null;
  $("v-progress").textContent = fmt(pct, 0, "%");
  $("progress-bar").style.width = (pct === null ? 0 : Math.max(0, Math.min(100, pct))) + "%";
  $("v-deviation").textContent = fmt(st.deviation_m, 3, "m") +
    (typeof st.lane_half_width_m === "number" ? " / " + fmt(st.lane_half_width_m, 2, "m") : "");
  const forces = st.forces || {};
  $("v-force-left").textContent = forceText(forces.left);
  $("v-force-right").textContent = forceText(forces.right);
  $("v-speed").textContent = st.movement ? fmt(st.movement.speed_m_s, 2, "m/s") : "–";
  $("v-next").textContent = st.arrow ? fmt(st.arrow.distance_m, 2, "m") + " at " +
    fmt(st.arrow.angle_rad * 180 / Math.PI, 0, "°") : "–";
  const lp = st.loop;
  $("v-loop").textContent = lp ? fmt(lp.rate_hz, 0, "Hz") + ", p99 " + fmt(lp.p99_us, 0, "µs") +
    ", overruns " + lp.overruns : "–";
  const ul = $("faults");
  ul.textContent = "";
  for (const f of st.faults || []) {
    const li = document.createElement("li");
    li.textContent = f.code + ": " + f.message;
    ul.appendChild(li);
  }
  $("reset").disabled = state !== "FAULT";
  $("start").disabled = state === "COMANIPULATING" || state === "FAULT" || state === "TEACHING";
  const res = st.last_command_result;
  if (res && res.id === pendingId) {
    say(res.accepted ? res.kind + " accepted" : res.kind + " refused: " + res.reason);
    pendingId = null;
  }
  handleEvents(st.events);
}

function setLink(up) {
  $("link").className = up ? "up" : "down";
  $("link").textContent = up ? "live" : "no link";
}

function fillSelect(sel, names) {
  sel.textContent = "";
  for (const n of names) {
    const o = document.createElement("option");
    o.value = n; o.textContent = n;
    sel.appendChild(o);
  }
}

Promise.all([getJson("/api/paths"), getJson("/api/profiles"), getJson("/api/ui-config")])
  .then(([p, pr, cfg]) => {
    fillSelect($("path"), p.paths);
    fillSelect($("profile"), pr.profiles);
    $("lane").max = String(cfg.max_lane_half_width_m);
    document.body.dataset.ready = "true";
  })
  .catch((e) => say("Cannot load the lists: " + e.message));
connectStatusStream(render, setLink);
