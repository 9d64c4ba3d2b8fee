"""Planning every campaign kind (LLM concepts, filtering with reasons, subsets, stages, keys)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
import torch
from dalab_fake_runner import WEIGHTS
from pydantic import BaseModel
from sqlalchemy import func, select

from service.db.models import Campaign, LLMCall
from service.db.session import Database
from service.engine import load_model
from service.jobs.worker import Worker
from service.llm import LLM, ChatRequest, RuleBasedLLM
from service.llm_cache import DBResponseCache, build_llm
from service.orchestrator import CampaignPlan, LimitError, Planner, create_campaign
from service.schemas import PAPER_THRESHOLDS, CampaignCreate
from service.settings import Settings


@pytest.fixture
def plain(tmp_path: Path) -> Settings:
    """Settings for planner-only tests (no database needed, so no SQLite/PostgreSQL parameters)."""
    return Settings(data_dir=tmp_path, database_url=f"sqlite:///{tmp_path / 'unused.db'}", executor="none")


@pytest.fixture(scope="module")
def model() -> Any:
    return load_model("random:clip-tiny")


def planner(settings: Settings, model: Any, db: Database | None = None) -> Planner:
    llm = build_llm(settings, db) if db is not None else RuleBasedLLM()
    return Planner(settings, llm, model, version="test")


def plan(p: Planner, **request: Any) -> CampaignPlan:
    return p.plan(CampaignCreate(**request), model_id="random:clip-tiny", policy="ours")


def test_debug_asks_the_llm_caches_the_answer_and_filters_with_reasons(
    settings: Settings, db: Database, model: Any
) -> None:
    def unmatched_features(vlm: Any, scenario: Any) -> torch.Tensor:  # every sample patch is exactly "road"
        return vlm.encode_text(["road"]).reshape(1, 1, 1, -1).expand(1, 2, 3, -1).contiguous()

    p = Planner(settings, build_llm(settings, db), model, version="test", sample_features=unmatched_features)
    result = p.plan(
        CampaignCreate(kind="debug", n_concepts=5, budget=11), model_id="random:clip-tiny", policy="ours"
    )
    source = result.concept_sets[0]
    assert source.provenance["origin"] == "llm" and len(source.provenance["cache_key"]) == 64
    assert source.concepts == ["road"]  # the only concept any sample patch matched
    assert {r["reason"] for r in source.removed} == {"never_matched"}
    with db.read_session() as session:
        assert session.scalar(select(func.count()).select_from(LLMCall)) == 1
    again = p.plan(
        CampaignCreate(kind="debug", n_concepts=5, budget=11), model_id="random:clip-tiny", policy="ours"
    )
    assert again.concept_sets[0].provenance["cached"] is True
    cache = DBResponseCache(db)
    key = source.provenance["cache_key"]
    cache.put(key, task="x", model="y", request={}, response="{}", latency_s=0.0)  # first answer wins
    assert cache.get(key) is not None and cache.get(key).task == "source_concepts"  # type: ignore[union-attr]


def test_debug_exhaustive_then_budgeted(plain: Settings, model: Any) -> None:
    p = planner(plain, model)
    small = plan(p, kind="debug", concepts=["road", "car", "tree"], filter_unmatched=False)
    assert [j.kind for j in small.jobs].count("swap_eval") == 1 + 7 and small.jobs[-1].kind == "summarize"
    assert small.jobs[-1].stage == 2 and {j.stage for j in small.jobs[:-1]} == {1}
    assert small.jobs[0].config["transform"] is None  # the image-features baseline
    assert small.jobs[1].config["transform"]["kind"] == "subset"
    concepts = ["road", "car", "tree", "sky", "dark", "house", "grass"]  # 127 subsets > the cap of 64
    big = plan(p, kind="debug", concepts=concepts, filter_unmatched=False)
    assert len(big.jobs) == 1 + plain.exhaustive_subset_cap + 1
    with pytest.raises(ValueError, match="budget"):
        plan(p, kind="debug", concepts=concepts, budget=3, filter_unmatched=False)


def test_cross_modal_counterfactual_and_augment_plans(plain: Settings, model: Any) -> None:
    p = planner(plain, model)
    sweep = plan(p, kind="cross_modal", concepts=["road", "car"], filter_unmatched=False)
    labels = [j.config["params"]["threshold"] for j in sweep.jobs if j.kind == "swap_eval"]
    assert labels == ["null", "0.03", "0.05", "0.08", "0.1", "0.2", "inf"]
    assert len(PAPER_THRESHOLDS) == 7 and math.isinf(PAPER_THRESHOLDS[-1])  # type: ignore[arg-type]

    cf = plan(p, kind="counterfactual", swap={"car": "deer"}, scenarios=["ID", "RWSDC"])
    variants = [(j.config["params"]["scenario"], j.config["params"]["variant"]) for j in cf.jobs[:-1]]
    assert len(variants) == 4 and {v for _, v in variants} == {"baseline", "swap"}
    assert cf.jobs[1].config["transform"]["mapping"] == {"car": {"deer": 1.0}}

    aug = plan(p, kind="augment", scenarios=["ID", "RWSDC"])
    trains = [j for j in aug.jobs if j.kind == "train"]
    evals = [j for j in aug.jobs if j.kind == "swap_eval"]
    assert len(trains) == 2 and {j.stage for j in trains} == {1}
    assert len(evals) == 4 and {j.stage for j in evals} == {2} and aug.jobs[-1].stage == 3
    assert {j.config["policy"]["trained_by"] for j in evals} == {t.key for t in trains}
    assert aug.concept_sets[1].provenance["origin"] == "llm"  # targets from the LLM

    probe = plan(p, kind="probe", concepts=["road", "car"], filter_unmatched=False, clusters=4)
    assert [j.kind for j in probe.jobs] == ["probe", "summarize"]


def test_limits_and_keys(plain: Settings, model: Any) -> None:
    small = Settings(**{**plain.model_dump(), "max_campaign_jobs": 5, "max_concepts": 3})
    p = planner(small, model)
    with pytest.raises(LimitError) as too_many:
        plan(p, kind="debug", concepts=["road", "car", "tree"], filter_unmatched=False)
    assert too_many.value.limit == "max_campaign_jobs"
    with pytest.raises(LimitError) as too_long:
        plan(p, kind="debug", concepts=["a", "b", "c", "d"], filter_unmatched=False)
    assert too_long.value.limit == "max_concepts"
    p2 = planner(plain, model)
    a = plan(p2, kind="debug", concepts=["road", "car"], filter_unmatched=False, seed=1)
    b = plan(p2, kind="debug", concepts=["road", "car"], filter_unmatched=False, seed=2)
    assert not {j.key for j in a.jobs} & {j.key for j in b.jobs}  # the seed is part of every key
    assert torch.is_tensor(model.encode_text(["road"]))


class RepeatingLLM(LLM):
    """Answers every concept question with repeats in another case or spacing. The answer passes the
    real schema, which drops exact case repeats ("CAR") but keeps "Traffic  cone"."""

    model = "repeating-fake"
    cache = None
    ANSWER = ("Car", "road", "CAR", "traffic cone", "Traffic  cone")

    def _generate(self, request: ChatRequest) -> tuple[str, BaseModel]:
        raw = json.dumps({"concepts": list(self.ANSWER)})
        return raw, request.schema.model_validate_json(raw)


def test_repeated_concepts_are_dropped_before_any_concept_bank(plain: Settings, model: Any) -> None:
    def every_concept_matched(vlm: Any, scenario: Any) -> torch.Tensor:
        return vlm.encode_text(["Car", "road", "traffic cone"]).reshape(1, 1, 3, -1)

    p = Planner(plain, RepeatingLLM(), model, version="test", sample_features=every_concept_matched)
    source = plan(p, kind="debug", n_concepts=5).concept_sets[0]  # filter_unmatched: matched on a bank
    assert source.concepts == ["Car", "road", "traffic cone"]
    assert source.removed == [
        {"concept": "Traffic  cone", "reason": "near_duplicate", "detail": "same text as 'traffic cone'"}
    ]
    from_request = plan(p, kind="debug", concepts=["road", "Road ", "car"]).concept_sets[0]
    assert from_request.concepts == ["road", "car"] and from_request.removed[0]["concept"] == "Road "
    targets = plan(p, kind="augment", scenarios=["ID"]).concept_sets[1]  # LLM targets go into a bank too
    assert targets.concepts == ["Car", "road", "traffic cone"] and len(targets.removed) == 1


def test_debug_summary_credits_each_concept_its_weight(
    settings: Settings, db: Database, fake_engine: None
) -> None:
    request = CampaignCreate(kind="debug", concepts=["road", "car", "tree"], trials=1, filter_unmatched=False)
    with db.session() as session:
        campaign_id = create_campaign(session, request, settings, None).id
        session.commit()
    Worker(settings, db, worker_id="test").drain()
    with db.read_session() as session:
        campaign = session.get(Campaign, campaign_id)
        assert campaign is not None and campaign.status == "succeeded", campaign and campaign.error
        summary = campaign.summary
    assert summary["scored"] == 1 + 7  # image features and every non-empty subset
    effects = {item["concept"]: item["marginal_effect"] for item in summary["ranked_concepts"]}
    # The fake runner's score is additive: 0.1 + the weights of the subset's concepts (tree has none).
    assert effects == pytest.approx({c: WEIGHTS.get(c, 0.0) for c in ("road", "car", "tree")}, abs=1e-9)
    assert [item["concept"] for item in summary["ranked_concepts"]] == ["road", "car", "tree"]
