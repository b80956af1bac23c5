"""Signed session tokens bound to one participant (docs/participants.md).

A token is ``<payload>.<signature>``, both URL-safe base64 without padding: the payload
is ``<participant id>:<issued-at, Unix seconds>:<random nonce>`` (the nonce makes
every token distinct, so a newer one can retire an older one) and the signature is HMAC-SHA256 of a
versioned prefix plus the payload under ``Settings.secret_key``. :func:`verify` checks
the signature in constant time before it reads the payload, then the age.

The database stores only :func:`token_hash` of the newest token a participant was
given, so a leaked database does not leak live sessions, and issuing a new token (a
resume) retires the old one: ``service.authenticate`` compares the hashes.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import re
import secrets
import time

__all__ = ["DEFAULT_MAX_AGE_S", "TokenError", "issue", "token_hash", "verify"]

# How long a token stays valid: longer than any MTurk assignment duration we set.
DEFAULT_MAX_AGE_S = 24 * 3600
# Tokens issued up to this far in the future (another process's clock) are accepted.
CLOCK_SKEW_S = 60
# Domain separation: the secret may sign other things; these signatures never collide.
_CONTEXT = b"assistlab.session.v1\x00"
_SHAPE = re.compile(r"[A-Za-z0-9_-]+\.[A-Za-z0-9_-]+")
MAX_TOKEN_LENGTH = 512


class TokenError(ValueError):
    """A session token that is malformed, wrongly signed, expired or retired."""


def _b64encode(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode("ascii")


def _b64decode(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


def _sign(payload: bytes, secret: str) -> bytes:
    return hmac.new(secret.encode("utf-8"), _CONTEXT + payload, hashlib.sha256).digest()


def issue(participant_id: str, secret: str, *, now: float | None = None) -> str:
    """A token for ``participant_id``, issued at ``now`` (Unix seconds; default: the clock)."""
    if not participant_id or ":" in participant_id:
        raise ValueError(f"participant id {participant_id!r} cannot be put in a token")
    if not secret:
        raise ValueError("the secret key is empty")
    issued_at = int(time.time() if now is None else now)
    payload = f"{participant_id}:{issued_at}:{secrets.token_urlsafe(9)}".encode()
    return f"{_b64encode(payload)}.{_b64encode(_sign(payload, secret))}"


def verify(
    token: str, secret: str, *, max_age: float = DEFAULT_MAX_AGE_S, now: float | None = None
) -> str:
    """The participant id ``token`` was issued for; :class:`TokenError` if it is malformed,
    its signature is wrong, or it is older than ``max_age`` seconds."""
    if len(token) > MAX_TOKEN_LENGTH or not _SHAPE.fullmatch(token):
        raise TokenError("malformed session token: expected <payload>.<signature>, base64")
    payload_b64, signature_b64 = token.split(".")
    try:
        payload = _b64decode(payload_b64)
        signature = _b64decode(signature_b64)
    except (binascii.Error, ValueError):  # a length no base64 string has
        raise TokenError("malformed session token: not URL-safe base64") from None
    if not hmac.compare_digest(signature, _sign(payload, secret)):
        raise TokenError("session token has a bad signature")
    # Signed by us, so the payload is well formed; parse it defensively all the same.
    parts = payload.decode("utf-8", "replace").split(":")
    if len(parts) != 3 or not parts[0] or not parts[1].isdigit():
        raise TokenError("malformed session token payload")
    participant_id, issued = parts[0], int(parts[1])
    age = (time.time() if now is None else now) - issued
    if age > max_age:
        raise TokenError(f"session token expired ({age:.0f} s old, max {max_age:.0f} s)")
    if age < -CLOCK_SKEW_S:
        raise TokenError("session token issued in the future")
    return participant_id


def token_hash(token: str) -> str:
    """SHA-256 hex digest of ``token``: what ``participant.token_hash`` stores."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()
