"""Python client for scripts: typed methods for every resource, waiting with a progress bar.

    from service.client import Client
    with Client("http://127.0.0.1:8000", api_key) as lab:
        campaign = lab.create_campaign(kind="debug", concepts=["car", "road", "tree", "sky"], trials=10)
        lab.wait(campaign.id)
        print(lab.summary(campaign.id)["ranked_concepts"])
        rows = lab.result_rows(campaign.id)

Errors come back as `ApiError` carrying the server's problem+json (status, title, detail, limit).
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import httpx

from service.schemas import (
    ArtifactOut,
    CampaignOut,
    CancelOut,
    ConceptMapOut,
    ConceptSetOut,
    DryRunOut,
    EncodeOut,
    FeaturesOut,
    JobOut,
    KeyOut,
    ModelOut,
    PolicyOut,
    ResultOut,
    SimulateOut,
)

DEFAULT_URL = "http://127.0.0.1:8000"


class ApiError(RuntimeError):
    def __init__(self, status: int, problem: dict[str, Any]) -> None:
        self.status = status
        self.problem = problem
        self.limit = problem.get("limit")
        super().__init__(f"{status} {problem.get('title', '')}: {problem.get('detail', problem)}")


class CampaignFailed(RuntimeError):
    def __init__(self, campaign: CampaignOut) -> None:
        self.campaign = campaign
        super().__init__(f"campaign {campaign.id} {campaign.status}: {campaign.error}")


def default_api_key() -> str | None:
    """DA_API_KEY, else the bootstrap key file of the local data directory."""
    if key := os.environ.get("DA_API_KEY"):
        return key
    from service.settings import Settings

    path = Settings().resolved_key_file
    return path.read_text().strip() if path.is_file() else None


class Client:
    def __init__(
        self,
        base_url: str | None = None,
        api_key: str | None = None,
        *,
        timeout_s: float = 60.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.base_url = (base_url or os.environ.get("DA_URL") or DEFAULT_URL).rstrip("/")
        key = api_key if api_key is not None else default_api_key()
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        self.http = httpx.Client(
            base_url=self.base_url, headers=headers, timeout=timeout_s, transport=transport
        )

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    # --- plumbing -----------------------------------------------------------------------------
    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        response = self.http.request(method, path, **kwargs)
        if response.status_code >= 400:
            try:
                problem = response.json()
            except ValueError:
                problem = {"title": response.reason_phrase, "detail": response.text}
            raise ApiError(response.status_code, problem)
        return response

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self._request(method, path, **kwargs).json()

    def _pages(self, path: str, params: dict[str, Any]) -> Iterator[dict[str, Any]]:
        cursor = None
        while True:
            page = self._json(
                "GET", path, params={k: v for k, v in {**params, "cursor": cursor}.items() if v is not None}
            )
            yield from page["items"]
            cursor = page["next_cursor"]
            if cursor is None:
                return

    @staticmethod
    def _files(frames: Sequence[str | Path | bytes], field: str) -> list[tuple[str, tuple[str, bytes, str]]]:
        out = []
        for i, frame in enumerate(frames):
            data = frame if isinstance(frame, bytes) else Path(frame).read_bytes()
            out.append((field, (f"frame{i}.png", data, "application/octet-stream")))
        return out

    # --- health, registry, keys ---------------------------------------------------------------
    def health(self) -> dict[str, Any]:
        return self._json("GET", "/v1/health")

    def scenarios(self) -> list[dict[str, Any]]:
        return self._json("GET", "/v1/scenarios")

    def models(self) -> list[ModelOut]:
        return [ModelOut.model_validate(m) for m in self._json("GET", "/v1/models")]

    def register_model(self, model_id: str, family: str, source: str, description: str = "") -> ModelOut:
        body = {"model_id": model_id, "family": family, "source": source, "description": description}
        return ModelOut.model_validate(self._json("POST", "/v1/models", json=body))

    def policies(self) -> list[PolicyOut]:
        return [PolicyOut.model_validate(p) for p in self._json("GET", "/v1/policies")]

    def register_policy(self, name: str, model_id: str, checkpoint: str, description: str = "") -> PolicyOut:
        body = {"name": name, "model_id": model_id, "checkpoint": checkpoint, "description": description}
        return PolicyOut.model_validate(self._json("POST", "/v1/policies", json=body))

    def create_key(self, name: str, scopes: Sequence[str]) -> KeyOut:
        return KeyOut.model_validate(
            self._json("POST", "/v1/keys", json={"name": name, "scopes": list(scopes)})
        )

    def keys(self) -> list[KeyOut]:
        return [KeyOut.model_validate(k) for k in self._json("GET", "/v1/keys")]

    def revoke_key(self, key_id: int) -> None:
        self._request("DELETE", f"/v1/keys/{key_id}")

    # --- concepts, features, simulation -------------------------------------------------------
    def encode(
        self, texts: Sequence[str], model: str | None = None, template: str | None = None
    ) -> EncodeOut:
        body = {"texts": list(texts), "model": model, "template": template}
        return EncodeOut.model_validate(self._json("POST", "/v1/concepts/encode", json=body))

    def match(
        self,
        frames: Sequence[str | Path | bytes],
        concepts: Sequence[str],
        model: str | None = None,
        png: bool = False,
    ) -> ConceptMapOut | bytes:
        data = {
            "concepts": ",".join(concepts),
            "format": "png" if png else "json",
            **({"model": model} if model else {}),
        }
        response = self._request("POST", "/v1/concepts/match", files=self._files(frames, "image"), data=data)
        return response.content if png else ConceptMapOut.model_validate(response.json())

    def features(self, frames: Sequence[str | Path | bytes], model: str | None = None) -> FeaturesOut:
        data = {"model": model} if model else {}
        response = self._request("POST", "/v1/features", files=self._files(frames, "frames"), data=data)
        return FeaturesOut.model_validate(response.json())

    def simulate(
        self,
        frames: Sequence[str | Path | bytes],
        swap: dict[str, str],
        threshold: float = 0.0,
        model: str | None = None,
        png: bool = False,
    ) -> SimulateOut | bytes:
        data = {
            "swap": json.dumps(swap),
            "threshold": str(threshold),
            "format": "png" if png else "json",
            **({"model": model} if model else {}),
        }
        response = self._request("POST", "/v1/simulate", files=self._files(frames, "frames"), data=data)
        return response.content if png else SimulateOut.model_validate(response.json())

    # --- campaigns ----------------------------------------------------------------------------
    def create_campaign(self, *, idempotency_key: str | None = None, **request: Any) -> CampaignOut:
        """POST /v1/campaigns (fields of `CampaignCreate`); returns at once with the queued campaign."""
        if request.get("dry_run"):
            raise ValueError("dry_run: use plan_campaign(...) for a dry run")
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        return CampaignOut.model_validate(self._json("POST", "/v1/campaigns", json=request, headers=headers))

    def plan_campaign(self, **request: Any) -> DryRunOut:
        """A dry run: the job count and concept sets, nothing queued."""
        return DryRunOut.model_validate(
            self._json("POST", "/v1/campaigns", json={**request, "dry_run": True})
        )

    def campaign(self, campaign_id: int) -> CampaignOut:
        return CampaignOut.model_validate(self._json("GET", f"/v1/campaigns/{campaign_id}"))

    def campaigns(self, status: str | None = None, kind: str | None = None) -> list[CampaignOut]:
        params = {"status": status, "kind": kind}
        return [CampaignOut.model_validate(c) for c in self._pages("/v1/campaigns", params)]

    def concept_sets(self, campaign_id: int) -> list[ConceptSetOut]:
        return [
            ConceptSetOut.model_validate(c)
            for c in self._json("GET", f"/v1/campaigns/{campaign_id}/concept-sets")
        ]

    def summary(self, campaign_id: int) -> dict[str, Any]:
        return self._json("GET", f"/v1/campaigns/{campaign_id}/summary")

    def cancel(self, campaign_id: int) -> CancelOut:
        return CancelOut.model_validate(self._json("POST", f"/v1/campaigns/{campaign_id}/cancel"))

    def resume(self, campaign_id: int, retry_failed: bool = False) -> CampaignOut:
        body = {"retry_failed": retry_failed}
        return CampaignOut.model_validate(
            self._json("POST", f"/v1/campaigns/{campaign_id}/resume", json=body)
        )

    def events(self, campaign_id: int) -> Iterator[tuple[str, dict[str, Any]]]:
        """Server-sent events of the campaign: ('progress' | 'done', payload) until it finishes."""
        with self.http.stream("GET", f"/v1/campaigns/{campaign_id}/events", timeout=None) as response:
            if response.status_code >= 400:
                response.read()
                raise ApiError(response.status_code, response.json())
            event = None
            for line in response.iter_lines():
                if line.startswith("event:"):
                    event = line[6:].strip()
                elif line.startswith("data:") and event is not None:
                    yield event, json.loads(line[5:])
                    if event == "done":
                        return

    def wait(
        self,
        campaign_id: int,
        *,
        progress: bool = True,
        timeout_s: float | None = None,
        raise_on_failure: bool = True,
    ) -> CampaignOut:
        """Follow the campaign's event stream (with a progress bar) until it finishes."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=0, desc=f"campaign {campaign_id}", unit="job")
        try:
            for _event, state in self.events(campaign_id):
                counts = state["progress"]
                if bar is not None:
                    bar.total = counts["total"]
                    bar.n = counts["succeeded"] + counts["failed"] + counts["cancelled"]
                    bar.set_postfix_str(state["status"])
                    bar.refresh()
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError(f"campaign {campaign_id} still {state['status']} after {timeout_s} s")
        finally:
            if bar is not None:
                bar.close()
        campaign = self.campaign(campaign_id)
        if raise_on_failure and campaign.status == "failed":
            raise CampaignFailed(campaign)
        return campaign

    # --- jobs, results, artifacts -------------------------------------------------------------
    def jobs(self, campaign_id: int | None = None, status: str | None = None) -> list[JobOut]:
        params = {"campaign_id": campaign_id, "status": status}
        return [JobOut.model_validate(j) for j in self._pages("/v1/jobs", params)]

    def job(self, job_id: int) -> JobOut:
        return JobOut.model_validate(self._json("GET", f"/v1/jobs/{job_id}"))

    def cancel_job(self, job_id: int) -> JobOut:
        return JobOut.model_validate(self._json("POST", f"/v1/jobs/{job_id}/cancel"))

    def results(self, campaign_id: int | None = None, sort: str = "id") -> list[ResultOut]:
        params = {"campaign_id": campaign_id, "sort": sort}
        return [ResultOut.model_validate(r) for r in self._pages("/v1/results", params)]

    def results_csv(self, campaign_id: int) -> str:
        return self._request("GET", "/v1/results", params={"campaign_id": campaign_id, "format": "csv"}).text

    def result_rows(self, campaign_id: int) -> list[dict[str, str]]:
        """The campaign's results as flat rows (the CSV export, parsed)."""
        return list(csv.DictReader(io.StringIO(self.results_csv(campaign_id))))

    def artifacts(self, campaign_id: int | None = None) -> list[ArtifactOut]:
        return [
            ArtifactOut.model_validate(a) for a in self._pages("/v1/artifacts", {"campaign_id": campaign_id})
        ]

    def artifact_bytes(self, artifact_id: int) -> bytes:
        return self._request("GET", f"/v1/artifacts/{artifact_id}/content").content
