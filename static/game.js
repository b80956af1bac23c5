// The game page's entry point (docs/game.md). The game lives in static/game/: protocol.js
// (the socket's protocol, no DOM), animation.js (timings and poses), render.js (canvas
// drawing) and controller.js (the DOM, the keyboard and the WebSocket). This file keeps
// the public surface the other pages import: `Game` (static/study.js) and `parseRows`
// (static/admin/board.js).

export { Game } from "./game/controller.js";
export { parseRows } from "./game/render.js";
