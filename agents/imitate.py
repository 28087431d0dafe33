"""Behaviour cloning of a teacher into AION-e or AION-g (not in the paper): the shipped AION-e, or a warm start for A3C.

    python -m agents.imitate [--teacher oracle] [--rounds 7] [--episodes 40] [--out runs/imitate-e]
    python -m agents.train --policy e --init-from runs/imitate-e/checkpoint.pt --coverage-per-m2 3 --motion dynamic
    python -m agents.imitate --policy g --student-from checkpoints/aion-g.pt --lr 3e-4   # the geodesic teacher (docs/experiments.md)
    python -m agents.imitate --policy g --student-from checkpoints/aion-g-dynamic.pt --goal-scenes mixed --start-geodesic-m 2,8 \
        --start-in-view --motion dynamic --episode-steps 100 --episodes 60 --rounds 7 --lr 1e-4 --teacher-done-within-m 1.0   # the goal seat

Why: from scratch, A3C at this machine's budget settles AION-e on one fixed
action (docs/experiments.md, "AION-e"). A teacher that explores well can be copied. The
defaults are the shipped AION-e's recipe: the oracle explorer
(agents/oracle.py, privileged: it plans on the true map; the student sees
only its usual inputs) with greedy DAgger rollouts. ``--teacher scripted``
copies the scripted explorer, which reads only f_ROI and f_dist.

DAgger: round 0 flies the teacher; in later rounds the student flies (its
most likely action, or with --no-greedy a sampled one, is taken with
probability 1 - beta) and the teacher labels every state it reaches, so the
student also learns to recover from its own mistakes. Greedy rollouts visit
the states the greedy tables see, such as the loops an argmax policy falls
into (greedy validation FCR 53.4 against 29.6 after sampled rollouts;
docs/experiments.md, "AION-e"); seven rounds beat five (55.1 against 49.6 on 32 validation
runs). The loss is the cross-entropy to the teacher's action plus the
critic's error on the discounted r_e return of the flown episode, so the
critic A3C starts from is not random. The checkpoint has the training format
(steps 0: no A3C step yet) with what was imitated under "imitation"; it is
rewritten after every round, so a stopped run keeps its last student. Each
round's episodes are kept beside it (data/round<N>.npz, about 10 MB a round),
so ``--init-from`` continues the aggregation over sessions: every earlier round
is trained on again, as in one long run (a checkpoint without its data
continues on new data only, which validated worse: docs/experiments.md, "AION-e").

Beside another job on few cores, run it with OMP_NUM_THREADS=1: torch's intra-op
threads then stop fighting for the cores (a round's fit ran about 10x faster so here).
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import time
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from sim.envs import MOTIONS

from .aion_policy import gated_logits
from .files import atomic_write
from .networks import NetConfig, PolicyNet, obs_keys, obs_to_tensors
from .oracle import GoalOracle, OracleExplorer
from .registry import make_net
from .scripted import ScriptedPolicy
from .train import GOAL_SCENES, TrainConfig, check_same_net, load_checkpoint, make_env

EPISODE_STEPS = 150
TEACHERS = {"scripted": "scripted explorer", "oracle": "oracle explorer", "geodesic": "geodesic oracle"}
POLICY_TEACHERS = {"e": ("oracle", "scripted"), "g": ("geodesic",)}
"""Which teachers can teach which policy; the first is the default."""
POLICY_DEFAULTS = {"e": {"motion": "dynamic", "episodes": 40, "episode_steps": EPISODE_STEPS},
                   "g": {"motion": "discrete", "episodes": 200, "episode_steps": 50}}
"""AION-e flies as Table 4 evaluates it; AION-g as Table 2 does (its episodes are 2-50 steps, so more of them)."""
FLOWN = {"e": ("fcr", "FCR"), "g": ("success", "SR")}
"""What a round's flown episodes are scored by: the episode field and its name."""


def make_teacher(name: str, env, done_within_m: float | None = None) -> ScriptedPolicy | OracleExplorer | GoalOracle:  # noqa: ANN001
    """scripted: reads only f_ROI and f_dist, as the student; oracle, geodesic: privileged (agents/oracle.py);
    ``done_within_m``: the geodesic teacher's Done margin (GoalOracle)."""
    if name == "scripted":
        return ScriptedPolicy(allow_done=False)
    if name in ("oracle", "geodesic"):
        teacher = OracleExplorer() if name == "oracle" else GoalOracle(done_within_m)
        teacher.attach(env)
        return teacher
    raise ValueError(f"teacher {name!r} unknown; valid: {sorted(TEACHERS)}")


def fly(env, teacher: ScriptedPolicy | OracleExplorer | GoalOracle, student: PolicyNet | None, beta: float, seed: int, keys: tuple[str, ...],  # noqa: ANN001
        n_actions: int, rng: np.random.Generator, greedy: bool = False, max_steps: int = EPISODE_STEPS,
        done_gate: bool = False) -> dict[str, np.ndarray]:
    """One episode (``max_steps`` exploring; goal-reaching until Done or ``max_steps``): observations, the teacher's
    labels, the actions taken, rewards, the final FCR and success. ``done_gate``: the student acts under the Done
    gate, as a gate-trained AION-g always flies (the labels and the loss are not gated)."""
    obs, _ = env.reset(seed=seed)
    teacher.reset()
    state = student.initial_state() if student is not None else None
    prev = n_actions
    rec: dict[str, list] = {k: [] for k in (*keys, "label", "prev_action", "reward")}
    info: dict = {}
    for _ in range(max_steps):
        label = min(teacher.act(obs), n_actions - 1)
        for k in keys:
            rec[k].append(obs[k].copy())
        rec["label"].append(label)
        rec["prev_action"].append(prev)
        action = label
        if student is not None:
            with torch.no_grad():
                logits, _, state = student(obs_to_tensors(obs, keys), torch.tensor([prev]), state)
            logits = gated_logits(logits, obs.get("f_bbox"), done_gate)
            if rng.random() >= beta:
                action = int(logits.argmax(1).item()) if greedy else int(torch.distributions.Categorical(logits=logits).sample().item())
        obs, r, term, trunc, info = env.step(action)
        rec["reward"].append(float(r))
        prev = action
        if term or trunc:
            break
    out = {k: np.stack(v) for k, v in rec.items()}
    out["fcr"] = np.array(info.get("fcr", np.nan))
    out["success"] = np.array(bool(info.get("success", False)))
    return out


def discounted(rewards: np.ndarray, gamma: float) -> np.ndarray:
    out = np.zeros_like(rewards)
    acc = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        acc = rewards[t] + gamma * acc
        out[t] = acc
    return out


def fit(net: PolicyNet, episodes: list[dict[str, np.ndarray]], keys: tuple[str, ...], epochs: int, batch: int, lr: float,
        gamma: float, value_coef: float, rng: np.random.Generator, chunk: int = 25) -> tuple[float, float]:
    """Epochs over batches of episodes, truncated BPTT (an update every ``chunk`` steps, the LSTM state carried
    on); returns the last epoch's cross-entropy and label accuracy."""
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    returns = [discounted(e["reward"], gamma) for e in episodes]
    loss_v = acc = 0.0
    for _ in range(epochs):
        order = rng.permutation(len(episodes))
        total, hits, n = 0.0, 0, 0
        for i in range(0, len(order), batch):
            idx = order[i : i + batch]
            lengths = np.array([len(episodes[j]["label"]) for j in idx])
            steps = int(lengths.max())
            state = net.initial_state(len(idx))
            for t0 in range(0, steps, chunk):
                state = (state[0].detach(), state[1].detach())
                loss = torch.zeros(())
                for t in range(t0, min(t0 + chunk, steps)):
                    # an episode that has ended repeats its last step, masked out: goal-reaching episodes
                    # differ in length and their last label (Done) is the one that matters most
                    at = np.minimum(t, lengths - 1)
                    live = torch.from_numpy((t < lengths).astype(np.float32))
                    rows = list(zip(idx, at, strict=True))
                    obs = {k: torch.from_numpy(np.stack([episodes[j][k][i] for j, i in rows])) for k in keys}
                    prev = torch.from_numpy(np.array([episodes[j]["prev_action"][i] for j, i in rows]))
                    logits, value, state = net(obs, prev, state)
                    label = torch.from_numpy(np.array([episodes[j]["label"][i] for j, i in rows]))
                    ret = torch.from_numpy(np.array([returns[j][i] for j, i in rows], np.float32))
                    ce = (nn.functional.cross_entropy(logits, label, reduction="none") * live).sum()
                    # returns run to +-100: Huber keeps the critic from drowning the labels
                    huber = (nn.functional.smooth_l1_loss(value, ret, reduction="none") * live).sum()
                    loss = loss + ce + value_coef * huber
                    total += float(ce.detach())
                    hits += int(((logits.argmax(1) == label).float() * live).sum())
                    n += int(live.sum())
                opt.zero_grad()
                (loss / (chunk * len(idx))).backward()
                nn.utils.clip_grad_norm_(net.parameters(), 50.0)
                opt.step()
        loss_v, acc = total / max(n, 1), hits / max(n, 1)
    return loss_v, acc


def save(path: Path, net: PolicyNet, cfg: TrainConfig, imitation: dict) -> Path:
    """The training-format checkpoint (steps 0: no A3C step yet), written atomically."""
    payload = {"model": net.state_dict(), "steps": 0, "net": dataclasses.asdict(cfg.net_config()), "train": dataclasses.asdict(cfg),
               "imitation": imitation}
    return atomic_write(path, lambda p: torch.save(payload, p))


def round_file(folder: Path, rnd: int) -> Path:
    return folder / "data" / f"round{rnd:02d}.npz"


def student_file(folder: Path, rnd: int) -> Path:
    """The student after round ``rnd``: which round generalises best is found by validation, not known ahead."""
    return folder / "students" / f"round{rnd:02d}.pt"


def save_round(folder: Path, rnd: int, episodes: list[dict[str, np.ndarray]]) -> Path:
    """One round's episodes as plain arrays (no pickle), written atomically; named <episode>.<field>."""
    arrays = {f"{i:04d}.{k}": v for i, e in enumerate(episodes) for k, v in e.items()}

    def write(p: Path) -> None:
        with open(p, "wb") as f:  # a file object: numpy would append .npz to the temporary name
            savez: Any = np.savez_compressed  # its typed signature reads **arrays as its allow_pickle flag
            savez(f, allow_pickle=False, **arrays)

    return atomic_write(round_file(folder, rnd), write)


def load_round(path: Path) -> list[dict[str, np.ndarray]]:
    with np.load(path, allow_pickle=False) as z:
        episodes: dict[str, dict[str, np.ndarray]] = {}
        for name in z.files:
            i, k = name.split(".", 1)
            episodes.setdefault(i, {})[k] = z[name]
    return [episodes[i] for i in sorted(episodes)]


def earlier_data(source: Path, rounds: list[int], out: Path) -> list[dict[str, np.ndarray]]:
    """The aggregated episodes of the rounds a checkpoint was trained on, copied into ``out`` when it is another
    folder (so that one continues in turn); empty, with a message, when some round's file is missing."""
    missing = [r for r in rounds if not round_file(source, r).exists()]
    if missing:
        print(f"no episodes of rounds {missing} under {source / 'data'}: continuing on new data only", flush=True)
        return []
    data = []
    for r in rounds:
        src = round_file(source, r)
        if source.resolve() != out.resolve():
            atomic_write(round_file(out, r), partial(shutil.copyfile, src))
        data += load_round(src)
    return data


def continue_from(path: Path, net: PolicyNet, cfg: TrainConfig) -> dict:
    """Load an imitation checkpoint's weights into ``net``; its imitation record, to extend."""
    if not path.exists():
        raise ValueError(f"--init-from {str(path)!r} not found")
    data = load_checkpoint(path)
    if "imitation" not in data or data.get("steps", 0):
        raise ValueError(f"--init-from {str(path)!r} is no imitation checkpoint (agents.imitate writes those; A3C continues with agents.train)")
    check_same_net(str(path), NetConfig(**data["net"]), cfg)
    net.load_state_dict(data["model"])
    return dict(data["imitation"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m agents.imitate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", choices=sorted(POLICY_TEACHERS), default="e",
                    help="e: AION-e in the training houses; g: AION-g in the training rooms (or --goal-scenes), seen classes only "
                         "(default %(default)s)")
    ap.add_argument("--teacher", choices=sorted(TEACHERS), default=None,
                    help="e: oracle (privileged frontier explorer, agents/oracle.py; default) or scripted (the student's own inputs); "
                         "g: geodesic (privileged shortest path to a pose Done succeeds from; default)")
    ap.add_argument("--teacher-done-within-m", type=float, default=None,
                    help="geodesic teacher: say Done only once this near the target while it can close in (agents/oracle.GoalOracle; "
                         "default: as soon as the judge agrees, 1.5 m)")
    ap.add_argument("--rounds", type=int, default=7, help="data rounds: the first flown by the teacher, the rest DAgger (default %(default)s)")
    ap.add_argument("--episodes", type=int, default=None, help="episodes per round (default: e 40 of 150 steps, g 200 of up to 50)")
    ap.add_argument("--episode-steps", type=int, default=None,
                    help=f"actions per episode (default: e {EPISODE_STEPS}, as Table 4; g 50, ending sooner at Done, as agents.train)")
    ap.add_argument("--split", default="18/4", help="g: seen/unseen split; only seen classes are targets (default %(default)s)")
    ap.add_argument("--goal-scenes", choices=GOAL_SCENES, default="rooms",
                    help="g: where episodes are flown, as agents.train; mixed alternates rooms (the paper's starts) "
                         "and houses episode by episode (default %(default)s)")
    ap.add_argument("--start-geodesic-m", default="", help="g: starts only this far (lo,hi m) from a success pose, as agents.train (default: uniform)")
    ap.add_argument("--start-in-view", action="store_true",
                    help="g: only starts whose first frame shows the target, as at the dual policy's hand-over (agents.train)")
    ap.add_argument("--done-gate", action="store_true",
                    help="g: the student acts under the Done gate and is saved as gate-trained (agents.train --done-gate); "
                         "on by itself when the --student-from or --init-from checkpoint was trained so")
    ap.add_argument("--epochs", type=int, default=3, help="passes over all data after each round (default %(default)s)")
    ap.add_argument("--beta", type=float, default=0.3, help="DAgger rounds: chance the teacher's action is flown (default %(default)s)")
    ap.add_argument("--greedy", action=argparse.BooleanOptionalAction, default=True,
                    help="DAgger rounds fly the student's most likely action (as the tables evaluate it) instead of a sampled one (default %(default)s)")
    ap.add_argument("--batch", type=int, default=4, help="episodes per gradient step (default %(default)s)")
    ap.add_argument("--chunk", type=int, default=25,
                    help="truncated BPTT: steps per update, the LSTM state carried on; 150 backpropagates through a whole "
                         "exploring episode (default %(default)s)")
    ap.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default %(default)s)")
    ap.add_argument("--motion", choices=MOTIONS, default=None, help="how actions fly (default: e dynamic, as Table 4; g discrete, as Table 2)")
    ap.add_argument("--coverage-per-m2", type=float, default=1.0, help="e: R_cov weight of the r_e the critic is fitted to, as in agents.train (default %(default)s)")
    ap.add_argument("--dist-bearing", action="store_true", help="f_dist encoder that keeps the sectors' order (see agents.networks.NetConfig)")
    ap.add_argument("--memory", action="store_true",
                    help="e: the student also sees f_map, an egocentric map of what it has seen, from depth and odometry (agents.memory; "
                         "not in the paper)")
    ap.add_argument("--init-from", type=Path, default=None,
                    help="an imitation checkpoint to continue: its weights and record are kept, and every round is a DAgger round")
    ap.add_argument("--student-from", type=Path, default=None,
                    help="start a new student from a trained policy's weights (e.g. checkpoints/aion-g.pt after A3C), its network as it is")
    ap.add_argument("--seed", type=int, default=0, help="episode and initialisation seed (default %(default)s)")
    ap.add_argument("--out", type=Path, default=None, help="folder for checkpoint.pt (default runs/imitate-<policy>)")
    args = ap.parse_args(argv)
    args.teacher = args.teacher or POLICY_TEACHERS[args.policy][0]
    if args.teacher not in POLICY_TEACHERS[args.policy]:
        ap.error(f"--teacher {args.teacher} cannot teach --policy {args.policy}; valid: {list(POLICY_TEACHERS[args.policy])}")
    if args.teacher_done_within_m is not None:
        if args.teacher != "geodesic":
            ap.error(f"--teacher-done-within-m is the geodesic teacher's (AION-g); --teacher is {args.teacher}")
        try:
            GoalOracle(args.teacher_done_within_m)
        except ValueError as e:
            ap.error(f"--teacher-done-within-m: {e}")
    for name, value in POLICY_DEFAULTS[args.policy].items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    args.out = args.out or Path(f"runs/imitate-{args.policy}")
    if args.student_from and args.init_from:
        ap.error("--student-from starts a new imitation record and --init-from continues one: give one of them")
    student_from, theirs = None, None
    ancestor_flag, ancestor = ("--student-from", args.student_from) if args.student_from else ("--init-from", args.init_from)
    if ancestor is not None:  # a student keeps the network it was trained as, and its gate, when started or continued
        if not ancestor.exists():
            ap.error(f"{ancestor_flag} {str(ancestor)!r} not found")
        ancestor_ckpt = load_checkpoint(ancestor)
        theirs = NetConfig(**ancestor_ckpt["net"])
        args.dist_bearing, args.memory = theirs.dist_bearing, theirs.memory
        args.done_gate = args.done_gate or bool(ancestor_ckpt.get("train", {}).get("done_gate", False))
        student_from = ancestor_ckpt if args.student_from else None
    for name in ("rounds", "episodes", "epochs", "batch", "episode_steps", "chunk"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} {getattr(args, name)} must be >= 1")
    if not 0.0 <= args.beta <= 1.0:
        ap.error(f"--beta {args.beta} must be in [0, 1]")
    try:
        per_policy = ({"coverage_per_m2": args.coverage_per_m2} if args.policy == "e" else
                      {"split": args.split, "start_geodesic_m": args.start_geodesic_m, "goal_scenes": args.goal_scenes,
                       "start_in_view": args.start_in_view, "done_gate": args.done_gate, "max_episode_steps": args.episode_steps,
                       "workers": 2 if args.goal_scenes == "mixed" else 1})
        if theirs is not None:
            per_policy["rgb_norm"] = theirs.rgb_norm
        cfg = TrainConfig(policy=args.policy, motion=args.motion, dist_bearing=args.dist_bearing, memory=args.memory, seed=args.seed, out=str(args.out), **per_policy)
    except ValueError as e:
        ap.error(str(e))
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    net_cfg = cfg.net_config()
    net, keys = make_net(net_cfg), obs_keys(net_cfg)
    before: dict = {"rounds": [], "env_steps": 0, "wall_s": 0.0}
    if student_from is not None and theirs is not None:
        try:
            check_same_net(f"--student-from {str(args.student_from)!r}", theirs, cfg)
        except ValueError as e:
            ap.error(str(e))
        net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in student_from["model"].items()})
        before |= {"student_from": str(args.student_from), "student_steps": int(student_from.get("steps", 0))}
    if args.init_from is not None:
        try:
            before = continue_from(args.init_from, net, cfg)
        except ValueError as e:
            ap.error(str(e))
    # mixed: episode i is flown where A3C worker i % 2 would fly it (rooms, then houses)
    envs = [make_env(cfg, worker)[0] for worker in range(cfg.workers if args.policy == "g" else 1)]
    teachers = [make_teacher(args.teacher, env, args.teacher_done_within_m) for env in envs]
    data = earlier_data(args.init_from.parent, [r["round"] for r in before["rounds"]], args.out) if args.init_from else []
    history = []
    t0 = time.monotonic()
    flown = 0
    first = len(before["rounds"])  # rounds already imitated; new ones get new episode seeds
    for rnd in range(first, first + args.rounds):
        student, beta = (None, 1.0) if rnd == 0 else (net, args.beta)
        net.eval()
        fresh = [fly(envs[i % len(envs)], teachers[i % len(envs)], student, beta, args.seed * 100_000 + rnd * 1000 + i, keys,
                     net_cfg.n_actions, rng, args.greedy, args.episode_steps, cfg.done_gate)
                 for i in tqdm(range(args.episodes), desc=f"round {rnd} ({'teacher' if student is None else 'DAgger'})", unit="ep")]
        save_round(args.out, rnd, fresh)  # before the checkpoint that counts this round
        data += fresh
        flown += sum(len(e["label"]) for e in fresh)
        net.train()
        loss, acc = fit(net, data, keys, args.epochs, args.batch, args.lr, cfg.gamma, cfg.value_coef, rng, args.chunk)
        field, metric = FLOWN[args.policy]
        flown_pct = float(np.mean([e[field] for e in fresh])) * 100
        history.append({"round": rnd, f"{metric.lower()}_flown": flown_pct, "cross_entropy": loss, "label_accuracy": acc, "episodes": len(data)})
        print(f"round {rnd}: flown {metric} {flown_pct:.1f} %, {len(data)} episodes, cross-entropy {loss:.3f}, label accuracy {100 * acc:.1f} %", flush=True)
        imitation = {**{k: before[k] for k in ("student_from", "student_steps") if k in before},
                     "teacher": TEACHERS[args.teacher], "teacher_done_within_m": args.teacher_done_within_m, "rounds": before["rounds"] + history,
                     "env_steps": before["env_steps"] + flown, "beta": args.beta, "greedy": args.greedy, "chunk": args.chunk,
                     "motion": args.motion, "wall_s": round(before["wall_s"] + time.monotonic() - t0, 1)}
        path = save(args.out / "checkpoint.pt", net, cfg, imitation)  # every round: a stopped run keeps its last student
        atomic_write(student_file(args.out, rnd), partial(shutil.copyfile, path))  # rounds are picked by validation
    for env in envs:
        env.close()
    same = (f" --coverage-per-m2 {args.coverage_per_m2:g}" if args.policy == "e" else
            f" --split {args.split} --goal-scenes {args.goal_scenes}" + (" --done-gate" if args.done_gate else "")
            ) + (" --dist-bearing" if args.dist_bearing else "") + (" --memory" if args.memory else "")
    print(f"wrote {path} ({imitation['env_steps']} imitation steps, {imitation['wall_s']:.0f} s); "
          f"continue with: python -m agents.train --policy {args.policy} --init-from {path} --motion {args.motion}{same}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
