"""The requester side of a study: posting it on MTurk or Prolific, reconciling the
platform's records with the participant table, approving, rejecting and paying bonuses
through a ledger that never pays twice, and the rehearsal's cost estimate
(docs/requester.md)."""
