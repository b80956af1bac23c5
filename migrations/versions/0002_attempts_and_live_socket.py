"""Trial attempts, one live socket per participant, and the kind of a model version.

- ``episode.attempt``: 0 for a trial's first attempt, 1, 2, ... for each restart after a
  reload; the unique key becomes (participant_id, trial_index, attempt).
- ``episode.outcome`` gains ``restarted`` (an attempt replaced by a new one).
- ``participant.live_socket``: the id of the participant's current game socket; a key
  from an older one is refused with close code 4409. ``participant.socket_claims``
  counts (and so orders) the claims.
- ``event.kind`` gains ``restart``, ``exclude`` and ``superseded``.
- ``model_version.kind``: ``prior`` (p_me alone, refit on direct teleoperation) or
  ``learned`` (p_kl); existing versions are priors.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-12 18:40:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

OUTCOMES_0001 = "outcome IN ('running', 'reached', 'step_limit', 'abandoned', 'excluded')"
OUTCOMES_0002 = (
    "outcome IN ('running', 'reached', 'step_limit', 'restarted', 'abandoned', 'excluded')"
)
KINDS_0001 = (
    "kind IN ('focus', 'blur', 'reload', 'resize', 'disconnect', 'reconnect', "
    "'visibility', 'error')"
)
KINDS_0002 = (
    "kind IN ('focus', 'blur', 'reload', 'resize', 'disconnect', 'reconnect', "
    "'visibility', 'error', 'restart', 'exclude', 'superseded')"
)


def upgrade() -> None:
    with op.batch_alter_table("model_version") as batch:
        batch.add_column(
            sa.Column("kind", sa.String(length=16), server_default="prior", nullable=False)
        )
        batch.create_check_constraint(op.f("ck_model_version_kind"), "kind IN ('prior', 'learned')")
    with op.batch_alter_table("participant") as batch:
        batch.add_column(sa.Column("live_socket", sa.String(length=32), nullable=True))
        batch.add_column(
            sa.Column("socket_claims", sa.Integer(), server_default="0", nullable=False)
        )
    with op.batch_alter_table("episode") as batch:
        batch.add_column(sa.Column("attempt", sa.Integer(), server_default="0", nullable=False))
        batch.drop_constraint(op.f("uq_episode_participant_id_trial_index"), type_="unique")
        batch.create_unique_constraint(
            op.f("uq_episode_participant_id_trial_index_attempt"),
            ["participant_id", "trial_index", "attempt"],
        )
        batch.drop_constraint(op.f("ck_episode_outcome"), type_="check")
        batch.create_check_constraint(op.f("ck_episode_outcome"), OUTCOMES_0002)
    with op.batch_alter_table("event") as batch:
        batch.drop_constraint(op.f("ck_event_kind"), type_="check")
        batch.create_check_constraint(op.f("ck_event_kind"), KINDS_0002)


def downgrade() -> None:
    # Rows only the new schema allows would break the old constraints. Deleting them
    # would lose data, so the downgrade refuses and says what is in the way.
    bind = op.get_bind()
    attempts = bind.execute(sa.text("SELECT count(*) FROM episode WHERE attempt > 0")).scalar()
    restarted = bind.execute(
        sa.text("SELECT count(*) FROM episode WHERE outcome = 'restarted'")
    ).scalar()
    events = bind.execute(
        sa.text("SELECT count(*) FROM event WHERE kind IN ('restart', 'exclude', 'superseded')")
    ).scalar()
    # A refit prior (kind 'prior', version > 0) would pass for a learned model under 0001,
    # whose learned trials take the newest version.
    refits = bind.execute(
        sa.text("SELECT count(*) FROM model_version WHERE kind = 'prior' AND version > 0")
    ).scalar()
    if attempts or restarted or events or refits:
        raise RuntimeError(
            f"cannot downgrade below 0002: {attempts} restarted-trial attempts, {restarted} "
            f"restarted episodes, {events} restart/exclude/superseded events and {refits} "
            "refit prior model versions exist; export the data first (revision 0001 has no "
            "place for them)"
        )
    with op.batch_alter_table("event") as batch:
        batch.drop_constraint(op.f("ck_event_kind"), type_="check")
        batch.create_check_constraint(op.f("ck_event_kind"), KINDS_0001)
    with op.batch_alter_table("episode") as batch:
        batch.drop_constraint(op.f("ck_episode_outcome"), type_="check")
        batch.create_check_constraint(op.f("ck_episode_outcome"), OUTCOMES_0001)
        batch.drop_constraint(op.f("uq_episode_participant_id_trial_index_attempt"), type_="unique")
        batch.create_unique_constraint(
            op.f("uq_episode_participant_id_trial_index"), ["participant_id", "trial_index"]
        )
        batch.drop_column("attempt")
    with op.batch_alter_table("participant") as batch:
        batch.drop_column("socket_claims")
        batch.drop_column("live_socket")
    with op.batch_alter_table("model_version") as batch:
        batch.drop_constraint(op.f("ck_model_version_kind"), type_="check")
        batch.drop_column("kind")
