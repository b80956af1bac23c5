// The input log alone (static/game/inputlog.js): numbering per episode, `inputs` frames
// of consecutive keydowns within the server's limit, re-sends until `logged`, and what
// is kept over a reload, with a recorded `send` and no socket (protocol.test.mjs tests
// it wired to the link and the keys).
// Run: node --test tests/js/

import assert from "node:assert/strict";
import { test } from "node:test";

import {
  InputLog,
  LOG_BATCH_MS,
  LOG_EPISODES,
  LOG_FRAME_KEYS,
  LOG_KEPT,
  LOG_MAX_N,
  LOG_RESEND_MS,
  MAX_EARLY,
  PRESS_RESERVE,
} from "../../static/game/inputlog.js";

function harness(saved) {
  const clock = { t: 0 };
  const sent = [];
  const kept = [];
  const warnings = [];
  const log = new InputLog({
    send: (frame) => sent.push(frame),
    now: () => clock.t,
    save: (k) => kept.push(k),
    warn: (text) => warnings.push(text),
    saved,
  });
  const press = (episode, key = "up") => log.record(episode, key, false, "sent", null, 7);
  return { log, clock, sent, kept, warnings, press, frames: () => sent.map((f) => [f.episode, f.first, f.keys.length]) };
}

test("keydowns are numbered per episode, and the batch is due LOG_BATCH_MS after the first", () => {
  const h = harness();
  assert.equal(h.press("E1"), 0);
  h.clock.t = 300;
  assert.equal(h.press("E1"), 1);
  assert.equal(h.press("E2"), 0);
  assert.equal(h.log.dueAt, LOG_BATCH_MS, "a later keydown does not push the batch back");
  assert.deepEqual(h.sent, [], "nothing before the batch is due");
  h.clock.t = LOG_BATCH_MS;
  h.log.flush(true);
  assert.deepEqual(h.frames(), [
    ["E1", 0, 2],
    ["E2", 0, 1],
  ]);
  assert.deepEqual(h.sent[0].keys[0], { key: "up", client_ms: 7, repeat: false, outcome: "sent", reason: null });
});

test("one frame holds at most LOG_FRAME_KEYS consecutive keydowns of one episode", () => {
  const h = harness();
  for (let i = 0; i < LOG_FRAME_KEYS + 8; i++) h.press("E1");
  h.log.entries.splice(3, 1); // logged already: keydown 3 is not in the run
  h.log.flush(true, true);
  assert.deepEqual(h.frames(), [
    ["E1", 0, 3],
    ["E1", 4, LOG_FRAME_KEYS],
    ["E1", 4 + LOG_FRAME_KEYS, 4],
  ]);
});

test("a frame not `logged` goes again after LOG_RESEND_MS; `logged` ends that", () => {
  const h = harness();
  h.press("E1");
  h.press("E1");
  h.log.flush(true, true);
  assert.equal(h.log.dueAt, LOG_RESEND_MS);
  h.clock.t = LOG_RESEND_MS;
  h.log.flush(true);
  assert.deepEqual(h.frames(), [
    ["E1", 0, 2],
    ["E1", 0, 2],
  ]);
  h.log.onLogged({ type: "logged", episode: "E1", first: 0, last: 0 }, true);
  assert.deepEqual(h.log.entries.map((e) => e.n), [1], "a part logged: the rest stays");
  h.log.onLogged({ type: "logged", episode: "E2", first: 0, last: 5 }, true);
  h.log.onLogged({ type: "logged", episode: "E1", first: "1" }, true);
  assert.equal(h.log.entries.length, 1, "another episode's or a malformed `logged` changes nothing");
  h.log.onLogged({ type: "logged", episode: "E1", first: 1, last: 1 }, true);
  assert.deepEqual(h.log.entries, []);
  assert.equal(h.log.dueAt, null, "nothing left to send");
});

test("with no socket nothing is sent, and it is due at once when one is back", () => {
  const h = harness();
  h.press("E1");
  h.log.flush(false, true);
  assert.deepEqual(h.sent, []);
  assert.equal(h.log.dueAt, 0);
  h.log.resendAll(true);
  assert.deepEqual(h.frames(), [["E1", 0, 1]]);
  h.log.resendAll(true);
  assert.equal(h.sent.length, 2, "resendAll sends even what went moments ago");
});

test("what a reload keeps: saved after each change, restored without broken entries", () => {
  const h = harness();
  h.press("E1", "left");
  h.press("E1", "right");
  h.log.onLogged({ type: "logged", episode: "E1", first: 0, last: 0 }, false);
  const kept = h.kept.at(-1);
  assert.deepEqual(kept.counts, { E1: 2 });
  assert.deepEqual(kept.entries, [
    { episode: "E1", n: 1, key: "right", client_ms: 7, repeat: false, outcome: "sent", reason: null },
  ]);
  const again = harness({ entries: [...kept.entries, null, { n: 5 }], counts: { ...kept.counts, bad: "x" } });
  assert.deepEqual(again.log.entries.map((e) => [e.episode, e.n, e.sentAt]), [["E1", 1, null]]);
  assert.deepEqual([...again.log.counts], [["E1", 2]]);
  assert.equal(again.log.dueAt, 0, "sent as soon as a socket has its state");
  assert.equal(again.press("E1"), 2);
  assert.equal(harness({}).log.dueAt, null);
});

test("countFrom() raises an episode's numbers to the server's count, never lowers them", () => {
  const h = harness();
  h.log.countFrom("E1", 5);
  assert.equal(h.press("E1"), 5);
  h.log.countFrom("E1", 2);
  assert.equal(h.press("E1"), 6);
});

test("no keydown is numbered PRESS_RESERVE past what the server confirmed", () => {
  const h = harness();
  h.log.countFrom("E1", 40); // the state after a hello: confirmed
  for (let i = 0; i < PRESS_RESERVE; i++) assert.equal(h.press("E1"), 40 + i);
  assert.equal(h.press("E1"), null, "the next page may start at 40 + PRESS_RESERVE");
  assert.equal(h.press("E1"), null);
  assert.equal(h.warnings.length, 1, "said once");
  assert.equal(h.log.entries.at(-1).n, 40 + PRESS_RESERVE - 1);
  // a `logged` confirms more: the numbers go on where they stopped, without a gap
  h.log.onLogged({ type: "logged", episode: "E1", first: 40, last: 539 }, true);
  assert.equal(h.press("E1"), 40 + PRESS_RESERVE);
  // a state after a failed write counts what the server received, and confirms nothing
  h.log.countFrom("E2", 10, false);
  assert.equal(h.press("E2"), 10);
  for (let i = 1; i < PRESS_RESERVE - 10; i++) h.press("E2");
  assert.equal(h.press("E2"), null, "the reserve counts from the last number confirmed (0)");
});

test("keydowns before any episode wait (at most MAX_EARLY) and join the first one", () => {
  const h = harness();
  for (let i = 0; i < MAX_EARLY + 5; i++) assert.equal(h.log.record(null, "up", false, "ignored", "not_started", i), null);
  assert.deepEqual(h.log.entries, []);
  h.log.adopt("E1");
  assert.equal(h.log.entries.length, MAX_EARLY);
  assert.deepEqual(h.log.entries.slice(0, 2).map((e) => [e.episode, e.n, e.client_ms]), [
    ["E1", 0, 0],
    ["E1", 1, 1],
  ]);
  h.log.adopt("E2");
  assert.equal(h.log.entries.length, MAX_EARLY, "adopted once");
});

test("the bounds: LOG_KEPT entries, LOG_EPISODES counts, numbers below LOG_MAX_N", () => {
  const h = harness();
  for (let i = 0; i < LOG_KEPT + 2; i++) {
    h.log.confirm("E1", i); // (the server confirmed them: PRESS_RESERVE never bites)
    h.press("E1");
  }
  assert.equal(h.log.entries.length, LOG_KEPT);
  assert.equal(h.log.entries[0].n, 2, "the oldest dropped");
  assert.equal(h.warnings.length, 2);
  for (let e = 0; e < LOG_EPISODES; e++) h.press(`F${e}`);
  assert.equal(h.log.counts.size, LOG_EPISODES);
  assert.equal(h.log.counts.has("E1"), false, "the least recent episode's count is forgotten");
  h.log.countFrom("G", LOG_MAX_N - 1);
  assert.equal(h.press("G"), LOG_MAX_N - 1);
  const before = h.log.entries.length;
  assert.equal(h.press("G"), null, "beyond what the server stores");
  assert.equal(h.log.entries.length, before);
});

test("a keydown's seen goes in the frame; unknown, it is left out", () => {
  const h = harness();
  h.log.record("E1", "up", false, "queued", "moving", 7, -1);
  h.log.record("E1", "up", false, "ignored", "trial_over", 8, null);
  h.log.flush(true, true);
  assert.equal(h.sent[0].keys[0].seen, -1);
  assert.equal("seen" in h.sent[0].keys[1], false);
});

test("the last step's `shown` rides on the episode's frames until one is logged", () => {
  const h = harness();
  h.press("E1");
  h.press("E1");
  const shown = { seq: 1, client_ms: 123.5, rtt_ms: 150 };
  h.log.carryShown("E1", shown);
  h.press("E2");
  h.log.flush(true, true);
  assert.deepEqual(
    h.sent.map((f) => [f.episode, f.shown]),
    [
      ["E1", shown],
      ["E2", undefined],
    ],
  );
  h.log.onLogged({ type: "logged", episode: "E2", first: 0, last: 0 }, true);
  h.clock.t = LOG_RESEND_MS;
  h.log.flush(true);
  assert.deepEqual(h.sent.at(-1).shown, shown, "re-sent, still carrying it");
  h.log.onLogged({ type: "logged", episode: "E1", first: 0, last: 1 }, true);
  assert.equal(h.log.finals.size, 0, "stored: carried no more");
});

test("when every keydown of the episode was logged, its last one goes again to carry `shown`", () => {
  const h = harness();
  h.press("E1");
  h.press("E1", "down");
  h.log.flush(true, true);
  h.log.onLogged({ type: "logged", episode: "E1", first: 0, last: 1 }, true);
  assert.equal(h.log.entries.length, 0);
  h.log.carryShown("E1", { seq: 4, client_ms: 99, rtt_ms: null });
  assert.equal(h.log.dueAt, h.clock.t + LOG_BATCH_MS, "with the next batch");
  h.clock.t += LOG_BATCH_MS;
  h.log.flush(true);
  const frame = h.sent.at(-1);
  assert.deepEqual([frame.episode, frame.first, frame.keys.map((k) => k.key)], ["E1", 1, ["down"]]);
  assert.deepEqual(frame.shown, { seq: 4, client_ms: 99, rtt_ms: null });
  assert.equal(h.kept.at(-1).entries.length, 1, "kept over a reload like any keydown");
  // an episode this page never logged a keydown of: nothing can carry it
  h.log.carryShown("E9", { seq: 0, client_ms: 1, rtt_ms: null });
  assert.equal(h.log.entries.filter((e) => e.episode === "E9").length, 0);
});

test("keydowns already on their way when `shown` is known: once logged, the last goes again", () => {
  const h = harness();
  h.press("E1");
  h.press("E1");
  h.log.flush(true, true); // sent (a new connection's state, say) before the last step drew
  h.log.carryShown("E1", { seq: 1, client_ms: 50, rtt_ms: 140 });
  assert.equal(h.sent.length, 1, "nothing new yet: the frame on its way may still carry it");
  h.log.onLogged({ type: "logged", episode: "E1", first: 0, last: 1 }, true);
  h.clock.t += LOG_BATCH_MS;
  h.log.flush(true);
  assert.equal(h.sent.length, 2);
  assert.deepEqual([h.sent[1].first, h.sent[1].shown], [1, { seq: 1, client_ms: 50, rtt_ms: 140 }]);
  h.log.onLogged({ type: "logged", episode: "E1", first: 1, last: 1 }, true);
  assert.equal(h.log.finals.size, 0);
  assert.equal(h.log.entries.length, 0);
});

test("displays no key frame carried go in `drawn` until logged, each once, beside `shown`", () => {
  const h = harness();
  h.press("E1");
  h.press("E1", "down");
  h.log.flush(true, true); // on their way before the steps were drawn
  const a = { seq: 0, client_ms: 10, rtt_ms: 150 };
  const b = { seq: 1, client_ms: 60, rtt_ms: null };
  h.log.carryDrawn("E1", a);
  h.log.carryDrawn("E1", a); // told twice: carried once
  assert.equal(h.sent.length, 1, "the frame on its way may still carry them");
  h.log.onLogged({ type: "logged", episode: "E1", first: 0, last: 1 }, true);
  h.log.carryDrawn("E1", b);
  h.clock.t += LOG_BATCH_MS;
  h.log.flush(true);
  assert.deepEqual(h.sent.at(-1).drawn, [a, b], "the last keydown again, carrying both");
  h.log.carryShown("E1", { seq: 2, client_ms: 90, rtt_ms: 151 });
  h.log.onLogged({ type: "logged", episode: "E1", first: 1, last: 1 }, true);
  assert.equal(h.log.lates.size, 0, "stored: carried no more");
  h.clock.t += LOG_BATCH_MS;
  h.log.flush(true);
  const last = h.sent.at(-1);
  assert.deepEqual([last.shown?.seq, last.drawn], [2, undefined]);
});
