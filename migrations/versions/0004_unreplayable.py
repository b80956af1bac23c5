"""Episodes whose stored keys no longer replay.

- ``episode.outcome`` gains ``unreplayable``: a running episode whose stored keys no longer
  replay to their stored states (the engine or a map changed under a running study); a
  ``hello`` ends it so that the participant moves on (docs/protocol.md).
- ``event.kind`` gains ``unreplayable`` (its payload says why).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-17 01:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

OUTCOMES_0002 = (
    "outcome IN ('running', 'reached', 'step_limit', 'restarted', 'abandoned', 'excluded')"
)
OUTCOMES_0004 = (
    "outcome IN ('running', 'reached', 'step_limit', 'restarted', 'abandoned', 'excluded', "
    "'unreplayable')"
)
KINDS_0002 = (
    "kind IN ('focus', 'blur', 'reload', 'resize', 'disconnect', 'reconnect', "
    "'visibility', 'error', 'restart', 'exclude', 'superseded')"
)
KINDS_0004 = (
    "kind IN ('focus', 'blur', 'reload', 'resize', 'disconnect', 'reconnect', "
    "'visibility', 'error', 'restart', 'exclude', 'superseded', 'unreplayable')"
)


def upgrade() -> None:
    with op.batch_alter_table("episode") as batch:
        batch.drop_constraint(op.f("ck_episode_outcome"), type_="check")
        batch.create_check_constraint(op.f("ck_episode_outcome"), OUTCOMES_0004)
    with op.batch_alter_table("event") as batch:
        batch.drop_constraint(op.f("ck_event_kind"), type_="check")
        batch.create_check_constraint(op.f("ck_event_kind"), KINDS_0004)


def downgrade() -> None:
    # Refuse rather than delete what only the new schema allows.
    bind = op.get_bind()
    episodes = bind.execute(
        sa.text("SELECT count(*) FROM episode WHERE outcome = 'unreplayable'")
    ).scalar()
    events = bind.execute(
        sa.text("SELECT count(*) FROM event WHERE kind = 'unreplayable'")
    ).scalar()
    if episodes or events:
        raise RuntimeError(
            f"cannot downgrade below 0004: {episodes} unreplayable episodes and {events} "
            "unreplayable events exist; export the data first (revision 0003 has no place "
            "for them)"
        )
    with op.batch_alter_table("event") as batch:
        batch.drop_constraint(op.f("ck_event_kind"), type_="check")
        batch.create_check_constraint(op.f("ck_event_kind"), KINDS_0002)
    with op.batch_alter_table("episode") as batch:
        batch.drop_constraint(op.f("ck_episode_outcome"), type_="check")
        batch.create_check_constraint(op.f("ck_episode_outcome"), OUTCOMES_0002)
