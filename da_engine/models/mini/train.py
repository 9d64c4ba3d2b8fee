"""Train the built-in `mini` model: `python -m da_engine.models.mini.train [--seed 0] [--out DIR]`.

Reproduces the shipped weights from a seed: renders the DriveWorld training set (every scenario
factor), captions it, embeds all strings once with the frozen MiniLM, then trains the image tower
against those fixed text embeddings (a locked text tower) with these losses:

- dense: `masked` patch features at the last layer (the product's exact forward, under a mask
  setting drawn per step, at stride 16, 8 or 4) vs the class bank (half the steps the product's
  default prompts, else random phrasings); soft targets = class shares of each patch's central
  cell, class-balanced; some steps run on zoomed-in crops so small objects own whole cells;
- deep supervision: the patch tokens after layers 2, 4 and 5 through linear probes (dropped after
  training) vs the same bank, which makes the tokens the last layer reads local and semantic early;
- frame: whole-frame and crop embeddings vs their captions (InfoNCE, equal content = positives);
- attribute: whole-frame embeddings vs one prompt per scene/season/weather/time value;
- region: region-masked class-token features of objects vs their captions (subtype, colour).

Each step's randomness is a function of (seed, step) alone, so a run resumed from its checkpoint
(`runs/mini/checkpoint.pt`, written every few minutes) continues exactly as if uninterrupted. The
final weights and manifest go to `da_engine/assets/mini/` (or `--out`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from da_engine.models.hf import CLIPBackend
from da_engine.models.mini import objective as obj
from da_engine.models.mini.data import ATTRIBUTES, TrainSet, build_trainset, render_labelled
from da_engine.models.mini.model import MiniConfig, build_mini, image_tower_state, init_sincos_positions
from da_engine.models.mini.quality import class_names, confusion, label_shares, mean_iou, segment
from da_engine.models.mini.text import MiniLMTextEncoder
from da_engine.models.mini.weights import ASSET_DIR, REBUILD_COMMAND, machine_description, save_verified
from da_engine.models.text import DEFAULT_TEMPLATES
from da_engine.runtime import tune_allocator

RUN_DIR = Path("runs/mini")
# World seeds: training frames come from train_world_seed(seed), validation from VAL_WORLD_SEED, and the
# benchmark from EVAL_WORLD_SEED; the three never meet.
VAL_WORLD_SEED = 900_001
# Bump when the training set's construction changes, so a cached set from older code is not reused.
DATA_VERSION = 2
MAX_SCALE = 100.0
# Classes that cover a few pixels of few frames: small obstacles and thin structures.
RARE_CLASSES = ("animal", "pedestrian", "cone", "roadblock", "chair", "house", "pole", "fence", "bush")
EVAL_WORLD_SEED = 900_002


def train_world_seed(seed: int) -> int:
    return 1_000 + seed


@dataclass(frozen=True)
class LossWeights:
    dense: float = 1.0
    frame: float = 0.5
    attribute: float = 1.0
    region: float = 0.25
    # Deep supervision, per probed layer: that layer's patch tokens through a linear probe (dropped after
    # training) vs the class bank. The masked last layer reads these tokens; a direct signal on every
    # token makes them local and semantic far sooner than the class-token path alone does.
    deep: float = 0.3


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    frames: int = 6000
    val_frames: int = 96
    steps: int = 3000
    # (stride, share of steps, frames per step): overlapping strides cost more tokens per frame, so
    # they get smaller batches; their targets are the central cells the extractor's upsampling uses.
    stride_mix: tuple[tuple[int, float, int], ...] = ((16, 0.5, 32), (8, 0.35, 12), (4, 0.15, 3))
    crop_batch: int = 8
    canonical_share: float = 0.5  # steps whose class bank is the default prompts rather than random phrasings
    init_scale: float = 50.0  # initial logit scale: MiniLM's class prompts are close together (cos 0.5-0.8)
    zoom_share: float = 0.3  # steps on random zoomed-in crops of the frames (dense and attribute losses)
    max_zoom: float = 2.5
    rare_boost: float = 3.0  # frames with a rare class are drawn (1 + rare_boost) times as often
    class_balance: float = 0.5  # dense-loss class weight = frequency ** -class_balance (rare classes count)
    max_class_weight: float = 10.0
    lr: float = 1.5e-3
    min_lr: float = 2e-5
    weight_decay: float = 0.05
    warmup: int = 100
    grad_clip: float = 1.0
    checkpoint_seconds: float = 300.0
    log_every: int = 25
    val_every: int = 500
    # One thread: on a shared 2-core machine two OpenMP threads per process oversubscribe the cores and
    # a training step runs ~6x slower than with one (measured).
    threads: int = 1
    deep_layers: tuple[int, ...] = (2, 4, 5)  # 1-based encoder layers (< depth) whose tokens are probed
    model: MiniConfig = field(default_factory=MiniConfig)
    loss: LossWeights = field(default_factory=LossWeights)

    def __post_init__(self) -> None:
        positive = ("frames", "steps", "crop_batch", "log_every", "val_every", "threads")
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"TrainConfig.{name} must be an int >= 1, got {value!r}")
        if (
            not self.stride_mix
            or any(self.model.patch % s or share < 0 or batch < 1 for s, share, batch in self.stride_mix)
            or sum(share for _, share, _ in self.stride_mix) <= 0
        ):
            raise ValueError(
                "TrainConfig.stride_mix must list (stride dividing the patch size, share >= 0, batch >= 1) "
                f"with a positive total share, got {self.stride_mix}"
            )
        if any(not 1 <= layer < self.model.depth for layer in self.deep_layers):
            raise ValueError(
                f"TrainConfig.deep_layers must be 1-based layers below the last ({self.model.depth}), "
                f"got {self.deep_layers}"
            )
        if not (self.lr > 0 and 0 <= self.min_lr <= self.lr):
            raise ValueError(
                f"TrainConfig.lr must be > 0 and min_lr in [0, lr], got {self.lr}, {self.min_lr}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def learning_rate(config: TrainConfig, step: int) -> float:
    """Linear warm-up, then cosine decay to min_lr."""
    if step < config.warmup:
        return config.lr * (step + 1) / config.warmup
    progress = (step - config.warmup) / max(1, config.steps - config.warmup)
    return config.min_lr + 0.5 * (config.lr - config.min_lr) * (1 + math.cos(math.pi * min(progress, 1.0)))


class Trainer:
    """Model, optimiser and the per-step batch sampling over one TrainSet."""

    def __init__(self, config: TrainConfig, data: TrainSet) -> None:
        self.config = config
        self.data = data
        self.model = build_mini(config.model, seed=config.seed).train()
        self.log_scale = nn.Parameter(torch.tensor(math.log(config.init_scale)))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed + 1)
            self.probes = nn.ModuleList(
                nn.Linear(config.model.width, config.model.embed_dim) for _ in config.deep_layers
            )
        init_sincos_positions(self.model)
        decay = [p for n, p in self.model.named_parameters() if p.requires_grad and p.ndim >= 2]
        rest = [p for n, p in self.model.named_parameters() if p.requires_grad and p.ndim < 2]
        self.optimizer = torch.optim.AdamW(
            [
                {"params": decay, "weight_decay": config.weight_decay},
                {"params": [*rest, *(p.bias for p in self.probes), self.log_scale], "weight_decay": 0.0},
                {"params": [p.weight for p in self.probes], "weight_decay": config.weight_decay},
            ],
            lr=config.lr,
            betas=(0.9, 0.98),  # CLIP's: a shorter second-moment memory suits a short schedule
        )
        self.step = 0
        self.elapsed = 0.0
        # Frames showing a rare class (a few pixels of cone or pedestrian) are drawn more often.
        rare = torch.tensor([data.classes.index(c) for c in RARE_CLASSES if c in data.classes])
        pixels = (data.labels[..., None] == rare.to(torch.uint8)).flatten(1, 2).sum(1)  # (N, rare)
        self.frame_weight = 1.0 + config.rare_boost * (pixels >= 8).any(-1).float()
        self.frame_regions = [[] for _ in range(len(data.frames))]
        for index, frame in enumerate(data.region_frame.tolist()):
            self.frame_regions[frame].append(index)
        self.max_regions = max((len(r) for r in self.frame_regions), default=0)
        # The product's own default query per class ("a photo of a road."), what users and the benchmark ask.
        index = {text: i for i, text in enumerate(data.texts)}
        prompts = [DEFAULT_TEMPLATES[0].replace("{}", name) for name in class_names(data.classes)]
        missing = [p for p in prompts if p not in index]
        if missing:
            raise ValueError(f"data: the training set lacks the default class prompts {missing}; rebuild it")
        self.canonical_bank = torch.tensor([index[p] for p in prompts])
        counts = torch.bincount(data.labels.flatten().long(), minlength=256)[: len(data.classes)].double()
        frequency = (counts / counts.sum()).float()
        weight = frequency.clamp_min(1e-8) ** -config.class_balance
        weight = weight / (weight * frequency).sum()  # pixel-weighted mean 1
        self.class_weight = weight.clamp(max=config.max_class_weight)

    # ------------------------------------------------------------------------------ checkpoints
    def state(self) -> dict[str, Any]:
        return {
            "model": image_tower_state(self.model),
            "log_scale": self.log_scale.detach().clone(),
            "probes": self.probes.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
            "elapsed": self.elapsed,
            "config": self.config.to_dict(),
        }

    def load_state(self, state: dict[str, Any]) -> None:
        # The thread count is a machine setting: a run may resume with another (results then agree to
        # float rounding, not bit for bit); every other field must match.
        ours = {k: v for k, v in self.config.to_dict().items() if k != "threads"}
        if {k: v for k, v in state["config"].items() if k != "threads"} != ours:
            raise ValueError(
                "checkpoint: it was written by a different TrainConfig; delete it or use that config"
            )
        self.model.load_state_dict(state["model"], strict=False)
        with torch.no_grad():
            self.log_scale.copy_(state["log_scale"])
        self.probes.load_state_dict(state["probes"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        self.elapsed = float(state["elapsed"])

    # ---------------------------------------------------------------------------------- batches
    def _texts(self, ids: torch.Tensor) -> torch.Tensor:
        return self.data.text_embeddings[ids]

    @staticmethod
    def _pick(bank: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """One valid id per row of a -1 padded (V, P) id table."""
        valid = (bank >= 0).float()
        choice = torch.multinomial(valid, 1, generator=generator)[:, 0]
        return bank[torch.arange(len(bank)), choice]

    def train_step(self) -> dict[str, float]:
        """One optimisation step; its randomness depends only on (seed, step)."""
        config, data, model = self.config, self.data, self.model
        gen = torch.Generator().manual_seed(config.seed * 1_000_003 + self.step)
        shares = torch.tensor([share for _, share, _ in config.stride_mix])
        stride, _, batch = config.stride_mix[int(torch.multinomial(shares, 1, generator=gen))]
        idx = torch.multinomial(self.frame_weight, batch, replacement=True, generator=gen)
        flip = torch.rand(batch, generator=gen) < 0.5
        setting = obj.TRAIN_MASKS[int(torch.randint(len(obj.TRAIN_MASKS), (), generator=gen))]
        zoomed = torch.rand((), generator=gen).item() < config.zoom_share

        frames, labels = data.frames[idx], data.labels[idx]
        frames = torch.where(flip[:, None, None, None], frames.flip(2), frames)
        labels = torch.where(flip[:, None, None], labels.flip(2), labels)
        grid = tuple((s - model.patch_size) // stride + 1 for s in frames.shape[1:3])
        if zoomed:  # small objects become big enough to own patches; regions/captions no longer apply
            frames, labels = zoom(frames, labels, config.max_zoom, gen)
            regions, region_rows, region_valid = None, None, torch.zeros(0, dtype=torch.bool)
        else:
            regions, region_rows, region_valid = self._regions(idx, flip, stride, grid)
        targets = label_shares(labels.numpy(), len(data.classes), model.patch_size, stride).flatten(1, 2)
        out = obj.tower_forward(model, model.preprocess(frames), setting, stride, regions)
        scale = self.log_scale.clamp(max=math.log(MAX_SCALE)).exp()

        losses: dict[str, torch.Tensor] = {}
        canonical = torch.rand((), generator=gen).item() < config.canonical_share
        bank = self._texts(self.canonical_bank if canonical else self._pick(data.class_bank, gen))
        losses["dense"] = obj.dense_loss(out.patches, bank, targets, scale, self.class_weight)
        for layer, probe in zip(config.deep_layers, self.probes, strict=True):
            tokens = probe(out.intermediate[layer - 1])
            losses[f"layer{layer}"] = obj.dense_loss(tokens, bank, targets, scale, self.class_weight)

        caption_ids = data.frame_texts[idx, torch.randint(data.frame_texts.shape[1], (batch,), generator=gen)]
        if zoomed:  # a zoomed frame is not what its caption describes: only the crops take part
            caption_ids = caption_ids[:0]
        crop_idx = torch.randint(len(data.crops), (config.crop_batch,), generator=gen)
        crop_flip = torch.rand(config.crop_batch, generator=gen) < 0.5
        crops = data.crops[crop_idx]
        crops = torch.where(crop_flip[:, None, None, None], crops.flip(2), crops)
        crop_embedding = obj.image_forward(model, model.preprocess(crops))
        crop_caption = data.crop_texts[
            crop_idx, torch.randint(data.crop_texts.shape[1], (len(crop_idx),), generator=gen)
        ]
        groups = torch.cat([caption_ids, len(data.texts) + data.crop_group[crop_idx]])
        losses["frame"] = obj.grouped_contrastive(
            torch.cat([out.image[: len(caption_ids)], crop_embedding]),
            self._texts(torch.cat([caption_ids, crop_caption])),
            groups,
            scale,
        )

        attribute_losses = []
        for column, name in enumerate(ATTRIBUTES):
            prompts = self._texts(self._pick(data.attribute_banks[name], gen))
            attribute_losses.append(obj.bank_loss(out.image, prompts, data.attributes[idx, column], scale))
        losses["attribute"] = torch.stack(attribute_losses).mean()

        if region_valid.any():
            rows = region_rows[region_valid]
            text_ids = data.region_texts[
                rows, torch.randint(data.region_texts.shape[1], (len(rows),), generator=gen)
            ]
            losses["region"] = obj.grouped_contrastive(
                out.regions[region_valid], self._texts(text_ids), data.region_group[rows], scale
            )

        weights = asdict(config.loss)
        total = sum(
            weights["deep" if name.startswith("layer") else name] * value for name, value in losses.items()
        )
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate(config, self.step)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        nn.utils.clip_grad_norm_(
            [*model.parameters(), *self.probes.parameters(), self.log_scale], config.grad_clip
        )
        self.optimizer.step()
        self.step += 1
        return {
            "loss": total.item(),
            **{k: v.item() for k, v in losses.items()},
            "scale": scale.item(),
            "stride": stride,
        }

    def _regions(
        self, idx: torch.Tensor, flip: torch.Tensor, stride: int, grid: tuple[int, ...]
    ) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor]:
        """(B, R, N) region masks of the batch's frames (flipped with them), their row ids, validity."""
        width = max(1, self.max_regions)
        rows = torch.full((len(idx), width), -1, dtype=torch.int64)
        for b, frame in enumerate(idx.tolist()):
            own = self.frame_regions[frame]
            rows[b, : len(own)] = torch.tensor(own, dtype=torch.int64)
        valid = rows >= 0
        if not valid.any():
            return None, rows, valid
        cover = self.data.region_cover[stride][rows.clamp(min=0)].float() * valid[..., None]
        cover = cover.view(len(idx), width, *grid)
        cover = torch.where(flip[:, None, None, None], cover.flip(-1), cover).flatten(2)
        return cover, rows, valid


def zoom(
    frames: torch.Tensor, labels: torch.Tensor, max_zoom: float, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random crops of 1/z of each frame (z uniform in [1, max_zoom]) resized back to the frame size.

    frames (B, H, W, 3) uint8 are resized bilinearly, labels (B, H, W) by nearest neighbour.
    """
    height, width = labels.shape[1:]
    out_frames, out_labels = torch.empty_like(frames), torch.empty_like(labels)
    for b in range(len(frames)):
        factor = 1.0 + (max_zoom - 1.0) * torch.rand((), generator=generator).item()
        crop_h, crop_w = max(1, round(height / factor)), max(1, round(width / factor))
        top = int(torch.randint(height - crop_h + 1, (), generator=generator))
        left = int(torch.randint(width - crop_w + 1, (), generator=generator))
        image = frames[b, top : top + crop_h, left : left + crop_w].permute(2, 0, 1)[None].float()
        image = nn.functional.interpolate(image, size=(height, width), mode="bilinear", align_corners=False)
        out_frames[b] = image[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8)
        label = labels[b, top : top + crop_h, left : left + crop_w][None, None].float()
        out_labels[b] = nn.functional.interpolate(label, size=(height, width), mode="nearest")[0, 0].to(
            labels.dtype
        )
    return out_frames, out_labels


def validate(model: CLIPBackend, frames: np.ndarray, labels: np.ndarray, classes: tuple[str, ...]) -> float:
    """mIoU of the default `masked` features (stride 16) on held-out validation frames."""
    model.eval()
    text = model.encode_text(class_names(classes))
    predicted = segment(model, frames, text)
    model.train()
    return mean_iou(confusion(labels, predicted, len(classes)))


def load_or_build_data(config: TrainConfig, run_dir: Path, log: Any) -> TrainSet:
    """The training set, cached in run_dir under a name that encodes what it depends on."""
    path = run_dir / f"trainset-v{DATA_VERSION}-seed{config.seed}-frames{config.frames}.pt"
    if path.is_file():
        log(f"loading cached training set {path}")
        return TrainSet.from_state(torch.load(path, weights_only=False))
    started = time.perf_counter()
    frames = render_labelled(config.frames, train_world_seed(config.seed))
    render_seconds = time.perf_counter() - started
    log(f"rendered {config.frames} frames in {render_seconds:.0f}s; captioning and embedding")
    data = build_trainset(frames, MiniLMTextEncoder(), seed=config.seed)
    data.meta["render_seconds"] = round(render_seconds, 1)
    data.meta["build_seconds"] = round(time.perf_counter() - started, 1)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.save(data.state(), path.with_suffix(".tmp"))
    path.with_suffix(".tmp").replace(path)
    log(f"training set: {json.dumps(data.meta)}")
    return data


def save_checkpoint(trainer: Trainer, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(trainer.state(), path.with_suffix(".tmp"))
    path.with_suffix(".tmp").replace(path)  # atomic: a kill mid-write never leaves a broken checkpoint


def run(
    config: TrainConfig,
    run_dir: Path = RUN_DIR,
    out_dir: Path = ASSET_DIR,
    command: str | None = None,
    log: Any = print,
) -> Path:
    """Train (resuming from run_dir/checkpoint.pt if present) and write verified weights to out_dir."""
    torch.set_num_threads(config.threads)
    wall_start = time.perf_counter()
    data = load_or_build_data(config, run_dir, log)
    val = render_labelled(config.val_frames, VAL_WORLD_SEED)
    trainer = Trainer(config, data)
    checkpoint = run_dir / "checkpoint.pt"
    if checkpoint.is_file():
        trainer.load_state(torch.load(checkpoint, weights_only=False))
        log(f"resumed from {checkpoint} at step {trainer.step}")
    last_save = time.perf_counter()
    history: list[dict[str, float]] = []
    while trainer.step < config.steps:
        started = time.perf_counter()
        stats = trainer.train_step()
        trainer.elapsed += time.perf_counter() - started
        history.append(stats)
        if trainer.step % config.log_every == 0 or trainer.step == config.steps:
            recent = history[-config.log_every :]
            means = {k: np.mean([h[k] for h in recent if k in h]) for k in recent[-1] if k != "stride"}
            log(
                f"step {trainer.step}/{config.steps} "
                + " ".join(f"{k}={v:.3f}" for k, v in means.items())
                + f" lr={learning_rate(config, trainer.step):.2e} train_s={trainer.elapsed:.0f}"
            )
        if trainer.step % config.val_every == 0 or trainer.step == config.steps:
            miou = validate(trainer.model, val.rgb, val.labels, val.classes)
            log(f"step {trainer.step} val_mIoU={miou:.3f}")
        if time.perf_counter() - last_save > config.checkpoint_seconds or trainer.step == config.steps:
            save_checkpoint(trainer, checkpoint)
            last_save = time.perf_counter()
    val_miou = validate(trainer.model, val.rgb, val.labels, val.classes)
    manifest = {
        "command": command or REBUILD_COMMAND,
        "seed": config.seed,
        "config": config.model.to_dict(),
        "train_config": config.to_dict(),
        "data": {
            **data.meta,
            "world_seed": train_world_seed(config.seed),
            "val_world_seed": VAL_WORLD_SEED,
            "eval_world_seed": EVAL_WORLD_SEED,
        },
        "train_seconds": round(trainer.elapsed, 1),
        "wall_seconds_this_run": round(time.perf_counter() - wall_start, 1),
        "val_miou_masked_default": round(val_miou, 4),
        "machine": machine_description(),
        "parameters": sum(p.numel() for p in trainer.model.parameters() if p.requires_grad),
    }
    path = save_verified(image_tower_state(trainer.model), out_dir, manifest)
    log(f"wrote {path} (val mIoU {val_miou:.3f})")
    return path


def parse_args(argv: list[str] | None = None) -> tuple[TrainConfig, Path, Path]:
    defaults = TrainConfig()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--frames", type=int, default=defaults.frames, help="training frames to render")
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--threads", type=int, default=defaults.threads)
    parser.add_argument(
        "--run-dir", type=Path, default=RUN_DIR, help="checkpoints and the cached training set"
    )
    parser.add_argument("--out", type=Path, default=ASSET_DIR, help="where the weights and manifest go")
    args = parser.parse_args(argv)
    config = replace(defaults, seed=args.seed, frames=args.frames, steps=args.steps, threads=args.threads)
    return config, args.run_dir, args.out


def main(argv: list[str] | None = None) -> None:
    config, run_dir, out_dir = parse_args(argv)
    command = "python -m da_engine.models.mini.train " + shlex.join(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    tune_allocator()  # run() sets the threads from the config

    def log(message: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)

    run(config, run_dir, out_dir, command.strip(), log)


if __name__ == "__main__":
    main()
