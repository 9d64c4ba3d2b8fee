from __future__ import annotations

import numpy as np
import pytest

from da_engine.world import (
    CLASS_ID,
    CLASSES,
    PAPER_SCENARIOS,
    Camera,
    Renderer,
    Scenario,
    WorldConfig,
    build_world,
)
from da_engine.world.labels import UNLABELLED


def _render(renderer: Renderer, world, lane_pose, s: float = 60.0, **kw):
    x, y, h, s_arr = lane_pose(world, s)
    return renderer.render(world, x, y, h, s_arr, labels=True, instances=True, **kw)


def test_shapes_and_label_range(renderer, paper_world, lane_pose) -> None:
    out = _render(renderer, paper_world, lane_pose)
    n = paper_world.num_envs
    assert out.rgb.shape == (n, 96, 160, 3) and out.rgb.dtype == np.uint8
    assert out.labels.shape == (n, 96, 160) and out.labels.dtype == np.uint8
    assert out.labels.max() < len(CLASSES) and not (out.labels == UNLABELLED).any()
    # Above the horizon only sky, backdrop or standing things; below it, no sky.
    r0 = renderer.camera.first_ground_row
    assert not (out.labels[:, r0:] == CLASS_ID["sky"]).any()
    ground = [CLASS_ID[c] for c in ("road", "lane_marking", "shoulder", "grass", "field", "snow", "sidewalk")]
    assert not np.isin(out.labels[:, :r0], ground).any()


def test_configurable_resolution() -> None:
    world = build_world([PAPER_SCENARIOS["USDDC"]], [3], WorldConfig(road_length_m=300.0))
    s = np.asarray([40.0])
    x, y, h = world.road.offset_point(s, -world.road.half_width / 2)
    out = Renderer(Camera(height=48, width=64)).render(world, x, y, h, s)
    assert out.rgb.shape == (1, 48, 64, 3) and out.labels.shape == (1, 48, 64)
    with pytest.raises(ValueError, match="Camera.width"):
        Camera(width=7)
    with pytest.raises(ValueError, match="Camera.hfov_deg"):
        Camera(hfov_deg=200.0)


def test_label_map_is_what_was_drawn(renderer, paper_world, lane_pose) -> None:
    """Recolouring one class, or one object, changes exactly the pixels labelled with it."""
    before = _render(renderer, paper_world, lane_pose)
    world = paper_world.select(np.arange(paper_world.num_envs))
    road = CLASS_ID["road"]
    world.look.palette[:, road] = (1.0, 0.0, 0.0) if world.look.palette[0, road, 0] < 0.5 else (0.0, 0.0, 1.0)
    world.cache.clear()
    after = _render(renderer, world, lane_pose)
    changed = (before.rgb != after.rgb).any(axis=-1)
    assert np.array_equal(before.labels, after.labels)
    assert not changed[before.labels != road].any()
    # Where the road is visible at all (not lost in haze), the recolouring shows.
    near = before.depth < 60.0
    assert changed[(before.labels == road) & near].mean() > 0.99

    # The obstacle (prop slot 0 of every env) recoloured: only its instance pixels change.
    world = paper_world.select(np.arange(paper_world.num_envs))
    world.props.palette[:, 0] = 1.0 - world.props.palette[:, 0]
    after = _render(renderer, world, lane_pose)
    changed = (before.rgb != after.rgb).any(axis=-1)
    obstacle = before.instances == 1
    assert obstacle.sum() > 0
    assert not changed[~obstacle].any()
    assert changed[obstacle].mean() > 0.9
    kinds = {CLASSES[c] for c in np.unique(before.labels[obstacle])}
    assert kinds <= {"car", "animal"}


def test_instances_match_labels(renderer, paper_world, lane_pose) -> None:
    out = _render(renderer, paper_world, lane_pose)
    props, walls = paper_world.props, paper_world.walls
    from da_engine.world import catalog

    n_slot = props.sprite.shape[1]
    for b in range(paper_world.num_envs):
        for iid in np.unique(out.instances[b]):
            labels = np.unique(out.labels[b][out.instances[b] == iid])
            if iid == 0:
                continue
            if iid <= n_slot:
                kind = catalog.PROP_TYPES[props.ptype[b, iid - 1]].kind
            else:
                side, seg = divmod(int(iid) - 1 - n_slot, walls.s0.shape[2])
                kind = catalog.WALL_TYPES[walls.wtype[b, side, seg]].kind
            assert labels.tolist() == [CLASS_ID[kind]]


def test_deterministic_and_independent_of_batch(renderer, paper_world, lane_pose) -> None:
    a = _render(renderer, paper_world, lane_pose, frame_seed=np.arange(paper_world.num_envs))
    b = _render(renderer, paper_world, lane_pose, frame_seed=np.arange(paper_world.num_envs))
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.labels, b.labels)
    pick = np.asarray([10, 3])
    sub = paper_world.select(pick)
    c = _render(renderer, sub, lane_pose, frame_seed=pick)
    assert np.array_equal(c.rgb, a.rgb[pick]) and np.array_equal(c.instances, a.instances[pick])
    # The same scenario and seed give the same world whatever else is in the batch.
    rebuilt = build_world(
        [paper_world.scenarios[10]],
        [paper_world.seeds[10]],
        WorldConfig(road_length_m=400.0),
        obstacle_s=[np.asarray([75.0])],
    )
    d = _render(renderer, rebuilt, lane_pose, frame_seed=pick[:1])
    assert np.array_equal(d.rgb[0], a.rgb[10])


def test_replacing_envs_refreshes_cached_tables(renderer, lane_pose) -> None:
    cfg = WorldConfig(road_length_m=400.0)
    world = build_world([Scenario("rural"), Scenario("rural", "winter")], [1, 2], cfg)
    before = _render(renderer, world, lane_pose)
    world.assign(np.asarray([1]), build_world([Scenario("urban", "fall")], [9], cfg))
    after = _render(renderer, world, lane_pose)
    fresh = _render(renderer, build_world([Scenario("urban", "fall")], [9], cfg), lane_pose)
    assert np.array_equal(after.rgb[0], before.rgb[0])
    assert np.array_equal(after.rgb[1], fresh.rgb[0]) and np.array_equal(after.labels[1], fresh.labels[0])


def _bare_world(scenario: Scenario):
    """A world with its objects and walls removed: only ground, sky and backdrop remain."""
    world = build_world([scenario], [5], WorldConfig(road_length_m=300.0, obstacles=False))
    world.props.sprite[:] = -1
    world.walls.wtype[:] = -1
    return world


def test_ground_perspective(renderer) -> None:
    """On the straight start of a road the paved width in pixels times the row's distance is constant."""
    world = _bare_world(Scenario("rural", "summer"))
    cam = renderer.camera
    s = np.asarray([2.0])
    x, y, h = world.road.offset_point(s, np.asarray([0.0]))  # on the centreline, road straight ahead
    out = renderer.render(world, x, y, h, s)
    paved = np.isin(out.labels[0], [CLASS_ID["road"], CLASS_ID["lane_marking"]])
    road_width = 2 * float(world.road.half_width[0])
    rows = [
        v
        for v in range(cam.first_ground_row, cam.height)
        if 4.0 < cam.focal * cam.mount_height_m / (v + 0.5 - cam.cy) < 22.0
    ]
    assert len(rows) > 5
    for v in rows:
        z = cam.focal * cam.mount_height_m / (v + 0.5 - cam.cy)
        cols = np.nonzero(paved[v])[0]
        assert cols.size and np.all(np.diff(cols) == 1)  # one contiguous band
        width_m = cols.size * z / cam.focal
        assert abs(width_m - road_width) < 0.1 * road_width + 2 * z / cam.focal
        centre_col = cols.mean() + 0.5
        assert abs(centre_col - cam.cx) < 1.5  # straight ahead


def test_objects_scale_with_distance_and_occlude(renderer) -> None:
    world = build_world(
        [Scenario(actor="cone")] * 2,
        [11, 11],
        WorldConfig(road_length_m=300.0),
        obstacle_s=[np.asarray([60.0]), np.asarray([68.0])],
    )
    world.props.sprite[:, 1:] = -1  # keep only the obstacles
    world.walls.wtype[:] = -1
    s = np.full(2, 60.0 - 8.0 - renderer.camera.mount_forward_m)
    # Stand exactly behind the obstacle: same lateral offset, so it is centred in the view.
    x, y, h = world.road.offset_point(s, world.obstacles.d[:, 0])
    out = renderer.render(world, x, y, h, s)
    heights = [np.nonzero((out.labels[b] == CLASS_ID["cone"]).any(axis=1))[0].size for b in range(2)]
    depth = [float(out.depth[b][out.labels[b] == CLASS_ID["cone"]].min()) for b in range(2)]
    assert depth[1] > depth[0]
    assert heights[0] / heights[1] == pytest.approx(depth[1] / depth[0], rel=0.25)

    # A narrow near house in front of a far one: the near one wins wherever they overlap.
    world = build_world(
        [Scenario(actor="house")],
        [2],
        WorldConfig(road_length_m=300.0),
        obstacle_s=[np.asarray([60.0, 70.0])],
    )
    world.props.sprite[:, 2:] = -1
    world.props.width[0, 0] *= 0.5
    far_x, far_y, _ = world.road.offset_point(
        np.asarray([70.0 - world.obstacles.length[0, 1] / 2]), np.asarray([world.obstacles.d[0, 0] + 0.8])
    )
    world.props.x[0, 1], world.props.y[0, 1] = far_x[0], far_y[0]  # behind the near one, a bit aside
    s = np.asarray([52.0])
    x, y, h = world.road.offset_point(s, world.obstacles.d[:, 0])
    both = renderer.render(world, x, y, h, s, instances=True).instances[0]
    world.props.sprite[0, 1] = -1
    alone = renderer.render(world, x, y, h, s, instances=True).instances[0]
    assert (both == 2).sum() > 0 and (alone == 1).sum() > 0
    assert np.all(both[alone == 1] == 1)


def test_car_stays_in_view_while_passing(renderer) -> None:
    """Once the camera is past a stopped car's rear, its front face is still ahead to the side."""
    world = build_world(
        [Scenario(actor="car")], [4], WorldConfig(road_length_m=300.0), obstacle_s=[np.asarray([60.0])]
    )
    world.props.sprite[:, 2:] = -1  # only the obstacle's two faces
    world.walls.wtype[:] = -1
    length = world.obstacles.length[0, 0]
    lane_left = world.obstacles.d[:, 0] + 2.6  # passing position, left of the car
    views = []
    for cam_s in (60.0 - length / 2 - 8.0, 60.0):  # behind the car, then alongside its middle
        s = np.asarray([cam_s - renderer.camera.mount_forward_m])
        x, y, h = world.road.offset_point(s, lane_left)
        views.append(renderer.render(world, x, y, h, s, instances=True))
    behind, alongside = (v.instances[0] == 1 for v in views)
    assert behind.sum() > 0 and alongside.sum() > 0
    cols = np.nonzero(alongside.any(axis=0))[0]
    assert cols.min() > renderer.camera.width * 0.6  # off to the right, where the car is
    assert np.all(views[1].labels[0][alongside] == CLASS_ID["car"])


def _mean_rgb(out, env: int, cls: str) -> np.ndarray:
    return out.rgb[env][out.labels[env] == CLASS_ID[cls]].mean(axis=0)


def test_factors_are_visible(renderer, lane_pose) -> None:
    scs = [
        Scenario("rural", "summer"),
        Scenario("rural", "summer", time="night"),
        Scenario("rural", "winter", "snow"),
        Scenario("urban", "summer"),
        Scenario("urban", "summer", "rain"),
        Scenario("rural", "fall"),
        Scenario("rural", "spring"),
    ]
    world = build_world(scs, [4] * len(scs), WorldConfig(road_length_m=400.0))
    out = _render(renderer, world, lane_pose)
    brightness = out.rgb.reshape(len(scs), -1).mean(axis=1)
    day, night, winter, urban, rain, fall, spring = range(len(scs))
    assert brightness[night] < 0.4 * brightness[day]
    # Night: the headlight cone lights the ground 6-30 m ahead far more than the ground off to the side.
    cam = renderer.camera
    rows = slice(int(cam.cy + cam.focal * cam.mount_height_m / 30.0) + 1, int(cam.cy + cam.focal * 1.4 / 8.0))
    ahead = out.rgb[night][rows, 70:90].mean()
    aside = np.concatenate([out.rgb[night][rows, :12], out.rgb[night][rows, -12:]]).mean()
    assert ahead > 2.5 * aside
    labels = [set(np.unique(out.labels[b]).tolist()) for b in range(len(scs))]
    assert CLASS_ID["snow"] in labels[winter] and CLASS_ID["grass"] not in labels[winter]
    assert {CLASS_ID["building"], CLASS_ID["sidewalk"]} <= labels[urban]
    for rural in (day, spring, fall):
        assert CLASS_ID["building"] not in labels[rural] and CLASS_ID["sidewalk"] not in labels[rural]
        assert {CLASS_ID["tree"], CLASS_ID["shoulder"]} <= labels[rural]
        assert labels[rural] & {CLASS_ID["grass"], CLASS_ID["field"]}
    # Rain: darker (wet) road and lower contrast than the same street dry (one seed: same layout).
    assert _mean_rgb(out, rain, "road").mean() < _mean_rgb(out, urban, "road").mean()
    assert out.rgb[rain].std() < out.rgb[urban].std()
    # Foliage: fall trees are redder than summer trees.
    fall_tree, summer_tree = _mean_rgb(out, fall, "tree"), _mean_rgb(out, day, "tree")
    assert fall_tree[0] - fall_tree[1] > summer_tree[0] - summer_tree[1] + 10
