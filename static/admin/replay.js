// /admin/episodes/{id}: one stored episode replayed key by key from its steps.
//
// Frame 0 is the start (before the first key); frame k shows the board after step k
// (the k-th key) and that step's key, effect, the assistant's choice and its
// q_keep/q_switch, the belief after it, and what the worker had on the screen when the
// key was pressed (docs/data.md, "What the worker saw": a key typed ahead of the step
// before it is marked, in the panel and in the strip of keys under the slider). Stepping forward animates the step with the
// game's own plan (static/game/animation.js: the move, the participant's own rotation,
// then the system's switch, a blocked move's shake, the switch's halo) on a clock run at
// the chosen speed; stepping back, the slider, Home and End jump.

import { angleOf, planStep, poseAt as plannedPose } from "../game/animation.js";
import { KEYS } from "../game/keys.js";
import { getJSON } from "./api.js";
import { Board } from "./board.js";
import { dash, el, num, setText, shortId, showError, when } from "./dom.js";

const EFFECTS = ["moved", "wrong_axis", "blocked", "rotated"];
const ACTIONS = ["keep", "switch"];
const KEY_LABEL = { left: "\u2190 left", right: "\u2192 right", up: "\u2191 up", down: "\u2193 down", rotate: "Space (rotate)" };
const EFFECT_LABEL = {
  moved: "moved",
  wrong_axis: "wrong axis (nothing moved)",
  blocked: "blocked (wall or edge)",
  rotated: "rotated",
};
const PAUSE_MS = 260; // between two steps while playing

const root = document.getElementById("replay");
const canvas = document.getElementById("board");
const slider = document.getElementById("slider");
const playButton = document.getElementById("btn-play");
const speedSelect = document.getElementById("speed");

let episode = null;
let steps = [];
let board = null;
let frame = 0;
let playing = false;
let anim = null; // {plan (animation.js planStep, from 0), since (performance.now()), speed}
let nextTimer = null;

const named = (list, v) => (typeof v === "number" ? (list[v] ?? String(v)) : String(v));
const speed = () => Number(speedSelect.value) || 1;
const poseOf = (p) => ({ x: p[0], y: p[1], angle: angleOf(p[2]) });
const modeName = (mode) => (mode === "V" ? "V" : "H");

function poseAt(f) {
  if (f === 0) return poseOf(steps.length ? steps[0].before : episode.map.start);
  return poseOf(steps[f - 1].after);
}

function trail(f) {
  const out = [steps.length ? steps[0].before : episode.map.start];
  for (let i = 0; i < f; i++) out.push(steps[i].after);
  return out.map((p) => [p[0], p[1]]);
}

// --- the panel -------------------------------------------------------------------

function renderFacts() {
  const e = episode;
  const facts = [
    ["Participant", el("a", { href: `/admin/episodes?participant=${encodeURIComponent(e.participant_id)}`, class: "id", title: e.participant_id }, shortId(e.participant_id))],
    ["Condition", e.condition],
    ["Trial", `${e.trial_index}${e.practice ? " (practice)" : ""}${e.attempt ? `, attempt ${e.attempt}` : ""}`],
    ["Map", e.map_name ?? e.map?.name],
    ["True goal", String((e.goal ?? 0) + 1)],
    ["Model", e.model_version === null || e.model_version === undefined ? "none" : `v${e.model_version}`],
    ["Outcome", e.outcome],
    ["Keys", String(e.n_steps)],
    ["User cost", num(e.user_cost, 2)],
    ["Time", num(e.total_time, 1)],
    ["Switches", String(e.n_switches)],
    ["Fights", String(e.n_fights)],
    ["Typed ahead", typedAheadText()],
    ["Started", when(e.started_at)],
  ];
  document.getElementById("replay-facts").replaceChildren(
    ...facts.map(([k, v]) => el("div", {}, el("dt", {}, k), el("dd", {}, v ?? "\u2013"))),
  );
}

// --- what was on the screen --------------------------------------------------------

/** "3 of 11 keys after the first" (which cannot be), or "not said" when the page said
 * nothing of its screen: the share the participants page shows. */
function typedAheadText() {
  const known = steps.filter((s) => s.seq >= 1 && s.typed_ahead !== null && s.typed_ahead !== undefined);
  if (!known.length) return "not said";
  return `${known.filter((s) => s.typed_ahead).length} of ${known.length} keys after the first`;
}

/** What the worker had on the screen when key `s` was pressed, in words. */
function seenText(s) {
  if (s.seen === null || s.seen === undefined) return "\u2013 (not said)";
  const what = s.seen < 0 ? "the trial's start" : `step ${s.seen + 1}`;
  const since = s.since_shown_ms;
  if (s.typed_ahead) {
    const early = since === null || since === undefined ? "" : ` (${num(-since, 0)} ms before`;
    return `${what}: typed ahead of step ${s.seq}${early ? `${early} it was drawn)` : ""}`;
  }
  const after = since === null || since === undefined ? "" : `, ${num(since, 0)} ms after it was drawn`;
  return `${what}${after}`;
}

function stripClass(s) {
  if (s.typed_ahead === null || s.typed_ahead === undefined) return "key-mark unknown";
  return s.typed_ahead ? "key-mark ahead" : "key-mark";
}

function renderStrip() {
  const strip = document.getElementById("key-strip");
  strip.replaceChildren(
    ...steps.map((s, i) =>
      el("button", {
        type: "button",
        class: stripClass(s),
        title: `step ${i + 1}: ${named(KEYS, s.key)}${s.typed_ahead ? ", typed ahead" : ""}`,
        "aria-label": `step ${i + 1}${s.typed_ahead ? ", typed ahead" : ""}`,
        dataset: { step: String(i + 1), ahead: s.typed_ahead ? "1" : "0" },
        onclick: () => {
          setPlaying(false);
          goTo(i + 1);
        },
      }),
    ),
  );
}

function renderScreen(s) {
  const ahead = document.getElementById("step-ahead");
  ahead.hidden = !(s && s.typed_ahead);
  root.dataset.typedAhead = s && s.typed_ahead !== null && s.typed_ahead !== undefined ? (s.typed_ahead ? "1" : "0") : "";
  for (const mark of document.querySelectorAll("#key-strip .key-mark")) {
    mark.classList.toggle("current", s !== null && mark.dataset.step === String(frame));
  }
  if (!s) {
    for (const id of ["step-seen", "step-rtt", "step-queued"]) setText(id, "\u2013");
    return;
  }
  setText("step-seen", seenText(s));
  setText("step-rtt", s.rtt_ms === null || s.rtt_ms === undefined ? "\u2013" : `${num(s.rtt_ms, 0)} ms`);
  setText("step-queued", s.queued === null || s.queued === undefined ? "\u2013" : String(s.queued));
}

function renderBelief(belief, note) {
  const goals = episode.map.goals;
  const values = belief ?? goals.map(() => 1 / goals.length);
  const box = document.getElementById("belief");
  box.replaceChildren(
    ...goals.map((_, g) => {
      const v = values[g] ?? 0;
      const mine = g === episode.goal;
      return el(
        "div",
        { class: `bar${mine ? " true-goal" : ""}`, dataset: { goal: String(g) } },
        el("span", { class: "bar-label" }, `goal ${g + 1}${mine ? " \u2605" : ""}`),
        el("span", { class: "bar-track" }, el("span", { class: "bar-fill", style: `width: ${(100 * v).toFixed(1)}%; display: block` })),
        el("span", { class: "num" }, v.toFixed(3)),
      );
    }),
  );
  box.dataset.values = JSON.stringify(values.map((v) => Number(v.toFixed(4))));
  setText("belief-note", note);
}

function renderStep() {
  const n = steps.length;
  root.dataset.step = String(frame);
  slider.value = String(frame);
  if (frame === 0) {
    setText("step-title", `Start (step 0 of ${n})`);
    for (const id of ["step-key", "step-effect", "step-choice", "step-qkeep", "step-qswitch", "step-cost", "step-decision"]) {
      setText(id, "\u2013");
    }
    const p = steps.length ? steps[0].before : episode.map.start;
    setText("step-pose", `(${p[0]}, ${p[1]}) ${modeName(p[2])}`);
    root.dataset.key = "";
    root.dataset.choice = "";
    renderBelief(null, "Before the first key: the belief starts uniform.");
    renderScreen(null);
    return;
  }
  const s = steps[frame - 1];
  const key = named(KEYS, s.key);
  const effect = named(EFFECTS, s.effect);
  const action = named(ACTIONS, s.action);
  setText("step-title", `Step ${frame} of ${n}`);
  setText("step-key", KEY_LABEL[key] ?? key);
  setText("step-effect", EFFECT_LABEL[effect] ?? effect);
  const choice = document.getElementById("step-choice");
  choice.textContent = action === "switch" ? `switch to ${modeName(s.after[2])}` : "keep";
  choice.className = action === "switch" ? "choice-switch" : "";
  setText("step-qkeep", s.q_keep === null || s.q_keep === undefined ? "\u2013 (not compared)" : num(s.q_keep, 3));
  setText("step-qswitch", s.q_switch === null || s.q_switch === undefined ? "\u2013 (not compared)" : num(s.q_switch, 3));
  setText("step-cost", `${num(s.cost, 2)} / ${num(s.time, 1)}`);
  setText("step-pose", `(${s.after[0]}, ${s.after[1]}) ${modeName(s.after[2])}`);
  setText("step-decision", s.decision_us === null || s.decision_us === undefined ? "\u2013" : `${num(s.decision_us, 0)} \u00b5s`);
  root.dataset.key = key;
  root.dataset.choice = action;
  renderBelief(s.belief, `After key ${frame} (seq ${s.seq}).`);
  renderScreen(s);
}

// --- drawing and animation -------------------------------------------------------

function drawStill() {
  const s = frame > 0 ? steps[frame - 1] : null;
  const effect = s ? named(EFFECTS, s.effect) : "";
  board.draw(poseAt(frame), {
    trail: trail(frame),
    flash: s !== null && named(ACTIONS, s.action) === "switch",
    blocked: effect === "blocked" || effect === "wrong_axis",
  });
}

/** The replay's clock for the step animating: ms since it began, at the chosen speed. */
function animClock() {
  return (performance.now() - anim.since) * anim.speed;
}

function tick() {
  if (!anim) return;
  const t = animClock();
  const { plan } = anim;
  // over when the robot rests and a blocked move's shake and the switch's halo are done
  if (t >= Math.max(plan.end, plan.shakeUntil, plan.flashUntil)) {
    anim = null;
    root.dataset.animating = "0";
    drawStill();
    if (playing) nextTimer = setTimeout(advance, PAUSE_MS / speed());
    return;
  }
  board.draw(plannedPose(plan, t), {
    trail: trail(frame - 1),
    t,
    shakeUntil: plan.shakeUntil,
    flashUntil: plan.flashUntil,
  });
  requestAnimationFrame(tick);
}

function stopAnimation() {
  anim = null;
  root.dataset.animating = "0";
  clearTimeout(nextTimer);
  nextTimer = null;
}

/** Show frame `f`; animate it when it is the step after the one shown. */
function goTo(f, animate = false) {
  f = Math.max(0, Math.min(steps.length, f));
  const forward = f === frame + 1;
  stopAnimation();
  frame = f;
  renderStep();
  if (!(animate && forward)) {
    drawStill();
    if (playing && frame >= steps.length) setPlaying(false);
    return;
  }
  const s = steps[f - 1];
  // the step as the game's `step` frame had it: the pose after it, its effect and action
  const frameOf = {
    effect: named(EFFECTS, s.effect),
    action: named(ACTIONS, s.action),
    x: s.after[0],
    y: s.after[1],
    mode: s.after[2],
  };
  anim = {
    plan: planStep(poseOf(s.before), s.before[2], frameOf, board.rows, 0),
    since: performance.now(),
    speed: speed(),
  };
  root.dataset.animating = "1";
  requestAnimationFrame(tick);
}

function advance() {
  if (frame >= steps.length) {
    setPlaying(false);
    return;
  }
  goTo(frame + 1, true);
  if (frame >= steps.length && !anim) setPlaying(false);
}

function setPlaying(on) {
  playing = on && steps.length > 0;
  root.dataset.playing = playing ? "1" : "0";
  playButton.textContent = playing ? "Pause" : "Play";
  if (!playing) {
    clearTimeout(nextTimer);
    nextTimer = null;
  }
}

function togglePlay() {
  if (playing) {
    setPlaying(false);
    return;
  }
  if (frame >= steps.length) goTo(0);
  setPlaying(true);
  if (!anim) advance();
}

// --- input -----------------------------------------------------------------------

function onKey(ev) {
  if (ev.altKey || ev.ctrlKey || ev.metaKey || !board) return;
  const tag = ev.target?.tagName;
  // the slider and the speed menu handle their own arrows, Home and End
  if (tag === "INPUT" || tag === "SELECT" || tag === "TEXTAREA") return;
  const k = ev.key;
  if (k === " " || k === "Spacebar" || ev.code === "Space") togglePlay();
  else if (k === "ArrowRight") {
    setPlaying(false);
    goTo(frame + 1, true);
  } else if (k === "ArrowLeft") {
    setPlaying(false);
    goTo(frame - 1);
  } else if (k === "Home") {
    setPlaying(false);
    goTo(0);
  } else if (k === "End") {
    setPlaying(false);
    goTo(steps.length);
  } else return;
  ev.preventDefault();
}

function button(id, action) {
  document.getElementById(id).addEventListener("click", () => {
    action();
    canvas.focus({ preventScroll: true }); // keys go to the replay, not the button
  });
}

async function start() {
  const id = root.dataset.episode;
  try {
    episode = await getJSON(`/admin/api/episodes/${encodeURIComponent(id)}`);
  } catch (err) {
    showError("replay-error", err);
    root.hidden = true;
    return;
  }
  steps = episode.steps ?? [];
  renderFacts();
  renderStrip();
  board = new Board(canvas, episode.map, episode.goal);
  slider.max = String(steps.length);
  slider.disabled = steps.length === 0;
  button("btn-first", () => {
    setPlaying(false);
    goTo(0);
  });
  button("btn-back", () => {
    setPlaying(false);
    goTo(frame - 1);
  });
  button("btn-play", togglePlay);
  button("btn-forward", () => {
    setPlaying(false);
    goTo(frame + 1, true);
  });
  button("btn-last", () => {
    setPlaying(false);
    goTo(steps.length);
  });
  slider.addEventListener("input", () => {
    setPlaying(false);
    goTo(Number(slider.value));
  });
  window.addEventListener("keydown", onKey);
  window.addEventListener("resize", () => {
    board.resize();
    if (!anim) drawStill();
  });
  goTo(0);
  root.dataset.ready = "1";
  canvas.focus({ preventScroll: true });
}

start();
