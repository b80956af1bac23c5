"""A chosen feature set, and that set bound to one map (ALGORITHMS.md section 5).

:class:`FeatureSet` says which features (by name, see ``server.engine.families``), the
memory k and the confidence threshold; :class:`BoundFeatures` is it bound to a map and
prior: the feature arrays ``F[n, g, u, k]`` for a batch of states sharing one history,
and which histories its features can tell apart. Because features see the history only
through :class:`~server.engine.history.ContextInfo`, a model's log-probabilities are one
table over all states per (ContextInfo, confident).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from itertools import product

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .context_families import MODE_VALUES as _MODE_VALUES  # noqa: F401  (registers the mode, map and trial families)
from .families import resolve_feature
from .features import DEFAULT_MEMORY, FeatureTables, FeatureView, default_features
from .geometry import dist_bin, path_distance, robot_mode
from .history import (
    HISTORY_FIELDS,
    ContextInfo,
    HistoryKeyFn,
    context_info,
    distinct_histories,
    field_key,
    lagged_reads,
    parse_lag,
    read_fields,
    read_name,
)
from .maps import SLOW
from .trial import TRIAL_BUCKETS, TRIAL_FIELDS, TrialCounters
from .values import SoftValues, Takeover
from .world import N_INPUTS, WRONG_AXIS, World

__all__ = ["BoundFeatures", "FeatureSet"]


@dataclass(frozen=True)
class FeatureSet:
    """Which features, the memory k (1..3) and the confidence threshold. ``names``
    left out: :func:`default_features` at that memory."""

    names: tuple[str, ...] = ()
    memory: int = DEFAULT_MEMORY
    confidence: float = 0.6

    def __post_init__(self) -> None:
        if not 1 <= self.memory <= 3:
            raise ValueError(f"feature memory k must be 1, 2 or 3, got {self.memory}")
        if not self.names:
            object.__setattr__(self, "names", default_features(self.memory))
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence threshold must be in (0, 1), got {self.confidence}")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"duplicate feature names in {self.names}")
        reach: set[str] = set()
        for n in self.names:
            uses = resolve_feature(n).uses
            reach |= read_fields(uses)
            deep = [f for f in uses or () if (lag := parse_lag(f)) and lag[1] > self.memory]
            if deep:
                raise ValueError(
                    f"feature {n!r} reads {sorted(deep)}, further back than the memory "
                    f"k = {self.memory}"
                )
        object.__setattr__(self, "_trial", TrialCounters.of(reach & set(TRIAL_FIELDS)))

    @property
    def trial_counters(self) -> TrialCounters:
        """The trial counters these features read (contexts advance those)."""
        trial: TrialCounters = self.__dict__["_trial"]
        return trial

    @property
    def size(self) -> int:
        return len(self.names)

    def bind(self, world: World, prior: SoftValues, takeover: Takeover) -> BoundFeatures:
        return BoundFeatures(self, world, prior, takeover)


class BoundFeatures:
    """A feature set bound to one map and prior.

    ``compute_states(states, info, confident)`` gives ``F[n, g, u, k]`` for a batch of
    states sharing one history; ``compute(s, ctx, confident)`` gives ``F[g, u, k]``.
    """

    def __init__(
        self, spec: FeatureSet, world: World, prior: SoftValues, takeover: Takeover
    ) -> None:
        self.spec = spec
        self.memory = spec.memory
        self._fns = [resolve_feature(n).fn for n in spec.names]
        lp = prior.log_policy
        best = (lp >= lp.max(axis=2, keepdims=True) - 1e-9).astype(np.float64)
        self.tables = FeatureTables(
            n_goals=world.n_goals,
            best=np.ascontiguousarray(best.transpose(1, 0, 2)),
            wasted=(world.effect == WRONG_AXIS).astype(np.float64),
            slow=world.cell_type == SLOW,
            mode_good=np.ascontiguousarray(takeover.mode_good.T),
            turn=np.ascontiguousarray(takeover.turn.T),
            switched=world.switched,
            cell=world.cell_type,
            mode=robot_mode(world),
            dist=np.ascontiguousarray(path_distance(world).T),
            dist_bin=np.ascontiguousarray(dist_bin(path_distance(world)).T),
            togo=np.ascontiguousarray(takeover.V.T),
        )
        self.n_states = world.n_states
        self._goals = world.n_goals
        used: set[str] = set()  # fields the features without a key read
        reach: set[str] = set()  # fields any feature reads (how far back, for rollouts)
        keyed: list[HistoryKeyFn] = []
        for n in spec.names:
            feat = resolve_feature(n)
            fields = read_fields(feat.uses)  # None: any field, and every remembered step
            reach |= fields
            if feat.key is not None:
                keyed.append(feat.key)
            else:
                used |= fields
        lagged = lagged_reads(used, spec.memory)
        plain = tuple(f for f in HISTORY_FIELDS if f in used and f != "confident")
        #: the fields the features without a key read, ``"confident"`` last if they read it
        self.fields = (
            *plain,
            *(read_name(j, i, v) for j, i, v in lagged),
            *(("confident",) if "confident" in used else ()),
        )
        self._plain = plain
        self._lagged = tuple((j - 1, i, v) for j, i, v in lagged)
        self._uses_conf = "confident" in used
        self._keyed = tuple(keyed)
        # The rollout keys its cache on pending, since and n_steps (which a push updates
        # from their old values and the step alone) and on the remembered steps, each
        # projected on what is read of it now or will be after later pushes: the step j
        # back keeps the fields (or the tests of a field against a value, ``u@2=rotate``)
        # read at lags j and deeper. So pushing a step gives a key that depends on the old
        # key and the step only, and the key decides every history key these features see
        # further down the rollout.
        reads = lagged_reads(reach, spec.memory)
        self.max_lag = max([0, *(j for j, _, _ in reads)])
        project = []
        for pos in range(1, self.max_lag + 1):
            full = sorted({i for j, i, v in reads if j >= pos and v is None})
            tests = sorted(
                {(i, v) for j, i, v in reads if j >= pos and v is not None and i not in full}
            )
            project.append((tuple(full), tuple(tests)))
        self._project = tuple(project)
        #: the trial counters these features read, which contexts then advance
        self.trial = spec.trial_counters
        self._trial_names = self.trial.names
        self._histories: tuple[tuple[ContextInfo, bool], ...] | None = None

    def history_key(self, info: ContextInfo, confident: bool) -> tuple[object, ...]:
        """The part of the history these features can see: equal keys, equal features."""
        key = field_key(info, confident, self._plain, self._lagged, self._uses_conf)
        if self._keyed:
            return (*key, *(k(info, confident) for k in self._keyed))
        return key

    def rollout_key(self, info: ContextInfo) -> tuple[object, ...]:
        """What decides a rollout from this history (without ``confident``): pending,
        since, n_steps and, of each step back to the deepest lag these features read, the
        fields read of it now or after later pushes."""
        steps = info.steps
        proj = tuple(
            (*(steps[pos][i] for i in full), *(steps[pos][i] == v for i, v in tests))
            for pos, (full, tests) in enumerate(self._project[: len(steps)])
        )
        if self._trial_names:
            return (
                info.pending,
                info.since,
                info.n_steps,
                proj,
                *(getattr(info, f) for f in self._trial_names),
            )
        return (info.pending, info.since, info.n_steps, proj)

    def histories(self) -> tuple[tuple[ContextInfo, bool], ...]:
        """One (info, confident) per distinct :meth:`history_key` over every history of
        up to k steps: what a model needs a table for. With trial counters read, each of
        those at every combination of the counters' bucket edges (the histories a trial
        is most likely to meet; others get their table when first used)."""
        if self._histories is None:
            base = distinct_histories(
                self.memory, self._plain, self._lagged, self._uses_conf, self._keyed
            )
            if self._trial_names:
                seen: dict[tuple[object, ...], tuple[ContextInfo, bool]] = {}
                edges = [TRIAL_BUCKETS[f] for f in self._trial_names]
                for values in sorted(product(*edges), key=sum):
                    for info, conf in base:
                        counts: dict[str, int] = dict(zip(self._trial_names, values, strict=True))
                        at = replace(info, **counts)  # type: ignore[arg-type]
                        seen.setdefault(self.history_key(at, conf), (at, conf))
                base = tuple(seen.values())
            self._histories = base
        return self._histories

    def compute_states(
        self, states: ArrayLike, info: ContextInfo, confident: bool
    ) -> NDArray[np.float64]:
        s = np.asarray(states, dtype=np.intp).reshape(-1)
        view = FeatureView(self.tables, s, info, bool(confident))
        shape = (s.size, self._goals, N_INPUTS)
        cols = []
        for name, fn in zip(self.spec.names, self._fns, strict=True):
            col = np.asarray(fn(view), dtype=np.float64)
            try:
                cols.append(np.broadcast_to(col, shape))
            except ValueError as exc:
                raise ValueError(
                    f"feature {name!r} returned shape {col.shape}, not broadcastable to "
                    f"{shape} (states, goals, inputs)"
                ) from exc
        return np.stack(cols, axis=-1)

    def tilt_states(
        self,
        states: ArrayLike,
        info: ContextInfo,
        confident: bool,
        theta: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """``theta . F[n, g, u]`` without materialising F: each feature is added at the
        shape it returns (most are (1, 1, 5) or zero), and zero weights are skipped."""
        s = np.asarray(states, dtype=np.intp).reshape(-1)
        view = FeatureView(self.tables, s, info, bool(confident))
        z = np.zeros((s.size, self._goals, N_INPUTS))
        for w, fn in zip(theta.tolist(), self._fns, strict=True):
            if w != 0.0:
                z += w * np.asarray(fn(view), dtype=np.float64)
        return z

    def compute(self, s: int, ctx: int, confident: bool) -> NDArray[np.float64]:
        out: NDArray[np.float64] = self.compute_states([s], context_info(ctx), confident)[0]
        return out
