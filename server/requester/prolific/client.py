"""Prolific's REST API (https://api.prolific.com/api/v1/, header ``Authorization: Token
<token>``) over an injected ``httpx2.Client``, so tests hand it an
``httpx2.MockTransport``: :class:`ProlificClient`, its errors (:class:`ProlificError`,
with Prolific's own text), and what identifies the platform in the ledger.

Prolific's API, as its reference documents it (the pages cited at each call):

- a study is created as a draft (``POST studies/``) and published by a transition
  (``POST studies/{id}/transition/`` with ``{"action": "PUBLISH"}``);
- a participant's submission id *is* the ``SESSION_ID`` the study link carries (stored
  here as ``participant.external_session_id`` and ``assignment_id``); its
  ``participant_id`` is the ``PROLIFIC_PID`` (``worker_id``);
- approving or rejecting is a submission transition (idempotent, Prolific says);
- a bonus is two calls: set up a bulk bonus (``POST submissions/bonus-payments/``,
  which pays nothing) and pay it (``POST bulk-bonus-payments/{id}/pay/``), and paying
  is **not idempotent** (:mod:`.bonus` says how the ledger copes).
"""

from __future__ import annotations

import re
from typing import Any
from urllib.parse import urlsplit

import httpx2

from server.requester.ledger import Refused

__all__ = [
    "API_URL",
    "ENVIRONMENT",
    "PLATFORM",
    "TOKEN_ENV",
    "ProlificClient",
    "ProlificError",
    "normalise_status",
]

API_URL = "https://api.prolific.com/api/v1/"
TOKEN_ENV = "PROLIFIC_API_TOKEN"
PLATFORM = "prolific"
# Prolific has no sandbox: every study, approval and bonus is real money.
ENVIRONMENT = "live"
PAGE_SIZE = 200
MAX_PAGES = 500


class ProlificError(Refused):
    """Prolific answered with an error, or could not be reached; the message has
    Prolific's own text. ``status`` is the HTTP status (None: no answer)."""

    def __init__(self, message: str, *, status: int | None = None, sent: bool = True) -> None:
        super().__init__(message)
        self.status = status
        self.sent = sent  # False: the request certainly never reached Prolific


def normalise_status(value: Any) -> str:
    """A submission status as :data:`server.requester.review_rules.PROLIFIC` spells it:
    upper case, ``_`` and ``-`` as spaces (``"TIMED-OUT"`` -> ``"TIMED OUT"``)."""
    return re.sub(r"[\s_-]+", " ", str(value or "").strip().upper())


def _error_text(response: httpx2.Response) -> str:
    """Prolific's error as it wrote it: ``{"error": {"detail": ...}}`` or
    ``{"detail": ...}`` (or a field -> messages object), else the body's start."""
    try:
        data = response.json()
    except ValueError:
        return response.text.strip()[:500] or response.reason_phrase
    if isinstance(data, dict):
        inner = data.get("error", data)
        if isinstance(inner, dict):
            for key in ("detail", "message", "title"):
                if inner.get(key):
                    detail = inner[key]
                    return detail if isinstance(detail, str) else _flatten(detail)
        return _flatten(data)
    return _flatten(data)


def _flatten(value: Any) -> str:
    if isinstance(value, dict):
        return "; ".join(f"{k}: {_flatten(v)}" for k, v in value.items())
    if isinstance(value, list):
        return ", ".join(_flatten(v) for v in value)
    return str(value)


class ProlificClient:
    """Prolific's API over ``http`` (an ``httpx2.Client``; the caller closes it)."""

    def __init__(self, http: httpx2.Client, *, token: str, base_url: str = API_URL) -> None:
        if not token:
            raise Refused(f"no Prolific API token: set {TOKEN_ENV} (Prolific: Settings, API token)")
        self.http = http
        self.base_url = base_url if base_url.endswith("/") else base_url + "/"
        self.headers = {"Authorization": f"Token {token}", "Accept": "application/json"}

    def request(
        self,
        method: str,
        path: str,
        *,
        json: dict[str, Any] | None = None,
        params: dict[str, Any] | None = None,
    ) -> Any:
        """The JSON answer of one request; :class:`ProlificError` on an error answer or
        a network failure."""
        url = path if path.startswith(("http://", "https://")) else self.base_url + path
        try:
            response = self.http.request(
                method, url, json=json, params=params, headers=self.headers
            )
        except httpx2.ConnectError as exc:
            raise ProlificError(
                f"cannot reach Prolific ({method} {url}): {exc}", sent=False
            ) from None
        except httpx2.HTTPError as exc:
            raise ProlificError(
                f"no answer from Prolific ({method} {url}): {type(exc).__name__}: {exc}"
            ) from None
        if response.status_code >= 400:
            raise ProlificError(
                f"Prolific refused {method} {urlsplit(url).path} "
                f"(HTTP {response.status_code}): {_error_text(response)}",
                status=response.status_code,
            )
        if not response.content:
            return {}
        try:
            return response.json()
        except ValueError:
            raise ProlificError(
                f"Prolific's answer to {method} {urlsplit(url).path} is not JSON: "
                f"{response.text[:200]!r}",
                status=response.status_code,
            ) from None

    def _pages(self, path: str, params: dict[str, Any] | None = None) -> list[dict[str, Any]]:
        """Every result of a list endpoint: ``results`` page by page (``limit`` and
        ``offset``, as Prolific's own CLI pages them), following ``_links.next`` when
        the answer gives one."""
        out: list[dict[str, Any]] = []
        next_url: str | None = path
        query: dict[str, Any] | None = {**(params or {}), "limit": PAGE_SIZE, "offset": 0}
        for _ in range(MAX_PAGES):
            if next_url is None:
                break
            data = self.request("GET", next_url, params=query)
            results = data.get("results", []) if isinstance(data, dict) else data
            out.extend(r for r in results if isinstance(r, dict))
            link = (data.get("_links") or {}).get("next") if isinstance(data, dict) else None
            href = link.get("href") if isinstance(link, dict) else link
            if href:
                next_url, query = str(href), None
            elif len(results) >= PAGE_SIZE and query is not None:
                query = {**query, "offset": query["offset"] + PAGE_SIZE}
            else:
                next_url = None
        return out

    # A draft study: POST studies/ (the guide https://docs.prolific.com/documentation/core-concepts/reviewing-submissions-and-rewards);
    # the fields as https://docs.prolific.com/api-reference/studies/get-study lists them,
    # completion_codes as Prolific's own CLI sends them (github.com/prolific-oss/cli,
    # model/study.go: code, code_type, actions)
    def create_study(self, body: dict[str, Any]) -> dict[str, Any]:
        return dict(self.request("POST", "studies/", json=body))

    # https://docs.prolific.com/api-reference/studies ("list all studies"); whether each
    # result carries internal_name is not documented there: _find_draft copes
    def list_studies(self) -> list[dict[str, Any]]:
        return self._pages("studies/")

    # https://docs.prolific.com/api-reference/studies/get-study
    def get_study(self, study_id: str) -> dict[str, Any]:
        return dict(self.request("GET", f"studies/{study_id}/"))

    # POST studies/{id}/transition/ (the guide above; action PUBLISH as Prolific's CLI
    # sends it, model/study.go TransitionStudyPublish)
    def publish_study(self, study_id: str) -> dict[str, Any]:
        return dict(
            self.request("POST", f"studies/{study_id}/transition/", json={"action": "PUBLISH"})
        )

    # https://docs.prolific.com/api-reference/studies/get-study-submissions (paged with
    # limit/offset as Prolific's CLI does, client/client.go GetSubmissions)
    def list_submissions(self, study_id: str) -> list[dict[str, Any]]:
        return self._pages(f"studies/{study_id}/submissions/")

    # https://docs.prolific.com/api-reference/submissions/transition-submission
    def transition_submission(
        self,
        submission_id: str,
        action: str,
        *,
        message: str | None = None,
        rejection_category: str | None = None,
    ) -> dict[str, Any]:
        body: dict[str, Any] = {"action": action}
        if message is not None:
            body["message"] = message
        if rejection_category is not None:
            body["rejection_category"] = rejection_category
        return dict(self.request("POST", f"submissions/{submission_id}/transition/", json=body))

    # https://docs.prolific.com/api-reference/bonuses/create-bonus-payments: sets the
    # bonus up (nothing is paid); the answer's ``id`` is what the pay call takes and
    # ``total_amount`` what it will cost, fees included, in cents.
    def create_bonus(self, study_id: str, csv_bonuses: str) -> dict[str, Any]:
        body = {"study_id": study_id, "csv_bonuses": csv_bonuses}
        return dict(self.request("POST", "submissions/bonus-payments/", json=body))

    # https://docs.prolific.com/api-reference/bonuses/pay-bonus-payments: "This endpoint
    # is not idempotent. Sending multiple requests with the same bulk bonus payment ID
    # will result in participants being paid multiple times."
    def pay_bonus(self, bulk_id: str) -> dict[str, Any]:
        return dict(self.request("POST", f"bulk-bonus-payments/{bulk_id}/pay/"))
