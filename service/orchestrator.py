"""Campaigns: request -> concept sets (LLM + filtering) -> jobs in stages -> summary.

A campaign is created with one stage-0 `plan` job, so planning (LLM calls, rendering sample frames
for the "never matched" filter) runs on a worker, not in the request. The plan writes the concept
sets and every evaluation job; the last stage is one `summarize` job. `dry_run` runs the same
planner in the request and stores nothing.

Job keys are deterministic: sha256 over (job kind, config, code version), where the config holds
scenario, model, policy, seed, trials, horizon and the latent transform. Results are stored by key,
so re-running a campaign reuses every result already computed.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import io
import json
import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy import bindparam, func, select

from service.db.models import Artifact, Campaign, ConceptSet, Job, Result, utcnow
from service.jobs.queue import CONTROL_KINDS, ArtifactFile, JobOutput
from service.jobs.runners import PermanentJobError
from service.schemas import PAPER_THRESHOLDS, CampaignCreate, Progress

if TYPE_CHECKING:
    from sqlalchemy import Connection
    from sqlalchemy.orm import Session

    from service.db.session import Database
    from service.jobs.runners import JobContext
    from service.settings import Settings

AUGMENT_SOURCES = ("tree", "dark")  # the paper's augmentation targets (Table IV)
SAMPLE_FRAMES = 4  # frames rendered per scenario for the "never matched" concept filter


@lru_cache(maxsize=1)
def code_version() -> str:
    """Package version plus the git commit when running from a checkout (part of every job key)."""
    try:
        version = importlib.metadata.version("drive-anywhere-lab")
    except importlib.metadata.PackageNotFoundError:
        version = "0"
    from da_engine.version import git_commit  # a subprocess-only module: no torch import

    commit = git_commit()
    return f"{version}+{commit}" if commit else version


def job_key(kind: str, config: dict[str, Any], version: str) -> str:
    blob = json.dumps(
        {"kind": kind, "config": config, "code": version}, sort_keys=True, separators=(",", ":")
    )
    return hashlib.sha256(blob.encode()).hexdigest()


@dataclass
class PlannedJobSpec:
    kind: str
    stage: int
    label: str
    config: dict[str, Any]
    key: str = ""


@dataclass
class ConceptSetSpec:
    """A planned concept set; its fields are the `concept_sets` row's columns beside the campaign id."""

    role: str
    concepts: list[str]
    removed: list[dict[str, str]] = field(default_factory=list)
    provenance: dict[str, Any] = field(default_factory=dict)


@dataclass
class CampaignPlan:
    concept_sets: list[ConceptSetSpec]
    jobs: list[PlannedJobSpec]


class LimitError(ValueError):
    """A request exceeds a configured limit; `limit` names the setting."""

    def __init__(self, limit: str, message: str) -> None:
        super().__init__(message)
        self.limit = limit


class Planner:
    """Turns a `CampaignCreate` into concept sets and jobs. Needs the model (text embeddings, matching)."""

    def __init__(
        self,
        settings: Settings,
        llm: Any,
        model: Any,
        *,
        version: str | None = None,
        sample_features: Callable[[Any, Any], Any] | None = None,
    ) -> None:
        self.settings = settings
        self.llm = llm
        self.model = model
        self.version = version or code_version()
        self._sample_features = sample_features

    def plan(self, request: CampaignCreate, *, model_id: str, policy: str) -> CampaignPlan:
        from service import engine

        scenario = engine.scenario(request.scenario)
        base = {
            "model": model_id,
            "policy": policy,
            "trials": request.trials,
            "horizon_s": request.horizon_s,
            "seed": request.seed,
        }
        planner = getattr(self, f"_plan_{request.kind}")
        plan: CampaignPlan = planner(request, scenario, base)
        if len(plan.jobs) > self.settings.max_campaign_jobs:
            raise LimitError(
                "max_campaign_jobs",
                f"the campaign would queue {len(plan.jobs)} jobs, more than max_campaign_jobs="
                f"{self.settings.max_campaign_jobs}; lower budget, concepts or scenarios",
            )
        for job in plan.jobs:
            job.key = job_key(job.kind, job.config, self.version)
        # The summary's key covers its inputs, so two campaigns share it only if they share every job.
        inputs = hashlib.sha256(",".join(job.key for job in plan.jobs).encode()).hexdigest()
        last_stage = max((job.stage for job in plan.jobs), default=0)
        summary = PlannedJobSpec(
            "summarize", last_stage + 1, "summary", {"campaign_kind": request.kind, "inputs": inputs}
        )
        summary.key = job_key(summary.kind, summary.config, self.version)
        plan.jobs.append(summary)
        return plan

    # --- per kind -------------------------------------------------------------------------------
    def _plan_debug(self, request: CampaignCreate, scenario: Any, base: dict[str, Any]) -> CampaignPlan:
        from da_engine.analysis.subsets import design_size, enumerate_subsets
        from da_engine.latent import SubsetTransform

        sources = self._source_set(request, scenario)
        concepts = sources.concepts
        total = 2 ** len(concepts) - 1
        if request.budget is None and total <= self.settings.exhaustive_subset_cap:
            budget = None
        else:
            budget = min(
                total, request.budget or max(self.settings.exhaustive_subset_cap, design_size(len(concepts)))
            )
        subsets = enumerate_subsets(concepts, budget=budget, seed=request.seed)
        bank = self._bank(concepts)
        jobs = [self._eval("image features", scenario, base, None, {"subset": None})]
        for subset in subsets:
            transform = SubsetTransform(bank, list(subset)).to_config(include_embeddings=False)
            jobs.append(self._eval(" + ".join(subset), scenario, base, transform, {"subset": list(subset)}))
        return CampaignPlan([sources], jobs)

    def _plan_cross_modal(self, request: CampaignCreate, scenario: Any, base: dict[str, Any]) -> CampaignPlan:
        from da_engine.latent import CrossModalTransform

        sources = self._source_set(request, scenario)
        bank = self._bank(sources.concepts)
        thresholds = request.thresholds if request.thresholds is not None else list(PAPER_THRESHOLDS)
        jobs = []
        for code in self._scenario_codes(request, scenario):
            for threshold in thresholds:
                label = (
                    "null" if threshold is None else ("inf" if math.isinf(threshold) else f"{threshold:g}")
                )
                transform = CrossModalTransform(bank, threshold).to_config(include_embeddings=False)
                jobs.append(
                    self._eval(
                        f"{code} threshold {label}",
                        code,
                        base,
                        transform,
                        {"threshold": label, "scenario": code},
                    )
                )
        return CampaignPlan([sources], jobs)

    def _plan_counterfactual(
        self, request: CampaignCreate, scenario: Any, base: dict[str, Any]
    ) -> CampaignPlan:
        from da_engine.latent import SwapTransform

        assert request.swap is not None  # the schema requires it for this kind
        self._check_concepts(list(request.swap) + list(request.swap.values()), "swap")
        source_bank = self._bank(list(request.swap))
        target_bank = self._bank(list(dict.fromkeys(request.swap.values())))
        transform = SwapTransform(
            source_bank, target_bank, dict(request.swap), threshold=request.threshold, seed=request.seed
        ).to_config(include_embeddings=False)
        swap_label = ", ".join(f"{s} -> {t}" for s, t in request.swap.items())
        jobs = []
        for code in self._scenario_codes(request, scenario):
            jobs.append(
                self._eval(
                    f"{code} image features", code, base, None, {"variant": "baseline", "scenario": code}
                )
            )
            jobs.append(
                self._eval(
                    f"{code} {swap_label}", code, base, transform, {"variant": "swap", "scenario": code}
                )
            )
        sets = [
            ConceptSetSpec("source", list(request.swap), provenance={"origin": "request"}),
            ConceptSetSpec(
                "target", list(dict.fromkeys(request.swap.values())), provenance={"origin": "request"}
            ),
        ]
        return CampaignPlan(sets, jobs)

    def _plan_augment(self, request: CampaignCreate, scenario: Any, base: dict[str, Any]) -> CampaignPlan:
        from da_engine.latent import SwapTransform
        from da_engine.world.scenario import PAPER_SCENARIOS
        from service.llm import target_concepts

        sources = list(request.concepts or AUGMENT_SOURCES)
        self._check_concepts(sources, "concepts")
        if request.targets is not None:
            self._check_concepts(request.targets, "targets")
            targets = ConceptSetSpec("target", list(request.targets), provenance={"origin": "request"})
        else:
            answer = target_concepts(
                self.llm, engine_facets(scenario), request.n_concepts, purpose="non_drivable"
            )
            concepts, repeats = _distinct(answer.parsed.concepts)
            targets = ConceptSetSpec("target", concepts, repeats, _llm_provenance(answer))
        transform = SwapTransform(
            self._bank(sources),
            self._bank(targets.concepts),
            "random",
            threshold=request.threshold,
            seed=request.seed,
        ).to_config(include_embeddings=False)
        train_base = {"model": base["model"], "scenario": scenario.code, "seed": request.seed}
        trained = {
            "baseline": PlannedJobSpec(
                "train", 1, "train without augmentation", {**train_base, "augment": None}
            ),
            "augmented": PlannedJobSpec(
                "train", 1, "train with language augmentation", {**train_base, "augment": transform}
            ),
        }
        for spec in trained.values():
            spec.key = job_key(spec.kind, spec.config, self.version)
        codes = request.scenarios or [sc.code for sc in PAPER_SCENARIOS.values()]
        jobs = list(trained.values())
        for variant, spec in trained.items():
            for code in dict.fromkeys(codes):
                config = {
                    **base,
                    "policy": {"trained_by": spec.key},
                    "scenario": engine_code(code),
                    "transform": None,
                    "params": {"variant": variant, "scenario": engine_code(code)},
                }
                jobs.append(PlannedJobSpec("swap_eval", 2, f"{variant} on {code}", config))
        sets = [
            ConceptSetSpec(
                "source", sources, provenance={"origin": "request" if request.concepts else "paper"}
            ),
            targets,
        ]
        return CampaignPlan(sets, jobs)

    def _plan_probe(self, request: CampaignCreate, scenario: Any, base: dict[str, Any]) -> CampaignPlan:
        sources = self._source_set(request, scenario)
        config = {
            **base,
            "scenario": scenario.code,
            "clusters": request.clusters,
            "concepts": sources.concepts,
        }
        return CampaignPlan([sources], [PlannedJobSpec("probe", 1, f"probe {scenario.code}", config)])

    # --- helpers ----------------------------------------------------------------------------------
    def _eval(
        self,
        label: str,
        scenario: Any,
        base: dict[str, Any],
        transform: dict[str, Any] | None,
        params: dict[str, Any],
    ) -> PlannedJobSpec:
        code = scenario if isinstance(scenario, str) else scenario.code
        return PlannedJobSpec(
            "swap_eval", 1, label, {**base, "scenario": code, "transform": transform, "params": params}
        )

    def _scenario_codes(self, request: CampaignCreate, scenario: Any) -> list[str]:
        return list(dict.fromkeys(engine_code(c) for c in (request.scenarios or [scenario.code])))

    def _bank(self, concepts: Sequence[str]) -> Any:
        from da_engine.latent import ConceptBank

        return ConceptBank.from_model(self.model, list(concepts))

    def _check_concepts(self, concepts: Sequence[str], name: str) -> None:
        if len(concepts) > self.settings.max_concepts:
            raise LimitError(
                "max_concepts",
                f"{name}: {len(concepts)} concepts, more than max_concepts={self.settings.max_concepts}",
            )
        long = [c for c in concepts if len(c) > self.settings.max_concept_chars]
        if long:
            raise LimitError(
                "max_concept_chars",
                f"{name}: concepts longer than max_concept_chars={self.settings.max_concept_chars}: {long}",
            )
        blank = [c for c in concepts if not c.strip()]
        if blank:
            raise ValueError(f"{name}: concepts must be non-blank strings")

    def _source_set(self, request: CampaignCreate, scenario: Any) -> ConceptSetSpec:
        """Source concepts from the request or the LLM, filtered with a reason per removal."""
        from da_engine.analysis.concepts import count_matches, filter_concepts
        from da_engine.latent import ConceptBank
        from service.llm import source_concepts

        if request.concepts is not None:
            self._check_concepts(request.concepts, "concepts")
            raw, provenance = list(request.concepts), {"origin": "request"}
        else:
            answer = source_concepts(self.llm, engine_facets(scenario), request.n_concepts)
            raw, provenance = list(answer.parsed.concepts), _llm_provenance(answer)
        raw, repeats = _distinct(raw)  # before any concept bank: a bank refuses repeats
        counts = None
        if request.filter_unmatched:
            features = self._features_for(scenario)
            counts = count_matches(features, ConceptBank.from_model(self.model, raw))
            provenance["matched_patches"] = counts
        result = filter_concepts(
            raw,
            lambda texts: self.model.encode_text(texts),
            class_names=[scenario.scene, f"{scenario.scene} road scene"],
            match_counts=counts,
        )
        if not result.kept:
            reasons = "; ".join(f"{r.concept!r}: {r.reason} ({r.detail})" for r in result.removed)
            raise PermanentJobError(f"every source concept was filtered out: {reasons}")
        removed = repeats + [
            {"concept": r.concept, "reason": r.reason, "detail": r.detail} for r in result.removed
        ]
        return ConceptSetSpec("source", list(result.kept), removed, provenance)

    def _features_for(self, scenario: Any) -> Any:
        if self._sample_features is not None:
            return self._sample_features(self.model, scenario)
        from service import engine

        return engine.sample_features(self.model, scenario, SAMPLE_FRAMES)


def _distinct(concepts: Sequence[str]) -> tuple[list[str], list[dict[str, str]]]:
    """`concepts` without repeats that differ only by case or spacing (LLMs repeat concepts that way and
    a concept bank refuses them), first spelling kept, and a removal record for each repeat."""
    first: dict[str, str] = {}
    removed = []
    for concept in concepts:
        folded = " ".join(concept.split()).casefold()
        if folded in first:
            detail = f"same text as {first[folded]!r}"
            removed.append({"concept": concept, "reason": "near_duplicate", "detail": detail})
        else:
            first[folded] = concept
    return list(first.values()), removed


def engine_facets(scenario: Any) -> dict[str, str]:
    return {key: getattr(scenario, key) for key in ("scene", "season", "weather", "time", "actor")}


def engine_code(code: str) -> str:
    from service import engine

    return engine.scenario(code).code


def _llm_provenance(answer: Any) -> dict[str, Any]:
    return {
        "origin": "llm",
        "model": answer.model,
        "cache_key": answer.cache_key,
        "cached": answer.cached,
        "task": answer.task,
        "template_version": answer.template_version,
    }


# --- persistence -----------------------------------------------------------------------------------


def create_campaign(
    session: Session, request: CampaignCreate, settings: Settings, owner_key_id: int | None
) -> Campaign:
    """Insert the campaign and its stage-0 plan job (the caller commits)."""
    model_id = request.model or settings.model_id
    policy = request.policy or settings.policy
    campaign = Campaign(
        name=request.name,
        kind=request.kind,
        status="queued",
        stage=0,
        request=request.model_dump(mode="json"),
        model_id=model_id,
        policy=policy,
        seed=request.seed,
        owner_key_id=owner_key_id,
    )
    session.add(campaign)
    session.flush()
    plan_config = {"campaign_id": campaign.id}
    session.add(
        Job(
            campaign_id=campaign.id,
            key=job_key("plan", plan_config, code_version()),
            kind="plan",
            stage=0,
            config=plan_config,
            max_attempts=settings.max_attempts,
        )
    )
    session.flush()
    return campaign


def write_plan(session: Session, campaign: Campaign, plan: CampaignPlan, settings: Settings) -> None:
    """Store concept sets and jobs; jobs whose key already has a result start as succeeded (reused)."""
    session.add_all(ConceptSet(campaign_id=campaign.id, **asdict(spec)) for spec in plan.concept_sets)
    keys = [job.key for job in plan.jobs]
    reused: set[str] = set()
    for start in range(0, len(keys), 500):
        reused.update(
            session.scalars(select(Result.job_key).where(Result.job_key.in_(keys[start : start + 500])))
        )
    now = utcnow()
    rows = [
        dict(
            campaign_id=campaign.id,
            key=job.key,
            kind=job.kind,
            stage=job.stage,
            config={**job.config, "label": job.label},
            max_attempts=settings.max_attempts,
            status="succeeded" if job.key in reused and job.kind != "summarize" else "queued",
            finished_at=now if job.key in reused and job.kind != "summarize" else None,
            available_at=now,
            created_at=now,
            attempt=0,
            priority=0,
            cancel_requested=False,
        )
        for job in plan.jobs
    ]
    session.execute(Job.__table__.insert(), rows)
    campaign.status = "running"


def run_plan(ctx: JobContext) -> JobOutput:
    """Runner of the stage-0 `plan` job."""
    from service.llm import LLMError

    campaign_id = ctx.job.config["campaign_id"]
    with ctx.db.session() as session:
        campaign = session.get(Campaign, campaign_id)
        if campaign is None:
            raise PermanentJobError(f"campaign {campaign_id} no longer exists")
        campaign.status = "planning"
        request = CampaignCreate.model_validate(campaign.request)
        model_id, policy = campaign.model_id, campaign.policy
        session.commit()
    planner = Planner(ctx.settings, ctx.resources.llm(), ctx.resources.model(model_id))
    try:
        plan = planner.plan(request, model_id=model_id, policy=policy)
    except LLMError as exc:  # the client already retried within its deadline
        raise PermanentJobError(f"the LLM gave no usable answer: {exc}") from exc
    except ValueError as exc:
        raise PermanentJobError(str(exc)) from exc
    ctx.check_stop()
    with ctx.db.session() as session:
        campaign = session.get(Campaign, campaign_id)
        assert campaign is not None
        if session.scalar(
            select(func.count()).select_from(Job).where(Job.campaign_id == campaign_id, Job.stage > 0)
        ):
            return JobOutput(record=False)  # an earlier attempt of this plan job already wrote the plan
        write_plan(session, campaign, plan, ctx.settings)
        session.commit()
    return JobOutput(record=False)


# --- progress and summary --------------------------------------------------------------------------


# Built once: every campaign GET runs it, and building a statement costs more than running it on SQLite.
_PROGRESS_COUNTS = (
    select(Job.campaign_id, Job.status, func.count())
    .where(Job.campaign_id.in_(bindparam("campaign_ids", expanding=True)), Job.kind.not_in(CONTROL_KINDS))
    .group_by(Job.campaign_id, Job.status)
)


def progress(session: Session | Connection, campaign_ids: Sequence[int]) -> dict[int, Progress]:
    """Job counts by status for each campaign (control jobs excluded)."""
    counts: dict[int, Counter[str]] = {cid: Counter() for cid in campaign_ids}
    if campaign_ids:
        rows = session.execute(_PROGRESS_COUNTS, {"campaign_ids": list(campaign_ids)})
        for cid, status, n in rows:
            counts[cid][status] = n
    return {
        cid: Progress(
            total=sum(c.values()),
            queued=c["queued"],
            running=c["running"],
            succeeded=c["succeeded"],
            failed=c["failed"],
            cancelled=c["cancelled"],
        )
        for cid, c in counts.items()
    }


def campaign_rows(session: Session, campaign_id: int) -> list[dict[str, Any]]:
    """One row per evaluation job of the campaign with its (possibly reused) result."""
    rows = session.execute(
        select(Job.id, Job.kind, Job.status, Job.config, Job.error, Result.soft_success, Result.metrics)
        .outerjoin(Result, Result.job_key == Job.key)
        .where(Job.campaign_id == campaign_id, Job.kind.not_in(["plan", "summarize"]))
        .order_by(Job.id)
    )
    return [
        dict(
            job_id=r[0],
            kind=r[1],
            status=r[2],
            config=r[3],
            error=r[4],
            soft_success=r[5],
            metrics=r[6] or {},
        )
        for r in rows
    ]


def summarize(
    db: Database, campaign_id: int, artifacts_dir: Path
) -> tuple[dict[str, Any], list[ArtifactFile]]:
    with db.read_session() as session:
        campaign = session.get(Campaign, campaign_id)
        if campaign is None:
            raise PermanentJobError(f"campaign {campaign_id} no longer exists")
        kind = campaign.kind
        rows = campaign_rows(session, campaign_id)
        sources = session.scalars(
            select(ConceptSet).where(ConceptSet.campaign_id == campaign_id, ConceptSet.role == "source")
        ).first()
        concepts = list(sources.concepts) if sources is not None else []
    scored = [r for r in rows if r["soft_success"] is not None]
    failures: Counter[str] = Counter()
    for r in scored:
        failures.update(r["metrics"].get("failures_by_maneuver", {}))
    summary: dict[str, Any] = {
        "kind": kind,
        "jobs": len(rows),
        "scored": len(scored),
        "failed_jobs": [
            {"job_id": r["job_id"], "label": r["config"].get("label"), "error": r["error"]}
            for r in rows
            if r["status"] == "failed"
        ],
        "failures_by_maneuver": dict(failures),
        "table": [
            {
                "label": r["config"].get("label"),
                "soft_success": r["soft_success"],
                **r["config"].get("params", {}),
            }
            for r in scored
        ],
    }
    summary.update(_SUMMARIES[kind](scored, concepts))
    plots = [_plot(artifacts_dir, campaign_id, name, figure) for name, figure in _figures(kind, summary)]
    return summary, plots


def _debug_summary(rows: list[dict[str, Any]], concepts: list[str]) -> dict[str, Any]:
    from da_engine.analysis.subsets import paired_effects  # no empty subset can run: see its docstring

    baseline = next((r["soft_success"] for r in rows if r["config"]["params"].get("subset") is None), None)
    subset_scores = [
        (tuple(r["config"]["params"]["subset"]), r["soft_success"])
        for r in rows
        if r["config"]["params"].get("subset")
    ]
    effects = paired_effects(subset_scores, concepts)
    ranked = sorted(
        ({"concept": c, "marginal_effect": e} for c, e in effects.items()),
        key=lambda item: -math.inf if item["marginal_effect"] is None else item["marginal_effect"],
        reverse=True,
    )
    best = sorted(subset_scores, key=lambda pair: pair[1], reverse=True)[:5]
    return {
        "image_features": baseline,
        "ranked_concepts": ranked,
        "best_subsets": [{"subset": list(s), "soft_success": v} for s, v in best],
    }


def _cross_modal_summary(rows: list[dict[str, Any]], concepts: list[str]) -> dict[str, Any]:
    return {
        "by_threshold": [
            {
                "scenario": r["config"]["params"]["scenario"],
                "threshold": r["config"]["params"]["threshold"],
                "soft_success": r["soft_success"],
            }
            for r in rows
        ]
    }


def _paired(rows: list[dict[str, Any]], treated: str) -> list[dict[str, Any]]:
    by_scenario: dict[str, dict[str, float]] = {}
    for r in rows:
        params = r["config"]["params"]
        by_scenario.setdefault(params["scenario"], {})[params["variant"]] = r["soft_success"]
    return [
        {
            "scenario": code,
            "baseline": v.get("baseline"),
            treated: v.get(treated),
            "delta": None if None in (v.get("baseline"), v.get(treated)) else v[treated] - v["baseline"],
        }
        for code, v in by_scenario.items()
    ]


def _counterfactual_summary(rows: list[dict[str, Any]], concepts: list[str]) -> dict[str, Any]:
    return {"by_scenario": _paired(rows, "swap")}


def _augment_summary(rows: list[dict[str, Any]], concepts: list[str]) -> dict[str, Any]:
    pairs = _paired(rows, "augmented")
    deltas = [p["delta"] for p in pairs if p["delta"] is not None]
    return {"by_scenario": pairs, "mean_gain": sum(deltas) / len(deltas) if deltas else None}


def _probe_summary(rows: list[dict[str, Any]], concepts: list[str]) -> dict[str, Any]:
    return {"probe": rows[0]["metrics"] if rows else None}


_SUMMARIES: dict[str, Callable[[list[dict[str, Any]], list[str]], dict[str, Any]]] = {
    "debug": _debug_summary,
    "cross_modal": _cross_modal_summary,
    "counterfactual": _counterfactual_summary,
    "augment": _augment_summary,
    "probe": _probe_summary,
}


def _figures(kind: str, summary: dict[str, Any]) -> list[tuple[str, Any]]:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    figures = []
    ranked = [item for item in summary.get("ranked_concepts", []) if item["marginal_effect"] is not None]
    if kind == "debug" and ranked:
        fig = Figure(figsize=(6, 0.4 * len(ranked) + 1.2))
        ax = fig.subplots()
        ax.barh([i["concept"] for i in ranked][::-1], [i["marginal_effect"] for i in ranked][::-1])
        ax.set_xlabel("marginal effect on soft success")
        ax.set_title("concepts the policy relies on")
        figures.append(("marginal_effects.png", fig))
    if kind == "cross_modal" and summary["by_threshold"]:
        fig = Figure(figsize=(6, 3.5))
        ax = fig.subplots()
        rows = summary["by_threshold"]
        ax.plot([r["threshold"] for r in rows], [r["soft_success"] for r in rows], marker="o")
        ax.set_xlabel("similarity threshold")
        ax.set_ylabel("soft success")
        figures.append(("threshold_sweep.png", fig))
    if summary["failures_by_maneuver"]:
        fig = Figure(figsize=(5, 3))
        ax = fig.subplots()
        items = sorted(summary["failures_by_maneuver"].items())
        ax.bar([k for k, _ in items], [v for _, v in items])
        ax.set_ylabel("failures")
        ax.set_title("failures by maneuver")
        figures.append(("failures_by_maneuver.png", fig))
    return figures


def _plot(artifacts_dir: Path, campaign_id: int, name: str, figure: Any) -> ArtifactFile:
    buffer = io.BytesIO()
    figure.tight_layout()
    figure.savefig(buffer, format="png", dpi=100)
    data = buffer.getvalue()
    path = artifacts_dir / name
    path.write_bytes(data)
    return ArtifactFile("plot", name, "image/png", f"campaign-{campaign_id}/{name}", len(data))


def run_summary(ctx: JobContext) -> JobOutput:
    """Runner of the last-stage `summarize` job."""
    summary, plots = summarize(ctx.db, ctx.job.campaign_id, ctx.artifacts_dir)
    with ctx.db.session() as session:
        campaign = session.get(Campaign, ctx.job.campaign_id)
        assert campaign is not None
        campaign.summary = summary
        # A re-run summary replaces the plots of the previous one instead of piling up duplicates.
        for old in session.scalars(
            select(Artifact).where(Artifact.campaign_id == campaign.id, Artifact.kind == "plot")
        ):
            session.delete(old)
        session.commit()
    return JobOutput(record=False, artifacts=plots)
