"""The reference server of ``benchmarks/load.py``: a minimal FastAPI websocket echo.

Run by load.py as ``python benchmarks/_echo_server.py serve --port P --database-url U
--study S --workers 1``: the arguments of ``assistlab serve``, because it *is*
``assistlab serve`` (``server.cli.main``) with one change: every ``uvicorn.Config`` it
builds gets the echo app below instead of the study app. So the echo runs with exactly
the uvicorn settings of the real server (loop, websocket implementation, frame size
limit, compression, logging), whatever they become, in one process. The real app is
built (and the throwaway database migrated) but never served; ``/healthz`` says
``"echo": true`` so that load.py can tell the substitution took.

What it answers is just enough for load.py's client: ``POST /api/join`` and
``/api/consent`` (no database), and on ``/ws`` a fixed ``state`` after ``hello``, and for
every ``key`` a ``step`` (the robot never moves) followed by an ``ack`` of the same key:
the same frames, in the same order, as the study server, without the engine or storage.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # this checkout's server, not an installed one

from fastapi import FastAPI, Request, WebSocket, WebSocketDisconnect  # noqa: E402
from fastapi.responses import JSONResponse  # noqa: E402

ECHO_MAP = "open"


def _state_frame(episode: str) -> str:
    from server.engine import load_map

    grid = load_map(ECHO_MAP)
    x, y = grid.start
    return json.dumps(
        {
            "type": "state",
            "finished": False,
            "trials": 1,
            "episode": episode,
            "trial": 0,
            "practice": False,
            "map": {
                "name": grid.name,
                "rows": grid.to_text().splitlines(),
                "width": grid.width,
                "height": grid.height,
                "goals": [list(g) for g in grid.goals],
            },
            "goal": 0,
            "t": 0,
            "x": x,
            "y": y,
            "mode": "HV"[grid.start_mode],
            "done": False,
            "acked": -1,
        }
    )


def echo_app() -> FastAPI:
    """The echo: HTTP join/consent and a websocket that answers every key at once."""
    app = FastAPI()
    sockets = {"n": 0}

    @app.get("/healthz")
    def healthz() -> dict[str, Any]:
        return {"status": "ok", "echo": True}

    @app.post("/api/join", status_code=201)
    async def join(request: Request) -> dict[str, Any]:
        body = await request.json()
        worker = str(body.get("worker_id", "worker"))
        return {
            "token": f"echo-{worker}",
            "participant": f"echo-{worker}",
            "status": "allocated",
            "resumed": False,
            "trials": 1,
        }

    @app.post("/api/consent")
    def consent(request: Request) -> JSONResponse:
        who = request.headers.get("authorization", "").removeprefix("Bearer ")
        return JSONResponse({"participant": who, "status": "consented"})

    @app.websocket("/ws")
    async def play(websocket: WebSocket) -> None:
        await websocket.accept()
        sockets["n"] += 1
        episode = f"echo-episode-{sockets['n']}"
        state = _state_frame(episode)
        where = {k: v for k, v in json.loads(state).items() if k in ("x", "y", "mode")}
        try:
            while True:
                msg = json.loads(await websocket.receive_text())
                kind = msg.get("type")
                if kind == "hello":
                    await websocket.send_text(state)
                elif kind == "key":
                    seq = msg["seq"]
                    await websocket.send_text(
                        json.dumps(
                            {
                                "type": "step",
                                "episode": msg["episode"],
                                "seq": seq,
                                "effect": "blocked",
                                "action": "keep",
                                **where,
                                "done": False,
                                "reached": False,
                            }
                        )
                    )
                    await websocket.send_text(
                        json.dumps({"type": "ack", "episode": msg["episode"], "seq": seq})
                    )
                elif kind == "ping":
                    await websocket.send_text(
                        json.dumps({"type": "pong", "nonce": msg.get("nonce")})
                    )
        except WebSocketDisconnect:
            pass  # the client left: the echo is over

    return app


def _serve_echo_instead() -> None:
    """Make every ``uvicorn.Config`` serve the echo app, keeping all its other settings."""
    import uvicorn

    echo = echo_app()
    original = uvicorn.Config.__init__

    def init(self: uvicorn.Config, app: Any, *args: Any, **kwargs: Any) -> None:
        kwargs["factory"] = False  # an app object, not the study's factory
        original(self, echo, *args, **kwargs)

    uvicorn.Config.__init__ = init  # type: ignore[method-assign]


def main(argv: list[str]) -> int:
    from server import cli

    _serve_echo_instead()
    return cli.main(argv)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
