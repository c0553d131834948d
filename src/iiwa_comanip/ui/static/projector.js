// Projector page: the arrow of eq. 28 (direction to the next path pose, robot frame) and the
// movement direction (V_p), drawn on the floor in front of the robot; "turn the part left/right" (status
// turn_cue: the heading band holds the robot at a bend) as a curved arrow and words.
//
// Drawing convention: robot-frame angle theta is counter-clockwise from x forward; x forward is
// "up" on the picture and y left is "left", so theta is also counter-clockwise on the picture.
// SVG rotates clockwise for positive angles (its y axis points down), hence rotate(-theta).
// Mounting correction (config): mirror left-right if projector_flip, then rotate the picture
// counter-clockwise by projector_rotation_deg: transform = rotate(-rot) scale(-1, 1).
//
// Without fresh statuses (link down, or the loop's stamp not advancing within the link timeout)
// nothing of the guidance stays on the floor: a neutral grey "no guidance" screen instead.
"use strict";

const RAD2DEG = 180 / Math.PI;
const MIN_MOVE_M_S = 0.02;   // below this the movement indicator is hidden
const NEAR_M = 0.3;          // arrow turns white when the next pose is this close

const els = {
  scene: document.getElementById("scene"),
  guide: document.getElementById("guide"),
  noguide: document.getElementById("noguide"),
  why: document.getElementById("noguide-why"),
  arrow: document.getElementById("arrow"),
  movement: document.getElementById("movement"),
  arrived: document.getElementById("arrived"),
  fault: document.getElementById("fault"),
  distance: document.getElementById("distance"),
  turn: document.getElementById("turn"),
  turnShape: document.getElementById("turn-shape"),
  turnText: document.getElementById("turn-text"),
};
// status turn_cue: the heading band holds the robot at a bend until the part is turned this way
const TURN_TEXT = { left: "Turn the part left", right: "Turn the part right" };

function show(el, on) { el.classList.toggle("hidden", !on); }

function applyMounting(cfg) {
  const rot = Number(cfg.projector_rotation_deg) || 0;
  const flip = !!cfg.projector_flip;
  els.scene.setAttribute("transform", "rotate(" + (-rot) + ")" + (flip ? " scale(-1,1)" : ""));
  els.scene.dataset.rotationDeg = String(rot);
  els.scene.dataset.flip = String(flip);
}

function render(st) {
  const state = st.state || "IDLE";
  document.body.dataset.state = state;
  const arrow = st.arrow;
  const active = state === "COMANIPULATING" && arrow && isNum(arrow.angle_rad);
  show(els.arrow, active);
  if (active) {
    const deg = arrow.angle_rad * RAD2DEG;
    els.arrow.setAttribute("transform", "rotate(" + (-deg) + ")");
    els.arrow.dataset.angleDeg = deg.toFixed(3);
    els.arrow.classList.toggle("near", arrow.distance_m < NEAR_M);
    els.distance.textContent = fmt(arrow.distance_m, 1, "m");
  } else {
    els.distance.textContent = "";
  }
  const mv = st.movement;
  const moving = active && mv && isNum(mv.angle_rad) && mv.speed_m_s >= MIN_MOVE_M_S;
  show(els.movement, moving);
  if (moving) {
    const mdeg = mv.angle_rad * RAD2DEG;
    els.movement.setAttribute("transform", "rotate(" + (-mdeg) + ")");
    els.movement.dataset.angleDeg = mdeg.toFixed(3);
  }
  const turn = state === "COMANIPULATING" && TURN_TEXT[st.turn_cue] ? st.turn_cue : "";
  show(els.turn, !!turn);
  els.turn.dataset.direction = turn;
  els.turnText.textContent = turn ? TURN_TEXT[turn] : "";
  // the shape is drawn counter-clockwise (left); mirrored left-right it is clockwise (right)
  els.turnShape.setAttribute("transform", turn === "right" ? "scale(-1,1)" : "");
  if (turn) els.distance.textContent = "";   // the words take the distance's line while the robot waits
  show(els.arrived, state === "ARRIVED");
  show(els.fault, state === "FAULT");
}

function setLink(state) {
  document.body.dataset.link = state;
  const up = state === "up";
  show(els.guide, up);
  show(els.noguide, !up);
  if (!up) {
    document.body.dataset.state = "UNKNOWN";
    els.why.textContent = state === "stale" ? "the robot's status is not updating" : "no link to the robot";
  }
}

document.addEventListener("click", () => {
  if (!document.fullscreenElement && document.documentElement.requestFullscreen) {
    document.documentElement.requestFullscreen().catch(() => {});
  }
});

let timeoutMs = 1000;
getJson("/api/ui-config").then((cfg) => {
  applyMounting(cfg);
  if (isNum(cfg.link_timeout_s)) timeoutMs = 1000 * cfg.link_timeout_s;
}).catch(() => {}).finally(() => {
  connectStatusStream((st, link) => { if (link === "up") render(st); }, setLink, timeoutMs);
});
