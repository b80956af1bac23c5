"""The engine stays pure: importing it pulls in no web, database or plotting stack."""

from __future__ import annotations

import json
import subprocess
import sys

FORBIDDEN = ("fastapi", "starlette", "sqlalchemy", "matplotlib")


def test_importing_engine_imports_no_adapters() -> None:
    code = (
        "import json, sys, server.engine, server.engine.maps; "
        f"print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r})))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert json.loads(result.stdout.strip().splitlines()[-1]) == []
