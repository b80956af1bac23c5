"""The study configuration file: a TOML file validated by pydantic (docs/study-config.md).

:func:`load_study` reads and validates a file; :func:`demo_study` is the bundled demo.
Every problem raises :class:`StudyConfigError` naming the file and the field path,
``study.toml: conditions.1: unknown condition 'magic' (valid: ...)``, so a bad file
stops start-up with one line that says what to fix.

Why one module: the file's sections are one pydantic schema whose validators read
across sections (the study's conditions against its survey items, its maps and
training), and docs/study-config.md documents it field by field (tests/test_docs.py
checks every field); split, each part would import the others to validate.
"""

from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Collection
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, Self

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from server.engine.assist import CONDITIONS
from server.engine.families import expand_features
from server.engine.features import DEFAULT_MEMORY
from server.engine.featureset import FeatureSet
from server.engine.maps import GridMap, MapError, bundled_maps, load_map
from server.engine.world import WorldConfig
from server.plugins import load_plugins

__all__ = [
    "REJECT_RULES",
    "Consent",
    "Mturk",
    "Payment",
    "Prolific",
    "Review",
    "StudyConfig",
    "StudyConfigError",
    "SurveyItem",
    "Training",
    "demo_study",
    "load_study",
    "parse_study",
]

ASSISTING_CONDITIONS = tuple(c for c in CONDITIONS if c != "direct")
"""The conditions whose robot may switch the mode for the participant."""

SLUG = r"^[a-z0-9][a-z0-9-]{1,62}$"
DEMO_FILE = "demo.toml"
_BASE_DIR = "base_dir"  # validation context key: the folder relative map paths start from
_TOML_POSITION = re.compile(r"^(?P<msg>.*) \(at line (?P<line>\d+), column (?P<col>\d+)\)$")


class StudyConfigError(ValueError):
    """A study file that cannot be read or is invalid.

    ``problems`` holds ``(field path, message)`` pairs; the path is ``""`` for problems
    of the file as a whole (unreadable, TOML syntax: then ``line``/``column`` are set).
    """

    def __init__(
        self,
        source: str,
        problems: list[tuple[str, str]],
        *,
        line: int | None = None,
        column: int | None = None,
    ) -> None:
        self.source = source
        self.problems = problems
        self.line = line
        self.column = column
        position = "".join(f":{n}" for n in (line, column) if n is not None)
        parts = [f"{source}{position}: {f'{loc}: ' if loc else ''}{msg}" for loc, msg in problems]
        super().__init__("; ".join(parts))


def _check_map(ref: str, info: ValidationInfo) -> str:
    """A bundled map name stays as it is; a path becomes absolute (relative to the file)."""
    names = bundled_maps()
    if ref in names:
        load_map(ref)
        return ref
    path = Path(ref).expanduser()
    base = (info.context or {}).get(_BASE_DIR)
    if not path.is_absolute() and base is not None:
        path = Path(base) / path
    if not path.exists():
        where = f" (looked for {path})" if str(path) != ref else ""
        raise ValueError(
            f"unknown map {ref!r}: neither a bundled map ({', '.join(names)}) nor a map file{where}"
        )
    try:
        load_map(str(path))
    except MapError as exc:
        raise ValueError(str(exc)) from exc  # names the map file, line and column
    return str(path.resolve())


def _check_condition(name: str) -> str:
    if name not in CONDITIONS:
        raise ValueError(f"unknown condition {name!r} (valid: {', '.join(CONDITIONS)})")
    return name


def _check_feature(item: str, info: ValidationInfo) -> str:
    """One item of ``features``: it must expand (at the study's feature memory) to
    features a model can use; plug-ins are registered first, so their names resolve."""
    load_plugins()
    memory = info.data.get("feature_memory")
    if memory is None:  # feature_memory itself is invalid: reported on its own
        return item
    FeatureSet(names=expand_features([item], memory), memory=memory)
    return item


def _unique(values: list[str], what: str) -> list[str]:
    duplicates = sorted({v for v in values if values.count(v) > 1})
    if duplicates:
        raise ValueError(f"duplicate {what}: {', '.join(duplicates)}")
    return values


MapRef = Annotated[str, AfterValidator(_check_map)]
FeatureItem = Annotated[str, AfterValidator(_check_feature)]
ConditionName = Annotated[str, AfterValidator(_check_condition)]
StudyId = Annotated[str, Field(pattern=SLUG)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)


class Payment(_Strict):
    """Base pay and the performance bonus, in US dollars.

    bonus = min(bonus_cap_usd, max(0, reference_cost - user_cost) * bonus_per_point_usd)
    where user_cost is the participant's total cost over the scored (non-practice) trials.
    """

    base_usd: float = Field(default=0.0, ge=0)
    """Pay for completing the study."""

    bonus_per_point_usd: float = Field(default=0.0, ge=0)
    """Bonus per point of cost the participant saves below ``reference_cost``."""

    bonus_cap_usd: float = Field(default=0.0, ge=0)
    """Largest bonus one participant can earn."""

    reference_cost: float = Field(default=0.0, ge=0)
    """Total cost over the scored trials at which the bonus starts."""

    spend_cap_usd: float | None = Field(default=None, gt=0)
    """Most the study may commit on a recruiting platform, fees included: the rewards of
    every HIT or Prolific study posted plus every bonus in the ledger, counted per
    environment (MTurk's sandbox, live MTurk, Prolific). A spending command that would
    pass it refuses; unset, live spending refuses too (the sandbox is unlimited)."""

    def bonus_usd(self, user_cost: float) -> float:
        """The bonus for a participant whose scored trials cost ``user_cost`` in total,
        rounded to cents."""
        saved = max(0.0, self.reference_cost - user_cost)
        return round(min(self.bonus_cap_usd, saved * self.bonus_per_point_usd), 2)


class Consent(_Strict):
    """What the consent page says about the study and who runs it (docs/study-config.md).

    Pay comes from ``[payment]``, and the words for the worker's id and for withdrawing
    from the platform the participant came from (MTurk, Prolific)."""

    description: str = Field(
        default=(
            "This is a research study on how people and an assistive system share control "
            "of a robot."
        ),
        min_length=1,
        max_length=2000,
    )
    """What the study is about, in a sentence or two: the consent page's first words."""

    minutes: int = Field(default=10, ge=1, le=240)
    """The estimated time of the whole task, consent to survey, in minutes."""

    researcher: str | None = Field(default=None, min_length=1, max_length=200)
    """Who runs the study (a name, a lab)."""

    institution: str | None = Field(default=None, min_length=1, max_length=200)
    """The institution the study belongs to."""

    contact: str | None = Field(default=None, min_length=1, max_length=200)
    """Whom to ask about the study: an e-mail address or a web address."""

    ethics: str | None = Field(default=None, min_length=1, max_length=500)
    """The ethics approval, as the participant should read it (board, protocol number)."""


class Instructions(_Strict):
    """What the instructions page says beyond the bundled text (docs/study-config.md)."""

    extras: str = Field(default="", max_length=4000)
    """More instructions, shown after the controls: plain text, paragraphs separated by
    a blank line (no HTML: it is escaped)."""


class Attention(_Strict):
    """Optional checks of the participant's attention (docs/study-config.md); all off by
    default."""

    comprehension_tries: int = Field(default=0, ge=0, le=10)
    """A check of the controls after the instructions (three questions): how many tries a
    participant has to answer all three right before the task ends politely and the
    participant becomes ``screened_out``. 0: no check."""

    idle_prompt_seconds: int = Field(default=0, ge=0, le=3600)
    """Seconds without a key, mid-trial or on a trial's end screen, before the page asks
    "Are you still there?" (any key answers it). 0: never asks."""

    idle_timeout_minutes: float = Field(default=0.0, ge=0, le=240)
    """Minutes without a key after which the participant's part ends (``abandoned``):
    counted from the last key, so at least ``idle_prompt_seconds`` later. 0: never.
    Needs ``idle_prompt_seconds`` (the worker is asked first)."""

    @model_validator(mode="after")
    def _prompt_before_timeout(self) -> Self:
        if self.idle_timeout_minutes > 0 and self.idle_prompt_seconds == 0:
            raise ValueError(
                "idle_timeout_minutes needs idle_prompt_seconds: the worker is asked "
                "'are you still there?' before the part ends"
            )
        if (
            self.idle_timeout_minutes > 0
            and self.idle_timeout_minutes * 60 <= self.idle_prompt_seconds
        ):
            raise ValueError(
                f"idle_timeout_minutes ({self.idle_timeout_minutes}) must be later than "
                f"idle_prompt_seconds ({self.idle_prompt_seconds} s)"
            )
        return self


class Mturk(_Strict):
    """The HIT ``assistlab mturk create-hit`` posts (docs/requester.md); its reward is
    ``[payment] base_usd``. Each field can be overridden on the command line."""

    title: str | None = Field(default=None, min_length=1, max_length=128)
    """The HIT's title as workers see it in the list (unset: the study's ``name``)."""

    description: str | None = Field(default=None, min_length=1, max_length=2000)
    """The HIT's description (unset: ``[consent] description``)."""

    keywords: list[Annotated[str, Field(min_length=1, max_length=40)]] = Field(
        default_factory=lambda: ["game", "robot", "research"]
    )
    """Search keywords of the HIT."""

    assignments: int = Field(default=9, ge=1, le=1_000_000)
    """Assignments (participants) per HIT. 10 or more doubles MTurk's fee on the reward
    (20% to 40%), so the default stays at 9: post several HITs instead."""

    lifetime_hours: float = Field(default=72.0, gt=0, le=365 * 24)
    """How long the HIT can be found and accepted, in hours."""

    duration_minutes: int = Field(default=60, ge=1, le=365 * 24 * 60)
    """How long a worker has from accepting the HIT to submitting it, in minutes (MTurk's
    AssignmentDurationInSeconds); keep it well above ``[consent] minutes``."""

    auto_approve_days: float = Field(default=3.0, ge=0, le=30)
    """Days after a submission at which MTurk approves it by itself (and pays the
    reward) if the researcher has not (MTurk's AutoApprovalDelayInSeconds)."""

    min_approval_rate: int | None = Field(default=95, ge=0, le=100)
    """Only workers whose approval rate is at least this (percent); unset: anyone."""

    min_approved_hits: int | None = Field(default=100, ge=0)
    """Only workers with at least this many approved HITs; unset: anyone."""

    locales: list[Annotated[str, Field(pattern=r"^[A-Z]{2}(-[A-Z0-9]{1,3})?$")]] = Field(
        default_factory=lambda: ["US"]
    )
    """Countries (ISO 3166 codes, ``US``; a subdivision as ``US-NY``) workers must be in;
    empty: anywhere."""

    frame_height: int = Field(default=0, ge=0, le=10_000)
    """The ExternalQuestion's frame height in pixels (0: the whole window)."""


Device = Literal["desktop", "tablet", "mobile"]


class Prolific(_Strict):
    """The Prolific study ``assistlab prolific create-study`` makes (docs/requester.md);
    its reward is ``[payment] base_usd`` and its estimated time ``[consent] minutes``."""

    title: str | None = Field(default=None, min_length=1, max_length=120)
    """The study's title on Prolific (unset: the study's ``name``)."""

    description: str | None = Field(default=None, min_length=1, max_length=2000)
    """What Prolific shows before participants take part (unset: ``[consent] description``)."""

    places: int = Field(default=20, ge=1, le=100_000)
    """Participants the Prolific study takes (``total_available_places``)."""

    devices: list[Device] = Field(default_factory=lambda: list[Device](["desktop"]), min_length=1)
    """Devices allowed; the game needs a keyboard, so ``desktop`` only by default."""

    fee_rate: float = Field(default=1 / 3, ge=0, le=2)
    """Prolific's service fee as a fraction of what participants are paid (rewards and
    bonuses); 1/3 is the academic rate at the time of writing. Check your account's rate:
    it only feeds the spend cap and the cost estimates, Prolific charges what it charges."""


REJECT_RULES = ("unknown", "not_completed", "screened_out")


class Review(_Strict):
    """Which submissions ``reject`` may reject (docs/requester.md). None by default:
    rejecting harms a worker's record, so a study names every rule it applies."""

    reject: list[Literal["unknown", "not_completed", "screened_out"]] = []
    """Rules that mark a submission for rejection: ``unknown`` (submitted on the platform
    but no participant here has that assignment), ``not_completed`` (the participant here
    never finished the trials), ``screened_out`` (failed the controls check)."""

    reason: str = Field(
        default=(
            "The task was not completed: the study's records show that the game's trials "
            "were not played to the end, so the work cannot be accepted."
        ),
        min_length=1,
        max_length=1024,
    )
    """The reason the worker reads with a rejection (``reject --reason`` overrides it);
    Prolific takes no message under 100 characters."""

    bonus_reason: str = Field(
        default="A bonus for efficient play in the robot game. Thank you for taking part!",
        min_length=1,
        max_length=1024,
    )
    """The message the worker reads with a bonus."""


class Training(_Strict):
    """When the live trainer fits a new user model (one DAgger iteration, docs/trainer.md)
    and when it lets the new model serve.

    A fit starts when ``every_episodes`` learned episodes ended since the last fit, or
    ``every_minutes`` passed since it with at least one new one, or a researcher asks
    (``POST /admin/api/train``, the console's button); never with fewer than
    ``min_steps`` learned steps. The new model serves only if its held-out NLL on the
    newest round is at most the active model's plus ``max_nll_increase``.
    """

    enabled: bool = True
    """Run the trainer for this study (inside ``assistlab serve``, or ``assistlab
    trainer``). Off: the learned condition keeps the prior."""

    every_episodes: int | None = Field(default=20, ge=1)
    """Fit after this many learned episodes ended since the last fit (unset: never on
    this count)."""

    every_minutes: float | None = Field(default=None, gt=0)
    """Fit when this many minutes passed since the last fit and new learned episodes
    ended (unset: never on the clock)."""

    min_steps: int = Field(default=200, ge=1)
    """Fewest stored learned steps (all rounds) to fit on; fewer: the run is skipped."""

    include_bots: bool = False
    """Train on participants of platform ``bot`` too. Rehearsals need it; a real study
    must leave it off."""

    refit_prior: bool = True
    """Refit p_me on the direct/practice steps first and store it as a new ``prior``
    version (when there are new ones), as ``assistlab models fit-prior`` does."""

    max_nll_increase: float = Field(default=0.01, ge=0)
    """Acceptance rule: the new model's held-out NLL per step on the newest round
    (participant folds) may exceed the active model's NLL on it by at most this many
    nats; otherwise it is stored as ``rejected`` and the active model keeps serving. The
    new model's folds are fit on a part of the data, so a margin of 0 rejects a model
    that is as good as the active one about half the time."""

    lambdas: list[Annotated[float, Field(gt=0)]] = Field(
        default_factory=lambda: [1e-5, 1e-4, 1e-3, 1e-2, 1e-1], min_length=1
    )
    """The L2 grid; lambda is chosen by held-out NLL over participant folds."""

    folds: int = Field(default=4, ge=2, le=20)
    """Participant folds of the held-out NLL (lambda choice and acceptance)."""

    unseen: Literal["perceived", "response"] = "perceived"
    """How the learner reads a key the worker pressed before an automatic switch had been
    in view for ``reaction_ms`` (the page's display facts, docs/data.md): ``perceived``
    fits it in the state and history the worker saw (the switch out of view);
    ``response`` as the worker's answer to the switch, the paper's idealised reading
    (docs/users.md, "Timing"). The default is ``response`` in a study with
    ``planned_steps = true``."""

    explore_budget: float = Field(default=0.0, ge=0, le=1000)
    """Exploration with a price in the learned condition (docs/engine.md): the most an
    episode may be charged for switches the learned policy would not make, in cost
    units (each is charged an automatic switch plus a rotation by hand: 3 by default,
    2 units of time). 0: off."""

    explore_rate: float = Field(default=0.5, gt=0, le=1)
    """The probability of exploring at each opportunity while the budget lasts."""


class SurveyItem(_Strict):
    """One question of the end-of-study survey."""

    id: str = Field(pattern=r"^[a-z][a-z0-9_]{0,39}$")
    """Key of the answer in the database and the export."""

    kind: Literal["likert", "text"]
    """``likert``: a rating on a ``scale``-point scale; ``text``: free text."""

    prompt: str = Field(min_length=1, max_length=500)
    """The question as the participant reads it."""

    scale: Literal[5, 7] | None = None
    """Number of points of a Likert item (default 7); not allowed on text items."""

    conditions: list[ConditionName] | None = None
    """Ask the item only of participants who play a scored trial under one of these
    conditions (for example ``["timeopt", "prior", "learned"]``: those whose robot may
    switch for them). Unset: everyone is asked."""

    @model_validator(mode="before")
    @classmethod
    def _likert_defaults_to_seven(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("kind") == "likert" and "scale" not in data:
            return {**data, "scale": 7}
        return data

    @model_validator(mode="after")
    def _scale_matches_kind(self) -> Self:
        if self.kind == "text" and self.scale is not None:
            raise ValueError("scale applies only to likert items")
        if self.conditions is not None and not self.conditions:
            raise ValueError("conditions: name at least one condition, or leave it out")
        return self

    def asked(self, played: Collection[str]) -> bool:
        """Whether a participant whose scored trials ran under ``played`` is asked it."""
        return self.conditions is None or any(c in played for c in self.conditions)


def _default_survey() -> list[SurveyItem]:
    likert = {
        "control": "I felt in control of the robot.",
        "helpfulness": "The automatic mode switches helped me reach the goal.",
        "frustration": "I felt frustrated while playing.",
    }
    items = [SurveyItem(id=k, kind="likert", prompt=p, scale=7) for k, p in likert.items()]
    # only a condition whose robot can switch for the participant makes the question true
    items[1] = items[1].model_copy(update={"conditions": list(ASSISTING_CONDITIONS)})
    comments = "Anything else you would like to tell us about the task?"
    return [*items, SurveyItem(id="comments", kind="text", prompt=comments)]


class StudyConfig(_Strict):
    """One study: what participants play, in which conditions, and how they are paid."""

    id: StudyId
    """Short identifier (lowercase letters, digits, hyphens; 2-63 characters), stored with
    every participant."""

    name: str = Field(min_length=1, max_length=200)
    """Title shown to participants and researchers."""

    maps: Annotated[list[MapRef], AfterValidator(lambda v: _unique(v, "maps"))] = Field(
        min_length=1
    )
    """Bundled map names or paths to map files (relative to the study file)."""

    conditions: Annotated[
        list[ConditionName], AfterValidator(lambda v: _unique(v, "conditions"))
    ] = Field(min_length=1)
    """Assistance conditions compared: a subset of direct, timeopt, prior, learned."""

    design: Literal["between", "within"] = "between"
    """``between``: each participant plays one condition; ``within``: all of them."""

    trials_per_participant: int = Field(default=3, ge=1)
    """Scored trials each participant plays (under ``within``, a multiple of the number
    of conditions, split evenly)."""

    practice_trials: int = Field(default=1, ge=0)
    """Unscored trials before the first scored one, played in ``direct``; they also feed
    the prior p_me."""

    horizon: int = Field(default=2, ge=0, le=3)
    """Look-ahead of the assistant's QMDP selection, in steps (0..3)."""

    typed_ahead: Literal["apply", "hold", "price"] = "price"
    """How assistance treats a worker who types ahead (docs/users.md, "Timing"):
    ``apply`` every key as it comes (the paper's reading); ``hold`` no automatic switch
    after a key with keys waiting behind it on the page (they were chosen before any
    switch could be seen); ``price`` as ``hold``, and every other switch weighed by the
    chance that the worker's next key is already chosen (from its own decision intervals
    and round trip). Chosen on the evidence of docs/results.md, "What the worker saw"
    (``apply`` by default with ``planned_steps = true``); stored with every episode."""

    reaction_ms: float = Field(default=250.0, ge=0, le=2000)
    """The reaction time (ms) the learner and ``typed_ahead`` assume: a key pressed less
    than this after the step before came into view was chosen without it."""

    planned_steps: bool = False
    """The server makes the assistant's choice after each next key ahead and sends it with
    every step and state (``plan``; docs/protocol.md, "Planned steps"), so that a client
    may draw a key's step, switch included, the moment the key is pressed; the key is
    then applied with that choice. The bundled game page then sends keys as they are
    pressed and draws a planned key's step at once (docs/game.md, "Planned steps";
    docs/results.md, "A page that draws before the server answers"). Not with
    ``typed_ahead = 'hold'`` nor with exploration. Stored with every episode."""

    feature_memory: int = Field(default=DEFAULT_MEMORY, ge=1, le=3)
    """Memory k of the learned user model's features (1..3)."""

    features: Annotated[list[FeatureItem], Field(min_length=1, validate_default=True)] = ["default"]
    """The learned user model's features, as ``assistlab simulate --features`` takes
    them: feature names, ``default``, families (``fight_x_u[j=2]``), ``module:function``
    and plug-ins' names (docs/engine.md); :meth:`feature_set` expands them."""

    assignment: Literal["least_filled"] = "least_filled"
    """How a new participant's condition is chosen: the one with fewest participants."""

    refresh_policy: Literal["resume", "restart_trial", "exclude"] = "resume"
    """What a page reload in the middle of a trial does (a dropped connection always
    resumes): ``resume`` continues it; ``restart_trial`` keeps the keys so far as a
    ``restarted`` attempt and starts the trial again from the map's start;
    ``exclude`` ends the participant's part (status ``abandoned``; a reload during a
    practice round restarts the round instead). The instructions tell workers which."""

    excluded_studies: Annotated[
        list[StudyId], AfterValidator(lambda v: _unique(v, "excluded_studies"))
    ] = []
    """Ids of other studies whose workers are refused; a worker who already took part in
    this study is refused anyway."""

    repeat_workers: Literal["admit", "refuse"] = "admit"
    """A worker id that took part before (here or in ``excluded_studies``) joining under
    a new assignment *without* that attempt's resume key: ``admit`` gives it a place of
    its own, marked ``repeat_of`` (the answer tells nothing about the earlier attempt to
    someone who merely typed the id); ``refuse`` refuses it as a proven repeat is refused
    (which tells anyone who types a worker id whether it took part)."""

    stale_after_minutes: float = Field(default=120.0, ge=0)
    """A participant not yet through the trials (allocated, consented, started) with no
    activity for this many minutes is marked ``abandoned`` and frees its condition slot
    (checked by the trainer's scheduler); 0 never does."""

    payment: Payment = Payment()
    """Base pay and bonus rule."""

    mturk: Mturk = Mturk()
    """The HIT ``assistlab mturk create-hit`` posts."""

    prolific: Prolific = Prolific()
    """The Prolific study ``assistlab prolific create-study`` makes."""

    review: Review = Review()
    """Which submissions may be rejected, and what rejected and bonused workers read."""

    consent: Consent = Consent()
    """What the consent page says: the study, its duration, who runs it."""
    instructions: Instructions = Instructions()
    """More instructions from the study, after the bundled ones."""
    attention: Attention = Attention()
    """The controls check and the idle prompt (both off by default)."""

    training: Training = Training()
    """The live trainer's schedule and acceptance rule (docs/trainer.md)."""

    survey: list[SurveyItem] = Field(default_factory=_default_survey)
    """The end-of-study questions, in order."""

    completion_code: str | None = Field(default=None, min_length=1, max_length=100)
    """Code shown at the end for Prolific participants to paste."""

    prolific_completion_url: str | None = Field(default=None, pattern=r"^https?://\S+$")
    """Where Prolific participants are redirected at the end."""

    max_steps: int = Field(default=WorldConfig().max_steps, ge=1)
    """User inputs after which a trial ends as failed."""

    @field_validator("survey")
    @classmethod
    def _unique_survey_ids(cls, items: list[SurveyItem]) -> list[SurveyItem]:
        _unique([item.id for item in items], "survey ids")
        return items

    @model_validator(mode="after")
    def _within_splits_evenly(self) -> Self:
        n = len(self.conditions)
        if self.design == "within" and self.trials_per_participant % n:
            raise ValueError(
                f"trials_per_participant ({self.trials_per_participant}) must be a multiple "
                f"of the {n} conditions under design = 'within'"
            )
        return self

    @model_validator(mode="before")
    @classmethod
    def _planned_steps_read_keys_as_they_come(cls, data: Any) -> Any:
        """With ``planned_steps = true`` the defaults are ``typed_ahead = 'apply'`` and
        ``[training] unseen = 'response'``, the reading that keeps the benefit on such a
        page (docs/results.md, "A page that draws before the server answers": price and
        perceived there keep 36% for a fast typist at 150 ms and do worse than direct at
        300 ms); a study file that sets either keeps its own."""
        if not isinstance(data, dict) or data.get("planned_steps") is not True:
            return data
        data = {**data}
        data.setdefault("typed_ahead", "apply")
        training = data.get("training")
        if training is None:
            data["training"] = {"unseen": "response"}
        elif isinstance(training, dict):
            data["training"] = {"unseen": "response", **training}
        elif isinstance(training, Training) and "unseen" not in training.model_fields_set:
            data["training"] = training.model_copy(update={"unseen": "response"})
        return data

    @model_validator(mode="after")
    def _perceived_needs_a_typed_ahead_policy(self) -> Self:
        assisted = any(c != "direct" for c in self.conditions)
        if assisted and self.typed_ahead == "apply" and self.training.unseen == "perceived":
            raise ValueError(
                "typed_ahead = 'apply' with [training] unseen = 'perceived' is refused: the "
                "learner would learn that workers accept switches while assistance keeps "
                "switching into keys they typed before seeing them (in simulation, at 150 "
                "ms, that cost 2.3 times the whole benefit of assistance: docs/results.md, "
                "'What the worker saw'); set typed_ahead = 'hold' or 'price', or [training] "
                "unseen = 'response' (the paper's reading)"
            )
        return self

    @model_validator(mode="after")
    def _planned_steps_plan_what_they_can(self) -> Self:
        if self.planned_steps and self.typed_ahead == "hold":
            raise ValueError(
                "planned_steps = true with typed_ahead = 'hold' is refused: 'hold' reads "
                "the keys waiting on the page when a key is sent, which a planned step "
                "does not wait for; set typed_ahead = 'apply' or 'price'"
            )
        if self.planned_steps and self.training.explore_budget > 0:
            raise ValueError(
                "planned_steps = true with [training] explore_budget > 0 is refused: an "
                "exploratory switch is drawn when the key is applied, not planned; set "
                "explore_budget = 0 or planned_steps = false"
            )
        return self

    def survey_for(self, condition: str | None) -> list[SurveyItem]:
        """The survey items a participant is asked, in order: ``condition`` is theirs
        (``participant.condition``: one name, or the within-subject order comma-joined;
        None before one is assigned: every item)."""
        played = condition.split(",") if condition else self.conditions
        return [item for item in self.survey if item.asked(played)]

    def feature_set(self) -> FeatureSet:
        """The learned model's features at ``feature_memory``: what model version 0
        records (and every version fitted from it)."""
        names = expand_features(self.features, self.feature_memory)
        return FeatureSet(names=names, memory=self.feature_memory)

    def world_config(self) -> WorldConfig:
        """The engine's world constants for this study's trials."""
        return WorldConfig(max_steps=self.max_steps)

    def grid_maps(self) -> dict[str, GridMap]:
        """The study's maps by their entry in ``maps`` (parses them: call once)."""
        return {ref: load_map(ref) for ref in self.maps}

    def to_toml(self) -> str:
        """The study as a study file; ``parse_study(c.to_toml(), ...) == c``."""
        data = self.model_dump(mode="json", exclude_none=True)
        names = (
            "payment",
            "mturk",
            "prolific",
            "review",
            "consent",
            "instructions",
            "attention",
            "training",
        )
        tables = {k: data.pop(k) for k in (*names, "survey")}
        lines = [f"{k} = {_toml_value(v)}" for k, v in data.items()]
        for name in names:
            lines += ["", f"[{name}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in tables[name].items()]
        for item in tables["survey"]:
            lines += ["", "[[survey]]", *(f"{k} = {_toml_value(v)}" for k, v in item.items())]
        if not tables["survey"]:
            lines.insert(len(data), "survey = []")
        return "\n".join(lines) + "\n"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # also a valid TOML basic string
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as a TOML value")


def parse_study(text: str, *, source: str, base_dir: Path | None = None) -> StudyConfig:
    """Validate a study file's text; ``source`` names it in errors, relative map paths
    start from ``base_dir`` (default: the working directory)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        match = _TOML_POSITION.match(str(exc))
        if match is None:
            raise StudyConfigError(source, [("", f"invalid TOML: {exc}")]) from None
        line, col = int(match["line"]), int(match["col"])
        msg = f"invalid TOML: {match['msg'][:1].lower()}{match['msg'][1:]}"
        raise StudyConfigError(source, [("", msg)], line=line, column=col) from None
    try:
        return StudyConfig.model_validate(data, context={_BASE_DIR: base_dir})
    except ValidationError as exc:
        problems = [(_field_path(e["loc"]), _message(e)) for e in exc.errors()]
        raise StudyConfigError(source, problems) from None


def load_study(path: Path) -> StudyConfig:
    """Read and validate a study file; map paths in it are relative to its folder."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise StudyConfigError(str(path), [("", f"cannot read the study file: {reason}")]) from None
    return parse_study(text, source=str(path), base_dir=Path(path).parent)


def demo_study() -> StudyConfig:
    """The bundled demo study (``server/study/demo.toml``)."""
    text = resources.files("server.study").joinpath(DEMO_FILE).read_text("utf-8")
    return parse_study(text, source=DEMO_FILE)


def _field_path(loc: tuple[int | str, ...]) -> str:
    return ".".join(str(part) for part in loc)


def _message(error: Any) -> str:
    kind, msg = error["type"], str(error["msg"])
    if kind == "extra_forbidden":
        return "unknown field (see docs/study-config.md for the valid ones)"
    if kind == "missing":
        return "required field is missing"
    if kind == "value_error":
        return msg.removeprefix("Value error, ")
    return msg[:1].lower() + msg[1:]
