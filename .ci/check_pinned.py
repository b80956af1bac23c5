"""Fail if the active environment holds a distribution that no lock file pins.

Usage: python3 .ci/check_pinned.py LOCK [LOCK ...]

Every installed distribution must appear in one of the locks with the version that is
installed; `pip` itself (the venv's bootstrap) and the project (installed editable from
this checkout) are the only exceptions. Run by .ci/run after its installs, so that a tool
installed unpinned, or a lock that lags behind what was installed, stops CI.
"""

from __future__ import annotations

import re
import sys
from importlib import metadata
from pathlib import Path

EXEMPT = {"pip", "assistlab"}
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def pins(paths: list[str]) -> dict[str, str]:
    found: dict[str, str] = {}
    for path in paths:
        for line in Path(path).read_text().splitlines():
            m = PIN.match(line)
            if m:
                found[canonical(m.group(1))] = m.group(2)
    return found


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    locked = pins(argv)
    problems = []
    for dist in metadata.distributions():
        name = canonical(dist.metadata["Name"])
        if name in EXEMPT:
            continue
        want = locked.get(name)
        if want is None:
            problems.append(f"{name}=={dist.version} is installed but no lock pins it")
        elif want != dist.version:
            problems.append(f"{name}=={dist.version} is installed but the lock pins {want}")
    if problems:
        print("CI FAILED: unpinned installs (" + ", ".join(argv) + "):", file=sys.stderr)
        for p in sorted(problems):
            print("  " + p, file=sys.stderr)
        return 1
    print(f"every installed distribution is pinned ({len(locked)} pins in {len(argv)} locks)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
