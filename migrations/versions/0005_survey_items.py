"""The survey items each participant was asked.

- ``participant.survey_items``: the ids of the items asked, in order, stored with the
  answers. A survey item may now be asked only under some conditions (``conditions`` in
  the study file), so the answers alone no longer say which items were put to whom.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-17 17:10:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | Sequence[str] | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("participant") as batch:
        batch.add_column(sa.Column("survey_items", sa.JSON(), nullable=True))


def downgrade() -> None:
    # Refuse rather than forget which items were asked of whom.
    asked = (
        op.get_bind()
        .execute(sa.text("SELECT count(*) FROM participant WHERE survey_items IS NOT NULL"))
        .scalar()
    )
    if asked:
        raise RuntimeError(
            f"cannot downgrade below 0005: {asked} participants have stored survey_items "
            "(which survey items they were asked); export the data first, then set "
            "participant.survey_items to NULL to downgrade anyway"
        )
    with op.batch_alter_table("participant") as batch:
        batch.drop_column("survey_items")
