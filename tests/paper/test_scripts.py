"""Smoke runs of the paper scripts' main functions on tiny real policies (random:clip-tiny features)."""

from __future__ import annotations

import json
import shutil

import pytest

from bench import paper_augment, paper_common, paper_debug, paper_ood
from da_engine.policy.checkpoint import MANIFEST


def _common(tmp_path, policies) -> list[str]:
    return [
        "--quick",
        "--trials",
        "2",
        "--horizon",
        "1",
        "--out-dir",
        str(tmp_path / "out"),
        "--checkpoint",
        str(tmp_path / "cells.json"),
        *[f"--policy={m}={p}" for m, p in policies.items()],
    ]


def test_ood_quick_writes_the_table_and_resumes_from_its_checkpoint(
    tmp_path, tiny_policies, monkeypatch
) -> None:
    ours = tmp_path / "ours"  # a copy: its manifest is edited below
    shutil.copytree(tiny_policies["ours"], ours)
    argv = [*_common(tmp_path, {**tiny_policies, "ours": ours}), "--methods", "ours", "no_fm"]
    payload = paper_ood.main(argv)
    assert payload["rows"] == list(paper_common.QUICK_ROWS)
    assert set(payload["soft_success"]) == {"ours", "no_fm"}
    assert all(0.0 <= v <= 1.0 for row in payload["soft_success"].values() for v in row.values())
    for suffix in ("md", "json", "png"):
        assert (tmp_path / "out" / f"paper_ood.{suffix}").stat().st_size > 0
    stored = json.loads((tmp_path / "out" / "paper_ood.json").read_text())
    assert stored["settings"]["evaluation_seeds"] == [0, 1]
    assert stored["paper"]["rows"]["ours"]["ID"] == 1.0
    assert "QUICK SMOKE RUN" in (tmp_path / "out" / "paper_ood.md").read_text()

    def no_evaluation(*args, **kwargs):
        raise AssertionError("a resumed run must not evaluate finished cells again")

    monkeypatch.setattr(paper_common.Resources, "evaluate", no_evaluation)
    assert paper_ood.main(argv)["soft_success"] == payload["soft_success"]

    # The same weights with another policy config (as when the background gate is switched on in a
    # manifest) are another policy: the finished cells are not reused.
    manifest_path = ours / MANIFEST
    manifest = json.loads(manifest_path.read_text())
    manifest["policy_config"]["dropout"] = 0.2
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(AssertionError, match="must not evaluate finished cells again"):
        paper_ood.main(argv)


def test_debug_quick_scores_every_subset(tmp_path, tiny_policies) -> None:
    payload = paper_debug.main(_common(tmp_path, {"ours": tiny_policies["ours"]}))
    assert set(payload["cells"]) >= {"image features", *paper_debug.NESTED}
    assert set(payload["effects"]) == set(paper_debug.NESTED["+ car exterior parts"])


def test_augment_quick_reports_how_the_augmented_policy_was_trained(tmp_path, tiny_policies) -> None:
    """The table says whether obstacle tokens were kept, from the augmented policy's own manifest."""
    guarded = tmp_path / "guarded"
    shutil.copytree(tiny_policies["ours"], guarded)
    manifest = json.loads((guarded / MANIFEST).read_text())
    manifest["train_config"] = {"augment_keeps_obstacles": True}
    (guarded / MANIFEST).write_text(json.dumps(manifest))
    common = _common(tmp_path, {"ours": tiny_policies["ours"]})
    plain = paper_augment.main([*common, "--augmented", str(tiny_policies["ours"])])
    assert plain["augment_keeps_obstacles"] is False
    assert set(plain["delta"]) == set(paper_common.QUICK_ROWS)
    assert plain["delta"]["ID"] == pytest.approx(0.0)  # the same policy on the same seeds
    payload = paper_augment.main([*common, "--augmented", str(guarded)])
    assert payload["augment_keeps_obstacles"] is True
    assert "never swapped" in (tmp_path / "out" / "paper_augment.md").read_text()


def test_bad_arguments_raise(tmp_path, tiny_policies) -> None:
    with pytest.raises(ValueError, match="METHOD=PATH"):
        paper_ood.main([*_common(tmp_path, tiny_policies), "--policy", "ours"])
    with pytest.raises(ValueError, match="--trials"):
        paper_ood.main([*_common(tmp_path, tiny_policies), "--trials", "0"])
