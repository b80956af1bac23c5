"""Console sessions: the signed-in researcher behind the session cookie.

(Filled in by the console's sign-in; until then no request has a console session.)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import Request
from sqlalchemy.orm import Session

if TYPE_CHECKING:
    from server.admin.auth import Principal

__all__ = ["principal_from_session"]


def principal_from_session(session: Session, request: Request) -> Principal | None:
    """The researcher of the request's session cookie, None without a valid one."""
    return None
