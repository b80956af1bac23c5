// The game client's protocol (static/game/protocol.js, the facade over link.js, keys.js
// and inputlog.js) against the rules of docs/protocol.md, with a fake clock and a
// recorded `send`: no browser, no server.
// Run: node --test tests/js/

import assert from "node:assert/strict";
import { test } from "node:test";

import { LOG_BATCH_MS, LOG_RESEND_MS } from "../../static/game/inputlog.js";
import { KEY_GAP_MS, MAX_QUEUED_KEYS, TOO_FAST_RESEND_MS } from "../../static/game/keys.js";
import { BACKOFF_MAX_MS, PING_QUIET_MS, STALL_MS, SUSPECT_MS } from "../../static/game/link.js";
import { GameProtocol } from "../../static/game/protocol.js";

const MAP = {
  name: "tiny",
  rows: ["S..1", ".#..", "...2"],
  width: 4,
  height: 3,
  goals: [
    [3, 0],
    [3, 2],
  ],
};

function state(episode, t = 0, extra = {}) {
  return {
    type: "state",
    finished: false,
    trials: 2,
    episode,
    trial: 0,
    practice: true,
    map: MAP,
    goal: 0,
    t,
    x: t,
    y: 0,
    mode: "H",
    done: false,
    acked: t - 1,
    ...extra,
  };
}

function step(episode, seq, extra = {}) {
  return {
    type: "step",
    episode,
    seq,
    effect: "moved",
    action: "keep",
    x: seq + 1,
    y: 0,
    mode: "H",
    done: false,
    reached: false,
    ...extra,
  };
}

/** A protocol client on a fake clock; `sent` holds every frame, `log` every hook call. */
function harness(options = {}) {
  const clock = { t: 1000 };
  const sent = [];
  const log = [];
  const record =
    (name) =>
    (...args) =>
      log.push([name, ...args]);
  const hooks = {};
  const names = [
    "open",
    "close",
    "state",
    "step",
    "ack",
    "link",
    "fatal",
    "warn",
    "rtt",
    "notice",
    "log",
  ];
  for (const name of names) hooks[name] = record(name);
  const p = new GameProtocol({
    token: "tok-123",
    send: (frame) => sent.push(frame),
    now: () => clock.t,
    wallMs: () => 1_700_000_000_000 + clock.t,
    random: options.random ?? (() => 1),
    episode: options.episode ?? null,
    lastAck: options.lastAck ?? -1,
    log: options.log,
    minKeyIntervalMs: options.minKeyIntervalMs,
    reload: options.reload ?? true,
    hooks,
  });
  const h = {
    p,
    clock,
    sent,
    log,
    /** Move the clock by `ms`, running every tick that falls due on the way. */
    advance(ms) {
      const end = clock.t + ms;
      for (let i = 0; i < 10000; i++) {
        const at = p.wakeAt();
        if (at === null || at > end) break;
        clock.t = Math.max(clock.t, at);
        p.tick();
      }
      clock.t = end;
    },
    recv(frame) {
      p.received(JSON.stringify(frame));
    },
    /** Frames of one type sent since `from`. */
    of(type, from = 0) {
      return sent.slice(from).filter((f) => f.type === type);
    },
    hooked(name) {
      return log.filter((entry) => entry[0] === name);
    },
    /** Start, open, and receive `st`: a synced client. */
    connect(st = state("E1")) {
      p.start();
      p.opened();
      h.recv(st);
    },
  };
  return h;
}

test("the hello carries the token, the episode, last_ack and reload; the URL is the page's", () => {
  const h = harness({ episode: "E0", lastAck: 4, reload: true });
  h.p.start();
  assert.deepEqual(h.hooked("open"), [["open"]]);
  assert.equal(h.sent.length, 0, "nothing is sent before the socket opens");
  h.p.opened();
  assert.deepEqual(h.sent[0], {
    type: "hello",
    token: "tok-123",
    episode: "E0",
    last_ack: 4,
    reload: true,
  });
  h.recv(state("E0", 5));
  // a later hello (a reconnect of a page that stayed open) says reload: false
  h.p.closed(1006);
  h.advance(10_000);
  h.p.opened();
  const hellos = h.of("hello");
  assert.equal(hellos.length, 2);
  assert.deepEqual(hellos[1], {
    type: "hello",
    token: "tok-123",
    episode: "E0",
    last_ack: 4,
    reload: false,
  });
});

test("a first visit's hello has no episode and last_ack -1", () => {
  const h = harness();
  h.p.start();
  h.p.opened();
  assert.deepEqual(h.sent[0], {
    type: "hello",
    token: "tok-123",
    episode: null,
    last_ack: -1,
    reload: true,
  });
});

test("keys before the first state are ignored; then numbered from its t, with the episode", () => {
  const h = harness();
  h.p.start();
  h.p.opened();
  assert.equal(h.p.press("right"), "ignored", "no map shown yet: a stray key");
  h.recv(state("E1", 3));
  assert.equal(h.of("key").length, 0);
  assert.equal(h.p.press("right"), "sent");
  assert.deepEqual(h.of("key"), [
    // nothing of the trial was drawn yet (no drawn()): `seen` and `shown_ms` unknown
    { type: "key", episode: "E1", seq: 3, key: "right", client_ms: 1_700_000_001_000, press: 1, queued: 0 },
  ]);
  // the stray key is logged with the first episode, before the one that was sent
  h.advance(LOG_BATCH_MS);
  assert.deepEqual(
    h.of("inputs").flatMap((f) => f.keys.map((k, i) => [f.episode, f.first + i, k.outcome, k.reason])),
    [
      ["E1", 0, "ignored", "not_started"],
      ["E1", 1, "sent", null],
    ],
  );
});

test("a key pressed while reconnecting waits for the state of the same episode", () => {
  const h = harness();
  h.connect();
  h.p.closed(1006);
  assert.equal(h.p.press("down"), "queued");
  assert.equal(h.p.press("up"), "queued", "kept: they go when the connection is back");
  assert.equal(h.p.press("up"), "queued");
  assert.equal(h.p.press("left"), "ignored", `at most ${MAX_QUEUED_KEYS} wait`);
  h.advance(1000);
  h.p.opened();
  assert.equal(h.of("key").length, 0, "not before the state");
  h.recv(state("E1", 0));
  assert.deepEqual(h.of("key").map((k) => [k.episode, k.seq, k.key]), [["E1", 0, "down"]]);
  for (const seq of [0, 1]) h.recv(step("E1", seq));
  assert.deepEqual(h.of("key").map((k) => [k.seq, k.key, k.press]), [
    [0, "down", 0],
    [1, "up", 1],
    [2, "up", 2],
  ]);
  const reasons = h.of("inputs").flatMap((f) => f.keys.map((k) => [k.outcome, k.reason]));
  assert.deepEqual(reasons, [
    ["queued", "offline"],
    ["queued", "offline"],
    ["queued", "offline"],
    ["ignored", "queue_full"],
  ]);
});

test("keys are kept until acknowledged; one in flight, three queued, the rest ignored", () => {
  const h = harness();
  h.connect();
  assert.equal(h.p.press("right"), "sent");
  assert.equal(h.p.press("down"), "queued");
  assert.equal(h.p.keydown("up", { repeat: true }), "ignored", "an auto-repeat never waits");
  assert.equal(h.p.press("up"), "queued");
  assert.equal(h.p.press("left"), "queued");
  assert.equal(h.p.press("up"), "ignored", "three wait already");
  assert.equal(h.p.press("jump"), "ignored", "not a key of the game");
  assert.deepEqual(h.of("key").map((k) => k.seq), [0]);
  h.recv(step("E1", 0));
  // the queued key goes as soon as the step is in (the page is not animating)
  assert.deepEqual(h.of("key").map((k) => [k.seq, k.key]), [[0, "right"], [1, "down"]]);
  assert.deepEqual(h.p.pending.map((k) => k.seq), [0, 1], "both kept: none acked");
  h.advance(LOG_BATCH_MS);
  const logged = h.of("inputs").flatMap((f) => f.keys.map((k) => [k.key, k.outcome, k.reason]));
  assert.deepEqual(logged, [
    ["right", "sent", null],
    ["down", "queued", "moving"],
    ["up", "ignored", "repeat"],
    ["up", "queued", "moving"],
    ["left", "queued", "moving"],
    ["up", "ignored", "queue_full"],
  ]);
  h.p.queue = []; // the rest of this test is about the two keys sent
  h.recv(step("E1", 1));
  h.recv({ type: "ack", episode: "E1", seq: 0 });
  assert.deepEqual(h.p.pending.map((k) => k.seq), [1]);
  h.recv({ type: "ack", episode: "E1", seq: 1 });
  assert.deepEqual(h.p.pending, []);
  assert.deepEqual(h.hooked("ack").at(-1), ["ack", "E1", 1]);
});

test("while the page animates a fresh key waits, and goes when the animation ends", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.p.setViewBusy(true);
  h.recv(step("E1", 0));
  assert.equal(h.p.press("right"), "queued");
  assert.equal(h.of("key").length, 1);
  assert.equal(h.p.ready(), false);
  h.p.setViewBusy(false);
  assert.deepEqual(h.of("key").map((k) => k.seq), [0, 1]);
});

test("an ack names its episode: an ack of another episode does not touch this one's keys", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.recv({ type: "ack", episode: "OTHER", seq: 0 });
  assert.deepEqual(h.p.pending.map((k) => [k.episode, k.seq]), [["E1", 0]]);
  assert.equal(h.p.acked, -1);
  h.recv({ type: "ack", episode: "E1", seq: 0 });
  assert.deepEqual(h.p.pending, []);
  assert.equal(h.p.acked, 0);
});

test("a state's acked drops the keys it covers and re-sends the rest in order", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.recv(step("E1", 0));
  h.p.press("right");
  h.recv(step("E1", 1));
  h.p.press("down");
  h.recv(step("E1", 2));
  h.p.press("rotate"); // in flight, no step yet
  assert.deepEqual(h.p.pending.map((k) => k.seq), [0, 1, 2, 3]);
  h.p.closed(1006);
  h.advance(1000);
  h.p.opened();
  const from = h.sent.length;
  h.recv(state("E1", 2)); // 0 and 1 stored; 2 applied then lost; 3 never seen
  assert.deepEqual(h.p.pending.map((k) => k.seq), [2, 3]);
  h.advance(KEY_GAP_MS * 3);
  assert.deepEqual(
    h.of("key", from).map((k) => [k.seq, k.key]),
    [[2, "down"], [3, "rotate"]],
  );
  // there is no ping barrier: no ping had to come back before the re-sends
  const frames = h.sent.slice(from).map((f) => f.type);
  assert.ok(frames.indexOf("key") >= 0);
});

test("re-sent keys are spaced: each is fresh to a server that refuses keys back to back", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.recv(step("E1", 0));
  h.p.press("right");
  h.recv(step("E1", 1));
  h.p.press("down");
  h.recv({ type: "error", code: "write_failed", message: "db down", episode: "E1" });
  const from = h.sent.length;
  h.recv(state("E1", 0, { x: 0 }));
  assert.deepEqual(h.of("key", from).map((k) => k.seq), [0], "the first at once");
  h.advance(KEY_GAP_MS - 1);
  assert.deepEqual(h.of("key", from).map((k) => k.seq), [0]);
  h.advance(1);
  assert.deepEqual(h.of("key", from).map((k) => k.seq), [0, 1]);
  h.advance(KEY_GAP_MS);
  assert.deepEqual(h.of("key", from).map((k) => k.seq), [0, 1, 2]);
});

test("a state for a new episode drops the other episodes' keys and the queued key", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.p.press("left"); // queued for E1
  h.p.closed(1006);
  h.advance(1000);
  h.p.opened();
  const from = h.sent.length;
  h.recv(state("E2", 0, { trial: 1 }));
  assert.deepEqual(h.p.pending, []);
  assert.deepEqual(h.p.queue, []);
  assert.deepEqual(h.of("key", from), [], "nothing of E1 goes into E2");
  assert.equal(h.p.press("up"), "sent");
  assert.deepEqual(h.of("key", from).map((k) => [k.episode, k.seq, k.key]), [["E2", 0, "up"]]);
});

test("the previous trial's key is never re-sent into a new episode", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.recv(step("E1", 0));
  h.p.press("right");
  h.recv(step("E1", 1, { done: true, reached: true }));
  // the last key's ack was lost with the connection
  assert.equal(h.p.press("right"), "ignored", "the trial is over: no key for it");
  h.p.closed(1006);
  h.advance(1000);
  h.p.opened();
  assert.equal(h.of("hello").at(-1).episode, "E1");
  const from = h.sent.length;
  h.recv({ type: "ack", episode: "E1", seq: 1 }); // the server acks the old episode first
  h.recv(state("E2", 0, { trial: 1 }));
  h.recv({ type: "error", code: "seq_gap", message: "gap", episode: "E2", expected: 0 });
  h.advance(5 * KEY_GAP_MS);
  for (const k of h.of("key", from)) assert.notEqual(k.episode, "E1");
  assert.deepEqual(h.of("key", from), [], "no key at all: none was pressed for E2");
  // late frames of the old episode change nothing
  h.recv(step("E1", 1, { done: true }));
  h.recv({ type: "ack", episode: "E1", seq: 5 });
  assert.deepEqual(h.hooked("step").map((s) => s[1].episode), ["E1", "E1"]);
  assert.equal(h.p.episode, "E2");
  assert.equal(h.p.acked, -1);
});

test("a key pressed just before the winning step is not carried into the next trial", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  assert.equal(h.p.press("right"), "queued");
  h.p.setViewBusy(true);
  h.recv(step("E1", 0, { done: true, reached: true }));
  h.recv({ type: "ack", episode: "E1", seq: 0 });
  h.recv(state("E2", 0, { trial: 1 }));
  h.p.setViewBusy(false);
  assert.deepEqual(h.of("key").map((k) => [k.episode, k.seq]), [["E1", 0]]);
});

test("too_fast: the same key (same seq) goes again a little later", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.recv({ type: "error", code: "too_fast", message: "slow down", seq: 0, episode: "E1" });
  assert.equal(h.of("key").length, 1);
  h.advance(TOO_FAST_RESEND_MS - 1);
  assert.equal(h.of("key").length, 1);
  h.advance(1);
  const keys = h.of("key");
  assert.equal(keys.length, 2);
  assert.deepEqual(keys[1], keys[0], "same seq, key and client_ms");
});

test("too_fast for another episode's key re-sends nothing", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.recv({ type: "error", code: "too_fast", message: "x", seq: 0, episode: "OLD" });
  h.advance(1000);
  assert.equal(h.of("key").length, 1);
});

test("seq_gap: re-send from expected, in order", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.recv(step("E1", 0));
  h.p.press("right");
  h.recv(step("E1", 1));
  h.p.press("down");
  const from = h.sent.length;
  h.recv({ type: "error", code: "seq_gap", message: "gap", seq: 2, expected: 1, episode: "E1" });
  h.advance(3 * KEY_GAP_MS);
  assert.deepEqual(h.of("key", from).map((k) => k.seq), [1, 2]);
});

test("seq_gap for a key this page no longer has: a hello re-synchronises and renumbers", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.recv({ type: "error", code: "bad_field", message: "client bug", seq: 0, episode: "E1" });
  assert.deepEqual(h.p.pending, [], "a refused key is not re-sent");
  h.p.press("left"); // numbered 1: key 0 was dropped
  const from = h.sent.length - 1;
  assert.equal(h.sent[from].seq, 1);
  h.recv({ type: "error", code: "seq_gap", message: "gap", seq: 1, expected: 0, episode: "E1" });
  assert.equal(h.of("hello", from).length, 1);
  assert.equal(h.p.press("up"), "queued", "keys wait for the state");
  h.recv(state("E1", 0));
  assert.deepEqual(h.of("key", from + 1).map((k) => [k.seq, k.key]), [[0, "left"]]);
  assert.ok(h.hooked("warn").length >= 1, "the refused frame is reported");
});

test("write_failed: keys wait for the state that follows, then go from its acked", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.recv(step("E1", 0));
  h.p.press("right");
  h.recv(step("E1", 1));
  h.recv({ type: "error", code: "write_failed", message: "not stored", episode: "E1" });
  assert.equal(h.p.press("down"), "queued", "no fresh key until the state");
  const from = h.sent.length;
  h.advance(1000);
  assert.deepEqual(h.of("key", from), []);
  h.recv(state("E1", 1, { x: 1 })); // key 0 stored, key 1 not
  h.advance(5 * KEY_GAP_MS);
  assert.deepEqual(h.of("key", from).map((k) => [k.seq, k.key]), [[1, "right"], [2, "down"]]);
  // the view keeps the step shown (key 1 comes back the same), so it does not jump back
  const [, shown, how] = h.hooked("state").at(-1);
  assert.equal(how.jump, false);
  assert.equal(shown.x, 2);
  // the step of the re-sent key 1 is not animated again
  const steps = h.hooked("step").length;
  h.recv(step("E1", 1));
  assert.equal(h.hooked("step").length, steps);
});

test("episode_over drops the key and never re-sends it", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.recv({ type: "error", code: "episode_over", message: "over", seq: 0, episode: "E1" });
  assert.deepEqual(h.p.pending, []);
  h.p.closed(1006);
  h.advance(1000);
  h.p.opened();
  const from = h.sent.length;
  h.recv(state("E1", 0));
  h.advance(1000);
  assert.deepEqual(h.of("key", from), []);
});

test("backoff: 0.25 s doubling to 8 s, jittered; a successful hello does not reset it", () => {
  const h = harness({ random: () => 1 });
  h.p.start();
  const delays = [];
  for (let i = 0; i < 8; i++) {
    h.p.opened();
    h.recv(state("E1", 0)); // a successful hello ...
    h.p.closed(1011); // ... and the server fails again
    delays.push(h.hooked("link").at(-1)[1].delayMs);
    h.advance(delays.at(-1));
    assert.equal(h.hooked("open").length, i + 2, "reconnects when the delay is over");
  }
  assert.deepEqual(delays, [250, 500, 1000, 2000, 4000, 8000, 8000, 8000]);
  assert.ok(Math.max(...delays) <= BACKOFF_MAX_MS);
  const jittered = harness({ random: () => 0 });
  jittered.p.start();
  jittered.p.closed(1006);
  assert.equal(jittered.hooked("link").at(-1)[1].delayMs, 125, "jitter: down to half");
});

test("the backoff is reset only when a key is acknowledged", () => {
  const h = harness({ random: () => 1 });
  h.p.start();
  for (let i = 0; i < 4; i++) {
    h.p.opened();
    h.p.closed(1006);
    h.advance(10_000);
  }
  h.p.opened();
  h.recv(state("E1", 0));
  h.recv({ type: "ack", episode: "E1", seq: -1 }); // acknowledges nothing new
  h.p.closed(1006);
  assert.equal(h.hooked("link").at(-1)[1].delayMs, 4000);
  h.advance(10_000);
  h.p.opened();
  h.recv(state("E1", 0));
  h.p.press("right");
  h.recv(step("E1", 0));
  h.recv({ type: "ack", episode: "E1", seq: 0 });
  h.p.closed(1006);
  assert.equal(h.hooked("link").at(-1)[1].delayMs, 250);
});

for (const code of [4401, 4403, 4409]) {
  test(`no reconnect after close ${code}`, () => {
    const h = harness();
    h.connect();
    h.p.press("right");
    h.p.closed(code);
    h.advance(60_000);
    assert.equal(h.hooked("open").length, 1);
    assert.equal(h.hooked("fatal").length, 1);
    assert.equal(h.hooked("fatal")[0][2], code);
    assert.equal(h.p.link, "stopped");
    assert.equal(h.p.press("right"), "ignored");
  });
}

test("excluded: its message is what the 4403 close shows", () => {
  const h = harness();
  h.connect();
  h.recv({ type: "error", code: "excluded", message: "You reloaded the page during a trial." });
  h.p.closed(4403);
  assert.equal(h.hooked("fatal")[0][1], "You reloaded the page during a trial.");
});

test("other closes reconnect: 1000, 1006, 1011, 1013, 4408, 4429; 1003 and 1009 say why", () => {
  for (const code of [1000, 1006, 1011, 1013, 4408, 4429, 1003, 1009]) {
    const h = harness();
    h.connect();
    h.p.closed(code);
    h.advance(10_000);
    assert.equal(h.hooked("open").length, 2, `close ${code}`);
    const problem = h.hooked("link").find((l) => l[1].phase === "reconnecting")[1].problem;
    if (code === 1003 || code === 1009) assert.ok(problem, `close ${code} is explained`);
    else assert.equal(problem, null);
  }
});

test("heartbeat: a ping after 1 s without a frame; no answer in 1 s is `suspect`, in 5 s stalled", () => {
  const h = harness();
  h.connect();
  const first = h.of("ping").length; // the round-trip ping after the state
  h.recv({ type: "pong", nonce: h.of("ping")[0].nonce });
  h.advance(PING_QUIET_MS - 1);
  assert.equal(h.of("ping").length, first, "the line was quiet for less than 1 s");
  h.advance(1);
  assert.equal(h.of("ping").length, first + 1);
  h.recv({ type: "pong", nonce: h.of("ping").at(-1).nonce });
  h.advance(PING_QUIET_MS);
  assert.equal(h.of("ping").length, first + 2);
  // no answer to this one: a connection problem shown after 1 s, not yet a reconnect
  h.advance(SUSPECT_MS - 1);
  assert.ok(!h.hooked("link").some((l) => l[1].phase === "suspect"));
  h.advance(1);
  assert.equal(h.hooked("link").at(-1)[1].phase, "suspect");
  assert.equal(h.of("ping").length, first + 2, "no second ping while one is unanswered");
  h.advance(STALL_MS - SUSPECT_MS - 1);
  assert.equal(h.hooked("close").length, 0, "not yet stalled");
  h.advance(1);
  const phases = h.hooked("link").map((l) => l[1].phase);
  assert.ok(phases.includes("stalled"));
  assert.equal(phases.at(-1), "reconnecting");
  assert.equal(h.hooked("close").length, 1, "the page is asked to drop the socket");
  h.advance(1000);
  assert.equal(h.hooked("open").length, 2);
});

test("a stall shows within 2 s of the last frame, idle or pressing keys", () => {
  for (const pressing of [false, true]) {
    const h = harness();
    h.connect();
    h.recv({ type: "pong", nonce: h.of("ping")[0].nonce });
    const lastFrame = h.clock.t;
    if (pressing) {
      h.advance(300);
      h.p.press("right"); // its step never comes
    }
    let shownAt = null;
    for (let i = 0; i < 3000 && shownAt === null; i++) {
      h.advance(1);
      if (h.hooked("link").some((l) => l[1].phase === "suspect")) shownAt = h.clock.t;
    }
    assert.ok(shownAt !== null && shownAt - lastFrame <= 2000, `${pressing}: ${shownAt}`);
  }
});

test("frames after `suspect` bring `connected` back, and the keys kept go on", () => {
  const h = harness();
  h.connect();
  h.recv({ type: "pong", nonce: h.of("ping")[0].nonce });
  h.p.press("right");
  h.advance(SUSPECT_MS);
  assert.equal(h.hooked("link").at(-1)[1].phase, "suspect");
  h.recv(step("E1", 0));
  assert.equal(h.hooked("link").at(-1)[1].phase, "connected");
  assert.equal(h.hooked("close").length, 0);
  assert.equal(h.of("key").length, 1);
});

test("while Connection problem shows, every key waits (queued, offline), the first one too", () => {
  const h = harness();
  h.connect();
  h.advance(SUSPECT_MS); // the first ping is not answered: the banner, the socket still open
  assert.equal(h.hooked("link").at(-1)[1].phase, "suspect");
  assert.equal(h.p.ready(), false);
  assert.deepEqual(["right", "left", "right"].map((k) => h.p.press(k)), ["queued", "queued", "queued"]);
  assert.equal(h.of("key").length, 0, "no key goes into a link believed dead");
  // the answer comes after all: the banner clears and the keys go, one at a time
  h.recv({ type: "pong", nonce: h.of("ping")[0].nonce });
  assert.equal(h.hooked("link").at(-1)[1].phase, "connected");
  assert.deepEqual(h.of("key").map((k) => [k.seq, k.key, k.press]), [[0, "right", 0]]);
  h.recv(step("E1", 0));
  assert.deepEqual(h.of("key").map((k) => k.press), [0, 1]);
  h.advance(1000); // the input log's batch
  const logged = h.of("inputs").flatMap((f) => f.keys.map((k) => [k.outcome, k.reason]));
  assert.deepEqual(logged, [
    ["queued", "offline"],
    ["queued", "offline"],
    ["queued", "offline"],
  ]);
});

test("`offline` shows the problem at once; `online` replaces a silent socket and skips the wait", () => {
  const h = harness();
  h.connect();
  h.recv({ type: "pong", nonce: h.of("ping")[0].nonce });
  h.p.offline();
  assert.equal(h.hooked("link").at(-1)[1].phase, "suspect");
  assert.equal(h.p.press("right"), "queued", "kept: it waits for the next state");
  assert.equal(h.of("key").length, 0);
  h.p.online(); // nothing came since going offline: this socket is not trusted
  assert.equal(h.hooked("close").length, 1);
  assert.equal(h.hooked("open").length, 2, "the reconnect went at once, not after its backoff");
  // a waiting reconnect (the socket closed while offline) also goes at once
  const h2 = harness();
  h2.connect();
  h2.p.closed(1006);
  assert.equal(h2.p.link, "waiting");
  h2.p.online();
  assert.equal(h2.hooked("open").length, 2);
  // online while the socket is fine (it answered since): nothing happens
  const h3 = harness();
  h3.connect();
  h3.recv({ type: "pong", nonce: h3.of("ping")[0].nonce });
  h3.p.online();
  assert.equal(h3.hooked("close").length, 0);
});

test("a hello waiting for its answer is not `suspect` (it waits for the database)", () => {
  const h = harness();
  h.p.start();
  h.p.opened();
  h.advance(STALL_MS - 1);
  assert.ok(!h.hooked("link").some((l) => l[1].phase === "suspect"));
});

test("any frame counts as a sign of life, and a pong gives the round trip", () => {
  const h = harness();
  h.connect();
  h.recv({ type: "pong", nonce: h.of("ping")[0].nonce });
  h.advance(PING_QUIET_MS);
  h.advance(STALL_MS - 10);
  h.recv({ type: "ack", episode: "E1", seq: -1 }); // not the pong, but a frame
  h.advance(10);
  assert.ok(!h.hooked("link").some((l) => l[1].phase === "stalled"));
  const h2 = harness();
  h2.connect();
  h2.advance(25);
  h2.recv({ type: "pong", nonce: h2.of("ping")[0].nonce });
  assert.deepEqual(h2.hooked("rtt"), [["rtt", 25]]);
});

test("a key with no answer within 5 s counts as a stall too", () => {
  const h = harness();
  h.connect();
  h.recv({ type: "pong", nonce: h.of("ping")[0].nonce });
  h.advance(1000);
  h.p.press("right");
  h.advance(STALL_MS);
  assert.ok(h.hooked("link").some((l) => l[1].phase === "stalled"));
});

test("a hello with no answer within 5 s counts as a stall", () => {
  const h = harness();
  h.p.start();
  h.p.opened();
  h.advance(STALL_MS);
  assert.ok(h.hooked("link").some((l) => l[1].phase === "stalled"));
});

test("a finished state stops when the page stops: the log goes first, never reopened", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.recv(step("E1", 0, { done: true, reached: true }));
  h.recv({ type: "state", finished: true, trials: 2, acked: -1 });
  assert.equal(h.p.link, "synced", "open for the input log until the page is done");
  assert.equal(h.p.keydown("left", { block: "trial_over", episode: "E1" }), "ignored");
  assert.equal(h.p.press("left"), "ignored");
  assert.deepEqual(h.hooked("close"), []);
  h.p.stop();
  const keys = h.of("inputs").flatMap((f) => f.keys.map((k) => [f.episode, k.outcome, k.reason]));
  assert.deepEqual(keys.slice(-2), [
    ["E1", "ignored", "trial_over"],
    ["E1", "ignored", "stopped"],
  ]);
  assert.equal(h.p.link, "stopped");
  assert.deepEqual(h.hooked("close"), [["close", 1000]]);
  h.p.closed(1000);
  h.advance(60_000);
  assert.equal(h.hooked("open").length, 1);
});

test("events are sent after the hello, and queued (at most 50) while disconnected", () => {
  const h = harness();
  h.p.start();
  for (let i = 0; i < 60; i++) h.p.logEvent("focus", { i });
  h.p.opened();
  assert.equal(h.sent[0].type, "hello");
  const events = h.of("event");
  assert.equal(events.length, 50);
  assert.deepEqual(events[0], {
    type: "event",
    kind: "focus",
    data: { i: 0 },
    client_ms: 1_700_000_001_000,
  });
});

test("a step is shown once: duplicates and other episodes' steps are not animated", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.recv(step("E1", 0));
  h.recv(step("E1", 0));
  h.recv(step("E9", 1));
  assert.equal(h.hooked("step").length, 1);
});

test("a reconnect whose state is ahead of the page (steps lost) jumps to it", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.p.closed(1006); // key 0 was stored, its step and ack lost
  h.advance(1000);
  h.p.opened();
  const from = h.sent.length;
  h.recv(state("E1", 1, { x: 1 }));
  const [, shown, how] = h.hooked("state").at(-1);
  assert.equal(how.jump, true);
  assert.equal(shown.x, 1);
  assert.deepEqual(h.p.pending, []);
  h.advance(1000);
  assert.deepEqual(h.of("key", from), []);
  h.recv({ type: "pong", nonce: h.of("ping", from)[0].nonce }); // (else: Connection problem)
  assert.equal(h.p.press("right"), "sent");
  assert.equal(h.of("key", from)[0].seq, 1);
});

test("not_playing stops the game with the server's message", () => {
  const h = harness();
  h.p.start();
  h.p.opened();
  h.recv({ type: "error", code: "not_playing", message: "You returned the task." });
  assert.equal(h.hooked("fatal")[0][1], "You returned the task.");
  h.p.closed(1000);
  h.advance(60_000);
  assert.equal(h.hooked("open").length, 1);
});

test("the input log: batched, numbered per episode, re-sent until logged, kept for a reload", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.p.press("right"); // queued
  assert.equal(h.of("inputs").length, 0, "a batch gathers first");
  h.advance(LOG_BATCH_MS);
  const [frame] = h.of("inputs");
  assert.deepEqual([frame.episode, frame.first, frame.keys.length], ["E1", 0, 2]);
  // not logged: sent again after LOG_RESEND_MS
  h.advance(LOG_RESEND_MS);
  assert.equal(h.of("inputs").length, 2);
  h.recv({ type: "logged", episode: "E1", first: 0, last: 1 });
  assert.deepEqual(h.p.log, []);
  h.advance(LOG_RESEND_MS * 2);
  assert.equal(h.of("inputs").length, 2, "nothing more once logged");
  // what a reload keeps: the unacknowledged keydowns and the counts
  h.p.keydown("up", { block: "paused" });
  const kept = h.hooked("log").at(-1)[1];
  assert.deepEqual(kept.counts, { E1: 3 });
  assert.deepEqual(
    kept.entries.map((e) => [e.episode, e.n, e.key, e.outcome, e.reason]),
    [["E1", 2, "up", "ignored", "paused"]],
  );
  // a new page with that: it sends them after its first state, and counts on from 3
  const again = harness({ log: kept });
  again.connect();
  assert.deepEqual(
    again.of("inputs").map((f) => [f.episode, f.first, f.keys.length]),
    [["E1", 2, 1]],
  );
  again.p.press("down");
  assert.equal(again.of("key").at(-1).press, 3);
});

test("a new connection re-sends what was not logged; a state's presses raise the count", () => {
  const h = harness();
  h.connect();
  h.p.press("right");
  h.advance(LOG_BATCH_MS);
  assert.equal(h.of("inputs").length, 1);
  h.p.closed(1006);
  h.advance(1000);
  h.p.opened();
  h.recv(state("E1", 1, { presses: 5 }));
  assert.deepEqual(h.of("inputs").map((f) => f.first), [0, 0], "sent again on the new socket");
  h.recv(step("E1", 0)); // the re-sent key's step is not needed: a fresh key now
  h.p.press("down");
  assert.equal(h.of("key").at(-1).press, 5, "from the server's count (another tab logged some)");
});

test("a server with a longer min_key_interval_ms: too_fast re-sends after twice it", () => {
  const h = harness({ minKeyIntervalMs: 80 });
  h.connect();
  h.p.press("right");
  h.recv({ type: "error", code: "too_fast", message: "slow down", seq: 0, episode: "E1" });
  h.advance(159);
  assert.equal(h.of("key").length, 1);
  h.advance(1);
  assert.equal(h.of("key").length, 2);
});

test("what was on the screen: seen at the press, shown_ms, rtt_ms and queued as sent", () => {
  const wall = (t) => 1_700_000_000_000 + t;
  const h = harness();
  h.connect(state("E1", 0));
  h.p.drawn("E1", -1); // the trial's start is drawn at 1000
  h.clock.t = 1100;
  assert.equal(h.p.press("right"), "sent");
  h.clock.t = 1250;
  h.recv(step("E1", 0)); // 150 ms later
  h.p.setViewBusy(true); // the page animates step 0
  h.clock.t = 1300;
  assert.equal(h.p.press("up"), "queued"); // typed ahead: step 0 is not drawn yet
  h.clock.t = 1320;
  assert.equal(h.p.press("down"), "queued");
  h.clock.t = 1390;
  h.p.drawn("E1", 0); // step 0's result has finished drawing
  h.p.setViewBusy(false); // key 1 goes now, key 2 waits behind it
  const [k0, k1] = h.of("key");
  assert.deepEqual(k0, {
    type: "key",
    episode: "E1",
    seq: 0,
    key: "right",
    client_ms: wall(1100),
    press: 0,
    seen: -1,
    shown_ms: wall(1000),
    queued: 0,
  });
  assert.deepEqual(k1, {
    type: "key",
    episode: "E1",
    seq: 1,
    key: "up",
    client_ms: wall(1300), // when pressed, not when sent (1390)
    press: 1,
    seen: -1, // below seq - 1: typed ahead of step 0's result
    shown_ms: wall(1390),
    rtt_ms: 150,
    queued: 1,
  });
  // a re-send carries the same facts
  h.recv({ type: "error", code: "too_fast", seq: 1, episode: "E1", message: "" });
  h.advance(TOO_FAST_RESEND_MS);
  assert.deepEqual(h.of("key").at(-1), k1);
  // the trial's last step: its display goes with the input log
  h.recv(step("E1", 1, { done: true, reached: true }));
  h.clock.t = 1800;
  h.p.drawn("E1", 1, true);
  h.advance(LOG_BATCH_MS);
  const inputs = h.of("inputs");
  // key 1 went out at 1390, again after the too_fast, and its step came at 1450: the
  // round trip runs from the first sending
  assert.deepEqual(inputs.at(-1).shown, { seq: 1, client_ms: wall(1800), rtt_ms: 60 });
  assert.deepEqual(
    inputs.flatMap((f) => f.keys.map((k) => [k.key, k.outcome, k.seen])),
    [
      ["right", "sent", -1],
      ["up", "queued", -1],
      ["down", "queued", -1],
    ],
  );
});

test("presses: numbers the server stored are this page's to PRESS_RESERVE past; a resync's are not", () => {
  const h = harness();
  h.connect(state("E1", 0, { presses: 40 })); // after a hello: stored (the episode's press_base)
  assert.equal(h.p.inputs.known.get("E1"), 40);
  h.p.press("right");
  assert.equal(h.of("key").at(-1).press, 40);
  // a failed write: the state that follows counts what the server received, not stored
  h.recv({ type: "error", code: "write_failed", message: "x", episode: "E1" });
  h.recv(state("E1", 0, { presses: 90 }));
  assert.equal(h.p.inputs.known.get("E1"), 40, "not confirmed");
  assert.equal(h.p.inputs.counts.get("E1"), 90, "but numbered on from it");
  // the next trial's state, and a reconnect's, are
  h.recv(state("E2", 0, { presses: 0 }));
  assert.equal(h.p.inputs.known.get("E2") ?? 0, 0);
  h.p.closed(1006);
  h.advance(10_000);
  h.p.opened();
  h.recv(state("E2", 0, { presses: 1000 }));
  assert.equal(h.p.inputs.known.get("E2"), 1000);
});

test("the hello carries the page's id when it has one", () => {
  const p = new GameProtocol({ token: "t", send: (f) => sent.push(f), now: () => 0, page: "page-1" });
  const sent = [];
  p.start();
  p.opened();
  assert.equal(sent[0].page, "page-1");
});
