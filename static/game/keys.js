// The key queue (docs/protocol.md, "Keys"; docs/game.md, "Keys"): the keys of the
// episode on screen, numbered, sent in order, kept until acknowledged and re-sent after a
// reconnect or a refusal; one key in flight and at most MAX_QUEUED_KEYS waiting (with
// planned steps, docs/protocol.md: keys go as pressed, MAX_IN_FLIGHT unanswered, and a
// planned key's step is drawn at once, predictNext). It also
// holds the episode's view (the last `state` with the steps shown since), since a state
// is read against the keys still pending. No DOM and no timers (tests/js/keys.test.mjs):
// the frames go to an injected `send`, and `linked()` says whether keys may flow.

/** The five keys, in the engine's order (server/study/protocol.py KEYS). */
export const KEYS = Object.freeze(["left", "right", "up", "down", "rotate"]);

// The server refuses keys closer than its min_key_interval_ms (30 ms by default, a
// setting the page is told: the page data's `limits`). A refused key goes again after
// twice that, and re-sent keys are spaced by it and 10 ms more, so each is a fresh key
// to the server; never less than these, the values at the default (tests/test_js_limits.py
// ties them to the server's default).
export const TOO_FAST_RESEND_MS = 60;
export const KEY_GAP_MS = 40;
export const RATE_LIMITED_RESEND_MS = 1000; // the socket's frame budget refills per second
// The key policy (docs/game.md, "Keys"): one key in flight, at most this many waiting
export const MAX_QUEUED_KEYS = 3;
// With planned steps (docs/protocol.md, "Planned steps"): keys go as they are pressed, at
// most this many unanswered, and a key the plan covers is drawn at once
export const MAX_IN_FLIGHT = 4;

const STEP_X = { left: -1, right: 1, up: 0, down: 0 };
const STEP_Y = { left: 0, right: 0, up: -1, down: 1 };
const flip = (mode) => (mode === "H" ? "V" : "H");

/**
 * The step key `key` makes from `view` (a state's fields: x, y, mode, map, goal) with the
 * assistant's `action` after it, as the server will send it; null for a key that does
 * nothing (along the wrong axis, into a wall or off the grid), which plans never cover.
 * The trial's step limit is the server's: a predicted step is `done` only at the goal.
 */
export function predictStep(view, key, action, episode, seq) {
  let { x, y, mode } = view;
  let effect;
  if (key === "rotate") {
    effect = "rotated";
    mode = flip(mode);
  } else {
    if ((key === "left" || key === "right") !== (mode === "H")) return null;
    const rows = view.map.rows.filter((line) => line.length > 0 && !line.startsWith(";"));
    const nx = x + STEP_X[key];
    const ny = y + STEP_Y[key];
    const cell = rows[ny]?.[nx];
    if (cell === undefined || cell === "#") return null;
    effect = "moved";
    x = nx;
    y = ny;
  }
  if (action === "switch") mode = flip(mode);
  const [gx, gy] = view.map.goals[view.goal];
  const reached = x === gx && y === gy;
  return { type: "step", episode, seq, effect, action, x, y, mode, done: reached, reached };
}

/** A predicted step and the server's say the same. */
function sameStep(a, b) {
  return (
    a.effect === b.effect &&
    a.action === b.action &&
    a.x === b.x &&
    a.y === b.y &&
    a.mode === b.mode &&
    a.done === b.done
  );
}

export class KeyQueue {
  /**
   * @param {object} o
   * @param {(frame: object) => void} o.send  put a `key` frame on the socket
   * @param {() => number} o.now              monotonic ms
   * @param {() => number} [o.wallMs]         wall-clock ms for client_ms
   * @param {() => boolean} o.linked          a socket has its state: keys may go out
   * @param {() => boolean} [o.held]          "Connection problem" shows (the link is
   *   `suspect`): a fresh key waits (queued, `offline`) until the server answers again
   * @param {string|null} [o.episode]         the episode this page played before a reload
   * @param {number} [o.lastAck]              its last acknowledged seq
   * @param {number} [o.minKeyIntervalMs]     the server's min_key_interval_ms, if known
   * @param {import("./screen.js").ScreenRecord} [o.screen]  what was on the screen: the
   *   keys' display facts (docs/protocol.md, "What was on the screen"); none without it
   */
  constructor(o) {
    this.send = o.send;
    this.now = o.now;
    this.wallMs = o.wallMs ?? o.now;
    this.linked = o.linked;
    this.screen = o.screen ?? null;
    this.held = o.held ?? (() => false);
    const interval = Number.isFinite(o.minKeyIntervalMs) ? o.minKeyIntervalMs : 0;
    this.keyGapMs = Math.max(KEY_GAP_MS, interval + 10);
    this.tooFastResendMs = Math.max(TOO_FAST_RESEND_MS, 2 * interval);

    this.episode = o.episode ?? null; // the episode being played (from the last state)
    this.acked = this.episode === null ? -1 : (o.lastAck ?? -1); // of this.episode
    this.view = null; // the state as shown: the last `state` with the steps shown since
    this.shown = -1; // the highest seq of this.episode whose effect is in this.view
    this.nextSeq = 0;
    // not yet acked: {episode, seq, key, client_ms, press, facts, stepped, dueAt, sentAt}
    this.pending = [];
    // keys pressed while busy, sent in order (MAX_QUEUED_KEYS): {key, press, pressed}
    this.queue = [];
    this.resync = false; // a write failed: keys wait for the state that follows
    this.viewBusy = false; // the page is animating or holding: no fresh key goes out
    // planned steps (docs/protocol.md): the plan for key seq, from the frame before it;
    // the steps drawn from them, until the server's step of the same seq comes
    this.planned = false; // this episode's frames carry plans
    this.plans = new Map();
    this.predicted = new Map();
    // keys of this episode that went before the step before them was drawn (no
    // `shown_ms`): the input log tells that display once it is drawn (takenEarly())
    this.early = new Set();
  }

  // --- frames from the server ------------------------------------------------------------

  /**
   * A `state` (not the finished one): the view, the episode and the pending keys it
   * covers. Returns how the page shows it: `jump` (drawn as it is, not animated on from
   * the view) and `newEpisode`. The keys still pending go again with resend().
   */
  onState(msg) {
    this.resync = false;
    const newEpisode = msg.episode !== this.episode;
    if (newEpisode) {
      // the keys of another trial never go into this one, not even renumbered
      this.pending = this.pending.filter((k) => k.episode === msg.episode);
      this.queue = [];
      this.episode = msg.episode;
      this.shown = -1;
      this.planned = false;
      this.early.clear();
    }
    this.plans.clear();
    this.predicted.clear();
    if (msg.plan) {
      this.planned = true;
      this.plans.set(msg.t, msg.plan);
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
    return { jump, newEpisode };
  }

  /** The `state` with `finished: true`: no more keys. */
  finish(msg) {
    this.resync = false;
    this.pending = [];
    this.queue = [];
    this.view = { ...msg };
  }

  /** Every pending key after `acked` goes again, in order (after a state). */
  resend() {
    this.schedule(this.acked + 1, this.now());
  }

  /**
   * A `step`: `other` (not of this episode: ignored), `again` (a re-sent key's, already
   * shown) or `new` (to show: the view moved on).
   */
  onStep(msg) {
    if (msg.episode !== this.episode || !Number.isInteger(msg.seq)) return "other";
    const k = this.pending.find((p) => p.seq === msg.seq);
    if (k && !k.stepped && k.sentAt !== undefined && this.screen) {
      this.screen.answered(k.episode, k.seq, this.now() - k.sentAt); // its first round trip
    }
    if (k) k.stepped = true;
    if (msg.plan) {
      this.planned = true;
      this.plans.set(msg.seq + 1, msg.plan);
    }
    const guess = this.predicted.get(msg.seq);
    this.predicted.delete(msg.seq);
    if (guess && !sameStep(guess, msg)) {
      // drawn otherwise than the server applied it (it should never happen): the
      // server's step is shown, and every prediction after it dropped
      this.predicted.clear();
      this.shown = msg.seq - 1;
    }
    if (msg.seq <= this.shown) return "again";
    this.shown = msg.seq;
    const { x, y, mode, done } = msg;
    this.view = { ...this.view, x, y, mode, done, t: msg.seq + 1 };
    if (msg.done) this.queue = []; // keys pressed for a trial that is over
    return "new";
  }

  /**
   * An `ack`: `stored` (a pending key was dropped), `advanced` (this episode's acked
   * moved on); null for an ack without a seq.
   */
  onAck(msg) {
    if (!Number.isInteger(msg.seq)) return null;
    const before = this.pending.length;
    this.pending = this.pending.filter((k) => !(k.episode === msg.episode && k.seq <= msg.seq));
    const advanced = msg.episode === this.episode && msg.seq > this.acked;
    if (advanced) this.acked = msg.seq;
    return { stored: this.pending.length < before, advanced };
  }

  /** The pending key of this episode an error names (its `episode` and `seq`), if any. */
  keyOf(msg) {
    const mine = msg.episode === undefined || msg.episode === null || msg.episode === this.episode;
    return mine && Number.isInteger(msg.seq) ? this.findKey(msg.seq) : undefined;
  }

  /** The oldest key of this episode whose step has not come back. */
  oldestUnanswered() {
    return this.pending.find((p) => p.episode === this.episode && !p.stepped);
  }

  /**
   * `seq_gap`: the server expects `expected`; re-send from there. False when that key is
   * gone here: the keys then wait (resync) for the state a new hello brings.
   */
  resendFrom(expected) {
    const from = this.findKey(expected);
    if (from) {
      // already scheduled (after a too_fast, say): the later ones follow it; else now
      this.schedule(expected, from.dueAt ?? this.now());
      return true;
    }
    this.resync = true;
    return false;
  }

  findKey(seq) {
    return this.pending.find((p) => p.episode === this.episode && p.seq === seq);
  }

  /** A key the server refused for good: never re-sent. */
  drop(key) {
    this.pending = this.pending.filter((p) => p !== key);
    this.pump();
  }

  /** The socket is gone: nothing is re-sent until the next state. */
  unschedule() {
    for (const k of this.pending) k.dueAt = null;
  }

  // --- keys pressed --------------------------------------------------------------------------

  /**
   * [outcome, reason] of a fresh keydown now (docs/data.md, `keydown`): `sent`, `queued`
   * (`moving`, or `offline` when the link is down or "Connection problem" shows) or
   * `ignored`. While the problem shows every fresh key waits, the first one too, even if
   * the socket is still open: the page does not put a key into a link it believes dead.
   */
  decide(repeat) {
    if (this.view === null) return ["ignored", "not_started"];
    if (this.view.done) return ["ignored", "trial_over"];
    if (!this.busy() && this.queue.length === 0) return ["sent", null];
    if (repeat) return ["ignored", "repeat"]; // holding a key never piles up moves
    if (this.queue.length >= MAX_QUEUED_KEYS) return ["ignored", "queue_full"];
    const offline = !this.linked() || this.held() || this.resync;
    return ["queued", offline ? "offline" : "moving"];
  }

  /**
   * Carry out a decision: `sent` numbers and sends the key, `queued` keeps it waiting.
   * `pressed`: what was true when it was pressed ({client_ms, seen}; default: now, unknown).
   */
  take(outcome, key, press = null, pressed = null) {
    const at = pressed ?? { client_ms: this.wallMs(), seen: null };
    if (outcome === "queued") this.queue.push({ key, press, pressed: at });
    else if (outcome === "sent") this.pressNow(key, press, at);
  }

  /**
   * A fresh key cannot go out now: not linked (or held), a key in flight, or the page is
   * busy. With planned steps neither the drawing nor one key in flight holds it back:
   * only `MAX_IN_FLIGHT` keys unanswered.
   */
  busy() {
    const blocked =
      !this.linked() || this.held() || this.resync || this.view === null || this.view.done;
    if (this.planned) return blocked || this.unanswered() >= MAX_IN_FLIGHT;
    return blocked || this.viewBusy || this.inFlight();
  }

  /** The keys of this episode sent whose step has not come back. */
  unanswered() {
    return this.pending.filter((k) => k.episode === this.episode && !k.stepped).length;
  }

  /**
   * The steps the plans let the page draw now, in order (docs/protocol.md, "Planned
   * steps"): each pending key right after the last step shown whose plan has come and
   * covers it. The view moves on with each; the server's step of the same seq is then
   * `again` (or, if it differs, shown instead).
   */
  predictNext() {
    const out = [];
    while (this.planned && this.view && !this.view.done) {
      const seq = this.shown + 1;
      const k = this.pending.find((p) => p.episode === this.episode && p.seq === seq);
      const plan = this.plans.get(seq);
      if (!k || !plan || !(k.key in plan)) break;
      const step = predictStep(this.view, k.key, plan[k.key], this.episode, seq);
      if (step === null) break;
      this.predicted.set(seq, step);
      this.shown = seq;
      const { x, y, mode, done } = step;
      this.view = { ...this.view, x, y, mode, done, t: seq + 1 };
      if (done) this.queue = [];
      out.push(step);
    }
    return out;
  }

  /**
   * The keys pressed after key `seq` of `episode`: numbered after it, or waiting to be
   * numbered. Steps are drawn in order, so while step `seq` is drawing none of them is
   * drawn yet (catch-up, animation.js planStep). 0 for another episode.
   */
  pressedAfter(episode, seq) {
    if (episode !== this.episode || !Number.isInteger(seq)) return 0;
    return Math.max(0, this.nextSeq - 1 - seq) + this.queue.length;
  }

  /** A key of this episode was sent and its step has not come back. */
  inFlight() {
    return this.pending.some((k) => k.episode === this.episode && !k.stepped);
  }

  /** A key pressed now would be sent at once. */
  ready() {
    return !this.busy() && this.queue.length === 0;
  }

  /** Number key `key` and send it; `pressed` as in take() (a queued key's, from its press). */
  pressNow(key, press = null, pressed = null) {
    const k = {
      episode: this.episode,
      seq: this.nextSeq,
      key,
      client_ms: pressed?.client_ms ?? this.wallMs(), // when pressed, not when sent
      press,
      facts: this.facts(this.nextSeq, pressed?.seen ?? null),
      stepped: false,
      dueAt: null,
    };
    this.nextSeq += 1;
    if (this.screen && k.seq > 0 && !("shown_ms" in k.facts)) this.early.add(k.seq);
    this.pending.push(k);
    this.schedule(k.seq, this.now());
  }

  /**
   * Key `seq` of `episode` went before the step before it was drawn, and no one has
   * been told of that display yet: true once (the caller tells the input log).
   */
  takenEarly(episode, seq) {
    if (episode !== this.episode || !this.early.has(seq)) return false;
    this.early.delete(seq);
    return true;
  }

  /** After an answer or the page's animation: the queued key, if it may go now. */
  pump() {
    if (this.queue.length === 0 || this.busy()) return;
    if (this.view === null || this.view.done) {
      this.queue = [];
      return;
    }
    const { key, press, pressed } = this.queue.shift();
    this.pressNow(key, press, pressed);
  }

  /**
   * (Re-)send every pending key of this episode from `fromSeq` on, in order, the first at
   * `at` and each later one keyGapMs after the one before (each is fresh to the server,
   * whose min_key_interval_ms would refuse them back to back).
   */
  schedule(fromSeq, at) {
    let due = at;
    const prior = this.pending.filter((k) => k.seq < fromSeq && k.dueAt !== null);
    if (prior.length) due = Math.max(due, prior[prior.length - 1].dueAt + this.keyGapMs);
    for (const k of this.pending) {
      if (k.episode !== this.episode || k.seq < fromSeq) continue;
      k.dueAt = due;
      due += this.keyGapMs;
    }
    this.flush();
  }

  /** Send the keys whose time has come, in seq order. */
  flush() {
    if (!this.linked() || this.resync) return;
    const t = this.now();
    for (const k of this.pending) {
      if (k.dueAt === null) continue;
      if (k.dueAt > t) break; // order: a later key never overtakes this one
      k.dueAt = null;
      const frame = { type: "key", episode: k.episode, seq: k.seq, key: k.key, client_ms: k.client_ms };
      if (k.press !== null && k.press !== undefined) frame.press = k.press;
      Object.assign(frame, k.facts); // the same on a re-send: what the page knew
      if (k.sentAt === undefined) k.sentAt = t; // the round trip runs from the first sending
      this.send(frame);
    }
  }

  /**
   * The display facts of key `seq` as it goes out now (docs/protocol.md, "What was on the
   * screen"): those known, none without a screen record. `seen`: at its press.
   */
  facts(seq, seen) {
    if (!this.screen) return {};
    const out = { ...this.screen.keyFacts(this.episode, seq), seen, queued: this.queue.length };
    return Object.fromEntries(Object.entries(out).filter(([, v]) => Number.isFinite(v)));
  }

  /** When a key is due to go (monotonic ms); none while the keys wait for a state. */
  dueTimes() {
    if (this.resync) return [];
    return this.pending.filter((k) => k.dueAt !== null).map((k) => k.dueAt);
  }
}
