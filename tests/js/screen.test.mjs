// What was on the screen (static/game/screen.js), alone: the last step drawn per
// episode, when each step's result finished drawing, the keys' round trips, and the
// facts a key frame and an `inputs` frame carry.
// Run: node --test tests/js/

import assert from "node:assert/strict";
import { test } from "node:test";

import { MAX_RTT_MS, ScreenRecord } from "../../static/game/screen.js";

test("seen: the highest step drawn of each episode; null before anything was drawn", () => {
  const s = new ScreenRecord();
  assert.equal(s.seen("E1"), null);
  s.drawn("E1", -1, 1000);
  assert.equal(s.seen("E1"), -1, "only the trial's start");
  s.drawn("E1", 0, 1200);
  s.drawn("E1", 1, 1400);
  s.drawn("E1", 0, 1500); // late and out of order: never moves seen back
  assert.equal(s.seen("E1"), 1);
  assert.equal(s.shownMs("E1", 0), 1200, "the first drawing counts");
  s.drawn("E2", 4, 2000); // a reload's state drawn as it is: its t - 1
  assert.equal(s.seen("E2"), 4);
  assert.equal(s.seen("E1"), 1, "episodes apart");
  s.drawn("E1", 2.5, 9);
  s.drawn("E1", -2, 9);
  s.drawn(null, 3, 9);
  assert.equal(s.seen("E1"), 1, "not a step: ignored");
});

test("a key's facts: step seq - 1's display and key seq - 1's round trip", () => {
  const s = new ScreenRecord();
  s.drawn("E1", -1, 1000);
  assert.deepEqual(s.keyFacts("E1", 0), { shown_ms: 1000, rtt_ms: null });
  s.answered("E1", 0, 151.5);
  s.answered("E1", 0, 999); // a re-sent key's step again: the first round trip stays
  s.drawn("E1", 0, 1300);
  assert.deepEqual(s.keyFacts("E1", 1), { shown_ms: 1300, rtt_ms: 151.5 });
  assert.deepEqual(s.keyFacts("E1", 5), { shown_ms: null, rtt_ms: null }, "not drawn yet");
  s.answered("E1", 1, MAX_RTT_MS + 1);
  assert.equal(s.rttMs("E1", 1), null, "beyond what the server takes: left out");
  assert.deepEqual(s.shownOf("E1", 0), { seq: 0, client_ms: 1300, rtt_ms: 151.5 });
  assert.equal(s.shownOf("E1", 7), null);
});

test("the record stays small: recent steps and episodes only", () => {
  const s = new ScreenRecord();
  for (let i = 0; i < 100; i++) {
    s.drawn("E1", i, i);
    s.answered("E1", i, i);
  }
  assert.ok(s.episodes.get("E1").shown.size <= 8 && s.episodes.get("E1").rtt.size <= 8);
  assert.equal(s.shownMs("E1", 99), 99);
  for (let e = 0; e < 10; e++) s.drawn(`X${e}`, 0, e);
  assert.ok(s.episodes.size <= 4);
  assert.equal(s.seen("X9"), 0);
});
