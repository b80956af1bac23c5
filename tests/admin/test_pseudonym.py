"""Pseudonyms: HMAC-SHA256 of the study and worker under the secret key, 16 hex chars."""

from __future__ import annotations

import hashlib
import hmac

from server.admin.pseudonym import pseudonymise


def test_pseudonym_is_the_documented_hmac() -> None:
    expected = hmac.new(
        b"k" * 32, b"assistlab.pseudonym\x00study-a\x00WORKER1", hashlib.sha256
    ).hexdigest()[:16]
    assert pseudonymise("k" * 32, "study-a", "WORKER1") == expected


def test_pseudonym_depends_on_key_study_and_worker() -> None:
    base = pseudonymise("secret-one", "study-a", "W1")
    assert len(base) == 16
    assert int(base, 16) >= 0  # hex
    assert pseudonymise("secret-one", "study-a", "W1") == base
    assert pseudonymise("secret-two", "study-a", "W1") != base
    assert pseudonymise("secret-one", "study-b", "W1") != base
    assert pseudonymise("secret-one", "study-a", "W2") != base
    # The separator keeps (study, worker) pairs apart that would concatenate alike.
    assert pseudonymise("s", "ab", "c") != pseudonymise("s", "a", "bc")
