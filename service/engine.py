"""The service's one doorway into `da_engine`: loading models and policies, and the engine job runners.

Everything here imports the engine lazily, so the API, the queue and the CLI start without torch
until a request or job needs a model.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy import select

from service.db.models import Job, Policy, RegisteredModel, Result
from service.jobs.queue import JobOutput
from service.jobs.runners import JobCancelled, PermanentJobError

if TYPE_CHECKING:
    from service.db.session import Database
    from service.jobs.runners import JobContext

FEATURE_METHOD = "masked"


def scenario(code: str | None) -> Any:
    """A `Scenario` from our code or a paper row label; None -> the in-distribution scenario."""
    from da_engine.world.scenario import ID_SCENARIO, as_scenario

    if code is None:
        return ID_SCENARIO
    try:
        return as_scenario(code)
    except ValueError as exc:
        raise ValueError(f"scenario: {exc}") from None


def resolve_model_id(model_id: str, db: Database | None) -> str:
    """A registered model id -> the engine id it points to ('clip:<dir>', ...); others pass through."""
    if db is not None:
        with db.read_session() as session:
            row = session.scalar(select(RegisteredModel).where(RegisteredModel.model_id == model_id))
        if row is not None:
            return f"{row.family}:{row.source}"
    return model_id


def load_model(model_id: str, db: Database | None = None) -> Any:
    from da_engine.models import load_model as engine_load

    model = engine_load(resolve_model_id(model_id, db))
    model.eval()
    return model


def load_policy(name: str, db: Database | None = None) -> Any:
    from da_engine.policy import load_policy as engine_load

    if db is not None:
        with db.read_session() as session:
            row = session.scalar(select(Policy).where(Policy.name == name))
        if row is not None:
            return engine_load(row.checkpoint)
    return engine_load(name)


def decode_frames(images: list[bytes], max_pixels: int) -> Any:
    """Uploaded image files -> uint8 (B, H, W, 3); all frames must share one size."""
    import numpy as np

    from service.uploads import decode_image

    arrays = [decode_image(data, max_pixels, index) for index, data in enumerate(images)]
    shapes = {a.shape for a in arrays}
    if len(shapes) > 1:
        raise ValueError(f"frames: every frame must have the same size, got {sorted(shapes)}")
    return np.stack(arrays)


def dense_features(model: Any, frames: Any) -> Any:
    import torch

    from da_engine.features import dense

    with torch.no_grad():
        return dense(model, torch.from_numpy(frames), method=FEATURE_METHOD)


def sample_frames(scenario_obj: Any, frames: int, seed: int = 0) -> Any:
    """The first camera frames of `frames` DriveWorld rollouts of the scenario: (B, H, W, 3) uint8."""
    import numpy as np

    from da_engine.evaluate import drive_world_factory

    env = drive_world_factory(scenario_obj, frames, 1.0, 10.0, (96, 160))
    try:
        observation, _ = env.reset(seed=seed)
    finally:
        close = getattr(env, "close", None)
        if close is not None:
            close()
    # The same observation contract `evaluate.closed_loop` reads: (B, H, W, 3) uint8, bare or as obs["rgb"].
    return np.asarray(observation["rgb"] if isinstance(observation, dict) else observation)


def sample_features(model: Any, scenario_obj: Any, frames: int, seed: int = 0) -> Any:
    """Patch features of a few DriveWorld frames of the scenario (for the "never matched" filter)."""
    return dense_features(model, sample_frames(scenario_obj, frames, seed)).features


# --- job runners ---------------------------------------------------------------------------------


def _trained_checkpoint(db: Database, train_key: str) -> str:
    with db.read_session() as session:
        metrics = session.scalar(select(Result.metrics).where(Result.job_key == train_key))
        status = session.scalar(
            select(Job.status).where(Job.key == train_key).order_by(Job.id.desc()).limit(1)
        )
    if metrics is None or "checkpoint" not in metrics:
        raise PermanentJobError(
            f"the training job {train_key[:12]} this evaluation needs ended {status!r} without a checkpoint"
        )
    return str(metrics["checkpoint"])


def run_swap_evaluation(ctx: JobContext) -> JobOutput:
    """Closed-loop evaluation of one (scenario, policy, latent transform) job."""
    from da_engine.evaluate import EvaluationCancelled, closed_loop
    from da_engine.latent import transform_from_config

    config = ctx.job.config
    model = ctx.resources.model(config["model"])
    policy_ref = config["policy"]
    if isinstance(policy_ref, dict):  # augment: a policy trained by an earlier stage of the campaign
        path = _trained_checkpoint(ctx.db, policy_ref["trained_by"])
        loaded = ctx.resources.get("policy", path, lambda: load_policy(path))
    else:
        loaded = ctx.resources.policy(policy_ref)
    featurizer = ctx.resources.get(
        "featurizer", f"{config['model']}|{policy_ref}", lambda: loaded.featurizer(model)
    )
    transform = None
    if config.get("transform") is not None:
        try:
            transform = transform_from_config(config["transform"], model)
        except ValueError as exc:
            raise PermanentJobError(f"transform: {exc}") from exc
    try:
        result = closed_loop(
            loaded.policy,
            featurizer,
            [config["scenario"]],
            trials=config["trials"],
            horizon_s=config["horizon_s"],
            latent_transform=transform,
            seed=config["seed"],
            frame_size=loaded.frame_size,
            should_stop=ctx.should_stop,
        )
    except EvaluationCancelled as exc:
        raise JobCancelled(str(exc)) from exc
    metrics = result.to_dict()
    return JobOutput(
        soft_success=result.mean,
        metrics=metrics,
        params=config.get("params", {}),
        provenance={
            "model": config["model"],
            "policy": policy_ref,
            "seed": config["seed"],
            "code_version": _code_version(),
            "label": config.get("label"),
        },
    )


def run_training(ctx: JobContext) -> JobOutput:
    """Train a policy (optionally with a latent augmentation) for an `augment` campaign."""
    import json

    from da_engine.policy.train import build_parser
    from da_engine.policy.train import run as train_run

    config = ctx.job.config
    out = ctx.artifacts_dir / f"policy-{ctx.job.key[:16]}"
    argv = [
        "--method",
        "ours",
        "--model",
        config["model"],
        "--scenario",
        config["scenario"],
        "--seed",
        str(config["seed"]),
        "--out",
        str(out),
    ]
    if config.get("augment") is not None:
        argv += ["--augment", json.dumps(config["augment"])]
    ctx.check_stop()
    started = time.perf_counter()
    path = Path(train_run(build_parser().parse_args(argv), argv))
    return JobOutput(
        metrics={"checkpoint": str(path), "train_s": time.perf_counter() - started},
        params={"augment": config.get("augment") is not None},
        provenance={"model": config["model"], "code_version": _code_version()},
    )


def run_probe(ctx: JobContext) -> JobOutput:
    """K-means over patch features of scenario rollouts, clusters named by the LLM, and a linear
    maneuver classifier on the cluster histogram."""
    from da_engine.analysis import probe
    from service.llm import name_cluster

    config = ctx.job.config
    model = ctx.resources.model(config["model"])
    report = probe.run_probe(
        model,
        scenario(config["scenario"]),
        clusters=config["clusters"],
        concepts=config["concepts"],
        seed=config["seed"],
        should_stop=ctx.should_stop,
    )
    llm = ctx.resources.llm()
    names = [name_cluster(llm, top).parsed.name for top in report.cluster_concepts]
    return JobOutput(
        soft_success=None,
        metrics={**report.to_dict(), "cluster_names": names},
        params={"clusters": config["clusters"]},
        provenance={"model": config["model"], "code_version": _code_version()},
    )


def _code_version() -> str:
    from service.orchestrator import code_version

    return code_version()
