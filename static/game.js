// The game: a websocket client for docs/protocol.md and a canvas renderer (docs/game.md).
//
// One key is in flight at a time: a key is sent, its `step` answer is animated, and only
// then is the next key sent. A key pressed meanwhile is queued (at most one), never
// dropped. Every key is numbered per episode and kept until the server acknowledges it;
// after a reconnect the client says `hello` with its last ack and re-sends what is left.

const FAST_MS = 140; // one move onto a fast cell
const SLOW_MS = 3 * FAST_MS; // a slow cell takes about three times as long
const ROTATE_MS = 160; // the participant's own rotation
const SWITCH_MS = 550; // an automatic switch by the system: slow enough to notice
const BETWEEN_TRIALS_MS = 1300; // "goal reached" before the next trial appears
const PING_EVERY_MS = 5000;
const MAX_BACKOFF_MS = 8000;
const MAX_QUEUED_EVENTS = 50;

const KEYS = {
  ArrowLeft: "left",
  ArrowRight: "right",
  ArrowUp: "up",
  ArrowDown: "down",
  " ": "rotate",
  Spacebar: "rotate",
};

const COLOURS = {
  fast: "#ffffff",
  slow: "#7cc576",
  wall: "#2f5fb8",
  grid: "#c8ccd2",
  border: "#333a44",
  ring: "#7a828e",
  goal: "#e8710a",
  goalFill: "#fde3c8",
  robot: "#23272e",
  robotStripe: "#f2f2f2",
  flash: "#ffd400",
  blocked: "#d93025",
};

const MODE_TEXT = {
  H: "horizontal mode: \u2190 \u2192 move",
  V: "vertical mode: \u2191 \u2193 move",
};

function now() {
  return performance.now();
}

function easeInOut(u) {
  return u < 0.5 ? 2 * u * u : 1 - (-2 * u + 2) ** 2 / 2;
}

/** Parse the `state` frame's map rows (comment lines start with `;`). */
export function parseRows(rows) {
  return rows.filter((line) => line.length > 0 && !line.startsWith(";"));
}

export class Game {
  /**
   * @param {object} options
   * @param {HTMLElement} options.root   element carrying the data-* attributes
   * @param {HTMLCanvasElement} options.canvas
   * @param {string} options.token       the participant's session token
   * @param {number} options.practiceTrials
   * @param {(text: string) => void} [options.onCounter]
   * @param {(text: string) => void} [options.onCue]
   * @param {(text: string) => void} [options.onStatus]
   * @param {(text: string) => void} [options.onMode]
   * @param {() => void} [options.onFinished]
   * @param {(message: string) => void} [options.onFatal]
   */
  constructor(options) {
    this.opt = options;
    this.root = options.root;
    this.canvas = options.canvas;
    this.ctx = this.canvas.getContext("2d");
    this.ws = null;
    this.attempt = 0;
    this.stopped = false;
    this.synced = false; // hello answered (a ping after it came back)
    this.freshPage = true; // until a `state` arrives: the hello says this page was (re)loaded
    this.closeMessage = null; // the message of an `excluded` error, shown at the close
    this.syncNonce = null;
    this.pings = new Map();
    this.rtt = null;
    this.pingTimer = null;
    this.eventQueue = [];

    this.episode = null; // id of the episode being played
    this.state = null; // the last `state` frame
    this.rows = [];
    this.nextSeq = 0;
    this.lastAck = Number(sessionStorage.getItem(this.storageKey("ack")) ?? -1);
    this.baseSeq = -1; // keys up to this one are already in the last `state` frame
    this.pending = []; // {episode, seq, key, client_ms}: sent or not, not yet acked
    this.inFlight = null; // seq of the key whose `step` we wait for
    this.queued = null; // one key pressed while busy
    this.anim = null; // the running animation
    this.hold = null; // a `state` frame waiting for the current animation to end
    this.holdUntil = 0;
    this.phase = "connecting";
    this.stepsShown = 0;
    this.flashUntil = 0;
    this.shakeUntil = 0;
    this.cueTimer = null;

    this.robot = { x: 0, y: 0, angle: 0 }; // drawn position (cells) and angle (rad)
    this.onKeyDown = this.onKeyDown.bind(this);
    this.draw = this.draw.bind(this);
  }

  storageKey(what) {
    return `assistlab:game:${this.opt.token.slice(0, 16)}:${what}`;
  }

  // --- lifecycle ---------------------------------------------------------------------

  start() {
    window.addEventListener("keydown", this.onKeyDown);
    this.canvas.focus({ preventScroll: true });
    this.connect();
    requestAnimationFrame(this.draw);
  }

  stop() {
    this.stopped = true;
    window.removeEventListener("keydown", this.onKeyDown);
    clearInterval(this.pingTimer);
    if (this.ws) this.ws.close(1000, "done");
  }

  connect() {
    if (this.stopped) return;
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const url = `${scheme}://${location.host}/ws?token=${encodeURIComponent(this.opt.token)}`;
    this.synced = false;
    this.setPhase(this.state ? "reconnecting" : "connecting");
    this.status(this.state ? "Connection lost: reconnecting\u2026" : "Connecting\u2026");
    const ws = new WebSocket(url);
    this.ws = ws;
    ws.addEventListener("open", () => {
      this.send({
        type: "hello",
        last_ack: this.lastAck,
        episode: this.episode,
        reload: this.freshPage,
      });
      this.syncNonce = `sync-${Math.random().toString(36).slice(2)}`;
      this.send({ type: "ping", nonce: this.syncNonce });
    });
    ws.addEventListener("message", (ev) => this.onMessage(ev.data));
    ws.addEventListener("close", (ev) => this.onClose(ev));
  }

  onClose(ev) {
    clearInterval(this.pingTimer);
    this.pingTimer = null;
    this.ws = null;
    this.synced = false;
    if (this.stopped) return;
    if (ev.code === 4401) {
      this.stopped = true;
      this.fatal(
        "This session was opened in another tab or window, or it has expired. " +
          "Close the other tab and reload this page to continue.",
      );
      return;
    }
    if (ev.code === 4403) {
      this.stopped = true;
      this.fatal(this.closeMessage || "Your part in this study has ended.");
      return;
    }
    if (ev.code === 4409) {
      this.stopped = true;
      this.fatal("The task was opened in another tab or window: continue there.");
      return;
    }
    const delay = Math.min(MAX_BACKOFF_MS, 250 * 2 ** this.attempt);
    this.attempt += 1;
    this.setPhase("reconnecting");
    this.status(`Connection lost: reconnecting in ${Math.round(delay / 100) / 10} s\u2026`);
    setTimeout(() => this.connect(), delay);
  }

  send(frame) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) {
      this.ws.send(JSON.stringify(frame));
      return true;
    }
    return false;
  }

  /** Log a page event (focus, blur, resize, visibility, reload) on the socket. */
  logEvent(kind, data = {}) {
    const frame = { type: "event", kind, data, client_ms: Date.now() };
    if (this.synced && this.send(frame)) return;
    if (this.eventQueue.length < MAX_QUEUED_EVENTS) this.eventQueue.push(frame);
  }

  fatal(message) {
    this.setPhase("stopped");
    this.status(message);
    if (this.opt.onFatal) this.opt.onFatal(message);
  }

  // --- frames from the server ----------------------------------------------------------

  onMessage(raw) {
    let msg;
    try {
      msg = JSON.parse(raw);
    } catch {
      return;
    }
    switch (msg.type) {
      case "state":
        this.onState(msg);
        break;
      case "step":
        this.onStep(msg);
        break;
      case "ack":
        this.onAck(msg.seq);
        break;
      case "pong":
        this.onPong(msg.nonce);
        break;
      case "error":
        this.onError(msg);
        break;
      default:
        break;
    }
  }

  onState(msg) {
    if (this.anim || now() < this.holdUntil) {
      this.hold = msg; // shown when the current animation (and "goal reached") is over
      return;
    }
    this.applyState(msg);
  }

  applyState(msg) {
    this.hold = null;
    this.freshPage = false;
    if (msg.finished) {
      this.state = null;
      this.setPhase("finished");
      this.cue("All trials done.");
      this.status("Finished.");
      this.stop();
      if (this.opt.onFinished) this.opt.onFinished();
      return;
    }
    const sameEpisode = msg.episode === this.episode;
    if (!sameEpisode) {
      // a new trial: keys of the old one that were not acked cannot belong here
      this.pending = this.pending.filter((k) => k.episode === msg.episode);
      if (this.pending.length === 0) this.nextSeq = 0;
      this.inFlight = null;
      this.queued = null;
      this.cue(msg.practice ? "Practice round: try the keys." : "");
    }
    this.episode = msg.episode;
    this.state = msg;
    this.rows = parseRows(msg.map.rows);
    this.baseSeq = this.pending.length ? this.pending[0].seq - 1 : this.nextSeq - 1;
    this.robot = { x: msg.x, y: msg.y, angle: msg.mode === "V" ? Math.PI / 2 : 0 };
    this.mode = msg.mode;
    this.resize();
    this.updateCounter();
    this.updateMode();
    this.setAttrs();
    if (this.synced) this.setPhase("playing");
  }

  onAck(seq) {
    // the state frame of a resumed episode is followed by the ack of its last stored key
    if (seq + 1 > this.nextSeq) this.nextSeq = seq + 1;
    if (!this.synced) this.baseSeq = Math.max(this.baseSeq, seq);
    this.lastAck = seq;
    sessionStorage.setItem(this.storageKey("ack"), String(seq));
    this.pending = this.pending.filter((k) => !(k.episode === this.episode && k.seq <= seq));
    // a resumed episode's state already includes a stored key whose step never came
    if (this.inFlight !== null && this.inFlight <= seq) this.inFlight = null;
    this.root.dataset.acked = String(seq);
    this.pump();
  }

  onPong(nonce) {
    if (nonce === this.syncNonce) {
      // everything hello produced (state, ack) has arrived: re-send what is unacked
      this.syncNonce = null;
      this.synced = true;
      this.attempt = 0;
      for (const frame of this.eventQueue.splice(0)) this.send(frame);
      for (const k of this.pending) this.sendKey(k);
      if (this.state) this.setPhase("playing");
      this.status("Connected.");
      this.pingTimer = setInterval(() => this.ping(), PING_EVERY_MS);
      this.ping();
      this.pump();
      return;
    }
    const sent = this.pings.get(nonce);
    if (sent !== undefined) {
      this.pings.delete(nonce);
      this.rtt = now() - sent;
      this.root.dataset.rtt = String(Math.round(this.rtt));
      if (this.phase === "playing") this.status(`Connected (${Math.round(this.rtt)} ms).`);
    }
  }

  ping() {
    const nonce = `rtt-${Math.random().toString(36).slice(2)}`;
    this.pings.set(nonce, now());
    if (this.pings.size > 20) this.pings.delete(this.pings.keys().next().value);
    this.send({ type: "ping", nonce });
  }

  onError(msg) {
    const seq = msg.seq;
    switch (msg.code) {
      case "too_fast": {
        // dropped by the server: send it again a little later
        const k = this.pending.find((p) => p.seq === seq && p.episode === this.episode);
        if (k) setTimeout(() => this.sendKey(k), 80);
        return;
      }
      case "seq_gap": {
        const expected = msg.expected;
        let mine = this.pending.filter((p) => p.episode === this.episode && p.seq >= expected);
        if (!mine.some((p) => p.seq === expected)) {
          // the key the server expects is gone: number what is left from `expected`
          mine = this.pending.filter((p) => p.episode === this.episode);
          mine.forEach((p, i) => {
            if (this.inFlight === p.seq) this.inFlight = expected + i;
            p.seq = expected + i;
          });
          this.nextSeq = expected + mine.length;
        }
        for (const k of mine) this.sendKey(k);
        return;
      }
      case "seq_repeat":
      case "episode_over":
        this.pending = this.pending.filter((p) => p.seq !== seq);
        if (this.inFlight === seq) this.inFlight = null;
        this.setAttrs();
        this.pump();
        return;
      case "hello_first":
        this.send({
          type: "hello",
          last_ack: this.lastAck,
          episode: this.episode,
          reload: this.freshPage,
        });
        return;
      case "excluded":
        this.closeMessage = msg.message; // the close (4403) follows
        return;
      case "not_playing":
        this.stopped = true;
        this.fatal(msg.message || "There is nothing to play.");
        return;
      default:
        // bad_json, unknown_type, bad_field: a client bug; say so, keep going
        console.warn("assistlab: server refused a frame:", msg.code, msg.message);
        if (seq !== undefined) {
          this.pending = this.pending.filter((p) => p.seq !== seq);
          if (this.inFlight === seq) this.inFlight = null;
          this.pump();
        }
    }
  }

  onStep(msg) {
    if (this.inFlight === msg.seq) this.inFlight = null;
    if (msg.seq <= this.baseSeq) {
      // a re-sent key the server had already stored: the state frame includes it
      this.setAttrs();
      this.pump();
      return;
    }
    this.baseSeq = msg.seq;
    this.animateStep(msg);
  }

  // --- keys ----------------------------------------------------------------------------

  onKeyDown(ev) {
    const name = KEYS[ev.key] ?? (ev.code === "Space" ? "rotate" : undefined);
    if (name === undefined || ev.altKey || ev.ctrlKey || ev.metaKey) return;
    ev.preventDefault(); // the arrows and space must not scroll the page
    if (this.phase !== "playing" && this.phase !== "reconnecting") return;
    if (this.busy()) {
      if (this.queued === null) this.queued = name; // at most one waits
      return;
    }
    this.press(name);
  }

  busy() {
    return (
      !this.synced ||
      this.state === null ||
      this.state.done ||
      this.inFlight !== null ||
      this.anim !== null ||
      this.hold !== null ||
      now() < this.holdUntil
    );
  }

  press(name) {
    const k = {
      episode: this.episode,
      seq: this.nextSeq,
      key: name,
      client_ms: Date.now(),
    };
    this.nextSeq += 1;
    this.pending.push(k);
    this.inFlight = k.seq;
    this.setAttrs();
    this.sendKey(k);
  }

  sendKey(k) {
    this.send({ type: "key", seq: k.seq, key: k.key, client_ms: k.client_ms });
  }

  /** After an animation or an answer: send the queued key, or say we are ready. */
  pump() {
    if (this.hold && !this.anim && now() >= this.holdUntil) {
      this.applyState(this.hold);
    }
    if (!this.busy() && this.queued !== null) {
      const name = this.queued;
      this.queued = null;
      this.press(name);
    }
    this.setAttrs();
  }

  // --- animation -----------------------------------------------------------------------

  animateStep(msg) {
    const from = { x: this.robot.x, y: this.robot.y, angle: this.robot.angle };
    const cell = this.rows[msg.y]?.[msg.x] ?? ".";
    const moved = msg.effect === "moved";
    const moveMs = moved ? (cell === "~" ? SLOW_MS : FAST_MS) : 0;
    const modeBefore = this.mode;
    // the participant's own rotation, then the system's switch (if any)
    const userMode =
      msg.effect === "rotated" ? (modeBefore === "H" ? "V" : "H") : modeBefore;
    const rotateMs = msg.effect === "rotated" ? ROTATE_MS : 0;
    const switchMs = msg.action === "switch" ? SWITCH_MS : 0;
    const angleOf = (m) => (m === "V" ? Math.PI / 2 : 0);
    const start = now();
    this.anim = {
      start,
      from,
      to: { x: msg.x, y: msg.y },
      moveMs,
      rotateMs,
      switchMs,
      angleUser: angleOf(userMode),
      angleEnd: angleOf(msg.mode),
      // turn the short way: a switch always turns by a quarter
      angleFrom: from.angle,
    };
    if (msg.effect === "blocked") {
      this.shakeUntil = start + 220;
      this.cue("Blocked: a wall or the edge of the grid is in the way.");
    } else if (msg.effect === "wrong_axis") {
      this.shakeUntil = start + 220;
      this.cue(
        modeBefore === "H"
          ? "The robot is horizontal: use \u2190 \u2192, or Space to rotate it."
          : "The robot is vertical: use \u2191 \u2193, or Space to rotate it.",
      );
    } else if (msg.action !== "switch" && !msg.done) {
      this.cue("");
    }
    if (msg.action === "switch") {
      this.flashUntil = start + moveMs + rotateMs + switchMs + 400;
      const word = msg.mode === "V" ? "vertical (\u2191 \u2193)" : "horizontal (\u2190 \u2192)";
      this.cue(`The system switched the robot to ${word}.`, 2500);
    }
    const total = moveMs + rotateMs + switchMs;
    this.state = { ...this.state, x: msg.x, y: msg.y, mode: msg.mode, done: msg.done };
    this.mode = msg.mode;
    this.updateMode();
    setTimeout(() => this.endAnimation(msg), total);
  }

  endAnimation(msg) {
    this.anim = null;
    this.robot = { x: msg.x, y: msg.y, angle: msg.mode === "V" ? Math.PI / 2 : 0 };
    this.stepsShown += 1;
    if (msg.done) {
      this.queued = null;
      this.holdUntil = now() + BETWEEN_TRIALS_MS;
      this.setPhase("between");
      this.cue(msg.reached ? "Goal reached!" : "This trial is over.");
      setTimeout(() => this.pump(), BETWEEN_TRIALS_MS + 5);
    }
    this.pump();
  }

  robotPose(t) {
    const a = this.anim;
    if (!a) return this.robot;
    let u = t - a.start;
    let x = a.to.x;
    let y = a.to.y;
    let angle = a.angleEnd;
    if (u < a.moveMs) {
      const k = easeInOut(u / a.moveMs);
      return {
        x: a.from.x + (a.to.x - a.from.x) * k,
        y: a.from.y + (a.to.y - a.from.y) * k,
        angle: a.angleFrom,
      };
    }
    u -= a.moveMs;
    if (u < a.rotateMs) {
      const k = easeInOut(u / a.rotateMs);
      return { x, y, angle: a.angleFrom + (a.angleUser - a.angleFrom) * k };
    }
    u -= a.rotateMs;
    if (u < a.switchMs) {
      const k = easeInOut(u / a.switchMs);
      angle = a.angleUser + (a.angleEnd - a.angleUser) * k;
    }
    return { x, y, angle };
  }

  // --- page text -----------------------------------------------------------------------

  setPhase(phase) {
    this.phase = phase;
    this.setAttrs();
  }

  setAttrs() {
    const d = this.root.dataset;
    d.phase = this.phase;
    d.ready = this.phase === "playing" && !this.busy() ? "1" : "0";
    d.steps = String(this.stepsShown);
    if (this.state) {
      d.episode = String(this.state.episode);
      d.goal = String(this.state.goal);
      d.goalX = String(this.state.map.goals[this.state.goal][0]);
      d.goalY = String(this.state.map.goals[this.state.goal][1]);
      d.x = String(this.state.x);
      d.y = String(this.state.y);
      d.mode = this.state.mode;
      d.trial = String(this.state.trial);
      d.practice = this.state.practice ? "1" : "0";
      d.map = this.state.map.name;
    }
  }

  updateCounter() {
    const s = this.state;
    const p = this.opt.practiceTrials ?? 0;
    let text;
    if (s.practice) {
      text = p > 1 ? `Practice ${s.trial + 1} of ${p}` : "Practice";
    } else {
      text = `Trial ${s.trial - p + 1} of ${s.trials - p}`;
    }
    if (this.opt.onCounter) this.opt.onCounter(text);
  }

  updateMode() {
    if (this.opt.onMode) this.opt.onMode(`Robot: ${MODE_TEXT[this.mode] ?? ""}`);
  }

  cue(text, ms = 0) {
    clearTimeout(this.cueTimer);
    if (this.opt.onCue) this.opt.onCue(text);
    if (ms > 0) this.cueTimer = setTimeout(() => this.opt.onCue && this.opt.onCue(""), ms);
  }

  status(text) {
    if (this.opt.onStatus) this.opt.onStatus(text);
  }

  // --- drawing -------------------------------------------------------------------------

  resize() {
    if (!this.state) return;
    const { width, height } = this.state.map;
    const avail = Math.min(this.root.parentElement?.clientWidth || 640, 720);
    this.pad = 30; // room for the "your goal" label above a goal on the top row
    this.cell = Math.max(
      24,
      Math.min(
        88,
        Math.floor((avail - 2 * this.pad) / width),
        Math.floor((Math.max(420, window.innerHeight - 280) - 2 * this.pad) / height),
      ),
    );
    const cssW = width * this.cell + 2 * this.pad;
    const cssH = height * this.cell + 2 * this.pad;
    const dpr = window.devicePixelRatio || 1;
    this.canvas.style.width = `${cssW}px`;
    this.canvas.style.height = `${cssH}px`;
    this.canvas.width = Math.round(cssW * dpr);
    this.canvas.height = Math.round(cssH * dpr);
    this.ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  }

  draw() {
    if (this.phase === "finished" || this.phase === "stopped") return;
    requestAnimationFrame(this.draw);
    if (!this.state || !this.cell) return;
    const ctx = this.ctx;
    const c = this.cell;
    const P = this.pad;
    const t = now();
    const { width, height } = this.state.map;
    ctx.clearRect(0, 0, this.canvas.width, this.canvas.height);

    // cells
    for (let y = 0; y < height; y++) {
      const row = this.rows[y] ?? "";
      for (let x = 0; x < width; x++) {
        const ch = row[x] ?? ".";
        ctx.fillStyle = ch === "#" ? COLOURS.wall : ch === "~" ? COLOURS.slow : COLOURS.fast;
        ctx.fillRect(P + x * c, P + y * c, c, c);
      }
    }
    // the participant's goal cell, tinted under the grid lines
    const goals = this.state.map.goals;
    const own = goals[this.state.goal];
    if (own) {
      ctx.fillStyle = COLOURS.goalFill;
      ctx.fillRect(P + own[0] * c, P + own[1] * c, c, c);
    }
    ctx.strokeStyle = COLOURS.grid;
    ctx.lineWidth = 1;
    ctx.beginPath();
    for (let x = 1; x < width; x++) {
      ctx.moveTo(P + x * c + 0.5, P);
      ctx.lineTo(P + x * c + 0.5, P + height * c);
    }
    for (let y = 1; y < height; y++) {
      ctx.moveTo(P, P + y * c + 0.5);
      ctx.lineTo(P + width * c, P + y * c + 0.5);
    }
    ctx.stroke();
    ctx.strokeStyle = COLOURS.border;
    ctx.lineWidth = 2;
    ctx.strokeRect(P - 1, P - 1, width * c + 2, height * c + 2);

    // goals: rings, the participant's own one highlighted
    goals.forEach(([gx, gy], i) => {
      const mine = i === this.state.goal;
      const cx = P + (gx + 0.5) * c;
      const cy = P + (gy + 0.5) * c;
      ctx.beginPath();
      ctx.arc(cx, cy, c * 0.36, 0, 2 * Math.PI);
      ctx.strokeStyle = mine ? COLOURS.goal : COLOURS.ring;
      ctx.lineWidth = mine ? Math.max(4, c * 0.09) : Math.max(2, c * 0.04);
      ctx.stroke();
      ctx.fillStyle = mine ? COLOURS.goal : COLOURS.ring;
      ctx.font = `600 ${Math.round(c * 0.3)}px system-ui, sans-serif`;
      ctx.textAlign = "center";
      ctx.textBaseline = "middle";
      ctx.fillText(String(i + 1), cx, cy);
    });

    // robot
    const pose = this.robotPose(t);
    let sx = 0;
    if (t < this.shakeUntil) sx = Math.sin((this.shakeUntil - t) / 18) * c * 0.06;
    const rx = P + (pose.x + 0.5) * c + sx;
    const ry = P + (pose.y + 0.5) * c;
    if (t < this.flashUntil) {
      const pulse = 0.5 + 0.5 * Math.sin(t / 70);
      ctx.beginPath();
      ctx.arc(rx, ry, c * (0.44 + 0.06 * pulse), 0, 2 * Math.PI);
      ctx.fillStyle = `rgba(255, 212, 0, ${0.35 + 0.4 * pulse})`;
      ctx.fill();
    }
    ctx.save();
    ctx.translate(rx, ry);
    ctx.rotate(pose.angle);
    const len = c * 0.86;
    const thick = c * 0.36;
    roundRect(ctx, -len / 2, -thick / 2, len, thick, thick / 2);
    ctx.fillStyle = t < this.shakeUntil ? COLOURS.blocked : COLOURS.robot;
    ctx.fill();
    ctx.lineWidth = 2;
    ctx.strokeStyle = "#ffffff"; // stands out on green cells and next to blue walls
    ctx.stroke();
    // arrow heads at both ends: the axis the robot moves along
    ctx.fillStyle = COLOURS.robotStripe;
    for (const s of [-1, 1]) {
      ctx.beginPath();
      ctx.moveTo(s * (len / 2 - thick * 0.28), 0);
      ctx.lineTo(s * (len / 2 - thick * 0.8), -thick * 0.26);
      ctx.lineTo(s * (len / 2 - thick * 0.8), thick * 0.26);
      ctx.closePath();
      ctx.fill();
    }
    ctx.restore();

    // "your goal" label last, above everything
    if (own) {
      const label = "your goal";
      ctx.font = `700 ${Math.max(11, Math.round(c * 0.22))}px system-ui, sans-serif`;
      const w = ctx.measureText(label).width + 10;
      const h = Math.max(16, Math.min(26, Math.round(c * 0.3)));
      let lx = P + (own[0] + 0.5) * c - w / 2;
      lx = Math.max(2, Math.min(lx, P * 2 + width * c - w - 2));
      const above = own[1] > 0 || P >= h + 2;
      let ly = above ? P + own[1] * c - h - 1 : P + (own[1] + 1) * c + 1;
      ly = Math.max(1, ly);
      roundRect(ctx, lx, ly, w, h, 4);
      ctx.fillStyle = COLOURS.goal;
      ctx.fill();
      ctx.fillStyle = "#ffffff";
      ctx.textAlign = "center";
      ctx.textBaseline = "middle";
      ctx.fillText(label, lx + w / 2, ly + h / 2 + 0.5);
    }
  }
}

function roundRect(ctx, x, y, w, h, r) {
  ctx.beginPath();
  ctx.moveTo(x + r, y);
  ctx.lineTo(x + w - r, y);
  ctx.arcTo(x + w, y, x + w, y + r, r);
  ctx.lineTo(x + w, y + h - r);
  ctx.arcTo(x + w, y + h, x + w - r, y + h, r);
  ctx.lineTo(x + r, y + h);
  ctx.arcTo(x, y + h, x, y + h - r, r);
  ctx.lineTo(x, y + r);
  ctx.arcTo(x, y, x + r, y, r);
  ctx.closePath();
}
