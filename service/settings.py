"""All service configuration in one pydantic-settings object (env vars prefixed `DA_`).

The embedded defaults start a one-machine lab with no setup: SQLite (WAL) in the data directory, local
worker processes, the rule-based LLM stub and the built-in `mini` model. Every limit the API enforces
lives here so an operator can see and change them in one place.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

ExecutorName = Literal["inline", "local", "ray", "none"]
LogFormat = Literal["text", "json"]


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DA_", extra="ignore")

    # --- storage -------------------------------------------------------------------------------
    data_dir: Path = Field(default_factory=lambda: Path.home() / ".dalab")
    database_url: str | None = None  # None -> sqlite file `dalab.db` in data_dir

    # --- server --------------------------------------------------------------------------------
    host: str = "127.0.0.1"  # loopback unless told otherwise: the API holds research data
    port: int = Field(default=8000, ge=0, le=65535)
    log_level: str = "info"
    log_format: LogFormat = "text"  # `json`: one object per line with campaign_id / job_id (log shippers)

    # --- execution -----------------------------------------------------------------------------
    # `inline`: a worker thread inside the API process (tests); `local`: N spawned processes;
    # `ray`: a driver loop claims jobs and runs them on long-lived Ray actors (one per job slot);
    # `none`: the API only queues and external `dalab worker`s (any machine) run the jobs.
    executor: ExecutorName = "local"
    workers: int = Field(default=2, ge=1, le=256)
    lease_s: float = Field(default=60.0, gt=0)
    heartbeat_s: float = Field(default=10.0, gt=0)
    poll_s: float = Field(default=0.5, gt=0)
    max_attempts: int = Field(default=3, ge=1, le=100)
    retry_backoff_s: float = Field(default=2.0, ge=0)  # doubled per attempt
    reap_every_s: float = Field(default=5.0, gt=0)
    # Ray (`executor="ray"`): None starts a local Ray with `ray_num_cpus` CPUs (default: `workers`);
    # an address ("auto", "host:6379", "ray://host:10001") joins an existing cluster.
    ray_address: str | None = None
    ray_num_cpus: int | None = Field(default=None, ge=1)
    ray_max_actors: int | None = Field(default=None, ge=1)  # None: cluster CPUs / ray_job_cpus
    ray_job_cpus: float = Field(default=1.0, gt=0)  # per job, unless the campaign's `resources` says
    ray_job_gpus: float = Field(default=0.0, ge=0)
    # Extra modules imported by every worker so they can register job runners (plugins, test doubles).
    runner_plugins: Annotated[list[str], NoDecode] = Field(default_factory=list)

    # --- engine defaults -----------------------------------------------------------------------
    model_id: str = "mini"
    policy: str = "ours"  # a shipped policy name or a registered one

    # --- LLM -----------------------------------------------------------------------------------
    llm_base_url: str | None = None  # None -> offline rule-based stub
    llm_model: str = "gpt-4o-mini"
    llm_api_key: str | None = None
    llm_timeout_s: float = Field(default=30.0, gt=0)
    llm_deadline_s: float = Field(default=120.0, gt=0)
    llm_max_retries: int = Field(default=3, ge=0, le=20)

    # --- limits (each violation answers a 4xx that names the limit) ----------------------------
    max_upload_bytes: int = Field(default=20 * 1024 * 1024, gt=0)
    max_image_pixels: int = Field(default=4096 * 4096, gt=0)
    max_frames: int = Field(default=16, gt=0)
    max_concepts: int = Field(default=64, gt=0)
    max_concept_chars: int = Field(default=60, gt=0)
    max_campaign_jobs: int = Field(default=5000, gt=0)
    exhaustive_subset_cap: int = Field(default=64, gt=0)  # subsets enumerated exhaustively up to this
    write_rate_per_minute: int = Field(default=120, gt=0)  # per API key, POST/PUT/DELETE
    page_size_max: int = Field(default=500, gt=0)

    # --- security ------------------------------------------------------------------------------
    bootstrap_key_file: Path | None = None  # None -> data_dir / "admin.key"

    @field_validator("database_url", "llm_base_url", "llm_api_key", "ray_address", mode="before")
    @classmethod
    def _blank_is_unset(cls, value: object) -> object:
        # Compose files pass `DA_LLM_BASE_URL=${DA_LLM_BASE_URL:-}`: an empty variable means "not set".
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("runner_plugins", mode="before")
    @classmethod
    def _split_plugins(cls, value: object) -> object:
        # Env vars carry a comma-separated list; pydantic-settings would otherwise demand JSON.
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @model_validator(mode="after")
    def _check_heartbeat(self) -> Settings:
        if self.heartbeat_s >= self.lease_s:
            raise ValueError(
                f"heartbeat_s ({self.heartbeat_s}) must be smaller than lease_s ({self.lease_s}), "
                "or every lease expires between heartbeats"
            )
        return self

    @property
    def resolved_database_url(self) -> str:
        return self.database_url or f"sqlite:///{self.data_dir / 'dalab.db'}"

    @property
    def resolved_key_file(self) -> Path:
        return self.bootstrap_key_file or self.data_dir / "admin.key"

    @property
    def artifacts_dir(self) -> Path:
        return self.data_dir / "artifacts"


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings from the environment (tests build `Settings(...)` directly)."""
    return Settings()
