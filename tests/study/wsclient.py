"""A small client of docs/protocol.md over Starlette's TestClient, for the socket tests."""

from __future__ import annotations

import json
from typing import Any

from starlette.websockets import WebSocketDisconnect


class Sock:
    """One game socket: ``hello``, keys that name their episode, frames read in order.

    Keeps what the protocol says a client keeps: the current episode, the highest
    acknowledged seq per episode, and every frame seen (``seen``)."""

    def __init__(self, ws: Any, token: str) -> None:
        self.ws, self.token = ws, token
        self.state: dict[str, Any] | None = None
        self.acked: dict[str, int] = {}
        self.seen: list[dict[str, Any]] = []

    @property
    def episode(self) -> str:
        assert self.state is not None
        assert self.state.get("episode"), self.state
        return str(self.state["episode"])

    def send(self, frame: dict[str, Any] | str) -> None:
        self.ws.send_text(frame if isinstance(frame, str) else json.dumps(frame))

    def recv(self) -> dict[str, Any]:
        frame: dict[str, Any] = json.loads(self.ws.receive_text())
        self.seen.append(frame)
        if frame["type"] == "ack":
            self.acked[frame["episode"]] = max(self.acked.get(frame["episode"], -1), frame["seq"])
        if frame["type"] == "state":
            self.state = frame
            if frame.get("episode"):
                self.acked[frame["episode"]] = frame["acked"]
        return frame

    def until(self, kind: str, **match: Any) -> dict[str, Any]:
        while True:
            frame = self.recv()
            if frame["type"] == kind and all(frame.get(k) == v for k, v in match.items()):
                return frame

    def hello(self, **extra: Any) -> dict[str, Any]:
        frame = {"type": "hello", "token": self.token, "last_ack": -1, **extra}
        self.send(frame)
        return self.until("state")

    def key(self, seq: int, key: str, episode: str | None = None, **extra: Any) -> None:
        self.send(
            {
                "type": "key",
                "episode": episode or self.episode,
                "seq": seq,
                "key": key,
                "client_ms": 1.0,
                **extra,
            }
        )

    def press(self, seq: int, key: str) -> dict[str, Any]:
        """Send a key; its step, after waiting for the ack that covers it."""
        episode = self.episode
        self.key(seq, key)
        step = self.until("step", seq=seq, episode=episode)
        while self.acked.get(episode, -1) < seq:
            self.recv()
        return step

    def close_code(self) -> int:
        """Read frames until the server closes the socket; its close code."""
        try:
            while True:
                self.recv()
        except WebSocketDisconnect as exc:
            return int(exc.code)
