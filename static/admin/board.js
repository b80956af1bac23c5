// The grid board of a replay, drawn as the game draws it (static/game/render.js): white
// fast cells, green slow cells, blue walls, numbered goal rings with the true goal in
// orange, the robot as a bar whose orientation is its mode (lying: H, standing: V). Only
// the game's row parser is imported here (through static/game.js); the board draws its
// own extras (the start cell, for one).

import { parseRows } from "../game.js";

const COLOURS = {
  fast: "#ffffff",
  slow: "#7cc576",
  wall: "#2f5fb8",
  grid: "#c8ccd2",
  border: "#333a44",
  ring: "#7a828e",
  goal: "#e8710a",
  goalFill: "#fde3c8",
  start: "#9aa3ad",
  robot: "#23272e",
  robotStripe: "#f2f2f2",
  flash: "rgba(255, 212, 0, 0.55)",
  blocked: "#d93025",
};

export function angleOf(mode) {
  return mode === "V" || mode === 1 ? Math.PI / 2 : 0;
}

export function modeName(mode) {
  return mode === "V" || mode === 1 ? "V" : "H";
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
    this.pad = 26;
    this.resize();
  }

  resize() {
    const { width, height } = this.map;
    const avail = Math.min(this.canvas.parentElement?.clientWidth || 640, 760) - 24;
    const tall = Math.max(360, window.innerHeight - 300);
    this.cell = Math.max(
      14,
      Math.min(72, Math.floor((avail - 2 * this.pad) / width), Math.floor((tall - 2 * this.pad) / height)),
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

  /**
   * @param {{x: number, y: number, angle: number}} pose  robot position in cells, angle in rad
   * @param {{flash?: boolean, blocked?: boolean, trail?: number[][]}} [marks]
   */
  draw(pose, marks = {}) {
    const ctx = this.ctx;
    const c = this.cell;
    const P = this.pad;
    const { width, height, goals } = this.map;
    ctx.clearRect(0, 0, this.canvas.width, this.canvas.height);
    for (let y = 0; y < height; y++) {
      const row = this.rows[y] ?? "";
      for (let x = 0; x < width; x++) {
        const ch = row[x] ?? ".";
        ctx.fillStyle = ch === "#" ? COLOURS.wall : ch === "~" ? COLOURS.slow : COLOURS.fast;
        ctx.fillRect(P + x * c, P + y * c, c, c);
      }
    }
    const own = goals[this.trueGoal];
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

    // the start cell: a small grey square
    const start = this.map.start;
    if (start) {
      ctx.strokeStyle = COLOURS.start;
      ctx.lineWidth = 2;
      ctx.strokeRect(P + start[0] * c + c * 0.2, P + start[1] * c + c * 0.2, c * 0.6, c * 0.6);
    }

    // the path so far: dots at the cells visited
    if (marks.trail && marks.trail.length > 1) {
      ctx.strokeStyle = "rgba(35, 39, 46, 0.35)";
      ctx.lineWidth = Math.max(2, c * 0.08);
      ctx.lineJoin = "round";
      ctx.beginPath();
      marks.trail.forEach(([x, y], i) => {
        const px = P + (x + 0.5) * c;
        const py = P + (y + 0.5) * c;
        if (i === 0) ctx.moveTo(px, py);
        else ctx.lineTo(px, py);
      });
      ctx.stroke();
    }

    goals.forEach(([gx, gy], i) => {
      const mine = i === this.trueGoal;
      const cx = P + (gx + 0.5) * c;
      const cy = P + (gy + 0.5) * c;
      ctx.beginPath();
      ctx.arc(cx, cy, c * 0.36, 0, 2 * Math.PI);
      ctx.strokeStyle = mine ? COLOURS.goal : COLOURS.ring;
      ctx.lineWidth = mine ? Math.max(3, c * 0.09) : Math.max(1.5, c * 0.04);
      ctx.stroke();
      ctx.fillStyle = mine ? COLOURS.goal : COLOURS.ring;
      ctx.font = `600 ${Math.max(9, Math.round(c * 0.3))}px system-ui, sans-serif`;
      ctx.textAlign = "center";
      ctx.textBaseline = "middle";
      ctx.fillText(String(i + 1), cx, cy);
    });

    const rx = P + (pose.x + 0.5) * c;
    const ry = P + (pose.y + 0.5) * c;
    if (marks.flash) {
      ctx.beginPath();
      ctx.arc(rx, ry, c * 0.5, 0, 2 * Math.PI);
      ctx.fillStyle = COLOURS.flash;
      ctx.fill();
    }
    ctx.save();
    ctx.translate(rx, ry);
    ctx.rotate(pose.angle);
    const len = c * 0.86;
    const thick = c * 0.36;
    roundRect(ctx, -len / 2, -thick / 2, len, thick, thick / 2);
    ctx.fillStyle = marks.blocked ? COLOURS.blocked : COLOURS.robot;
    ctx.fill();
    ctx.lineWidth = 2;
    ctx.strokeStyle = "#ffffff";
    ctx.stroke();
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

    if (own) {
      const label = "true goal";
      ctx.font = `700 ${Math.max(10, Math.round(c * 0.22))}px system-ui, sans-serif`;
      const w = ctx.measureText(label).width + 10;
      const h = Math.max(15, Math.min(24, Math.round(c * 0.3)));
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
