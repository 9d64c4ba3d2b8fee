"""/v1/concepts/encode: text embeddings of concepts in a model's joint space.

(The per-patch concept map, /v1/concepts/match, lives with the other upload endpoints in features.py.)
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool

from service.api.deps import Reader, SettingsDep
from service.api.features import check_concepts, model_for
from service.schemas import EncodeIn, EncodeOut

router = APIRouter(prefix="/v1/concepts", tags=["concepts"])


@router.post("/encode", response_model=EncodeOut)
async def encode(body: EncodeIn, request: Request, who: Reader, settings: SettingsDep) -> EncodeOut:
    texts = check_concepts(body.texts, settings, "texts")
    model_id, vlm = model_for(request, body.model)

    def run() -> list[list[float]]:
        import torch

        with torch.no_grad():
            templates = None if body.template is None else [body.template]
            return vlm.encode_text(texts, templates=templates).round(decimals=6).tolist()

    embeddings = await run_in_threadpool(run)
    return EncodeOut(model=model_id, dim=len(embeddings[0]), embeddings=embeddings)
