"""Smoke runs of the paper scripts' main functions on tiny real policies (random:clip-tiny features)."""

from __future__ import annotations

import json
import shutil

import pytest

from bench import paper_augment, paper_common, paper_debug, paper_ood
from da_engine.policy.checkpoint import MANIFEST
from da_engine.policy.train import main as train_main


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
    for method in ("ours", "no_fm"):  # every cell keeps its trials, so the table gives intervals
        (id_low, id_high), (ood_low, ood_high) = stored["intervals_95"][method].values()
        assert id_low <= payload["summary"][method]["ID"] <= id_high
        assert ood_low <= payload["summary"][method]["OOD"] <= ood_high
    assert "95 % bootstrap intervals" in (tmp_path / "out" / "paper_ood.md").read_text()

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


def test_augment_fine_tunes_twins_of_a_baseline_no_single_training_command_made(
    tmp_path, monkeypatch
) -> None:
    """The shipped `ours` is a chain (fine-tunes, then a gate and drift removal put in front): the script
    trains a control and an augmented twin from its weights on its chain's data and compares those."""
    monkeypatch.setenv("DA_ENGINE_CACHE_DIR", str(tmp_path / "work"))
    data = ["--method", "ours", "--model", "random:clip-tiny", "--train-episodes", "1", "--val-episodes", "1"]
    data += ["--horizon", "0.5"]
    trained = tmp_path / "trained"
    train_main([*data, "--epochs", "1", "--dim", "16", "--depth", "1", "--heads", "2", "--out", str(trained)])
    wrapped = tmp_path / "wrapped"  # what `python -m da_engine.policy.drift` writes: another command on top
    shutil.copytree(trained, wrapped)
    manifest = json.loads((wrapped / MANIFEST).read_text())
    source = {"command": manifest["command"], "sha256": manifest["sha256"]}
    manifest.update(command=f"python -m da_engine.policy.drift {trained} --out {wrapped}", source=source)
    (wrapped / MANIFEST).write_text(json.dumps(manifest))
    argv = [*_common(tmp_path, {"ours": wrapped}), "--work-dir", str(tmp_path / "twins"), "--seeds", "0", "1"]
    payload = paper_augment.main(argv)
    assert payload["recipe"].startswith(f"fine-tune of {wrapped}")
    twins = tmp_path / "twins" / f"finetune-{manifest['sha256'][:8]}-e1"
    control, augmented = (json.loads((twins / n / MANIFEST).read_text()) for n in ("control", "augmented"))
    for twin in (control, augmented):
        assert twin["init"]["sha256"] == manifest["sha256"] and twin["train_config"]["self_distill"]
        assert "--train-episodes 1 --val-episodes 1 --horizon 0.5" in twin["command"]
    assert control["augment"] is None and augmented["augment"] is not None
    assert payload["policies"]["ours"]["sha256"] == control["sha256"]  # the control is the baseline column
    assert "control twin" in (tmp_path / "out" / "paper_augment.md").read_text()
    # A second training seed trains its own pair; the table is the mean of the pairs.
    seeded = json.loads((twins / "augmented-seed1" / MANIFEST).read_text())
    assert seeded["command"].endswith(
        f"--seed 1 --out {twins / 'augmented-seed1'} --augment {twins / 'augmented-seed1' / 'augment.json'}"
    )
    assert seeded["sha256"] != augmented["sha256"] and (twins / "control-seed1" / MANIFEST).exists()
    by_seed = payload["by_seed"]
    assert payload["training_seeds"] == [0, 1] and set(by_seed) == {"0", "1"}
    for row, score in payload["soft_success"]["augmented"].items():
        assert score == pytest.approx(sum(by_seed[s]["soft_success"]["augmented"][row] for s in "01") / 2)
    with pytest.raises(ValueError, match="--seeds: more than one seed needs both policies trained"):
        paper_augment.main([*argv, "--augmented", str(wrapped)])


def test_bad_arguments_raise(tmp_path, tiny_policies) -> None:
    with pytest.raises(ValueError, match="METHOD=PATH"):
        paper_ood.main([*_common(tmp_path, tiny_policies), "--policy", "ours"])
    with pytest.raises(ValueError, match="--trials"):
        paper_ood.main([*_common(tmp_path, tiny_policies), "--trials", "0"])
