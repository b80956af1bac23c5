// The replay board (static/admin/board.js) draws with the game's renderer
// (static/game/render.js): on a recording canvas, its cells, goals and robot are painted
// with the game's colours, exactly as the game's drawScene paints the same scene, and
// its own marks lie over the cells and under the goals.
// Run: node --test tests/js/

import assert from "node:assert/strict";
import { test } from "node:test";

import { Board, MARKS, MAX_CELL, boardCell } from "../../static/admin/board.js";
import { COLOURS, MIN_CELL, PAD, drawScene, parseRows } from "../../static/game/render.js";

const MAP = {
  name: "t",
  rows: ["; a comment", "S.~1", ".#~.", "...2"],
  width: 4,
  height: 3,
  goals: [
    [3, 0],
    [3, 2],
  ],
  start: [0, 0, "H"],
};

/** A 2D context that records every call and every style set, in order. */
function recorder() {
  const calls = [];
  const ctx = new Proxy(
    { canvas: { width: 400, height: 300 }, measureText: () => ({ width: 40 }) },
    {
      get(target, name) {
        if (name in target) return target[name];
        return (...args) => calls.push([name, ...args]);
      },
      set(target, name, value) {
        calls.push([`${String(name)}=`, value]);
        return true;
      },
    },
  );
  return { ctx, calls };
}

globalThis.window = { innerHeight: 900, devicePixelRatio: 1 };

function board(map = MAP) {
  const { ctx, calls } = recorder();
  const canvas = { style: {}, parentElement: { clientWidth: 700 }, getContext: () => ctx };
  const b = new Board(canvas, map, 0);
  calls.length = 0; // what resize() set
  return { b, ctx, calls };
}

const POSE = { x: 1, y: 0, angle: 0 };

test("a frame without marks is the game's own drawScene of the same scene", () => {
  const { b, calls } = board({ ...MAP, start: null });
  b.draw(POSE);
  const game = recorder();
  drawScene(game.ctx, {
    map: MAP,
    rows: parseRows(MAP.rows),
    goal: 0,
    pose: POSE,
    cell: b.cell,
    t: 0,
    shakeUntil: 0,
    flashUntil: 0,
    label: "true goal",
  });
  assert.deepEqual(calls, game.calls);
});

test("the cells are painted with the game's palette, slow cells hatched", () => {
  const { b, calls } = board();
  b.draw(POSE);
  const fills = [];
  for (let i = 0; i < calls.length; i++) {
    if (calls[i][0] === "fillRect" && fills.length < MAP.width * MAP.height) {
      const style = calls.slice(0, i).findLast((c) => c[0] === "fillStyle=");
      fills.push(style[1]);
    }
  }
  const { fast, slow, wall } = COLOURS;
  assert.deepEqual(fills, [fast, fast, slow, fast, fast, wall, slow, fast, fast, fast, fast, fast]);
  assert.ok(calls.some((c) => c[0] === "strokeStyle=" && c[1] === COLOURS.slowHatch));
  const styles = new Set(calls.filter((c) => c[0] === "fillStyle=" || c[0] === "strokeStyle=").map((c) => c[1]));
  for (const old of ["#7cc576", "#2f5fb8", "#e8710a"]) assert.ok(!styles.has(old), `old colour ${old}`);
});

test("the start cell and the path lie over the cells and under the goals", () => {
  const { b, calls } = board();
  b.draw(POSE, { trail: [[0, 0], [1, 0]] });
  const at = (pred) => calls.findIndex(pred);
  const hatch = calls.findLastIndex((c) => c[0] === "strokeStyle=" && c[1] === COLOURS.slowHatch);
  const start = at((c) => c[0] === "strokeStyle=" && c[1] === MARKS.start);
  const path = at((c) => c[0] === "strokeStyle=" && c[1] === MARKS.trail);
  const rings = at((c) => c[0] === "arc");
  assert.ok(hatch < start && start < path && path < rings, [hatch, start, path, rings]);
  const c = b.cell;
  assert.deepEqual(calls[start + 2], ["strokeRect", PAD + c * 0.2, PAD + c * 0.2, c * 0.6, c * 0.6]);
});

test("a still frame keeps a switch's halo steady and a blocked key's colour, unshaken", () => {
  const { b, calls } = board();
  b.draw(POSE, { flash: true, blocked: true });
  assert.ok(calls.some((c) => c[0] === "fillStyle=" && c[1] === "rgba(255, 212, 0, 0.75)"), "the halo at its steadiest");
  assert.ok(calls.some((c) => c[0] === "fillStyle=" && c[1] === COLOURS.blocked));
  const moved = calls.find((c) => c[0] === "translate");
  assert.deepEqual(moved, ["translate", PAD + 1.5 * b.cell, PAD + 0.5 * b.cell]);
  const plain = board();
  plain.b.draw(POSE);
  assert.ok(!plain.calls.some((c) => c[0] === "fillStyle=" && c[1] === COLOURS.blocked));
  assert.ok(plain.calls.some((c) => c[0] === "fillStyle=" && c[1] === COLOURS.robot));
});

test("while animating, the game's shake and halo run on the replay's clock", () => {
  const { b, calls } = board();
  b.draw(POSE, { t: 100, shakeUntil: 220, flashUntil: 0 });
  const [, x] = calls.find((c) => c[0] === "translate");
  assert.notEqual(x, PAD + 1.5 * b.cell, "shaken");
  assert.ok(calls.some((c) => c[0] === "fillStyle=" && c[1] === COLOURS.blocked));
  calls.length = 0;
  b.draw(POSE, { t: 300, shakeUntil: 220, flashUntil: 0 });
  assert.ok(!calls.some((c) => c[0] === "fillStyle=" && c[1] === COLOURS.blocked), "the shake is over");
});

test("the board's cells stay between the game's MIN_CELL and MAX_CELL", () => {
  assert.equal(boardCell(200, 200, 700, 900), MIN_CELL, "a huge map still has the game's smallest cells");
  assert.equal(boardCell(2, 2, 700, 900), MAX_CELL);
  const c = boardCell(15, 15, 700, 900);
  assert.ok(c * 15 + 2 * PAD <= 700 - 24, c);
  assert.equal(board().b.cell, boardCell(4, 3, 700, 900));
});
