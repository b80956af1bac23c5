"""The trainer's tables: the fitted user models of a study (version 0 is the prior), the
trainer's runs and its lease (docs/trainer.md)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    CheckConstraint,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
)
from sqlalchemy.orm import Mapped, mapped_column

from .base import BIG_ID, Base, UTCDateTime, in_values, utcnow

__all__ = [
    "MODEL_KINDS",
    "MODEL_STATUSES",
    "TRAINER_RUN_STATUSES",
    "TRAINER_TRIGGERS",
    "ModelVersion",
    "TrainerLease",
    "TrainerRun",
]

# ``prior``: p_me alone (theta = 0), fit on direct teleoperation; ``learned``: p_kl, the
# prior tilted by a fitted theta (the retraining job).
MODEL_KINDS = ("prior", "learned")
# ``accepted``: may serve (the newest accepted version of a kind is the active one);
# ``rejected``: the trainer's acceptance rule refused it (kept, with its reason, to audit).
MODEL_STATUSES = ("accepted", "rejected")
# Why a trainer run started, and how it ended (docs/trainer.md).
TRAINER_TRIGGERS = ("episodes", "minutes", "manual")
TRAINER_RUN_STATUSES = ("requested", "running", "accepted", "rejected", "failed", "skipped")


class ModelVersion(Base):
    """A fitted user model of one study; version 0 is the prior.

    The key is (study_id, version): each study numbers its own versions from 0.
    """

    __tablename__ = "model_version"
    __table_args__ = (
        CheckConstraint(in_values("kind", MODEL_KINDS), name="kind"),
        CheckConstraint(in_values("status", MODEL_STATUSES), name="status"),
    )

    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"), primary_key=True, doc="the study")
    version: Mapped[int] = mapped_column(
        Integer, primary_key=True, autoincrement=False, doc="0, 1, 2, ... per study"
    )
    kind: Mapped[str] = mapped_column(
        String(16),
        default="prior",
        server_default="prior",
        doc="`prior`: p_me alone (theta = 0), version 0 or a refit on direct data "
        "(`assistlab models fit-prior`); `learned`: p_kl, the prior tilted by a fitted theta",
    )
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when the version was stored"
    )
    features: Mapped[list[str]] = mapped_column(  # feature names, in theta's order
        JSON,
        doc="a list: the feature names, in the order of `theta` (docs/engine.md): the "
        "study file's `features`, expanded, as version 0 recorded them when the study first "
        "started; every later version has version 0's (docs/study-config.md)",
    )
    memory: Mapped[int] = mapped_column(
        Integer, doc="how many past steps the features see (k)", info={"unit": "steps"}
    )
    theta: Mapped[list[float]] = mapped_column(  # theta[k] weights features[k]
        JSON, doc="a list: the learned weights; `theta[k]` weights `features[k]`"
    )
    lambda_: Mapped[float] = mapped_column(
        "lambda_reg", Float, doc="the regularisation the fit chose (ALGORITHMS.md section 5)"
    )
    prior: Mapped[dict[str, float]] = mapped_column(  # beta, w_time, w_input
        JSON, doc="an object: the prior's `beta`, `w_time`, `w_input`"
    )
    n_steps: Mapped[int] = mapped_column(  # training steps the fit saw
        Integer, doc="training steps the fit saw (0 for version 0)", info={"unit": "steps"}
    )
    heldout_nll: Mapped[float | None] = mapped_column(
        Float,
        doc="held-out negative log-likelihood per step of the fit",
        info={"unit": "nats per step"},
    )
    note: Mapped[str | None] = mapped_column(Text, doc="free text (how the version was made)")
    # --- the trainer's audit trail (migration 0003; NULL for versions made before it) ---
    status: Mapped[str] = mapped_column(
        String(16),
        default="accepted",
        server_default="accepted",
        doc="`accepted` (may serve: the newest accepted version of a kind is the active "
        "one) or `rejected` (the trainer's acceptance rule refused it; kept to audit)",
    )
    reason: Mapped[str | None] = mapped_column(  # why accepted or rejected
        Text, doc="why the trainer accepted or rejected it (the rule and the two NLLs)"
    )
    parent_version: Mapped[int | None] = mapped_column(  # the active one at the fit
        Integer, doc="the version that was active for the condition when this one was fit"
    )
    dagger_round: Mapped[int | None] = mapped_column(  # the round it starts
        Integer,
        doc="the DAgger round this version starts (1, 2, ... for accepted learned "
        "versions; 0 for priors, version 0 included; NULL when rejected)",
    )
    n_episodes: Mapped[int] = mapped_column(
        Integer,
        default=0,
        server_default="0",
        doc="training episodes the fit saw",
        info={"unit": "episodes"},
    )
    train_nll: Mapped[float | None] = mapped_column(
        Float,
        doc="mean negative log-likelihood per step on the training steps",
        info={"unit": "nats per step"},
    )
    heldout_nll_active: Mapped[float | None] = mapped_column(
        Float,
        doc="NLL per step of the newest round's steps under the version active at the "
        "fit; `heldout_nll` is the same steps under this version, held out by "
        "participant folds. The newest round: the learned episodes that ended after the "
        "active version's fit began to read (`trainer_run.data_read_at`), which it never "
        "saw; before the first learned version, all of them",
        info={"unit": "nats per step"},
    )
    heldout_steps: Mapped[int | None] = mapped_column(
        Integer,
        doc="steps of the newest round both NLLs were computed on",
        info={"unit": "steps"},
    )
    fit_seconds: Mapped[float | None] = mapped_column(
        Float,
        doc="wall-clock time of the fit (reading the data excluded)",
        info={"unit": "seconds"},
    )
    code_version: Mapped[str | None] = mapped_column(
        String(64), doc="the assistlab version (and git commit, when known) that made it"
    )
    metrics: Mapped[dict[str, Any] | None] = mapped_column(
        JSON,
        doc="an object: the fit's details (held-out NLL per lambda, rows, steps per map, "
        "the prior refit)",
    )
    activated_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(),
        doc="when it was stored as accepted, the same instant as `created_at` (the "
        "hot-swap delay starts here); NULL when rejected",
    )


class TrainerRun(Base):
    """One attempt of the trainer at a DAgger iteration (docs/trainer.md): requested,
    running, then accepted / rejected (a version was stored), failed or skipped."""

    __tablename__ = "trainer_run"
    __table_args__ = (
        CheckConstraint(in_values("trigger", TRAINER_TRIGGERS), name="trigger"),
        CheckConstraint(in_values("status", TRAINER_RUN_STATUSES), name="status"),
        Index(None, "study_id", "status"),
    )

    id: Mapped[int] = mapped_column(BIG_ID, primary_key=True, autoincrement=True, doc="row id")
    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"), doc="the study")
    trigger: Mapped[str] = mapped_column(
        String(16),
        doc="`episodes` (`every_episodes` were reached), `minutes` (`every_minutes` "
        "passed), `manual` (`POST /admin/api/train` or the console)",
    )
    status: Mapped[str] = mapped_column(
        String(16),
        default="requested",
        doc="`requested` (a manual request waiting), `running`, `accepted`, `rejected` (a "
        "version was stored either way), `failed` (an error or a trainer that died: see "
        "`reason`), `skipped` (too little data)",
    )
    requested_by: Mapped[str | None] = mapped_column(
        String(128), doc="the token or researcher that asked (manual runs)"
    )
    holder: Mapped[str | None] = mapped_column(  # host:pid of the trainer
        String(128), doc="`host:pid` of the trainer process that ran it"
    )
    requested_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when it was asked for (or became due)"
    )
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), doc="when the fit started")
    data_read_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(),
        doc="when the fit began to read its snapshot of the study: episodes that ended "
        "later are not in its data (the next fit counts and scores them as new)",
    )
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), doc="when it ended")
    model_version: Mapped[int | None] = mapped_column(  # the learned version stored
        Integer, doc="the learned version it stored"
    )
    prior_version: Mapped[int | None] = mapped_column(  # the prior version stored
        Integer, doc="the prior version it stored (when the prior was refit)"
    )
    n_steps: Mapped[int | None] = mapped_column(
        Integer, doc="learned training steps", info={"unit": "steps"}
    )
    n_episodes: Mapped[int | None] = mapped_column(
        Integer, doc="learned training episodes", info={"unit": "episodes"}
    )
    fit_seconds: Mapped[float | None] = mapped_column(
        Float, doc="wall-clock time of the fit", info={"unit": "seconds"}
    )
    reason: Mapped[str | None] = mapped_column(
        Text, doc="why it was accepted, rejected, skipped or failed"
    )
    log: Mapped[str | None] = mapped_column(Text, doc="the trainer's log lines of this run")


class TrainerLease(Base):
    """Who may fit now: one row per study. A trainer takes it when it is free or expired
    and renews it while it fits; a killed trainer's lease frees itself at ``expires_at``."""

    __tablename__ = "trainer_lease"

    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"), primary_key=True, doc="the study")
    holder: Mapped[str | None] = mapped_column(
        String(128), doc="`host:pid` of the trainer holding it (NULL: free)"
    )
    run_id: Mapped[int | None] = mapped_column(
        BigInteger().with_variant(Integer(), "sqlite"), doc="the `trainer_run` it is fitting"
    )
    acquired_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), doc="when it was taken")
    expires_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="when it frees itself unless renewed"
    )
