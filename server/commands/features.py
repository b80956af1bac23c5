"""``assistlab features``: the features and feature families a model may use, plug-ins
included (docs/engine.md)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from server.commands.options import (
    Parser,
)
from server.engine.families import FAMILIES
from server.engine.features import FEATURES, default_features
from server.plugins import FEATURE_GROUP, plugin_of

__all__ = ["add_parser", "run"]


def add_parser(sub: Any) -> Parser:
    p: Parser = sub.add_parser(
        "features",
        help="list the features and feature families a model may use (plug-ins included)",
        description="Print every registered feature (with what it is and the history "
        "fields it reads), every feature family with its parameters, and the default "
        "features: the names simulate --features and a study file's features take.",
    )
    return p


def run(args: argparse.Namespace, parser: Parser) -> int:
    def source(name: str) -> str:
        plugin = plugin_of(FEATURE_GROUP, name)
        return "" if plugin is None else f" (plug-in, {plugin.distribution})"

    out = ["Features: name, what it is [the history fields it reads]"]
    width = max(len(n) for n in FEATURES)
    for name, f in FEATURES.items():
        reads = "any" if f.uses is None else ", ".join(sorted(f.uses)) or "none"
        out.append(f"  {name:<{width}}  {f.doc} [{reads}]{source(name)}")
    out += ["", "Families: NAME[PARAM=VALUE,...]; a parameter left out takes every value"]
    for fam in FAMILIES.values():
        out.append(f"  {fam.name}{source(fam.name)}: {fam.doc}")
        for p in fam.params:
            vals = ", ".join(p.values)
            if p.offset is not None:
                need = p.name if p.offset == 0 else f"{p.name} + {p.offset}"
                vals += f" (A..B for a range; at most the memory: k >= {need})"
            out.append(f"      {p.name}: {vals}")
    out += ["", "default: the default features at the memory k"]
    out += [f"  k = {k}: {', '.join(default_features(k))}" for k in (1, 2, 3)]
    out += [
        "",
        "Also module:function (a function of a FeatureView, or a Feature). "
        "docs/engine.md says how to write one.",
    ]
    sys.stdout.write("\n".join(out) + "\n")
    return 0
