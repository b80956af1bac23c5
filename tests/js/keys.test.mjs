// The key queue alone (static/game/keys.js): numbering, the order and spacing of sends,
// what a state, a step and an ack do to the pending keys, and the key policy, with a
// recorded `send` and a `linked` switch instead of a link (protocol.test.mjs tests them
// wired together).
// Run: node --test tests/js/

import assert from "node:assert/strict";
import { test } from "node:test";

import { KEY_GAP_MS, KeyQueue, MAX_QUEUED_KEYS, TOO_FAST_RESEND_MS } from "../../static/game/keys.js";

function state(episode, t = 0, extra = {}) {
  return { type: "state", episode, t, x: t, y: 0, mode: "H", done: false, acked: t - 1, ...extra };
}

function harness(options = {}) {
  const clock = { t: 100 };
  const sent = [];
  const line = { up: options.linked ?? true, problem: false };
  const keys = new KeyQueue({
    send: (frame) => sent.push(frame),
    now: () => clock.t,
    wallMs: () => 9000 + clock.t,
    linked: () => line.up,
    held: () => line.problem,
    episode: options.episode,
    lastAck: options.lastAck,
    minKeyIntervalMs: options.minKeyIntervalMs,
  });
  return { keys, clock, sent, line, seqs: () => sent.map((f) => f.seq) };
}

test("a page reloaded on an episode starts from its last ack; a first visit from -1", () => {
  assert.equal(harness({ episode: "E1", lastAck: 4 }).keys.acked, 4);
  assert.equal(harness({ lastAck: 4 }).keys.acked, -1, "no episode: no ack of it");
});

test("keys are numbered from the state's t and carry the episode, press and client_ms", () => {
  const h = harness();
  h.keys.onState(state("E1", 5));
  assert.deepEqual(h.keys.decide(false), ["sent", null]);
  h.keys.take("sent", "up", 12);
  assert.deepEqual(h.sent, [{ type: "key", episode: "E1", seq: 5, key: "up", client_ms: 9100, press: 12 }]);
  h.keys.take("sent", "down", null);
  assert.equal("press" in h.sent.at(-1), false, "a keydown the log could not number");
});

test("nothing goes out while not linked; once linked, flush() sends in seq order", () => {
  const h = harness({ linked: false });
  h.keys.onState(state("E1", 0));
  h.keys.pressNow("left");
  h.keys.pressNow("right");
  assert.deepEqual(h.sent, []);
  assert.deepEqual(h.keys.dueTimes(), [100, 100 + KEY_GAP_MS]);
  h.line.up = true;
  h.keys.flush();
  assert.deepEqual(h.seqs(), [0], "the second is due KEY_GAP_MS later");
  h.clock.t += KEY_GAP_MS;
  h.keys.flush();
  assert.deepEqual(h.seqs(), [0, 1]);
  assert.deepEqual(h.keys.dueTimes(), []);
});

test("a key scheduled later holds back the ones after it: no key overtakes another", () => {
  const h = harness();
  h.keys.onState(state("E1", 0));
  h.keys.pressNow("left");
  h.keys.schedule(0, h.clock.t + 500); // refused as too fast: again in 500 ms
  h.keys.pressNow("right");
  assert.deepEqual(h.seqs(), [0], "key 1 waits for key 0's re-send");
  assert.deepEqual(h.keys.dueTimes(), [600, 600 + KEY_GAP_MS]);
  h.clock.t = 600 + KEY_GAP_MS;
  h.keys.flush();
  assert.deepEqual(h.seqs(), [0, 0, 1]);
});

test("while resync waits for a state, nothing is sent or due, and the state ends it", () => {
  const h = harness();
  h.keys.onState(state("E1", 0));
  h.keys.pressNow("left");
  h.keys.resync = true;
  h.keys.schedule(0, h.clock.t);
  assert.deepEqual(h.keys.dueTimes(), []);
  assert.equal(h.sent.length, 1);
  assert.deepEqual(h.keys.decide(false), ["queued", "offline"]);
  h.keys.onState(state("E1", 0));
  assert.equal(h.keys.resync, false);
  h.keys.resend();
  assert.deepEqual(h.seqs(), [0, 0]);
});

test("a state after a dropped key renumbers the rest from its acked", () => {
  const h = harness();
  h.keys.onState(state("E1", 0));
  for (const k of ["left", "right", "up"]) h.keys.pressNow(k);
  h.keys.drop(h.keys.findKey(1)); // refused for good
  const how = h.keys.onState(state("E1", 0));
  assert.deepEqual(h.keys.pending.map((k) => [k.seq, k.key]), [[0, "left"], [1, "up"]]);
  assert.equal(how.jump, true, "what was shown may not come back the same");
  assert.equal(h.keys.nextSeq, 2);
});

test("steps: another episode's is ignored, a re-sent key's is seen again, a new one moves the view", () => {
  const h = harness();
  h.keys.onState(state("E1", 0));
  h.keys.pressNow("right");
  const step = { type: "step", episode: "E1", seq: 0, x: 1, y: 0, mode: "H", done: false };
  assert.equal(h.keys.onStep({ ...step, episode: "E2" }), "other");
  assert.equal(h.keys.onStep({ ...step, seq: "0" }), "other");
  assert.equal(h.keys.inFlight(), true);
  assert.equal(h.keys.onStep(step), "new");
  assert.deepEqual([h.keys.view.x, h.keys.view.t], [1, 1]);
  assert.equal(h.keys.inFlight(), false);
  assert.equal(h.keys.onStep(step), "again");
});

test("the winning step drops the waiting keys; the trial's end ignores the next", () => {
  const h = harness();
  h.keys.onState(state("E1", 0));
  h.keys.pressNow("right");
  h.keys.take("queued", "right");
  h.keys.onStep({ type: "step", episode: "E1", seq: 0, x: 1, y: 0, mode: "H", done: true });
  assert.deepEqual(h.keys.queue, []);
  assert.deepEqual(h.keys.decide(false), ["ignored", "trial_over"]);
});

test("acks: of another episode drop its keys only; an old ack is no advance; no seq is no ack", () => {
  const h = harness();
  h.keys.onState(state("E1", 3));
  h.keys.pressNow("left");
  assert.equal(h.keys.onAck({ type: "ack", episode: "E1" }), null);
  assert.deepEqual(h.keys.onAck({ type: "ack", episode: "E0", seq: 9 }), { stored: false, advanced: false });
  assert.deepEqual(h.keys.onAck({ type: "ack", episode: "E1", seq: 1 }), { stored: false, advanced: false });
  assert.deepEqual(h.keys.onAck({ type: "ack", episode: "E1", seq: 3 }), { stored: true, advanced: true });
  assert.equal(h.keys.acked, 3);
});

test("the key policy: one in flight, MAX_QUEUED_KEYS waiting, repeats never wait", () => {
  const h = harness();
  assert.deepEqual(h.keys.decide(false), ["ignored", "not_started"]);
  h.keys.onState(state("E1", 0));
  h.keys.take("sent", "left");
  for (let i = 0; i < MAX_QUEUED_KEYS; i++) {
    assert.deepEqual(h.keys.decide(false), ["queued", "moving"]);
    h.keys.take("queued", "up");
  }
  assert.deepEqual(h.keys.decide(false), ["ignored", "queue_full"]);
  assert.deepEqual(h.keys.decide(true), ["ignored", "repeat"]);
  h.keys.queue = [];
  h.line.problem = true;
  assert.deepEqual(h.keys.decide(false), ["queued", "offline"], "the link is suspect");
  h.line.problem = false;
  h.line.up = false;
  assert.deepEqual(h.keys.decide(false), ["queued", "offline"]);
});

test("while Connection problem shows, the first key waits like the next ones, until it clears", () => {
  const h = harness();
  h.keys.onState(state("E1", 0));
  h.line.problem = true; // the socket is open, nothing is in flight: only the banner shows
  assert.equal(h.keys.ready(), false);
  const outcomes = [];
  for (const key of ["left", "right", "left"]) {
    const [outcome, reason] = h.keys.decide(false);
    outcomes.push([outcome, reason]);
    h.keys.take(outcome, key);
  }
  assert.deepEqual(outcomes, [
    ["queued", "offline"],
    ["queued", "offline"],
    ["queued", "offline"],
  ]);
  h.keys.pump();
  assert.deepEqual(h.sent, [], "nothing goes into a link the page believes dead");
  h.line.problem = false; // a frame came: the banner clears
  h.keys.pump();
  assert.deepEqual(h.sent.map((f) => f.key), ["left"], "then one at a time, in order");
});

test("pump() sends the waiting key once nothing is in flight and the page is not busy", () => {
  const h = harness();
  h.keys.onState(state("E1", 0));
  h.keys.take("sent", "left");
  h.keys.take("queued", "up", 1);
  h.keys.viewBusy = true;
  h.keys.onStep({ type: "step", episode: "E1", seq: 0, x: 1, y: 0, mode: "H", done: false });
  h.keys.pump();
  assert.deepEqual(h.seqs(), [0], "the page still animates");
  assert.equal(h.keys.ready(), false);
  h.keys.viewBusy = false;
  h.keys.pump();
  assert.deepEqual(h.sent.map((f) => [f.seq, f.key]), [[0, "left"], [1, "up"]]);
});

test("errors name keys of this episode only; the oldest unanswered is the rate limit's", () => {
  const h = harness();
  h.keys.onState(state("E1", 0));
  h.keys.pressNow("left");
  h.keys.pressNow("right");
  assert.equal(h.keys.keyOf({ episode: "E1", seq: 1 }).key, "right");
  assert.equal(h.keys.keyOf({ seq: 1 }).key, "right", "an error without an episode is this one's");
  assert.equal(h.keys.keyOf({ episode: "E0", seq: 1 }), undefined);
  assert.equal(h.keys.oldestUnanswered().seq, 0);
  assert.equal(h.keys.resendFrom(1), true);
  assert.equal(h.keys.resendFrom(7), false, "gone here: wait for a new state");
  assert.equal(h.keys.resync, true);
});

test("unschedule(): after a lost socket nothing is due until the next state", () => {
  const h = harness({ linked: false });
  h.keys.onState(state("E1", 0));
  h.keys.pressNow("left");
  h.keys.unschedule();
  assert.deepEqual(h.keys.dueTimes(), []);
  h.line.up = true;
  h.keys.onState(state("E1", 0));
  h.keys.resend();
  assert.deepEqual(h.seqs(), [0]);
});

test("the spacing follows the server's min_key_interval_ms, never below the defaults", () => {
  for (const [interval, gap, resend] of [
    [undefined, KEY_GAP_MS, TOO_FAST_RESEND_MS],
    [0, KEY_GAP_MS, TOO_FAST_RESEND_MS],
    [30, KEY_GAP_MS, TOO_FAST_RESEND_MS],
    [50, 60, 100],
  ]) {
    const h = harness({ minKeyIntervalMs: interval, linked: false });
    assert.deepEqual([h.keys.keyGapMs, h.keys.tooFastResendMs], [gap, resend], `interval ${interval}`);
    h.keys.onState(state("E1", 0));
    h.keys.pressNow("left");
    h.keys.pressNow("right");
    assert.deepEqual(h.keys.dueTimes(), [100, 100 + gap]);
  }
});

test("a key that waited in the queue carries the time it was pressed, not when it was sent", () => {
  const h = harness();
  h.keys.onState(state("E1", 0));
  h.keys.take("sent", "left", 0); // pressed at 100: wall 9100
  h.clock.t = 130;
  h.keys.take("queued", "up", 1); // pressed at 130 (wall 9130) while key 0 is in flight
  h.keys.viewBusy = true;
  h.keys.onStep({ type: "step", episode: "E1", seq: 0, x: 1, y: 0, mode: "H", done: false });
  h.clock.t = 420; // the animation ends: key 1 goes out now
  h.keys.viewBusy = false;
  h.keys.pump();
  assert.deepEqual(
    h.sent.map((f) => [f.seq, f.client_ms]),
    [
      [0, 9100],
      [1, 9130],
    ],
  );
  // a press time handed over with the decision wins over the queue's own clock
  h.keys.take("queued", "down", 2, { client_ms: 5555, seen: 0 });
  h.keys.onStep({ type: "step", episode: "E1", seq: 1, x: 1, y: 0, mode: "H", done: false });
  h.keys.pump();
  assert.equal(h.sent.at(-1).client_ms, 5555);
  assert.equal("seen" in h.sent.at(-1), false, "no screen record: no display facts");
});
