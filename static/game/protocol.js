// The client side of the game socket (docs/protocol.md): a thin facade that wires the
// link (link.js: the sockets, the hello that resumes, heartbeat, backoff), the key queue
// (keys.js: numbered keys kept until acknowledged, one in flight) and the input log
// (inputlog.js: every keydown, batched and re-sent until `logged`) into the one object
// the page uses, and reads each server frame into them. No DOM, no `window`, no
// WebSocket and no timers of its own, so that Node can test every rule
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
// `setViewBusy(busy)` while it animates, `drawn(episode, seq, done)` when a step's result
// has finished drawing (screen.js: what the keys say was on the screen), and `tick()`
// when woken. The link's phases
// (`hooks.link`) are listed in link.js.

import { InputLog } from "./inputlog.js";
import { KEYS, KeyQueue, RATE_LIMITED_RESEND_MS } from "./keys.js";
import { Link } from "./link.js";
import { ScreenRecord } from "./screen.js";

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
   * @param {number} [o.minKeyIntervalMs]    the server's min_key_interval_ms (keys.js)
   * @param {boolean} [o.reload]             the page was (re)loaded: true until a `state`
   * @param {{entries?: object[], counts?: object}} [o.log] the input log kept over a reload
   * @param {string|null} [o.page]           the page's own id, for the hello (link.js)
   * @param {(frame: object) => Promise<object>} [o.post] send an `inputs` frame without
   *   the socket (`POST /api/inputs`), resolving to its `logged`; rejecting with an error
   *   whose `status` is the HTTP status: the input log's channel once the game stopped
   * @param {object} [o.hooks]
   */
  constructor(o) {
    this.now = o.now;
    this.wallMs = o.wallMs ?? o.now;
    this.hooks = o.hooks ?? {};
    this.screen = new ScreenRecord();
    this.post = o.post ?? null;
    this.postRefused = false; // the server refused this page's token: keep the log
    this.connection = new Link({
      token: o.token,
      send: o.send,
      now: o.now,
      wallMs: this.wallMs,
      random: o.random,
      reload: o.reload,
      page: o.page,
      resume: () => ({ episode: this.keys.episode, last_ack: this.keys.acked }),
      dropped: () => this.keys.unschedule(), // re-sent after the next state
      hooks: this.hooks,
    });
    this.keys = new KeyQueue({
      send: (frame) => {
        o.send(frame);
        this.connection.probe();
      },
      now: o.now,
      wallMs: this.wallMs,
      linked: () => this.connection.phase === "synced",
      held: () => this.connection.suspect,
      episode: o.episode,
      lastAck: o.lastAck,
      minKeyIntervalMs: o.minKeyIntervalMs,
      screen: this.screen,
    });
    this.inputs = new InputLog({
      send: (frame) => (this.viaPost() ? this.postLog(frame) : o.send(frame)),
      now: o.now,
      save: (kept) => this.call("log", kept),
      warn: (text) => this.call("warn", text),
      saved: o.log,
    });
  }

  // --- what the page and the tests read ---------------------------------------------------

  /** The link's phase (link.js): idle, connecting, open, synced, waiting, stopped. */
  get link() {
    return this.connection.phase;
  }

  get episode() {
    return this.keys.episode;
  }

  get acked() {
    return this.keys.acked;
  }

  /** The keys sent and not yet acknowledged. */
  get pending() {
    return this.keys.pending;
  }

  /** The keys waiting to go out (assigning an empty list drops them, as dropQueued()). */
  get queue() {
    return this.keys.queue;
  }

  set queue(keys) {
    this.keys.queue = keys;
  }

  /** The keydowns not yet `logged`. */
  get log() {
    return this.inputs.entries;
  }

  isSynced() {
    return this.connection.phase === "synced";
  }

  /** The game stopped (another tab took over, the part ended) but the page still logs
   * its keys: the input log goes over HTTP. Not once the study is over here. */
  viaPost() {
    return (
      this.post !== null &&
      !this.postRefused &&
      this.connection.phase === "stopped" &&
      !this.connection.finished
    );
  }

  /** The input log may be sent now: on the synced socket, or over HTTP once stopped. */
  logOpen() {
    return this.isSynced() || this.viaPost();
  }

  /** One `inputs` frame over HTTP; its answer is read like the socket's `logged`. */
  postLog(frame) {
    this.post(frame).then(
      (answer) => {
        if (answer?.type === "logged") this.inputs.onLogged(answer, this.logOpen());
        this.settle();
      },
      (err) => {
        const status = err?.status ?? 0;
        if (status === 401 || status === 403) {
          // the token was retired (the task resumed in another browser): the keydowns
          // stay in this tab's storage and go if it is reloaded
          this.postRefused = true;
          this.call("warn", `input log not stored (HTTP ${status}): kept in this tab`);
        } else if (status >= 400 && status < 500) {
          // refused for good (not this participant's episode, a bad frame): never again
          const last = frame.first + frame.keys.length - 1;
          this.call("warn", `input log refused (HTTP ${status}): dropped`);
          this.inputs.forget(frame.episode, frame.first, last, this.logOpen());
        } // else: unreachable or a server fault; re-sent after LOG_RESEND_MS
        this.settle();
      },
    );
  }

  // --- the socket's life ----------------------------------------------------------------

  /** Open the first connection. */
  start() {
    if (!this.connection.start()) return;
    this.settle();
  }

  /** Stop for good (the page is done with the game): close, never reconnect. */
  stop() {
    if (this.connection.phase === "stopped") return;
    this.inputs.flush(this.isSynced(), true); // what is still unsent: stored before the close
    this.connection.stop();
    this.settle();
  }

  /** The page's socket opened: say hello. */
  opened() {
    if (!this.connection.opened()) return;
    this.keys.resync = false;
    this.settle();
  }

  /** A text frame from the server. */
  received(text) {
    const held = this.connection.suspect;
    if (!this.connection.heard()) return;
    if (held && !this.connection.suspect) this.keys.pump(); // the server answers again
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
    if (!this.connection.closed(code, reason)) return;
    this.settle();
  }

  /** Run what is due: key re-sends, the heartbeat, stall detection, a reconnect. */
  tick() {
    const t = this.now();
    const due = this.inputs.dueAt !== null && t >= this.inputs.dueAt;
    if (this.connection.tick(t)) {
      this.keys.flush();
      if (due) this.flushLog();
    } else if (due && this.viaPost()) {
      this.flushLog();
    }
    this.settle();
  }

  /** When `tick()` should run next (monotonic ms), or null. */
  wakeAt() {
    const times = this.connection.dueTimes();
    if (this.connection.isOpen()) times.push(...this.keys.dueTimes());
    if (this.logOpen()) times.push(this.inputs.dueAt);
    const due = times.filter((x) => x !== null && x !== undefined);
    return due.length ? Math.min(...due) : null;
  }

  /** The network is back (the browser's `online`): see Link.online. */
  online() {
    this.connection.online();
    this.settle();
  }

  /** The network is gone (the browser's `offline`): see Link.offline. */
  offline() {
    this.connection.offline();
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
        return this.inputs.onLogged(msg, this.isSynced());
      case "error":
        return this.onError(msg);
      case "pong":
        return this.connection.onPong(msg);
      default:
        return undefined;
    }
  }

  onState(msg) {
    if (msg.finished) {
      // the socket stays open for the input log until the page stops the game
      this.connection.finished = true;
      this.keys.finish(msg);
      this.connection.synced({ ping: false });
      this.inputs.resendAll(true);
      this.call("state", { ...msg }, { jump: true, newEpisode: true });
      this.connection.report("connected");
      return;
    }
    // the first state on a socket, or a new trial's, gives numbers the server stored;
    // the state after a failed write counts what it received (docs/protocol.md)
    const confirmed = this.connection.phase === "open" || msg.episode !== this.keys.episode;
    const how = this.keys.onState(msg);
    if (Number.isInteger(msg.presses)) this.inputs.countFrom(msg.episode, msg.presses, confirmed);
    this.inputs.adopt(msg.episode); // keys pressed before any trial showed: the first one's
    this.connection.synced();
    this.keys.resend();
    this.inputs.resendAll(true);
    this.call("state", { ...this.keys.view }, how);
    this.call("ack", this.keys.episode, this.keys.acked);
    this.connection.report("connected");
    this.keys.pump();
    this.showPredicted();
  }

  onStep(msg) {
    const seen = this.keys.onStep(msg);
    if (seen === "other") return;
    if (seen === "new") this.call("step", { ...msg });
    this.keys.pump();
    this.showPredicted();
  }

  /** The steps planned steps let the page draw now (docs/protocol.md, "Planned steps"),
   * handed on as the server's steps are: the server's own step of each is then `again`. */
  showPredicted() {
    for (const step of this.keys.predictNext()) this.call("step", { ...step });
  }

  onAck(msg) {
    const answer = this.keys.onAck(msg);
    if (answer === null) return;
    const { stored, advanced } = answer;
    if (stored) this.connection.stored();
    if (advanced) this.call("ack", this.keys.episode, this.keys.acked);
    this.keys.pump();
    this.showPredicted();
  }

  onError(msg) {
    const key = this.keys.keyOf(msg);
    switch (msg.code) {
      case "too_fast":
        // dropped: the same key (same seq) again a little later, and the ones after it
        if (key) this.keys.schedule(key.seq, this.now() + this.keys.tooFastResendMs);
        return;
      case "rate_limited": {
        // dropped: a key (named, or the oldest not answered) goes again when the budget refills
        const first = key ?? this.keys.oldestUnanswered();
        if (first) this.keys.schedule(first.seq, this.now() + RATE_LIMITED_RESEND_MS);
        return;
      }
      case "seq_gap": {
        const mine = msg.episode === undefined || msg.episode === null || msg.episode === this.keys.episode;
        if (!mine || !Number.isInteger(msg.expected)) return;
        // the key the server expects is gone here: re-synchronise, and the state renumbers
        if (!this.keys.resendFrom(msg.expected)) this.connection.sendHello();
        return;
      }
      case "write_failed":
        // nothing after the state's `acked` was stored: the state that follows says what to re-send
        this.keys.resync = true;
        return;
      case "episode_over":
      case "seq_repeat":
      case "unknown_episode":
        if (key) this.keys.drop(key);
        return;
      case "bad_field":
      case "bad_json":
      case "unknown_type":
        // a client bug: say so, and never re-send what the server refuses
        this.call("warn", `server refused a frame: ${msg.code}: ${msg.message}`);
        if (key) this.keys.drop(key);
        return;
      case "hello_first":
        this.connection.sendHello();
        return;
      case "excluded":
        this.connection.closeMessage = msg.message || null; // the worker's text: shown at the 4403
        return;
      case "bad_token":
      case "too_large":
      case "binary_frame":
      case "too_many_sockets":
      case "hello_timeout":
        return; // the close follows, and says what to do
      case "not_playing":
        this.connection.finished = true; // nothing to reconnect for
        this.connection.report("stopped", { code: null, message: msg.message });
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
    const episodeShown = episode ?? this.keys.episode;
    const pressed = { client_ms: this.wallMs(), seen: this.screen.seen(episodeShown) };
    const press = this.inputs.record(
      episodeShown,
      key,
      repeat,
      outcome,
      reason,
      pressed.client_ms,
      pressed.seen,
    );
    this.keys.take(outcome, key, press, pressed);
    this.showPredicted();
    this.settle();
    return outcome;
  }

  /**
   * The result of step `seq` of `episode` has finished drawing (-1: the trial's start;
   * a state drawn as it is: its `t - 1`). `done`: the trial's last step, whose display
   * the input log carries (`inputs`' `shown`). Call it before the next key may go.
   */
  drawn(episode, seq, done = false) {
    this.screen.drawn(episode, seq, this.wallMs());
    if (done) {
      const shown = this.screen.shownOf(episode, seq);
      if (shown) this.inputs.carryShown(episode, shown);
    } else if (this.keys.takenEarly(episode, seq + 1)) {
      // the next key went first (planned steps): its frame could not say this display
      const shown = this.screen.shownOf(episode, seq);
      if (shown) this.inputs.carryDrawn(episode, shown);
    }
    this.settle();
  }

  /** The same as keydown(key): a fresh key, not a repeat, on the episode shown. */
  press(key) {
    return this.keydown(key);
  }

  /** [outcome, reason] of a keydown now (docs/data.md, `keydown`). */
  decide(repeat, block) {
    if (block) return ["ignored", block];
    if (this.connection.phase === "stopped" || this.connection.finished) return ["ignored", "stopped"];
    return this.keys.decide(repeat);
  }

  /** `ready`: a key pressed now would be sent at once. */
  ready() {
    return this.keys.ready();
  }

  /** The page animates (or holds a trial's end): fresh keys wait until it is done. */
  setViewBusy(busy) {
    this.keys.viewBusy = Boolean(busy);
    if (!this.keys.viewBusy) this.keys.pump();
    this.showPredicted();
    this.settle();
  }

  /** The episode's frames carry plans: keys go while the page draws. */
  planned() {
    return this.keys.planned;
  }

  /** The keys pressed after key `seq` of `episode` (the one on screen), none drawn yet. */
  pressedAfter(episode, seq) {
    return this.keys.pressedAfter(episode, seq);
  }

  /**
   * Forget the keys waiting to go out. The page calls it when it shows a new trial: a key
   * pressed while the last one was ending belongs to neither (its keydown stays logged).
   */
  dropQueued() {
    this.keys.queue = [];
    this.settle();
  }

  /** Send the input log's keydowns that are due (`now`: all that wait). */
  flushLog(now = false) {
    this.inputs.flush(this.logOpen(), now);
    this.settle();
  }

  // --- events ----------------------------------------------------------------------------

  /** Log a page event (focus, blur, resize, visibility, reload, error) on the socket. */
  logEvent(kind, data = {}) {
    this.connection.logEvent(kind, data);
  }

  // --- hooks -----------------------------------------------------------------------------

  call(name, ...args) {
    const hook = this.hooks[name];
    if (typeof hook === "function") hook(...args);
  }

  /** Tell the page when to call tick() next. */
  settle() {
    this.call("wake", this.wakeAt());
  }
}
