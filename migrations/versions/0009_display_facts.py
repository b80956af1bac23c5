"""What the worker saw: the display facts of every key (docs/data.md, "What the worker saw").

- ``step.seen``, ``step.queued``, ``step.prev_shown_ms``, ``step.prev_rtt_ms``: the last
  step drawn when the key was pressed, the keys waiting behind it on the page, when the
  previous step's result was drawn and the previous key's round trip (from the key frame);
- ``keydown.seen``: the last step drawn when a key went down (from the input log);
- ``episode.final_shown_ms``, ``episode.final_rtt_ms``: the same for the episode's last
  step, which no later key can carry (from the input log's ``shown``).

Every column is nullable: NULL is unknown (old rows, the bundled bots).

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-24 15:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | Sequence[str] | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

STEP_COLUMNS = (
    ("seen", sa.Integer),
    ("queued", sa.Integer),
    ("prev_shown_ms", sa.Float),
    ("prev_rtt_ms", sa.Float),
)
EPISODE_COLUMNS = (("final_shown_ms", sa.Float), ("final_rtt_ms", sa.Float))


def upgrade() -> None:
    # plain ADD COLUMN of nullable columns: no table rebuild on SQLite, no rewrite on
    # PostgreSQL (a study's step table may hold millions of rows)
    for name, kind in STEP_COLUMNS:
        op.add_column("step", sa.Column(name, kind(), nullable=True))
    op.add_column("keydown", sa.Column("seen", sa.Integer(), nullable=True))
    for name, kind in EPISODE_COLUMNS:
        op.add_column("episode", sa.Column(name, kind(), nullable=True))


def downgrade() -> None:
    # Refuse rather than delete what only the new schema holds.
    bind = op.get_bind()
    step_known = " OR ".join(f"{name} IS NOT NULL" for name, _ in STEP_COLUMNS)
    episode_known = " OR ".join(f"{name} IS NOT NULL" for name, _ in EPISODE_COLUMNS)
    steps = bind.execute(sa.text(f"SELECT count(*) FROM step WHERE {step_known}")).scalar()
    keydowns = bind.execute(sa.text("SELECT count(*) FROM keydown WHERE seen IS NOT NULL")).scalar()
    episodes = bind.execute(sa.text(f"SELECT count(*) FROM episode WHERE {episode_known}")).scalar()
    if steps or keydowns or episodes:
        raise RuntimeError(
            f"cannot downgrade below 0009: {steps} steps, {keydowns} keydowns and {episodes} "
            "episodes hold display facts; export the data first (revision 0008 has no place "
            "for them)"
        )
    with op.batch_alter_table("episode") as batch:
        for name, _ in reversed(EPISODE_COLUMNS):
            batch.drop_column(name)
    with op.batch_alter_table("keydown") as batch:
        batch.drop_column("seen")
    with op.batch_alter_table("step") as batch:
        for name, _ in reversed(STEP_COLUMNS):
            batch.drop_column(name)
