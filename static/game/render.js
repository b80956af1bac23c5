// The game's canvas drawing (docs/game.md, "The game screen"): the grid, the goals, the
// robot. Pure drawing on a 2D context from a plain scene object; it keeps no state and
// listens to nothing, so the caller decides what to draw and when: the game's
// controller, and the researcher's replay board (static/admin/board.js), which draws
// the same scene with its own marks on it, so a replay shows what the worker saw.

export const COLOURS = Object.freeze({
  fast: "#ffffff",
  // each of white, slow green and wall blue >= 3:1 from the others, also under simulated
  // protanopia and deuteranopia (tests/test_palette.py); slow cells are hatched too
  slow: "#4f9c4a",
  slowHatch: "rgba(255, 255, 255, 0.45)",
  wall: "#1a3670",
  grid: "#c8ccd2",
  border: "#333a44",
  ring: "#7a828e",
  goal: "#a04a00", // dark orange: ring and digit >= 4.4:1 on goalFill, label text 5.4:1
  goalFill: "#fde3c8",
  robot: "#23272e",
  robotStripe: "#f2f2f2",
  flash: "#ffd400",
  blocked: "#d93025",
});

export const PAD = 24; // room for the "your goal" label above a goal on the top row
export const MIN_CELL = 20; // CSS pixels: a 15-row map still fits a 640-pixel-high window

/** The `state` frame's map rows without comment lines (they start with `;`). */
export function parseRows(rows) {
  return rows.filter((line) => line.length > 0 && !line.startsWith(";"));
}

/**
 * The cell size for a map in the room there is: between 20 and 88 CSS pixels, the grid at
 * most 720 pixels wide and as tall as the window leaves below and above it.
 */
export function cellSize(width, height, availWidth, windowHeight) {
  const avail = Math.min(availWidth || 640, 720);
  return Math.max(
    MIN_CELL,
    Math.min(
      88,
      Math.floor((avail - 2 * PAD) / width),
      // the page above and below the grid (title, counter, cue, status, key reminder)
      // takes about 270 px: the whole trial fits a 1024 x 640 window without scrolling
      Math.floor((windowHeight - 270 - 2 * PAD) / height),
    ),
  );
}

/** Size the canvas for `cell` (sharp on high-density screens); returns its CSS size. */
export function fitCanvas(canvas, ctx, map, cell, dpr = 1) {
  const cssW = map.width * cell + 2 * PAD;
  const cssH = map.height * cell + 2 * PAD;
  canvas.style.width = `${cssW}px`;
  canvas.style.height = `${cssH}px`;
  canvas.width = Math.round(cssW * dpr);
  canvas.height = Math.round(cssH * dpr);
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  return { width: cssW, height: cssH };
}

/**
 * Draw one frame.
 * @param {CanvasRenderingContext2D} ctx
 * @param {object} scene
 * @param {{width: number, height: number, goals: number[][]}} scene.map
 * @param {string[]} scene.rows     parsed rows
 * @param {number} scene.goal       the participant's goal: index into map.goals
 * @param {{x: number, y: number, angle: number}} scene.pose  the robot, in cells
 * @param {number} scene.cell       CSS pixels per cell
 * @param {number} scene.t          ms, for the shake and the halo
 * @param {number} scene.shakeUntil
 * @param {number} scene.flashUntil
 * @param {boolean} [scene.still]  prefers-reduced-motion: no shake, a steady halo
 * @param {string} [scene.label]   the own goal's label (default "your goal")
 * @param {(ctx: CanvasRenderingContext2D, scene: object) => void} [scene.marks] a
 *   caller's own marks (the replay's start cell and path), drawn over the cells and
 *   under the goals and the robot
 */
export function drawScene(ctx, scene) {
  ctx.clearRect(0, 0, ctx.canvas.width, ctx.canvas.height);
  drawCells(ctx, scene);
  if (scene.marks) scene.marks(ctx, scene);
  drawGoals(ctx, scene);
  drawRobot(ctx, scene);
  drawGoalLabel(ctx, scene);
}

function drawCells(ctx, { map, rows, goal, cell: c }) {
  const { width, height } = map;
  for (let y = 0; y < height; y++) {
    const row = rows[y] ?? "";
    for (let x = 0; x < width; x++) {
      const ch = row[x] ?? ".";
      ctx.fillStyle = ch === "#" ? COLOURS.wall : ch === "~" ? COLOURS.slow : COLOURS.fast;
      ctx.fillRect(PAD + x * c, PAD + y * c, c, c);
      if (ch === "~") hatch(ctx, PAD + x * c, PAD + y * c, c);
    }
  }
  // the participant's goal cell, tinted under the grid lines
  const own = map.goals[goal];
  if (own) {
    ctx.fillStyle = COLOURS.goalFill;
    ctx.fillRect(PAD + own[0] * c, PAD + own[1] * c, c, c);
  }
  ctx.strokeStyle = COLOURS.grid;
  ctx.lineWidth = 1;
  ctx.beginPath();
  for (let x = 1; x < width; x++) {
    ctx.moveTo(PAD + x * c + 0.5, PAD);
    ctx.lineTo(PAD + x * c + 0.5, PAD + height * c);
  }
  for (let y = 1; y < height; y++) {
    ctx.moveTo(PAD, PAD + y * c + 0.5);
    ctx.lineTo(PAD + width * c, PAD + y * c + 0.5);
  }
  ctx.stroke();
  ctx.strokeStyle = COLOURS.border;
  ctx.lineWidth = 2;
  ctx.strokeRect(PAD - 1, PAD - 1, width * c + 2, height * c + 2);
}

/** Diagonal lines across a slow cell: told apart by texture, not only by colour. */
function hatch(ctx, x0, y0, c) {
  ctx.save();
  ctx.beginPath();
  ctx.rect(x0, y0, c, c);
  ctx.clip();
  ctx.strokeStyle = COLOURS.slowHatch;
  ctx.lineWidth = Math.max(1.5, c * 0.06);
  ctx.beginPath();
  const gap = c / 4;
  for (let d = -c; d <= c; d += gap) {
    ctx.moveTo(x0 + d, y0 + c);
    ctx.lineTo(x0 + d + c, y0);
  }
  ctx.stroke();
  ctx.restore();
}

/** Every goal is a numbered ring; the participant's own one is orange and thicker. */
function drawGoals(ctx, { map, goal, cell: c }) {
  map.goals.forEach(([gx, gy], i) => {
    const mine = i === goal;
    const cx = PAD + (gx + 0.5) * c;
    const cy = PAD + (gy + 0.5) * c;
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
}

/** A rounded bar with arrow heads at both ends: the axis the robot moves along. */
function drawRobot(ctx, { pose, cell: c, t, shakeUntil, flashUntil, still = false }) {
  let sx = 0;
  if (t < shakeUntil && !still) sx = Math.sin((shakeUntil - t) / 18) * c * 0.06;
  const rx = PAD + (pose.x + 0.5) * c + sx;
  const ry = PAD + (pose.y + 0.5) * c;
  if (t < flashUntil) {
    const pulse = still ? 1 : 0.5 + 0.5 * Math.sin(t / 70);
    ctx.beginPath();
    ctx.arc(rx, ry, c * (0.44 + 0.06 * pulse), 0, 2 * Math.PI);
    ctx.fillStyle = `rgba(255, 212, 0, ${0.35 + 0.4 * pulse})`;
    ctx.fill();
  }
  ctx.save();
  ctx.translate(rx, ry);
  ctx.rotate(pose.angle);
  // at least 60% of a cell across, 90% along: easy to find at every map size
  const len = c * 0.9;
  const thick = c * 0.6;
  roundRect(ctx, -len / 2, -thick / 2, len, thick, thick / 2);
  ctx.fillStyle = t < shakeUntil ? COLOURS.blocked : COLOURS.robot;
  ctx.fill();
  ctx.lineWidth = 2;
  ctx.strokeStyle = "#ffffff"; // stands out on green cells and next to blue walls
  ctx.stroke();
  ctx.fillStyle = COLOURS.robotStripe;
  for (const s of [-1, 1]) {
    // an arrow head at each end, pointing along the axis the robot moves on
    ctx.beginPath();
    ctx.moveTo(s * (len / 2 - c * 0.07), 0);
    ctx.lineTo(s * (len / 2 - c * 0.3), -thick * 0.3);
    ctx.lineTo(s * (len / 2 - c * 0.3), thick * 0.3);
    ctx.closePath();
    ctx.fill();
  }
  ctx.restore();
}

/**
 * "your goal" (or the scene's label), drawn last so that nothing covers it; below the
 * cell on the top row.
 */
function drawGoalLabel(ctx, { map, goal, cell: c, label = "your goal" }) {
  const own = map.goals[goal];
  if (!own) return;
  ctx.font = `700 ${Math.max(11, Math.round(c * 0.22))}px system-ui, sans-serif`;
  const w = ctx.measureText(label).width + 10;
  const h = Math.max(16, Math.min(26, Math.round(c * 0.3)));
  let lx = PAD + (own[0] + 0.5) * c - w / 2;
  lx = Math.max(2, Math.min(lx, PAD * 2 + map.width * c - w - 2));
  const above = own[1] > 0 || PAD >= h + 2;
  let ly = above ? PAD + own[1] * c - h - 1 : PAD + (own[1] + 1) * c + 1;
  ly = Math.max(1, ly);
  roundRect(ctx, lx, ly, w, h, 4);
  ctx.fillStyle = COLOURS.goal;
  ctx.fill();
  ctx.fillStyle = "#ffffff";
  ctx.textAlign = "center";
  ctx.textBaseline = "middle";
  ctx.fillText(label, lx + w / 2, ly + h / 2 + 0.5);
}

export function roundRect(ctx, x, y, w, h, r) {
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
