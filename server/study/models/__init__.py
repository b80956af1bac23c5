"""SQLAlchemy models of the study database: one table per noun, names singular, declared
on one :class:`~server.study.models.base.Base` by domain: :mod:`.study` (the study, its
participants, episodes, steps, keydowns, events, survey answers), :mod:`.training`
(model versions, the trainer's runs and lease), :mod:`.admin` (API tokens, researchers,
console sessions, sign-in attempts) and :mod:`.payment` (the payment ledger, postings).
Import a model from its domain module (``from server.study.models.study import
Episode``); this package re-exports none of them.

Importing any of those modules runs this file first, and it imports every domain module,
in the order ``docs/data.md`` lists the tables: so ``Base.metadata`` always holds every
table (Alembic's ``migrations/env.py``, the codebook and the export read it whole), in
the same order in every process (the codebook's default order, checked against
docs/data.md by ``tests/admin/test_codebook.py``).

Every schema change goes through a migration in ``migrations/versions``; a test
(``tests/study/test_migrations.py``) fails when models and migrations disagree.
Queries do not live here: they belong in the repository module.

Every column says what it means in ``doc`` and, where it has one, its unit in
``info["unit"]`` (Python-side only: neither reaches the DDL). They are the one source of
the data dictionary: the export's codebook (``server/admin/codebook.py``) and the column
tables of ``docs/data.md`` are generated from them (a test keeps the two equal).
"""

# The order of these imports is the order of the tables in the metadata: keep it.
# isort: off
from . import study, training, admin, payment

# isort: on

__all__ = ["admin", "payment", "study", "training"]
