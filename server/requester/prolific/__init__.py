"""The study's requester side on Prolific, over its REST API (docs/prolific.md):
:mod:`.client` (the API client), :mod:`.records` (the study's Prolific rows),
:mod:`.posting` (create-study, list), :mod:`.reconcile`, :mod:`.review` (approve,
reject) and :mod:`.bonus`. Each command plans (no request, no write), then acts, behind
the same ledger as the MTurk side (:mod:`server.requester.ledger`) and the same review
rules (:mod:`server.requester.review_rules`). No argparse here; ``prolific_cli`` prints
and asks.

Every database change is committed before the request that depends on it, and no
transaction stays open across a request (on SQLite a writer's transaction holds the
write lock the running game needs)."""
