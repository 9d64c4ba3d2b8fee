"""Latent-space simulation: concept banks, matching, swaps, cross-modal replacement, transforms."""

from __future__ import annotations

import json
import math
import pickle

import pytest
import torch

from da_engine.latent import (
    ConceptBank,
    CrossModalTransform,
    LatentTransform,
    Match,
    SubsetTransform,
    SwapTransform,
    cross_modal,
    match,
    nearest_to_concept,
    register_rule,
    rule_names,
    similarity,
    swap,
    transform_from_config,
    transform_from_spec,
)

torch.set_num_threads(1)
D = 8
SOURCES = ("car", "road", "tree", "sky")
TARGETS = ("deer", "cone", "house")


def unit(x: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.normalize(x, dim=-1)


def basis(rows: list[int]) -> torch.Tensor:
    return torch.eye(D)[rows]


@pytest.fixture
def source() -> ConceptBank:
    return ConceptBank(SOURCES, basis([0, 1, 2, 3]), "fake-model")


@pytest.fixture
def target() -> ConceptBank:
    return ConceptBank(TARGETS, basis([4, 5, 6]), "fake-model")


def scene(source: ConceptBank, labels: torch.Tensor, noise: float = 0.3, seed: int = 0) -> torch.Tensor:
    """Patches near the concept vector `labels` picks, plus noise, L2-normalised: (..., D)."""
    g = torch.Generator().manual_seed(seed)
    return unit(source.embeddings[labels] + noise * torch.randn((*labels.shape, D), generator=g))


def labels_grid(shape: tuple[int, ...], k: int = len(SOURCES), seed: int = 1) -> torch.Tensor:
    return torch.randint(0, k, shape, generator=torch.Generator().manual_seed(seed))


class FakeModel:
    """The `encode_text` slice of the model contract, recording its calls."""

    model_id = "fake-model"

    def __init__(self) -> None:
        self.calls: list[tuple[list[str], list[str] | None]] = []

    def encode_text(self, texts: list[str], templates: list[str] | None = None) -> torch.Tensor:
        self.calls.append((texts, templates))
        rows = [sum(map(ord, t)) % D for t in texts]
        offset = 0.0 if templates is None else 0.5
        wobble = torch.tensor([0.01 * len(t) for t in texts], dtype=torch.float64)[:, None]
        return unit(torch.eye(D, dtype=torch.float64)[rows] + offset + wobble)


# --- ConceptBank -------------------------------------------------------------------------------


def test_bank_from_model_passes_template_and_model_id() -> None:
    model = FakeModel()
    bank = ConceptBank.from_model(model, ["car", "tree"], template="a photo of a {}.")
    assert model.calls == [(["car", "tree"], ["a photo of a {}."])]
    assert (
        bank.texts == ("car", "tree")
        and bank.model_id == "fake-model"
        and bank.template == "a photo of a {}."
    )
    assert bank.embeddings.dtype == torch.float32 and bank.embeddings.device.type == "cpu"
    assert ConceptBank.from_model(model, ["car"]).template is None and model.calls[-1][1] is None


@pytest.mark.parametrize(
    ("texts", "embeddings", "needle"),
    [
        ([], torch.empty(0, D), "texts"),
        (["car", "Car "], basis([0, 1]), "duplicate"),
        (["car", " "], basis([0, 1]), "texts"),
        ("car", basis([0]), "texts"),
        (["car", "tree"], basis([0]), "rows"),
        (["car"], 2 * basis([0]), "L2-normalised"),
        (["car"], torch.full((1, D), math.nan), "finite"),
        (["car"], torch.eye(D, dtype=torch.long)[:1], "floating"),
    ],
)
def test_bank_rejects_bad_input(texts: list[str], embeddings: torch.Tensor, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        ConceptBank(texts, embeddings, "fake-model")


def test_bank_duplicates_rejected_before_encoding() -> None:
    model = FakeModel()
    with pytest.raises(ValueError, match="duplicate"):
        ConceptBank.from_model(model, ["tree", "tree"])
    assert model.calls == []


def test_bank_subset_indices_and_config_round_trip(source: ConceptBank) -> None:
    sub = source.subset(["tree", "car"])
    assert sub.texts == ("tree", "car") and torch.equal(sub.embeddings, basis([2, 0]))
    with pytest.raises(ValueError, match="accepted"):
        source.indices(["deer"])
    config = json.loads(json.dumps(source.to_config()))
    assert ConceptBank.from_config(config) == source


def test_bank_config_without_embeddings_re_encodes_with_the_named_model() -> None:
    model = FakeModel()
    bank = ConceptBank.from_model(model, ["car", "tree"], template="a {}")
    light = bank.to_config(include_embeddings=False)
    assert "embeddings" not in light
    assert ConceptBank.from_config(light, model) == bank
    with pytest.raises(ValueError, match="model is required"):
        ConceptBank.from_config(light)
    other = FakeModel()
    other.model_id = "other-model"
    with pytest.raises(ValueError, match="model_id"):
        ConceptBank.from_config(light, other)


# --- match / cross_modal ------------------------------------------------------------------------


def test_match_is_the_argmax_of_dot_products(source: ConceptBank) -> None:
    features = unit(torch.randn(2, 3, 5, D, generator=torch.Generator().manual_seed(0)))
    found = match(features, source)
    assert isinstance(found, Match) and found.index.shape == (2, 3, 5)
    sims = torch.einsum("bhwd,kd->bhwk", features, source.embeddings)
    assert torch.equal(similarity(features, source), features @ source.embeddings.T)
    assert torch.equal(found.index, sims.argmax(-1))
    assert torch.allclose(found.similarity, sims.amax(-1))


def test_cross_modal_none_replaces_every_patch_and_inf_none(source: ConceptBank) -> None:
    features = unit(torch.randn(2, 4, 4, D, generator=torch.Generator().manual_seed(3)))
    best = match(features, source).index
    everything = cross_modal(features, source, None)
    assert everything.replaced.all()
    assert torch.equal(everything.features, source.embeddings[best])
    nothing = cross_modal(features, source, math.inf)
    assert not nothing.replaced.any() and torch.equal(nothing.features, features)
    assert int(nothing.stats.matched.sum()) == 32 and int(nothing.stats.replaced.sum()) == 0


def test_cross_modal_threshold_replaces_exactly_the_patches_at_or_above_it(source: ConceptBank) -> None:
    features = unit(torch.randn(64, D, generator=torch.Generator().manual_seed(4)))
    found = match(features, source)
    threshold = float(found.similarity.median())
    result = cross_modal(features, source, threshold)
    assert torch.equal(result.replaced, found.similarity >= threshold)
    assert torch.equal(result.features[~result.replaced], features[~result.replaced])
    assert torch.equal(result.features[result.replaced], source.embeddings[found.index[result.replaced]])
    assert torch.equal(result.stats.replaced_into.diagonal(), result.stats.replaced)


def test_threshold_zero_keeps_patches_anti_aligned_with_every_concept(source: ConceptBank) -> None:
    away = unit(-source.embeddings.sum(0, keepdim=True))  # negative similarity to all four concepts
    features = torch.cat([away, source.embeddings[:1]])
    assert cross_modal(features, source, 0.0).replaced.tolist() == [False, True]
    assert cross_modal(features, source, None).replaced.tolist() == [True, True]


@pytest.mark.parametrize("threshold", [math.nan, -0.01, -math.inf, "0.1", True])
def test_bad_thresholds_are_rejected(source: ConceptBank, target: ConceptBank, threshold: object) -> None:
    features = source.embeddings
    with pytest.raises(ValueError, match="threshold"):
        cross_modal(features, source, threshold)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="threshold"):
        swap(features, source, target, threshold=threshold)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="threshold"):
        CrossModalTransform(source, threshold)  # type: ignore[arg-type]


def test_shape_and_dtype_mismatches_are_rejected(source: ConceptBank, target: ConceptBank) -> None:
    with pytest.raises(ValueError, match="D=5"):
        cross_modal(torch.zeros(2, 5), source, None)
    with pytest.raises(ValueError, match="floating"):
        match(torch.zeros(2, D, dtype=torch.long), source)
    with pytest.raises(ValueError, match="features"):
        match(torch.tensor(1.0), source)
    foreign = ConceptBank(("deer",), basis([4]), "another-model")
    with pytest.raises(ValueError, match="same model"):
        swap(source.embeddings, source, foreign)


def test_float64_features_keep_their_dtype(source: ConceptBank) -> None:
    features = scene(source, labels_grid((3, 4))).double()
    result = cross_modal(features, source, None)
    assert result.features.dtype == torch.float64
    assert torch.allclose(result.features, source.embeddings.double()[match(features, source).index])


# --- swap ---------------------------------------------------------------------------------------


def test_explicit_map_replaces_only_mapped_sources(source: ConceptBank, target: ConceptBank) -> None:
    labels = labels_grid((2, 6, 6))
    features = scene(source, labels)
    result = swap(features, source, target, {"car": "deer", "tree": ["house"]}, threshold=0.5, prob=1.0)
    best = match(features, source)
    expected = ((best.index == 0) | (best.index == 2)) & (best.similarity >= 0.5)
    assert torch.equal(result.replaced, expected)
    assert 0 < int(expected.sum()) < expected.numel()  # the threshold bites on this scene
    cars = expected & (best.index == 0)
    assert torch.equal(result.features[cars], target.embeddings[0].expand(int(cars.sum()), D))
    assert torch.equal(result.features[~expected], features[~expected])
    stats = result.stats
    assert stats.matched.tolist() == torch.bincount(best.index.flatten(), minlength=4).tolist()
    assert stats.replaced.tolist() == stats.eligible.tolist()
    assert stats.replaced.tolist()[1::2] == [0, 0]  # road and sky are unmapped
    assert stats.replaced_into.tolist() == [
        [stats.replaced[0].item(), 0, 0],
        [0, 0, 0],
        [0, 0, stats.replaced[2].item()],
        [0, 0, 0],
    ]


def test_prob_zero_and_one(source: ConceptBank, target: ConceptBank) -> None:
    features = scene(source, labels_grid((4, 8)))
    never = swap(features, source, target, "random", prob=0.0, generator=torch.Generator().manual_seed(0))
    assert not never.replaced.any() and torch.equal(never.features, features)
    assert int(never.stats.eligible.sum()) == 32  # eligible but not drawn
    always = swap(features, source, target, "random", prob=1.0, generator=torch.Generator().manual_seed(0))
    assert always.replaced.all()


def test_prob_is_a_seeded_bernoulli(source: ConceptBank, target: ConceptBank) -> None:
    features = scene(source, labels_grid((40, 50)))

    def run(seed: int) -> torch.Tensor:
        return swap(
            features, source, target, "random", prob=0.3, generator=torch.Generator().manual_seed(seed)
        ).replaced

    first, again, other = run(7), run(7), run(8)
    assert torch.equal(first, again) and not torch.equal(first, other)
    assert 0.27 < first.float().mean().item() < 0.33


def test_random_target_uses_every_target_and_weights_act_as_a_prior(
    source: ConceptBank, target: ConceptBank
) -> None:
    features = scene(source, torch.zeros(3000, dtype=torch.long))  # every patch is a car
    g = torch.Generator().manual_seed(0)
    uniform = swap(features, source, target, "random", generator=g).stats.replaced_into[0] / 3000
    assert torch.all((uniform - 1 / 3).abs() < 0.04)
    prior = swap(features, source, target, {"car": {"deer": 3.0, "house": 1.0}}, generator=g)
    share = prior.stats.replaced_into[0] / 3000
    assert share[1].item() == 0 and abs(share[0].item() - 0.75) < 0.04
    assert prior.stats.as_dict()["concepts"]["car"]["into"].keys() == {"deer", "house"}


def test_callable_rule_chooses_per_patch_and_minus_one_keeps(
    source: ConceptBank, target: ConceptBank
) -> None:
    features = scene(source, labels_grid((5, 5)))

    def cone_for_first_row(features, match, source, target, generator):  # noqa: ANN001, ANN202
        chosen = torch.full_like(match.index, -1)
        chosen[0] = 1
        return chosen

    result = swap(features, source, target, cone_for_first_row)
    assert result.replaced[0].all() and not result.replaced[1:].any()
    assert torch.equal(result.features[0], target.embeddings[1].expand(5, D))
    assert int(result.stats.replaced_into[:, 1].sum()) == 5


def test_registered_rule_nearest_to_concept(source: ConceptBank) -> None:
    # Targets are near-copies of two sources, so the rule must send car -> truck and tree -> bush.
    near = ConceptBank(("bush", "truck"), unit(basis([2, 0]) + 0.1 * basis([5, 5])), "fake-model")
    features = scene(source, torch.tensor([0, 2, 0, 2]))
    assert "nearest_to_concept" in rule_names() and "nearest_to_patch" in rule_names()
    result = swap(features, source, near, "nearest_to_concept")
    assert torch.equal(result.features, near.embeddings[torch.tensor([1, 0, 1, 0])])
    assert torch.equal(swap(features, source, near, nearest_to_concept).features, result.features)


@pytest.mark.parametrize(
    "bad_output",
    [
        lambda m: m.index.float(),
        lambda m: m.index[..., :1],
        lambda m: torch.full_like(m.index, 3),
        lambda m: torch.full_like(m.index, -2),
    ],
)
def test_rule_output_is_checked(source: ConceptBank, target: ConceptBank, bad_output) -> None:  # noqa: ANN001
    with pytest.raises(ValueError, match="mapping rule"):
        swap(source.embeddings, source, target, lambda f, m, s, t, g: bad_output(m))


@pytest.mark.parametrize(
    ("mapping", "needle"),
    [
        ({}, "at least one source"),
        ({"deer": "cone"}, "not in the bank"),
        ({"car": "truck"}, "not in the bank"),
        ({"car": []}, "at least one target"),
        ({"car": ["deer", "deer"]}, "twice"),
        ({"car": {"deer": 0.0}}, "weights"),
        ({"car": {"deer": math.inf}}, "weights"),
        ("teleport", "mapping must be"),
        (3, "mapping must be"),
    ],
)
def test_bad_mappings_are_rejected(
    source: ConceptBank, target: ConceptBank, mapping: object, needle: str
) -> None:
    with pytest.raises(ValueError, match=needle):
        swap(source.embeddings, source, target, mapping)  # type: ignore[arg-type]


@pytest.mark.parametrize("prob", [-0.1, 1.01, math.nan, "1", None])
def test_bad_prob_is_rejected(source: ConceptBank, target: ConceptBank, prob: object) -> None:
    with pytest.raises(ValueError, match="prob"):
        swap(source.embeddings, source, target, prob=prob)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="prob"):
        SwapTransform(source, target, prob=prob)  # type: ignore[arg-type]


def test_register_rule_refuses_reserved_and_taken_names() -> None:
    with pytest.raises(ValueError, match="name"):
        register_rule("random")
    with pytest.raises(ValueError, match="already registered"):
        register_rule("nearest_to_concept")(lambda f, m, s, t, g: m.index)


def test_batched_equals_frame_by_frame(source: ConceptBank, target: ConceptBank) -> None:
    features = scene(source, labels_grid((3, 4, 5)))
    kwargs = {"mapping": "random", "threshold": 0.6, "prob": 0.5}
    g = torch.Generator().manual_seed(11)
    batched = swap(features, source, target, generator=g, **kwargs)
    g = torch.Generator().manual_seed(11)
    frames = [swap(frame, source, target, generator=g, **kwargs) for frame in features]
    assert torch.equal(batched.features, torch.stack([f.features for f in frames]))
    assert torch.equal(batched.replaced, torch.stack([f.replaced for f in frames]))
    total = frames[0].stats + frames[1].stats + frames[2].stats
    assert total.patches == 60 and torch.equal(total.replaced_into, batched.stats.replaced_into)
    cross = [cross_modal(frame, source, 0.7).features for frame in features]
    assert torch.equal(cross_modal(features, source, 0.7).features, torch.stack(cross))


def test_stats_as_dict_is_json_and_adding_foreign_stats_fails(
    source: ConceptBank, target: ConceptBank
) -> None:
    result = swap(scene(source, labels_grid((4, 4))), source, target, {"sky": "cone"})
    counts = json.loads(json.dumps(result.stats.as_dict()))
    assert counts["patches"] == 16 and set(counts["concepts"]) == set(SOURCES)
    assert counts["concepts"]["sky"]["into"] == (
        {"cone": counts["concepts"]["sky"]["replaced"]} if counts["concepts"]["sky"]["replaced"] else {}
    )
    assert counts["replaced_fraction"] == counts["concepts"]["sky"]["replaced"] / 16
    with pytest.raises(ValueError, match="same source and target"):
        result.stats + cross_modal(source.embeddings, source, None).stats


# --- transforms ---------------------------------------------------------------------------------


def test_swap_transform_stream_advances_resets_and_survives_pickling(
    source: ConceptBank, target: ConceptBank
) -> None:
    features = scene(source, labels_grid((2, 6, 6)))
    transform = SwapTransform(source, target, "random", threshold=0.5, prob=0.5, seed=3)
    assert isinstance(transform, LatentTransform)
    first = transform.apply(features)
    second = transform.apply(features)
    assert not torch.equal(first.replaced, second.replaced)
    transform.reset()
    assert torch.equal(transform(features), first.features)  # __call__ returns the features only
    shipped = pickle.loads(pickle.dumps(transform))
    assert torch.equal(shipped(features), transform(features))  # same stream position
    explicit = transform.apply(features, torch.Generator().manual_seed(3))
    transform.reset()
    assert torch.equal(explicit.replaced, transform.apply(features).replaced)


@pytest.mark.parametrize(
    "mapping", ["random", {"car": ["deer", "cone"], "sky": {"house": 2.0}}, "nearest_to_patch"]
)
@pytest.mark.parametrize("threshold", [None, 0.4, math.inf])
def test_swap_transform_config_round_trip(
    source: ConceptBank, target: ConceptBank, mapping: object, threshold: float | None
) -> None:
    transform = SwapTransform(source, target, mapping, threshold=threshold, prob=0.7, seed=5)  # type: ignore[arg-type]
    config = json.loads(json.dumps(transform.to_config(), allow_nan=False))
    rebuilt = transform_from_config(config)
    assert isinstance(rebuilt, SwapTransform) and rebuilt.to_config() == transform.to_config()
    features = scene(source, labels_grid((3, 5)))
    assert torch.equal(rebuilt(features), transform(features))


def test_transform_from_a_json_file_or_inline_json(source: ConceptBank, tmp_path) -> None:
    transform = CrossModalTransform(source, 0.8)
    text = json.dumps(transform.to_config())
    (tmp_path / "cross.json").write_text(text)
    for spec in (str(tmp_path / "cross.json"), text):
        rebuilt, config = transform_from_spec(spec)
        assert config == json.loads(text) and rebuilt.to_config() == transform.to_config()
    with pytest.raises(ValueError, match="--latent: .*missing.json' is neither inline JSON nor a file"):
        transform_from_spec(str(tmp_path / "missing.json"), option="--latent")
    with pytest.raises(ValueError, match="--latent must be a JSON file or inline JSON"):
        transform_from_spec("{not json", option="--latent")


def test_unregistered_callable_has_no_config_but_pickles(source: ConceptBank, target: ConceptBank) -> None:
    transform = SwapTransform(source, target, _keep_everything)
    with pytest.raises(ValueError, match="register_rule"):
        transform.to_config()
    assert torch.equal(pickle.loads(pickle.dumps(transform))(source.embeddings), source.embeddings)
    registered = SwapTransform(source, target, nearest_to_concept)
    assert registered.to_config()["mapping"] == "nearest_to_concept"


def _keep_everything(features, match, source, target, generator):  # noqa: ANN001, ANN202
    return torch.full_like(match.index, -1)


def test_cross_modal_and_subset_transforms(source: ConceptBank) -> None:
    features = scene(source, labels_grid((2, 3, 3)))
    cross = CrossModalTransform(source, 0.8)
    assert torch.equal(cross(features), cross_modal(features, source, 0.8).features)
    subset = SubsetTransform(source, ["road", "sky"])
    assert subset.concepts == ("road", "sky")
    assert torch.equal(subset(features), cross_modal(features, source.subset(["road", "sky"]), None).features)
    assert subset.apply(features).replaced.all()
    for transform in (cross, subset, CrossModalTransform(source, math.inf)):
        config = json.loads(json.dumps(transform.to_config(), allow_nan=False))
        rebuilt = transform_from_config(config)
        assert type(rebuilt) is type(transform) and torch.equal(rebuilt(features), transform(features))
        assert torch.equal(pickle.loads(pickle.dumps(transform))(features), transform(features))
    with pytest.raises(ValueError, match="not in the bank"):
        SubsetTransform(source, ["road", "deer"])
    with pytest.raises(ValueError, match="texts"):
        SubsetTransform(source, [])


def test_transform_configs_without_embeddings_need_the_model() -> None:
    model = FakeModel()
    bank = ConceptBank.from_model(model, ["car", "tree", "road"])
    config = SubsetTransform(bank, ["car", "road"]).to_config(include_embeddings=False)
    assert torch.equal(
        transform_from_config(config, model).bank.embeddings, bank.subset(["car", "road"]).embeddings
    )
    with pytest.raises(ValueError, match="model is required"):
        transform_from_config(config)


@pytest.mark.parametrize(
    ("config", "needle"),
    [
        ({"kind": "blur"}, "kind"),
        ([1, 2], "kind"),
        ({"kind": "cross_modal", "bank": {}}, "threshold"),
        ({"kind": "cross_modal", "bank": {"texts": ["a"]}, "threshold": None}, "model_id"),
    ],
)
def test_bad_transform_configs(config: object, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        transform_from_config(config)  # type: ignore[arg-type]


def test_seed_must_be_a_non_negative_integer(source: ConceptBank, target: ConceptBank) -> None:
    for seed in (-1, 1.5, True):
        with pytest.raises(ValueError, match="seed"):
            SwapTransform(source, target, seed=seed)  # type: ignore[arg-type]
