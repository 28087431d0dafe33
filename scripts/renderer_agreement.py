"""Do the features and the policies see the same thing through EGL as through TinyRenderer?

    python scripts/renderer_agreement.py [--episodes 6] [--out results/renderer-agreement.md]

Training or evaluating on ``renderer="egl"`` (World's hardware path, served by Mesa's llvmpipe where no
GPU exists) is only sound if what the policies read agrees with the TinyRenderer frames they were
trained on. Each episode is flown twice from the same seed, once per renderer, with the same seeded
random actions (discrete motion ignores pixels, so both fly the same poses); per step the raw images,
each AION feature, and the greedy action of the shipped AION-g (its own LSTM on each stream) are
compared. Training rooms only: this chooses nothing that a table reports.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from agents.aion_policy import AionPolicy  # noqa: E402
from agents.files import write_text  # noqa: E402
from agents.provenance import checkpoint_id, run  # noqa: E402
from agents.wrappers import AionFeatures  # noqa: E402
from sim import catalog, rooms  # noqa: E402
from sim.envs import EnvConfig, ObjectNavEnv  # noqa: E402

FEATURES = ("f_semantic", "f_bbox", "f_roi", "f_dist")


def make(renderer: str, steps: int) -> AionFeatures:
    cfg = EnvConfig(scene_ids=tuple(rooms.room_ids("train")), target_classes=catalog.split_classes("18/4", "seen"),
                    max_steps=steps, renderer=renderer)
    return AionFeatures(ObjectNavEnv(cfg))


def fly(episodes: int, steps: int, checkpoint: str) -> dict[str, list[float]]:
    envs = {r: make(r, steps) for r in ("tiny", "egl")}
    pols = {r: AionPolicy(checkpoint) for r in envs}
    out: dict[str, list[float]] = {k: [] for k in ("rgb", "depth_m", "seg", "action", *FEATURES)}
    render_s = {r: 0.0 for r in envs}
    for ep in range(episodes):
        obs = {r: e.reset(seed=1000 + ep)[0] for r, e in envs.items()}
        for p in pols.values():
            p.reset()
        rng = np.random.default_rng(ep)
        for _ in range(steps):
            acts = {r: pols[r].act(obs[r]) for r in envs}
            out["action"].append(float(acts["tiny"] == acts["egl"]))
            a = int(rng.integers(5))  # no Done: both fly the whole episode
            for r, e in envs.items():
                t0 = time.perf_counter()
                obs[r], *_ = e.step(a)
                render_s[r] += time.perf_counter() - t0
            raw = {r: e.unwrapped.world.render(*_pose(e)) for r, e in envs.items()}
            out["rgb"].append(float(np.abs(raw["tiny"][0].astype(int) - raw["egl"][0].astype(int)).mean()))
            out["depth_m"].append(float(np.abs(raw["tiny"][1] - raw["egl"][1]).mean()))
            out["seg"].append(float((raw["tiny"][2] == raw["egl"][2]).mean()))
            for k in FEATURES:
                out[k].append(float(np.abs(obs["tiny"][k] - obs["egl"][k]).max()))
    for e in envs.values():
        e.close()
    n = episodes * steps
    out["steps_s"] = [n / render_s["tiny"], n / render_s["egl"]]
    return out


def _pose(env: AionFeatures) -> tuple[np.ndarray, float]:
    motion = env.unwrapped.motion
    return motion.position_m, motion.yaw_rad


def report(out: dict[str, list[float]], args: argparse.Namespace) -> str:
    med = {k: float(np.median(v)) for k, v in out.items()}
    r = run()
    lines = ["# TinyRenderer against EGL: images, features, actions", "",
             f"Written by `{r['run_command']}` at commit `{r['run_commit']}` on {r['run_date']}; "
             f"checkpoint {checkpoint_id(args.checkpoint)}.", "",
             f"{args.episodes} episodes x {args.steps} steps in the training rooms, seeded random actions, 128x128.", "",
             "| compared | median over steps | worst step |", "|---|---|---|",
             f"| RGB mean abs difference (0-255) | {med['rgb']:.1f} | {max(out['rgb']):.1f} |",
             f"| depth mean abs difference (m) | {med['depth_m']:.4f} | {max(out['depth_m']):.4f} |",
             f"| segmentation pixels equal (%) | {100 * med['seg']:.1f} | {100 * min(out['seg']):.1f} |"]
    for k in FEATURES:
        lines.append(f"| {k} max abs difference | {med[k]:.4f} | {max(out[k]):.4f} |")
    lines += ["", f"Greedy AION-g ({args.checkpoint}) takes the same action on both streams in "
              f"**{100 * np.mean(out['action']):.1f} %** of {len(out['action'])} steps.",
              f"Env steps/s with features, one core: tiny {out['steps_s'][0]:.0f}, egl {out['steps_s'][1]:.0f}.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--steps", type=int, default=40, help="steps per episode (random moves, no Done)")
    ap.add_argument("--checkpoint", default="checkpoints/aion-g.pt")
    ap.add_argument("--out", default="results/renderer-agreement.md")
    args = ap.parse_args(argv)
    text = report(fly(args.episodes, args.steps, args.checkpoint), args)
    write_text(Path(args.out), text)
    print(text)


if __name__ == "__main__":
    main()
