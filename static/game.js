// The game page's entry point (docs/game.md). The game lives in static/game/: protocol.js
// (the socket's protocol, no DOM), animation.js (timings and poses), render.js (canvas
// drawing) and controller.js (the DOM, the keyboard and the WebSocket). This file keeps
// the public surface the study page imports: `Game` (static/study.js). The replay board
// (static/admin/board.js) imports the renderer itself.

export { Game } from "./game/controller.js";
