// The game's canvas drawing (docs/game.md, "The game screen"): the grid, the goals, the
// robot. Pure drawing on a 2D context from a plain scene object; it keeps no state and
// listens to nothing, so the controller decides what to draw and when.

export const COLOURS = Object.freeze({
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
});

export const PAD = 30; // room for the "your goal" label above a goal on the top row

/** The `state` frame's map rows without comment lines (they start with `;`). */
export function parseRows(rows) {
  return rows.filter((line) => line.length > 0 && !line.startsWith(";"));
}

/**
 * The cell size for a map in the room there is: between 24 and 88 CSS pixels, the grid at
 * most 720 pixels wide and about as tall as the window leaves.
 */
export function cellSize(width, height, availWidth, windowHeight) {
  const avail = Math.min(availWidth || 640, 720);
  return Math.max(
    24,
    Math.min(
      88,
      Math.floor((avail - 2 * PAD) / width),
      Math.floor((Math.max(420, windowHeight - 280) - 2 * PAD) / height),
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
 */
export function drawScene(ctx, scene) {
  ctx.clearRect(0, 0, ctx.canvas.width, ctx.canvas.height);
  drawCells(ctx, scene);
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
function drawRobot(ctx, { pose, cell: c, t, shakeUntil, flashUntil }) {
  let sx = 0;
  if (t < shakeUntil) sx = Math.sin((shakeUntil - t) / 18) * c * 0.06;
  const rx = PAD + (pose.x + 0.5) * c + sx;
  const ry = PAD + (pose.y + 0.5) * c;
  if (t < flashUntil) {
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
  ctx.fillStyle = t < shakeUntil ? COLOURS.blocked : COLOURS.robot;
  ctx.fill();
  ctx.lineWidth = 2;
  ctx.strokeStyle = "#ffffff"; // stands out on green cells and next to blue walls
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
}

/** "your goal", drawn last so that nothing covers it; below the cell on the top row. */
function drawGoalLabel(ctx, { map, goal, cell: c }) {
  const own = map.goals[goal];
  if (!own) return;
  const label = "your goal";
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
