"""/v1/features and /v1/simulate: uploaded frames -> dense features, concept maps, one latent swap.

Frames arrive as multipart files (PNG/JPEG), checked against the byte, pixel and frame-count
limits before decoding. Answers are JSON, or a PNG picture with `format=png`.
"""

from __future__ import annotations

import io
import json
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, File, Form, Request, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response

from service import engine
from service.api.deps import Reader, SettingsDep
from service.api.errors import ApiError
from service.schemas import ConceptMapOut, FeaturesOut, SimulateOut
from service.settings import Settings
from service.uploads import UploadError

router = APIRouter(prefix="/v1", tags=["features"])
ImageFormat = Literal["json", "png"]  # how an answer comes back: JSON, or a picture


async def read_frames(files: list[UploadFile], settings: Settings) -> np.ndarray:
    if not files:
        raise UploadError("frames: attach at least one image file")
    if len(files) > settings.max_frames:
        raise UploadError(
            f"{len(files)} frames in one request, more than max_frames={settings.max_frames}",
            status=413,
            limit="max_frames",
        )
    blobs = [await f.read() for f in files]
    return await run_in_threadpool(engine.decode_frames, blobs, settings.max_image_pixels)


def split_form(values: list[str]) -> list[str]:
    """A multipart form may carry one comma-separated string or repeated values."""
    return [c for value in values for c in value.split(",")]


def check_concepts(concepts: list[str], settings: Settings, name: str = "concepts") -> list[str]:
    items = [c.strip() for c in concepts if c.strip()]
    if not items:
        raise ApiError(
            422, "Invalid Request", f"{name}: give at least one concept, e.g. {name}=car,road,tree"
        )
    if len(items) > settings.max_concepts:
        raise ApiError(
            422,
            "Limit Exceeded",
            f"{name}: {len(items)} concepts, more than max_concepts={settings.max_concepts}",
            limit="max_concepts",
        )
    long = [c for c in items if len(c) > settings.max_concept_chars]
    if long:
        raise ApiError(
            422,
            "Limit Exceeded",
            f"{name}: {long} longer than max_concept_chars={settings.max_concept_chars}",
            limit="max_concept_chars",
        )
    return list(dict.fromkeys(items))


def model_for(request: Request, model_id: str | None) -> tuple[str, Any]:
    settings: Settings = request.app.state.settings
    resolved = model_id or settings.model_id
    try:
        return resolved, request.app.state.resources.model(resolved)
    except ValueError as exc:
        raise ApiError(422, "Invalid Request", f"model: {exc}") from None


def concept_map(model: Any, frames: np.ndarray, concepts: list[str]) -> tuple[Any, Any, tuple[int, int]]:
    """Per patch: index of the best-matching concept and its similarity."""
    from da_engine.latent import ConceptBank, match

    dense = engine.dense_features(model, frames)
    found = match(dense.features, ConceptBank.from_model(model, concepts))
    return found.index, found.similarity, dense.grid


async def concept_map_answer(
    model_id: str, model: Any, frames: np.ndarray, concepts: list[str], format: ImageFormat
) -> Any:
    """The concept map of `frames` as JSON (`ConceptMapOut`) or, with format=png, as a picture."""
    labels, scores, grid = await run_in_threadpool(concept_map, model, frames, concepts)
    if format == "png":
        return png(draw_concept_map(frames, labels, concepts))
    return ConceptMapOut(
        model=model_id,
        concepts=concepts,
        grid=grid,
        frames=[
            {"labels": labels[i].tolist(), "scores": scores[i].round(decimals=4).tolist()}
            for i in range(len(frames))
        ],
    )


def png(draw: Any) -> Response:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 4))
    draw(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90)
    return Response(buffer.getvalue(), media_type="image/png")


def draw_concept_map(frames: np.ndarray, labels: Any, concepts: list[str]) -> Any:
    def draw(fig: Any) -> None:
        axes = fig.subplots(len(frames), 2, squeeze=False)
        for i, frame in enumerate(frames):
            axes[i][0].imshow(frame)
            axes[i][0].set_axis_off()
            shown = axes[i][1].imshow(
                labels[i].numpy(),
                cmap="tab20",
                vmin=0,
                vmax=max(len(concepts) - 1, 1),
                interpolation="nearest",
            )
            axes[i][1].set_axis_off()
        bar = fig.colorbar(shown, ax=[row[1] for row in axes], ticks=range(len(concepts)))
        bar.ax.set_yticklabels(concepts)

    return draw


@router.post(
    "/concepts/match",
    response_model=ConceptMapOut,
    responses={200: {"content": {"image/png": {}}, "description": "JSON map, or PNG with format=png"}},
)
async def match_concepts(
    request: Request,
    who: Reader,
    settings: SettingsDep,
    image: Annotated[list[UploadFile], File(description="one or more frames")],
    concepts: Annotated[list[str], Form(description="concepts, comma-separated or repeated")],
    model: Annotated[str | None, Form()] = None,
    format: Annotated[ImageFormat, Form()] = "json",
) -> Any:
    """Where in the frame is each concept: the best-matching concept per patch."""
    words = check_concepts(split_form(concepts), settings)
    frames = await read_frames(image, settings)
    model_id, vlm = model_for(request, model)
    return await concept_map_answer(model_id, vlm, frames, words, format)


@router.post(
    "/features",
    response_model=FeaturesOut,
    responses={200: {"content": {"image/png": {}}, "description": "JSON, or PNG concept map"}},
)
async def features(
    request: Request,
    who: Reader,
    settings: SettingsDep,
    frames: Annotated[list[UploadFile], File(description="frames (PNG/JPEG), one size")],
    model: Annotated[str | None, Form()] = None,
    concepts: Annotated[list[str] | None, Form(description="with concepts: a per-patch concept map")] = None,
    format: Annotated[ImageFormat, Form()] = "json",
) -> Any:
    """Dense patch-aligned features (the paper's masked attention); with `concepts`, a concept map."""
    images = await read_frames(frames, settings)
    model_id, vlm = model_for(request, model)
    if concepts:
        words = check_concepts(split_form(concepts), settings)
        return await concept_map_answer(model_id, vlm, images, words, format)
    if format == "png":
        raise ApiError(422, "Invalid Request", "format: png draws a concept map; pass concepts=... as well")
    dense = await run_in_threadpool(engine.dense_features, vlm, images)
    return FeaturesOut(
        model=model_id,
        method=dense.method,
        grid=dense.grid,
        dim=int(dense.features.shape[-1]),
        text_aligned=dense.text_aligned,
        features=dense.features.round(decimals=5).tolist(),
    )


@router.post(
    "/simulate",
    response_model=SimulateOut,
    responses={200: {"content": {"image/png": {}}, "description": "JSON, or PNG of replaced patches"}},
)
async def simulate(
    request: Request,
    who: Reader,
    settings: SettingsDep,
    frames: Annotated[list[UploadFile], File(description="frames (PNG/JPEG), one size")],
    swap: Annotated[str, Form(description='JSON map source -> target, e.g. {"car": "deer"}')],
    threshold: Annotated[float | None, Form(ge=0, description="omit: swap every matched patch")] = None,
    seed: Annotated[int, Form(ge=0)] = 0,
    model: Annotated[str | None, Form()] = None,
    format: Annotated[ImageFormat, Form()] = "json",
) -> Any:
    """One latent-space swap on uploaded frames: which patches would be replaced, and by what."""
    try:
        mapping = json.loads(swap)
    except json.JSONDecodeError as exc:
        raise ApiError(
            422, "Invalid Request", f'swap: not JSON ({exc}); send e.g. {{"car": "deer"}}'
        ) from None
    if (
        not isinstance(mapping, dict)
        or not mapping
        or not all(isinstance(k, str) and isinstance(v, str) for k, v in mapping.items())
    ):
        raise ApiError(
            422, "Invalid Request", 'swap: must be a non-empty JSON object of strings, e.g. {"car": "deer"}'
        )
    sources = check_concepts(list(mapping), settings, "swap sources")
    targets = check_concepts(list(dict.fromkeys(mapping.values())), settings, "swap targets")
    images = await read_frames(frames, settings)
    model_id, vlm = model_for(request, model)

    def run() -> Any:
        import torch

        from da_engine.latent import ConceptBank
        from da_engine.latent import swap as latent_swap

        dense = engine.dense_features(vlm, images)
        return dense.grid, latent_swap(
            dense.features,
            ConceptBank.from_model(vlm, sources),
            ConceptBank.from_model(vlm, targets),
            mapping,
            threshold=threshold,
            generator=torch.Generator().manual_seed(seed),
        )

    grid, result = await run_in_threadpool(run)
    replaced = result.replaced  # (B, H', W') bool
    if format == "png":

        def draw(fig: Any) -> None:
            axes = fig.subplots(len(images), 2, squeeze=False)
            for i, frame in enumerate(images):
                axes[i][0].imshow(frame)
                axes[i][0].set_title("frame")
                axes[i][1].imshow(frame)
                axes[i][1].imshow(
                    replaced[i].numpy(),
                    cmap="Reds",
                    alpha=0.55,
                    interpolation="nearest",
                    extent=(0, frame.shape[1], frame.shape[0], 0),
                )
                axes[i][1].set_title("replaced patches")
                for ax in axes[i]:
                    ax.set_axis_off()

        return png(draw)
    stats = result.stats.as_dict()
    return SimulateOut(
        model=model_id,
        swap=mapping,
        threshold=threshold,
        grid=grid,
        replaced_fraction=[float(replaced[i].float().mean()) for i in range(len(images))],
        replaced_by_concept={s: v["replaced"] for s, v in stats["concepts"].items()},
    )
