"""Request and response models: the OpenAPI contract, kept separate from the ORM tables."""

from __future__ import annotations

import datetime as dt
import math
from typing import Any, Generic, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

CampaignKind = Literal["debug", "augment", "cross_modal", "probe", "counterfactual"]
CAMPAIGN_KINDS: tuple[str, ...] = CampaignKind.__args__  # type: ignore[attr-defined]
CampaignStatus = Literal["queued", "planning", "running", "cancelling", "succeeded", "failed", "cancelled"]
JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
TERMINAL_CAMPAIGN = ("succeeded", "failed", "cancelled")

# The paper's Table II thresholds; None = replace every patch (pure text), inf = never (pure image).
PAPER_THRESHOLDS: tuple[float | None, ...] = (None, 0.03, 0.05, 0.08, 0.10, 0.20, math.inf)

T = TypeVar("T")


class Page(BaseModel, Generic[T]):
    items: list[T]
    next_cursor: str | None = Field(description="pass as `cursor` for the next page; null on the last page")


class Problem(BaseModel):
    """RFC 9457 problem details."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    instance: str | None = None
    limit: str | None = Field(default=None, description="the name of the limit that was exceeded, if any")


# --- campaigns ---------------------------------------------------------------------------------


class JobResources(BaseModel):
    """What one job of the campaign reserves on a Ray cluster; the local executors ignore it."""

    model_config = ConfigDict(extra="forbid")

    cpus: float | None = Field(default=None, gt=0, le=256, description="null: the server's DA_RAY_JOB_CPUS")
    gpus: float | None = Field(default=None, ge=0, le=16, description="null: the server's DA_RAY_JOB_GPUS")


class CampaignCreate(BaseModel):
    """A campaign request. Fields that do not apply to `kind` are rejected, not ignored."""

    model_config = ConfigDict(extra="forbid")

    kind: CampaignKind
    name: str = Field(default="", max_length=200)
    scenario: str | None = Field(default=None, description="scenario code the concepts describe; default: ID")
    scenarios: list[str] | None = Field(default=None, description="augment: scenarios to evaluate on")
    model: str | None = Field(default=None, description="model id; default: the server's DA_MODEL_ID")
    policy: str | None = Field(default=None, description="policy name; default: the server's DA_POLICY")
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    trials: int = Field(default=10, ge=1, le=1000)
    horizon_s: float = Field(default=20.0, gt=0, le=600)
    n_concepts: int = Field(default=6, ge=1, le=64, description="concepts asked of the LLM")
    concepts: list[str] | None = Field(default=None, description="explicit source concepts (skips the LLM)")
    targets: list[str] | None = Field(
        default=None, description="augment: replacement concepts (skips the LLM)"
    )
    swap: dict[str, str] | None = Field(default=None, description="counterfactual: source -> target map")
    threshold: float | None = Field(
        default=None, ge=0, description="similarity a patch needs to be swapped; null: swap every match"
    )
    thresholds: list[float | None] | None = Field(
        default=None, description="cross_modal: thresholds to sweep"
    )
    clusters: int = Field(default=8, ge=2, le=64, description="probe: K of K-means")
    budget: int | None = Field(default=None, ge=1, description="most subset jobs when not exhaustive")
    filter_unmatched: bool = Field(default=True, description="drop concepts never matched on sample frames")
    resources: JobResources | None = Field(default=None, description="per-job CPUs/GPUs on the ray executor")
    dry_run: bool = False

    @field_validator("thresholds")
    @classmethod
    def _thresholds_in_range(cls, values: list[float | None] | None) -> list[float | None] | None:
        for value in values or []:
            if value is not None and not (math.isinf(value) or 0 <= value <= 1):
                raise ValueError(
                    f"thresholds: {value} is outside [0, 1]; use null, a cosine in [0, 1], or inf"
                )
        return values

    @model_validator(mode="after")
    def _fields_match_kind(self) -> CampaignCreate:
        only = {
            "swap": ("counterfactual",),
            "thresholds": ("cross_modal",),
            "targets": ("augment",),
            "scenarios": ("augment", "counterfactual", "cross_modal"),
        }
        for field, kinds in only.items():
            if getattr(self, field) is not None and self.kind not in kinds:
                raise ValueError(f"{field} applies to kinds {list(kinds)}, not to {self.kind!r}")
        if self.kind == "counterfactual" and not self.swap:
            raise ValueError(
                "swap: a counterfactual campaign needs a source -> target map, e.g. {'car': 'deer'}"
            )
        return self

    def idempotency_view(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


class ConceptSetOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int | None = None
    role: str
    concepts: list[str]
    removed: list[dict[str, str]]
    provenance: dict[str, Any]


class Progress(BaseModel):
    total: int
    queued: int
    running: int
    succeeded: int
    failed: int
    cancelled: int

    @property
    def finished(self) -> int:
        return self.succeeded + self.failed + self.cancelled


class CampaignOut(BaseModel):
    id: int
    name: str
    kind: str
    status: CampaignStatus
    stage: int
    model: str
    policy: str
    seed: int
    request: dict[str, Any]
    error: str | None
    progress: Progress
    created_at: dt.datetime
    updated_at: dt.datetime
    finished_at: dt.datetime | None
    links: dict[str, str]


class PlannedJob(BaseModel):
    key: str
    kind: str
    stage: int
    label: str
    config: dict[str, Any]


class DryRunOut(BaseModel):
    kind: str
    job_count: int
    concept_sets: list[ConceptSetOut]
    jobs: list[PlannedJob]


class CancelOut(BaseModel):
    campaign_id: int
    status: str
    cancelled: int
    stopping: int


class ResumeIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    retry_failed: bool = False


# --- jobs and results --------------------------------------------------------------------------


class JobOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    campaign_id: int
    key: str
    kind: str
    stage: int
    status: JobStatus
    attempt: int
    max_attempts: int
    lease_owner: str | None
    lease_expires_at: dt.datetime | None
    cancel_requested: bool
    error: str | None
    config: dict[str, Any]
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None


class ResultOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    job_id: int
    job_key: str
    campaign_id: int
    attempt: int
    soft_success: float | None
    params: dict[str, Any]
    metrics: dict[str, Any]
    provenance: dict[str, Any]
    created_at: dt.datetime


class ArtifactOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    campaign_id: int | None
    job_id: int | None
    kind: str
    name: str
    media_type: str
    size_bytes: int
    created_at: dt.datetime


# --- registry ----------------------------------------------------------------------------------


class ModelIn(BaseModel):
    model_config = ConfigDict(extra="forbid", protected_namespaces=())
    model_id: str = Field(min_length=1, max_length=200)
    family: Literal["clip", "siglip"]
    source: str = Field(min_length=1, max_length=500, description="local directory or explicit hub id")
    description: str = ""


class ModelOut(BaseModel):
    model_config = ConfigDict(protected_namespaces=())
    model_id: str
    family: str | None
    source: str
    builtin: bool
    description: str = ""


class PolicyIn(BaseModel):
    model_config = ConfigDict(extra="forbid", protected_namespaces=())
    name: str = Field(min_length=1, max_length=200)
    model_id: str = Field(min_length=1, max_length=200)
    checkpoint: str = Field(min_length=1, max_length=500)
    description: str = ""


class PolicyOut(BaseModel):
    model_config = ConfigDict(from_attributes=True, protected_namespaces=())
    name: str
    model_id: str
    checkpoint: str
    description: str
    builtin: bool = False


class KeyIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=100)
    scopes: list[Literal["read", "write", "admin"]] = Field(min_length=1)


class KeyOut(BaseModel):
    id: int
    name: str
    prefix: str
    scopes: list[str]
    secret: str | None = Field(default=None, description="only in the response that created the key")


# --- concepts, features, simulation ------------------------------------------------------------


class EncodeIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    texts: list[str] = Field(min_length=1)
    model: str | None = None
    template: str | None = Field(default=None, description="e.g. 'a photo of a {}.'")


class EncodeOut(BaseModel):
    model: str
    dim: int
    embeddings: list[list[float]]


class ConceptMapOut(BaseModel):
    model: str
    concepts: list[str]
    grid: tuple[int, int]
    frames: list[dict[str, Any]] = Field(description="per frame: `labels` (H' x W' concept index), `scores`")


class FeaturesOut(BaseModel):
    model: str
    method: str
    grid: tuple[int, int]
    dim: int
    text_aligned: bool
    features: list[Any] = Field(description="(B, H', W', D) nested lists")


class SimulateOut(BaseModel):
    model: str
    swap: dict[str, str]
    threshold: float | None
    grid: tuple[int, int]
    replaced_fraction: list[float]
    replaced_by_concept: dict[str, int]


class HealthOut(BaseModel):
    status: Literal["ok"]
    version: str
    database: str
    executor: str
