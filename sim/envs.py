"""Gymnasium environments: goal-reaching ObjectNav in iTHOR-style rooms and
exploration in ProcTHOR-style houses.

Observations are what the drone senses: RGB, depth, a per-pixel class map
(standing in for the detector's view of the instance masks), the altitude
and the target's name. Ground truth for rewards and metrics goes in
``info``. All randomness comes from ``self.np_random``; ``reset`` takes
``options={"scene_id": ..., "target_class": ...}`` to pin an episode.
"""

from __future__ import annotations

import functools
import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import catalog, houses, rooms
from .drone import ACTION_HOLD_S, DONE, MOVE_ACTIONS, DiscreteMotion, DynamicMotion, MoveResult
from .metrics import CoverageMap
from .navgrid import CENTRAL_FRACTION, SUCCESS_DIST_M, NavGrid
from .scene import SceneSpec
from .world import CameraConfig, World

WORLD_CACHE = 8
GRID_CACHE = 128
SCENE_CACHE = 256
MOTIONS = ("discrete", "dynamic")
"""How actions fly: 0.15 m / turn_deg steps, or velocity references held 0.5 s."""
"""Scenes whose nav grid and geodesic fields are kept: all 80 training rooms fit, because rebuilding
them (start nodes, success nodes, distance fields) cost ~45 ms of every ~75 ms reset. One cache per
process, shared by its envs (a training worker may step several, agents.rollout)."""
_GRIDS: dict[str, NavGrid] = {}
_FIELDS: dict[tuple[str, str, float, float], np.ndarray] = {}
TARGET_CHARSET = "".join(sorted(set("".join(catalog.CLASS_NAMES)) | set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 _-")))


def check_scene_id(scene_id: str) -> None:
    if houses.is_house_id(scene_id):
        return
    try:
        rooms.parse_room_id(scene_id)
    except ValueError:
        raise ValueError(
            f"scene id {scene_id!r} unknown; valid: <room_type>_<1..30> (types {list(catalog.ROOM_TYPES)}), "
            f"house_<n>, or an evaluation house {list(houses.EVAL_HOUSES)}"
        ) from None


@functools.lru_cache(maxsize=SCENE_CACHE)
def load_scene(scene_id: str) -> SceneSpec:
    """A room (``kitchen_7``) or a house (``house_12``, ``Beechwood``) from its id; kept (frozen), since a
    room takes ~180 ms to generate and every reset names one."""
    check_scene_id(scene_id)
    return houses.make_house(scene_id) if houses.is_house_id(scene_id) else rooms.make_room(scene_id)


def judge_done(spec: SceneSpec, target: str, instances: np.ndarray, target_mask: np.ndarray, position_m: np.ndarray) -> bool:
    """docs/reference.md section 1: on Done, a target instance is visible, the nearest visible one is
    within 1.5 m (3D, to its centre), and the box around the visible target pixels has its
    centre in the central 80 % of the image."""
    if not target_mask.any():
        return False
    ids = set(np.unique(instances[target_mask]).tolist())
    dists = [math.dist(o.center_m, position_m) for o in spec.instances_of(target) if o.instance_id in ids]
    if not dists or min(dists) > SUCCESS_DIST_M:
        return False
    rows = np.flatnonzero(target_mask.any(axis=1))
    cols = np.flatnonzero(target_mask.any(axis=0))
    h, w = target_mask.shape
    cx = (cols[0] + cols[-1] + 1) / 2 / w
    cy = (rows[0] + rows[-1] + 1) / 2 / h
    lo, hi = (1 - CENTRAL_FRACTION) / 2, (1 + CENTRAL_FRACTION) / 2
    return bool(lo <= cx <= hi and lo <= cy <= hi)


START_DRAWS = 20
IN_VIEW_DRAWS = 40
"""Start poses tried per scene and target for start_in_view before another scene is drawn."""


@dataclass
class EnvConfig:
    """Settings shared by both envs."""

    scene_ids: tuple[str, ...] = ()
    """Scenes drawn from at reset when options give none."""
    target_classes: tuple[str, ...] = ()
    """Targets drawn from (among those present in the scene) when options give none."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    max_steps: int = 100
    turn_deg: float = 30.0
    motion: str = "discrete"
    """``discrete`` (0.15 m / turn_deg steps) or ``dynamic`` (velocity references held 0.5 s)."""
    renderer: str = "tiny"
    start_alt_m: tuple[float, float] = (0.6, 1.8)
    geodesics: bool = True
    """Compute the start-to-success geodesic (for SPL) at each reset; off by default for exploration."""
    start_geodesic_m: tuple[float, float] | None = None
    """ObjectNav: draw starts only where the geodesic to a success pose lies in [lo, hi] m, such as the
    2-8 m at which AION-e hands the target over in a house; None: uniform over the free start nodes."""
    start_in_view: bool = False
    """ObjectNav: keep only starts whose first frame shows the target, as at a dual-policy hand-over (the
    explorer has just detected it); off: the paper's starts, target mostly out of view."""


class _DroneEnv(gym.Env[dict[str, Any], int]):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}
    n_actions = 6

    def __init__(self, config: EnvConfig, render_mode: str | None = None) -> None:
        if config.motion not in MOTIONS:
            raise ValueError(f"motion {config.motion!r} unknown; valid: {list(MOTIONS)}")
        if not config.scene_ids:
            raise ValueError("scene_ids is empty; give at least one scene id")
        for sid in config.scene_ids:
            check_scene_id(sid)  # fail early, naming what is valid
        for t in config.target_classes:
            catalog.check_target(t)
        if config.max_steps < 1:
            raise ValueError(f"max_steps={config.max_steps} must be >= 1")
        if config.start_geodesic_m is not None and not 0 <= config.start_geodesic_m[0] <= config.start_geodesic_m[1]:
            raise ValueError(f"start_geodesic_m={config.start_geodesic_m} must be (lo, hi) metres with 0 <= lo <= hi")
        self.config = config
        self.render_mode = render_mode
        cam = config.camera
        h, w = cam.height_px, cam.width_px
        self.observation_space = spaces.Dict(
            {
                "rgb": spaces.Box(0, 255, (h, w, 3), np.uint8),
                "depth": spaces.Box(0.0, cam.far_m, (h, w), np.float32),
                "semantic": spaces.Box(-1, len(catalog.CLASS_NAMES) - 1, (h, w), np.int32),
                "altitude": spaces.Box(0.0, 10.0, (1,), np.float32),
                "target": spaces.Text(max_length=32, min_length=1, charset=TARGET_CHARSET),
            }
        )
        self.action_space: spaces.Discrete = spaces.Discrete(self.n_actions)  # type: ignore[assignment]
        self.world: World | None = None
        self.motion: DiscreteMotion | DynamicMotion
        self._worlds: OrderedDict[str, tuple[World, DiscreteMotion | DynamicMotion, NavGrid]] = OrderedDict()
        self.grid: NavGrid | None = None
        self._grids = _GRIDS
        self._dist_fields = _FIELDS
        self._last: dict[str, Any] = {}

    # -- scene handling ---------------------------------------------------------
    def _load(self, scene_id: str) -> None:
        if self.world is not None and self.world.spec.scene_id == scene_id:
            return
        if scene_id in self._worlds:  # a few built worlds are kept: rebuilding costs more than many steps
            self._worlds.move_to_end(scene_id)
            self.world, self.motion, self.grid = self._worlds[scene_id]
            return
        while len(self._worlds) >= WORLD_CACHE:
            _, (old, _, _) = self._worlds.popitem(last=False)
            old.close()
        spec = load_scene(scene_id)
        self.world = World(spec, self.config.camera, self.config.renderer)
        if scene_id not in self._grids:
            if len(self._grids) >= GRID_CACHE:
                self._grids.clear()
                self._dist_fields.clear()
            self._grids[scene_id] = NavGrid.build(spec)
        self.grid = self._grids[scene_id]
        if self.config.motion == "dynamic":
            self.motion = DynamicMotion(self.world, hold_s=ACTION_HOLD_S)
        else:
            self.motion = DiscreteMotion(self.world, self.config.turn_deg)
        self._worlds[scene_id] = (self.world, self.motion, self.grid)

    def geodesic_field(self, scene_id: str, target: str) -> np.ndarray:
        cam = self.config.camera
        key = (scene_id, target, cam.pitch_rad, cam.fov_deg)  # success poses depend on what the camera sees
        if key not in self._dist_fields:
            vfov = math.radians(cam.fov_deg)
            assert self.grid is not None and self.world is not None and self.world.spec.scene_id == scene_id
            nodes = self.grid.success_nodes(target, cam.pitch_rad, vfov)
            self._dist_fields[key] = self.grid.distances_from(nodes)
        return self._dist_fields[key]

    def _choose(self, options: dict[str, Any] | None) -> tuple[str, str]:
        options = options or {}
        unknown = set(options) - {"scene_id", "target_class", "start_pose"}
        if unknown:
            raise ValueError(f"reset options {sorted(unknown)} unknown; valid: ['scene_id', 'start_pose', 'target_class']")
        scene_id = options.get("scene_id") or self.config.scene_ids[int(self.np_random.integers(len(self.config.scene_ids)))]
        target = options.get("target_class")
        if target is None:
            present = load_scene(scene_id).target_classes()
            pool = [t for t in self.config.target_classes if t in present] or present
            if not pool:
                raise ValueError(f"scene {scene_id!r} holds none of the targets {list(self.config.target_classes)}")
            target = str(self.np_random.choice(pool))
        self._check_target(target)
        return scene_id, target

    def _check_target(self, name: str) -> None:
        catalog.check_target(name)

    def _start_nodes(self, scene_id: str, target: str) -> np.ndarray:
        """The free start nodes, only those start_geodesic_m from a success pose when it is set (maybe none)."""
        assert self.grid is not None
        nodes = self.grid.start_nodes(*self.config.start_alt_m)
        if self.config.start_geodesic_m is not None:
            lo, hi = self.config.start_geodesic_m
            d = self.geodesic_field(scene_id, target)[nodes]
            nodes = nodes[(d >= lo) & (d <= hi)]
        return nodes

    def _draw_pose(self, nodes: np.ndarray) -> tuple[np.ndarray, float]:
        assert self.grid is not None
        node = int(nodes[self.np_random.integers(len(nodes))])
        step = math.radians(self.config.turn_deg)
        yaw = float(self.np_random.integers(round(2 * math.pi / step))) * step
        return self.grid.node_xyz(np.array([node]))[0], yaw

    def _draw_episode(self, options: dict[str, Any] | None) -> tuple[str, str, tuple[np.ndarray, float]]:
        """Scene, target and start; redrawn (up to START_DRAWS times) while start_geodesic_m rules out every start
        or, with start_in_view, none of IN_VIEW_DRAWS poses sees the target."""
        for _ in range(START_DRAWS):
            scene_id, target = self._choose(options)
            self._load(scene_id)
            nodes = self._start_nodes(scene_id, target)
            if not len(nodes):
                continue
            for _ in range(IN_VIEW_DRAWS if self.config.start_in_view else 1):
                start = self._draw_pose(nodes)
                if not self.config.start_in_view or self._shows(target, *start):
                    return scene_id, target, start
        cond = (f"start_geodesic_m={self.config.start_geodesic_m}, start_in_view=True: no start lies that far from the target and sees it"
                if self.config.start_in_view else f"start_geodesic_m={self.config.start_geodesic_m}: no start lies that far from the target")
        raise ValueError(f"{cond} in {START_DRAWS} scene draws (last: {scene_id!r}, {target!r})")

    def _shows(self, target: str, pos: np.ndarray, yaw: float) -> bool:
        """Whether the camera at this pose sees a pixel of the target class."""
        assert self.world is not None
        _, _, inst = self.world.render(pos, yaw)
        return bool((self.world.class_seg(inst) == catalog.CLASS_INDEX[target]).any())

    # -- gym API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        super().reset(seed=seed)
        if options and options.get("start_pose") is not None:
            scene_id, target = self._choose(options)
            self._load(scene_id)
            x, y, z, yaw = options["start_pose"]
            pos, yaw = np.array([x, y, z], dtype=float), float(yaw)
        else:
            scene_id, target, (pos, yaw) = self._draw_episode(options)
        self.motion.reset(pos, yaw)
        self.target = target
        self.steps = 0
        self.path_length_m = 0.0
        self.collisions = 0
        self.move_steps = 0
        self.target_detections = 0
        self.shortest_path_m = self._geodesic(pos) if self.config.geodesics else math.nan
        self._on_reset()
        obs = self._observe()
        return obs, self._info(MoveResult(0.0, False, False), success=False)

    def step(self, action: int) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} invalid; valid: integers 0..{self.n_actions - 1}")
        action = int(action)
        self.steps += 1
        if action == DONE:
            success = self._judge()
            obs = self._last_obs
            info = self._info(MoveResult(0.0, False, False), success=success)
            return obs, 0.0, True, False, info
        res = self.motion.act(action)
        self.path_length_m += res.moved_m
        self.collisions += int(res.collided)
        self.move_steps += int(res.tried_to_move or action in MOVE_ACTIONS)
        obs = self._observe()
        info = self._info(res, success=False)
        truncated = self.steps >= self.config.max_steps
        return obs, 0.0, False, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return np.asarray(self._last_obs["rgb"])

    def close(self) -> None:
        for w, _, _ in self._worlds.values():
            w.close()
        self._worlds.clear()
        self.world = None

    # -- hooks ----------------------------------------------------------------
    def _on_reset(self) -> None:
        pass

    def _observe(self) -> dict[str, Any]:
        assert self.world is not None
        pos, yaw = self.motion.position_m, self.motion.yaw_rad
        rgb, depth, inst = self.world.render(pos, yaw)
        sem = self.world.class_seg(inst)
        self._last_inst = inst
        self._last_obs = {
            "rgb": rgb,
            "depth": depth,
            "semantic": sem,
            "altitude": np.array([pos[2]], dtype=np.float32),
            "target": self.target,
        }
        self._target_mask = sem == catalog.CLASS_INDEX[self.target]
        if self._target_mask.any():
            self.target_detections += 1
        self._after_observe(pos, yaw, depth)
        return self._last_obs

    def _after_observe(self, pos: np.ndarray, yaw: float, depth: np.ndarray) -> None:
        pass

    def _geodesic(self, pos: np.ndarray) -> float:
        assert self.grid is not None and self.world is not None
        d = self.geodesic_field(self.world.spec.scene_id, self.target)
        return float(d[self.grid.nearest_node(pos)])

    def _target_distance(self) -> float:
        assert self.world is not None
        pos = self.motion.position_m
        dists = [math.dist(o.center_m, pos) for o in self.world.spec.instances_of(self.target)]
        return min(dists) if dists else math.inf

    def _judge(self) -> bool:
        assert self.world is not None
        return judge_done(self.world.spec, self.target, self._last_inst, self._target_mask, self.motion.position_m)

    def _info(self, res: MoveResult, success: bool) -> dict[str, Any]:
        assert self.world is not None
        visible = np.flatnonzero(np.bincount(self._last_inst.ravel() + 1)[1:]).astype(np.int32)
        pos = self.motion.position_m
        return {
            "scene_id": self.world.spec.scene_id,
            "target_class": self.target,
            "distance_to_target_m": self._target_distance(),
            "visible_instances": visible,
            "visible_classes": sorted({self.world.instance_class[int(i)] for i in visible}),
            "collided": res.collided,
            "moved_m": res.moved_m,
            "success": success,
            "steps": self.steps,
            "path_length_m": self.path_length_m,
            "shortest_path_m": self.shortest_path_m if self.config.geodesics else None,  # None, not NaN: NaN != NaN breaks replay checks
            "collisions": self.collisions,
            "move_steps": self.move_steps,
            "target_detections": self.target_detections,
            "pose": (float(pos[0]), float(pos[1]), float(pos[2]), float(self.motion.yaw_rad)),
        }


class ObjectNavEnv(_DroneEnv):
    """Goal-reaching in single rooms: 6 actions, Done ends the episode (docs/reference.md section 1)."""

    n_actions = 6

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None, **kw: Any) -> None:
        if config is None:
            config = EnvConfig(**kw)
        if not config.scene_ids:
            config.scene_ids = tuple(rooms.room_ids("train"))
        super().__init__(config, render_mode)


class ExplorationEnv(_DroneEnv):
    """Exploration in multi-room houses: 5 actions (no Done), 150 steps, never ends early.

    Defaults follow the reference code's 15 deg turns for exploration
    (the paper's text says 30; set ``turn_deg`` to change it)."""

    n_actions = 5

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None, **kw: Any) -> None:
        if config is None:
            kw.setdefault("max_steps", 150)
            kw.setdefault("turn_deg", 15.0)
            kw.setdefault("geodesics", False)
            config = EnvConfig(**kw)
        if not config.scene_ids:
            config.scene_ids = tuple(houses.house_ids(houses.N_TRAIN_HOUSES))
        self._coverage: CoverageMap | None = None
        super().__init__(config, render_mode)

    def _check_target(self, name: str) -> None:
        """Any catalog class may condition exploration (e.g. one absent from the house, paper Table 4)."""
        if name not in catalog.CLASS_INDEX:
            raise ValueError(f"target class {name!r} unknown; valid: any catalog class {sorted(catalog.CLASS_INDEX)}")

    def _on_reset(self) -> None:
        assert self.grid is not None
        if self._coverage is None or self._coverage.grid is not self.grid:
            self._coverage = CoverageMap(self.grid, self.config.camera)
        self._coverage.reset()

    def _after_observe(self, pos: np.ndarray, yaw: float, depth: np.ndarray) -> None:
        assert self._coverage is not None
        self._coverage.update(pos, yaw, depth)

    def _info(self, res: MoveResult, success: bool) -> dict[str, Any]:
        info = super()._info(res, success)
        assert self._coverage is not None
        info["fcr"] = self._coverage.fcr()
        info["observed_free_m2"] = self._coverage.observed_free_m2()
        return info

    @property
    def coverage(self) -> CoverageMap:
        assert self._coverage is not None
        return self._coverage
