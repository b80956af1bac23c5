"""What stands between the open internet and the app (docs/settings.md, "Limits").

- :class:`RequestGuard`, an ASGI middleware in front of every route: a request body
  larger than ``max_body_bytes`` is refused with 413 before it is read (by its
  ``Content-Length``) or as soon as it grows past the cap (chunked); a body that does not
  arrive within ``body_timeout_seconds`` gets 408; a JSON body with ``NaN`` or
  ``Infinity``, a lone surrogate (``"\\ud800"``) or a NUL character, and a query string
  with a NUL or bytes that are not UTF-8, get a 422 that says which, on every route
  (FastAPI would otherwise hand them to the route, and fail to serialise its own error).
- :class:`SecurityHeaders`: the headers every response carries (a content security
  policy that lets only MTurk frame the page and receive its form, no referrer,
  ``nosniff``, ``no-store`` but for static files).
- :func:`validation_error`: a 422 that names each wrong field and why, and never echoes
  the input (a 200 MiB value came back whole before).
- :class:`GuardedHttpTools`: uvicorn's HTTP protocol with a deadline for the request
  head (``header_timeout_seconds``) and a cap on its size (``max_header_bytes``), which
  uvicorn itself does not have (1,000 half-sent requests held their sockets for ever).
- :class:`JoinLimiter`: joins per client address (``join_rate_limit``), with ``limits``.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import Awaitable, Callable, Iterable, MutableMapping
from typing import Any
from urllib.parse import unquote_to_bytes

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

__all__ = [
    "CSP",
    "GuardedHttpTools",
    "JoinLimiter",
    "RequestGuard",
    "SecurityHeaders",
    "check_json",
    "validation_error",
]

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

# MTurk shows an ExternalQuestion in an iframe on its worker sites and takes the final
# form at externalSubmit (www or workersandbox), which then sends the worker on.
MTURK_FRAME_HOSTS = (
    "https://www.mturk.com",
    "https://worker.mturk.com",
    "https://workersandbox.mturk.com",
)
MTURK_FORM_HOSTS = MTURK_FRAME_HOSTS
CSP = "; ".join(
    (
        "default-src 'self'",
        "script-src 'self'",
        "style-src 'self'",
        "img-src 'self' data:",
        "connect-src 'self'",
        "object-src 'none'",
        "base-uri 'none'",
        f"form-action 'self' {' '.join(MTURK_FORM_HOSTS)}",
        f"frame-ancestors 'self' {' '.join(MTURK_FRAME_HOSTS)}",
    )
)
_HEADERS = (
    (b"content-security-policy", CSP.encode()),
    (b"referrer-policy", b"no-referrer"),
    (b"x-content-type-options", b"nosniff"),
)
_NO_STORE = (b"cache-control", b"no-store")


class BadInput(ValueError):
    """Input no route may see: the message says what was wrong and what is valid."""


def _reject_constant(name: str) -> float:
    raise BadInput(f"the JSON body holds {name}: numbers must be finite")


def _check_text(text: str, where: str) -> None:
    if "\x00" in text:
        raise BadInput(f"{where} holds a NUL character (U+0000), which no field accepts")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise BadInput(
            f"{where} holds a lone surrogate (such as \\ud800): text must be valid Unicode"
        ) from None


def _walk(value: Any, where: str) -> None:
    if isinstance(value, str):
        _check_text(value, where)
    elif isinstance(value, dict):
        for key, item in value.items():
            _check_text(key, f"a key in {where}")
            _walk(item, f"{where}.{key}" if len(where) < 200 else where)
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _walk(item, f"{where}[{i}]" if len(where) < 200 else where)
    elif isinstance(value, float) and not math.isfinite(value):  # pragma: no cover
        raise BadInput(f"{where} is not a finite number")


def check_json(body: bytes) -> None:
    """:class:`BadInput` if ``body`` is not UTF-8, or, parsed as JSON, holds a non-finite
    number, a NUL or a lone surrogate; malformed JSON is left to the route (FastAPI's
    own 422)."""
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError:
        raise BadInput("the JSON body is not UTF-8 text") from None
    try:
        data = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError:
        return
    _walk(data, "the body")


def _check_query(raw: bytes) -> None:
    if not raw:
        return
    for part in raw.split(b"&"):
        for piece in part.split(b"=", 1):
            decoded = unquote_to_bytes(piece.replace(b"+", b" "))
            if b"\x00" in decoded:
                raise BadInput("the query string holds a NUL character (%00)")
            try:
                decoded.decode("utf-8")
            except UnicodeDecodeError:
                raise BadInput("the query string holds bytes that are not UTF-8") from None


def _problem(status: int, detail: str) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status, headers={"connection": "close"})


class RequestGuard:
    """The body cap, the body deadline and the input checks, around the whole app."""

    def __init__(self, app: ASGIApp, *, max_body_bytes: int, body_timeout_seconds: float) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.body_timeout = body_timeout_seconds

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        try:
            if "\x00" in scope.get("path", ""):
                raise BadInput("the path holds a NUL character (%00)")
            _check_query(scope.get("query_string", b""))
        except BadInput as exc:
            if scope["type"] == "websocket":
                await send({"type": "websocket.close", "code": 1008, "reason": str(exc)[:120]})
                return
            await _problem(422, str(exc))(scope, receive, send)
            return
        if scope["type"] == "websocket" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        length = headers.get(b"content-length")
        cap = self.max_body_bytes
        too_large = f"the request body is larger than the {cap} bytes this server accepts"
        if length is not None:
            try:
                declared = int(length)
            except ValueError:
                await _problem(400, "Content-Length is not a number")(scope, receive, send)
                return
            if declared > cap:  # refused unread
                await _problem(413, too_large)(scope, receive, send)
                return
        chunks: list[bytes] = []
        size = 0
        try:
            async with asyncio.timeout(self.body_timeout):
                while True:
                    message = await receive()
                    if message["type"] == "http.disconnect":
                        return
                    chunk = message.get("body", b"")
                    size += len(chunk)
                    if size > cap:
                        await _problem(413, too_large)(scope, receive, send)
                        return
                    chunks.append(chunk)
                    if not message.get("more_body", False):
                        break
        except TimeoutError:
            detail = f"the request body did not arrive within {self.body_timeout:g} s"
            await _problem(408, detail)(scope, receive, send)
            return
        body = b"".join(chunks)
        kind = headers.get(b"content-type", b"")
        try:
            if b"json" in kind:
                check_json(body)
            elif b"x-www-form-urlencoded" in kind:
                _check_query(body)
        except BadInput as exc:
            await _problem(422, str(exc).replace("query string", "form"))(scope, receive, send)
            return
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


class SecurityHeaders:
    """Every HTTP response gets the security headers, and ``Cache-Control: no-store``
    unless it is a static file (``/static/``); no ``X-Frame-Options`` (it cannot allow
    MTurk alone: ``frame-ancestors`` does)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        static = scope["path"].startswith("/static/")

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                drop = (b"x-frame-options",) if static else (b"x-frame-options", b"cache-control")
                headers = [(k, v) for k, v in message.get("headers", []) if k.lower() not in drop]
                headers.extend(_HEADERS)
                if not static:
                    headers.append(_NO_STORE)
                message["headers"] = headers
            await send(message)

        await self.app(scope, receive, send_with_headers)


def _safe(part: Any) -> str | int:
    if isinstance(part, int):
        return part
    text = str(part)
    text = text.encode("utf-8", "backslashreplace").decode("utf-8")
    return text if len(text) <= 64 else text[:61] + "..."


def _describe(errors: Iterable[Any]) -> list[dict[str, Any]]:
    out = []
    for error in errors:
        msg = str(error.get("msg", "invalid"))[:300]
        out.append(
            {
                "loc": [_safe(p) for p in error.get("loc", ())],
                "msg": msg.encode("utf-8", "backslashreplace").decode("utf-8"),
                "type": str(error.get("type", "value_error")),
            }
        )
    return out


async def validation_error(request: Request, exc: Exception) -> JSONResponse:
    """FastAPI's 422 for a request the route's models refuse, without the input."""
    errors = exc.errors() if isinstance(exc, RequestValidationError) else []
    return JSONResponse({"detail": _describe(errors)}, status_code=422)


class JoinLimiter:
    """At most ``rate`` joins per client address (a ``limits`` string such as
    ``"30/minute"``, several separated by ``;``), in this process's memory."""

    def __init__(self, rate: str) -> None:
        from limits import parse_many
        from limits.storage import MemoryStorage
        from limits.strategies import MovingWindowRateLimiter

        self.items = parse_many(rate)
        self.limiter = MovingWindowRateLimiter(MemoryStorage())

    def hit(self, address: str) -> float | None:
        """None if a join from ``address`` may go on, else the seconds until it may."""
        for item in self.items:
            if not self.limiter.hit(item, "join", address):
                reset, _ = self.limiter.get_window_stats(item, "join", address)
                return max(1.0, reset - time.time())
        return None


class GuardedHttpTools(HttpToolsProtocol):
    """uvicorn's httptools protocol, with a deadline and a size cap for a request's head.

    ``header_timeout`` / ``max_header_bytes`` are set by ``assistlab serve``
    (:meth:`configure`); a process that uvicorn spawned reads them from its settings.
    """

    header_timeout: float | None = None
    max_header_bytes: int | None = None

    @classmethod
    def configure(cls, header_timeout: float, max_header_bytes: int) -> None:
        cls.header_timeout, cls.max_header_bytes = header_timeout, max_header_bytes

    def _limits(self) -> tuple[float, int]:
        if self.header_timeout is None or self.max_header_bytes is None:
            from server.config import get_settings

            settings = get_settings()
            type(self).configure(settings.header_timeout_seconds, settings.max_header_bytes)
        return float(self.header_timeout or 0), int(self.max_header_bytes or 0)

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._timeout, self._cap = self._limits()
        self._head_bytes = 0
        self._in_head = True
        self._head_timer: asyncio.TimerHandle | None = self.loop.call_later(
            self._timeout, self._head_too_slow
        )

    def _head_too_slow(self) -> None:
        self._head_timer = None
        if self._in_head and not self.transport.is_closing():
            self.transport.write(
                b"HTTP/1.1 408 Request Timeout\r\ncontent-length: 0\r\nconnection: close\r\n\r\n"
            )
            self.transport.close()

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._in_head = True
        if self._head_timer is None:
            self._head_timer = self.loop.call_later(self._timeout, self._head_too_slow)

    def on_headers_complete(self) -> None:
        self._in_head = False
        self._head_bytes = 0
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None
        super().on_headers_complete()

    def data_received(self, data: bytes) -> None:
        if self._in_head:
            self._head_bytes += len(data)
            if self._head_bytes > self._cap:
                if not self.transport.is_closing():
                    self.transport.write(
                        b"HTTP/1.1 431 Request Header Fields Too Large\r\n"
                        b"content-length: 0\r\nconnection: close\r\n\r\n"
                    )
                    self.transport.close()
                return
        super().data_received(data)

    def connection_lost(self, exc: Exception | None) -> None:
        if getattr(self, "_head_timer", None) is not None:
            self._head_timer.cancel()  # type: ignore[union-attr]
            self._head_timer = None
        super().connection_lost(exc)
