"""The display of a step that its next key could not carry (docs/protocol.md, "What was on
the screen"): ``step.prev_shown_late_ms`` and ``step.prev_rtt_late_ms``.

A page that draws planned steps sends a key as it is pressed, often before the step
before it has finished drawing or come back, so the key frame cannot say when that step
was drawn (``prev_shown_ms``) nor its round trip (``prev_rtt_ms``). The page's input log
says it afterwards (the ``inputs`` frame's ``drawn``), and it is stored on the same row
in these columns, apart from what the key said when it came: the live episode never saw
them, and a rebuilt one must not. NULL where the key said it, or nothing did.

Revision ID: 0013
Revises: 0012
Create Date: 2026-12-24 20:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0013"
down_revision: str | Sequence[str] | None = "0012"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("step") as batch:
        batch.add_column(sa.Column("prev_shown_late_ms", sa.Float(), nullable=True))
        batch.add_column(sa.Column("prev_rtt_late_ms", sa.Float(), nullable=True))


def downgrade() -> None:
    bind = op.get_bind()
    n = bind.execute(
        sa.text("SELECT count(*) FROM step WHERE prev_shown_late_ms IS NOT NULL")
    ).scalar()
    if n:
        raise RuntimeError(
            f"cannot downgrade below 0013: {n} steps have a display their key could not "
            "carry, which revision 0012 cannot record; export the data first"
        )
    with op.batch_alter_table("step") as batch:
        batch.drop_column("prev_rtt_late_ms")
        batch.drop_column("prev_shown_late_ms")
