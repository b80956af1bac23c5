// The game's page side (static/game/controller.js) in Node, on stand-ins for the DOM, the
// canvas, the WebSocket and the timers, against a scripted server: what the browser
// tests (tests/browser/) check in a real browser, here without one. The clock and every
// timer are fake, so the test runs in milliseconds.
// Run: node --test tests/js/

import assert from "node:assert/strict";
import { afterEach, beforeEach, test } from "node:test";

// --- stand-ins ---------------------------------------------------------------------------

const clock = { t: 0, timers: [], nextId: 1 };

function fakeSetTimeout(fn, ms = 0) {
  const id = clock.nextId++;
  clock.timers.push({ id, at: clock.t + Math.max(0, ms), fn });
  return id;
}

function fakeClearTimeout(id) {
  clock.timers = clock.timers.filter((t) => t.id !== id);
}

/** Move the fake clock by `ms`, running the timers that fall due, in order. */
function advance(ms) {
  const end = clock.t + ms;
  for (;;) {
    clock.timers.sort((a, b) => a.at - b.at || a.id - b.id);
    const next = clock.timers[0];
    if (!next || next.at > end) break;
    clock.timers.shift();
    clock.t = next.at;
    next.fn();
  }
  clock.t = end;
}

class FakeSocket {
  static OPEN = 1;
  static all = [];

  constructor(url) {
    this.url = url;
    this.readyState = 0;
    this.sent = [];
    this.listeners = {};
    this.closedWith = null;
    FakeSocket.all.push(this);
  }

  addEventListener(type, fn) {
    (this.listeners[type] ??= []).push(fn);
  }

  emit(type, ev = {}) {
    for (const fn of this.listeners[type] ?? []) fn(ev);
  }

  send(text) {
    assert.equal(this.readyState, FakeSocket.OPEN, "sent on a socket that is not open");
    this.sent.push(JSON.parse(text));
  }

  close(code) {
    this.closedWith = code;
    this.readyState = 3;
  }

  // the server's side
  open() {
    this.readyState = FakeSocket.OPEN;
    this.emit("open");
  }

  recv(frame) {
    this.emit("message", { data: JSON.stringify(frame) });
  }

  drop(code) {
    this.readyState = 3;
    this.emit("close", { code, reason: "" });
  }

  of(type) {
    return this.sent.filter((f) => f.type === type);
  }
}

const saved = {};
// fetch (POST /api/inputs once the game stopped): recorded, answered by `http.answer`
const http = { calls: [], answer: null };
const ctxStub = new Proxy(
  { canvas: { width: 0, height: 0 }, measureText: () => ({ width: 40 }) },
  { get: (obj, name) => (name in obj ? obj[name] : () => undefined), set: () => true },
);

function install() {
  clock.t = 1000;
  clock.timers = [];
  FakeSocket.all = [];
  http.calls = [];
  http.answer = (body) => ({
    status: 200,
    json: { type: "logged", episode: body.episode, first: body.first, last: body.first + body.keys.length - 1 },
  });
  for (const k of Object.keys(saved)) delete saved[k];
  const store = new Map();
  const globals = {
    setTimeout: fakeSetTimeout,
    clearTimeout: fakeClearTimeout,
    performance: { now: () => clock.t },
    WebSocket: FakeSocket,
    fetch: async (url, init) => {
      http.calls.push({ url, init, body: JSON.parse(init.body) });
      const { status, json } = http.answer(JSON.parse(init.body));
      return { ok: status < 300, status, json: async () => json };
    },
    location: { protocol: "http:", host: "127.0.0.1:8000" },
    window: { addEventListener: () => {}, removeEventListener: () => {}, innerHeight: 900 },
    requestAnimationFrame: () => 0,
    sessionStorage: {
      getItem: (k) => (store.has(k) ? store.get(k) : null),
      setItem: (k, v) => store.set(k, String(v)),
      removeItem: (k) => store.delete(k),
    },
  };
  for (const [name, value] of Object.entries(globals)) {
    saved[name] = Object.getOwnPropertyDescriptor(globalThis, name);
    Object.defineProperty(globalThis, name, { value, configurable: true, writable: true });
  }
  return store;
}

function uninstall() {
  for (const [name, desc] of Object.entries(saved)) {
    if (desc) Object.defineProperty(globalThis, name, desc);
    else delete globalThis[name];
  }
}

const { Game } = await import("../../static/game.js");
const { END_FALLBACK_MS } = await import("../../static/game/controller.js");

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

function makeGame(store, extra = {}) {
  const out = {
    status: [],
    fatal: [],
    finished: 0,
    counter: [],
    cue: [],
    breaks: [],
    idle: [],
    timeouts: 0,
  };
  const root = { dataset: {}, parentElement: { clientWidth: 640 } };
  const canvas = { style: {}, getContext: () => ctxStub, focus: () => {} };
  const game = new Game({
    root,
    canvas,
    token: "tok-abcdefghijklmnopqrstuvwxyz",
    practiceTrials: 1,
    onStatus: (t) => out.status.push(t),
    onFatal: (t) => out.fatal.push(t),
    onFinished: () => {
      out.finished += 1;
    },
    onCounter: (t) => out.counter.push(t),
    onCue: (t) => out.cue.push(t),
    onBreak: (info) => out.breaks.push(info),
    onIdle: (shown) => out.idle.push(shown),
    onIdleTimeout: () => {
      out.timeouts += 1;
    },
    payment: { base_usd: 1.5, bonus_per_point_usd: 0.01, bonus_cap_usd: 1, reference_cost: 180 },
    ...extra,
  });
  const press = (key, o = {}) => game.onKeyDown({ key, preventDefault: () => {}, ...o });
  return { game, root, out, press, store, socket: () => FakeSocket.all.at(-1) };
}

let store;
beforeEach(() => {
  store = install();
});
afterEach(uninstall);

test("the URL has no token; the hello has it; keys go after the state with the episode", () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  assert.equal(ws.url, "ws://127.0.0.1:8000/ws");
  ws.open();
  const { page, ...hello } = ws.sent[0];
  assert.deepEqual(hello, {
    type: "hello",
    token: "tok-abcdefghijklmnopqrstuvwxyz",
    episode: null,
    last_ack: -1,
    reload: true,
  });
  assert.match(page, /^[0-9a-f]{24}$/, "the page's own id, random per page load");
  assert.notEqual(makeGame(store).game.proto.connection.page, page);
  assert.equal(g.root.dataset.ready, "0");
  g.press("ArrowRight"); // nothing shown yet
  assert.equal(ws.of("key").length, 0);
  ws.recv(state("E1"));
  assert.equal(g.root.dataset.phase, "playing");
  assert.equal(g.root.dataset.ready, "1");
  assert.equal(g.root.dataset.episode, "E1");
  assert.deepEqual(g.out.counter, ["Practice"]);
  g.press("ArrowRight");
  assert.deepEqual(ws.of("key").map((k) => [k.episode, k.seq, k.key]), [["E1", 0, "right"]]);
  assert.equal(g.root.dataset.ready, "0");
});

test("one key in flight, one queued, more ignored; the queued one goes after the animation", () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1"));
  g.press("ArrowRight");
  g.press(" ");
  g.press("ArrowLeft");
  assert.equal(ws.of("key").length, 1);
  ws.recv(step("E1", 0));
  assert.equal(ws.of("key").length, 1, "not during the animation");
  assert.equal(g.root.dataset.steps, "0");
  advance(200);
  assert.equal(g.root.dataset.steps, "1");
  assert.deepEqual(ws.of("key").map((k) => [k.seq, k.key]), [[0, "right"], [1, "rotate"]]);
  ws.recv({ type: "ack", episode: "E1", seq: 1 });
  assert.equal(g.root.dataset.acked, "1");
});

test("the end of a trial: no key meanwhile goes into the next one", () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1"));
  g.press("ArrowRight");
  ws.recv(step("E1", 0, { done: true, reached: true }));
  g.press("ArrowRight"); // during the last animation
  ws.recv({ type: "ack", episode: "E1", seq: 0 });
  ws.recv(state("E2", 0, { trial: 1, practice: false }));
  g.press("ArrowRight"); // still on screen: the end of E1
  advance(200);
  assert.equal(g.root.dataset.phase, "between");
  g.press("ArrowDown"); // on the end screen
  g.press("Enter"); // too early: the end screen takes no "go on" for a second
  assert.equal(g.root.dataset.episode, "E1");
  advance(1400);
  assert.equal(g.root.dataset.episode, "E1", "the end screen waits for the worker");
  g.press("Enter");
  assert.equal(g.root.dataset.episode, "E2");
  assert.equal(g.root.dataset.phase, "playing");
  assert.equal(g.root.dataset.ready, "1");
  assert.deepEqual(g.out.counter.at(-1), "Trial 1 of 1");
  assert.deepEqual(ws.of("key").map((k) => [k.episode, k.seq]), [["E1", 0]]);
  // every one of those keys is in E1's input log, with what became of it
  advance(1100); // the input log's batch (LOG_BATCH_MS)
  const logged = ws.of("inputs").flatMap((f) => f.keys.map((k) => [f.episode, k.outcome, k.reason]));
  assert.deepEqual(logged, [
    ["E1", "sent", null],
    ["E1", "ignored", "trial_over"],
    ["E1", "ignored", "trial_over"],
    ["E1", "ignored", "trial_over"],
  ]);
});

test("a trial's end screen: its figures from the next state, the bonus rule, Enter to go on", () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1", 0, { trial: 1, practice: false, trials: 3 }));
  g.press("ArrowRight");
  ws.recv(step("E1", 0, { done: true, reached: true }));
  advance(300);
  let shown = g.out.breaks.at(-1);
  assert.equal(shown.title, "Trial 1 of 2 done");
  assert.equal(shown.ready, false, "no next state yet, and the pause is not over");
  assert.equal(g.root.dataset.endScreen, "waiting");
  const ended = { trial: 1, practice: false, reached: true, keys: 12, time: 16, cost: 28 };
  ws.recv({ type: "ack", episode: "E1", seq: 0 });
  ws.recv(state("E2", 0, { trial: 2, practice: false, trials: 3, ended, scored_cost: 28 }));
  shown = g.out.breaks.at(-1);
  assert.ok(
    shown.lines.includes("This trial: 12 keys and 16 time units of moves, a cost of 28 (lower is better)."),
    shown.lines,
  );
  assert.ok(shown.lines.some((l) => l.startsWith("Your cost so far, after 1 of 2 trials: 28. ")));
  assert.ok(
    shown.lines.some((l) =>
      l.endsWith("$0.01 for every unit by which your cost over both trials stays below 180, up to $1.00."),
    ),
  );
  assert.ok(!shown.lines.some((l) => /point/.test(l)), "a cost is not called points");
  assert.ok(shown.lines.includes("Next: trial 2 of 2."));
  assert.equal(g.root.dataset.endScreen, "waiting", "its second is not over");
  advance(1000);
  assert.equal(g.out.breaks.at(-1).ready, true);
  assert.equal(g.out.breaks.at(-1).hint, "Press Enter or click the button to go on.");
  assert.equal(g.root.dataset.endScreen, "ready");
  g.game.proceed(); // the button
  assert.equal(g.out.breaks.at(-1), null);
  assert.equal(g.root.dataset.endScreen, "none");
  assert.equal(g.root.dataset.episode, "E2");
  assert.equal(g.root.dataset.phase, "playing");
});

test("a one-trial study's last end screen counts one trial, in the singular, as a cost", () => {
  const g = makeGame(store); // one practice round, then the one scored trial
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1", 0, { trial: 1, practice: false, trials: 2 }));
  g.press("ArrowRight");
  ws.recv(step("E1", 0, { done: true, reached: true }));
  ws.recv({ type: "ack", episode: "E1", seq: 0 });
  const ended = { trial: 1, practice: false, reached: true, keys: 1, time: 1, cost: 2 };
  ws.recv({ type: "state", finished: true, trials: 2, acked: -1, ended, scored_cost: 2 });
  advance(1300);
  const shown = g.out.breaks.at(-1);
  assert.equal(shown.title, "Trial 1 of 1 done");
  assert.deepEqual(shown.lines, [
    "Goal reached!",
    "This trial: 1 key and 1 time unit of moves, a cost of 2 (lower is better).",
    "Your cost in the scored trial: 2. Your bonus: $1.00, paid once your work is approved.",
    "All trials done. A few questions follow.",
  ]);
  assert.equal(shown.button, "Continue to the questions");
});

test("four taps 70 ms apart: four keydowns logged, four moves", () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  const rows = ["S.....", "......"];
  ws.recv(state("E1", 0, { map: { ...state("E1").map, rows, width: 6, height: 2 } }));
  let answered = 0;
  const serve = () => {
    // a server that answers each new key with its step at once (moves are 140 ms on screen)
    for (const k of ws.of("key").slice(answered)) ws.recv(step("E1", k.seq));
    answered = ws.of("key").length;
  };
  for (let i = 0; i < 4; i++) {
    g.press("ArrowRight");
    serve();
    advance(70);
    serve();
  }
  for (let t = 0; t < 1000; t += 10) {
    advance(10);
    serve();
  }
  assert.deepEqual(
    ws.of("key").map((k) => [k.seq, k.press]),
    [
      [0, 0],
      [1, 1],
      [2, 2],
      [3, 3],
    ],
  );
  const logged = ws.of("inputs").flatMap((f) => f.keys.map((k) => [k.outcome, k.reason]));
  assert.deepEqual(logged, [
    ["sent", null],
    ["queued", "moving"],
    ["queued", "moving"],
    ["queued", "moving"],
  ]);
});

test("an auto-repeated key never piles up moves", () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1"));
  g.press("ArrowRight");
  g.press("ArrowRight", { repeat: true });
  g.press("ArrowRight", { repeat: true });
  advance(1100); // the input log's batch (LOG_BATCH_MS)
  const logged = ws.of("inputs").flatMap((f) => f.keys.map((k) => [k.repeat, k.outcome, k.reason]));
  assert.deepEqual(logged, [[false, "sent", null], [true, "ignored", "repeat"], [true, "ignored", "repeat"]]);
});

test("are you still there: a prompt after the study's seconds, a key answers it, then the end", () => {
  const g = makeGame(store, { idle: { promptSeconds: 30, timeoutMinutes: 2 } });
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1"));
  let answered = 0;
  const wait = (ms) => {
    // a server that answers every ping at once
    for (let t = 0; t < ms; t += 100) {
      advance(100);
      for (const f of ws.of("ping").slice(answered)) ws.recv({ type: "pong", nonce: f.nonce });
      answered = ws.of("ping").length;
    }
  };
  wait(29_000);
  assert.deepEqual(g.out.idle, []);
  assert.equal(g.root.dataset.idle, "0");
  wait(1500);
  assert.deepEqual(g.out.idle, [true]);
  assert.equal(g.root.dataset.idle, "1", "the documented signal that the prompt shows");
  g.press("ArrowRight"); // answers the prompt: logged as paused, not sent
  assert.deepEqual(g.out.idle, [true, false]);
  assert.equal(g.root.dataset.idle, "0");
  assert.equal(ws.of("key").length, 0);
  const events = ws.of("event").map((e) => [e.kind, e.data.phase]);
  assert.deepEqual(events, [["idle", "prompt"], ["idle", "back"]]);
  wait(119_000);
  assert.equal(g.out.timeouts, 0, "two minutes from the last key, not from the prompt");
  wait(1500);
  assert.equal(g.out.timeouts, 1);
  assert.deepEqual(ws.of("event").at(-1).data.phase, "timeout");
  // (not acknowledged here, so sent again every few seconds: one keydown, n = 0)
  const logged = new Map(
    ws.of("inputs").flatMap((f) => f.keys.map((k, i) => [`${f.episode}:${f.first + i}`, k.reason])),
  );
  assert.deepEqual([...logged], [["E1:0", "paused"]]);
});

test("a dropped socket reconnects with backoff and says so; the hello says reload: false", () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1"));
  g.press("ArrowRight");
  ws.drop(1006);
  assert.equal(g.root.dataset.phase, "reconnecting");
  assert.match(g.out.status.at(-1), /^Connection lost \u2014 reconnecting in 0\.\d s/);
  advance(300);
  const ws2 = g.socket();
  assert.notEqual(ws2, ws);
  ws2.open();
  assert.deepEqual(ws2.sent[0], {
    type: "hello",
    token: "tok-abcdefghijklmnopqrstuvwxyz",
    episode: "E1",
    last_ack: -1,
    reload: false,
    page: ws.sent[0].page, // the same page: it goes on numbering its keydowns
  });
  ws2.recv(state("E1", 0));
  assert.deepEqual(ws2.of("key").map((k) => [k.episode, k.seq]), [["E1", 0]], "re-sent");
  assert.equal(g.root.dataset.phase, "playing");
});

test("a stalled socket (no pong in 5 s) is dropped and replaced", () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1"));
  // the page pings at once for the round trip; the server never answers
  advance(5000);
  assert.match(g.out.status.join("\n"), /Connection lost \u2014 reconnecting/);
  assert.equal(ws.closedWith, 4000);
  advance(300);
  assert.equal(FakeSocket.all.length, 2);
});

test("a reload resumes: the hello names the stored episode and last ack", () => {
  const first = makeGame(store);
  first.game.start();
  const ws = first.socket();
  ws.open();
  ws.recv(state("E1", 3));
  first.press("ArrowRight");
  ws.recv(step("E1", 3));
  ws.recv({ type: "ack", episode: "E1", seq: 3 });
  // the page reloads: a new Game on the same sessionStorage
  const again = makeGame(store);
  again.game.start();
  again.socket().open();
  const hello = again.socket().sent[0];
  assert.equal(hello.episode, "E1");
  assert.equal(hello.last_ack, 3);
  assert.equal(hello.reload, true);
});

test("4409 stops the game with its message and never reconnects", () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1"));
  ws.drop(4409);
  advance(60_000);
  assert.equal(FakeSocket.all.length, 1);
  assert.deepEqual(g.out.fatal, ["The task was opened in another tab or window: continue there."]);
  assert.equal(g.root.dataset.phase, "stopped");
});

/** Let the page's promises (fetch and its answer) settle. */
async function settled() {
  for (let i = 0; i < 5; i++) await new Promise((resolve) => setImmediate(resolve));
}

test("a page whose game stopped (4409) logs the keys pressed on it, `stopped`, over HTTP", async () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1", 0, { presses: 7 }));
  g.press("ArrowRight"); // sent: keydown 7, not logged yet (the batch waits a second)
  ws.drop(4409); // another tab took over
  assert.equal(g.root.dataset.phase, "stopped");
  await settled();
  // what the page held goes at once, with the token, not over a socket
  assert.equal(http.calls.length, 1);
  assert.equal(http.calls[0].url, "/api/inputs");
  assert.equal(http.calls[0].init.headers.Authorization, "Bearer tok-abcdefghijklmnopqrstuvwxyz");
  assert.deepEqual(
    [http.calls[0].body.episode, http.calls[0].body.first, http.calls[0].body.keys.map((k) => k.outcome)],
    ["E1", 7, ["sent"]],
  );
  g.press("ArrowLeft"); // on "The game stopped"
  g.press(" ");
  assert.equal(ws.of("key").length, 1, "never sent as keys");
  advance(1100); // the input log's batch
  await settled();
  assert.equal(http.calls.length, 2);
  const late = http.calls[1].body;
  assert.deepEqual(
    [late.episode, late.first, late.keys.map((k) => [k.key, k.outcome, k.reason])],
    ["E1", 8, [["left", "ignored", "stopped"], ["rotate", "ignored", "stopped"]]],
  );
  assert.deepEqual(g.game.proto.log, [], "logged: nothing left to keep");
  advance(60_000);
  await settled();
  assert.equal(http.calls.length, 2, "nothing is sent again once logged");
  assert.equal(FakeSocket.all.length, 1, "and the page never reconnects");
});

test("a stopped page whose token was retired keeps its log for a reload and stops asking", async () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1"));
  http.answer = () => ({ status: 401, json: { detail: "retired" } });
  ws.drop(4401);
  g.press("ArrowLeft");
  advance(1100); // the batch goes: refused
  await settled();
  advance(10_000);
  await settled();
  assert.equal(http.calls.length, 1, "refused once: not asked again");
  assert.deepEqual(
    g.game.proto.log.map((e) => [e.n, e.reason]),
    [[0, "stopped"]],
    "kept (in sessionStorage too), sent if the tab is reloaded",
  );
  const kept = [...store.entries()].find(([k]) => k.endsWith(":log"));
  assert.equal(JSON.parse(kept[1]).entries.length, 1);
});

test("finished: the survey opens after the last animation, the socket is closed", () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1"));
  g.press("ArrowRight");
  ws.recv(step("E1", 0, { done: true, reached: true }));
  ws.recv({ type: "ack", episode: "E1", seq: 0 });
  ws.recv({ type: "state", finished: true, trials: 2, acked: -1 });
  assert.equal(g.out.finished, 0, "not before the goal is seen reached");
  advance(2000);
  assert.equal(g.out.finished, 0, "the last end screen waits for the worker");
  assert.equal(g.out.breaks.at(-1).button, "Continue to the questions");
  g.press("Enter");
  assert.equal(ws.closedWith, 1000);
  assert.equal(g.out.finished, 1);
  assert.equal(g.root.dataset.phase, "finished");
  g.press("ArrowRight"); // on the survey: not the game's any more
  advance(60_000);
  assert.equal(FakeSocket.all.length, 1);
  assert.equal(http.calls.length, 0, "nothing is logged after the end");
});

test("no answer for a second says so, keys kept; an answer clears it", () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1"));
  // the page pings at once for the round trip; no answer comes
  advance(999);
  assert.notEqual(g.root.dataset.link, "suspect");
  advance(1);
  assert.equal(g.root.dataset.link, "suspect");
  assert.equal(g.out.status.at(-1), "Connection problem: your keys are kept and will be sent.");
  assert.equal(g.root.dataset.phase, "playing", "keys are still taken");
  ws.recv({ type: "pong", nonce: ws.of("ping")[0].nonce });
  assert.equal(g.root.dataset.link, "connected");
  assert.equal(g.out.status.at(-1).startsWith("Connected"), true);
});

test("the wait before a reconnect is counted down in the status line", () => {
  const random = Math.random;
  Math.random = () => 0.5; // the backoff's jitter, fixed: the 4th wait is 2 s x 0.75
  try {
    const g = makeGame(store);
    g.game.start();
    for (let i = 0; i < 4; i++) {
      // four closes in a row, no ack between: the waits are 0.19, 0.38, 0.75, 1.5 s
      const ws = g.socket();
      ws.open();
      ws.drop(1006);
      if (i < 3) advance(1100);
    }
    const before = g.out.status.length;
    const sockets = FakeSocket.all.length;
    advance(1600); // the whole wait, and the reconnect
    assert.equal(FakeSocket.all.length, sockets + 1, "reconnected after the wait");
    const shown = g.out.status.slice(before - 1).filter((t) => t.includes("reconnecting in"));
    const waits = shown.map((t) => Number(/in ([\d.]+) s/.exec(t)[1]));
    assert.deepEqual(waits, [2, 1], `${shown}`); // then "reconnecting…" as it connects
  } finally {
    Math.random = random;
  }
});

test("the first assisted trial is announced once, before any switch; practice and direct are not", () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  const intro = /^From now on the system may switch the robot\u2019s mode for you/;
  ws.recv(state("E0", 0, { trials: 4, assisted: false }));
  assert.ok(!g.out.cue.some((t) => intro.test(t)), "practice");
  ws.recv(state("E1", 0, { trial: 1, trials: 4, practice: false, assisted: false }));
  assert.ok(!g.out.cue.some((t) => intro.test(t)), "a direct trial");
  advance(2000);
  ws.recv(state("E2", 0, { trial: 2, trials: 4, practice: false, assisted: true }));
  advance(2000);
  assert.equal(g.out.cue.filter((t) => intro.test(t)).length, 1);
  ws.recv(state("E3", 0, { trial: 3, trials: 4, practice: false, assisted: true }));
  advance(2000);
  assert.equal(g.out.cue.filter((t) => intro.test(t)).length, 1, "said once");
  // a reload (a new page on the same sessionStorage) does not say it again
  const again = makeGame(store);
  again.game.start();
  again.socket().open();
  again.socket().recv(state("E3", 0, { trial: 3, trials: 4, practice: false, assisted: true }));
  assert.ok(!again.out.cue.some((t) => intro.test(t)));
});

test("the server's min_key_interval_ms (the page data's limits) paces a refused key", () => {
  const g = makeGame(store, { minKeyIntervalMs: 100 });
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1"));
  g.press("ArrowRight");
  ws.recv({ type: "error", code: "too_fast", message: "slow down", seq: 0, episode: "E1" });
  advance(199);
  assert.equal(ws.of("key").length, 1);
  advance(1);
  assert.equal(ws.of("key").length, 2, "again after twice the server's interval");
});

test("a tap typed ahead of an automatic switch says so: seen, shown_ms when the turn ended", () => {
  const realNow = Date.now;
  Date.now = () => 1_700_000_000_000 + clock.t; // the page's wall clock, on the fake one
  try {
    const g = makeGame(store);
    g.game.start();
    const ws = g.socket();
    ws.open();
    ws.recv(state("E1"));
    advance(16);
    g.game.draw(); // the first frame that shows it (the stand-in has no frames of its own)
    advance(84);
    g.press("ArrowRight");
    advance(80);
    // the move (140 ms) with the system's switch (550 ms) turning the robot meanwhile:
    // over at 1180 + 550 (animation.js planStep(...).end)
    ws.recv(step("E1", 0, { action: "switch", mode: "V" }));
    advance(300);
    g.press("ArrowUp"); // typed ahead: the robot is still turning
    advance(249);
    g.game.draw(); // a frame before the end
    assert.equal(ws.of("key").length, 1, "not while the switch animates");
    advance(1);
    g.game.draw(); // the frame that draws the end pose ends the animation
    const keys = ws.of("key");
    assert.equal(keys.length, 2);
    const wall = (t) => 1_700_000_000_000 + t;
    assert.deepEqual(
      [keys[0].seen, keys[0].shown_ms, keys[0].client_ms, keys[0].rtt_ms],
      [-1, wall(1016), wall(1100), undefined],
    );
    assert.deepEqual(
      [keys[1].seen, keys[1].shown_ms, keys[1].client_ms, keys[1].rtt_ms, keys[1].queued],
      [-1, wall(1730), wall(1480), 80, 0],
    );
    assert.ok(keys[1].seen < keys[1].seq - 1, "typed ahead of step 0's result");
    // the last step: its display in the input log
    advance(50);
    ws.recv(step("E1", 1, { effect: "moved", x: 1, y: 1, mode: "V", done: true, reached: true }));
    advance(140);
    g.game.draw();
    advance(1100);
    const shown = ws.of("inputs").find((f) => f.shown)?.shown;
    assert.deepEqual(shown, { seq: 1, client_ms: wall(1920), rtt_ms: 50 });
    const seen = ws.of("inputs").flatMap((f) => f.keys.map((k) => k.seen));
    assert.deepEqual(seen, [-1, -1]);
  } finally {
    Date.now = realNow;
  }
});

test("without frames (a hidden tab) a step's animation still ends, END_FALLBACK_MS late", () => {
  const realNow = Date.now;
  Date.now = () => 1_700_000_000_000 + clock.t;
  try {
    const g = makeGame(store);
    g.game.start();
    const ws = g.socket();
    ws.open();
    ws.recv(state("E1"));
    g.press("ArrowRight");
    g.press("ArrowRight"); // waits for the first one's animation
    ws.recv(step("E1", 0)); // at 1000: a 140 ms move
    advance(140 + END_FALLBACK_MS - 1);
    assert.equal(ws.of("key").length, 1);
    advance(1);
    assert.equal(ws.of("key").length, 2);
    assert.equal(ws.of("key")[1].shown_ms, 1_700_000_000_000 + 1000 + 140 + END_FALLBACK_MS);
    assert.equal("shown_ms" in ws.of("key")[0], false, "no frame ever drew the trial's start");
  } finally {
    Date.now = realNow;
  }
});

test("planned steps catch up: moves drawn faster with keys behind, under a switch's turn", () => {
  const realNow = Date.now;
  Date.now = () => 1_700_000_000_000 + clock.t;
  try {
    const open = { ...MAP, rows: ["....", "....", "...1"], goals: [[3, 2]] };
    const g = makeGame(store);
    g.game.start();
    const ws = g.socket();
    ws.open();
    const moves = { left: "keep", right: "keep", up: "keep", down: "keep", rotate: "keep" };
    ws.recv(state("E1", 0, { map: open, plan: { ...moves, right: "switch" } }));
    advance(16);
    g.game.draw();
    advance(84);
    g.press("ArrowRight"); // at 1100: drawn at once, with the planned switch
    const first = g.game.anim;
    assert.deepEqual([first.moveMs, first.hold - first.start, first.end - first.start], [140, 140, 550]);
    advance(50);
    g.press("ArrowDown"); // at 1150 and 1160: sent at once, no plan for them yet
    advance(10);
    g.press("ArrowDown");
    assert.equal(ws.of("key").length, 3, "planned keys go while the page draws");
    advance(40);
    ws.recv(step("E1", 0, { action: "switch", mode: "V", plan: moves })); // at 1200: again
    advance(40);
    g.game.draw(); // at 1240: step 0's move is over, its turn goes on
    assert.ok(g.game.turn, "the turn is still drawn");
    const second = g.game.anim;
    assert.equal(second.start, 1240, "the next move begins under the turn");
    assert.equal(second.moveMs, 70, "one key behind it: drawn in half its time");
    assert.equal(g.game.stepsShown, 0, "nothing has finished drawing while the robot turns");
    ws.recv(step("E1", 1, { x: 1, y: 1, mode: "V", plan: moves }));
    advance(70);
    g.game.draw(); // at 1310: step 1's move is over; step 2 (no key behind) in full
    assert.equal(g.game.anim.moveMs, 140);
    g.press(" "); // at 1310: a rotation waits for the turn
    advance(200);
    ws.recv(step("E1", 2, { x: 1, y: 2, mode: "V", plan: moves }));
    g.game.draw(); // at 1510: step 2 is over, still under the turn; the rotation waits
    assert.equal(g.game.anim, null);
    assert.equal(g.game.stepsShown, 0);
    advance(140);
    g.game.draw(); // at 1650: the turn is over: steps 0, 1 and 2 have finished drawing
    assert.equal(g.game.turn, null);
    assert.equal(g.game.stepsShown, 3);
    assert.equal(g.game.anim.start, 1650, "the rotation begins once the turn has ended");
    assert.equal(g.game.anim.rotateMs, 160);
    const screen = g.game.proto.screen;
    const wall = (t) => 1_700_000_000_000 + t;
    assert.deepEqual(
      [0, 1, 2].map((s) => screen.shownMs("E1", s)),
      [wall(1650), wall(1650), wall(1650)],
    );
    const keys = ws.of("key");
    assert.deepEqual(
      keys.map((k) => k.seen),
      [-1, -1, -1, -1],
      "every key pressed before the switch's turn had ended",
    );
    assert.ok(keys.slice(1).every((k) => !("shown_ms" in k)), "sent before the step before");
    // so the input log says those displays (docs/protocol.md, "What was on the screen")
    advance(1100);
    const told = ws.of("inputs").flatMap((f) => f.drawn ?? []);
    assert.deepEqual(
      told.map((d) => [d.seq, d.client_ms]),
      [0, 1, 2].map((q) => [q, wall(1650)]),
    );
    assert.equal(told[0].rtt_ms, 100, "key 0 went at 1100, its step came at 1200");
  } finally {
    Date.now = realNow;
  }
});

test("without planned steps nothing catches up: a switch holds the page to its end", () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  ws.recv(state("E1"));
  g.press("ArrowRight");
  g.press("ArrowRight");
  ws.recv(step("E1", 0, { action: "switch", mode: "V" }));
  const a = g.game.anim;
  assert.equal(a.hold, a.end);
  assert.equal(a.moveMs, 140, "a key waits behind it, drawn in full all the same");
  assert.equal(g.game.turn, null);
});

test("with catch-up the move drawn under a switch's turn leaves its explanation in view", () => {
  const g = makeGame(store);
  g.game.start();
  const ws = g.socket();
  ws.open();
  const open = { ...MAP, rows: ["....", "....", "...1"], goals: [[3, 2]] };
  const moves = { left: "keep", right: "keep", up: "keep", down: "keep", rotate: "keep" };
  ws.recv(state("E1", 0, { map: open, practice: false, plan: { ...moves, right: "switch" } }));
  g.press("ArrowRight"); // drawn at once, switched to V
  assert.match(g.out.cue.at(-1), /switched the robot to vertical/);
  ws.recv(step("E1", 0, { action: "switch", mode: "V", plan: moves }));
  g.press("ArrowDown"); // drawn once step 0's move is over, under its turn
  advance(140);
  g.game.draw();
  assert.ok(g.game.turn && g.game.anim, "a move under the turn");
  assert.match(g.out.cue.at(-1), /switched the robot to vertical/, "not blanked by the move");
  advance(2500);
  assert.equal(g.out.cue.at(-1), "", "gone after its time");
  g.press("ArrowUp");
  g.press("ArrowRight"); // along the wrong axis: its own message, then a move clears it
  ws.recv(step("E1", 1, { x: 1, y: 1, mode: "V", plan: moves }));
  ws.recv(step("E1", 2, { x: 1, y: 0, mode: "V", plan: moves }));
  ws.recv(step("E1", 3, { effect: "wrong_axis", x: 1, y: 0, mode: "V", plan: moves }));
  advance(400);
  g.game.draw();
  assert.match(g.out.cue.at(-1), /vertical: use/);
});
