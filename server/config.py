"""The server's settings: one :class:`Settings`, read from the environment.

Every field is read from ``ASSISTLAB_<FIELD>`` (case-insensitive); the database URL is
also accepted as plain ``DATABASE_URL``, the name hosting platforms set. Each field and
its variable is documented in ``docs/settings.md`` (a test keeps the two in step). Tests
do not touch the environment: they build ``Settings(...)`` and pass it to
``create_app``.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal, Self

from pydantic import AliasChoices, Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

ENV_PREFIX = "ASSISTLAB_"
PLACEHOLDER_SECRET = "change-me"
MIN_SECRET_LENGTH = 32
# a random 32-character key has about 24 different characters; 'a' * 32 has one
MIN_SECRET_DISTINCT = 12


class Settings(BaseSettings):
    """How one server process runs; see ``docs/settings.md``."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        env_ignore_empty=True,  # ASSISTLAB_STUDY_FILE= means "not set", not Path("")
        extra="forbid",
        frozen=True,
        hide_input_in_errors=True,  # the input holds the secret key
        populate_by_name=True,
        use_attribute_docstrings=True,
    )

    env: Literal["development", "test", "production"] = "development"
    """Where the server runs. In ``production`` a placeholder or short secret key is
    refused at start-up."""

    database_url: str = Field(
        default="sqlite:///./assistlab.db",
        validation_alias=AliasChoices("ASSISTLAB_DATABASE_URL", "DATABASE_URL", "database_url"),
    )
    """SQLAlchemy URL of the database: an SQLite file by default, or
    ``postgresql+psycopg://user:password@host/db``. ``ASSISTLAB_DATABASE_URL`` wins over
    ``DATABASE_URL`` when both are set."""

    secret_key: str = Field(default=PLACEHOLDER_SECRET, repr=False)
    """Key that signs participant session tokens. In production: at least 32 characters,
    12 of them different, and not the placeholder; e.g. ``python -c "import secrets;
    print(secrets.token_urlsafe(48))"``."""

    study_file: Path | None = None
    """A study configuration file (TOML, ``docs/study-config.md``); unset means the
    bundled demo study."""

    host: str = "127.0.0.1"
    """Interface ``assistlab serve`` listens on; ``0.0.0.0`` for all interfaces."""

    port: int = Field(default=8000, ge=0, le=65535)
    """TCP port ``assistlab serve`` listens on (0: any free port)."""

    workers: int = Field(default=1, ge=1)
    """Number of app processes ``assistlab serve`` starts."""

    max_frame_bytes: int = Field(default=4096, ge=64)
    """Largest websocket frame a client may send, in bytes; a larger one gets an error
    frame."""

    min_key_interval_ms: int = Field(default=30, ge=0)
    """Keypresses closer together than this, in milliseconds, are faster than a human can
    press and are refused with an error frame (0 turns the check off)."""

    hello_timeout_seconds: float = Field(default=5.0, gt=0)
    """Seconds a new game socket has to send ``hello`` before it is closed (4408)."""

    idle_timeout_seconds: float = Field(default=60.0, gt=0)
    """A game socket that sends no frame for this many seconds is closed (4408); the page
    pings after every second without a frame, so only a dead client is."""

    max_frames_per_second: float = Field(default=50.0, gt=0)
    """Frames of one game socket per second, of any type (a burst of twice as many
    passes); past it a frame gets the ``rate_limited`` error and is dropped."""

    max_events_per_minute: int = Field(default=120, ge=1)
    """``event`` frames of one game socket per minute; past it they are not stored."""

    max_event_bytes: int = Field(default=1024, ge=2)
    """Largest ``data`` of an ``event`` frame, as JSON, in bytes."""

    max_sockets_per_participant: int = Field(default=4, ge=1)
    """Open game sockets of one participant in one app process; past it a ``hello`` gets
    ``too_many_sockets`` and close 4429."""

    claim_poll_seconds: float = Field(default=1.0, gt=0)
    """How often an app process checks that its game sockets still hold their claims
    (a newer socket in another process, a retired token); on PostgreSQL a notification
    also closes them at once."""

    write_batch_ms: float = Field(default=5.0, gt=0, le=1000)
    """The keypress writer stores what is pending from all sockets every this many
    milliseconds (a trial's last key included)."""

    write_batch_rows: int = Field(default=256, ge=1)
    """...or as soon as this many step rows are pending."""

    game_threads: int = Field(default=4, ge=1, le=64)
    """Threads for the game sockets' units of work (a hello, the move to the next trial,
    a resync); few, so that they leave the GIL to the event loop that applies keys."""

    public_url: str | None = None
    """The URL participants reach the server at (e.g. ``https://study.example.org``):
    the pages' scripts and styles load from it when set, from root-relative paths
    otherwise (never from the request's ``Host`` header)."""

    # --- limits (docs/settings.md, "Limits") ---
    join_rate_limit: str = "30/minute;300/hour"
    """Joins (``POST /api/join``) one client address may make, per app process, as
    ``limits`` rate strings separated by ``;`` (``N/second|minute|hour|day``); past it
    429 with ``Retry-After``. ``off`` turns it off (the bots' and benchmarks' servers)."""

    max_body_bytes: int = Field(default=65536, ge=1024)
    """Largest HTTP request body, in bytes; a larger one is refused with 413, unread
    when it declares its length."""

    body_timeout_seconds: float = Field(default=10.0, gt=0)
    """A request body that has not fully arrived this many seconds after its head gets
    408."""

    header_timeout_seconds: float = Field(default=10.0, gt=0)
    """A connection that has not sent a whole request head this many seconds after it
    opened (or after its last response) is closed with 408."""

    max_header_bytes: int = Field(default=16384, ge=1024)
    """Largest request head (request line and headers), in bytes; past it 431 and close."""

    keep_alive_seconds: float = Field(default=5.0, gt=0)
    """An idle keep-alive connection is closed after this many seconds."""

    limit_concurrency: int = Field(default=2000, ge=1)
    """Open connections and running requests of one app process (game sockets count);
    past it new requests get 503. Keep it below the process's open-file limit, which
    ``assistlab serve`` raises to its hard limit at start."""

    sqlite_synchronous: Literal["normal", "full"] = "normal"
    """SQLite's ``synchronous`` pragma (WAL mode): ``full`` makes every acknowledged key
    survive a power cut or an OS crash; ``normal`` survives a crash of the server
    process but may lose the last acknowledged keys to a power cut (faster commits)."""

    trainer: Literal["embedded", "off"] = "embedded"
    """``embedded``: every app process runs the live trainer's scheduler (a lease lets one
    fit at a time; the fit runs in a child process). ``off``: this process never fits;
    run ``assistlab trainer`` on its own (docker-compose does)."""

    trainer_poll_seconds: float = Field(default=2.0, gt=0)
    """How often the trainer checks whether a fit is due, in seconds."""

    trainer_lease_seconds: float = Field(default=30.0, gt=0)
    """How long a trainer's lease lasts without renewal; a killed trainer's lease frees
    itself after this long (renewed every third of it while a fit runs)."""

    model_poll_seconds: float = Field(default=1.0, gt=0)
    """How often an app process checks for a newly activated model version (PostgreSQL
    also notifies at once); a new version serves within this plus its warm-up."""

    # --- logs and metrics
    log_format: Literal["text", "json"] = "text"
    """How ``assistlab serve`` writes its logs: ``text`` (uvicorn's lines) or ``json``
    (one object a line: time, level, logger, message; access lines also method, path,
    status, duration_ms, client). Paths never carry their query string
    (docs/monitoring.md)."""

    # --- the commands' credentials
    admin_token: SecretStr | None = Field(default=None, repr=False)
    """A write-scope API token (``assistlab admin create-token --scope write``) that
    ``assistlab export --raw-worker-ids`` uses when ``--token`` is not given."""

    prolific_api_token: SecretStr | None = Field(
        default=None,
        repr=False,
        validation_alias=AliasChoices(
            "ASSISTLAB_PROLIFIC_API_TOKEN", "PROLIFIC_API_TOKEN", "prolific_api_token"
        ),
    )
    """Prolific's API token, for ``assistlab prolific`` (docs/prolific.md); Prolific's
    own name for it, ``PROLIFIC_API_TOKEN``, is accepted too."""

    def environ(self) -> dict[str, str]:
        """Every field as the ``ASSISTLAB_<FIELD>`` variable that gives it back: what
        ``assistlab serve --workers N`` hands its worker processes, so that each builds
        the very settings the command resolved (a test reads them back). Unset optional
        fields are left out (they stay unset)."""
        out: dict[str, str] = {}
        for name in type(self).model_fields:
            value = getattr(self, name)
            if isinstance(value, SecretStr):
                value = value.get_secret_value()
            if value is not None:
                out[f"{ENV_PREFIX}{name.upper()}"] = str(value)
        return out

    @field_validator("database_url")
    @classmethod
    def _supported_database(cls, url: str) -> str:
        """Only the two backends the migrations are tested on."""
        scheme = url.split(":", 1)[0].split("+", 1)[0].lower()
        if "://" not in url or scheme not in ("sqlite", "postgresql", "postgres"):
            raise ValueError(
                f"unsupported database URL {url.split('@')[-1]!r}: use sqlite:///PATH or "
                "postgresql://user@host/db (postgresql+psycopg:// and postgres:// too)"
            )
        return url

    @field_validator("join_rate_limit")
    @classmethod
    def _rate(cls, value: str) -> str:
        if value.strip().lower() == "off":
            return "off"
        from limits import parse_many

        try:
            parse_many(value)
        except ValueError:
            raise ValueError(
                f"join_rate_limit {value!r} is not a rate: write e.g. '30/minute' or "
                "'30/minute;300/hour', or 'off'"
            ) from None
        return value

    @model_validator(mode="after")
    def _refuse_placeholder_secret(self) -> Self:
        if self.env == "production":
            if self.secret_key == PLACEHOLDER_SECRET:
                raise ValueError(
                    f"{ENV_PREFIX}SECRET_KEY is the placeholder {PLACEHOLDER_SECRET!r}; set "
                    f"it to a random string of at least {MIN_SECRET_LENGTH} characters "
                    "in production"
                )
            if len(self.secret_key) < MIN_SECRET_LENGTH:
                raise ValueError(
                    f"{ENV_PREFIX}SECRET_KEY is {len(self.secret_key)} characters; production "
                    f"needs at least {MIN_SECRET_LENGTH}"
                )
            if len(set(self.secret_key)) < MIN_SECRET_DISTINCT or self.secret_key.strip() == "":
                raise ValueError(
                    f"{ENV_PREFIX}SECRET_KEY has only {len(set(self.secret_key))} different "
                    f"characters: it does not look random (production needs at least "
                    f'{MIN_SECRET_DISTINCT}); make one with python -c "import secrets; '
                    'print(secrets.token_urlsafe(48))"'
                )
        return self


@lru_cache
def get_settings() -> Settings:
    """The settings from the environment, read once per process."""
    return Settings()
