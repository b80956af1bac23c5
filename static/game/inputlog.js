// The input log (docs/protocol.md, "The input log"): every game keydown, numbered per
// episode, sent in `inputs` frames in batches and re-sent until the server answers
// `logged`; what is not logged yet is handed to the page to keep over a reload. No DOM
// and no timers (tests/js/inputlog.test.mjs): frames go to an injected `send`.

export const LOG_BATCH_MS = 1000; // keydowns gather this long before an `inputs` frame
export const LOG_RESEND_MS = 3000; // an `inputs` frame not `logged` by then goes again
export const LOG_FRAME_KEYS = 32; // keydowns in one `inputs` frame (the server's limit)
export const LOG_KEPT = 2000; // unacknowledged keydowns kept (the oldest go beyond)
export const LOG_EPISODES = 8; // episodes whose keydown count is remembered
export const LOG_MAX_N = 100000; // an episode's log holds keydowns 0 to this - 1 (the server's)
export const MAX_EARLY = 50; // keydowns kept from before the first episode is known
// No keydown is numbered this far past what the server confirmed (a state's `presses`
// after a hello, a `logged`): a page that takes the episode over starts this far past
// it, so what this page still logs can never share a number with the other's
// (docs/protocol.md, "The input log"; the server's PRESS_RESERVE)
export const PRESS_RESERVE = 1000;

export class InputLog {
  /**
   * @param {object} o
   * @param {(frame: object) => void} o.send   put an `inputs` frame on the socket
   * @param {() => number} o.now               monotonic ms
   * @param {(kept: {entries: object[], counts: object}) => void} [o.save] what to keep
   *   over a reload, after every change
   * @param {(text: string) => void} [o.warn]
   * @param {{entries?: object[], counts?: object}} [o.saved] what a reload kept
   */
  constructor(o) {
    this.send = o.send;
    this.now = o.now;
    this.save = o.save ?? (() => {});
    this.warn = o.warn ?? (() => {});
    // keydowns not yet `logged` ({episode, n, key, client_ms, repeat, outcome, reason,
    // sentAt}), each episode's next keydown number, and keydowns pressed before any
    // episode was known
    const saved = o.saved ?? {};
    this.entries = Array.isArray(saved.entries)
      ? saved.entries.filter((e) => e && typeof e.episode === "string").map((e) => ({ ...e, sentAt: null }))
      : [];
    this.counts = new Map(Object.entries(saved.counts ?? {}).filter(([, v]) => Number.isInteger(v)));
    this.known = new Map(); // episode -> the next number the server has confirmed
    this.full = new Set(); // episodes whose reserve ran out (said once)
    this.early = [];
    this.dueAt = this.entries.length ? 0 : null; // when flush() has something to send
    // the display of an episode's last step (`shown`, carryShown()): episode -> {shown,
    // carriedBy: the keydown numbers of the frames that carried it}; and each episode's
    // last keydown, to carry it when every keydown of the episode was logged already
    this.finals = new Map();
    this.lastOf = new Map();
    // the display of other steps that no key frame carried (`drawn`, carryDrawn()):
    // episode -> [{shown, carriedBy}], carried like `shown`
    this.lates = new Map();
  }

  /**
   * Start `episode`'s keydown numbers at `from` at least (the state's `presses`).
   * `confirmed`: the server stored that `from` (the state after a hello, or a new
   * trial's), so numbers up to PRESS_RESERVE past it are this page's; a state after a
   * failed write counts what the server received, not stored, and confirms nothing.
   */
  countFrom(episode, from, confirmed = true) {
    if ((this.counts.get(episode) ?? 0) < from) this.counts.set(episode, from);
    if (confirmed) this.confirm(episode, from);
  }

  /** The server confirmed keydown numbers of `episode` below `next`. */
  confirm(episode, next) {
    if ((this.known.get(episode) ?? 0) < next) {
      this.known.set(episode, next);
      this.full.delete(episode);
    }
  }

  /** The keydowns pressed before any episode was known belong to `episode`. */
  adopt(episode) {
    for (const e of this.early.splice(0)) {
      this.record(episode, e.key, e.repeat, e.outcome, e.reason, e.client_ms, e.seen);
    }
  }

  /**
   * Log a keydown under `episode`; returns its number, or null (no episode known yet:
   * kept aside for adopt(); or beyond the LOG_MAX_N the server stores: not logged).
   */
  record(episode, key, repeat, outcome, reason, clientMs, seen = null) {
    const entry = { key, client_ms: clientMs, repeat: Boolean(repeat), outcome, reason };
    if (Number.isInteger(seen)) entry.seen = seen; // the last step drawn at the press
    if (typeof episode !== "string") {
      if (this.early.length < MAX_EARLY) this.early.push(entry);
      return null;
    }
    const n = this.counts.get(episode) ?? 0;
    if (n >= (this.known.get(episode) ?? 0) + PRESS_RESERVE) {
      // a thousand keydowns the server has not confirmed: the next page's numbers may
      // start here, so this one is not logged (a long outage, or a stopped page)
      if (!this.full.has(episode)) {
        this.full.add(episode);
        this.warn(`input log: ${PRESS_RESERVE} keydowns of ${episode} not confirmed; not logging more`);
      }
      return null;
    }
    this.counts.delete(episode); // re-inserted: the most recent episodes are kept
    this.counts.set(episode, n + 1);
    while (this.counts.size > LOG_EPISODES) this.counts.delete(this.counts.keys().next().value);
    if (n >= LOG_MAX_N) return null;
    this.entries.push({ episode, n, ...entry, sentAt: null });
    this.remember(episode, this.entries.at(-1));
    if (this.entries.length > LOG_KEPT) {
      this.entries.splice(0, this.entries.length - LOG_KEPT);
      this.warn(`input log: more than ${LOG_KEPT} keydowns unacknowledged; the oldest dropped`);
    }
    const batch = this.now() + LOG_BATCH_MS; // (a later re-send time is moved up)
    if (this.dueAt === null || this.dueAt > batch) this.dueAt = batch;
    this.keep();
    return n;
  }

  /** Every unacknowledged keydown goes again now (a new connection's state). */
  resendAll(open) {
    for (const e of this.entries) e.sentAt = null;
    this.flush(open, true);
  }

  /**
   * On an `open` socket, send the keydowns due (`all`: also those whose batch window is
   * still open) in `inputs` frames of consecutive numbers of one episode; then set when
   * the next batch or re-send is due (0 when closed: as soon as a socket has its state).
   */
  flush(open, all = false) {
    const t = this.now();
    if (open && (all || (this.dueAt !== null && t >= this.dueAt))) {
      const due = this.entries.filter((e) => e.sentAt === null || t - e.sentAt >= LOG_RESEND_MS);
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
        const frame = {
          type: "inputs",
          episode: run[0].episode,
          first: run[0].n,
          keys: run.map(({ key, client_ms, repeat, outcome, reason, seen }) =>
            seen === undefined
              ? { key, client_ms, repeat, outcome, reason }
              : { key, client_ms, repeat, outcome, reason, seen },
          ),
        };
        this.attachShown(frame, run);
        this.send(frame);
        for (const e of run) e.sentAt = t;
      }
    }
    const waiting = this.entries.filter((e) => e.sentAt === null).length;
    const oldest = this.entries.reduce((m, e) => (e.sentAt === null ? m : Math.min(m, e.sentAt)), Infinity);
    if (waiting) this.dueAt = open ? t + LOG_BATCH_MS : 0;
    else this.dueAt = Number.isFinite(oldest) ? oldest + LOG_RESEND_MS : null;
  }

  /** `logged`: the server stored keydowns `first` to `last` of `episode`. */
  onLogged(msg, open) {
    if (!Number.isInteger(msg.first) || !Number.isInteger(msg.last)) return;
    if (typeof msg.episode === "string") this.confirm(msg.episode, msg.last + 1);
    this.forget(msg.episode, msg.first, msg.last, open);
  }

  /** Keydowns `first` to `last` of `episode` are done with (stored, or refused for good). */
  forget(episode, first, last, open) {
    const before = this.entries.length;
    this.entries = this.entries.filter((e) => !(e.episode === episode && e.n >= first && e.n <= last));
    const final = this.finals.get(episode);
    if (final && [...final.carriedBy].some((n) => n >= first && n <= last)) {
      this.finals.delete(episode); // stored with a frame that carried it
    } else if (final) {
      this.carrier(episode); // a frame sent before it was known: another must go
    }
    const lates = this.lates.get(episode);
    if (lates) {
      const left = lates.filter((l) => ![...l.carriedBy].some((n) => n >= first && n <= last));
      if (left.length) this.lates.set(episode, left);
      else this.lates.delete(episode);
      if (left.length) this.carrier(episode);
    }
    if (this.entries.length !== before) {
      this.keep();
      this.flush(open); // the next re-send time
    }
  }

  // --- the display of a trial's last step (docs/protocol.md, "What was on the screen") ---

  /**
   * Carry `shown` ({seq, client_ms, rtt_ms}) on `episode`'s next `inputs` frames until one
   * is logged; if none of its keydowns waits to be sent, its last one goes again to carry
   * it (once those already on their way are logged: a frame of theirs may still carry it
   * if it has to be sent again).
   */
  carryShown(episode, shown) {
    this.finals.set(episode, { shown, carriedBy: new Set() });
    while (this.finals.size > LOG_EPISODES) this.finals.delete(this.finals.keys().next().value);
    this.carrier(episode);
  }

  /** A keydown of `episode` to carry its `shown`: one waiting, else its last again. */
  carrier(episode) {
    if (this.entries.some((e) => e.episode === episode)) return; // sent with, or after, them
    const last = this.lastOf.get(episode);
    if (!last) return; // no keydown of it in this page's life: nothing can carry it
    this.entries.push({ ...last, sentAt: null });
    const batch = this.now() + LOG_BATCH_MS;
    if (this.dueAt === null || this.dueAt > batch) this.dueAt = batch;
    this.keep();
  }

  /**
   * Carry `shown` of a step that is not the trial's last, whose next key went before it
   * was drawn (planned steps), in `drawn` on `episode`'s next `inputs` frames until one is
   * logged, as carryShown() does.
   */
  carryDrawn(episode, shown) {
    const lates = this.lates.get(episode) ?? [];
    if (lates.some((l) => l.shown.seq === shown.seq)) return;
    lates.push({ shown, carriedBy: new Set() });
    while (lates.length > LOG_FRAME_KEYS) lates.shift(); // the most a frame takes
    this.lates.delete(episode);
    this.lates.set(episode, lates);
    while (this.lates.size > LOG_EPISODES) this.lates.delete(this.lates.keys().next().value);
    this.carrier(episode);
  }

  attachShown(frame, run) {
    const final = this.finals.get(frame.episode);
    if (final) {
      frame.shown = final.shown;
      for (const e of run) final.carriedBy.add(e.n);
    }
    const lates = this.lates.get(frame.episode);
    if (lates?.length) {
      frame.drawn = lates.map((l) => l.shown);
      for (const l of lates) for (const e of run) l.carriedBy.add(e.n);
    }
  }

  remember(episode, entry) {
    const { sentAt, ...kept } = entry;
    this.lastOf.delete(episode);
    this.lastOf.set(episode, kept);
    while (this.lastOf.size > LOG_EPISODES) this.lastOf.delete(this.lastOf.keys().next().value);
  }

  /** Hand the page what it keeps over a reload: the unacknowledged keydowns, the counts. */
  keep() {
    const entries = this.entries.map(({ sentAt, ...e }) => e);
    this.save({ entries, counts: Object.fromEntries(this.counts) });
  }
}
