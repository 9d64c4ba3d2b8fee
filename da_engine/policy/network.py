"""Policy networks: one transformer head over a grid of tokens, fed by a swappable stem.

Every method (ours, ivit, mf, no_fm) ends in the same head so that the comparison between them is a
comparison of what the policy sees, not of how big its head is:

    grid (B, H', W', D) --stem--> tokens (B, h*w, dim) --+pos, [CLS]--> transformer --> MLP --> action

* stem ``linear``: the learned 1x1 reduction D -> dim of a foundation-model feature grid (a token per
  patch).
* stem ``concepts``: a fixed first layer made of language. Each patch feature is replaced by its cosine
  similarity to the text embeddings of a concept vocabulary (``PolicyConfig.concepts``, e.g. "road",
  "grass", "car"; the basis is a buffer saved with the weights), then reduced 1x1 to dim. The policy
  reads the scene as "how much road, grass, car is in this patch", which the text alignment keeps
  stable under lighting, season and place, where the raw feature drifts (see docs/policy/README.md).
* stem ``cnn``: a small strided CNN trained from scratch on raw pixels (B, H, W, 3) (the no-FM baseline);
  its output cells become the tokens.

Optionally (``gate_background``) a gate made of language sits after the stem of a feature grid: each
patch is matched to its best concept among ``gate_vocabulary`` (cosine to their text embeddings, a
buffer saved with the weights), and the tokens of patches whose best match is a background concept
("grass", "tree", "building", ...) are replaced by a learned background token of that grid position.
The policy then reads only road, lane and obstacle patches as features and the rest as "background
here": what grows beside the road, a snow verge or a city facade, cannot steer it. Deployed on session
10's policy without training (32 model-selection episodes), that alone lifted rural snow from 0.15 to
0.67 and the city from 0.14 to 0.45 (see docs/policy/README.md). A patch an
obstacle shares with the verge matches both; ``gate_margin`` keeps such close calls as features, and
``gate_obstacle_threshold`` every patch the obstacle head flags in a first, ungated pass.

Optionally (``obstacle_head``) a linear probe on the encoder's patch tokens predicts, per token, whether
an obstacle covers its cell of the frame: an auxiliary training loss on privileged label maps that
teaches the tokens *where* obstacles are, which the action loss alone did not (see docs/policy/README.md).
Driving reads it only through the gate's exception and, optionally (``obstacle_channel``),
as a detection channel: each token gets the head's probability from an ungated first pass times a
learned vector, so "something stands here" reaches the action head whatever the thing looks like
(the shipped policy's head flags 90-94 % of an unseen animal's patches, and the policy does not swerve).

Optionally (``memory_steps``) the policy remembers where it saw obstacles: the [CLS] token gets a
learned projection of, per token, the largest first-pass obstacle probability of the last
``memory_steps`` control steps (`da_engine.policy.memory` keeps it in closed loop and rebuilds it from
recorded episodes for training). One frame does not say whether a car two metres left of its lane is
in the hold of a pass or has drifted there; what it saw a second ago does. The projection starts at
zero, so a policy given a memory drives exactly as before until training uses it.

Optionally (``drift_pairs``) the stem reads the features with a scene's drift taken out along directions
named in words: the text differences of pairs such as "summer:winter" or "rural:urban" span the
directions, and each grid row loses the part of its mean's departure from the ID row mean that lies
in that span (`da_engine.policy.drift` fills both). The gate and the first pass read the features as
they come, so what is verge and what is an obstacle is decided on what the model saw.

The head predicts the action in normalised units; the buffers ``action_mean``/``action_std`` (fitted on
the training labels) map it back to physical units (curvature 1/m, target speed m/s), so callers only
ever see physical actions.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

import torch
from torch import nn

Stem = Literal["linear", "concepts", "cnn"]
Pool = Literal["cls", "mean"]
ACTION_NAMES = ("curvature", "speed")
# Smallest label spread used for normalisation (1/m, m/s): a near-constant label (the expert's cruise
# speed) must not turn float noise into large normalised targets.
ACTION_STD_FLOOR = (1e-3, 0.1)


@dataclass(frozen=True)
class PolicyConfig:
    """Shape of a driving policy. ``grid`` and ``in_dim`` describe its input and are fixed at training."""

    in_dim: int  # D of the feature grid; 3 for the pixel stem
    grid: tuple[int, int]  # (H', W') of the feature grid; the frame size (H, W) for the pixel stem
    stem: Stem = "linear"
    dim: int = 128
    depth: int = 3
    heads: int = 4
    mlp_ratio: float = 2.0
    dropout: float = 0.1
    pool: Pool = "cls"
    cnn_channels: tuple[int, ...] = (24, 36, 48, 64)  # one stride-2 conv per entry, then a 1x1 to dim
    obstacle_head: bool = False  # the auxiliary per-token obstacle logit (training signal only)
    concepts: tuple[str, ...] = ()  # the vocabulary of the ``concepts`` stem (its basis is a buffer)
    gate_vocabulary: tuple[str, ...] = ()  # concepts each patch is matched to by the background gate
    gate_background: tuple[str, ...] = ()  # those whose patches become the learned background token
    gate_margin: float = 0.0  # cosine by which the best background word must beat every other word
    # Never gate a patch the obstacle head flags above this probability (an ungated pass first); None: off.
    gate_obstacle_threshold: float | None = None
    # Add the obstacle head's first-pass probability of each token, times a learned vector, to the token.
    obstacle_channel: bool = False
    # Drift removal (`da_engine.policy.drift`): "in:out" word pairs whose text differences span the
    # directions along which each grid row's departure from its ID mean is taken out of the features the
    # stem reads (the gate and the first pass read them as they come); empty: off.
    drift_pairs: tuple[str, ...] = ()
    # Remember the first-pass obstacle probabilities of this many past control steps; 0: off.
    memory_steps: int = 0
    # Drive on language: every patch feature is replaced by the text feature of its best-matching word
    # of this vocabulary before any part of the policy reads it (the paper's cross-modal transform at
    # threshold null, built in; `da_engine.policy.text`); empty: off.
    text_vocabulary: tuple[str, ...] = ()
    # 0: each patch reads as its best-matching word alone. > 0: as the mixture of the words' text features
    # weighted by softmax(similarity / text_temperature), so a near tie (a small animal between "road" and
    # "car") reads as part of each word rather than as the one that wins by a hair.
    text_temperature: float = 0.0

    def __post_init__(self) -> None:
        if self.stem not in ("linear", "concepts", "cnn"):
            raise ValueError(f"stem must be 'linear', 'concepts' or 'cnn', got {self.stem!r}")
        if (self.stem == "concepts") != bool(self.concepts):
            raise ValueError(
                f"the 'concepts' stem needs a non-empty concepts vocabulary and only it takes one, got "
                f"stem {self.stem!r} with {len(self.concepts)} concepts"
            )
        if bool(self.gate_vocabulary) != bool(self.gate_background) or not set(self.gate_background) <= set(
            self.gate_vocabulary
        ):
            raise ValueError(
                "the background gate needs a vocabulary and a non-empty background taken from it, got "
                f"vocabulary {self.gate_vocabulary} and background {self.gate_background}"
            )
        if not 0.0 <= self.gate_margin < 2.0:
            raise ValueError(f"gate_margin is a cosine difference in [0, 2), got {self.gate_margin}")
        if self.gate_obstacle_threshold is not None and not (
            self.gate_vocabulary and self.obstacle_head and 0.0 < self.gate_obstacle_threshold < 1.0
        ):
            raise ValueError(
                "gate_obstacle_threshold needs the background gate and the obstacle head, and is a "
                f"probability in (0, 1); got {self.gate_obstacle_threshold} (gate "
                f"{bool(self.gate_vocabulary)}, obstacle head {self.obstacle_head})"
            )
        if self.obstacle_channel and not self.obstacle_head:
            raise ValueError("obstacle_channel reads the obstacle head's probabilities: needs obstacle_head")
        malformed = [pair for pair in self.drift_pairs if len(pair.split(":")) != 2 or "" in pair.split(":")]
        if malformed or (self.drift_pairs and self.stem != "linear"):
            raise ValueError(
                f"drift_pairs take the form 'in:out' (e.g. 'summer:winter') and the linear stem; got "
                f"{malformed or list(self.drift_pairs)} with stem {self.stem!r}"
            )
        if self.memory_steps < 0 or (self.memory_steps and not (self.obstacle_head and self.pool == "cls")):
            raise ValueError(
                "memory_steps is a count of control steps >= 0, and a memory (> 0) needs the obstacle head "
                f"and pool 'cls'; got {self.memory_steps} (obstacle head {self.obstacle_head}, pool "
                f"{self.pool!r})"
            )
        if self.text_vocabulary and self.stem == "cnn":
            raise ValueError("text_vocabulary matches feature patches to text: not for the 'cnn' stem")
        if self.text_temperature < 0 or (self.text_temperature and not self.text_vocabulary):
            raise ValueError(
                "text_temperature is a cosine scale >= 0 (0: best match only) and needs a text_vocabulary; "
                f"got {self.text_temperature} with {len(self.text_vocabulary)} words"
            )
        if self.gate_vocabulary and self.stem == "cnn":
            raise ValueError("the background gate matches feature patches to text: not for the 'cnn' stem")
        if self.pool not in ("cls", "mean"):
            raise ValueError(f"pool must be 'cls' or 'mean', got {self.pool!r}")
        if self.in_dim < 1 or len(self.grid) != 2 or min(self.grid) < 1:
            raise ValueError(
                f"in_dim must be >= 1 and grid two positive sizes, got {self.in_dim}, {self.grid}"
            )
        if self.dim < 1 or self.depth < 1 or self.heads < 1 or self.dim % self.heads:
            raise ValueError(
                f"dim ({self.dim}) must be a positive multiple of heads ({self.heads}), depth >= 1"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.stem == "cnn" and (self.in_dim != 3 or not self.cnn_channels):
            raise ValueError("stem 'cnn' takes RGB pixels: in_dim must be 3 and cnn_channels non-empty")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        data = dict(data)
        data["grid"] = tuple(data["grid"])
        data["cnn_channels"] = tuple(data.get("cnn_channels", PolicyConfig.cnn_channels))
        for words in ("concepts", "gate_vocabulary", "gate_background", "drift_pairs", "text_vocabulary"):
            data[words] = tuple(data.get(words, ()))
        return cls(**data)


class PixelStem(nn.Module):
    """Strided CNN from raw pixels to a coarse grid of dim-channel cells (trained from scratch)."""

    def __init__(self, channels: tuple[int, ...], dim: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        previous = 3
        for width in channels:
            layers += [nn.Conv2d(previous, width, 5, stride=2, padding=2), nn.BatchNorm2d(width), nn.GELU()]
            previous = width
        layers.append(nn.Conv2d(previous, dim, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        # uint8 frames come straight from the cache or the renderer; floats are taken to be in [0, 1].
        x = pixels.float() / 255.0 if pixels.dtype == torch.uint8 else pixels
        x = self.net((x - 0.5).permute(0, 3, 1, 2))
        return x.flatten(2).transpose(1, 2)  # (B, h*w, dim)


class LinearStem(nn.Module):
    """The learned 1x1 reduction of foundation-model features D -> dim (one token per patch)."""

    def __init__(self, in_dim: int, dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(in_dim)
        self.proj = nn.Linear(in_dim, dim)

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        return self.proj(self.norm(grid.float())).flatten(1, 2)  # (B, H'*W', dim)


class ConceptStem(nn.Module):
    """Each patch feature's similarity to K concept text embeddings, then a 1x1 K -> dim.

    ``basis`` (K, D) starts as zeros; `DrivingPolicy.set_concept_basis` fills it from a `ConceptBank`
    before training and the state dict carries it, so a loaded policy needs no text encoder.
    """

    def __init__(self, in_dim: int, concepts: int, dim: int) -> None:
        super().__init__()
        self.register_buffer("basis", torch.zeros(concepts, in_dim))
        # Normalising each patch's K similarities removes the patch's own scale (cosine or dot product
        # read the same) and the band they live in: image-text similarities of a contrastive model sit
        # around 0.1-0.4, text features swapped in by a latent transform score far higher.
        self.norm = nn.LayerNorm(concepts)
        self.proj = nn.Linear(concepts, dim)

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        return self.proj(self.norm(grid.float() @ self.basis.T)).flatten(1, 2)  # (B, H'*W', dim)


def _fill_basis(basis: torch.Tensor, embeddings: torch.Tensor, name: str) -> None:
    """Copy (K, D) text embeddings, L2-normalised, into a basis buffer of exactly that shape."""
    if tuple(embeddings.shape) != tuple(basis.shape):
        raise ValueError(
            f"{name} embeddings must have shape {tuple(basis.shape)} (one row per word x in_dim), "
            f"got {tuple(embeddings.shape)}"
        )
    basis.copy_(nn.functional.normalize(embeddings.float(), dim=-1))


def wins_by_margin(
    grid: torch.Tensor, basis: torch.Tensor, chosen: torch.Tensor, margin: float
) -> torch.Tensor:
    """(B, H', W', D) -> (B, H'*W') bool: the patch's best concept of ``basis`` (V, D) is a ``chosen``
    one (V bools) by more than ``margin`` over the best other concept. The gate's rule with the
    background words chosen: a patch an obstacle shares with the verge scores close on both and stays
    a feature."""
    similarity = grid.float() @ basis.T
    best_chosen = similarity[..., chosen].max(-1).values
    best_other = similarity[..., ~chosen].max(-1).values
    return (best_chosen - best_other > margin).flatten(1)


def token_grid(config: PolicyConfig) -> tuple[int, int]:
    """(rows, cols) of the stem's tokens: the feature grid, or the pixel CNN's output cells."""
    if config.stem != "cnn":
        return config.grid
    h, w = config.grid
    for _ in config.cnn_channels:  # conv k=5, s=2, p=2 halves (rounding up) each side
        h, w = (h + 1) // 2, (w + 1) // 2
    return h, w


class DrivingPolicy(nn.Module):
    """Transformer over a token grid -> (curvature 1/m, target speed m/s)."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.stem: nn.Module
        if config.stem == "linear":
            self.stem = LinearStem(config.in_dim, config.dim)
        elif config.stem == "concepts":
            self.stem = ConceptStem(config.in_dim, len(config.concepts), config.dim)
        else:
            self.stem = PixelStem(config.cnn_channels, config.dim)
        if config.gate_vocabulary:
            self.register_buffer("gate_basis", torch.zeros(len(config.gate_vocabulary), config.in_dim))
            background = [word in config.gate_background for word in config.gate_vocabulary]
            self.register_buffer("gate_is_background", torch.tensor(background))
            # One per grid position: what a roadside patch reads as depends on where it is (left verge,
            # right verge, horizon), and a policy trained on real features learned that per position.
            self.background_token = nn.Parameter(torch.zeros(config.grid[0] * config.grid[1], config.dim))
        if config.drift_pairs:
            self.register_buffer("drift_basis", torch.zeros(len(config.drift_pairs), config.in_dim))
            self.register_buffer("drift_id_mean", torch.zeros(config.grid[0], config.in_dim))
        if config.text_vocabulary:
            self.register_buffer("text_basis", torch.zeros(len(config.text_vocabulary), config.in_dim))
        rows, cols = token_grid(config)
        tokens = rows * cols + (1 if config.pool == "cls" else 0)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, config.dim)) if config.pool == "cls" else None
        self.pos_embed = nn.Parameter(torch.randn(1, tokens, config.dim) * 0.02)
        layer = nn.TransformerEncoderLayer(
            config.dim,
            config.heads,
            int(config.dim * config.mlp_ratio),
            config.dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.encoder = nn.TransformerEncoder(layer, config.depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(config.dim)
        self.action_head = nn.Sequential(
            nn.Linear(config.dim, config.dim), nn.GELU(), nn.Linear(config.dim, len(ACTION_NAMES))
        )
        self.obstacle_head = nn.Linear(config.dim, 1) if config.obstacle_head else None
        # Zeros: a checkpoint given the channel drives exactly as before until training uses it.
        self.obstacle_embedding = nn.Parameter(torch.zeros(config.dim)) if config.obstacle_channel else None
        self.memory_proj = None
        if config.memory_steps:
            self.memory_proj = nn.Linear(rows * cols, config.dim)
            nn.init.zeros_(self.memory_proj.weight)  # silent until trained (module docstring)
            nn.init.zeros_(self.memory_proj.bias)
        self.register_buffer("action_mean", torch.zeros(len(ACTION_NAMES)))
        self.register_buffer("action_std", torch.ones(len(ACTION_NAMES)))

    def check_input(self, grid: torch.Tensor) -> None:
        expected = (*self.config.grid, self.config.in_dim)
        if grid.ndim != 4 or tuple(grid.shape[1:]) != expected:
            raise ValueError(
                f"policy input must have shape (B, {expected[0]}, {expected[1]}, {expected[2]}) "
                f"(the grid it was trained on), got {tuple(grid.shape)}"
            )

    def _read(self, grid: torch.Tensor) -> torch.Tensor:
        """Check the input grid and return what the policy reads of it: the grid itself, or with a
        ``text_vocabulary`` each patch's best-matching text feature (ties to the lower index, as
        `da_engine.latent.match`), or with a ``text_temperature`` the softmax mixture of them."""
        self.check_input(grid)
        if not self.config.text_vocabulary:
            return grid
        basis = self.text_basis.to(grid.dtype)
        similarity = grid @ basis.T
        if self.config.text_temperature:
            return torch.softmax(similarity / self.config.text_temperature, dim=-1) @ basis
        return basis[similarity.argmax(-1)]

    def set_action_stats(self, actions: torch.Tensor) -> None:
        """Fit the output scaling to training labels (N, 2) so the head learns unit-variance targets."""
        self.action_mean.copy_(actions.mean(0))
        self.action_std.copy_(torch.maximum(actions.std(0), torch.tensor(ACTION_STD_FLOOR)))

    def set_concept_basis(self, embeddings: torch.Tensor) -> None:
        """Fill the ``concepts`` stem's basis with (K, D) text embeddings, one row per config concept."""
        if not isinstance(self.stem, ConceptStem):
            raise ValueError(f"only the 'concepts' stem has a basis, this one is {self.config.stem!r}")
        _fill_basis(self.stem.basis, embeddings, "concept")

    def set_gate_basis(self, embeddings: torch.Tensor) -> None:
        """Fill the background gate's basis with (V, D) text embeddings, one row per vocabulary word."""
        if not self.config.gate_vocabulary:
            raise ValueError("this policy has no background gate (PolicyConfig.gate_vocabulary is empty)")
        _fill_basis(self.gate_basis, embeddings, "gate")

    def set_text_basis(self, embeddings: torch.Tensor) -> None:
        """Fill the text reading's basis with (K, D) text embeddings, one row per vocabulary word."""
        if not self.config.text_vocabulary:
            raise ValueError("this policy does not read text (PolicyConfig.text_vocabulary is empty)")
        _fill_basis(self.text_basis, embeddings, "text")

    def set_drift(self, basis: torch.Tensor, id_mean: torch.Tensor) -> None:
        """Fill the drift removal: (K, D) orthonormal directions, one per ``drift_pairs`` entry, and the
        (H', D) mean feature of each grid row in ID frames."""
        if not self.config.drift_pairs:
            raise ValueError("this policy has no drift removal (PolicyConfig.drift_pairs is empty)")
        for name, value in (("drift_basis", basis), ("drift_id_mean", id_mean)):
            expected = tuple(getattr(self, name).shape)
            if tuple(value.shape) != expected:
                raise ValueError(f"{name} must have shape {expected}, got {tuple(value.shape)}")
            getattr(self, name).copy_(value)

    def remove_drift(self, grid: torch.Tensor) -> torch.Tensor:
        """(B, H', W', D) -> the grid less, in every row, the part of the row mean's departure from its ID
        mean that lies along the drift basis, renormalised: an ID frame passes (nearly) unchanged."""
        basis, id_mean = self.drift_basis.to(grid.dtype), self.drift_id_mean.to(grid.dtype)
        departure = grid.mean(-2, keepdim=True) - id_mean[:, None]
        return nn.functional.normalize(grid - (departure @ basis.T) @ basis, dim=-1)

    def background_mask(self, grid: torch.Tensor) -> torch.Tensor:
        """(B, H', W', D) -> (B, H'*W') bool: patches whose best gate concept is a background one by more
        than ``gate_margin`` (`wins_by_margin`)."""
        return wins_by_margin(grid, self.gate_basis, self.gate_is_background, self.config.gate_margin)

    def normalise(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.action_mean) / self.action_std

    def denormalise(self, normalised: torch.Tensor) -> torch.Tensor:
        return normalised * self.action_std + self.action_mean

    def first_pass_obstacle_logits(self, grid: torch.Tensor) -> torch.Tensor:
        """(B, H', W', D) -> (B, h, w): the obstacle head on an ungated pass without the channel or the
        memory, what the gate's exception, the obstacle channel and the memory read."""
        return self.obstacle_logits(self._encode(self.stem(self._read(grid))))

    @torch.no_grad()
    def obstacle_probability(self, grid: torch.Tensor) -> torch.Tensor:
        """(B, H', W', D) -> (B, h*w): the first pass's probability that an obstacle covers each token."""
        return self._first_pass_probability(self.stem(self._read(grid)))

    @torch.no_grad()
    def _first_pass_probability(self, stem_tokens: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.obstacle_logits(self._encode(stem_tokens)).flatten(1))

    def forward_features(
        self,
        grid: torch.Tensor,
        obstacle_probability: torch.Tensor | None = None,
        memory: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, H', W', D) -> encoded tokens (B, [1 +] h*w, dim), the [CLS] token first when pooled by it.

        ``obstacle_probability`` (B, h*w): the first pass's obstacle probabilities, when the caller has
        them (training computes them on the unedited features); otherwise computed here when needed.
        ``memory`` (B, h*w): what a policy with ``memory_steps`` remembers (`da_engine.policy.memory`).
        """
        grid = self._read(grid)
        config = self.config
        if (memory is None) != (self.memory_proj is None):
            raise ValueError(
                f"this policy has memory_steps={config.memory_steps}: pass memory (B, h*w) exactly when it "
                "is > 0 (`da_engine.policy.memory` builds it)"
            )
        tokens = self.stem(self.remove_drift(grid) if config.drift_pairs else grid)
        reads_obstacles = config.obstacle_channel or config.gate_obstacle_threshold is not None
        if obstacle_probability is None and reads_obstacles:
            # With drift removal the first pass still reads the features as the model made them.
            first = self.stem(grid) if config.drift_pairs else tokens
            obstacle_probability = self._first_pass_probability(first)
        if config.gate_vocabulary:
            gated = self.background_mask(grid)
            if config.gate_obstacle_threshold is not None:
                # What the policy would see as an obstacle without the gate stays a feature: `mini`
                # often matches the patch an obstacle shares with the verge to a roadside word.
                gated &= obstacle_probability <= config.gate_obstacle_threshold
            tokens = torch.where(gated[..., None], self.background_token.to(tokens.dtype), tokens)
        if self.obstacle_embedding is not None:
            tokens = (
                tokens + obstacle_probability.detach()[..., None].to(tokens.dtype) * self.obstacle_embedding
            )
        return self._encode(tokens, memory)

    def _encode(self, tokens: torch.Tensor, memory: torch.Tensor | None = None) -> torch.Tensor:
        if self.cls_token is not None:
            cls = self.cls_token.expand(tokens.shape[0], -1, -1)
            if memory is not None and self.memory_proj is not None:
                cls = cls + self.memory_proj(memory.to(tokens.dtype))[:, None]
            tokens = torch.cat([cls, tokens], dim=1)
        return self.norm(self.encoder(tokens + self.pos_embed))

    def forward_head(self, tokens: torch.Tensor) -> torch.Tensor:
        """Encoded tokens -> (B, 2) normalised action."""
        pooled = tokens[:, 0] if self.cls_token is not None else tokens.mean(1)
        return self.action_head(pooled)

    def obstacle_logits(self, tokens: torch.Tensor) -> torch.Tensor:
        """Encoded tokens -> (B, h, w) logit that an obstacle covers each token's cell."""
        if self.obstacle_head is None:
            raise ValueError("this policy has no obstacle head (PolicyConfig.obstacle_head=False)")
        patches = tokens[:, 1:] if self.cls_token is not None else tokens
        return self.obstacle_head(patches)[..., 0].unflatten(1, token_grid(self.config))

    def forward_normalised(
        self,
        grid: torch.Tensor,
        obstacle_probability: torch.Tensor | None = None,
        memory: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return self.forward_head(self.forward_features(grid, obstacle_probability, memory))

    def forward(
        self,
        grid: torch.Tensor,
        obstacle_probability: torch.Tensor | None = None,
        memory: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, H', W', D) features (or (B, H, W, 3) pixels) -> (B, 2) physical actions (arguments as
        `forward_features`)."""
        return self.denormalise(self.forward_normalised(grid, obstacle_probability, memory))
