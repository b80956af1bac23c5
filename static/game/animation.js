// How one step of the game moves the robot on screen (docs/game.md, "Timing"): pure
// functions of the step and the time, with no DOM, so the renderer only asks "where is
// the robot at time t" and Node can test the timings (tests/js/animation.test.mjs).
// static/admin/replay.js uses the same timings at speed 1.

export const FAST_MS = 140; // one move onto a fast cell
export const SLOW_MS = 3 * FAST_MS; // a slow cell takes about three times as long
export const ROTATE_MS = 160; // the participant's own rotation
export const SWITCH_MS = 550; // an automatic switch by the system: slow enough to notice
export const SHAKE_MS = 220; // a blocked move or a key along the wrong axis
export const FLASH_AFTER_MS = 400; // the switch's halo stays a little after the turn
export const BREAK_MIN_MS = 1000; // a trial's end screen takes no "go on" for this long
// An automatic switch turns the robot while it moves into the cell, not after: in view a
// move sooner, before a worker's next key is chosen (docs/game.md, "Timing"; the
// simulator's server/engine/screen.py PageTiming.switch_with_move). After the worker's
// own rotation, which it undoes, it still follows the rotation.
export const SWITCH_WITH_MOVE = true;
// Catch-up (planned steps, docs/game.md): with keys pressed behind a step, its own move or
// rotation is drawn in its time divided by one plus their number, at most this many
// (the simulator's PageTiming.queue; keys.js MAX_QUEUED_KEYS)
export const CATCH_UP_MAX = 3;

export function easeInOut(u) {
  return u < 0.5 ? 2 * u * u : 1 - (-2 * u + 2) ** 2 / 2;
}

/** The robot's angle in a mode: lying (H) is 0, standing (V) a quarter turn. */
export function angleOf(mode) {
  return mode === "V" ? Math.PI / 2 : 0;
}

/** The robot at rest in a cell and mode. */
export function restPose(x, y, mode) {
  return { x, y, angle: angleOf(mode) };
}

/**
 * The animation of one `step` frame: the participant's move or rotation first, then the
 * system's switch (its `action`), each eased.
 * @param {{x: number, y: number, angle: number}} from  the pose shown before the step
 * @param {"H"|"V"} modeBefore
 * @param {object} step   the `step` frame (effect, action, x, y, mode)
 * @param {string[]} rows the map's rows (to know a slow cell)
 * @param {number} start  ms, the clock the renderer uses
 * @param {number|null} [waiting]  catch-up (planned steps): the keys pressed behind this
 *   step; its own move or rotation is drawn in its time / (1 + waiting, at most
 *   CATCH_UP_MAX), and an automatic switch's turn, drawn in full, no longer holds the
 *   page: `hold` (when the next step may begin) comes before `end`. null: no catch-up,
 *   `hold` is `end` (server/engine/screen.py PageTiming.drawing).
 */
export function planStep(from, modeBefore, step, rows, start, waiting = null) {
  const catchUp = Number.isFinite(waiting);
  const pace = catchUp ? 1 / (1 + Math.min(Math.max(waiting, 0), CATCH_UP_MAX)) : 1;
  const cell = rows[step.y]?.[step.x] ?? ".";
  const moveMs = step.effect === "moved" ? (cell === "~" ? SLOW_MS : FAST_MS) * pace : 0;
  const rotated = step.effect === "rotated";
  const userMode = rotated ? (modeBefore === "H" ? "V" : "H") : modeBefore;
  const rotateMs = rotated ? ROTATE_MS * pace : 0;
  const switchMs = step.action === "switch" ? SWITCH_MS : 0;
  const switchAt = SWITCH_WITH_MOVE && !rotated ? 0 : moveMs + rotateMs;
  const turnEnd = switchMs ? switchAt + switchMs : 0;
  const shaken = step.effect === "blocked" || step.effect === "wrong_axis";
  const end = start + Math.max(moveMs + rotateMs, turnEnd);
  return {
    start,
    from: { ...from },
    to: { x: step.x, y: step.y },
    moveMs,
    rotateMs,
    switchMs,
    switchAt,
    angleFrom: from.angle,
    angleUser: angleOf(userMode),
    angleEnd: angleOf(step.mode),
    end,
    hold: catchUp && switchMs ? start + Math.max(moveMs + rotateMs, switchAt) : end,
    shakeUntil: shaken ? start + SHAKE_MS : 0,
    flashUntil: switchMs ? start + turnEnd + FLASH_AFTER_MS : 0,
  };
}

/** The step turns the robot (its own rotation, or an automatic switch): with catch-up it
 * waits for a switch's turn still drawn (one turn on screen at a time). */
export function turns(step) {
  return step.effect === "rotated" || step.action === "switch";
}

/** Where the robot is drawn at time `t` during `anim` (its end pose once it is over). */
export function poseAt(anim, t) {
  const u = Math.max(0, t - anim.start);
  const { x, y } = anim.to;
  // the cell: eased over the move
  const km = anim.moveMs ? easeInOut(Math.min(1, u / anim.moveMs)) : 1;
  const px = anim.from.x + (x - anim.from.x) * km;
  const py = anim.from.y + (y - anim.from.y) * km;
  // the angle: the user's own rotation after the move, then (or with the move) the switch
  let angle = anim.angleFrom;
  if (anim.rotateMs) {
    const kr = easeInOut(Math.min(1, Math.max(0, u - anim.moveMs) / anim.rotateMs));
    angle = anim.angleFrom + (anim.angleUser - anim.angleFrom) * kr;
  }
  if (anim.switchMs && u > anim.switchAt) {
    const ks = easeInOut(Math.min(1, (u - anim.switchAt) / anim.switchMs));
    angle = anim.angleUser + (anim.angleEnd - anim.angleUser) * ks;
  }
  return { x: px, y: py, angle };
}

export const SWITCH_CUE_MS = 2500; // how long the switch's explanation stays

/**
 * The line under the grid that explains a step: `{text, ms}` (`ms` > 0: cleared after
 * that long), or null to leave the line as it is (the step that ends a trial).
 * A switch is explained first: it is what the participant must notice.
 */
export function cueFor(step, modeBefore) {
  if (step.action === "switch") {
    const word = step.mode === "V" ? "vertical (\u2191 \u2193)" : "horizontal (\u2190 \u2192)";
    return { text: `The system switched the robot to ${word}.`, ms: SWITCH_CUE_MS };
  }
  if (step.effect === "blocked") {
    return { text: "Blocked: a wall or the edge of the grid is in the way.", ms: 0 };
  }
  if (step.effect === "wrong_axis") {
    const text =
      modeBefore === "H"
        ? "The robot is horizontal: use \u2190 \u2192, or Space to rotate it."
        : "The robot is vertical: use \u2191 \u2193, or Space to rotate it.";
    return { text, ms: 0 };
  }
  return step.done ? null : { text: "", ms: 0 };
}
