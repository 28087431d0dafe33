import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from agents.wrappers import AionFeatures
from sim import catalog
from sim.drone import ASCEND, DONE, FORWARD, TURN_LEFT, DynamicMotion
from sim.envs import EnvConfig, ExplorationEnv, ObjectNavEnv
from sim.world import World
from tests.helpers import box_object, empty_room


def test_check_env_passes():
    check_env(ObjectNavEnv(EnvConfig(scene_ids=("kitchen_2",))), skip_render_check=True)
    check_env(ExplorationEnv(EnvConfig(scene_ids=("house_5",), max_steps=150, turn_deg=15)), skip_render_check=True)
    # as Table 4 and training fly it, without geodesics (the info's shortest path is None, not a NaN that never equals itself)
    check_env(ExplorationEnv(EnvConfig(scene_ids=("house_5",), max_steps=150, turn_deg=15, geodesics=False)), skip_render_check=True)


@pytest.mark.filterwarnings("ignore::UserWarning")  # check_env's note that a wrapper is not the raw env
def test_check_env_passes_on_the_feature_wrapper():
    """Each observation is the caller's own (no array shared with the extractor or an earlier step), every bound finite."""
    for env in (AionFeatures(ObjectNavEnv(EnvConfig(scene_ids=("kitchen_2",)))),
                AionFeatures(ExplorationEnv(EnvConfig(scene_ids=("house_5",), max_steps=150, turn_deg=15, geodesics=False)))):
        check_env(env, skip_render_check=True)
        assert all(np.isfinite(space.high).all() and np.isfinite(space.low).all() for space in env.observation_space.spaces.values())


def _rollout(env, seed, n):
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    rng = np.random.default_rng(seed)
    for _ in range(n):
        obs, r, term, trunc, info = env.step(int(rng.integers(env.action_space.n - 1)))
        out.append((obs, info))
        if term or trunc:
            break
    return out


def _same(a, b):
    for (oa, ia), (ob, ib) in zip(a, b, strict=True):
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k])
        assert ia["pose"] == ib["pose"] and ia["collisions"] == ib["collisions"]


@pytest.mark.parametrize("make", [
    lambda: ObjectNavEnv(EnvConfig(scene_ids=("kitchen_1", "bedroom_22"))),
    lambda: ExplorationEnv(EnvConfig(scene_ids=("house_2", "Ihlen"), max_steps=150, turn_deg=15)),
    lambda: AionFeatures(ObjectNavEnv(EnvConfig(scene_ids=("living_room_5",)))),
])
def test_same_seed_same_episode(make):
    a, b = make(), make()
    _same(_rollout(a, 11, 25), _rollout(b, 11, 25))
    c = _rollout(a, 12, 3)
    assert c[0][1]["pose"] != _rollout(b, 11, 0)[0][1]["pose"]


def test_done_near_visible_target_succeeds_and_far_fails():
    spec_objs = (box_object(1, "Toaster", (3.0, 2.0, 0.8), (0.3, 0.3, 0.3)),)
    env = ObjectNavEnv(EnvConfig(scene_ids=("kitchen_1",)))
    env._load("kitchen_1")
    # swap in a hand-made scene with one toaster 1.2 m ahead
    from sim.navgrid import NavGrid

    spec = empty_room(8.0, 4.0, objects=spec_objs)
    env.world.close()
    env.world = World(spec, env.config.camera)
    env.grid = env._grids[spec.scene_id] = NavGrid.build(spec)
    from sim.drone import DiscreteMotion

    env.motion = DiscreteMotion(env.world, 30.0)
    env.config.scene_ids = (spec.scene_id,)
    import sim.envs as envs_mod

    orig = envs_mod.load_scene
    envs_mod.load_scene = lambda sid: spec if sid == spec.scene_id else orig(sid)
    try:
        obs, info = env.reset(seed=0, options={"scene_id": spec.scene_id, "target_class": "Toaster", "start_pose": (1.95, 2.0, 1.4, 0.0)})
        assert info["distance_to_target_m"] < 1.5
        _, _, term, trunc, info = env.step(DONE)
        assert term and not trunc and info["success"]
        obs, info = env.reset(seed=0, options={"scene_id": spec.scene_id, "target_class": "Toaster", "start_pose": (0.5, 2.0, 1.4, 0.0)})
        _, _, term, _, info = env.step(DONE)
        assert term and not info["success"]  # visible but 2.5 m away
        obs, info = env.reset(seed=0, options={"scene_id": spec.scene_id, "target_class": "Toaster", "start_pose": (1.95, 2.0, 1.4, math.pi)})
        _, _, term, _, info = env.step(DONE)
        assert term and not info["success"]  # close but behind the drone
        # flying into the wall is a collision and leaves the drone in place
        obs, info = env.reset(seed=0, options={"scene_id": spec.scene_id, "target_class": "Toaster", "start_pose": (7.75, 3.0, 1.4, 0.0)})
        before = info["pose"]
        _, _, _, _, info = env.step(FORWARD)
        _, _, _, _, info = env.step(FORWARD)
        assert info["collisions"] >= 1 and info["move_steps"] == 2 and info["pose"][0] < 7.84
        assert info["pose"][0] >= before[0]
    finally:
        envs_mod.load_scene = orig


def test_exploration_never_ends_early_and_coverage_grows():
    env = ExplorationEnv(EnvConfig(scene_ids=("Chemistry",), max_steps=150, turn_deg=15))
    obs, info = env.reset(seed=3)
    fcr0 = info["fcr"]
    for i in range(150):
        obs, r, term, trunc, info = env.step(TURN_LEFT if i < 24 else FORWARD)
        assert not term
        assert trunc == (i == 149)
    assert info["fcr"] > fcr0 > 0


def test_start_geodesic_range_bounds_every_start_and_replays():
    """Goal-seat training starts: the geodesic to a success pose lies in the range, the same seed gives the same start,
    and a range no start can meet is an error that says so."""
    cfg = EnvConfig(scene_ids=("house_3", "house_7"), target_classes=("Laptop", "Mug", "Television", "Pillow"), max_steps=5, start_geodesic_m=(2.0, 6.0))
    env = ObjectNavEnv(cfg)
    starts = [env.reset(seed=s)[1] for s in range(6)]
    assert all(2.0 <= i["shortest_path_m"] <= 6.0 for i in starts)
    assert env.reset(seed=3)[1]["pose"] == starts[3]["pose"]
    free = ObjectNavEnv(EnvConfig(scene_ids=cfg.scene_ids, target_classes=cfg.target_classes, max_steps=5))
    assert min(free.reset(seed=s)[1]["shortest_path_m"] for s in range(12)) < 2.0  # without the range, nearer starts are drawn
    with pytest.raises(ValueError, match="start_geodesic_m"):
        ObjectNavEnv(EnvConfig(scene_ids=("house_3",), start_geodesic_m=(5.0, 1.0)))
    with pytest.raises(ValueError, match="no start lies that far"):
        ObjectNavEnv(EnvConfig(scene_ids=("kitchen_1",), start_geodesic_m=(40.0, 50.0))).reset(seed=0)


def test_start_in_view_shows_the_target_in_the_first_frame_and_replays():
    """The goal seat's hand-over starts: 2-8 m away with the target in view (the paper's starts mostly have it out of view)."""
    cfg = EnvConfig(scene_ids=("house_3", "house_7"), target_classes=("Laptop", "Mug", "Television", "Pillow"), max_steps=5,
                    start_geodesic_m=(2.0, 8.0), start_in_view=True)
    env = ObjectNavEnv(cfg)
    firsts = [env.reset(seed=s) for s in range(5)]
    for obs, info in firsts:
        assert 2.0 <= info["shortest_path_m"] <= 8.0
        assert (obs["semantic"] == catalog.CLASS_INDEX[info["target_class"]]).any(), info
    assert env.reset(seed=2)[1]["pose"] == firsts[2][1]["pose"]
    blind = ObjectNavEnv(EnvConfig(scene_ids=cfg.scene_ids, target_classes=cfg.target_classes, max_steps=5, start_geodesic_m=(2.0, 8.0)))
    shown = [(o["semantic"] == catalog.CLASS_INDEX[i["target_class"]]).any() for o, i in (blind.reset(seed=s) for s in range(10))]
    assert not all(shown)  # without it, some starts face away


def test_invalid_options_and_actions_raise():
    env = ObjectNavEnv(EnvConfig(scene_ids=("kitchen_1",)))
    with pytest.raises(ValueError, match="valid"):
        env.reset(options={"scene": "kitchen_1"})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="valid"):
        env.step(7)
    with pytest.raises(ValueError, match="valid"):
        ObjectNavEnv(EnvConfig(scene_ids=("kitchen_99",)))


def test_dynamic_mode_tracks_velocity_and_stops_at_walls():
    spec = empty_room(6.0, 4.0)
    world = World(spec)
    m = DynamicMotion(world, physics_hz=240.0)
    m.reset(np.array([1.0, 2.0, 1.2]), 0.0)
    m.set_velocity_body(0.8, 0.0, 0.0, 0.0)
    m.advance(0.67)  # one time constant: ~63 % of the reference
    assert 0.45 < m.velocity_m_s[0] < 0.62
    m.advance(3.0)
    assert m.velocity_m_s[0] == pytest.approx(0.8, abs=0.03)
    m.advance(6.0)  # the wall at x = 5.95 stops it: no tunnelling
    x = m.position_m[0]
    assert x < 5.95 - 0.1 and m.collisions >= 1
    m.set_velocity_body(0.0, 0.0, 0.0, math.radians(25))
    yaw0 = m.yaw_rad
    m.advance(2.0)
    assert m.yaw_rad - yaw0 == pytest.approx(math.radians(25) * 2.0, abs=math.radians(8))
    res = m.act(ASCEND)
    assert not res.collided and res.moved_m > 0
    world.close()


def test_dynamic_physics_keeps_to_the_clock_in_steps_shorter_than_a_substep():
    # The wall-clock sim loop advances by whatever time passed (~5 ms, 1.2 substeps at 240 Hz): the
    # remainder is carried, so 2 s in 5 ms steps flies as far as 2 s at once (rounding per call lost 17 %).
    runs = {}
    for step_s in (2.0, 0.005, 0.0061):
        world = World(empty_room(10.0, 4.0))
        m = DynamicMotion(world, physics_hz=240.0)
        m.reset(np.array([1.0, 2.0, 1.2]), 0.0)
        m.set_velocity_body(0.8, 0.0, 0.0, 0.0)
        for _ in range(round(2.0 / step_s)):
            m.advance(step_s)
        runs[step_s] = (m.time_s, m.position_m[0])
        world.close()
    for t_s, x_m in runs.values():
        assert t_s == pytest.approx(2.0, abs=1.5 / 240)
        assert x_m == pytest.approx(runs[2.0][1], abs=0.01)


def test_collision_probe_ignores_and_leaves_the_dynamic_drone_alone():
    # A probe 0.15 m ahead overlaps the drone's own sphere: it must not count as a hit, and once tested it must
    # not stay behind as a static body the hovering drone is pushed off (the dynamic-mode GoalOracle's failure).
    world = World(empty_room(6.0, 4.0))
    m = DynamicMotion(world, physics_hz=240.0)
    start = np.array([2.0, 2.0, 1.2])
    m.reset(start, 0.0)
    assert not world.sphere_collides(start + [0.15, 0.0, 0.0])
    assert world.sphere_collides(np.array([5.9, 2.0, 1.2]))  # the wall at x = 5.95 still is one
    m.set_velocity_body(0.0, 0.0, 0.0, 0.0)
    m.advance(0.5)
    np.testing.assert_allclose(m.position_m, start, atol=1e-3)
    assert m.collisions == 0
    world.close()


def test_dynamic_env_runs_same_interface():
    env = ObjectNavEnv(EnvConfig(scene_ids=("living_room_4",), motion="dynamic"))
    obs, info = env.reset(seed=0)
    for a in (FORWARD, TURN_LEFT, FORWARD):
        obs, _, _, _, info = env.step(a)
    assert info["path_length_m"] > 0.2


def test_stable_baselines3_ppo_trains_on_the_wrapped_env_unchanged():
    """The snippet in docs/stack.md: SB3's PPO on AionFeatures + r_g, no adapter (a few hundred steps)."""
    sb3 = pytest.importorskip("stable_baselines3")
    from agents.rewards import GoalReward

    env = GoalReward(AionFeatures(ObjectNavEnv(EnvConfig(scene_ids=("kitchen_1", "kitchen_2"), max_steps=50))))
    model = sb3.PPO("MultiInputPolicy", env, n_steps=128, batch_size=64, verbose=0, seed=0)
    model.learn(total_timesteps=256)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert model.num_timesteps >= 256 and env.action_space.contains(int(action))


@pytest.mark.skipif(__import__("ctypes.util").util.find_library("EGL") is None, reason="no libEGL on this machine")
def test_the_egl_renderer_loads_and_sees_what_tinyrenderer_sees():
    """World(renderer='egl') loads PyBullet's eglRenderer by path; its depth and segmentation match
    TinyRenderer's, and the features made from them agree (scripts/renderer_agreement.py has the full check)."""
    cfg = dict(scene_ids=("kitchen_1",), target_classes=("Toaster",), max_steps=20)
    envs = {r: AionFeatures(ObjectNavEnv(EnvConfig(**cfg, renderer=r))) for r in ("tiny", "egl")}
    obs = {r: e.reset(seed=3)[0] for r, e in envs.items()}
    for a in (FORWARD, TURN_LEFT, FORWARD):
        obs = {r: e.step(a)[0] for r, e in envs.items()}
    base = {r: e.unwrapped for r, e in envs.items()}
    raw = {r: b.world.render(b.motion.position_m, b.motion.yaw_rad) for r, b in base.items()}
    assert np.abs(raw["tiny"][1] - raw["egl"][1]).mean() < 0.03  # depth, m
    assert (raw["tiny"][2] == raw["egl"][2]).mean() > 0.97  # instance ids
    assert raw["egl"][0].std() > 5  # a picture, not a blank
    assert np.abs(obs["tiny"]["f_dist"] - obs["egl"]["f_dist"]).max() < 0.1
    assert np.abs(obs["tiny"]["f_semantic"] - obs["egl"]["f_semantic"]).max() < 0.05
    with pytest.raises(ValueError, match="renderer 'gl' unknown"):
        World(base["tiny"].world.spec, renderer="gl")
    for e in envs.values():
        e.close()
