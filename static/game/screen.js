// What was on the worker's screen (docs/protocol.md, "What was on the screen"): for each
// episode, the last step whose result has finished drawing, when each recent step's
// result finished drawing, and each recent key's round trip. The page tells it (drawn(),
// answered()); the key queue and the input log read it into the `key` frames' `seen`,
// `shown_ms`, `rtt_ms` and the `inputs` frame's `shown`. No DOM and no timers
// (tests/js/screen.test.mjs).

export const MAX_RTT_MS = 3600000; // a round trip the server takes (protocol.py MAX_RTT_MS)
const KEPT_STEPS = 8; // display times and round trips kept per episode (the newest)
const KEPT_EPISODES = 4; // episodes remembered (the one on screen and the last ones)

function trim(map, keep) {
  while (map.size > keep) map.delete(map.keys().next().value);
}

export class ScreenRecord {
  constructor() {
    // episode -> {seen: int, shown: Map(seq -> wall ms), rtt: Map(seq -> ms)}
    this.episodes = new Map();
  }

  of(episode) {
    let e = this.episodes.get(episode);
    if (e === undefined) {
      e = { seen: null, shown: new Map(), rtt: new Map() };
      this.episodes.set(episode, e);
      trim(this.episodes, KEPT_EPISODES);
    }
    return e;
  }

  /**
   * The result of step `seq` of `episode` has finished drawing at `wallMs` (the clock of
   * `client_ms`); `seq` -1 is the trial's start, and a state drawn as it is stands for
   * its step `t - 1`.
   */
  drawn(episode, seq, wallMs) {
    if (typeof episode !== "string" || !Number.isInteger(seq) || seq < -1) return;
    const e = this.of(episode);
    if (e.seen === null || seq > e.seen) e.seen = seq;
    if (!e.shown.has(seq)) e.shown.set(seq, wallMs);
    trim(e.shown, KEPT_STEPS);
  }

  /** Key `seq` of `episode` went out `ms` before its step came back (its first round trip). */
  answered(episode, seq, ms) {
    if (typeof episode !== "string" || !Number.isInteger(seq)) return;
    const e = this.of(episode);
    if (!e.rtt.has(seq)) e.rtt.set(seq, ms);
    trim(e.rtt, KEPT_STEPS);
  }

  /** The last step of `episode` drawn so far (-1: its start only), or null: nothing yet. */
  seen(episode) {
    return this.episodes.get(episode)?.seen ?? null;
  }

  /** When step `seq`'s result finished drawing (wall ms), or null. */
  shownMs(episode, seq) {
    const ms = this.episodes.get(episode)?.shown.get(seq);
    return Number.isFinite(ms) ? ms : null;
  }

  /** Key `seq`'s round trip (ms) within the bound the server takes, or null. */
  rttMs(episode, seq) {
    const ms = this.episodes.get(episode)?.rtt.get(seq);
    return Number.isFinite(ms) && ms >= 0 && ms <= MAX_RTT_MS ? ms : null;
  }

  /** The display facts a `key` frame for key `seq` carries (null: unknown). */
  keyFacts(episode, seq) {
    return { shown_ms: this.shownMs(episode, seq - 1), rtt_ms: this.rttMs(episode, seq - 1) };
  }

  /** The `inputs` frame's `shown` for step `seq`, once it has been drawn; else null. */
  shownOf(episode, seq) {
    const ms = this.shownMs(episode, seq);
    return ms === null ? null : { seq, client_ms: ms, rtt_ms: this.rttMs(episode, seq) };
  }
}
