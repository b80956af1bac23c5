// The game's step animation (static/game/animation.js) and the renderer's pure helpers
// (static/game/render.js): timings, poses, cues, the map rows and the cell size.
// Run: node --test tests/js/

import assert from "node:assert/strict";
import { test } from "node:test";

import {
  FAST_MS,
  ROTATE_MS,
  SLOW_MS,
  SWITCH_MS,
  SWITCH_WITH_MOVE,
  cueFor,
  planStep,
  poseAt,
  restPose,
} from "../../static/game/animation.js";
import * as renderModule from "../../static/game/render.js";
import { PAD, cellSize, parseRows } from "../../static/game/render.js";

const ROWS = ["S.~1", ".#..", "...2"];

function step(extra) {
  return { effect: "moved", action: "keep", x: 1, y: 0, mode: "H", done: false, ...extra };
}

test("a move onto a fast cell takes FAST_MS, onto a slow cell three times that", () => {
  const fast = planStep(restPose(0, 0, "H"), "H", step({ x: 1 }), ROWS, 100);
  assert.equal(fast.end - fast.start, FAST_MS);
  const slow = planStep(restPose(1, 0, "H"), "H", step({ x: 2 }), ROWS, 100);
  assert.equal(slow.end - slow.start, SLOW_MS);
  assert.equal(SLOW_MS, 3 * FAST_MS);
});

test("the robot moves eased from cell to cell and rests at the end", () => {
  const a = planStep(restPose(0, 0, "H"), "H", step({ x: 1 }), ROWS, 0);
  assert.deepEqual(poseAt(a, 0), { x: 0, y: 0, angle: 0 });
  const mid = poseAt(a, FAST_MS / 2);
  assert.ok(mid.x > 0.4 && mid.x < 0.6, mid.x);
  assert.deepEqual(poseAt(a, FAST_MS), { x: 1, y: 0, angle: 0 });
  assert.deepEqual(poseAt(a, 10 * FAST_MS), { x: 1, y: 0, angle: 0 });
});

test("a rotation, then the system's switch, each take their time", () => {
  const rotate = step({ effect: "rotated", x: 0, mode: "V" });
  const a = planStep(restPose(0, 0, "H"), "H", rotate, ROWS, 0);
  assert.equal(a.end, ROTATE_MS);
  assert.equal(poseAt(a, ROTATE_MS).angle, Math.PI / 2);
  // a move and a switch to V: the slow turn with its halo begins with the move
  assert.equal(SWITCH_WITH_MOVE, true);
  const sw = step({ x: 1, action: "switch", mode: "V" });
  const b = planStep(restPose(0, 0, "H"), "H", sw, ROWS, 0);
  assert.equal(b.end, Math.max(FAST_MS, SWITCH_MS));
  const during = poseAt(b, FAST_MS);
  assert.equal(during.x, 1, "the move is done");
  assert.ok(during.angle > 0 && during.angle < Math.PI / 2, `turning: ${during.angle}`);
  assert.equal(poseAt(b, SWITCH_MS).angle, Math.PI / 2);
  assert.ok(b.flashUntil > b.end);
  // after the user's own rotation the switch (which undoes it) follows the rotation
  const undo = step({ effect: "rotated", x: 0, action: "switch", mode: "H" });
  const c = planStep(restPose(0, 0, "H"), "H", undo, ROWS, 0);
  assert.equal(c.end, ROTATE_MS + SWITCH_MS);
  assert.equal(poseAt(c, ROTATE_MS).angle, Math.PI / 2);
  assert.equal(poseAt(c, ROTATE_MS + SWITCH_MS).angle, 0);
});

test("blocked and wrong-axis steps shake the robot and say why; a switch is explained first", () => {
  const blocked = planStep(restPose(0, 0, "H"), "H", step({ effect: "blocked", x: 0 }), ROWS, 0);
  assert.ok(blocked.shakeUntil > 0);
  assert.equal(blocked.end, 0, "nothing moves");
  assert.match(cueFor(step({ effect: "blocked" }), "H").text, /Blocked/);
  assert.match(cueFor(step({ effect: "wrong_axis" }), "H").text, /horizontal/);
  assert.match(cueFor(step({ effect: "wrong_axis" }), "V").text, /vertical/);
  const sw = cueFor(step({ effect: "blocked", action: "switch", mode: "V" }), "H");
  assert.match(sw.text, /switched the robot to vertical/);
  assert.ok(sw.ms > 0, "the switch's explanation goes away by itself");
  assert.deepEqual(cueFor(step({}), "H"), { text: "", ms: 0 });
  assert.equal(cueFor(step({ done: true }), "H"), null, "the end of a trial says its own line");
});

test("map rows: comment lines are not rows; cells are 20 to 88 px", () => {
  assert.deepEqual(parseRows(["; a comment", "S.1", "", "..2"]), ["S.1", "..2"]);
  assert.equal(cellSize(4, 3, 640, 900), 88);
  assert.equal(cellSize(60, 40, 640, 900), 20);
  // the bundled maps' grids fit a 1024 x 640 window with the page around them (270 px)
  for (const [w, h] of [[13, 11], [15, 15], [25, 25], [8, 8]]) {
    const cell = cellSize(w, h, 768, 640);
    if (h <= 15) assert.ok(cell * h + 2 * PAD <= 640 - 270, `${w}x${h}: ${cell}`);
  }
  const c = cellSize(12, 8, 640, 900);
  assert.ok(c * 12 + 2 * PAD <= 640, c);
});

test("prefers-reduced-motion: a refused move does not shake the robot; a normal one does", () => {
  const { drawScene } = renderModule;
  const robotX = (still) => {
    const moves = [];
    const ctx = new Proxy(
      { canvas: { width: 400, height: 300 }, measureText: () => ({ width: 40 }) },
      {
        get(target, name) {
          if (name in target) return target[name];
          if (name === "translate") return (x) => moves.push(x);
          return () => {};
        },
        set(target, name, value) {
          target[name] = value;
          return true;
        },
      },
    );
    const map = { width: 4, height: 3, goals: [[3, 0]], name: "t" };
    const scene = { map, rows: ROWS, goal: 0, pose: { x: 1, y: 0, angle: 0 }, cell: 40 };
    drawScene(ctx, { ...scene, t: 1000, shakeUntil: 1100, flashUntil: 0, still });
    return moves[0];
  };
  assert.equal(robotX(true), PAD + 1.5 * 40);
  assert.notEqual(robotX(false), PAD + 1.5 * 40);
});
