"""The live DAgger loop (docs/trainer.md): the trainer that fits new user models on the
study's own database, and the hot swap that makes app processes serve them.

No web code here: the admin API and the CLI call these functions.
"""
