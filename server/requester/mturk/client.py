"""The boto3 MTurk client of one environment (``sandbox`` or ``live``): building it,
calling it (MTurk's errors as :class:`MturkError`, pages followed), and the account's
balance. :class:`MturkClient` also carries what every operation acts for (the study, the
database's sessions, the clock); the operations build on it (:mod:`.records` first).

The client is injected (:func:`make_client` builds the real one), so the tests wrap it in
botocore's ``Stubber``, which checks every request against MTurk's API model.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from datetime import UTC, datetime
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from server.requester import ledger
from server.requester.cost import cents, dollars
from server.study.config import StudyConfig
from server.study.models.base import utcnow

__all__ = ["ENDPOINTS", "PREVIEW_URLS", "MturkClient", "MturkError", "iso", "make_client"]

ENDPOINTS = {
    "sandbox": "https://mturk-requester-sandbox.us-east-1.amazonaws.com",
    "live": "https://mturk-requester.us-east-1.amazonaws.com",
}
PREVIEW_URLS = {
    "sandbox": "https://workersandbox.mturk.com/mturk/preview?groupId=",
    "live": "https://worker.mturk.com/mturk/preview?groupId=",
}


class MturkError(ledger.Refused):
    """MTurk answered with an error the command cannot get past."""


def make_client(environment: str, *, profile: str | None = None) -> Any:
    """boto3's MTurk client for the sandbox or the live marketplace (us-east-1: MTurk has
    no other region). Credentials come from boto3's usual chain: ``AWS_ACCESS_KEY_ID`` and
    ``AWS_SECRET_ACCESS_KEY``, or ``--profile`` in ``~/.aws/credentials``."""
    import boto3

    session = boto3.Session(profile_name=profile)
    return session.client("mturk", region_name="us-east-1", endpoint_url=ENDPOINTS[environment])


def error_code(exc: Exception) -> tuple[str, str]:
    response = getattr(exc, "response", None) or {}
    err = response.get("Error", {})
    return str(err.get("Code", type(exc).__name__)), str(err.get("Message", exc))


def client_errors() -> tuple[type[Exception], ...]:
    from botocore.exceptions import BotoCoreError, ClientError

    return (ClientError, BotoCoreError)


def iso(value: Any) -> str | None:
    if isinstance(value, datetime):
        if value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        text: str = value.astimezone(UTC).isoformat()
        return text.replace("+00:00", "Z")
    return None if value is None else str(value)


class MturkClient:
    """MTurk's API in one environment, for one study."""

    def __init__(
        self,
        client: Any,
        sessions: sessionmaker[Session],
        study: StudyConfig,
        environment: str,
        *,
        extra_hits: Sequence[str] = (),
        now: Callable[[], datetime] = utcnow,
    ) -> None:
        if environment not in ENDPOINTS:
            raise ValueError(f"environment must be sandbox or live, not {environment!r}")
        self.client = client
        self.sessions = sessions
        self.study = study
        self.environment = environment
        self.extra_hits = tuple(extra_hits)
        self.now = now

    # --- helpers ---------------------------------------------------------------------

    def _call(self, operation: str, **params: Any) -> dict[str, Any]:
        method = getattr(self.client, operation)
        try:
            return dict(method(**params))
        except client_errors() as exc:
            code, message = error_code(exc)
            raise MturkError(f"MTurk refused {operation}: {code}: {message}") from exc

    def _pages(self, operation: str, key: str, **params: Any) -> Iterator[dict[str, Any]]:
        token: str | None = None
        while True:
            page = self._call(operation, **params, **({"NextToken": token} if token else {}))
            yield from page.get(key, [])
            token = page.get("NextToken")
            if not token:
                return

    def balance(self) -> dict[str, Any]:
        """The requester account's balance (the sandbox always reports $10,000)."""
        answer = self._call("get_account_balance")
        return {
            "environment": self.environment,
            "available_usd": answer.get("AvailableBalance"),
            "on_hold_usd": answer.get("OnHoldBalance"),
        }

    def _check_balance(self, needed_cents: int) -> None:
        """Live only: refuse before anything is sent when the account cannot pay
        ``needed_cents`` (MTurk would refuse each request on its own, half way through)."""
        if self.environment != "live" or needed_cents <= 0:
            return
        available = cents(self.balance()["available_usd"] or "0")
        if available < needed_cents:
            raise ledger.Refused(
                f"the MTurk account has ${dollars(available)} available and this needs "
                f"${dollars(needed_cents)} (fees included): add funds on "
                "requester.mturk.com first. Nothing was sent."
            )
