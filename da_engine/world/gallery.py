"""Pictures of DriveWorld: a contact sheet of every scenario and a GIF of an expert avoiding an obstacle.

    python -m da_engine.world.gallery [--out docs/world] [--seed 0]

writes `contact_sheet.png` (the 15 paper rows and the real-car obstacles; each cell is the camera frame
and its label overlay) and `expert_rollout.gif` (camera | labels, with the maneuver label per step).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from da_engine.world.env import DriveWorld
from da_engine.world.labels import CLASSES, LABEL_COLOURS
from da_engine.world.layout import WorldConfig, build_world
from da_engine.world.render import Renderer
from da_engine.world.scenario import ID_SCENARIO, PAPER_SCENARIOS, REAL_CAR_SCENARIOS, Scenario

_PALETTE = np.asarray(LABEL_COLOURS, dtype=np.uint8)
_SCALE = 2
_CAPTION_H = 14


def overlay(rgb: np.ndarray, labels: np.ndarray, alpha: float = 0.6) -> np.ndarray:
    """Blend label colours over a frame."""
    return (rgb * (1 - alpha) + _PALETTE[labels] * alpha).astype(np.uint8)


def _upscale(img: np.ndarray, k: int = _SCALE) -> np.ndarray:
    return img.repeat(k, axis=0).repeat(k, axis=1)


def _captioned(panel: np.ndarray, text: str) -> Image.Image:
    img = Image.new("RGB", (panel.shape[1], panel.shape[0] + _CAPTION_H), (20, 20, 20))
    img.paste(Image.fromarray(panel), (0, _CAPTION_H))
    ImageDraw.Draw(img).text((3, 1), text, fill=(235, 235, 235), font=ImageFont.load_default())
    return img


def _legend(width: int) -> Image.Image:
    cols = 5
    rows = -(-len(CLASSES) // cols)
    img = Image.new("RGB", (width, rows * 16 + 4), (20, 20, 20))
    draw = ImageDraw.Draw(img)
    for i, (name, colour) in enumerate(zip(CLASSES, LABEL_COLOURS, strict=True)):
        x, y = (i % cols) * (width // cols) + 4, (i // cols) * 16 + 3
        draw.rectangle((x, y, x + 12, y + 11), fill=colour)
        draw.text((x + 17, y), f"{i} {name}", fill=(235, 235, 235), font=ImageFont.load_default())
    return img


def gallery_scenarios() -> list[tuple[str, Scenario]]:
    rows = [(label, sc) for label, sc in PAPER_SCENARIOS.items()]
    return rows + [(f"real car: {kind}", sc) for kind, sc in REAL_CAR_SCENARIOS.items()]


def contact_sheet(seed: int = 0, columns: int = 2) -> Image.Image:
    """One cell per scenario: the camera frame and its label overlay, an actor about 9 m ahead."""
    entries = gallery_scenarios()
    scenarios = [sc for _, sc in entries]
    s_ego = 60.0
    world = build_world(
        scenarios,
        [seed] * len(scenarios),
        WorldConfig(road_length_m=400.0),
        obstacle_s=[np.asarray([s_ego + 13.0, s_ego + 70.0])] * len(scenarios),
    )
    s = np.full(len(scenarios), s_ego)
    x, y, h = world.road.offset_point(s, -world.road.half_width / 2)
    out = Renderer().render(world, x, y, h, s, frame_seed=np.arange(len(scenarios)))
    cells = []
    for i, (label, sc) in enumerate(entries):
        panel = np.concatenate([_upscale(out.rgb[i]), _upscale(overlay(out.rgb[i], out.labels[i]))], axis=1)
        cells.append(_captioned(panel, f"{label}   {sc.code}"))
    cw, ch = cells[0].size
    rows = -(-len(cells) // columns)
    legend = _legend(cw * columns)
    sheet = Image.new("RGB", (cw * columns, ch * rows + legend.size[1]), (20, 20, 20))
    for i, cell in enumerate(cells):
        sheet.paste(cell, ((i % columns) * cw, (i // columns) * ch))
    sheet.paste(legend, (0, ch * rows))
    return sheet


def expert_rollout(
    scenario: Scenario = ID_SCENARIO, seed: int = 0, seconds: float = 7.0
) -> list[Image.Image]:
    """Frames of the expert driving one episode with obstacles (camera | labels, maneuver caption)."""
    env = DriveWorld(
        [scenario],
        num_envs=1,
        render_labels=True,
        autoreset="disabled",
        world=WorldConfig(first_obstacle_m=(22.0, 22.0)),
    )
    obs, info = env.reset(seed=seed)
    frames = []
    for _ in range(round(seconds * env.sim.config.control_hz)):
        panel = np.concatenate([_upscale(obs[0]), _upscale(overlay(obs[0], info["labels"][0]))], axis=1)
        text = (
            f"t={info['t'][0] / env.sim.config.control_hz:4.1f}s  {info['maneuver'][0]:<11}  "
            f"offset {info['ego']['lateral_offset'][0]:+.2f} m  {scenario.code}"
        )
        # A small adaptive palette keeps the GIF small; these frames have few distinct colours anyway.
        frames.append(_captioned(panel, text).quantize(colors=64, method=Image.Quantize.MEDIANCUT))
        obs, _, terminated, truncated, info = env.step(env.expert_action())
        if terminated[0] or truncated[0]:
            break
    return frames


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/world"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    sheet_path = args.out / "contact_sheet.png"
    contact_sheet(args.seed).save(sheet_path, optimize=True)
    frames = expert_rollout(seed=args.seed)
    gif_path = args.out / "expert_rollout.gif"
    frames[0].save(gif_path, save_all=True, append_images=frames[1:], duration=100, loop=0, optimize=True)
    print(
        f"wrote {sheet_path} ({sheet_path.stat().st_size // 1024} KiB) and {gif_path} "
        f"({gif_path.stat().st_size // 1024} KiB, {len(frames)} frames)"
    )


if __name__ == "__main__":
    main()
