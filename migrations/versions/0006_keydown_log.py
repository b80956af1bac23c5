"""The input log, and the page's attention checks.

- ``keydown``: every game key the worker pressed, as the page saw it (sent at once,
  queued, or ignored, and why), numbered per episode (docs/game.md, "Every keydown").
- ``step.press``: the number of the keydown each stored key came from.
- ``event.kind`` gains ``comprehension`` (an answer to the controls check) and ``idle``
  (the "are you still there?" prompt); ``participant.status`` gains ``screened_out``
  (the comprehension check failed its tries).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-17 19:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | Sequence[str] | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

KINDS_0004 = (
    "kind IN ('focus', 'blur', 'reload', 'resize', 'disconnect', 'reconnect', "
    "'visibility', 'error', 'restart', 'exclude', 'superseded', 'unreplayable')"
)
KINDS_0006 = (
    "kind IN ('focus', 'blur', 'reload', 'resize', 'disconnect', 'reconnect', "
    "'visibility', 'error', 'restart', 'exclude', 'superseded', 'unreplayable', "
    "'comprehension', 'idle')"
)
STATUS_0001 = (
    "status IN ('allocated', 'consented', 'started', 'completed', 'submitted', "
    "'returned', 'abandoned', 'approved', 'rejected', 'bonused')"
)
STATUS_0006 = (
    "status IN ('allocated', 'consented', 'started', 'completed', 'submitted', "
    "'returned', 'abandoned', 'approved', 'rejected', 'bonused', 'screened_out')"
)


def upgrade() -> None:
    op.create_table(
        "keydown",
        sa.Column(
            "id",
            sa.BigInteger().with_variant(sa.Integer(), "sqlite"),
            autoincrement=True,
            nullable=False,
        ),
        sa.Column("episode_id", sa.String(length=32), nullable=False),
        sa.Column("n", sa.Integer(), nullable=False),
        sa.Column("key", sa.Integer(), nullable=False),
        sa.Column("repeat", sa.Boolean(), nullable=False),
        sa.Column("outcome", sa.String(length=8), nullable=False),
        sa.Column("reason", sa.String(length=16), nullable=True),
        sa.Column("client_time_ms", sa.Float(), nullable=True),
        sa.Column("received_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint(
            "outcome IN ('sent', 'queued', 'ignored')", name=op.f("ck_keydown_outcome")
        ),
        sa.CheckConstraint(
            "reason IS NULL OR reason IN ('moving', 'offline', 'queue_full', 'repeat', "
            "'trial_over', 'not_started', 'paused', 'stopped')",
            name=op.f("ck_keydown_reason"),
        ),
        sa.ForeignKeyConstraint(
            ["episode_id"],
            ["episode.id"],
            name=op.f("fk_keydown_episode_id_episode"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_keydown")),
        sa.UniqueConstraint("episode_id", "n", name=op.f("uq_keydown_episode_id_n")),
    )
    with op.batch_alter_table("step") as batch:
        batch.add_column(sa.Column("press", sa.Integer(), nullable=True))
    with op.batch_alter_table("event") as batch:
        batch.drop_constraint(op.f("ck_event_kind"), type_="check")
        batch.create_check_constraint(op.f("ck_event_kind"), KINDS_0006)
    with op.batch_alter_table("participant") as batch:
        batch.drop_constraint(op.f("ck_participant_status"), type_="check")
        batch.create_check_constraint(op.f("ck_participant_status"), STATUS_0006)


def downgrade() -> None:
    # Refuse rather than delete what only the new schema holds.
    bind = op.get_bind()
    keydowns = bind.execute(sa.text("SELECT count(*) FROM keydown")).scalar()
    presses = bind.execute(sa.text("SELECT count(*) FROM step WHERE press IS NOT NULL")).scalar()
    events = bind.execute(
        sa.text("SELECT count(*) FROM event WHERE kind IN ('comprehension', 'idle')")
    ).scalar()
    screened = bind.execute(
        sa.text("SELECT count(*) FROM participant WHERE status = 'screened_out'")
    ).scalar()
    if keydowns or presses or events or screened:
        raise RuntimeError(
            f"cannot downgrade below 0006: {keydowns} keydown rows, {presses} steps with a "
            f"press, {events} comprehension or idle events and {screened} screened-out "
            "participants exist; export the data first (revision 0005 has no place for them)"
        )
    with op.batch_alter_table("participant") as batch:
        batch.drop_constraint(op.f("ck_participant_status"), type_="check")
        batch.create_check_constraint(op.f("ck_participant_status"), STATUS_0001)
    with op.batch_alter_table("event") as batch:
        batch.drop_constraint(op.f("ck_event_kind"), type_="check")
        batch.create_check_constraint(op.f("ck_event_kind"), KINDS_0004)
    with op.batch_alter_table("step") as batch:
        batch.drop_column("press")
    op.drop_table("keydown")
