"""The study's requester side on Amazon Mechanical Turk, through boto3 (docs/requester.md):
:mod:`.client` (the boto3 client and its errors), :mod:`.records` (the study's MTurk rows
and the plan every operation makes), :mod:`.posting` (HITs and the study's
qualification), :mod:`.reconcile`, :mod:`.review` (approve, reject), :mod:`.bonus`, and
:mod:`.operations` (:class:`~server.requester.mturk.operations.Mturk`, all of them on one
object). The review rules are :mod:`server.requester.review_rules`, shared with Prolific."""
