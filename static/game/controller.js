// The game on the page (docs/game.md): the keyboard, the status lines, the `#game` data
// attributes the browser tests read, a real WebSocket wired to the protocol state machine
// (protocol.js), and the animation (animation.js) drawn on the canvas (render.js).
//
// Steps and states are shown in the order they arrived, one at a time: a step animates,
// and the step or state after it waits (`display`). While anything is on screen or
// waiting, the protocol holds fresh keys back (`setViewBusy`), so one key is in flight
// and at most three more wait (docs/game.md, "Keys"). Every game key pressed is logged
// (the protocol's input log), kept in sessionStorage until the server has stored it.
// After a trial's last step its end screen (`onBreak`) waits for Enter or a click.
// With planned steps the page catches up (docs/game.md, "Planned steps"): with keys
// pressed behind a step its move is drawn faster, and an automatic switch's turn goes on
// (`turn`) while the next moves are drawn; a rotation, another switch or a state waits
// for it, and the steps drawn under it count as drawn when it ends.

import { BREAK_MIN_MS, cueFor, planStep, poseAt, restPose, turns } from "./animation.js";
import { GameProtocol } from "./protocol.js";
import { cellSize, drawScene, fitCanvas, parseRows } from "./render.js";

const KEY_NAMES = {
  ArrowLeft: "left",
  ArrowRight: "right",
  ArrowUp: "up",
  ArrowDown: "down",
  " ": "rotate",
  Spacebar: "rotate",
};

const MODE_TEXT = {
  H: "horizontal mode: \u2190 \u2192 move",
  V: "vertical mode: \u2191 \u2193 move",
};

const LOST = "Connection lost \u2014 reconnecting";
const PROBLEM = "Connection problem: your keys are kept and will be sent.";
const ASSIST_INTRO =
  "From now on the system may switch the robot\u2019s mode for you: the robot then " +
  "flashes yellow while it turns.";
const ASSIST_INTRO_MS = 8000;
// A step's animation ends with the frame that draws its end pose (what the keys say was
// on the screen is stamped there, docs/protocol.md "What was on the screen"); a timer
// this long after the planned end ends it where no frame comes (a hidden tab).
export const END_FALLBACK_MS = 50;

function now() {
  return performance.now();
}

/** This page's own id (random, made once per page load): every hello carries it. */
function newPageId() {
  const bytes = crypto.getRandomValues(new Uint8Array(12));
  return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}

/** A figure as the end screens show it: whole, or with one decimal. */
function fmt(x) {
  return Number.isInteger(x) ? String(x) : x.toFixed(1);
}

/** `1 key`, `12 keys`, `1.5 time units`: a count with its noun (the figure as fmt gives it). */
function plural(n, word) {
  return `${fmt(n)} ${word}${n === 1 ? "" : "s"}`;
}

/** The bonus of `[payment]` for a total user cost (server/study/config.py Payment.bonus_usd). */
export function bonusUsd(pay, cost) {
  const saved = Math.max(0, pay.reference_cost - cost);
  return Math.round(Math.min(pay.bonus_cap_usd, saved * pay.bonus_per_point_usd) * 100) / 100;
}

export class Game {
  /**
   * @param {object} options
   * @param {HTMLElement} options.root   element carrying the data-* attributes
   * @param {HTMLCanvasElement} options.canvas
   * @param {string} options.token       the participant's session token
   * @param {number} options.practiceTrials
   * @param {number} [options.minKeyIntervalMs]  the server's min_key_interval_ms (the
   *   page data's `limits`): the re-sent keys' spacing follows it
   * @param {(text: string) => void} [options.onCounter]
   * @param {(text: string) => void} [options.onCue]
   * @param {(text: string) => void} [options.onStatus]
   * @param {(text: string) => void} [options.onMode]
   * @param {(text: string) => void} [options.onDescribe]  the state in words (screen readers)
   * @param {(info: object|null) => void} [options.onBreak]  a trial's end screen (null: hide)
   * @param {{base_usd: number, bonus_per_point_usd: number, bonus_cap_usd: number,
   *   reference_cost: number}} [options.payment]  the study's pay rule (the end screens)
   * @param {{promptSeconds?: number, timeoutMinutes?: number}} [options.idle]
   * @param {(shown: boolean) => void} [options.onIdle]  "are you still there?" (false: hide)
   * @param {() => void} [options.onIdleTimeout]  no key for `timeoutMinutes`: the part ends
   * @param {() => void} [options.onFinished]
   * @param {(message: string) => void} [options.onFatal]
   */
  constructor(options) {
    this.opt = options;
    this.root = options.root;
    this.canvas = options.canvas;
    this.ctx = this.canvas.getContext("2d");
    this.ws = null;
    this.stopped = false; // the game stopped: no socket, no drawing
    this.logging = true; // game keys are still logged (until stop(): finished, or the part ended)
    this.phase = "connecting";
    this.link = "connecting"; // the protocol's last reported phase

    this.view = null; // the state on screen, with the steps shown since
    this.rows = [];
    this.mode = "H";
    this.robot = restPose(0, 0, "H"); // drawn position (cells) and angle (rad) at rest
    this.anim = null; // the step being animated
    this.animStep = null; // its step frame
    this.turn = null; // catch-up: a switch's turn still drawn, {anim, steps drawn under it}
    this.switchCueUntil = 0; // the last switch's explanation shows until then
    this.display = []; // steps and states waiting for the animation: {kind, ...}
    this.pause = null; // a trial's end screen: {episode, trial, practice, reached, ready}
    this.idlePrompt = false; // "are you still there?" shows
    this.lastInputAt = now();
    this.viewBusy = false;
    this.stateToDraw = null; // a state applied, not drawn yet: {episode, seq}
    this.stepsShown = 0;
    this.shakeUntil = 0;
    this.flashUntil = 0;
    this.cell = 0;
    this.timers = {
      wake: null,
      anim: null,
      turn: null,
      hold: null,
      cue: null,
      countdown: null,
      idle: null,
    };
    this.flags = new Set(); // flag(): also kept here, for a page without sessionStorage

    const saved = this.loadResume();
    this.proto = new GameProtocol({
      token: options.token,
      send: (frame) => this.sendFrame(frame),
      now,
      wallMs: () => Date.now(),
      episode: saved.episode,
      lastAck: saved.acked,
      minKeyIntervalMs: options.minKeyIntervalMs,
      log: this.loadLog(),
      reload: true, // a new Game is a (re)loaded page
      page: newPageId(),
      post: (frame) => this.postLog(frame),
      hooks: {
        open: () => this.openSocket(),
        close: (code) => this.closeSocket(code),
        wake: (at) => this.wake(at),
        state: (view, how) => this.enqueue({ kind: "state", view, how }),
        step: (step) => this.enqueue({ kind: "step", step }),
        ack: (episode, seq) => this.onAck(episode, seq),
        log: (kept) => this.saveLog(kept),
        link: (info) => this.onLink(info),
        rtt: (ms) => this.onRtt(ms),
        fatal: (message) => this.fatal(message),
        warn: (message) => console.warn("assistlab:", message),
        notice: (code) => {
          if (code === "unreplayable") this.cue("This trial could not go on: the next one starts.");
        },
      },
    });
    this.onKeyDown = this.onKeyDown.bind(this);
    // prefers-reduced-motion: no shake and no pulsing halo (the moves keep their timing:
    // it is part of the task, docs/game.md)
    this.still = Boolean(window.matchMedia?.("(prefers-reduced-motion: reduce)").matches);
    this.onOnline = () => this.proto.online();
    this.onOffline = () => this.proto.offline();
    this.onPageHide = () => this.proto.flushLog(true); // a closing tab sends what it can
    this.draw = this.draw.bind(this);
  }

  // --- lifecycle ---------------------------------------------------------------------

  start() {
    window.addEventListener("keydown", this.onKeyDown);
    window.addEventListener("online", this.onOnline); // the network is back: reconnect now
    window.addEventListener("offline", this.onOffline);
    window.addEventListener("pagehide", this.onPageHide);
    this.canvas.focus({ preventScroll: true });
    this.watchIdle();
    this.status("Connecting\u2026");
    this.proto.start();
    requestAnimationFrame(this.draw);
  }

  /** The game is over on this page (finished, or the part ended): nothing more, not
   * even the input log. */
  stop() {
    this.halt();
    if (!this.logging) return;
    this.logging = false;
    window.removeEventListener("keydown", this.onKeyDown);
    window.removeEventListener("pagehide", this.onPageHide);
    clearTimeout(this.timers.wake);
  }

  /** The game stops (and its socket), but the game keys pressed on this page are still
   * logged, `stopped`, and sent over HTTP (another tab took over: fatal()). */
  halt() {
    if (this.stopped) return;
    this.stopped = true;
    window.removeEventListener("online", this.onOnline);
    window.removeEventListener("offline", this.onOffline);
    clearTimeout(this.timers.countdown);
    clearTimeout(this.timers.idle);
    if (this.idlePrompt) {
      this.idlePrompt = false;
      if (this.opt.onIdle) this.opt.onIdle(false);
    }
    this.proto.stop();
    this.closeSocket(1000);
  }

  /** Log a page event (focus, blur, resize, visibility, reload) on the socket. */
  logEvent(kind, data = {}) {
    this.proto.logEvent(kind, data);
  }

  fatal(message) {
    this.setPhase("stopped");
    this.status(message);
    this.halt();
    this.proto.flushLog(true); // what the page still holds goes over HTTP at once
    if (this.opt.onFatal) this.opt.onFatal(message);
  }

  /** `POST /api/inputs`: an `inputs` frame once the socket is gone; resolves to its
   * `logged`, rejects with the HTTP status (protocol.js decides what to do). */
  async postLog(frame) {
    const response = await fetch("/api/inputs", {
      method: "POST",
      headers: { "Content-Type": "application/json", Authorization: `Bearer ${this.opt.token}` },
      body: JSON.stringify(frame),
      keepalive: true, // also while the tab closes
    });
    if (!response.ok) throw Object.assign(new Error(`HTTP ${response.status}`), { status: response.status });
    return response.json();
  }

  // --- the socket --------------------------------------------------------------------

  /** A new socket for the protocol; the old one's late events are ignored. */
  openSocket() {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    let ws;
    try {
      ws = new WebSocket(`${scheme}://${location.host}/ws`); // the token goes in the hello
    } catch {
      setTimeout(() => this.proto.closed(1006, "cannot open"), 0);
      return;
    }
    this.ws = ws;
    ws.addEventListener("open", () => {
      if (this.ws === ws) this.proto.opened();
    });
    ws.addEventListener("message", (ev) => {
      if (this.ws === ws && typeof ev.data === "string") this.proto.received(ev.data);
    });
    ws.addEventListener("close", (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      this.proto.closed(ev.code, ev.reason);
    });
  }

  /** Drop the current socket (stalled, finished, stopped): the protocol already knows. */
  closeSocket(code) {
    const ws = this.ws;
    this.ws = null;
    if (!ws) return;
    try {
      ws.close(code === 1000 ? 1000 : 4000, code === 1000 ? "done" : "stalled");
    } catch {
      // already closing
    }
  }

  sendFrame(frame) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) this.ws.send(JSON.stringify(frame));
  }

  /** The protocol wants tick() at `at`; every call into it ends here, so refresh too. */
  wake(at) {
    clearTimeout(this.timers.wake);
    this.timers.wake = null;
    if (at !== null && this.logging) {
      this.timers.wake = setTimeout(() => this.proto.tick(), Math.max(0, at - now()));
    }
    this.setAttrs();
  }

  // --- what the protocol reports -----------------------------------------------------

  onLink({ phase, delayMs, problem }) {
    this.link = phase;
    this.root.dataset.link = phase;
    clearTimeout(this.timers.countdown);
    if (this.stopped || phase === "stopped") return; // fatal() or the end says why
    if (phase === "suspect") {
      // no answer for a second (or the browser is offline): keys still go in the queue
      this.status(PROBLEM);
      return;
    }
    if (phase === "connected") {
      if (this.view && (this.phase === "connecting" || this.phase === "reconnecting")) {
        this.setPhase("playing");
      }
      this.status("Connected.");
      return;
    }
    if (phase === "connecting" || phase === "syncing") {
      if (!this.view) return; // the first connection: "Connecting..." is already shown
    }
    if (this.phase === "playing" || this.phase === "connecting") {
      this.setPhase(this.view ? "reconnecting" : "connecting");
    }
    if (phase === "reconnecting") {
      this.countdown(problem ? `${problem} ` : "", now() + delayMs);
    } else if (this.view) {
      this.status(`${LOST}\u2026`);
    }
  }

  /** "... reconnecting in 2.5 s", counted down until the reconnect. */
  countdown(why, at) {
    const left = Math.max(0, at - now());
    const wait = left >= 1000 ? Math.ceil(left / 1000) : Math.ceil(left / 100) / 10;
    this.status(`${why}${LOST} in ${wait} s\u2026`);
    if (left > 0) {
      const next = left >= 1000 ? left % 1000 || 1000 : left; // to the next whole second
      this.timers.countdown = setTimeout(() => this.countdown(why, at), Math.max(10, next));
    }
  }

  onAck(episode, seq) {
    this.root.dataset.acked = String(seq);
    this.saveResume({ episode, acked: seq });
  }

  onRtt(ms) {
    this.root.dataset.rtt = String(Math.round(ms));
    if (this.phase === "playing") this.status(`Connected (${Math.round(ms)} ms).`);
  }

  // --- showing steps and states in order ---------------------------------------------

  enqueue(item) {
    this.display.push(item);
    if (this.pause) this.showBreak(); // the next trial's state: the figures of this one
    this.drain();
  }

  /** Show what waits, one item at a time: a step animates before the next item shows. */
  drain() {
    while (!this.anim && !this.pause && this.display.length && !this.stopped) {
      const next = this.display[0];
      // one turn on screen at a time: only a move goes on under a switch's turn
      if (this.turn && (next.kind !== "step" || turns(next.step))) break;
      const item = this.display.shift();
      if (item.kind === "state") this.applyState(item.view, item.how);
      else this.animateStep(item.step);
    }
    this.syncBusy();
  }

  /** Fresh keys wait while a step animates, an end screen shows, or something waits. */
  syncBusy() {
    const busy =
      this.anim !== null || this.turn !== null || this.pause !== null || this.display.length > 0;
    if (busy !== this.viewBusy) {
      this.viewBusy = busy;
      this.proto.setViewBusy(busy);
    }
    this.setAttrs();
  }

  applyState(view, how) {
    if (view.finished) {
      this.view = null;
      this.setPhase("finished");
      this.cue("All trials done.");
      this.status("Finished.");
      this.clearResume();
      this.stop();
      if (this.opt.onFinished) this.opt.onFinished();
      return;
    }
    if (how.newEpisode) {
      this.proto.dropQueued(); // pressed while the last trial was ending
      if (view.practice) this.cue("Practice round: try the keys.");
      else if (view.assisted && !this.flag("introduced")) {
        // the first trial in which the robot may switch: said before it happens
        this.cue(ASSIST_INTRO, ASSIST_INTRO_MS);
        this.flag("introduced", true);
      } else this.cue("");
    }
    const first = this.view === null;
    if (how.jump || how.newEpisode || first) {
      this.view = view;
      this.rows = parseRows(view.map.rows);
      this.robot = restPose(view.x, view.y, view.mode);
      this.mode = view.mode;
      this.resize();
      // drawn as it is (its step t - 1): stamped by the first frame that shows it
      this.stateToDraw = { episode: view.episode, seq: view.t - 1 };
    } else {
      const { x, y, done } = this.view; // the steps shown since stay on screen
      this.view = { ...view, x, y, mode: this.mode, done };
    }
    this.updateCounter();
    this.updateMode();
    if (this.phase !== "stopped") {
      this.setPhase(this.link === "connected" ? "playing" : "reconnecting");
    }
  }

  animateStep(step) {
    const modeBefore = this.mode;
    const start = now();
    // catch-up with planned steps: the keys pressed behind it and not drawn yet
    const waiting = this.proto.planned() ? this.proto.pressedAfter(step.episode, step.seq) : null;
    const anim = planStep(this.robot, modeBefore, step, this.rows, start, waiting);
    this.anim = anim;
    if (anim.shakeUntil) this.shakeUntil = anim.shakeUntil;
    if (anim.flashUntil) this.flashUntil = anim.flashUntil;
    const cue = cueFor(step, modeBefore);
    // a plain move does not blank a switch's explanation before its time is up: with
    // catch-up the next move is drawn a moment after the switch, under its turn
    const keep = cue && cue.text === "" && start < this.switchCueUntil;
    if (cue && !keep) this.cue(cue.text, cue.ms);
    if (cue && !keep && step.action === "switch") this.switchCueUntil = start + cue.ms;
    this.view = { ...this.view, x: step.x, y: step.y, mode: step.mode, done: step.done };
    this.mode = step.mode;
    this.updateMode();
    this.animStep = step;
    this.timers.anim = setTimeout(
      () => this.endAnimation(step),
      anim.hold - start + END_FALLBACK_MS,
    );
  }

  /** The step no longer holds the page (`hold`: its end, or with catch-up the end of its
   * own move while its switch's turn goes on). */
  endAnimation(step) {
    if (this.anim === null || this.animStep !== step) return; // ended by a frame already
    clearTimeout(this.timers.anim);
    const anim = this.anim;
    this.anim = null;
    this.animStep = null;
    this.robot = restPose(step.x, step.y, step.mode);
    if (anim.end > anim.hold) {
      // its turn goes on under the next moves; it is drawn once the turn ends
      this.turn = { anim, steps: [] };
      this.timers.turn = setTimeout(() => this.endTurn(anim), anim.end - now() + END_FALLBACK_MS);
    }
    if (this.turn) this.turn.steps.push(step);
    else this.stepDrawn(step);
    this.drain();
  }

  /** A switch's turn drawn under later moves has ended: it and they are now drawn. */
  endTurn(anim) {
    if (this.turn === null || this.turn.anim !== anim) return; // ended by a frame already
    clearTimeout(this.timers.turn);
    const { steps } = this.turn;
    this.turn = null;
    for (const step of steps) this.stepDrawn(step);
    this.drain();
  }

  /** Step `step`'s result has finished drawing. */
  stepDrawn(step) {
    this.stepsShown += 1;
    this.drawnNow(step.episode, step.seq, step.done); // before a waiting key may go
    if (step.done) this.openBreak(step);
  }

  /** A step's result (or a state) has finished drawing: what the next keys say was on
   * the screen (docs/protocol.md, "What was on the screen"). */
  drawnNow(episode, seq, done) {
    this.proto.drawn(episode, seq, done);
  }

  // --- a trial's end screen ----------------------------------------------------------

  /** The trial on screen is over: its end screen, until Enter or a click (`proceed`). */
  openBreak(step) {
    const s = this.view;
    this.pause = {
      episode: s.episode,
      trial: s.trial,
      practice: s.practice,
      reached: step.reached,
      ready: false,
    };
    if (this.phase !== "stopped") this.setPhase("between");
    this.cue(step.reached ? "Goal reached!" : "This trial is over.");
    clearTimeout(this.timers.hold);
    this.timers.hold = setTimeout(() => {
      if (!this.pause) return;
      this.pause.ready = true;
      this.showBreak();
    }, BREAK_MIN_MS);
    this.showBreak();
  }

  /** What the end screen says: the trial's figures (from the next state), the pay rule. */
  showBreak() {
    this.setAttrs(); // data-end-screen
    const b = this.pause;
    if (!b || !this.opt.onBreak) return;
    const next = this.display.find((item) => item.kind === "state")?.view;
    const p = this.opt.practiceTrials ?? 0;
    const n = (next?.trials ?? this.view?.trials ?? 0) - p;
    const title = b.practice
      ? p > 1
        ? `Practice round ${b.trial + 1} of ${p} done`
        : "Practice round done"
      : `Trial ${b.trial - p + 1} of ${n} done`;
    const lines = [b.reached ? "Goal reached!" : "This trial is over: it reached its step limit."];
    const ended = next?.ended?.trial === b.trial ? next.ended : null;
    if (ended) {
      // a cost, not points: fewer keys and less time make it lower, and lower is better
      lines.push(
        `This ${b.practice ? "round" : "trial"}: ${plural(ended.keys, "key")} and ` +
          `${plural(ended.time, "time unit")} of moves, a cost of ${fmt(ended.cost)} ` +
          "(lower is better).",
      );
    }
    lines.push(...this.payLines(b, next, n));
    const finished = Boolean(next?.finished);
    const ready = b.ready && next !== undefined;
    let upcoming = "Loading the next trial…";
    if (finished) upcoming = "All trials done. A few questions follow.";
    else if (next) {
      upcoming = next.practice
        ? `Next: practice round ${next.trial + 1} of ${p}.`
        : `Next: trial ${next.trial - p + 1} of ${n}${b.practice ? " (this one counts)" : ""}.`;
    }
    lines.push(upcoming);
    this.opt.onBreak({
      title,
      lines,
      button: finished ? "Continue to the questions" : "Start the next trial",
      ready,
      hint: ready ? "Press Enter or click the button to go on." : "",
    });
  }

  /** The bonus lines of an end screen (none when the study pays no bonus): the scored
   * trials' cost (lower is better) and the rule that turns it into the bonus. */
  payLines(b, next, n) {
    const pay = this.opt.payment;
    if (!pay || !(pay.bonus_cap_usd > 0 && pay.bonus_per_point_usd > 0)) return [];
    if (b.practice) return ["Practice rounds do not count towards your bonus."];
    const over = n === 1 ? "in the scored trial" : n === 2 ? "over both trials" : `over all ${n} trials`;
    const rule =
      `The bonus pays $${pay.bonus_per_point_usd.toFixed(2)} for every unit by which your ` +
      `cost ${over} stays below ${fmt(pay.reference_cost)}, up to ` +
      `$${pay.bonus_cap_usd.toFixed(2)}.`;
    const total = next?.scored_cost;
    if (typeof total !== "number") return [rule];
    if (next.finished) {
      return [
        `Your cost ${over}: ${fmt(total)}. Your bonus: ` +
          `$${bonusUsd(pay, total).toFixed(2)}, paid once your work is approved.`,
      ];
    }
    const done = b.trial - (this.opt.practiceTrials ?? 0) + 1;
    return [`Your cost so far, after ${done} of ${n} trials: ${fmt(total)}. ${rule}`];
  }

  /** The end screen takes Enter: its second is over and the next trial (or the end) is here. */
  canProceed() {
    return Boolean(this.pause?.ready) && this.display.some((item) => item.kind === "state");
  }

  /** Enter or the end screen's button: the next trial (or the end) shows. */
  proceed() {
    if (!this.canProceed()) return;
    this.pause = null;
    clearTimeout(this.timers.hold);
    this.lastInputAt = now();
    if (this.opt.onBreak) this.opt.onBreak(null);
    this.canvas.focus({ preventScroll: true });
    this.drain();
  }

  // --- "are you still there?" ------------------------------------------------------

  /** With the study's idle options: a prompt after `promptSeconds` without a key, and the
   * end of the part after `timeoutMinutes` (both counted only while connected). */
  watchIdle() {
    const idle = this.opt.idle ?? {};
    if (!(idle.promptSeconds > 0)) return;
    const check = () => {
      if (this.stopped) return;
      const t = now();
      const counting = this.link === "connected" && (this.phase === "playing" || this.phase === "between");
      if (!counting && !this.idlePrompt) this.lastInputAt = t; // waiting is not idling
      const quiet = t - this.lastInputAt;
      if (!this.idlePrompt && counting && quiet >= idle.promptSeconds * 1000) {
        this.idlePrompt = true;
        this.logEvent("idle", { phase: "prompt", idle_s: Math.round(quiet / 1000) });
        if (this.opt.onIdle) this.opt.onIdle(true);
        this.setAttrs();
      }
      if (this.idlePrompt && idle.timeoutMinutes > 0 && quiet >= idle.timeoutMinutes * 60000) {
        this.logEvent("idle", { phase: "timeout", idle_s: Math.round(quiet / 1000) });
        if (this.opt.onIdleTimeout) this.opt.onIdleTimeout();
        return;
      }
      this.timers.idle = setTimeout(check, 500);
    };
    this.timers.idle = setTimeout(check, 500);
  }

  /** Seconds since the last key (the idle timeout's count). */
  idleSeconds() {
    return Math.round((now() - this.lastInputAt) / 1000);
  }

  /** A key or click while "are you still there?" shows: the worker is back. */
  back() {
    const quiet = now() - this.lastInputAt;
    this.lastInputAt = now();
    if (!this.idlePrompt) return false;
    this.idlePrompt = false;
    this.logEvent("idle", { phase: "back", idle_s: Math.round(quiet / 1000) });
    if (this.opt.onIdle) this.opt.onIdle(false);
    this.setAttrs();
    return true;
  }

  // --- keys --------------------------------------------------------------------------

  onKeyDown(ev) {
    if (ev.altKey || ev.ctrlKey || ev.metaKey) return; // the browser's
    const wasAway = this.back();
    if (ev.key === "Enter" && this.pause && !this.stopped) {
      ev.preventDefault();
      if (!wasAway) this.proceed();
      return;
    }
    const name = KEY_NAMES[ev.key] ?? (ev.code === "Space" ? "rotate" : undefined);
    if (name === undefined) return;
    ev.preventDefault(); // the arrows and space must not scroll the page
    // every game key is logged: what the page did with it, and why (docs/data.md)
    let block = null;
    if (this.stopped) block = "stopped"; // the page shows why the game stopped
    else if (wasAway) block = "paused"; // it answered "are you still there?"
    else if (this.pause || this.view?.done || this.phase === "between") block = "trial_over";
    else if (!this.view) block = "not_started";
    this.proto.keydown(name, { repeat: ev.repeat, block, episode: this.view?.episode ?? null });
  }

  // --- page text and data attributes -------------------------------------------------

  setPhase(phase) {
    this.phase = phase;
    this.setAttrs();
  }

  /** `data-ready` is 1 when a key pressed now would be sent at once. */
  ready() {
    const drawing = this.viewBusy && !this.proto.planned(); // planned keys go while it draws
    return this.phase === "playing" && !drawing && this.proto.ready() && !this.view?.done;
  }

  setAttrs() {
    const d = this.root.dataset;
    d.phase = this.phase;
    d.ready = this.ready() ? "1" : "0";
    d.steps = String(this.stepsShown);
    // what lies over the grid: a trial's end screen (`waiting`: Enter does not go on
    // yet; `ready`: it does) and "are you still there?" (docs/game.md)
    d.endScreen = this.pause ? (this.canProceed() ? "ready" : "waiting") : "none";
    d.idle = this.idlePrompt ? "1" : "0";
    const s = this.view;
    if (s) {
      d.episode = String(s.episode);
      d.goal = String(s.goal);
      d.goalX = String(s.map.goals[s.goal][0]);
      d.goalY = String(s.map.goals[s.goal][1]);
      d.x = String(s.x);
      d.y = String(s.y);
      d.mode = s.mode;
      d.trial = String(s.trial);
      d.practice = s.practice ? "1" : "0";
      d.map = s.map.name;
      this.describe(s);
    }
  }

  /** The canvas's state in words, for a screen reader; said again only when it changes. */
  describe(s) {
    const [gx, gy] = s.map.goals[s.goal];
    const mode = s.mode === "H" ? "horizontal (left and right)" : "vertical (up and down)";
    const text =
      `Robot at column ${s.x + 1}, row ${s.y + 1}, in ${mode} mode. ` +
      `Your goal is number ${s.goal + 1}, at column ${gx + 1}, row ${gy + 1}.` +
      (s.done ? " This trial is over." : "");
    if (text === this.described) return;
    this.described = text;
    if (this.opt.onDescribe) this.opt.onDescribe(text);
  }

  updateCounter() {
    const s = this.view;
    const p = this.opt.practiceTrials ?? 0;
    const text = s.practice
      ? p > 1
        ? `Practice ${s.trial + 1} of ${p}`
        : "Practice"
      : `Trial ${s.trial - p + 1} of ${s.trials - p}`;
    if (this.opt.onCounter) this.opt.onCounter(text);
  }

  updateMode() {
    if (this.opt.onMode) this.opt.onMode(`Robot: ${MODE_TEXT[this.mode] ?? ""}`);
  }

  cue(text, ms = 0) {
    clearTimeout(this.timers.cue);
    this.switchCueUntil = 0; // (animateStep sets it again for a switch's explanation)
    if (this.opt.onCue) this.opt.onCue(text);
    if (ms > 0) this.timers.cue = setTimeout(() => this.opt.onCue && this.opt.onCue(""), ms);
  }

  status(text) {
    if (this.opt.onStatus) this.opt.onStatus(text);
  }

  // --- where a reload resumes ---------------------------------------------------------

  storageKey() {
    return `assistlab:game:${this.opt.token.slice(0, 16)}:resume`;
  }

  /** The episode and last ack of this tab, for the hello after a reload. */
  loadResume() {
    try {
      const saved = JSON.parse(sessionStorage.getItem(this.storageKey()) ?? "null");
      if (saved && typeof saved.episode === "string" && Number.isInteger(saved.acked)) {
        return saved;
      }
    } catch {
      // no storage (privacy mode) or a stale value: start without
    }
    return { episode: null, acked: -1 };
  }

  /** A flag of this session kept across reloads (sessionStorage); `set` to raise it. */
  flag(name, set = false) {
    const key = `${this.storageKey()}:${name}`;
    if (set) this.flags.add(name);
    try {
      if (set) sessionStorage.setItem(key, "1");
      return this.flags.has(name) || sessionStorage.getItem(key) === "1";
    } catch {
      return this.flags.has(name);
    }
  }

  logKey() {
    return `${this.storageKey().replace(/:resume$/, "")}:log`;
  }

  /** The input log kept over a reload: keydowns the server has not stored yet. */
  loadLog() {
    try {
      return JSON.parse(sessionStorage.getItem(this.logKey()) ?? "null") ?? undefined;
    } catch {
      return undefined;
    }
  }

  saveLog(kept) {
    try {
      sessionStorage.setItem(this.logKey(), JSON.stringify(kept));
    } catch {
      // no storage: the log lives as long as the page
    }
  }

  saveResume(value) {
    try {
      sessionStorage.setItem(this.storageKey(), JSON.stringify(value));
    } catch {
      // no storage: a reload then says hello without an episode, which is allowed
    }
  }

  clearResume() {
    try {
      sessionStorage.removeItem(this.storageKey());
      sessionStorage.removeItem(this.logKey());
    } catch {
      // nothing stored
    }
  }

  // --- drawing -----------------------------------------------------------------------

  resize() {
    if (!this.view) return;
    const { width, height } = this.view.map;
    this.cell = cellSize(width, height, this.root.parentElement?.clientWidth, window.innerHeight);
    fitCanvas(this.canvas, this.ctx, this.view.map, this.cell, window.devicePixelRatio || 1);
  }

  draw() {
    if (this.phase === "finished" || this.phase === "stopped") return;
    requestAnimationFrame(this.draw);
    if (!this.view || !this.cell) return;
    const t = now();
    let pose = this.anim ? poseAt(this.anim, t) : this.robot;
    if (this.turn) pose = { ...pose, angle: poseAt(this.turn.anim, t).angle }; // moved under it
    drawScene(this.ctx, {
      map: this.view.map,
      rows: this.rows,
      goal: this.view.goal,
      pose,
      cell: this.cell,
      t,
      shakeUntil: this.shakeUntil,
      flashUntil: this.flashUntil,
      still: this.still,
    });
    if (this.stateToDraw) {
      // a state is on screen with the frame that drew it: the first after it was applied
      // can come tens of ms later, while the page lays the game screen out
      const { episode, seq } = this.stateToDraw;
      this.stateToDraw = null;
      this.drawnNow(episode, seq, false);
    }
    if (this.turn && t >= this.turn.anim.end) this.endTurn(this.turn.anim); // its end pose drawn
    if (this.anim && t >= this.anim.hold) this.endAnimation(this.animStep);
  }
}
