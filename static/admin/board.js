// The grid board of a replay, drawn by the game's own renderer (static/game/render.js):
// the cells, goals, robot, switch halo and blocked colour are the ones the worker saw,
// the palette included. The board adds only the replay's marks (the start cell and the
// path so far, under the goals and the robot), labels the own goal "true goal", and
// sizes itself for the console's layout.

import { MIN_CELL, PAD, drawScene, fitCanvas, parseRows } from "../game/render.js";

// the replay's own marks: none of them is on the worker's screen
export const MARKS = Object.freeze({
  start: "#9aa3ad",
  trail: "rgba(35, 39, 46, 0.35)",
});
export const MAX_CELL = 72; // CSS pixels: a 9 x 9 map still leaves room for the side panel

/**
 * The board's cell size: between MIN_CELL (the game's smallest, at which its rings
 * still fit their cells) and MAX_CELL, the canvas at most 760 pixels wide (less its
 * frame) and about as tall as the window leaves below the facts.
 */
export function boardCell(width, height, availWidth, windowHeight) {
  const avail = Math.min(availWidth || 640, 760) - 24;
  const tall = Math.max(360, windowHeight - 300);
  return Math.max(
    MIN_CELL,
    Math.min(MAX_CELL, Math.floor((avail - 2 * PAD) / width), Math.floor((tall - 2 * PAD) / height)),
  );
}

export class Board {
  /**
   * @param {HTMLCanvasElement} canvas
   * @param {{rows: string[], width: number, height: number, goals: number[][], start: any[]}} map
   * @param {number} trueGoal  index into map.goals
   */
  constructor(canvas, map, trueGoal) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.map = map;
    this.rows = parseRows(map.rows);
    this.trueGoal = trueGoal;
    // as the game does: no shake and a steady halo under prefers-reduced-motion
    this.reducedMotion = Boolean(window.matchMedia?.("(prefers-reduced-motion: reduce)").matches);
    this.resize();
  }

  resize() {
    const { width, height } = this.map;
    this.cell = boardCell(width, height, this.canvas.parentElement?.clientWidth, window.innerHeight);
    fitCanvas(this.canvas, this.ctx, this.map, this.cell, window.devicePixelRatio || 1);
  }

  /**
   * Draw the board with the robot at `pose`. While a step animates, `t`, `shakeUntil`
   * and `flashUntil` are the game's (static/game/animation.js planStep, on the replay's
   * clock); a still frame marks its step instead with `flash` (a steady switch halo) or
   * `blocked` (the shake's colour, without the shake).
   *
   * @param {{x: number, y: number, angle: number}} pose  robot position in cells, angle in rad
   * @param {{t?: number, shakeUntil?: number, flashUntil?: number, flash?: boolean,
   *   blocked?: boolean, trail?: number[][]}} [marks]
   */
  draw(pose, { t = 0, shakeUntil = 0, flashUntil = 0, flash = false, blocked = false, trail = [] } = {}) {
    const held = flash || blocked;
    drawScene(this.ctx, {
      map: this.map,
      rows: this.rows,
      goal: this.trueGoal,
      pose,
      cell: this.cell,
      t,
      shakeUntil: blocked ? t + 1 : shakeUntil,
      flashUntil: flash ? t + 1 : flashUntil,
      still: held || this.reducedMotion,
      label: "true goal",
      marks: (ctx) => this.drawMarks(ctx, trail),
    });
  }

  /** The start cell (a small grey square) and the path so far (a line through the cells). */
  drawMarks(ctx, trail) {
    const c = this.cell;
    const start = this.map.start;
    if (start) {
      ctx.strokeStyle = MARKS.start;
      ctx.lineWidth = 2;
      ctx.strokeRect(PAD + start[0] * c + c * 0.2, PAD + start[1] * c + c * 0.2, c * 0.6, c * 0.6);
    }
    if (trail.length > 1) {
      ctx.strokeStyle = MARKS.trail;
      ctx.lineWidth = Math.max(2, c * 0.08);
      ctx.lineJoin = "round";
      ctx.beginPath();
      trail.forEach(([x, y], i) => {
        const px = PAD + (x + 0.5) * c;
        const py = PAD + (y + 0.5) * c;
        if (i === 0) ctx.moveTo(px, py);
        else ctx.lineTo(px, py);
      });
      ctx.stroke();
    }
  }
}
