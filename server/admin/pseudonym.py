"""Pseudonyms of worker ids: what the admin API and exports show instead of the raw id.

A pseudonym is the first 16 hex characters (64 bits) of
``HMAC-SHA256(key=secret_key, msg="assistlab.pseudonym\\0{study_id}\\0{worker_id}")``.
It is stable for one worker within one study and one deployment's secret key, so rows
can be joined across exports; it differs between studies (the study id is in the
message), so the same worker cannot be linked across studies from the pseudonyms alone;
and without the secret key it cannot be reversed by hashing a list of guessed ids.
"""

from __future__ import annotations

import hashlib
import hmac

__all__ = ["PSEUDONYM_LENGTH", "pseudonymise"]

PSEUDONYM_LENGTH = 16  # hex characters
_DOMAIN = "assistlab.pseudonym"


def pseudonymise(secret_key: str, study_id: str, worker_id: str) -> str:
    """The pseudonym of ``worker_id`` in ``study_id``: 16 lowercase hex characters."""
    message = f"{_DOMAIN}\0{study_id}\0{worker_id}".encode()
    digest = hmac.new(secret_key.encode("utf-8"), message, hashlib.sha256).hexdigest()
    return digest[:PSEUDONYM_LENGTH]
