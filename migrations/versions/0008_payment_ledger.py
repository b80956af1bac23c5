"""The requester side: the payment ledger and what a study posted on a platform.

- ``payment``: one row per bonus, written ``pending`` with its request token before the
  platform is asked to pay and marked ``paid`` from its answer (docs/requester.md);
- ``posting``: an MTurk HIT or qualification, or a Prolific study, with what it commits
  against the study's spend cap.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-18 00:10:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | Sequence[str] | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "posting",
        sa.Column(
            "id",
            sa.BigInteger().with_variant(sa.Integer(), "sqlite"),
            autoincrement=True,
            nullable=False,
        ),
        sa.Column("study_id", sa.String(length=64), nullable=False),
        sa.Column("platform", sa.String(length=16), nullable=False),
        sa.Column("environment", sa.String(length=8), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("external_id", sa.String(length=64), nullable=True),
        sa.Column("token", sa.String(length=64), nullable=True),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("committed_cents", sa.Integer(), nullable=False),
        sa.Column("details", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("expires_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint(
            "environment IN ('sandbox', 'live')", name=op.f("ck_posting_environment")
        ),
        sa.CheckConstraint(
            "kind IN ('hit', 'qualification', 'study')", name=op.f("ck_posting_kind")
        ),
        sa.CheckConstraint("platform IN ('mturk', 'prolific')", name=op.f("ck_posting_platform")),
        sa.CheckConstraint(
            "status IN ('pending', 'created', 'expired')", name=op.f("ck_posting_status")
        ),
        sa.ForeignKeyConstraint(["study_id"], ["study.id"], name=op.f("fk_posting_study_id_study")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_posting")),
        sa.UniqueConstraint(
            "platform",
            "environment",
            "external_id",
            name=op.f("uq_posting_platform_environment_external_id"),
        ),
        sa.UniqueConstraint("token", name=op.f("uq_posting_token")),
    )
    with op.batch_alter_table("posting", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_posting_study_id_platform_environment"),
            ["study_id", "platform", "environment"],
            unique=False,
        )

    op.create_table(
        "payment",
        sa.Column(
            "id",
            sa.BigInteger().with_variant(sa.Integer(), "sqlite"),
            autoincrement=True,
            nullable=False,
        ),
        sa.Column("study_id", sa.String(length=64), nullable=False),
        sa.Column("participant_id", sa.String(length=32), nullable=False),
        sa.Column("platform", sa.String(length=16), nullable=False),
        sa.Column("environment", sa.String(length=8), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("worker_id", sa.String(length=64), nullable=False),
        sa.Column("assignment_id", sa.String(length=64), nullable=False),
        sa.Column("amount_cents", sa.Integer(), nullable=False),
        sa.Column("fee_cents", sa.Integer(), nullable=False),
        sa.Column("token", sa.String(length=64), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("rule", sa.JSON(), nullable=False),
        sa.Column("external_id", sa.String(length=64), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("sent_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("paid_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint(
            "environment IN ('sandbox', 'live')", name=op.f("ck_payment_environment")
        ),
        sa.CheckConstraint("kind IN ('bonus')", name=op.f("ck_payment_kind")),
        sa.CheckConstraint("platform IN ('mturk', 'prolific')", name=op.f("ck_payment_platform")),
        sa.CheckConstraint(
            "status IN ('pending', 'paid', 'cancelled')", name=op.f("ck_payment_status")
        ),
        sa.CheckConstraint("amount_cents > 0 AND fee_cents >= 0", name=op.f("ck_payment_amount")),
        sa.ForeignKeyConstraint(
            ["participant_id"],
            ["participant.id"],
            name=op.f("fk_payment_participant_id_participant"),
        ),
        sa.ForeignKeyConstraint(["study_id"], ["study.id"], name=op.f("fk_payment_study_id_study")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_payment")),
        sa.UniqueConstraint(
            "participant_id",
            "kind",
            "environment",
            name=op.f("uq_payment_participant_id_kind_environment"),
        ),
        sa.UniqueConstraint("token", name=op.f("uq_payment_token")),
    )
    with op.batch_alter_table("payment", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_payment_study_id_status"), ["study_id", "status"], unique=False
        )


def downgrade() -> None:
    # Refuse rather than forget a payment: a ledger that loses its rows pays twice.
    bind = op.get_bind()
    payments = bind.execute(sa.text("SELECT count(*) FROM payment")).scalar()
    postings = bind.execute(sa.text("SELECT count(*) FROM posting")).scalar()
    if payments or postings:
        raise RuntimeError(
            f"cannot downgrade below 0008: {payments} payment rows and {postings} postings "
            "exist; the ledger is what keeps a bonus from being paid twice (revision 0007 "
            "has no place for it)"
        )
    with op.batch_alter_table("payment", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_payment_study_id_status"))

    op.drop_table("payment")
    with op.batch_alter_table("posting", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_posting_study_id_platform_environment"))

    op.drop_table("posting")
