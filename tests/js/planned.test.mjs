// Planned steps on the page (static/game/keys.js; docs/protocol.md, "Planned steps"): a
// key the plan covers is drawn the moment it is pressed, keys go while the page draws (at
// most MAX_IN_FLIGHT unanswered), and the server's step of a drawn key is `again`.
// Run: node --test tests/js/

import assert from "node:assert/strict";
import { test } from "node:test";

import { KeyQueue, MAX_IN_FLIGHT, predictStep } from "../../static/game/keys.js";

// a 5x3 room: a wall at (2, 0), the goal at (4, 2)
const MAP = { name: "room", rows: ["; a comment", "..#..", ".....", "....1"], width: 5, height: 3, goals: [[4, 2]] };

function state(t = 0, extra = {}) {
  return { type: "state", episode: "E1", t, x: 1, y: 1, mode: "H", done: false, acked: t - 1, map: MAP, goal: 0, ...extra };
}

function harness() {
  const sent = [];
  const keys = new KeyQueue({ send: (f) => sent.push(f), now: () => 100, linked: () => true });
  return { keys, sent };
}

test("predictStep: the server's dynamics, the planned switch, done at the goal", () => {
  const v = state();
  assert.deepEqual(predictStep(v, "right", "keep", "E1", 0), {
    type: "step", episode: "E1", seq: 0, effect: "moved", action: "keep", x: 2, y: 1, mode: "H", done: false, reached: false,
  });
  assert.equal(predictStep(v, "up", "keep", "E1", 0), null, "along the wrong axis");
  assert.equal(predictStep({ ...v, x: 0 }, "left", "keep", "E1", 0), null, "off the grid");
  assert.equal(predictStep({ ...v, x: 2, y: 1, mode: "V" }, "up", "keep", "E1", 0), null, "into the wall");
  const turned = predictStep(v, "rotate", "keep", "E1", 0);
  assert.equal(turned.effect, "rotated");
  assert.equal(turned.mode, "V");
  assert.equal(predictStep(v, "right", "switch", "E1", 0).mode, "V", "the switch after the move");
  const last = predictStep({ ...v, x: 3, y: 2 }, "right", "keep", "E1", 0);
  assert.equal(last.done, true);
  assert.equal(last.reached, true);
});

test("a planned key is drawn at its press and goes while the page draws", () => {
  const h = harness();
  h.keys.onState(state(0, { plan: { left: "keep", right: "switch", rotate: "keep" } }));
  h.keys.viewBusy = true; // the page is drawing: without plans the key would wait
  assert.deepEqual(h.keys.decide(false), ["sent", null]);
  h.keys.take("sent", "right");
  assert.equal(h.sent.length, 1);
  const [drawn] = h.keys.predictNext();
  assert.equal(drawn.seq, 0);
  assert.equal(drawn.action, "switch");
  assert.deepEqual([drawn.x, drawn.mode], [2, "V"]);
  assert.deepEqual([h.keys.view.x, h.keys.view.mode, h.keys.shown], [2, "V", 0]);
  assert.deepEqual(h.keys.predictNext(), [], "nothing more until the next plan");
  // the next key is sent but waits for its plan, which comes with step 0
  h.keys.take("sent", "down");
  assert.deepEqual(h.keys.predictNext(), []);
  const step0 = { ...drawn, plan: { up: "keep", down: "keep", rotate: "switch" } };
  assert.equal(h.keys.onStep(step0), "again", "already on the screen");
  const [next] = h.keys.predictNext();
  assert.deepEqual([next.seq, next.effect, next.y], [1, "moved", 2]);
});

test("a step the server applied otherwise is shown instead, and later guesses dropped", () => {
  const h = harness();
  h.keys.onState(state(0, { plan: { left: "keep", right: "keep", rotate: "keep" } }));
  h.keys.take("sent", "right");
  const [drawn] = h.keys.predictNext();
  assert.equal(h.keys.onStep({ ...drawn, action: "switch", mode: "V" }), "new");
  assert.equal(h.keys.view.mode, "V");
  assert.equal(h.keys.predicted.size, 0);
});

test("a key the plan does not cover waits for its own step; at most MAX_IN_FLIGHT go", () => {
  const h = harness();
  h.keys.onState(state(0, { plan: { left: "keep", right: "keep", rotate: "keep" } }));
  h.keys.take("sent", "up"); // along the wrong axis: not in the plan
  assert.deepEqual(h.keys.predictNext(), []);
  for (let i = 1; i < MAX_IN_FLIGHT; i += 1) h.keys.take(h.keys.decide(false)[0], "right");
  assert.equal(h.sent.length, MAX_IN_FLIGHT);
  assert.deepEqual(h.keys.decide(false), ["queued", "moving"], "the next one waits");
  const shake = { type: "step", episode: "E1", seq: 0, effect: "wrong_axis", action: "keep", x: 1, y: 1, mode: "H", done: false, reached: false, plan: { left: "keep", right: "keep", rotate: "keep" } };
  assert.equal(h.keys.onStep(shake), "new", "drawn when it comes");
  const [next] = h.keys.predictNext();
  assert.deepEqual([next.seq, next.x], [1, 2], "the key after it, from the plan it brought");
});

test("without plans nothing is predicted and one key is in flight", () => {
  const h = harness();
  h.keys.onState(state(0));
  h.keys.take("sent", "right");
  assert.deepEqual(h.keys.predictNext(), []);
  assert.deepEqual(h.keys.decide(false), ["queued", "moving"]);
});
