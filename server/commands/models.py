"""``assistlab models``: the study's model versions, and the prior refit on its direct
teleoperation (docs/cli.md)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from server.commands.options import (
    Parser,
    database_url_option,
    positive,
    study_database,
    study_option,
)

__all__ = ["add_parser", "run"]


def add_parser(sub: Any) -> Parser:
    p: Parser = sub.add_parser(
        "models",
        help="the study's user models: list them, refit the prior on direct data",
        description="List the study's model versions, or refit the prior p_me on the "
        "study's direct-teleoperation data (practice rounds and direct trials) and store "
        "it as the next version; new episodes use it at once (docs/cli.md).",
    )
    p.add_argument(
        "action",
        choices=("list", "fit-prior"),
        help="list: print every version; fit-prior: fit p_me and store it",
    )
    database_url_option(p)
    study_option(p)
    p.add_argument(
        "--min-steps",
        type=positive("--min-steps"),
        default=200,
        help="fit-prior: store nothing with fewer direct steps than this (default: 200)",
    )
    p.add_argument(
        "--include-bots",
        action="store_true",
        help="fit-prior: count participants of platform 'bot' too (default: left out)",
    )
    return p


def run(args: argparse.Namespace, parser: Parser) -> int:
    from server.db import Database
    from server.study.prior import fit_prior
    from server.study.repository import Repository

    settings, study = study_database(args, parser)
    db = Database(settings.database_url)
    try:  # the app's units of work: fit-prior writes one, the listing only reads
        with db.write() if args.action == "fit-prior" else db.read() as session:
            repo = Repository(session)
            out: dict[str, Any]
            if args.action == "fit-prior":
                fit = fit_prior(
                    session, study, min_steps=args.min_steps, include_bots=args.include_bots
                )
                out = {
                    "study": study.id,
                    "stored": fit.version is not None,
                    "version": fit.version.version if fit.version is not None else None,
                    "beta": fit.beta,
                    "w_time": fit.w_time,
                    "w_input": fit.w_input,
                    "n_steps": fit.n_steps,
                    "n_episodes": fit.n_episodes,
                    "nll": fit.nll,
                    "skipped_changed_map": fit.skipped_changed_map,
                }
                if fit.version is None:
                    out["reason"] = (
                        f"{fit.n_steps} direct steps, fewer than --min-steps {args.min_steps}"
                    )
            else:
                out = {
                    "study": study.id,
                    "versions": [
                        {
                            "version": mv.version,
                            "kind": mv.kind,
                            "created_at": mv.created_at.isoformat(),
                            "prior": mv.prior,
                            "status": mv.status,
                            "dagger_round": mv.dagger_round,
                            "parent_version": mv.parent_version,
                            "n_steps": mv.n_steps,
                            "n_episodes": mv.n_episodes,
                            "lambda": mv.lambda_,
                            "train_nll": mv.train_nll,
                            "heldout_nll": mv.heldout_nll,
                            "heldout_nll_active": mv.heldout_nll_active,
                            "theta_by_feature": dict(zip(mv.features, mv.theta, strict=False)),
                            "activated_at": mv.activated_at.isoformat()
                            if mv.activated_at
                            else None,
                            "reason": mv.reason,
                            "note": mv.note,
                        }
                        for mv in repo.list_model_versions(study.id)
                    ],
                }
    finally:
        db.dispose()
    sys.stdout.write(json.dumps(out, indent=2) + "\n")
    return 0
