// Shared by the tablet and projector pages: the status stream, the link state and small helpers.
// Plain ES2017, no build step, no external resources.
"use strict";

/**
 * Connect to /api/stream (WebSocket) and follow the link to the control loop.
 *
 * onLink(state) is called whenever the state changes, before the status that changed it:
 *   "up"    a fresh status came within timeoutMs: one whose `stamp` (the loop's clock) advanced
 *           past the previous one. The first status after (re)connecting only sets the baseline:
 *           the server replays its last status to a new client, however old it is.
 *   "stale" connected, but no fresh status for timeoutMs (the loop hangs, or its stamp stands still)
 *   "down"  not connected (reconnects every second)
 * onStatus(status, state) is called for every status received (with the state after it).
 * Returns an object whose .state() is the current link state.
 */
function connectStatusStream(onStatus, onLink, timeoutMs) {
  timeoutMs = timeoutMs || 1000;
  let connected = false;
  let lastStamp = null;
  let freshMs = -Infinity;   // last fresh status on this connection
  let lastFreshMs = -Infinity;  // last fresh status at all (shown to the operator)
  let state = null;
  const update = () => {
    const next = !connected ? "down" : (performance.now() - freshMs <= timeoutMs ? "up" : "stale");
    if (next !== state) { state = next; if (onLink) onLink(next); }
  };
  const open = () => {
    const scheme = location.protocol === "https:" ? "wss://" : "ws://";
    const ws = new WebSocket(scheme + location.host + "/api/stream");
    ws.onopen = () => { connected = true; lastStamp = null; update(); };
    ws.onmessage = (ev) => {
      let st;
      try { st = JSON.parse(ev.data); } catch (e) { return; }
      if (!st || typeof st !== "object") return;
      const stamp = st.stamp;
      if (typeof stamp === "number" && isFinite(stamp)) {
        if (lastStamp !== null && stamp > lastStamp) freshMs = lastFreshMs = performance.now();
        lastStamp = stamp;   // a stamp that goes back (a restarted loop) is a new baseline
      }
      update();
      onStatus(st, state);
    };
    ws.onclose = () => { connected = false; freshMs = -Infinity; update(); setTimeout(open, 1000); };
    ws.onerror = () => { try { ws.close(); } catch (e) { /* already closed */ } };
  };
  setInterval(update, 100);
  update();
  open();
  return { state: () => state, freshAgoMs: () => performance.now() - lastFreshMs };
}

async function getJson(url) {
  const r = await fetch(url, { cache: "no-store" });
  if (!r.ok) throw new Error(url + ": HTTP " + r.status);
  return r.json();
}

function isNum(x) { return typeof x === "number" && isFinite(x); }

function fmt(x, digits, unit) {
  if (!isNum(x)) return "–";
  return x.toFixed(digits) + (unit ? " " + unit : "");
}

/** A robot-frame direction (rad, counter-clockwise from x forward) in words, one of 8 sectors. */
function directionWord(angleRad, words) {
  const i = ((Math.round(angleRad / (Math.PI / 4)) % 8) + 8) % 8;
  return words[i];
}
const PUSH_WORDS = ["to the front", "to the front left", "to the left", "to the rear left",
                    "to the rear", "to the rear right", "to the right", "to the front right"];
const TARGET_WORDS = ["ahead", "ahead, to the left", "to the left", "behind, to the left",
                      "behind", "behind, to the right", "to the right", "ahead, to the right"];
