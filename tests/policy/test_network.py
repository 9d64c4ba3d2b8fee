"""The shared policy head: shapes, stems, output scaling and input checks."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from da_engine.policy.network import DrivingPolicy, PolicyConfig


def test_linear_stem_reads_a_feature_grid() -> None:
    policy = DrivingPolicy(PolicyConfig(in_dim=16, grid=(3, 5), dim=32, depth=1, heads=2))
    assert policy(torch.randn(4, 3, 5, 16)).shape == (4, 2)


@pytest.mark.parametrize("frame", [(16, 24), (15, 23)])
def test_cnn_stem_reads_uint8_pixels_of_any_size(frame: tuple[int, int]) -> None:
    config = PolicyConfig(in_dim=3, grid=frame, stem="cnn", dim=16, depth=1, heads=2, cnn_channels=(8, 8))
    pixels = torch.randint(0, 256, (2, *frame, 3), dtype=torch.uint8)
    assert DrivingPolicy(config).eval()(pixels).shape == (2, 2)


def test_outputs_are_in_physical_units() -> None:
    policy = DrivingPolicy(PolicyConfig(in_dim=4, grid=(2, 2), dim=8, depth=1, heads=2)).eval()
    torch.nn.init.zeros_(policy.action_head[-1].weight)
    torch.nn.init.zeros_(policy.action_head[-1].bias)
    policy.set_action_stats(torch.tensor([[0.01, 8.0], [0.03, 12.0]]))
    out = policy(torch.randn(3, 2, 2, 4))
    torch.testing.assert_close(out, torch.tensor([[0.02, 10.0]]).expand(3, 2))


def test_mean_pool_variant() -> None:
    policy = DrivingPolicy(PolicyConfig(in_dim=4, grid=(2, 2), dim=8, depth=1, heads=2, pool="mean"))
    assert policy.cls_token is None and policy(torch.randn(1, 2, 2, 4)).shape == (1, 2)


def test_wrong_input_grid_is_refused() -> None:
    policy = DrivingPolicy(PolicyConfig(in_dim=4, grid=(2, 2), dim=8, depth=1, heads=2))
    with pytest.raises(ValueError, match=r"shape \(B, 2, 2, 4\)"):
        policy(torch.randn(1, 3, 2, 4))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"stem": "mlp"}, "stem"),
        ({"pool": "max"}, "pool"),
        ({"dim": 10, "heads": 4}, "multiple of heads"),
        ({"dropout": 1.0}, "dropout"),
        ({"stem": "cnn"}, "in_dim must be 3"),
        ({"grid": (0, 4)}, "grid"),
        ({"stem": "concepts"}, "non-empty concepts vocabulary"),
        ({"concepts": ("road",)}, "non-empty concepts vocabulary"),
        ({"obstacle_channel": True}, "obstacle_channel .* needs obstacle_head"),
    ],
)
def test_bad_config_raises(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PolicyConfig(**{"in_dim": 8, "grid": (2, 2), **kwargs})


def test_config_round_trips_through_a_dict() -> None:
    config = PolicyConfig(in_dim=3, grid=(16, 24), stem="cnn", cnn_channels=(8, 16))
    assert PolicyConfig.from_dict(config.to_dict()) == config


def _concept_policy() -> DrivingPolicy:
    config = PolicyConfig(in_dim=8, grid=(2, 3), stem="concepts", concepts=("road", "car", "sky"), dim=8)
    policy = DrivingPolicy(replace(config, depth=1, heads=2))
    policy.set_concept_basis(torch.randn(3, 8))
    return policy.eval()


def test_concept_stem_reads_only_each_patchs_similarity_to_its_vocabulary() -> None:
    policy = _concept_policy()
    features = torch.randn(4, 2, 3, 8)
    basis = policy.stem.basis
    assert torch.allclose(basis.norm(dim=-1), torch.ones(3))
    # Scaling a patch feature or adding a part no concept explains (orthogonal to the basis) only scales
    # its K similarities, which the stem's normalisation removes: the policy reads the same scene.
    orthogonal = torch.randn(8)
    orthogonal -= basis.T @ torch.linalg.lstsq(basis.T, orthogonal).solution
    assert (basis @ orthogonal).abs().max() < 1e-5
    shifted = 3 * features + 2 * orthogonal
    torch.testing.assert_close(policy(features), policy(shifted), atol=1e-4, rtol=1e-4)
    other = torch.randn(4, 2, 3, 8)
    assert not torch.allclose(policy(features), policy(other))


def test_concept_basis_travels_in_the_state_dict() -> None:
    policy = _concept_policy()
    fresh = DrivingPolicy(policy.config).eval()
    fresh.load_state_dict(policy.state_dict())
    features = torch.randn(2, 2, 3, 8)
    torch.testing.assert_close(fresh(features), policy(features))


def test_concept_basis_must_match_the_vocabulary() -> None:
    with pytest.raises(ValueError, match=r"shape \(3, 8\)"):
        _concept_policy().set_concept_basis(torch.randn(2, 8))
    with pytest.raises(ValueError, match="only the 'concepts' stem"):
        DrivingPolicy(PolicyConfig(in_dim=8, grid=(2, 2), dim=8, depth=1, heads=2)).set_concept_basis(
            torch.randn(3, 8)
        )


def _gated_policy() -> DrivingPolicy:
    config = PolicyConfig(
        in_dim=8,
        grid=(2, 3),
        dim=8,
        depth=1,
        heads=2,
        gate_vocabulary=("road", "grass", "car"),
        gate_background=("grass",),
    )
    policy = DrivingPolicy(config)
    policy.set_gate_basis(torch.eye(3, 8))  # word i is the direction e_i
    with torch.no_grad():
        policy.background_token.normal_()
    return policy.eval()


def test_background_gate_makes_the_policy_blind_to_what_background_patches_show() -> None:
    policy = _gated_policy()
    features = torch.randn(4, 2, 3, 8).abs() * 0.1
    features[..., 0] += 1.0  # every patch best matches "road"...
    features[:, 0, :2, 0] -= 1.0
    features[:, 0, :2, 1] += 1.0  # ...but the first two of the top row best match "grass"
    assert policy.background_mask(features)[:, :2].all() and not policy.background_mask(features)[:, 2:].any()
    other_grass = features.clone()
    other_grass[:, 0, :2] = torch.randn(4, 2, 8).abs() * 0.1
    other_grass[:, 0, :2, 1] += 2.0  # still grass, another grass
    torch.testing.assert_close(policy(features), policy(other_grass))
    other_road = features.clone()
    other_road[:, 1, 2] += torch.randn(4, 8).abs() * 0.1  # a road patch's detail does reach the policy
    assert not torch.allclose(policy(features), policy(other_road))


def test_background_gate_margin_keeps_close_calls_as_features() -> None:
    policy = _gated_policy()
    features = torch.zeros(1, 2, 3, 8)
    features[..., 0] = 1.0  # road everywhere...
    features[0, 0, 0, :2] = torch.tensor([0.50, 0.53])  # ...grass by 0.03 in one patch
    features[0, 0, 1, :2] = torch.tensor([0.50, 0.60])  # ...grass by 0.10 in another
    assert policy.background_mask(features)[0, :2].tolist() == [True, True]
    margined = DrivingPolicy(replace(policy.config, gate_margin=0.05))
    margined.load_state_dict(policy.state_dict())
    assert margined.background_mask(features)[0, :3].tolist() == [False, True, False]
    with pytest.raises(ValueError, match="gate_margin is a cosine difference"):
        replace(policy.config, gate_margin=-0.1)


def test_background_gate_travels_in_the_config_and_state_dict() -> None:
    policy = _gated_policy()
    fresh = DrivingPolicy(PolicyConfig.from_dict(policy.config.to_dict())).eval()
    fresh.load_state_dict(policy.state_dict())
    features = torch.randn(2, 2, 3, 8)
    torch.testing.assert_close(fresh(features), policy(features))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"gate_vocabulary": ("road", "grass")},
        {"gate_background": ("grass",)},
        {"gate_vocabulary": ("road",), "gate_background": ("grass",)},
    ],
)
def test_background_gate_needs_its_background_inside_its_vocabulary(kwargs) -> None:
    with pytest.raises(ValueError, match="background gate needs a vocabulary"):
        PolicyConfig(in_dim=8, grid=(2, 2), **kwargs)
    with pytest.raises(ValueError, match="no background gate"):
        DrivingPolicy(PolicyConfig(in_dim=8, grid=(2, 2), dim=8, depth=1, heads=2)).set_gate_basis(
            torch.randn(3, 8)
        )


def test_gate_never_hides_a_patch_the_obstacle_head_flags() -> None:
    config = replace(_gated_policy().config, obstacle_head=True, gate_obstacle_threshold=0.5)
    policy = DrivingPolicy(config).eval()
    policy.load_state_dict({**policy.state_dict(), **_gated_policy().state_dict()}, strict=False)
    features = torch.zeros(2, 2, 3, 8)
    features[..., 0] = 1.0
    features[:, 0, 0, :2] = torch.tensor([0.0, 1.0])  # one grass patch
    other_grass = features.clone()
    other_grass[:, 0, 0, 2:] = 0.3  # the same grass patch, other details
    assert policy.obstacle_head is not None
    with torch.no_grad():
        policy.obstacle_head.weight.zero_()
        policy.obstacle_head.bias.fill_(-20.0)  # nothing flagged: the grass patch is gated
        torch.testing.assert_close(policy(features), policy(other_grass))
        policy.obstacle_head.bias.fill_(20.0)  # everything flagged: nothing is gated
        assert not torch.allclose(policy(features), policy(other_grass))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"gate_obstacle_threshold": 0.5},  # no gate, no obstacle head
        {"gate_obstacle_threshold": 0.5, "gate_vocabulary": ("road", "grass"), "gate_background": ("grass",)},
        {
            "gate_obstacle_threshold": 1.5,
            "obstacle_head": True,
            "gate_vocabulary": ("road", "grass"),
            "gate_background": ("grass",),
        },
    ],
)
def test_gate_obstacle_threshold_needs_the_gate_and_the_obstacle_head(kwargs) -> None:
    with pytest.raises(
        ValueError, match="gate_obstacle_threshold needs the background gate and the obstacle head"
    ):
        PolicyConfig(in_dim=8, grid=(2, 2), **kwargs)


def test_obstacle_channel_starts_silent_and_tells_the_policy_where_the_head_flags() -> None:
    """Added to trained weights the channel changes nothing until its vector moves; then the action
    follows the first pass's obstacle probabilities whatever the flagged patch's feature says."""
    plain = DrivingPolicy(PolicyConfig(in_dim=8, grid=(2, 3), dim=8, depth=1, heads=2, obstacle_head=True))
    policy = DrivingPolicy(replace(plain.config, obstacle_channel=True))
    policy.load_state_dict({**policy.state_dict(), **plain.state_dict()})
    plain.eval(), policy.eval()
    grid = torch.randn(4, 2, 3, 8)
    torch.testing.assert_close(policy(grid), plain(grid))
    assert policy.obstacle_head is not None and policy.obstacle_embedding is not None
    with torch.no_grad():
        policy.obstacle_embedding.copy_(torch.randn(8))  # not constant: LayerNorm would remove that
        policy.obstacle_head.weight.zero_()
        policy.obstacle_head.bias.fill_(-20.0)  # nothing flagged: the channel adds nothing
        torch.testing.assert_close(policy(grid), plain(grid))
        policy.obstacle_head.bias.fill_(20.0)
        assert not torch.allclose(policy(grid), plain(grid))
        given = torch.zeros(4, 6)  # a caller's first-pass probabilities win over the head's own
        read = policy.forward_head(policy.forward_features(grid, given))
        torch.testing.assert_close(read, plain.forward_normalised(grid))


def _drifting_policy() -> tuple[DrivingPolicy, DrivingPolicy, torch.Tensor]:
    """A policy, its twin with drift removal along e_0, and an ID frame whose row means are the ID means."""
    torch.manual_seed(0)
    plain = DrivingPolicy(PolicyConfig(in_dim=8, grid=(2, 3), dim=16, depth=1, heads=2)).eval()
    drifting = DrivingPolicy(replace(plain.config, drift_pairs=("day:night",))).eval()
    drifting.load_state_dict({**drifting.state_dict(), **plain.state_dict()})
    frame = torch.nn.functional.normalize(torch.randn(1, 2, 3, 8), dim=-1)
    drifting.set_drift(torch.eye(8)[:1], frame.mean(2)[0])
    return plain, drifting, frame


def test_drift_removal_makes_the_policy_blind_to_a_drift_along_its_directions_only() -> None:
    plain, drifting, frame = _drifting_policy()
    torch.testing.assert_close(drifting(frame), plain(frame))  # an ID frame reads as it is
    along = frame + 0.4 * torch.eye(8)[0]  # the whole scene shifted along the named direction
    torch.testing.assert_close(drifting.remove_drift(along), frame)
    torch.testing.assert_close(drifting(along), plain(frame))
    assert not torch.allclose(plain(along), plain(frame))
    across = frame + 0.4 * torch.eye(8)[1]  # a drift no pair names still reaches the policy
    assert not torch.allclose(drifting(across), plain(frame))


def test_drift_removal_travels_in_the_config_and_state_dict() -> None:
    _, drifting, frame = _drifting_policy()
    fresh = DrivingPolicy(PolicyConfig.from_dict(drifting.config.to_dict())).eval()
    fresh.load_state_dict(drifting.state_dict())
    shifted = frame + 0.3 * torch.eye(8)[0]
    torch.testing.assert_close(fresh(shifted), drifting(shifted))
    with pytest.raises(ValueError, match=r"drift_basis must have shape \(1, 8\)"):
        fresh.set_drift(torch.eye(8)[:2], frame.mean(2)[0])


@pytest.mark.parametrize(
    "kwargs", [{"drift_pairs": ("summer",)}, {"drift_pairs": ("summer:",)}, {"drift_pairs": ("a:b:c",)}]
)
def test_drift_pairs_take_the_form_in_out(kwargs) -> None:
    with pytest.raises(ValueError, match="drift_pairs take the form 'in:out'"):
        PolicyConfig(in_dim=8, grid=(2, 2), **kwargs)
    with pytest.raises(ValueError, match="no drift removal"):
        DrivingPolicy(PolicyConfig(in_dim=8, grid=(2, 2), dim=8, depth=1, heads=2)).set_drift(
            torch.eye(8)[:1], torch.zeros(2, 8)
        )


def _text_reading_policy() -> tuple[DrivingPolicy, DrivingPolicy, torch.Tensor]:
    """A gated policy with an obstacle head, its twin reading text over a 3-word vocabulary, the basis."""
    torch.manual_seed(0)
    plain = DrivingPolicy(
        PolicyConfig(
            in_dim=8,
            grid=(2, 3),
            dim=16,
            depth=1,
            heads=2,
            obstacle_head=True,
            obstacle_channel=True,
            gate_vocabulary=("road", "grass"),
            gate_background=("grass",),
        )
    )
    plain.set_gate_basis(torch.eye(2, 8))
    with torch.no_grad():
        plain.obstacle_embedding.normal_()
    plain.eval()
    reading = DrivingPolicy(replace(plain.config, text_vocabulary=("road", "grass", "car"))).eval()
    reading.load_state_dict({**reading.state_dict(), **plain.state_dict()})
    basis = torch.nn.functional.normalize(torch.randn(3, 8), dim=-1)
    reading.set_text_basis(basis)
    return plain, reading, basis


def test_text_reading_drives_as_the_cross_modal_transform_at_null_over_its_vocabulary() -> None:
    from da_engine.latent import ConceptBank, cross_modal

    plain, reading, basis = _text_reading_policy()
    features = torch.nn.functional.normalize(torch.randn(4, 2, 3, 8), dim=-1)
    as_text = cross_modal(features, ConceptBank(("road", "grass", "car"), basis, "test"), None).features
    # Every part reads the text features: the gate, the obstacle channel's first pass, the stem.
    torch.testing.assert_close(reading(features), plain(as_text))
    torch.testing.assert_close(reading.obstacle_probability(features), plain.obstacle_probability(as_text))
    # Only the words reach it: moving each patch towards its own best word changes no word.
    nudged = features + 0.5 * basis[(features @ basis.T).argmax(-1)]
    torch.testing.assert_close(reading(nudged), reading(features))
    assert not torch.allclose(plain(nudged), plain(features))


def test_text_reading_travels_in_the_config_and_state_dict() -> None:
    _, reading, basis = _text_reading_policy()
    fresh = DrivingPolicy(PolicyConfig.from_dict(reading.config.to_dict())).eval()
    fresh.load_state_dict(reading.state_dict())
    features = torch.randn(2, 2, 3, 8)
    torch.testing.assert_close(fresh(features), reading(features))
    with pytest.raises(ValueError, match=r"text embeddings must have shape \(3, 8\)"):
        fresh.set_text_basis(basis[:2])
    with pytest.raises(ValueError, match="does not read text"):
        DrivingPolicy(PolicyConfig(in_dim=8, grid=(2, 2), dim=8, depth=1, heads=2)).set_text_basis(basis)
    with pytest.raises(ValueError, match="text_vocabulary matches feature patches to text"):
        PolicyConfig(in_dim=3, grid=(16, 16), stem="cnn", text_vocabulary=("road",))
