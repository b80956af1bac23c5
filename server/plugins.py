"""Plug-ins: features and simulated users from installed packages (docs/engine.md).

A lab's package names them in its ``pyproject.toml``, as datasette's plug-ins do::

    [project.entry-points."assistlab.features"]
    lab_feature = "labfeatures:lab_feature"      # a Feature, a function or a family

    [project.entry-points."assistlab.users"]
    lab_user = "labfeatures:LabUser"             # a SimulatedUser class

:func:`load_plugins` registers every one under its entry point's name, in the engine's
registries (``FEATURES``, ``FAMILIES``, ``POPULATIONS``), once per process: the CLI calls
it at start, the app factory and the trainer's fit call it, and validating a study file
calls it, so ``features = ["default", "lab_feature"]`` resolves in every process that
reads the file. It lives outside the engine, which does no I/O (reading installed
packages' metadata is I/O).

A plug-in that cannot be imported, is not what its group takes, or has the name of
something already registered (a built-in, or another plug-in) is refused: load_plugins
raises :class:`PluginError` naming the distribution and the entry point, and registers
nothing of the failing ones. A name is never silently taken over.
"""

from __future__ import annotations

import re
import threading
from collections.abc import Iterable
from dataclasses import dataclass, replace
from importlib.metadata import EntryPoint, entry_points
from typing import Any, cast

from server.engine.families import FAMILIES, Family, register_family
from server.engine.features import FEATURES, Feature, register_feature
from server.engine.users import POPULATIONS, SimulatedUser

__all__ = [
    "FEATURE_GROUP",
    "USER_GROUP",
    "Plugin",
    "PluginError",
    "load_plugins",
    "plugin_of",
]

FEATURE_GROUP = "assistlab.features"
USER_GROUP = "assistlab.users"
GROUPS = (FEATURE_GROUP, USER_GROUP)
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")  # fits in a --features list and a TOML list
_RESERVED = frozenset({"default"})  # a word of the feature list syntax


class PluginError(ValueError):
    """One or more plug-ins could not be registered; the message names each one."""


@dataclass(frozen=True)
class Plugin:
    """A registered plug-in: its group, entry point name and value (``module:attr``),
    and the distribution that declares it (``name version``)."""

    group: str
    name: str
    value: str
    distribution: str


_lock = threading.Lock()
_registered: dict[tuple[str, str], Plugin] = {}
_installed: tuple[Plugin, ...] | None = None  # after the first load_plugins() of installed ones
_installed_error: PluginError | None = None


def _distribution(ep: EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    if dist is None:
        return "an unknown distribution"
    return f"{dist.metadata['Name']} {dist.version}"


def _as_feature(name: str, obj: Any) -> Feature | Family:
    """What a feature entry point names: a Feature, a family, or a function (which
    reads any history field unless it has a ``uses`` attribute)."""
    if isinstance(obj, Feature | Family):
        return obj
    if callable(obj) and not isinstance(obj, type):
        uses = getattr(obj, "uses", None)
        doc = (obj.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
        return Feature(name, obj, doc, None if uses is None else frozenset(uses))
    raise TypeError(
        f"it is a {type(obj).__name__}, not a Feature, a feature family or a function "
        "of a FeatureView"
    )


def _as_population(obj: Any) -> type[SimulatedUser]:
    methods = ("begin_trial", "act", "end_trial")
    if isinstance(obj, type) and all(callable(getattr(obj, m, None)) for m in methods):
        return cast("type[SimulatedUser]", obj)
    raise TypeError(f"it is not a class with {', '.join(methods)} (a SimulatedUser)")


def _taken(group: str, name: str) -> str | None:
    """What already has ``name`` in ``group``'s registries, or None."""
    earlier = _registered.get((group, name))
    if earlier is not None:
        return f"the plug-in {earlier.name} = {earlier.value!r} of {earlier.distribution}"
    if group == USER_GROUP:
        return f"the population {name!r}" if name in POPULATIONS else None
    if name in _RESERVED:
        return f"the word {name!r} of feature lists (the default features)"
    if name in FEATURES:
        return f"the feature {name!r}"
    if name in FAMILIES:
        return f"the feature family {name!r}"
    return None


def _self_registered(group: str, name: str, obj: Any) -> bool:
    """Whether importing the plug-in's module registered ``obj`` under ``name`` itself
    (``@register_feature("lab_feature", ...)`` on the function the entry point names)."""
    if group == USER_GROUP:
        return POPULATIONS.get(name) is obj
    feature = FEATURES.get(name)
    return (feature is not None and (feature is obj or feature.fn is obj)) or FAMILIES.get(
        name
    ) is obj


def _register(ep: EntryPoint) -> None:
    """Register one entry point; ValueError or TypeError (with the reason) if it cannot be."""
    if ep.group not in GROUPS:
        raise ValueError(f"group {ep.group!r} is not one of {', '.join(GROUPS)}")
    if not _NAME.match(ep.name):
        raise ValueError("a plug-in's name is letters, digits and underscores, not a digit first")
    clash = _taken(ep.group, ep.name)  # before the import, which may register it itself
    try:
        obj = ep.load()
    except Exception as exc:  # ImportError, AttributeError, or any error in the module
        raise ValueError(f"cannot import {ep.value!r} ({type(exc).__name__}: {exc})") from exc
    if clash is None and _self_registered(ep.group, ep.name, obj):
        return
    if clash is None:
        clash = _taken(ep.group, ep.name)
    if clash is not None:
        raise ValueError(f"its name clashes with {clash}; rename the entry point")
    if ep.group == USER_GROUP:
        POPULATIONS[ep.name] = _as_population(obj)
        return
    thing = _as_feature(ep.name, obj)
    if isinstance(thing, Family):
        register_family(replace(thing, name=ep.name))
        return
    uses = None if thing.uses is None else tuple(sorted(thing.uses))
    register_feature(ep.name, thing.doc, uses=uses)(thing.fn)  # checks the fields it reads
    if thing.key is not None:  # register_feature takes no history key: keep the Feature's
        FEATURES[ep.name] = replace(FEATURES[ep.name], key=thing.key)


def load_plugins(eps: Iterable[EntryPoint] | None = None) -> tuple[Plugin, ...]:
    """Register the plug-ins of :data:`FEATURE_GROUP` and :data:`USER_GROUP`.

    Without ``eps``: every installed one, once per process (later calls return the
    same plug-ins, or raise the same error). With ``eps`` (tests): exactly those, each
    time. Returns the plug-ins registered; raises :class:`PluginError` listing every one
    that was refused (the others stay registered)."""
    global _installed, _installed_error
    with _lock:
        if eps is None:
            if _installed_error is not None:
                raise _installed_error
            if _installed is not None:
                return _installed
            found = [ep for group in GROUPS for ep in entry_points(group=group)]
        else:
            found = list(eps)
        done: list[Plugin] = []
        problems: list[str] = []
        for ep in found:
            plugin = Plugin(ep.group, ep.name, ep.value, _distribution(ep))
            if _registered.get((ep.group, ep.name)) == plugin:
                done.append(plugin)  # the same entry point, loaded before
                continue
            try:
                _register(ep)
            except (ValueError, TypeError) as exc:
                problems.append(
                    f"plug-in {ep.name} = {ep.value!r} ({ep.group}) of {plugin.distribution} "
                    f"refused: {exc}"
                )
                continue
            _registered[(ep.group, ep.name)] = plugin
            done.append(plugin)
        error = PluginError("; ".join(problems)) if problems else None
        if eps is None:
            _installed, _installed_error = tuple(done), error
        if error is not None:
            raise error
        return tuple(done)


def plugin_of(group: str, name: str) -> Plugin | None:
    """The plug-in that registered ``name`` in ``group``, None for built-ins."""
    return _registered.get((group, name))
