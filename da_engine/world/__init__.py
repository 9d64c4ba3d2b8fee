"""DriveWorld: the embedded closed-loop driving simulator.

Scenarios (`Scenario`, `PAPER_SCENARIOS`) -> procedural worlds (`build_world`) -> a batched first-person
renderer with exact per-pixel labels (`Renderer`, `sample_frames`) -> a gymnasium-style vector env with
kinematic bicycle dynamics, a privileged expert, failure checks and maneuver labels (`DriveWorld`), plus
expert-rollout datasets on disk (`collect_rollouts`, `RolloutDataset`).

    env = DriveWorld(list(PAPER_SCENARIOS.values()), num_envs=15)    # one env per paper row
    obs, info = env.reset(seed=0)                                     # obs: (15, 96, 160, 3) uint8
    obs, reward, terminated, truncated, info = env.step(env.expert_action())
    info["maneuver"], info["failure"], info["progress"]              # per env

    frames = sample_frames([ID_SCENARIO], n=64, seed=0)               # labelled frames, no env

Scenario codes spell every factor out (``rural-spring-dry-day-car-heldout_cars``); the paper's own
codes (which use S for spring and summer) are the keys of `PAPER_SCENARIOS`.

Semantic classes (`CLASSES`, label id = index; 255 = unlabelled, never drawn by the renderer):

====  ==============  ==========================================================================
id    class           what carries it
====  ==============  ==========================================================================
0     sky             everything above the horizon not covered by a backdrop or an object
1     road            paved lanes (and urban parking strips)
2     lane_marking    dashed centre line and solid edge lines
3     shoulder        gravel strip beside a rural road
4     grass           verges, pastures, urban lawns
5     field           crop fields beyond rural verges (rows along the road)
6     snow            snow-covered ground (winter verges and fields; shoulders in snowfall)
7     tree            trees (trunk and crown) and the distant rural treeline
8     bush            bushes and hedges
9     fence           roadside fences (wooden, metal, picket)
10    building        urban facades (windows included) and the distant skyline
11    sidewalk        urban sidewalks and plazas
12    pole            utility poles and street lamps
13    car             parked cars, car obstacles (training or held-out types)
14    animal          deer, cow, dog, horse, moose, sheep
15    pedestrian      people standing or walking
16    cone            traffic cones
17    roadblock       striped barrier boards, water-filled barriers
18    chair           wooden and plastic chairs
19    house           (toy) houses placed on the road as obstacles
====  ==============  ==========================================================================
"""

from da_engine.world.dataset import CollectConfig, RolloutDataset, collect_rollouts
from da_engine.world.dynamics import VehicleConfig
from da_engine.world.env import EGO_FIELDS, DriveWorld
from da_engine.world.expert import MANEUVERS, ExpertConfig
from da_engine.world.failures import FAILURES, FailureConfig, soft_success
from da_engine.world.frames import FrameBatch, Instance, sample_frames
from da_engine.world.labels import CLASS_ID, CLASSES, LABEL_COLOURS, UNLABELLED
from da_engine.world.layout import World, WorldConfig, build_world
from da_engine.world.render import Camera, Renderer, RenderOutput
from da_engine.world.scenario import (
    ACTORS,
    CAR_SETS,
    ID_SCENARIO,
    PAPER_SCENARIOS,
    REAL_CAR_SCENARIOS,
    SCENES,
    SEASONS,
    TIMES,
    WEATHERS,
    Scenario,
    as_scenario,
    paper_label,
)
from da_engine.world.sim import DrivingSim, SimConfig

__all__ = [
    "ACTORS",
    "CAR_SETS",
    "CLASSES",
    "CLASS_ID",
    "EGO_FIELDS",
    "FAILURES",
    "ID_SCENARIO",
    "LABEL_COLOURS",
    "MANEUVERS",
    "PAPER_SCENARIOS",
    "REAL_CAR_SCENARIOS",
    "SCENES",
    "SEASONS",
    "TIMES",
    "UNLABELLED",
    "WEATHERS",
    "Camera",
    "CollectConfig",
    "DriveWorld",
    "DrivingSim",
    "ExpertConfig",
    "FailureConfig",
    "FrameBatch",
    "Instance",
    "RenderOutput",
    "Renderer",
    "RolloutDataset",
    "Scenario",
    "SimConfig",
    "VehicleConfig",
    "World",
    "WorldConfig",
    "as_scenario",
    "build_world",
    "collect_rollouts",
    "paper_label",
    "sample_frames",
    "soft_success",
]
