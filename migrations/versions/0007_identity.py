"""Worker identity: one participant row per attempt, resume keys, repeat marks, codes.

- ``participant``'s unique key becomes (study_id, worker_id, assignment_id): a worker
  who joins under a new assignment without the resume key of the first attempt gets a
  row of its own, marked ``repeat_of`` (docs/participants.md, "Joining again");
- ``participant.resume_hash``: SHA-256 of the key the page keeps to prove a re-join;
- ``participant.repeat_of``: the earlier participant such a join could not prove;
- ``participant.completion_code``: the participant's own code at the end.

Worker, assignment and HIT ids stored before this revision are normalised as the join
now normalises them (MTurk: trimmed, upper-case; Prolific: trimmed, lower-case; others
trimmed). Two rows that turn out to be one worker (``repeater1`` and ``REPEATER1``) stay
two attempts, the later marked ``repeat_of`` the earlier; two that turn out to be one
attempt (the same assignment too) stop the upgrade, which names them.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-17 22:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | Sequence[str] | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _normal(platform: str, value: str | None) -> str | None:
    # the same rule as server/study/identity.py, frozen here as this revision applies it
    if value is None:
        return None
    value = value.strip()
    if platform == "mturk":
        return value.upper()
    if platform == "prolific":
        return value.lower()
    return value


def upgrade() -> None:
    bind = op.get_bind()
    rows = bind.execute(
        sa.text(
            "SELECT id, study_id, platform, worker_id, assignment_id, hit_id FROM participant"
            " ORDER BY created_at, id"
        )
    ).all()
    first: dict[tuple[str, str | None], str] = {}
    attempts: dict[tuple[str, str | None, str | None], str] = {}
    updates = []
    for pid, study_id, platform, worker, assignment, hit in rows:
        w, a, h = (_normal(platform, v) for v in (worker, assignment, hit))
        if (study_id, w, a) in attempts:
            raise RuntimeError(
                f"cannot upgrade to 0007: participants {attempts[(study_id, w, a)]} and {pid} "
                f"of study {study_id!r} are the same attempt once ids are normalised; decide "
                "which one stays (or rename one worker id) and upgrade again"
            )
        attempts[(study_id, w, a)] = pid
        # the same worker spelled two ways: the later row is its second attempt
        repeat_of = first.setdefault((study_id, w), pid)
        updates.append(
            {"id": pid, "w": w, "a": a, "h": h, "r": None if repeat_of == pid else repeat_of}
        )
    with op.batch_alter_table("participant") as batch:
        batch.drop_constraint(op.f("uq_participant_study_id_worker_id"), type_="unique")
        batch.add_column(sa.Column("resume_hash", sa.String(length=64), nullable=True))
        batch.add_column(sa.Column("repeat_of", sa.String(length=32), nullable=True))
        batch.add_column(sa.Column("completion_code", sa.String(length=32), nullable=True))
    for row in updates:
        bind.execute(
            sa.text(
                "UPDATE participant SET worker_id = :w, assignment_id = :a, hit_id = :h,"
                " repeat_of = :r WHERE id = :id"
            ),
            row,
        )
    with op.batch_alter_table("participant") as batch:
        batch.create_unique_constraint(
            op.f("uq_participant_study_id_worker_id_assignment_id"),
            ["study_id", "worker_id", "assignment_id"],
        )


def downgrade() -> None:
    bind = op.get_bind()
    repeats = bind.execute(
        sa.text(
            "SELECT count(*) FROM (SELECT study_id, worker_id FROM participant"
            " GROUP BY study_id, worker_id HAVING count(*) > 1) AS twice"
        )
    ).scalar()
    if repeats:
        raise RuntimeError(
            f"cannot downgrade below 0007: {repeats} workers have more than one attempt in a "
            "study (repeat_of), which revision 0006 has no place for; export the data first"
        )
    with op.batch_alter_table("participant") as batch:
        batch.drop_column("completion_code")
        batch.drop_column("repeat_of")
        batch.drop_column("resume_hash")
        batch.drop_constraint(
            op.f("uq_participant_study_id_worker_id_assignment_id"), type_="unique"
        )
        batch.create_unique_constraint(
            op.f("uq_participant_study_id_worker_id"), ["study_id", "worker_id"]
        )
