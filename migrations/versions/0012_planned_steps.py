"""Whether an episode was played with planned steps (docs/protocol.md, "Planned steps";
the study option ``planned_steps``): ``episode.planned_steps``.

With planned steps the server makes the assistant's choice after each next key ahead,
sends it to the page, and applies the key with it; an episode replays (after a
reconnect, on another process) the way it started, whatever the study file says later.
NULL for episodes played before this revision: without planned steps.

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-24 18:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0012"
down_revision: str | Sequence[str] | None = "0011"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("episode", sa.Column("planned_steps", sa.Boolean(), nullable=True))


def downgrade() -> None:
    bind = op.get_bind()
    n = bind.execute(
        sa.text("SELECT count(*) FROM episode WHERE planned_steps IS NOT NULL AND planned_steps")
    ).scalar()
    if n:
        raise RuntimeError(
            f"cannot downgrade below 0012: {n} episodes were played with planned steps, "
            "which revision 0011 cannot record; export the data first"
        )
    with op.batch_alter_table("episode") as batch:
        batch.drop_column("planned_steps")
