"""``/admin/api``: the export of the served study's tables, its codebook and its live
results (docs/export.md, docs/results-live.md).

Reads go through read-only engines of their own (``server.db.make_engine(readonly=True)``):
the app's engine begins every SQLite transaction IMMEDIATE, and an export that held the
write lock for seconds would stall every player's keys.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import StreamingResponse

from server.admin.auth import ADMIN_ERRORS, ReadDep
from server.admin.export import UnknownExport, export_codebook, parse_export_name, stream_export
from server.admin.results import study_results
from server.db import readonly_session
from server.deps import SettingsDep, StudyDep

router = APIRouter(prefix="/admin/api", tags=["admin"], responses=ADMIN_ERRORS)

MEDIA_TYPES = {"csv": "text/csv; charset=utf-8", "jsonl": "application/x-ndjson; charset=utf-8"}


@router.get(
    "/export/{filename}",
    response_class=StreamingResponse,
    responses={404: {"description": "not TABLE.FORMAT of an exported table and format"}},
)
def export_table(
    filename: str,
    principal: ReadDep,
    study: StudyDep,
    settings: SettingsDep,
    raw_worker_ids: bool = False,
) -> StreamingResponse:
    """One table of the study as ``TABLE.csv`` or ``TABLE.jsonl``, streamed. Worker ids
    are pseudonymised unless ``raw_worker_ids=true``, which needs scope write."""
    try:
        table, fmt = parse_export_name(filename)
    except UnknownExport as exc:
        raise HTTPException(404, str(exc)) from exc
    if raw_worker_ids and not principal.can_write:
        raise HTTPException(
            403,
            f"{principal.label} has scope read; raw_worker_ids=true needs scope write "
            "(without it the worker ids are pseudonymised)",
        )
    key = None if raw_worker_ids else settings.secret_key
    body = stream_export(settings.database_url, study.id, table, fmt, secret_key=key)
    disposition = f'attachment; filename="{study.id}-{table}.{fmt}"'
    return StreamingResponse(
        body, media_type=MEDIA_TYPES[fmt], headers={"Content-Disposition": disposition}
    )


@router.get("/codebook")
def codebook(principal: ReadDep) -> dict[str, Any]:
    """The codebook of the exported tables (pseudonymised worker ids, as by default)."""
    return export_codebook(pseudonymised=True)


@router.get("/results", responses={422: {"description": "max_rtt_ms is not a number > 0"}})
def results(
    principal: ReadDep,
    study: StudyDep,
    settings: SettingsDep,
    include_bots: bool = False,
    max_rtt_ms: Annotated[
        str | None,
        Query(
            description="leave out the participants whose median round trip is above "
            "this many ms (a number > 0); `left_out` says how many",
        ),
    ] = None,
) -> dict[str, Any]:
    """The live study's results per DAgger round and condition (docs/results-live.md);
    ``max_rtt_ms`` as ``assistlab results --max-rtt-ms``."""
    limit = _positive_ms("max_rtt_ms", max_rtt_ms)
    with readonly_session(settings.database_url) as session:
        return study_results(session, study, include_bots=include_bots, max_rtt_ms=limit)


def _positive_ms(name: str, value: str | None) -> float | None:
    """``value`` as a finite number > 0 (None: absent or empty), else a 422 saying so."""
    if value is None or not value.strip():
        return None
    try:
        x = float(value)
    except ValueError:
        x = math.nan
    if not 0 < x < math.inf:
        raise HTTPException(422, f"{name} must be a number > 0 (milliseconds), got {value!r:.80}")
    return x
