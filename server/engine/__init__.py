"""The assistance engine: pure numpy/scipy, no I/O, no clock, no global RNG.

The small public API the web app, the trainer and the bots build on (docs/engine.md):

- maps and world: :func:`load_map`, :func:`parse_map`, :class:`GridMap`, :class:`World`,
  :class:`WorldConfig`
- values: :func:`soft_values` (MaxEnt, exact), :func:`takeover_values` (Dijkstra)
- user models: :class:`MaxEntPrior` (p_me), :class:`UserModel` (p_kl), :func:`update_belief`
- assistance: :class:`Assistant` with the conditions in :data:`CONDITIONS`
- learning: :class:`FeatureSet`, :func:`register_feature`, :class:`MinCrossEntropy`,
  :class:`Dagger`, :func:`build_tilt_data`
- episodes and users: :class:`LiveEpisode` (one keypress at a time, as the server
  drives it), :func:`run_episode`, :class:`EpisodeLog`, :class:`SimulatedUser`,
  :func:`resolve_population`
- the offline experiment: :class:`SimulationConfig`, :func:`run_simulation`
"""

from .assist import CONDITIONS, HEURISTICS, Assistant, Decision
from .dagger import Dagger, build_tilt_data, step_contexts
from .episode import EpisodeLog, EpisodeStats, count_fights, run_episode
from .features import DEFAULT_FEATURES, FEATURES, FeatureView, register_feature
from .featureset import FeatureSet
from .history import context_info, encode_step, push_context
from .learn import MinCrossEntropy, TiltData
from .live import EpisodeOver, LiveEpisode, StepRecord
from .maps import GridMap, MapError, bundled_maps, load_map, parse_map
from .oracle import ResponseOracle
from .populations import switch_response
from .predictor import MaxEntPrior, UserModel, clip_belief, uniform_belief, update_belief
from .simulate import SimulationConfig, run_simulation
from .users import POPULATIONS, Observation, SimulatedUser, make_user, resolve_population
from .values import SoftValueError, SoftValues, Takeover, soft_values, takeover_values
from .world import (
    ACTION_NAMES,
    EFFECT_NAMES,
    INPUT_NAMES,
    KEEP,
    SWITCH,
    StepResult,
    World,
    WorldConfig,
)

__all__ = [
    "ACTION_NAMES",
    "CONDITIONS",
    "DEFAULT_FEATURES",
    "EFFECT_NAMES",
    "FEATURES",
    "HEURISTICS",
    "INPUT_NAMES",
    "KEEP",
    "POPULATIONS",
    "SWITCH",
    "Assistant",
    "Dagger",
    "Decision",
    "EpisodeLog",
    "EpisodeOver",
    "EpisodeStats",
    "FeatureSet",
    "FeatureView",
    "GridMap",
    "LiveEpisode",
    "MapError",
    "MaxEntPrior",
    "MinCrossEntropy",
    "Observation",
    "ResponseOracle",
    "SimulatedUser",
    "SimulationConfig",
    "SoftValueError",
    "SoftValues",
    "StepRecord",
    "StepResult",
    "Takeover",
    "TiltData",
    "UserModel",
    "World",
    "WorldConfig",
    "build_tilt_data",
    "bundled_maps",
    "clip_belief",
    "context_info",
    "count_fights",
    "encode_step",
    "load_map",
    "make_user",
    "parse_map",
    "push_context",
    "register_feature",
    "resolve_population",
    "run_episode",
    "run_simulation",
    "soft_values",
    "step_contexts",
    "switch_response",
    "takeover_values",
    "uniform_belief",
    "update_belief",
]
