"""How assistance treated a worker who types ahead, recorded with every episode
(docs/data.md, "What the worker saw"; the study options ``typed_ahead`` and
``reaction_ms``).

- ``episode.typed_ahead``: ``apply``, ``hold`` or ``price``; NULL for episodes played
  before this revision, which applied every key as it came (``apply``).
- ``episode.reaction_ms``: the reaction time the policy assumed.

A running episode replays with the policy it started with, whatever the study file says
later.

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-24 16:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | Sequence[str] | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("episode", sa.Column("typed_ahead", sa.String(8), nullable=True))
    op.add_column("episode", sa.Column("reaction_ms", sa.Float(), nullable=True))


def downgrade() -> None:
    bind = op.get_bind()
    n = bind.execute(
        sa.text(
            "SELECT count(*) FROM episode WHERE typed_ahead IS NOT NULL AND typed_ahead <> 'apply'"
        )
    ).scalar()
    if n:
        raise RuntimeError(
            f"cannot downgrade below 0010: {n} episodes were played with typed_ahead other "
            "than 'apply', which revision 0009 cannot record; export the data first"
        )
    with op.batch_alter_table("episode") as batch:
        batch.drop_column("reaction_ms")
        batch.drop_column("typed_ahead")
