"""``assistlab mturk``'s operations on one object: :class:`Mturk` is the study's HITs
(:mod:`.posting`), reconcile (:mod:`.reconcile`), approve and reject (:mod:`.review`)
and bonuses (:mod:`.bonus`) in one environment, over one boto3 client
(:mod:`.client`)."""

from __future__ import annotations

from server.requester.mturk.bonus import MturkBonus
from server.requester.mturk.posting import MturkPosting
from server.requester.mturk.review import MturkReview

__all__ = ["Mturk"]


class Mturk(MturkPosting, MturkReview, MturkBonus):
    """The study's MTurk operations in one environment (``sandbox`` or ``live``):
    ``Mturk(client, sessions, study, environment, extra_hits=..., now=...)``."""
