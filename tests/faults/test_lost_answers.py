"""HTTP answers lost after the server handled the request (a connection cut between
the server's answer and the bot): every call the bots make is retried, and a retry is
safe. docs/faults.md."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx2
import pytest

from server.bots import run_bots
from server.bots.local import local_server

from .conftest import SETTINGS, STUDY, check_database

N = 4
SHORT_STUDY = STUDY.replace("trials_per_participant = 4", "trials_per_participant = 1")


class LoseFirstAnswer(httpx2.AsyncBaseTransport):
    """Sends every request to the server, but loses the answer of the first of each
    distinct request (method, path, body) whose path is in ``paths``: the server has
    handled it, the bot sees ``ReadError``."""

    def __init__(self, paths: set[str], lost: list[str]) -> None:
        self.inner = httpx2.AsyncHTTPTransport(
            trust_env=False, limits=httpx2.Limits(max_keepalive_connections=0)
        )
        self.paths = paths
        self.lost = lost
        self.seen: set[tuple[str, str, bytes]] = set()

    async def handle_async_request(self, request: httpx2.Request) -> httpx2.Response:
        response = await self.inner.handle_async_request(request)
        key = (request.method, request.url.path, request.content)
        if request.url.path in self.paths and key not in self.seen:
            self.seen.add(key)
            await response.aread()
            await response.aclose()
            self.lost.append(f"{request.method} {request.url.path} {response.status_code}")
            raise httpx2.ReadError("the answer was lost", request=request)
        return response

    async def aclose(self) -> None:
        await self.inner.aclose()


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str]]:
    tmp = tmp_path_factory.mktemp("lost-answers")
    (tmp / "study.toml").write_text(SHORT_STUDY)
    database_url = f"sqlite:///{tmp / 'faults.db'}"
    with local_server(
        tmp / "study.toml", database_url, tmp / "server.log", settings=SETTINGS
    ) as url:
        yield url, database_url


def _lossy_bots(
    monkeypatch: pytest.MonkeyPatch, url: str, paths: set[str]
) -> tuple[dict[str, Any], list[str]]:
    lost: list[str] = []
    real = httpx2.AsyncClient

    def client(**kwargs: Any) -> httpx2.AsyncClient:
        kwargs.pop("limits", None)
        return real(transport=LoseFirstAnswer(paths, lost), **kwargs)

    monkeypatch.setattr(httpx2, "AsyncClient", client)
    s = run_bots(url, n=N, population="boltzmann", concurrency=N, backoff_max_s=0.5)
    return s, lost


@pytest.mark.fault
def test_every_call_but_join_answered_once_into_the_void(
    monkeypatch: pytest.MonkeyPatch, served: tuple[str, str]
) -> None:
    """The first answer of /healthz, the preview join, consent, /api/me, the survey and
    the submit is lost after the server handled the call; each is retried once and
    answers as the first would have: the preview is refused again, consent says
    ``consented`` (consenting twice is harmless), the survey is stored once (an upsert),
    the submit answers ``submitted`` with the same form target again."""
    url, database_url = served
    paths = {"/healthz", "/api/consent", "/api/me", "/api/survey", "/api/submit"}
    s, lost = _lossy_bots(monkeypatch, url, paths)
    assert s["errors"] == 0, s["error_samples"]
    assert s["completed"] == N
    assert len(lost) == N * 5
    assert s["http_retries"] == N * 5
    assert s["reconnects"] == 0
    check_database(s, database_url)


@pytest.mark.fault
def test_a_join_answered_into_the_void(
    monkeypatch: pytest.MonkeyPatch, served: tuple[str, str]
) -> None:
    """Both joins' first answers lost (the preview's and the real one's, after the
    server stored the place): the bot sends the same join again right away.

    The join carries the resume key the bot proposed before its first send
    (``new_key``, as the study page does), so the server resumes the place it stored
    for the lost answer (201, ``resumed: true``, a new token; the lost one retired) and
    every bot goes on and finishes. (Before the page and the bots proposed their key, a
    server that resumes a place only with its key refused the repeat with 409.)"""
    url, database_url = served
    s, lost = _lossy_bots(monkeypatch, url, {"/api/join"})
    print("lost:", lost, "errors:", s["error_samples"])
    assert len(lost) == N * 2  # each bot's preview and join
    assert s["http_retries"] == N * 2
    assert s["errors"] == 0, s["error_samples"]
    assert s["completed"] == N
    for bot in s["per_bot"]:
        assert "join: the repeated join resumed the place" in bot["incidents"]
    check_database(s, database_url)
