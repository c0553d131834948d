// Shared by the tablet and projector pages: the status stream and small helpers.
// Plain ES2017, no build step, no external resources.
"use strict";

/**
 * Connect to /api/stream (WebSocket) and call onStatus(status) for each status.
 * onLink(connected: boolean) is called when the link comes up, goes down, or goes stale
 * (no status for staleMs). Reconnects every second while down.
 */
function connectStatusStream(onStatus, onLink, staleMs) {
  staleMs = staleMs || 1000;
  let ws = null;
  let lastMs = 0;
  let linked = false;
  const setLink = (up) => {
    if (up !== linked) { linked = up; if (onLink) onLink(up); }
  };
  const open = () => {
    const scheme = location.protocol === "https:" ? "wss://" : "ws://";
    ws = new WebSocket(scheme + location.host + "/api/stream");
    ws.onmessage = (ev) => {
      let st;
      try { st = JSON.parse(ev.data); } catch (e) { return; }
      lastMs = performance.now();
      setLink(true);
      onStatus(st);
    };
    ws.onclose = () => { setLink(false); setTimeout(open, 1000); };
    ws.onerror = () => { try { ws.close(); } catch (e) { /* already closed */ } };
  };
  setInterval(() => { if (performance.now() - lastMs > staleMs) setLink(false); }, 250);
  open();
}

async function getJson(url) {
  const r = await fetch(url, { cache: "no-store" });
  if (!r.ok) throw new Error(url + ": HTTP " + r.status);
  return r.json();
}

function fmt(x, digits, unit) {
  if (typeof x !== "number" || !isFinite(x)) return "–";
  return x.toFixed(digits) + (unit ? " " + unit : "");
}
