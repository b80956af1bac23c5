"""Which page plays an episode, and the keydown number it was given (docs/protocol.md,
"The input log"): ``episode.press_base`` and ``episode.press_page``.

A ``hello`` from another page than the one that played the episode (a second tab, a
reload) starts the new page's keydown numbers ``PRESS_RESERVE`` past every number
handed out or stored, so that the other page's late keydowns never share a number
with the new page's. Server state, not data: a downgrade drops the two columns (an
episode running across it is then numbered as if no page had played it).

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-24 16:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0011"
down_revision: str | Sequence[str] | None = "0010"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # plain ADD COLUMN: no table rebuild on SQLite, no rewrite on PostgreSQL
    op.add_column(
        "episode", sa.Column("press_base", sa.Integer(), server_default="0", nullable=False)
    )
    op.add_column("episode", sa.Column("press_page", sa.String(length=64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("episode") as batch:
        batch.drop_column("press_page")
        batch.drop_column("press_base")
