"""The live DAgger trainer and the researcher's admin side.

- ``model_version`` gains the trainer's audit trail: ``status`` (``accepted`` or
  ``rejected``; existing versions are accepted), ``reason``, ``parent_version``,
  ``dagger_round``, ``n_episodes``, ``train_nll``, ``heldout_nll_active``,
  ``heldout_steps``, ``fit_seconds``, ``code_version``, ``metrics`` and
  ``activated_at``.
- ``trainer_run``: every fit the trainer tried, with its trigger, outcome and log.
- ``trainer_lease``: one row per study; who may fit now (one fit at a time across
  processes).
- ``api_token``, ``researcher``, ``admin_session``, ``login_attempt``: bearer tokens of
  the admin API and the console's accounts, sessions and sign-in rate limit.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15 08:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

UTC_DATETIME = sa.DateTime(timezone=True)
BIG_ID = sa.BigInteger().with_variant(sa.Integer(), "sqlite")
MODEL_COLUMNS = (
    ("status", sa.String(length=16), {"server_default": "accepted", "nullable": False}),
    ("reason", sa.Text(), {}),
    ("parent_version", sa.Integer(), {}),
    ("dagger_round", sa.Integer(), {}),
    ("n_episodes", sa.Integer(), {"server_default": "0", "nullable": False}),
    ("train_nll", sa.Float(), {}),
    ("heldout_nll_active", sa.Float(), {}),
    ("heldout_steps", sa.Integer(), {}),
    ("fit_seconds", sa.Float(), {}),
    ("code_version", sa.String(length=64), {}),
    ("metrics", sa.JSON(), {}),
    ("activated_at", UTC_DATETIME, {}),
)


def upgrade() -> None:
    with op.batch_alter_table("model_version") as batch:
        for name, type_, options in MODEL_COLUMNS:
            batch.add_column(
                sa.Column(
                    name,
                    type_,
                    nullable=options.get("nullable", True),
                    server_default=options.get("server_default"),
                )
            )
        batch.create_check_constraint(
            op.f("ck_model_version_status"), "status IN ('accepted', 'rejected')"
        )
    op.create_table(
        "trainer_run",
        sa.Column("id", BIG_ID, autoincrement=True, nullable=False),
        sa.Column("study_id", sa.String(length=64), nullable=False),
        sa.Column("trigger", sa.String(length=16), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("requested_by", sa.String(length=128), nullable=True),
        sa.Column("holder", sa.String(length=128), nullable=True),
        sa.Column("requested_at", UTC_DATETIME, nullable=False),
        sa.Column("started_at", UTC_DATETIME, nullable=True),
        sa.Column("data_read_at", UTC_DATETIME, nullable=True),
        sa.Column("ended_at", UTC_DATETIME, nullable=True),
        sa.Column("model_version", sa.Integer(), nullable=True),
        sa.Column("prior_version", sa.Integer(), nullable=True),
        sa.Column("n_steps", sa.Integer(), nullable=True),
        sa.Column("n_episodes", sa.Integer(), nullable=True),
        sa.Column("fit_seconds", sa.Float(), nullable=True),
        sa.Column("reason", sa.Text(), nullable=True),
        sa.Column("log", sa.Text(), nullable=True),
        sa.CheckConstraint(
            "trigger IN ('episodes', 'minutes', 'manual')", name=op.f("ck_trainer_run_trigger")
        ),
        sa.CheckConstraint(
            "status IN ('requested', 'running', 'accepted', 'rejected', 'failed', 'skipped')",
            name=op.f("ck_trainer_run_status"),
        ),
        sa.ForeignKeyConstraint(
            ["study_id"], ["study.id"], name=op.f("fk_trainer_run_study_id_study")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_trainer_run")),
    )
    op.create_index(op.f("ix_trainer_run_study_id_status"), "trainer_run", ["study_id", "status"])
    op.create_table(
        "trainer_lease",
        sa.Column("study_id", sa.String(length=64), nullable=False),
        sa.Column("holder", sa.String(length=128), nullable=True),
        sa.Column("run_id", BIG_ID, nullable=True),
        sa.Column("acquired_at", UTC_DATETIME, nullable=True),
        sa.Column("expires_at", UTC_DATETIME, nullable=True),
        sa.ForeignKeyConstraint(
            ["study_id"], ["study.id"], name=op.f("fk_trainer_lease_study_id_study")
        ),
        sa.PrimaryKeyConstraint("study_id", name=op.f("pk_trainer_lease")),
    )
    op.create_table(
        "api_token",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("scope", sa.String(length=8), nullable=False),
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("prefix", sa.String(length=16), nullable=False),
        sa.Column("created_at", UTC_DATETIME, nullable=False),
        sa.Column("last_used_at", UTC_DATETIME, nullable=True),
        sa.Column("revoked_at", UTC_DATETIME, nullable=True),
        sa.CheckConstraint("scope IN ('read', 'write')", name=op.f("ck_api_token_scope")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_api_token")),
        sa.UniqueConstraint("token_hash", name=op.f("uq_api_token_token_hash")),
    )
    op.create_table(
        "researcher",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("username", sa.String(length=64), nullable=False),
        sa.Column("password_hash", sa.String(length=255), nullable=False),
        sa.Column("scope", sa.String(length=8), server_default="write", nullable=False),
        sa.Column("created_at", UTC_DATETIME, nullable=False),
        sa.Column("last_login_at", UTC_DATETIME, nullable=True),
        sa.Column("disabled_at", UTC_DATETIME, nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_researcher")),
        sa.UniqueConstraint("username", name=op.f("uq_researcher_username")),
    )
    op.create_table(
        "admin_session",
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("researcher_id", sa.Integer(), nullable=False),
        sa.Column("csrf_token", sa.String(length=64), nullable=False),
        sa.Column("created_at", UTC_DATETIME, nullable=False),
        sa.Column("expires_at", UTC_DATETIME, nullable=False),
        sa.ForeignKeyConstraint(
            ["researcher_id"],
            ["researcher.id"],
            name=op.f("fk_admin_session_researcher_id_researcher"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("token_hash", name=op.f("pk_admin_session")),
    )
    op.create_table(
        "login_attempt",
        sa.Column("id", BIG_ID, autoincrement=True, nullable=False),
        sa.Column("username", sa.String(length=64), nullable=False),
        sa.Column("address", sa.String(length=64), nullable=False),
        sa.Column("succeeded", sa.Boolean(), nullable=False),
        sa.Column("created_at", UTC_DATETIME, nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_login_attempt")),
    )
    op.create_index(
        op.f("ix_login_attempt_username_created_at"), "login_attempt", ["username", "created_at"]
    )
    op.create_index(
        op.f("ix_login_attempt_address_created_at"), "login_attempt", ["address", "created_at"]
    )


LOSSY = (
    ("trainer_run", "SELECT count(*) FROM trainer_run"),
    ("api_token", "SELECT count(*) FROM api_token"),
    ("researcher", "SELECT count(*) FROM researcher"),
    ("rejected model versions", "SELECT count(*) FROM model_version WHERE status = 'rejected'"),
)


def downgrade() -> None:
    # Refuse rather than lose the audit trail (or turn a rejected version into one that
    # 0002's code would serve).
    conn = op.get_bind()
    found = [(what, int(conn.execute(sa.text(q)).scalar() or 0)) for what, q in LOSSY]
    found = [(what, n) for what, n in found if n]
    if found:
        rows = ", ".join(f"{n} {what}" for what, n in found)
        raise RuntimeError(
            f"cannot downgrade below 0003: {rows} would be lost; export them and delete them first"
        )
    for table in (
        "login_attempt",
        "admin_session",
        "researcher",
        "api_token",
        "trainer_lease",
        "trainer_run",
    ):
        op.drop_table(table)
    with op.batch_alter_table("model_version") as batch:
        batch.drop_constraint(op.f("ck_model_version_status"), type_="check")
        for name, _type, _options in reversed(MODEL_COLUMNS):
            batch.drop_column(name)
