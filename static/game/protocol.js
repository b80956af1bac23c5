// The client side of the game socket (docs/protocol.md) as a state machine with no DOM,
// no `window`, no WebSocket and no timers of its own, so that Node can test every rule
// (tests/js/protocol.test.mjs). Everything outside comes in by injection:
//
// - `send(frame)`: put one frame (a plain object) on the current socket;
// - `now()`: a monotonic clock in ms (performance.now() in the page), `wallMs()`: the
//   wall clock for `client_ms` (Date.now()), `random()`: the backoff's jitter;
// - `hooks`: what the page is told (a state to show, a step to animate, the link's
//   status, ...) and asked (`open()` a socket, `close()` the current one, `wake(at)`:
//   call `tick()` at time `at`).
//
// The page calls `start()`, then `opened()`, `received(text)` and `closed(code)` for its
// socket, `keydown(key, ...)` for every game key pressed, `logEvent(kind, data)`,
// `setViewBusy(busy)` while it animates, and `tick()` when woken.

/** The five keys, in the engine's order (server/study/protocol.py KEYS). */
export const KEYS = Object.freeze(["left", "right", "up", "down", "rotate"]);

export const PING_QUIET_MS = 1000; // heartbeat: a ping when nothing came for this long
export const SUSPECT_MS = 1000; // no frame this long after a ping or key: "connection problem"
export const STALL_MS = 5000; // no frame this long after a ping, hello or key: stalled
export const CONNECT_TIMEOUT_MS = 10000; // a socket that never opens counts as stalled
export const BACKOFF_MIN_MS = 250;
export const BACKOFF_MAX_MS = 8000;
export const TOO_FAST_RESEND_MS = 60; // the server's min_key_interval_ms is 30 by default
export const RATE_LIMITED_RESEND_MS = 1000; // the socket's frame budget refills per second
export const KEY_GAP_MS = 40; // between re-sent keys: each is a fresh key to the server
export const MAX_QUEUED_EVENTS = 50;
// The key policy (docs/game.md, "Keys"): one key in flight, at most this many waiting
export const MAX_QUEUED_KEYS = 3;
// The input log (docs/protocol.md, "The input log")
export const LOG_BATCH_MS = 1000; // keydowns gather this long before an `inputs` frame
export const LOG_RESEND_MS = 3000; // an `inputs` frame not `logged` by then goes again
export const LOG_FRAME_KEYS = 32; // keydowns in one `inputs` frame (the server's limit)
export const LOG_KEPT = 2000; // unacknowledged keydowns kept (the oldest go beyond)
export const LOG_EPISODES = 8; // episodes whose keydown count is remembered
export const LOG_MAX_N = 100000; // an episode's log holds keydowns 0 to this - 1 (the server's)
export const MAX_PINGS = 20; // ping nonces remembered for the round-trip time

/** Close codes after which the page must not reconnect (docs/protocol.md). */
export const NO_RECONNECT = Object.freeze(new Set([4401, 4403, 4409]));
/** The code the page itself uses when it drops a stalled socket (never sent by a server). */
export const CLOSE_STALLED = 4000;

const MESSAGES = {
  4401:
    "This session is no longer valid: it expired, or the task was resumed in another " +
    "browser. Reload this page to continue here.",
  4403: "Your part in this study has ended.",
  4409: "The task was opened in another tab or window: continue there.",
  1003: "The game sent a frame the server does not accept (binary).",
  1009: "The game sent a frame that is too large for the server.",
};

/**
 * The link's phases, as `hooks.link({phase, ...})` reports them:
 * - `connecting`: a socket was asked for and has not opened yet;
 * - `syncing`: `hello` sent, its `state` not here yet (keys wait);
 * - `connected`: a `state` arrived, keys flow (also: frames came again after `suspect`);
 * - `suspect`: no frame within SUSPECT_MS of a ping or key, or the browser went offline:
 *   the socket may be dead (keys are kept); a frame brings `connected` back;
 * - `stalled`: no frame within STALL_MS of a ping, hello or key (a `reconnecting` follows);
 * - `reconnecting`: the socket is gone, the next one opens after `delayMs`;
 * - `stopped`: no more connections (finished, or a close that forbids reconnecting).
 */
export class GameProtocol {
  /**
   * @param {object} o
   * @param {string} o.token                 the participant's session token (sent in hello)
   * @param {(frame: object) => void} o.send
   * @param {() => number} o.now             monotonic ms
   * @param {() => number} [o.wallMs]        wall-clock ms for client_ms
   * @param {() => number} [o.random]        in [0, 1): the backoff's jitter
   * @param {string|null} [o.episode]        the episode this page played before a reload
   * @param {number} [o.lastAck]             its last acknowledged seq
   * @param {boolean} [o.reload]             the page was (re)loaded: true until a `state`
   * @param {{entries?: object[], counts?: object}} [o.log] the input log kept over a reload
   * @param {object} [o.hooks]
   */
  constructor(o) {
    this.token = o.token;
    this.sendFrame = o.send;
    this.now = o.now;
    this.wallMs = o.wallMs ?? o.now;
    this.random = o.random ?? Math.random;
    this.hooks = o.hooks ?? {};

    this.link = "idle"; // idle, connecting, open (hello sent), synced, waiting, stopped
    this.freshPage = o.reload ?? true;
    this.attempt = 0; // closes since the last acknowledged key: the backoff's exponent
    this.reconnectAt = null;
    this.connectSince = null;
    this.probeAt = null; // when the oldest frame still waiting for any answer was sent
    this.suspect = false; // reported `suspect`: no answer within SUSPECT_MS, or offline
    this.nextPingAt = null;
    this.pingNonce = 0;
    this.pings = new Map(); // nonce -> sent at
    this.rtt = null;
    this.events = []; // event frames waiting for a hello
    this.closeMessage = null; // the text of `excluded` / `bad_token`, shown at the close

    this.episode = o.episode ?? null; // the episode being played (from the last state)
    this.acked = this.episode === null ? -1 : (o.lastAck ?? -1); // of this.episode
    this.view = null; // the state as shown: the last `state` with the steps shown since
    this.shown = -1; // the highest seq of this.episode whose effect is in this.view
    this.nextSeq = 0;
    this.pending = []; // {episode, seq, key, client_ms, stepped, dueAt}: not yet acked
    this.queue = []; // {key, press}: keys pressed while busy, sent in order (MAX_QUEUED_KEYS)
    // the input log: keydowns not yet `logged` ({episode, n, key, client_ms, repeat,
    // outcome, reason, sentAt}), each episode's next keydown number, and keydowns
    // pressed before any episode was known
    const saved = o.log ?? {};
    this.log = Array.isArray(saved.entries)
      ? saved.entries.filter((e) => e && typeof e.episode === "string").map((e) => ({ ...e, sentAt: null }))
      : [];
    this.counts = new Map(Object.entries(saved.counts ?? {}).filter(([, v]) => Number.isInteger(v)));
    this.early = [];
    this.logDueAt = this.log.length ? 0 : null;
    this.resync = false; // a write failed: keys wait for the state that follows
    this.viewBusy = false; // the page is animating or holding: no fresh key goes out
    this.finished = false;
  }

  // --- the socket's life ----------------------------------------------------------------

  /** Open the first connection. */
  start() {
    if (this.link !== "idle") return;
    this.connect();
    this.settle();
  }

  /** Stop for good (the page is done with the game): close, never reconnect. */
  stop() {
    if (this.link === "stopped") return;
    this.flushLog(true); // what is still unsent: the server stores it before the close
    const hadSocket = this.link === "open" || this.link === "synced" || this.link === "connecting";
    this.link = "stopped";
    this.clearTimers();
    if (hadSocket) this.call("close", 1000);
    this.settle();
  }

  /** The page's socket opened: say hello. */
  opened() {
    if (this.link !== "connecting") return;
    this.link = "open";
    this.connectSince = null;
    this.resync = false;
    this.sendHello();
    for (const frame of this.events.splice(0)) this.sendFrame(frame);
    this.nextPingAt = this.now() + PING_QUIET_MS;
    this.report("syncing");
    this.settle();
  }

  /** A text frame from the server. */
  received(text) {
    if (this.link !== "open" && this.link !== "synced") return;
    this.probeAt = null; // any frame proves the connection is alive
    this.nextPingAt = this.now() + PING_QUIET_MS;
    if (this.suspect) {
      this.suspect = false;
      if (this.link === "synced") this.report("connected");
    }
    let msg;
    try {
      msg = JSON.parse(text);
    } catch {
      this.call("warn", "the server sent a frame that is not JSON");
      return;
    }
    if (msg === null || typeof msg !== "object") return;
    this.dispatch(msg);
    this.settle();
  }

  /** The page's socket closed (by the server, the network or the page). */
  closed(code, reason = "") {
    if (this.link === "stopped" || this.link === "waiting" || this.link === "idle") return;
    this.dropLink(code, reason);
    this.settle();
  }

  /** Run what is due: key re-sends, the heartbeat, stall detection, a reconnect. */
  tick() {
    const t = this.now();
    if (this.link === "waiting" && this.reconnectAt !== null && t >= this.reconnectAt) {
      this.connect();
    } else if (this.link === "connecting" && t - this.connectSince >= CONNECT_TIMEOUT_MS) {
      this.stalled();
    } else if (this.isOpen() && this.probeAt !== null && t - this.probeAt >= STALL_MS) {
      this.stalled();
    } else if (this.isOpen()) {
      // (not for a hello: its answer waits for the database, slow under load)
      const late = this.probeAt !== null && t - this.probeAt >= SUSPECT_MS;
      if (late && !this.suspect && this.link === "synced") {
        this.suspect = true;
        this.report("suspect");
      }
      if (this.probeAt === null && this.nextPingAt !== null && t >= this.nextPingAt) this.ping();
      this.flush();
      if (this.logDueAt !== null && t >= this.logDueAt) this.flushLog();
    }
    this.settle();
  }

  /** When `tick()` should run next (monotonic ms), or null. */
  wakeAt() {
    const times = [];
    if (this.link === "waiting") times.push(this.reconnectAt);
    if (this.link === "connecting") times.push(this.connectSince + CONNECT_TIMEOUT_MS);
    if (this.isOpen()) {
      if (this.probeAt !== null) times.push(this.probeAt + STALL_MS);
      if (this.probeAt !== null && !this.suspect && this.link === "synced") {
        times.push(this.probeAt + SUSPECT_MS);
      }
      if (this.probeAt === null && this.nextPingAt !== null) times.push(this.nextPingAt);
      if (!this.resync) {
        for (const k of this.pending) if (k.dueAt !== null) times.push(k.dueAt);
      }
      if (this.link === "synced") times.push(this.logDueAt);
    }
    const due = times.filter((x) => x !== null && x !== undefined);
    return due.length ? Math.min(...due) : null;
  }

  isOpen() {
    return this.link === "open" || this.link === "synced";
  }

  connect() {
    this.link = "connecting";
    this.reconnectAt = null;
    this.connectSince = this.now();
    this.report("connecting");
    this.call("open");
  }

  sendHello() {
    this.sendFrame({
      type: "hello",
      token: this.token,
      episode: this.episode,
      last_ack: this.episode === null ? -1 : this.acked,
      reload: this.freshPage,
    });
    this.probe();
  }

  stalled() {
    this.report("stalled");
    this.call("close", CLOSE_STALLED);
    this.dropLink(CLOSE_STALLED, "stalled");
  }

  /** The socket is gone: stop for good, or wait and reconnect with backoff. */
  dropLink(code, reason) {
    this.clearTimers();
    for (const k of this.pending) k.dueAt = null; // re-sent after the next state
    if (this.finished) {
      this.link = "stopped";
      return;
    }
    if (NO_RECONNECT.has(code)) {
      this.link = "stopped";
      const text = this.closeMessage || MESSAGES[code];
      this.report("stopped", { code, message: text });
      this.call("fatal", text, code);
      return;
    }
    const delayMs = this.backoff();
    this.attempt += 1;
    this.link = "waiting";
    this.reconnectAt = this.now() + delayMs;
    const problem = MESSAGES[code] ?? null;
    if (problem) this.call("warn", `${problem} (close ${code} ${reason})`);
    this.report("reconnecting", { code, delayMs, problem });
  }

  /** 0.25 s doubling to 8 s, jittered down to half, so that pages do not reconnect in step. */
  backoff() {
    const base = Math.min(BACKOFF_MAX_MS, BACKOFF_MIN_MS * 2 ** this.attempt);
    return base * (0.5 + 0.5 * this.random());
  }

  clearTimers() {
    this.probeAt = null;
    this.suspect = false;
    this.nextPingAt = null;
    this.reconnectAt = null;
    this.connectSince = null;
    this.pings.clear();
  }

  /** A frame that must be answered went out: if nothing comes back, the link stalled. */
  probe() {
    if (this.probeAt === null) this.probeAt = this.now();
  }

  ping() {
    this.pingNonce += 1;
    const nonce = this.pingNonce;
    this.pings.set(nonce, this.now());
    if (this.pings.size > MAX_PINGS) this.pings.delete(this.pings.keys().next().value);
    this.sendFrame({ type: "ping", nonce });
    this.probe();
    this.nextPingAt = this.now() + PING_QUIET_MS;
  }

  /**
   * The browser says the network is back (`online`): a socket silent since is replaced,
   * and a reconnect waiting for its backoff goes now, so play resumes at once.
   */
  online() {
    if (this.isOpen() && this.probeAt !== null) this.stalled();
    if (this.link === "waiting") this.connect();
    this.settle();
  }

  /** The browser says the network is gone (`offline`): say so before the heartbeat does. */
  offline() {
    if (this.isOpen() && !this.suspect) {
      this.suspect = true;
      this.probe(); // a frame that still arrives clears it; none in STALL_MS: stalled
      this.report("suspect");
    }
    this.settle();
  }

  // --- frames from the server -------------------------------------------------------------

  dispatch(msg) {
    switch (msg.type) {
      case "state":
        return this.onState(msg);
      case "step":
        return this.onStep(msg);
      case "ack":
        return this.onAck(msg);
      case "logged":
        return this.onLogged(msg);
      case "error":
        return this.onError(msg);
      case "pong":
        return this.onPong(msg);
      default:
        return undefined;
    }
  }

  onState(msg) {
    this.freshPage = false;
    this.resync = false;
    if (msg.finished) {
      // the socket stays open for the input log until the page stops the game
      this.finished = true;
      this.pending = [];
      this.queue = [];
      this.view = { ...msg };
      this.link = "synced";
      this.resendLog();
      this.call("state", { ...msg }, { jump: true, newEpisode: true });
      this.report("connected");
      return;
    }
    const newEpisode = msg.episode !== this.episode;
    if (newEpisode) {
      // the keys of another trial never go into this one, not even renumbered
      this.pending = this.pending.filter((k) => k.episode === msg.episode);
      this.queue = [];
      this.episode = msg.episode;
      this.shown = -1;
    }
    if (Number.isInteger(msg.presses)) this.countFrom(msg.episode, msg.presses);
    if (this.early.length) {
      // keys pressed before any trial showed belong to the first one
      for (const e of this.early.splice(0)) this.record(msg.episode, e.key, e.repeat, e.outcome, e.reason, e.client_ms);
    }
    const acked = Number.isInteger(msg.acked) ? msg.acked : -1;
    this.acked = acked;
    this.pending = this.pending.filter((k) => k.episode === this.episode && k.seq > acked);
    const contiguous = this.pending.every((k, i) => k.seq === acked + 1 + i);
    if (!contiguous) {
      // a key went missing (refused and dropped): number what is left after `acked`
      this.pending.forEach((k, i) => {
        k.seq = acked + 1 + i;
      });
    }
    const t = msg.t;
    const covered = this.pending.filter((k) => k.seq >= t && k.seq <= this.shown).length;
    const jump = newEpisode || !contiguous || this.shown <= t - 1 || covered !== this.shown - t + 1;
    if (jump) {
      this.view = { ...msg };
      this.shown = t - 1;
      for (const k of this.pending) k.stepped = k.seq <= this.shown;
    } else {
      // the steps shown since are re-sent and will come back the same (the engine is
      // deterministic): keep showing them
      const { x, y, mode, done } = this.view;
      this.view = { ...msg, x, y, mode, done, t: this.shown + 1 };
    }
    const last = this.pending.length ? this.pending[this.pending.length - 1].seq : -1;
    this.nextSeq = Math.max(t, last + 1);
    if (this.view.done) this.queue = [];
    const first = this.link === "open";
    this.link = "synced";
    if (first) this.ping(); // the round trip, shown in the status line
    this.schedule(acked + 1, this.now());
    this.resendLog();
    this.call("state", { ...this.view }, { jump, newEpisode });
    this.call("ack", this.episode, this.acked);
    this.report("connected");
    this.pump();
  }

  onStep(msg) {
    if (msg.episode !== this.episode || !Number.isInteger(msg.seq)) return;
    const k = this.pending.find((p) => p.seq === msg.seq);
    if (k) k.stepped = true;
    if (msg.seq <= this.shown) {
      this.pump(); // a re-sent key: already shown
      return;
    }
    this.shown = msg.seq;
    const { x, y, mode, done } = msg;
    this.view = { ...this.view, x, y, mode, done, t: msg.seq + 1 };
    if (msg.done) this.queue = []; // keys pressed for a trial that is over
    this.call("step", { ...msg });
    this.pump();
  }

  onAck(msg) {
    if (!Number.isInteger(msg.seq)) return;
    const before = this.pending.length;
    this.pending = this.pending.filter((k) => !(k.episode === msg.episode && k.seq <= msg.seq));
    if (this.pending.length < before) this.attempt = 0; // a key is stored: the server is well
    if (msg.episode === this.episode && msg.seq > this.acked) {
      this.acked = msg.seq;
      this.call("ack", this.episode, this.acked);
    }
    this.pump();
  }

  onPong(msg) {
    const sent = this.pings.get(msg.nonce);
    if (sent === undefined) return;
    this.pings.delete(msg.nonce);
    this.rtt = this.now() - sent;
    this.call("rtt", this.rtt);
  }

  onError(msg) {
    const mine = msg.episode === undefined || msg.episode === null || msg.episode === this.episode;
    const key = mine && Number.isInteger(msg.seq) ? this.findKey(msg.seq) : undefined;
    switch (msg.code) {
      case "too_fast":
        // dropped: the same key (same seq) again a little later, and the ones after it
        if (key) this.schedule(key.seq, this.now() + TOO_FAST_RESEND_MS);
        return;
      case "rate_limited": {
        // dropped: a key (named, or the oldest not answered) goes again when the budget refills
        const first = key ?? this.pending.find((p) => p.episode === this.episode && !p.stepped);
        if (first) this.schedule(first.seq, this.now() + RATE_LIMITED_RESEND_MS);
        return;
      }
      case "seq_gap":
        return this.onSeqGap(msg, mine);
      case "write_failed":
        // nothing after the state's `acked` was stored: the state that follows says what to re-send
        this.resync = true;
        return;
      case "episode_over":
      case "seq_repeat":
      case "unknown_episode":
        if (key) this.dropKey(key);
        return;
      case "bad_field":
      case "bad_json":
      case "unknown_type":
        // a client bug: say so, and never re-send what the server refuses
        this.call("warn", `server refused a frame: ${msg.code}: ${msg.message}`);
        if (key) this.dropKey(key);
        return;
      case "hello_first":
        this.sendHello();
        return;
      case "excluded":
        this.closeMessage = msg.message || null; // the worker's text: shown at the 4403
        return;
      case "bad_token":
      case "too_large":
      case "binary_frame":
      case "too_many_sockets":
      case "hello_timeout":
        return; // the close follows, and says what to do
      case "not_playing":
        this.finished = true; // nothing to reconnect for
        this.report("stopped", { code: null, message: msg.message });
        this.call("fatal", msg.message || "There is nothing to play.", null);
        this.stop();
        return;
      case "unreplayable":
        this.call("notice", msg.code, msg.message); // the next trial's state follows
        return;
      default:
        this.call("warn", `server error ${msg.code}: ${msg.message}`);
    }
  }

  /** `seq_gap`: the server expects `expected`; re-send from there. */
  onSeqGap(msg, mine) {
    if (!mine || !Number.isInteger(msg.expected)) return;
    const expected = msg.expected;
    const from = this.findKey(expected);
    if (from) {
      // already scheduled (after a too_fast, say): the later ones follow it; else now
      this.schedule(expected, from.dueAt ?? this.now());
      return;
    }
    // the key the server expects is gone here: re-synchronise, and the state renumbers
    this.resync = true;
    this.sendHello();
  }

  findKey(seq) {
    return this.pending.find((p) => p.episode === this.episode && p.seq === seq);
  }

  dropKey(key) {
    this.pending = this.pending.filter((p) => p !== key);
    this.pump();
  }

  // --- keys ------------------------------------------------------------------------------

  /**
   * A game key went down. It is logged (the input log) and returns what became of it:
   * `sent` (numbered and sent, or scheduled), `queued` (it goes out after the key in
   * flight, in order: at most MAX_QUEUED_KEYS wait; never an auto-repeat) or `ignored`.
   *
   * @param {string} key one of KEYS
   * @param {object} [o]
   * @param {boolean} [o.repeat]      the keyboard's auto-repeat (KeyboardEvent.repeat)
   * @param {string|null} [o.block]   the page's reason to ignore it (`trial_over`,
   *   `paused`, ...): logged, never sent
   * @param {string|null} [o.episode] the episode on screen (default: the protocol's)
   */
  keydown(key, { repeat = false, block = null, episode = null } = {}) {
    if (!KEYS.includes(key)) return "ignored"; // not a game key: not logged either
    const [outcome, reason] = this.decide(repeat, block);
    const press = this.record(episode ?? this.episode, key, repeat, outcome, reason, this.wallMs());
    if (outcome === "queued") this.queue.push({ key, press });
    else if (outcome === "sent") this.pressNow(key, press);
    this.settle();
    return outcome;
  }

  /** The same as keydown(key): a fresh key, not a repeat, on the episode shown. */
  press(key) {
    return this.keydown(key);
  }

  /** [outcome, reason] of a keydown now (docs/data.md, `keydown`). */
  decide(repeat, block) {
    if (block) return ["ignored", block];
    if (this.link === "stopped" || this.finished) return ["ignored", "stopped"];
    if (this.view === null) return ["ignored", "not_started"];
    if (this.view.done) return ["ignored", "trial_over"];
    if (!this.busy() && this.queue.length === 0) return ["sent", null];
    if (repeat) return ["ignored", "repeat"]; // holding a key never piles up moves
    if (this.queue.length >= MAX_QUEUED_KEYS) return ["ignored", "queue_full"];
    const offline = this.link !== "synced" || this.suspect || this.resync;
    return ["queued", offline ? "offline" : "moving"];
  }

  /** A fresh key cannot go out now: not synced, a key in flight, or the page is busy. */
  busy() {
    return (
      this.link !== "synced" ||
      this.resync ||
      this.view === null ||
      this.view.done ||
      this.viewBusy ||
      this.inFlight()
    );
  }

  /** A key of this episode was sent and its step has not come back. */
  inFlight() {
    return this.pending.some((k) => k.episode === this.episode && !k.stepped);
  }

  /** `ready`: a key pressed now would be sent at once. */
  ready() {
    return !this.busy() && this.queue.length === 0;
  }

  /** The page animates (or holds a trial's end): fresh keys wait until it is done. */
  setViewBusy(busy) {
    this.viewBusy = Boolean(busy);
    if (!this.viewBusy) this.pump();
    this.settle();
  }

  /**
   * Forget the keys waiting to go out. The page calls it when it shows a new trial: a key
   * pressed while the last one was ending belongs to neither (its keydown stays logged).
   */
  dropQueued() {
    this.queue = [];
    this.settle();
  }

  pressNow(key, press = null) {
    const k = {
      episode: this.episode,
      seq: this.nextSeq,
      key,
      client_ms: this.wallMs(),
      press,
      stepped: false,
      dueAt: null,
    };
    this.nextSeq += 1;
    this.pending.push(k);
    this.schedule(k.seq, this.now());
  }

  /** After an answer or the page's animation: the queued key, if it may go now. */
  pump() {
    if (this.queue.length === 0 || this.busy()) return;
    if (this.view === null || this.view.done) {
      this.queue = [];
      return;
    }
    const { key, press } = this.queue.shift();
    this.pressNow(key, press);
  }

  /**
   * (Re-)send every pending key of this episode from `fromSeq` on, in order, the first at
   * `at` and each later one KEY_GAP_MS after the one before (each is fresh to the server,
   * whose min_key_interval_ms would refuse them back to back).
   */
  schedule(fromSeq, at) {
    let due = at;
    const prior = this.pending.filter((k) => k.seq < fromSeq && k.dueAt !== null);
    if (prior.length) due = Math.max(due, prior[prior.length - 1].dueAt + KEY_GAP_MS);
    for (const k of this.pending) {
      if (k.episode !== this.episode || k.seq < fromSeq) continue;
      k.dueAt = due;
      due += KEY_GAP_MS;
    }
    this.flush();
  }

  /** Send the keys whose time has come, in seq order. */
  flush() {
    if (this.link !== "synced" || this.resync) return;
    const t = this.now();
    for (const k of this.pending) {
      if (k.dueAt === null) continue;
      if (k.dueAt > t) break; // order: a later key never overtakes this one
      k.dueAt = null;
      const frame = { type: "key", episode: k.episode, seq: k.seq, key: k.key, client_ms: k.client_ms };
      if (k.press !== null && k.press !== undefined) frame.press = k.press;
      this.sendFrame(frame);
      this.probe();
    }
  }

  // --- the input log -----------------------------------------------------------------------

  /** Start `episode`'s keydown numbers at `from` at least (the state's `presses`). */
  countFrom(episode, from) {
    if ((this.counts.get(episode) ?? 0) < from) this.counts.set(episode, from);
  }

  /** Log a keydown under `episode`; its number (null: no episode known yet, kept aside). */
  record(episode, key, repeat, outcome, reason, clientMs) {
    const entry = { key, client_ms: clientMs, repeat: Boolean(repeat), outcome, reason };
    if (typeof episode !== "string") {
      if (this.early.length < MAX_QUEUED_EVENTS) this.early.push(entry);
      return null;
    }
    const n = this.counts.get(episode) ?? 0;
    this.counts.delete(episode); // re-inserted: the most recent episodes are kept
    this.counts.set(episode, n + 1);
    while (this.counts.size > LOG_EPISODES) this.counts.delete(this.counts.keys().next().value);
    if (n >= LOG_MAX_N) return null; // beyond what the server stores: not logged
    this.log.push({ episode, n, ...entry, sentAt: null });
    if (this.log.length > LOG_KEPT) {
      this.log.splice(0, this.log.length - LOG_KEPT);
      this.call("warn", `input log: more than ${LOG_KEPT} keydowns unacknowledged; the oldest dropped`);
    }
    const batch = this.now() + LOG_BATCH_MS; // (a later re-send time is moved up)
    if (this.logDueAt === null || this.logDueAt > batch) this.logDueAt = batch;
    this.saveLog();
    return n;
  }

  /** Every unacknowledged keydown goes again (a new connection's state, a failed write). */
  resendLog() {
    for (const e of this.log) e.sentAt = null;
    this.flushLog(true);
  }

  /**
   * Send the keydowns due (`now`: also those whose batch window is still open) in
   * `inputs` frames of consecutive numbers of one episode; then wake for the next batch
   * or re-send.
   */
  flushLog(now = false) {
    const open = this.link === "synced";
    const t = this.now();
    if (open && (now || (this.logDueAt !== null && t >= this.logDueAt))) {
      const due = this.log.filter((e) => e.sentAt === null || t - e.sentAt >= LOG_RESEND_MS);
      let i = 0;
      while (i < due.length) {
        const run = [due[i]];
        while (
          i + run.length < due.length &&
          run.length < LOG_FRAME_KEYS &&
          due[i + run.length].episode === run[0].episode &&
          due[i + run.length].n === run[run.length - 1].n + 1
        ) {
          run.push(due[i + run.length]);
        }
        i += run.length;
        this.sendFrame({
          type: "inputs",
          episode: run[0].episode,
          first: run[0].n,
          keys: run.map(({ key, client_ms, repeat, outcome, reason }) => ({
            key,
            client_ms,
            repeat,
            outcome,
            reason,
          })),
        });
        for (const e of run) e.sentAt = t;
      }
    }
    const waiting = this.log.filter((e) => e.sentAt === null).length;
    const oldest = this.log.reduce((m, e) => (e.sentAt === null ? m : Math.min(m, e.sentAt)), Infinity);
    if (waiting) this.logDueAt = open ? t + LOG_BATCH_MS : 0;
    else this.logDueAt = Number.isFinite(oldest) ? oldest + LOG_RESEND_MS : null;
  }

  onLogged(msg) {
    if (!Number.isInteger(msg.first) || !Number.isInteger(msg.last)) return;
    const before = this.log.length;
    this.log = this.log.filter((e) => !(e.episode === msg.episode && e.n >= msg.first && e.n <= msg.last));
    if (this.log.length !== before) {
      this.saveLog();
      this.flushLog(); // the next re-send time
    }
  }

  /** What the page keeps over a reload (hook `log`): the unacknowledged keydowns, the counts. */
  saveLog() {
    const entries = this.log.map(({ sentAt, ...e }) => e);
    this.call("log", { entries, counts: Object.fromEntries(this.counts) });
  }

  // --- events ----------------------------------------------------------------------------

  /** Log a page event (focus, blur, resize, visibility, reload, error) on the socket. */
  logEvent(kind, data = {}) {
    const frame = { type: "event", kind, data, client_ms: this.wallMs() };
    if (this.isOpen()) this.sendFrame(frame);
    else if (this.events.length < MAX_QUEUED_EVENTS && this.link !== "stopped") {
      this.events.push(frame);
    }
  }

  // --- hooks -----------------------------------------------------------------------------

  call(name, ...args) {
    const hook = this.hooks[name];
    if (typeof hook === "function") hook(...args);
  }

  report(phase, extra = {}) {
    this.call("link", { phase, ...extra });
  }

  /** Tell the page when to call tick() next. */
  settle() {
    this.call("wake", this.wakeAt());
  }
}
