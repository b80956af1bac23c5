"""Who a join claims to be, and what it can prove (docs/participants.md, "Identity").

The ids a participant's link carries are claims anyone can type. So:

- every id is normalised per platform before any lookup (:func:`normalise`): MTurk's
  worker, assignment and HIT ids are upper-case and trimmed (``" a1b2 "`` is
  ``A1B2``), Prolific's are lower-case hex, others are trimmed; an id with a character
  outside printable ASCII (a NUL, a space inside, a lone surrogate) is refused;
- a join that resumes a participant, or that would reveal that a worker took part,
  must prove it holds that participant's *resume key*: a random secret handed to the
  page at the first join, which the page keeps in its ``localStorage``; the database
  keeps only its SHA-256 (:func:`key_hash`);
- a worker who really changed browsers gets a recovery code from the researcher
  (``assistlab admin recovery-code``), which is a new resume key.

Pure functions: no database, no web framework.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets

__all__ = [
    "DEVELOPMENT_PLATFORMS",
    "MAX_ID",
    "MAX_KEYS",
    "IdError",
    "completion_code",
    "key_hash",
    "new_resume_key",
    "normalise",
]

MAX_ID = 64
# Keys a join may present: the page's keys for this worker id (one per attempt it saw).
MAX_KEYS = 16
# Platforms a link cannot come from in production: a local test, the bundled bots.
DEVELOPMENT_PLATFORMS = ("local", "bot")
_PRINTABLE = re.compile(r"[!-~]+")  # printable ASCII, no space
_KEY = re.compile(r"[A-Za-z0-9_-]{20,64}")
_CODE_CONTEXT = b"assistlab.completion.v1\x00"


class IdError(ValueError):
    """An id that cannot name a worker, assignment or HIT."""


def normalise(platform: str, name: str, value: str | None) -> str | None:
    """``value`` as ``platform`` spells it (see the module docstring); :class:`IdError`
    naming ``name`` if it is empty, too long or not printable ASCII."""
    if value is None:
        return None
    value = value.strip()
    if not value:
        raise IdError(f"{name} is empty")
    if len(value) > MAX_ID:
        raise IdError(f"{name} is longer than {MAX_ID} characters")
    if not _PRINTABLE.fullmatch(value):
        raise IdError(f"{name} may hold only printable ASCII characters, no spaces or controls")
    if platform == "mturk":
        return value.upper()
    if platform == "prolific":
        return value.lower()
    return value


def new_resume_key() -> str:
    """A fresh resume key: 32 random bytes, URL-safe base64 (43 characters)."""
    return secrets.token_urlsafe(32)


def key_hash(key: str) -> str | None:
    """SHA-256 hex of a resume key, or None for something that is not one."""
    if not _KEY.fullmatch(key):
        return None
    return hashlib.sha256(b"assistlab.resume\x00" + key.encode("ascii")).hexdigest()


def completion_code(participant_id: str, secret: str) -> str:
    """The participant's own completion code: 12 characters of an HMAC of its id under
    the server's secret, in an alphabet without look-alikes (no 0/O, 1/I/L)."""
    digest = hmac.new(
        secret.encode("utf-8"), _CODE_CONTEXT + participant_id.encode(), hashlib.sha256
    ).digest()
    alphabet = "23456789ABCDEFGHJKMNPQRSTUVWXYZ"
    number = int.from_bytes(digest[:10], "big")
    chars = []
    for _ in range(12):
        number, rest = divmod(number, len(alphabet))
        chars.append(alphabet[rest])
    return "".join(chars)
