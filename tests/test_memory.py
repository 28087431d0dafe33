"""f_map (agents.memory): the drone's own egocentric map, and the AION-e network that reads it."""

import math

import numpy as np
import pytest
import torch

from agents.memory import LAYERS, MAP_CELL_M, MAP_CELLS, OBSTACLE, EgoMap
from agents.networks import AionNet, NetConfig, obs_keys
from agents.train import TrainConfig
from sim.metrics import RayCaster
from sim.world import CameraConfig


def mark_obstacle(ego: EgoMap, xy_m: tuple[float, float]) -> None:
    ix, iy = (int(v) for v in np.floor((np.array(xy_m) - ego.origin_m) / ego.cell_m))
    ego.grid[iy, ix, OBSTACLE] = 1


@pytest.mark.parametrize(("yaw_rad", "where"), [(0.0, "ahead"), (math.pi / 2, "right"), (math.pi, "behind"), (-math.pi / 2, "left")])
def test_window_turns_with_the_drone(yaw_rad, where):
    ego = EgoMap(RayCaster(CameraConfig()))
    start = np.array([1.0, 2.0, 1.0])
    ego.reset(start)
    mark_obstacle(ego, (start[0] + 2.0, start[1]))  # 2 m along world +x
    rows, cols = np.nonzero(ego.egocentric(start, yaw_rad)[OBSTACLE])
    assert len(rows) == 1
    c, n = (MAP_CELLS - 1) / 2, 2.0 / MAP_CELL_M  # window centre, 8 cells
    fwd, left = c - rows[0], c - cols[0]
    expect = {"ahead": (n, 0), "behind": (-n, 0), "left": (0, n), "right": (0, -n)}[where]
    assert abs(fwd - expect[0]) <= 1 and abs(left - expect[1]) <= 1, (fwd, left)


def test_map_records_what_the_camera_saw_and_where_the_drone_flew():
    cam = CameraConfig()
    ego = EgoMap(RayCaster(cam))
    pose = np.array([0.0, 0.0, 1.0])
    ego.reset(pose)
    depth = np.full((cam.height_px, cam.width_px), 1.5, dtype=np.float32)  # a wall 1.5 m ahead
    ego.update(pose, 0.0, depth)
    win = ego.egocentric(pose, 0.0)
    assert win.shape == (len(LAYERS), MAP_CELLS, MAP_CELLS) and win.dtype == np.uint8
    c = MAP_CELLS // 2
    seen, obstacle, visited = win
    assert seen[: c - 1].any() and not seen[c + 2 :].any()  # in front, never behind
    wall_rows = np.nonzero(obstacle.any(axis=1))[0]
    assert wall_rows.min() >= c - 1.5 / MAP_CELL_M - 2 and wall_rows.max() <= c  # hits only at the wall's range
    assert visited.sum() == 1
    ego.reset(pose)
    assert not ego.egocentric(pose, 0.0).any()  # a new episode forgets


def test_memory_net_reads_f_map_and_only_aion_e_takes_it():
    cfg = NetConfig(kind="e", memory=True)
    net = AionNet(cfg)
    assert net.input_size == AionNet(NetConfig(kind="e")).input_size + 64
    assert "f_map" in obs_keys(cfg) and "f_map" not in obs_keys(NetConfig(kind="e"))
    obs = {"rgb": torch.zeros(2, 64, 64, 3, dtype=torch.uint8), "f_roi": torch.zeros(2, 4), "f_dist": torch.ones(2, 30),
           "f_map": torch.zeros(2, len(LAYERS), MAP_CELLS, MAP_CELLS, dtype=torch.uint8)}
    other = dict(obs, f_map=obs["f_map"].clone())
    other["f_map"][:, OBSTACLE, 10, 30] = 1
    prev = torch.tensor([5, 5])
    a = net(obs, prev, net.initial_state(2))[0]
    b = net(other, prev, net.initial_state(2))[0]
    assert not torch.allclose(a, b)  # the map changes the action
    assert TrainConfig(policy="e", memory=True).run_name() == "train-e-map"
    with pytest.raises(ValueError, match="memory"):
        TrainConfig(policy="g", memory=True)


def test_features_wrapper_adds_a_reproducible_map():
    from agents.wrappers import AionFeatures
    from sim.drone import FORWARD, TURN_LEFT
    from sim.envs import EnvConfig, ExplorationEnv

    env = AionFeatures(ExplorationEnv(EnvConfig(scene_ids=("house_11",), max_steps=20, geodesics=False)), memory=True)
    maps = []
    for _ in range(2):
        obs, _ = env.reset(seed=3, options={"target_class": "Toaster"})
        first = obs["f_map"].sum(axis=(1, 2))
        for a in [TURN_LEFT] * 6 + [FORWARD] * 2:
            obs, *_ = env.step(a)
        maps.append(obs["f_map"])
        assert obs["f_map"].sum(axis=(1, 2))[0] > first[0]  # turning shows more floor
    env.close()
    assert np.array_equal(maps[0], maps[1])
    assert env.observation_space["f_map"].contains(maps[0])


def test_exploration_runs_give_a_memory_policy_its_map(tmp_path):
    import dataclasses

    from agents.aion_policy import AionPolicy
    from agents.evaluate import run_explore

    cfg = NetConfig(kind="e", memory=True)
    torch.save({"model": AionNet(cfg).state_dict(), "net": dataclasses.asdict(cfg), "steps": 0}, tmp_path / "e.pt")
    policy = AionPolicy(tmp_path / "e.pt")
    assert "f_map" in policy.keys
    rows = run_explore(policy, "aion-e-map", 1, 15.0, house_ids=("house_11",), steps=3)[0]
    assert rows[0]["steps"] == 3 and 0 < rows[0]["fcr"] <= 100
    with pytest.raises(ValueError, match="f_map"):
        policy.act({"rgb": np.zeros((64, 64, 3), np.uint8), "f_roi": np.zeros(4, np.float32), "f_dist": np.ones(30, np.float32)})


def test_odometry_drifts_with_the_path_reproducibly():
    from agents.memory import Odometry

    def fly(drift: float, seed: int) -> list[float]:
        odo = Odometry(drift)
        odo.reset(np.array([1.0, 1.0, 1.0]), 0.3, seed)
        errors, pose, yaw = [], np.array([1.0, 1.0, 1.0]), 0.3
        for k in range(200):  # a square-ish loop: forward, turn every 10 steps
            yaw += 0.2 if k % 10 == 9 else 0.0
            pose = pose + 0.3 * np.array([math.cos(yaw), math.sin(yaw), 0.0])
            est, est_yaw = odo.update(pose, yaw)
            assert est[2] == pytest.approx(pose[2])  # altitude is measured, not integrated
            errors.append(float(np.hypot(*(est - pose)[:2])))
        return errors

    assert max(fly(0.0, 1)) < 1e-9  # exact: the true pose
    drifted = fly(0.05, 1)
    assert drifted == fly(0.05, 1) and drifted != fly(0.05, 2)  # seeded
    assert np.mean(drifted[150:]) > np.mean(drifted[:50]) > 0  # dead reckoning: the error grows along the path
    with pytest.raises(ValueError, match="drift"):
        Odometry(-0.1)


def test_the_stacks_map_from_odometry_is_the_in_process_map():
    """perception --memory places f_map by LOCAL_NED odometry; for the same views it must draw the wrapper's map."""
    from agents.features import DepthGeometry
    from agents.wrappers import AionFeatures
    from aion_msgs import Header, Odometry
    from services.perception import OdometryMap, odometry_pose
    from sim.drone import FORWARD, TURN_LEFT, TURN_RIGHT
    from sim.envs import EnvConfig, ExplorationEnv

    env = AionFeatures(ExplorationEnv(EnvConfig(scene_ids=("house_11",), max_steps=30, geodesics=False)), memory=True)
    cam = env.unwrapped.config.camera
    stack_map = OdometryMap(DepthGeometry(cam.width_px, cam.height_px, cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, cam.pitch_rad), 0.5)
    obs, info = env.reset(seed=5, options={"target_class": "Toaster"})
    actions = [TURN_LEFT] * 3 + [FORWARD] * 3 + [TURN_RIGHT] * 5 + [FORWARD] * 4
    for k in range(len(actions) + 1):
        x, y, z, yaw = info["pose"]
        odom = Odometry(Header(seq=k, stamp_ns=k, source="flight_control-1"), x, -y, -z, -yaw)  # as Px4Vehicle.ned_state sends it
        position_m, yaw_rad = odometry_pose(odom, z)
        if k == 0:
            stack_map.reset(position_m)
        depth = env.unwrapped.world.render(np.array([x, y, z]), yaw)[1]
        ours = stack_map(k * 500_000_000, position_m, yaw_rad, depth)  # one view per 0.5 s hold
        assert np.array_equal(ours, obs["f_map"]), f"step {k}"
        if k < len(actions):
            obs, _, _, _, info = env.step(actions[k])
    assert obs["f_map"][0].sum() > 100
    # frames 0.1 s apart: only those a hold after the last one taken are drawn in; the window still follows the pose
    before = stack_map.map.grid.copy()
    stack_map(len(actions) * 500_000_000 + 100_000_000, position_m, yaw_rad, np.full_like(depth, 0.5))
    assert np.array_equal(stack_map.map.grid, before)
    env.close()


def test_perception_places_each_frame_by_odometry_received_after_its_capture():
    """perception --memory: a frame waits for odometry newer than its capture; only past odometry_wait_s does an older
    one place it (counted), and with none at all the map stays empty (counted); it never dies for want of odometry."""
    import time

    from aion_msgs import CameraIntrinsics, Header, Odometry, RgbdFrame
    from aion_msgs import keys as K
    from services.common import Node, free_port
    from services.perception import PerceptionConfig, PerceptionService
    from sim.world import World
    from tests.helpers import empty_room

    wait_s = 1.5
    cfg = PerceptionConfig(memory=True, connect="", listen=f"tcp/127.0.0.1:{free_port()}", ns="maptest", odometry_wait_s=wait_s)
    world = World(empty_room(5.0, 4.0))
    cam = world.camera
    with Node("perception", cfg) as node:
        svc = PerceptionService(cfg, node)

        def features_of_a_frame(seq: int, odometry_after: bool = False):
            rgb, depth, inst = world.render(np.array([2.0, 2.0, 1.0]), 0.0)
            node.publish(K.frames(cfg.ns), RgbdFrame(
                header=Header(seq=seq, stamp_ns=node.now_ns(), source="sim-1"), episode_id=1, rgb=rgb, depth_m=depth, instance_seg=inst,
                instance_classes=world.instance_class, intrinsics=CameraIntrinsics(cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, cam.width_px, cam.height_px),
                camera_pitch_rad=cam.pitch_rad, altitude_m=1.0, target_class="Laptop"), large=True)
            if odometry_after:
                node.publish(K.odometry(cfg.ns), Odometry(node.header("odometry"), 2.0, -2.0, -1.0, 0.0))
            t0 = time.monotonic()
            while (out := svc.step()) is None and time.monotonic() - t0 < 10:
                time.sleep(0.005)
            assert out is not None and out.f_map is not None
            return out.f_map, time.monotonic() - t0

        f_map, waited_s = features_of_a_frame(0)
        assert not f_map.any() and waited_s >= wait_s and node.counters["frames_without_odometry"] == 1
        node.publish(K.odometry(cfg.ns), Odometry(node.header("odometry"), 2.0, -2.0, -1.0, 0.0))
        time.sleep(0.1)
        f_map, waited_s = features_of_a_frame(1)  # the only odometry predates the capture
        assert f_map[0].any() and waited_s >= wait_s and node.counters["frames_odometry_late"] == 1
        f_map, _ = features_of_a_frame(2, odometry_after=True)
        assert f_map[0].any() and node.counters["frames_odometry_late"] == 1 and node.counters["frames_without_odometry"] == 1
    world.close()


def test_policy_service_drops_features_without_the_map_its_explorer_reads():
    """The map explorer behind perception without --memory: the policy logs, counts and drops, never dies; with f_map it acts."""
    import dataclasses

    from aion_msgs import Features, Header
    from aion_msgs import keys as K
    from services.common import Node, free_port
    from services.policy import E_MAP_CHECKPOINT, PolicyConfig, PolicyService
    from tests.helpers import publish_and_step

    cfg = PolicyConfig(impl="aion", e_checkpoint=E_MAP_CHECKPOINT, connect="", listen=f"tcp/127.0.0.1:{free_port()}", ns="policymaptest")
    bare = Features(header=Header(seq=0, stamp_ns=0, source="perception-1"), episode_id=1, frame_seq=0, frame_stamp_ns=0, target_class="Laptop",
                    f_dist=np.ones(30, np.float32), f_roi=np.zeros(4, np.float32), f_bbox=np.zeros(6, np.float32), f_semantic=np.zeros(9, np.float32),
                    target_detected=False, detection_count=0, altitude_m=1.2, rgb=np.zeros((64, 64, 3), np.uint8))
    with Node("policy", cfg) as node:
        svc = PolicyService(cfg, node)
        assert svc.needs_map

        def answer(f: Features):  # noqa: ANN202
            return publish_and_step(node, svc, K.features(cfg.ns), f)

        assert answer(bare) is None and node.counters["features_without_map"] == 1
        mapped = dataclasses.replace(bare, header=Header(seq=1, stamp_ns=0, source="perception-1"), f_map=np.zeros((3, 48, 48), np.uint8))
        a = answer(mapped)
        assert a is not None and a.policy == "aion-e" and node.counters["features_without_map"] == 1
