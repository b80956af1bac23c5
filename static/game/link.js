// The link: one game socket after another (docs/protocol.md, "Connection"), with no DOM,
// no WebSocket and no timers of its own (tests/js/link.test.mjs). It owns the `hello`
// that resumes the session, the heartbeat and its round trip, the `suspect` and stall
// rules, the backoff between sockets, the close codes that forbid a reconnect, and the
// page events that wait for a socket. What the keys and the input log do on a link is
// theirs (keys.js, inputlog.js); protocol.js wires the three together.

export const PING_QUIET_MS = 1000; // heartbeat: a ping when nothing came for this long
export const SUSPECT_MS = 1000; // no frame this long after a ping or key: "connection problem"
export const STALL_MS = 5000; // no frame this long after a ping, hello or key: stalled
export const CONNECT_TIMEOUT_MS = 10000; // a socket that never opens counts as stalled
export const BACKOFF_MIN_MS = 250;
export const BACKOFF_MAX_MS = 8000;
export const MAX_QUEUED_EVENTS = 50;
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
 *
 * `phase` (the link's own state) is one of `idle`, `connecting`, `open` (hello sent),
 * `synced` (a state came on this socket), `waiting` (for the next socket), `stopped`.
 */
export class Link {
  /**
   * @param {object} o
   * @param {string} o.token                 the participant's session token (sent in hello)
   * @param {(frame: object) => void} o.send put one frame on the current socket
   * @param {() => number} o.now             monotonic ms
   * @param {() => number} [o.wallMs]        wall-clock ms for an event's client_ms
   * @param {() => number} [o.random]        in [0, 1): the backoff's jitter
   * @param {() => {episode: string|null, last_ack: number}} [o.resume] where the hello
   *   resumes (the key queue's episode and last acknowledged seq)
   * @param {() => void} [o.dropped]         the socket is gone (keys forget their re-sends)
   * @param {boolean} [o.reload]             the page was (re)loaded: true until a `state`
   * @param {string|null} [o.page]           the page's own id (random, made when it loaded):
   *   sent in every hello, so the server tells this page's reconnect from another page
   * @param {object} [o.hooks]  `open()`, `close(code)`, `link(info)`, `fatal(text, code)`,
   *   `warn(text)`, `rtt(ms)`
   */
  constructor(o) {
    this.token = o.token;
    this.sendFrame = o.send;
    this.now = o.now;
    this.wallMs = o.wallMs ?? o.now;
    this.random = o.random ?? Math.random;
    this.resume = o.resume ?? (() => ({ episode: null, last_ack: -1 }));
    this.dropped = o.dropped ?? (() => {});
    this.hooks = o.hooks ?? {};

    this.phase = "idle";
    this.freshPage = o.reload ?? true;
    this.page = o.page ?? null;
    this.finished = false; // the study is over here: a close is the end, not a fault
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
  }

  /** A socket is open and said hello (`open`), or has its state (`synced`). */
  isOpen() {
    return this.phase === "open" || this.phase === "synced";
  }

  /** Ask for the first socket; false if one was asked for before. */
  start() {
    if (this.phase !== "idle") return false;
    this.connect();
    return true;
  }

  /** No more sockets: close the current one (code 1000), never reconnect. */
  stop() {
    if (this.phase === "stopped") return;
    const hadSocket = this.isOpen() || this.phase === "connecting";
    this.phase = "stopped";
    this.clearTimers();
    if (hadSocket) this.call("close", 1000);
  }

  connect() {
    this.phase = "connecting";
    this.reconnectAt = null;
    this.connectSince = this.now();
    this.report("connecting");
    this.call("open");
  }

  /**
   * The page's socket opened: say hello, then send the events that waited. False if no
   * socket was asked for (nothing changes).
   */
  opened() {
    if (this.phase !== "connecting") return false;
    this.phase = "open";
    this.connectSince = null;
    this.sendHello();
    for (const frame of this.events.splice(0)) this.sendFrame(frame);
    this.nextPingAt = this.now() + PING_QUIET_MS;
    this.report("syncing");
    return true;
  }

  /** The hello that resumes the session where the key queue stands. */
  sendHello() {
    const { episode, last_ack } = this.resume();
    const hello = {
      type: "hello",
      token: this.token,
      episode,
      last_ack: episode === null ? -1 : last_ack,
      reload: this.freshPage,
    };
    if (this.page !== null) hello.page = this.page;
    this.sendFrame(hello);
    this.probe();
  }

  /**
   * A frame came on the socket: the connection is alive. False if no socket is open
   * (the frame is to be ignored).
   */
  heard() {
    if (!this.isOpen()) return false;
    this.probeAt = null;
    this.nextPingAt = this.now() + PING_QUIET_MS;
    if (this.suspect) {
      this.suspect = false;
      if (this.phase === "synced") this.report("connected");
    }
    return true;
  }

  /**
   * A `state` came: keys may flow. The first state of a socket sends a ping (the round
   * trip shown in the status line) unless `ping` is false (the study is over).
   */
  synced({ ping = true } = {}) {
    const first = this.phase === "open";
    this.freshPage = false;
    this.phase = "synced";
    if (first && ping) this.ping();
  }

  /** A key was stored: the server is well, the next close starts the backoff again. */
  stored() {
    this.attempt = 0;
  }

  /**
   * The page's socket closed (by the server, the network or the page); false if there
   * was none to lose (stopped, waiting or idle: nothing changes).
   */
  closed(code, reason = "") {
    if (this.phase === "stopped" || this.phase === "waiting" || this.phase === "idle") return false;
    this.drop(code, reason);
    return true;
  }

  /**
   * Run what is due at `t`: a reconnect, a connect timeout, a stall, `suspect`, a ping.
   * True when the socket is open and none of the first three happened (the keys and the
   * input log may then send what is due).
   */
  tick(t) {
    if (this.phase === "waiting" && this.reconnectAt !== null && t >= this.reconnectAt) {
      this.connect();
    } else if (this.phase === "connecting" && t - this.connectSince >= CONNECT_TIMEOUT_MS) {
      this.stalled();
    } else if (this.isOpen() && this.probeAt !== null && t - this.probeAt >= STALL_MS) {
      this.stalled();
    } else if (this.isOpen()) {
      // (not for a hello: its answer waits for the database, slow under load)
      const late = this.probeAt !== null && t - this.probeAt >= SUSPECT_MS;
      if (late && !this.suspect && this.phase === "synced") {
        this.suspect = true;
        this.report("suspect");
      }
      if (this.probeAt === null && this.nextPingAt !== null && t >= this.nextPingAt) this.ping();
      return true;
    }
    return false;
  }

  /** The times (monotonic ms) at which tick() has something to do. */
  dueTimes() {
    const times = [];
    if (this.phase === "waiting") times.push(this.reconnectAt);
    if (this.phase === "connecting") times.push(this.connectSince + CONNECT_TIMEOUT_MS);
    if (this.isOpen()) {
      if (this.probeAt !== null) times.push(this.probeAt + STALL_MS);
      if (this.probeAt !== null && !this.suspect && this.phase === "synced") {
        times.push(this.probeAt + SUSPECT_MS);
      }
      if (this.probeAt === null && this.nextPingAt !== null) times.push(this.nextPingAt);
    }
    return times;
  }

  stalled() {
    this.report("stalled");
    this.call("close", CLOSE_STALLED);
    this.drop(CLOSE_STALLED, "stalled");
  }

  /** The socket is gone: stop for good, or wait and reconnect with backoff. */
  drop(code, reason) {
    this.clearTimers();
    this.dropped();
    if (this.finished) {
      this.phase = "stopped";
      return;
    }
    if (NO_RECONNECT.has(code)) {
      this.phase = "stopped";
      const text = this.closeMessage || MESSAGES[code];
      this.report("stopped", { code, message: text });
      this.call("fatal", text, code);
      return;
    }
    const delayMs = this.backoff();
    this.attempt += 1;
    this.phase = "waiting";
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

  onPong(msg) {
    const sent = this.pings.get(msg.nonce);
    if (sent === undefined) return;
    this.pings.delete(msg.nonce);
    this.rtt = this.now() - sent;
    this.call("rtt", this.rtt);
  }

  /**
   * The browser says the network is back (`online`): a socket silent since is replaced,
   * and a reconnect waiting for its backoff goes now, so play resumes at once.
   */
  online() {
    if (this.isOpen() && this.probeAt !== null) this.stalled();
    if (this.phase === "waiting") this.connect();
  }

  /** The browser says the network is gone (`offline`): say so before the heartbeat does. */
  offline() {
    if (this.isOpen() && !this.suspect) {
      this.suspect = true;
      this.probe(); // a frame that still arrives clears it; none in STALL_MS: stalled
      this.report("suspect");
    }
  }

  /** Send a page event (focus, blur, ...) now, or after the next hello (at most 50 wait). */
  logEvent(kind, data = {}) {
    const frame = { type: "event", kind, data, client_ms: this.wallMs() };
    if (this.isOpen()) this.sendFrame(frame);
    else if (this.events.length < MAX_QUEUED_EVENTS && this.phase !== "stopped") {
      this.events.push(frame);
    }
  }

  call(name, ...args) {
    const hook = this.hooks[name];
    if (typeof hook === "function") hook(...args);
  }

  report(phase, extra = {}) {
    this.call("link", { phase, ...extra });
  }
}
