"""A3C training of AION-g (goal reaching, rooms) and AION-e (exploration, houses).

    python -m agents.train --policy g [--total-steps 1e7] [--workers 2] [--out runs/train-g]

Worker processes (spawn) share one model and one Adam (amsgrad, shared
state); each rolls out up to ``rollout`` steps, computes GAE (tau 1.0) and
the loss = policy + 0.5 value - 0.01 entropy, clips the gradient norm and
steps the shared optimiser (docs/reference.md section 3). Checkpoints are written
atomically and loaded with weights_only=True; a run resumes from the last
one in ``--out``. Beside it, best.pt keeps the weights with the highest
recent SR (AION-e: FCR) seen at a checkpoint, so a policy collapse late in a
run never takes the best weights with it. Logs: progress.csv, and a progress
bar with steps/s and recent SR. Unseen classes of the split never become
training targets.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import importlib.util
import math
import os
import re
import signal
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.multiprocessing as mp
from torch import nn
from tqdm import tqdm

from .cli import parse_dataclass
from .files import atomic_write, save_figure
from .networks import NetConfig, PolicyNet, obs_keys
from .registry import make_net
from .rewards import ExploreRewardConfig, GoalRewardConfig
from .rollout import EnvGroup, a3c_loss

GOAL_SCENES = ("rooms", "houses", "mixed")


@dataclass
class TrainConfig:
    policy: str = "g"
    """g: AION-g in iTHOR-style training rooms; e: AION-e in ProcTHOR-style training houses."""
    arch: str = "aion"
    """Network: aion, or a Table 2 baseline (basemodel, sceneprior, mjo, ssnet; with --policy g)."""
    no_input: str = ""
    """Ablation: comma-separated inputs to switch off (rgb, semantic, bbox, dist, roi, prev_action)."""
    no_reward: str = ""
    """Ablation: comma-separated reward terms to switch off (g: distance, parent, bbox, success, collision, step;
    e: forward, direction, safety, step)."""
    forward_sign: int = 1
    """AION-e's R_forward: 1 as the paper's equation (z(t+1) - z(t)), -1 rewards approaching the ROI
    (run name gets -approach); see agents/rewards.py."""
    forward_depth_m: bool = False
    """AION-e's R_forward on the ROI depth in metres instead of f_ROI's depth / 10 (run name gets -metres)."""
    rgb_norm: bool = True
    """A LayerNorm ends the f_rgb CNN (agents.networks.NetConfig.rgb_norm); --no-rgb-norm for the old encoder."""
    dist_bearing: bool = False
    """f_dist's encoder keeps the sectors' order instead of averaging them (agents.networks.NetConfig.dist_bearing;
    not the reference; run name gets -bearing)."""
    memory: bool = False
    """AION-e only, not in the paper: f_map, an egocentric map of what the drone has seen, from depth and odometry
    (agents.memory; run name gets -map)."""
    reward_scale: float = 1.0
    """Rewards are multiplied by this in the loss (logged returns are not). The optimum is unchanged; below
    1 it shrinks AION-e's value targets (returns of -30..-100 an episode) against the entropy bonus."""
    no_roi_penalty: bool = False
    """AION-e's R_dir when no ROI is in view: the equation on (-1, -1), -1.68, instead of 0 (run name gets -roipen)."""
    coverage_per_m2: float = 0.0
    """AION-e only, not in the paper: R_cov, this much reward per m^2 of free floor first seen in a step
    (run name gets -cov<value>); 0 trains on the paper's r_e. See agents/rewards.py."""
    motion: str = "discrete"
    """discrete (0.15 m moves, as the paper's AI2-THOR training) or dynamic (velocity references held
    0.5 s, as its IsaacSim evaluation; run name gets -dynamic)."""
    goal_scenes: str = "rooms"
    """AION-g's training scenes: rooms (iTHOR-style, as the paper) or houses (the procedural training houses
    AION-e explores, never the held-out ones; run name gets -houses), where the dual policy's goal seat works;
    mixed: even-numbered workers fly rooms with the paper's starts (so a fine-tune keeps the task it
    generalised from), odd-numbered ones houses with the start_* options (run name gets -mixed)."""
    start_geodesic_m: str = ""
    """AION-g's starts: "lo,hi" draws them only where the geodesic to a success pose is lo..hi m (run name
    gets -start<lo>-<hi>), e.g. 2,8 as the hand-overs in the houses; '' draws them uniformly (the paper)."""
    start_in_view: bool = False
    """AION-g's starts: only those whose first frame shows the target, as at the dual policy's hand-over
    (run name gets -inview); with --goal-scenes houses --start-geodesic-m 2,8 the goal seat's task."""
    done_gate: bool = False
    """AION-g and baselines, not in the paper: Done is masked (in acting and in the loss) unless the detected
    target box is centred (agents.aion_policy.box_centred), so learning spends no episodes on Dones the
    success rule refuses; the checkpoint then always flies with the gate (run name gets -gate)."""
    total_steps: int = 200_000
    """Environment steps over all workers (paper: 1e7 for g, 4e6 for e; sized for 2 CPU cores here)."""
    workers: int = 2
    """A3C worker processes."""
    envs_per_worker: int = 1
    """Envs each worker steps in lockstep behind one batched forward and backward (agents.rollout); 1 is the
    paper's A3C, whose rollouts stop at an episode's end. Not in the paper."""
    rollout: int = 32
    """Steps per update (the reference uses up to 128)."""
    lr: float = 1e-4
    gamma: float = 0.99
    gae_tau: float = 1.0
    entropy_coef: float = 0.01
    value_coef: float = 0.5
    max_grad_norm: float = 50.0
    max_episode_steps: int = 50
    """50 steps per goal-reaching training episode (docs/reference.md section 1); exploration uses 150."""
    split: str = "18/4"
    """Seen/unseen split; only seen classes are training targets."""
    seed: int = 0
    checkpoint_every: int = 20_000
    """Steps between checkpoints."""
    out: str = ""
    """Output folder (default runs/train-<policy>)."""
    ray: str = ""
    """Run the rollout workers as Ray actors (agents.train_ray): auto starts a local cluster (or joins the one
    `ray start --head` runs on this machine), an address (host:6379) joins that cluster; '' runs worker processes."""
    perception: str = "sim"
    """AION-g's features: sim (the simulator's masks through the detector-error model, as every shipped policy
    was trained) or learned (its split's detector of checkpoints/perception/ on pixels alone, agents.detector;
    run name gets -learned), to fine-tune a policy on what it will see without ground truth."""
    init_from: str = ""
    """A policy checkpoint (e.g. checkpoints/aion-g.pt) to start from when --out holds no training
    checkpoint: its weights and step count, with a fresh optimiser."""

    def __post_init__(self) -> None:
        if self.policy not in ("g", "e"):
            raise ValueError(f"policy {self.policy!r} unknown; valid: ['e', 'g']")
        for name in ("total_steps", "workers", "envs_per_worker", "rollout", "max_episode_steps", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if not self.reward_scale > 0:
            raise ValueError(f"reward_scale={self.reward_scale} must be > 0")
        from sim.envs import MOTIONS

        if self.motion not in MOTIONS:
            raise ValueError(f"motion {self.motion!r} unknown; valid: {list(MOTIONS)}")
        self.net_config()  # validates arch and inputs
        self.reward_config()
        if self.goal_scenes not in GOAL_SCENES:
            raise ValueError(f"goal_scenes {self.goal_scenes!r} unknown; valid: {list(GOAL_SCENES)}")
        if self.goal_scenes == "mixed" and self.workers * self.envs_per_worker < 2:
            raise ValueError(f"goal_scenes='mixed' with workers={self.workers} x envs_per_worker={self.envs_per_worker}: "
                             "needs >= 2 envs (even-numbered envs rooms, odd houses)")
        if self.policy != "g" and (self.goal_scenes != "rooms" or self.start_geodesic_m or self.start_in_view):
            raise ValueError(f"goal_scenes={self.goal_scenes!r}, start_geodesic_m={self.start_geodesic_m!r}, "
                             f"start_in_view={self.start_in_view}: AION-g (--policy g) options")
        self.start_range_m()
        if self.ray and self.ray != "auto" and not re.fullmatch(r"[\w.-]+:\d+", self.ray):
            raise ValueError(f"ray={self.ray!r}: 'auto' (a local cluster) or a head node's host:port, e.g. 10.0.0.5:6379")
        if self.ray and importlib.util.find_spec("ray") is None:
            raise ValueError(f"ray={self.ray!r}: Ray is not installed (pip install ray==2.60.0)")
        if self.perception not in ("sim", "learned"):
            raise ValueError(f"perception {self.perception!r} unknown; valid: ['learned', 'sim']")
        if self.perception == "learned" and (self.policy != "g" or self.arch != "aion"):
            raise ValueError(f"perception='learned' with policy={self.policy!r}, arch={self.arch!r}: AION-g (--policy g, --arch aion) only")
        if self.done_gate and self.policy != "g":
            raise ValueError("done_gate masks the goal policy's Done; AION-e (--policy e) has no Done")
        if not self.out:
            self.out = f"runs/{self.run_name()}"

    def run_name(self) -> str:
        """train-g, train-e, train-mjo, train-g-no-bbox, train-g-no-bbox-reward, ... (also the default output folder,
        so an input and a reward term of one name, such as bbox, never resume each other's run)."""
        name = "train-" + (self.policy if self.arch == "aion" else self.arch)
        if self.split != "18/4":
            name += "-" + self.split.replace("/", "-")
        for flag in sorted(_names(self.no_input)):
            name += f"-no-{flag}"
        for flag in sorted(_names(self.no_reward)):
            name += f"-no-{flag}-reward"
        if self.forward_sign == -1:
            name += "-approach"
        if self.forward_depth_m:
            name += "-metres"
        if self.no_roi_penalty:
            name += "-roipen"
        if self.reward_scale != 1.0:
            name += f"-rs{self.reward_scale:g}"
        if self.coverage_per_m2:
            name += f"-cov{self.coverage_per_m2:g}"
        if self.dist_bearing:
            name += "-bearing"
        if self.memory:
            name += "-map"
        if self.motion != "discrete":
            name += f"-{self.motion}"
        if self.goal_scenes != "rooms":
            name += f"-{self.goal_scenes}"
        if (r := self.start_range_m()) is not None:
            name += f"-start{r[0]:g}-{r[1]:g}"
        if self.start_in_view:
            name += "-inview"
        if self.done_gate:
            name += "-gate"
        if self.perception != "sim":
            name += f"-{self.perception}"
        return name

    def start_range_m(self) -> tuple[float, float] | None:
        if not self.start_geodesic_m:
            return None
        try:
            lo, hi = (float(x) for x in self.start_geodesic_m.split(","))
        except ValueError:
            raise ValueError(f"start_geodesic_m={self.start_geodesic_m!r} must be 'lo,hi' in metres, e.g. '2,8'") from None
        if not 0 <= lo <= hi:
            raise ValueError(f"start_geodesic_m={self.start_geodesic_m!r} needs 0 <= lo <= hi")
        return lo, hi

    def net_config(self) -> NetConfig:
        off = _names(self.no_input)
        known = {"rgb", "semantic", "bbox", "dist", "roi", "prev_action"}
        if bad := off - known:
            raise ValueError(f"no_input {sorted(bad)} unknown; valid: {sorted(known)}")
        if self.dist_bearing and self.arch != "aion":
            raise ValueError(f"dist_bearing changes AION's f_dist encoder; arch {self.arch!r} has its own")
        if off and self.arch != "aion":
            raise ValueError(f"no_input ablates AION's inputs; arch {self.arch!r} has its own")
        return NetConfig(kind=self.policy, arch=self.arch, rgb_norm=self.rgb_norm and self.arch == "aion",
                         dist_bearing=self.dist_bearing, memory=self.memory, **{k: False for k in off})  # type: ignore[arg-type]

    def reward_config(self) -> GoalRewardConfig | ExploreRewardConfig:
        cls = GoalRewardConfig if self.policy == "g" else ExploreRewardConfig
        off = _names(self.no_reward)
        known = {f.name for f in dataclasses.fields(cls) if f.type in (bool, "bool")}
        if bad := off - known:
            raise ValueError(f"no_reward {sorted(bad)} unknown for policy {self.policy!r}; valid: {sorted(known)}")
        if self.policy == "g":
            if self.forward_sign != 1 or self.forward_depth_m or self.no_roi_penalty or self.coverage_per_m2:
                raise ValueError(f"forward_sign={self.forward_sign}, forward_depth_m={self.forward_depth_m}, no_roi_penalty={self.no_roi_penalty}, "
                                 f"coverage_per_m2={self.coverage_per_m2}: exploration reward options apply to AION-e (--policy e) only")
            return GoalRewardConfig(**{k: False for k in off})
        return ExploreRewardConfig(**{k: False for k in off}, forward_sign=self.forward_sign, forward_depth_m=self.forward_depth_m,
                                   no_roi_penalty=self.no_roi_penalty, coverage_per_m2=self.coverage_per_m2)


def _names(csv_list: str) -> set[str]:
    return {n.strip() for n in csv_list.split(",") if n.strip()}


def make_env(cfg: TrainConfig, worker: int):  # noqa: ANN201
    from sim import catalog, houses, rooms
    from sim.envs import EnvConfig, ExplorationEnv, ObjectNavEnv

    from .rewards import ExploreReward, GoalReward
    from .wrappers import AionFeatures

    if cfg.policy == "g":
        seen = catalog.split_classes(cfg.split, "seen")
        in_rooms = cfg.goal_scenes == "rooms" or (cfg.goal_scenes == "mixed" and worker % 2 == 0)
        paper_starts = in_rooms and cfg.goal_scenes == "mixed"
        scenes = rooms.room_ids("train") if in_rooms else houses.house_ids()
        goal = ObjectNavEnv(EnvConfig(scene_ids=tuple(scenes), target_classes=seen, max_steps=cfg.max_episode_steps,
                                      motion=cfg.motion, start_geodesic_m=None if paper_starts else cfg.start_range_m(),
                                      start_in_view=cfg.start_in_view and not paper_starts))
        backend = None
        if cfg.perception == "learned":
            from .detector import LearnedPerception

            backend = LearnedPerception(split=cfg.split)
        features = AionFeatures(goal, objects=cfg.arch != "aion", backend=backend)
        return GoalReward(features, cfg.reward_config()), set(catalog.split_classes(cfg.split, "unseen"))  # type: ignore[arg-type]
    explore = ExplorationEnv(EnvConfig(scene_ids=tuple(houses.house_ids()), max_steps=150, turn_deg=15.0, geodesics=False, motion=cfg.motion))
    return ExploreReward(AionFeatures(explore, memory=cfg.memory), cfg.reward_config()), set()  # type: ignore[arg-type]


class SharedAdam(torch.optim.Adam):
    """Adam whose state lives in shared memory, so all workers step the same moments."""

    def __init__(self, params: Any, lr: float) -> None:
        super().__init__(params, lr=lr, amsgrad=True)
        for group in self.param_groups:
            for p in group["params"]:
                st = self.state[p]
                st["step"] = torch.zeros(1)
                st["exp_avg"] = torch.zeros_like(p.data)
                st["exp_avg_sq"] = torch.zeros_like(p.data)
                st["max_exp_avg_sq"] = torch.zeros_like(p.data)
                for v in st.values():
                    v.share_memory_()


class WorkerCore:
    """One rollout worker's envs and network: what a worker process and a Ray actor (agents.train_ray) both run."""

    def __init__(self, cfg: TrainConfig, rank: int, seed_offset: int = 0) -> None:
        """``seed_offset``: a replacement worker (Ray) draws other episodes than the one it replaces."""
        torch.set_num_threads(1)
        torch.manual_seed(cfg.seed + rank + seed_offset)
        self.cfg = cfg
        k = cfg.envs_per_worker
        env, unseen = make_env(cfg, rank * k)
        net_cfg = cfg.net_config()
        self.net = make_net(net_cfg)
        if (hide := getattr(self.net, "hide_objects", None)) is not None:
            hide(sorted(unseen))  # zero-shot baselines never see unseen classes in their object list

        def check(info: dict) -> None:
            assert info["target_class"] not in unseen, "an unseen class became a training target"

        self.group = EnvGroup([env, *(make_env(cfg, rank * k + j)[0] for j in range(1, k))], obs_keys(net_cfg), net_cfg.n_actions,
                              self.net.initial_state(k), [cfg.seed * 1000 + rank + seed_offset + cfg.workers * j for j in range(k)], check)

    def gradients(self) -> tuple[int, list[tuple[float, int, bool, float]]]:
        """One rollout from the weights now in ``self.net``; leaves the clipped gradients in its parameters.
        Returns the steps taken and (return, length, success, fcr) of each episode that ended."""
        cfg = self.cfg
        self.group.detach()
        batch = self.group.rollout(self.net, cfg.rollout, cfg.reward_scale, cfg.done_gate)
        loss = a3c_loss(batch, cfg.gamma, cfg.gae_tau, cfg.entropy_coef, cfg.value_coef)
        self.net.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.net.parameters(), cfg.max_grad_norm)
        return batch.steps, [(ret, length, bool(info.get("success", False)), float(info.get("fcr", math.nan)))
                             for ret, length, info in batch.episodes]


def worker(rank: int, cfg: TrainConfig, shared: PolicyNet, optim: SharedAdam, counter: Any, lock: Any, stats: Any, stop: Any) -> None:
    parent = os.getppid()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the trainer decides when to stop
    core = WorkerCore(cfg, rank)
    while counter.value < cfg.total_steps and not stop.is_set():
        if os.getppid() != parent:
            return  # the trainer died: do not train on as an orphan
        core.net.load_state_dict(shared.state_dict())
        steps, episodes = core.gradients()
        for ep in episodes:
            stats.put((rank, *ep))
        with lock:
            for lp, sp in zip(core.net.parameters(), shared.parameters(), strict=True):
                sp._grad = lp.grad.clone() if lp.grad is not None else None
            optim.step()
            counter.value += steps


RECENT_EPISODES = 100
"""Episodes behind the recent SR / FCR of the progress bar, progress.csv and best.pt."""


def recent_means(recent: list[tuple]) -> dict[str, float]:
    """Means over the episodes given: sr and fcr in percent, return, length; nan where none (fcr: AION-e only).
    Episode stats are (worker, return, length, success, fcr in 0..1)."""
    cols = np.asarray([r[1:5] for r in recent], dtype=float).reshape(-1, 4)
    with warnings.catch_warnings():  # no episodes yet, or no FCR (AION-g): nan, not a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        ret, length, sr, fcr = np.nanmean(cols, axis=0)
    return {"sr": 100 * float(sr), "return": float(ret), "length": float(length), "fcr": 100 * float(fcr)}


def recent_score(recent: list[tuple], policy: str) -> float | None:
    """best.pt's criterion in percent: SR (g) or FCR (e) over the last RECENT_EPISODES episodes;
    None until the window is full, since a few episodes are too noisy to rank weights by."""
    if len(recent) < RECENT_EPISODES:
        return None
    return recent_means(recent[-RECENT_EPISODES:])["fcr" if policy == "e" else "sr"]


def save_checkpoint(path: Path, model: PolicyNet, optim: SharedAdam, steps: int, cfg: TrainConfig, imitation: dict | None = None,
                    score: float | None = None) -> None:
    """``imitation``: what agents.imitate recorded of the warm start, carried on so the steps are told apart;
    ``score``: best.pt's recent_score when it was written."""
    payload = {
        "model": model.state_dict(),
        "optim": optim.state_dict(),
        "steps": steps,
        "net": dataclasses.asdict(cfg.net_config()),
        "train": dataclasses.asdict(cfg),
        **({"imitation": imitation} if imitation else {}),
        **({"recent_score": score} if score is not None else {}),
        **({"detector": detector_id(cfg.split)} if cfg.perception == "learned" else {}),
    }
    atomic_write(path, lambda p: torch.save(payload, p))  # a crash never leaves half a checkpoint


def detector_id(split: str) -> str:
    """The detector a learned-perception run trains on, by path, hash and steps (agents.provenance)."""
    from .detector import detector_path
    from .provenance import checkpoint_id

    return checkpoint_id(detector_path(split))


def load_checkpoint(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def check_same_net(source: str, theirs: NetConfig, cfg: TrainConfig) -> None:
    """A checkpoint continues only into the network it was trained as."""
    if (theirs.kind, theirs.arch) != (cfg.policy, cfg.arch):
        raise ValueError(f"{source} holds a {theirs.arch}-{theirs.kind} network, not {cfg.arch}-{cfg.policy}")
    ours = cfg.net_config()
    if theirs.rgb_norm != ours.rgb_norm:
        flag = "--rgb-norm" if theirs.rgb_norm else "--no-rgb-norm"
        raise ValueError(f"{source} was trained with rgb_norm={theirs.rgb_norm}; pass {flag} to continue it")
    if theirs != ours:
        raise ValueError(f"{source} has inputs {theirs}, this run wants {ours}")


def resume_lr(optim: torch.optim.Optimizer, lr: float, source: Path) -> None:
    """--lr wins over the learning rate saved with the optimiser, so a long run can continue more gently
    (A3C runs here collapsed past 125-200k steps at 1e-4); Adam's moments are kept."""
    saved = {g["lr"] for g in optim.param_groups}
    if saved != {lr}:
        print(f"{source}: learning rate {', '.join(f'{x:g}' for x in sorted(saved))} -> {lr:g} (--lr)")
    for g in optim.param_groups:
        g["lr"] = lr


class Run:
    """One training run's state on the learner's side: the model and optimiser (resumed or initialised),
    progress.csv, TensorBoard, the progress bar, checkpoint.pt and best.pt. Worker processes and Ray
    actors feed it the same way: ``episode`` for each finished episode, ``tick`` with the step count."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.ckpt, self.best_ckpt = self.out / "checkpoint.pt", self.out / "best.pt"
        self.model = make_net(cfg.net_config())
        self.optim = SharedAdam(self.model.parameters(), cfg.lr)
        self.start, self.imitation = 0, None
        if self.ckpt.exists():
            data = load_checkpoint(self.ckpt)
            check_same_net(str(self.ckpt), NetConfig(**data["net"]), cfg)
            self.model.load_state_dict(data["model"])
            self.optim.load_state_dict(data["optim"])
            resume_lr(self.optim, cfg.lr, self.ckpt)
            self.start = int(data["steps"])
            self.imitation = data.get("imitation")
            print(f"resuming from {self.ckpt} at {self.start} steps")
        elif cfg.init_from:
            data = load_checkpoint(Path(cfg.init_from))
            check_same_net(f"init_from {cfg.init_from!r}", NetConfig(**data["net"]), cfg)
            self.model.load_state_dict(data["model"])
            self.start = int(data["steps"])
            self.imitation = data.get("imitation")
            print(f"starting from the weights of {cfg.init_from} ({self.start} steps), fresh optimiser")
        self.best_score = float(load_checkpoint(self.best_ckpt)["recent_score"]) if self.best_ckpt.exists() else -math.inf
        self.recent: list[tuple] = []
        self.episodes, self.last = 0, self.start
        self.next_ckpt = self.start + cfg.checkpoint_every
        self.t0 = time.monotonic()
        self.log_path = self.out / "progress.csv"
        new_log = not self.log_path.exists()
        self._log = open(self.log_path, "a", newline="")  # noqa: SIM115 -- closed in close()
        self._csv = csv.writer(self._log)
        if new_log:
            self._csv.writerow(["steps", "wall_s", "episodes", "recent_sr", "recent_return", "recent_len", "recent_fcr"])
        from torch.utils.tensorboard import SummaryWriter

        self._tb = SummaryWriter(log_dir=str(self.out / "tb"), purge_step=self.start)
        self._bar = tqdm(total=cfg.total_steps, initial=self.start, desc=cfg.run_name(), unit="step")

    def episode(self, stat: tuple) -> None:
        """(worker, return, length, success, fcr in 0..1) of one finished episode."""
        self.recent = [*self.recent[-(RECENT_EPISODES - 1):], stat]
        self.episodes += 1

    def tick(self, steps: int, lock: Any = None) -> None:
        """A progress row when steps moved on; the checkpoints when one is due (under ``lock``, which keeps
        workers from stepping the optimiser while it is saved)."""
        if steps != self.last:  # one row per tick with progress; episode figures once some ended
            m = recent_means(self.recent)
            sr, ret, length = m["sr"], m["return"], m["length"]
            fcr = m["fcr"] / 100 if self.cfg.policy == "e" else math.nan  # progress.csv keeps FCR in 0..1
            self._bar.set_postfix(sr=f"{sr:.0f}%", ret=f"{ret:.2f}", eps=self.episodes)
            self._csv.writerow([steps, round(time.monotonic() - self.t0, 1), self.episodes, round(sr, 2), round(ret, 4),
                                round(length, 1), round(fcr, 4)])
            self._log.flush()
            for tag, v in (("recent/sr", sr), ("recent/return", ret), ("recent/episode_length", length), ("recent/fcr", fcr)):
                if math.isfinite(v):
                    self._tb.add_scalar(tag, v, steps)
        self._bar.update(steps - self.last)
        self.last = steps
        if steps >= self.next_ckpt:
            score = recent_score(self.recent, self.cfg.policy)
            with lock or contextlib.nullcontext():
                self.save(steps)
                if score is not None and score > self.best_score:
                    save_checkpoint(self.best_ckpt, self.model, self.optim, steps, self.cfg, self.imitation, score)
                    self.best_score = score
            self.next_ckpt += self.cfg.checkpoint_every

    def save(self, steps: int) -> None:
        save_checkpoint(self.ckpt, self.model, self.optim, steps, self.cfg, self.imitation)

    def close(self, steps: int) -> Path:
        """The last checkpoint (whatever happened, keep what was learned), the curve, a summary."""
        self.save(steps)
        self._bar.close()
        self._log.close()
        self._tb.close()
        plot_curve(self.log_path, self.out / "learning_curve.png")
        print(f"{steps} steps in {time.monotonic() - self.t0:.0f} s; checkpoint {self.ckpt}; log {self.log_path}")
        if self.best_ckpt.exists():
            print(f"best weights so far: {self.best_ckpt} (recent {'FCR' if self.cfg.policy == 'e' else 'SR'} {self.best_score:.1f} %)")
        return self.ckpt


def on_stop_signals(stop: Callable[[], None]) -> None:
    """Ctrl-C and SIGTERM ask the run to stop: workers finish their rollout, then the checkpoint is written."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop())


def train(cfg: TrainConfig) -> Path:
    if cfg.ray:
        from .train_ray import train_on_ray

        return train_on_ray(cfg, Run(cfg))
    run = Run(cfg)
    run.model.share_memory()
    for st in run.optim.state.values():
        for v in st.values():
            if torch.is_tensor(v):
                v.share_memory_()
    ctx = mp.get_context("spawn")
    counter = ctx.Value("l", run.start)
    lock = ctx.Lock()
    stats = ctx.Queue()
    stop = ctx.Event()
    procs = [ctx.Process(target=worker, args=(r, cfg, run.model, run.optim, counter, lock, stats, stop), daemon=True)
             for r in range(cfg.workers)]
    on_stop_signals(stop.set)
    for p in procs:
        p.start()
    while any(p.is_alive() for p in procs):
        time.sleep(0.5)
        while not stats.empty():
            run.episode(stats.get())
        run.tick(counter.value, lock)
    for p in procs:
        p.join()
    failed = [p.exitcode for p in procs if p.exitcode not in (0, None)]
    ckpt = run.close(counter.value)
    if failed and not stop.is_set():
        raise RuntimeError(f"training workers exited with codes {failed}; checkpoint kept at {ckpt}")
    return ckpt


def plot_curve(log_path: Path, png: Path) -> None:
    """Learning curve (recent SR and return against steps) from progress.csv."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(log_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    steps = [int(r["steps"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, [float(r["recent_sr"]) for r in rows], label="recent SR (%)")
    ax2 = ax.twinx()
    ax2.plot(steps, [float(r["recent_return"]) for r in rows], color="tab:orange", label="recent return")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("SR (%)")
    ax2.set_ylabel("return")
    ax.set_title(log_path.parent.name)
    fig.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    save_figure(fig, png)


def main(argv: list[str] | None = None) -> None:
    train(parse_dataclass(TrainConfig, "python -m agents.train", __doc__, argv))


if __name__ == "__main__":
    main()
