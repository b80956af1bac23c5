// The link alone (static/game/link.js): the sockets, the hello that resumes, the
// heartbeat, the backoff and the closes that end it, on a fake clock with a recorded
// `send` and no key queue behind it (protocol.test.mjs tests them wired together).
// Run: node --test tests/js/

import assert from "node:assert/strict";
import { test } from "node:test";

import {
  BACKOFF_MIN_MS,
  CLOSE_STALLED,
  CONNECT_TIMEOUT_MS,
  Link,
  MAX_PINGS,
  MAX_QUEUED_EVENTS,
  PING_QUIET_MS,
  STALL_MS,
} from "../../static/game/link.js";

function harness(options = {}) {
  const clock = { t: 0 };
  const sent = [];
  const calls = [];
  const hooks = {};
  for (const name of ["open", "close", "link", "fatal", "warn", "rtt"]) {
    hooks[name] = (...args) => calls.push([name, ...args]);
  }
  const where = { episode: options.episode ?? null, last_ack: options.lastAck ?? -1 };
  let drops = 0;
  const link = new Link({
    token: "tok",
    send: (frame) => sent.push(frame),
    now: () => clock.t,
    wallMs: () => 5000 + clock.t,
    random: () => 1,
    resume: () => where,
    dropped: () => {
      drops += 1;
    },
    hooks,
  });
  return {
    link,
    clock,
    sent,
    where,
    drops: () => drops,
    hooked: (name) => calls.filter((c) => c[0] === name),
    phases: () => calls.filter((c) => c[0] === "link").map((c) => c[1].phase),
    /** Move the clock to `t`, ticking at every time the link asks for on the way. */
    runTo(t) {
      for (let i = 0; i < 1000; i++) {
        const due = link.dueTimes().filter((x) => x !== null);
        const at = due.length ? Math.min(...due) : null;
        if (at === null || at > t) break;
        clock.t = Math.max(clock.t, at);
        link.tick(clock.t);
      }
      clock.t = t;
    },
  };
}

test("the hello resumes where the key queue stands, and says reload until a state came", () => {
  const h = harness({ episode: "E1", lastAck: 3 });
  assert.equal(h.link.start(), true);
  assert.equal(h.link.start(), false, "one first socket");
  assert.equal(h.link.opened(), true);
  assert.deepEqual(h.sent, [{ type: "hello", token: "tok", episode: "E1", last_ack: 3, reload: true }]);
  h.link.synced();
  h.where.episode = null; // a page with no episode never claims an ack
  h.where.last_ack = 7;
  h.link.sendHello();
  assert.deepEqual(h.sent.at(-1), { type: "hello", token: "tok", episode: null, last_ack: -1, reload: false });
});

test("opened() and closed() without a socket change nothing", () => {
  const h = harness();
  assert.equal(h.link.opened(), false, "no socket was asked for");
  assert.equal(h.link.closed(1006), false);
  assert.equal(h.link.phase, "idle");
  h.link.start();
  h.link.closed(1006);
  assert.equal(h.link.phase, "waiting");
  assert.equal(h.link.closed(1006), false, "a second close while waiting is no new failure");
  assert.equal(h.link.attempt, 1);
});

test("a socket that never opens is dropped as stalled after CONNECT_TIMEOUT_MS", () => {
  const h = harness();
  h.link.start();
  h.runTo(CONNECT_TIMEOUT_MS - 1);
  assert.deepEqual(h.hooked("close"), []);
  h.runTo(CONNECT_TIMEOUT_MS);
  assert.deepEqual(h.hooked("close"), [["close", CLOSE_STALLED]]);
  assert.deepEqual(h.phases(), ["connecting", "stalled", "reconnecting"]);
  assert.equal(h.drops(), 1, "the key queue is told the socket is gone");
  h.runTo(CONNECT_TIMEOUT_MS + BACKOFF_MIN_MS * 2);
  assert.equal(h.hooked("open").length, 2);
});

test("tick() is true only on an open socket with nothing else to do", () => {
  const h = harness();
  assert.equal(h.link.tick(0), false, "idle");
  h.link.start();
  assert.equal(h.link.tick(0), false, "connecting");
  h.link.opened();
  assert.equal(h.link.tick(0), true, "open: the keys and the log may send");
  h.runTo(STALL_MS);
  assert.equal(h.link.phase, "waiting", "the hello went unanswered");
  assert.equal(h.link.tick(h.clock.t), false);
});

test("every frame heard clears the probe; a stored key resets the backoff", () => {
  const h = harness();
  h.link.start();
  h.link.opened();
  assert.equal(h.link.probeAt, 0, "the hello waits for an answer");
  h.clock.t = 10;
  assert.equal(h.link.heard(), true);
  assert.equal(h.link.probeAt, null);
  assert.equal(h.link.nextPingAt, 10 + PING_QUIET_MS);
  for (let i = 0; i < 3; i++) {
    h.link.closed(1011);
    h.runTo(h.clock.t + 10_000);
    h.link.opened();
  }
  assert.equal(h.link.attempt, 3);
  h.link.stored();
  h.link.closed(1011);
  assert.equal(h.hooked("link").at(-1)[1].delayMs, BACKOFF_MIN_MS);
  assert.equal(h.link.heard(), false, "no socket: the frame is not heard");
});

test("only the last MAX_PINGS pings are remembered for the round trip", () => {
  const h = harness();
  h.link.start();
  h.link.opened();
  h.link.synced({ ping: false });
  for (let i = 0; i < MAX_PINGS + 5; i++) h.link.ping();
  const nonces = h.sent.filter((f) => f.type === "ping").map((f) => f.nonce);
  assert.equal(nonces.length, MAX_PINGS + 5);
  h.clock.t = 30;
  h.link.onPong({ nonce: nonces[0] });
  assert.deepEqual(h.hooked("rtt"), [], "forgotten: no round trip from it");
  h.link.onPong({ nonce: nonces.at(-1) });
  assert.deepEqual(h.hooked("rtt"), [["rtt", 30]]);
  h.link.onPong({ nonce: nonces.at(-1) });
  assert.equal(h.hooked("rtt").length, 1, "one answer per ping");
});

test("synced() pings on a socket's first state, unless told not to", () => {
  const h = harness();
  h.link.start();
  h.link.opened();
  h.link.synced();
  h.link.synced();
  assert.equal(h.sent.filter((f) => f.type === "ping").length, 1, "the first state only");
  const quiet = harness();
  quiet.link.start();
  quiet.link.opened();
  quiet.link.synced({ ping: false });
  assert.equal(quiet.sent.filter((f) => f.type === "ping").length, 0);
  assert.equal(quiet.link.phase, "synced");
});

test("once finished, a close ends the link quietly", () => {
  const h = harness();
  h.link.start();
  h.link.opened();
  h.link.synced();
  h.link.finished = true;
  h.link.closed(1006);
  assert.equal(h.link.phase, "stopped");
  assert.deepEqual(h.hooked("fatal"), []);
  h.runTo(60_000);
  assert.equal(h.hooked("open").length, 1);
});

test("stop() closes an open or opening socket with 1000, and nothing after", () => {
  const h = harness();
  h.link.start();
  h.link.stop();
  assert.deepEqual(h.hooked("close"), [["close", 1000]]);
  h.link.stop();
  assert.equal(h.hooked("close").length, 1);
  const waiting = harness();
  waiting.link.start();
  waiting.link.closed(1006);
  waiting.link.stop();
  assert.deepEqual(waiting.hooked("close"), [], "no socket to close while waiting");
  assert.deepEqual(waiting.link.dueTimes(), [], "and no reconnect due");
});

test("events wait for a socket (at most MAX_QUEUED_EVENTS), and none once stopped", () => {
  const h = harness();
  h.link.start();
  for (let i = 0; i < MAX_QUEUED_EVENTS + 3; i++) h.link.logEvent("blur", { i });
  h.link.opened();
  const events = h.sent.filter((f) => f.type === "event");
  assert.equal(events.length, MAX_QUEUED_EVENTS);
  assert.equal(h.sent[0].type, "hello", "after the hello");
  h.link.logEvent("focus");
  assert.deepEqual(h.sent.at(-1), { type: "event", kind: "focus", data: {}, client_ms: 5000 });
  h.link.stop();
  h.link.logEvent("focus");
  assert.equal(h.link.events.length, 0);
});

test("a close the page caused by a bad frame is explained (1003, 1009)", () => {
  for (const code of [1003, 1009]) {
    const h = harness();
    h.link.start();
    h.link.opened();
    h.link.closed(code, "why");
    const [[, text]] = h.hooked("warn");
    assert.match(text, new RegExp(`\\(close ${code} why\\)$`));
    assert.equal(h.link.phase, "waiting", "the page still reconnects");
  }
});
