"""Evaluation in the paper's table formats; results under results/ (Markdown + CSV).

    python -m agents.evaluate [--quick] [--g-checkpoint checkpoints/aion-g.pt]

Table 2 format: SR/SPL/CR of goal-reaching policies on the test rooms (21-30
of each type), seen and unseen classes, both splits, over the committed
episode list (data/episodes/objectnav_test.json, 150 per room type; --quick
takes the first 10 per type). Rows: AION-g (when a checkpoint exists) and the
scripted pilot as a reference floor. Tables 3-5 (ablations, exploration,
dual policy) come with their training runs. The last line is machine-readable;
figures not computed yet print as nan.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import tempfile
from pathlib import Path

from tqdm import tqdm

from sim import catalog
from sim.envs import EnvConfig, ObjectNavEnv
from sim.metrics import CR_DEFINITION, SPL_DEFINITION, EpisodeRecord, summarize

from .scripted import ScriptedPolicy
from .wrappers import AionFeatures

EPISODES = Path(__file__).resolve().parent.parent / "data" / "episodes" / "objectnav_test.json"
SUMMARY_KEYS = ("g_sr_seen", "g_sr_unseen", "g_spl_seen", "g_spl_unseen", "g_cr", "e_fcr_min", "e_cr_max", "g_fcr_max", "dual_sr")


def episode_list(per_type: int) -> list[dict]:
    """The first ``per_type`` episodes of each room type of the committed list."""
    per: dict[str, int] = {}
    out = []
    for e in json.loads(EPISODES.read_text())["episodes"]:
        per[e["room_type"]] = per.get(e["room_type"], 0) + 1
        if per[e["room_type"]] <= per_type:
            out.append(e)
    return out


def run_policy(policy, episodes: list[dict], desc: str) -> list[tuple[dict, EpisodeRecord]]:  # noqa: ANN001
    env = AionFeatures(ObjectNavEnv(EnvConfig(scene_ids=tuple(sorted({e["scene_id"] for e in episodes})), max_steps=100)))
    out = []
    for e in tqdm(episodes, desc=desc, unit="ep"):
        obs, info = env.reset(seed=e["seed"], options={"scene_id": e["scene_id"], "target_class": e["target_class"]})
        policy.reset()
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(policy.act(obs))
            done = term or trunc
        out.append((e, EpisodeRecord(info["success"], info["shortest_path_m"], info["path_length_m"], info["collisions"], info["move_steps"])))
    env.close()
    return out


def table2_rows(name: str, results: list[tuple[dict, EpisodeRecord]]) -> list[dict]:
    rows = []
    for split in catalog.SPLITS:
        unseen = set(catalog.split_classes(split, "unseen"))
        row: dict[str, object] = {"model": name, "split": split}
        for which in ("seen", "unseen"):
            recs = [r for e, r in results if (e["target_class"] in unseen) == (which == "unseen")]
            s = summarize(recs)
            row |= {f"{which}_sr": s["sr"], f"{which}_spl": s["spl"], f"{which}_cr": s["cr"], f"{which}_n": len(recs)}
        rows.append(row)
    return rows


def write_table2(rows: list[dict], out: Path, quick: bool) -> None:
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        f"# Table 2 format: goal reaching on the test rooms ({'quick subset, 10' if quick else '150'} episodes per room type)",
        "",
        "| Model | Split | Seen SR | Seen SPL | Seen CR | Unseen SR | Unseen SPL | Unseen CR | n seen/unseen |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['model']} | {r['split']} | {r['seen_sr']:.1f} | {r['seen_spl']:.1f} | {r['seen_cr']:.1f} | "
                     f"{r['unseen_sr']:.1f} | {r['unseen_spl']:.1f} | {r['unseen_cr']:.1f} | {r['seen_n']}/{r['unseen_n']} |")
    lines += ["", CR_DEFINITION, "", SPL_DEFINITION, "",
              "Perception: simulator masks through the detector-error model (as the reference builds f_bbox from ground truth); "
              "f_semantic from MiniLM class-name embeddings instead of CLIP.", ""]
    stem = "table2_quick" if quick else "table2"
    _atomic(out / f"{stem}.md", "\n".join(lines))
    keys = list(rows[0])
    fd, tmp = tempfile.mkstemp(dir=out, suffix=".csv")
    with os.fdopen(fd, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, out / f"{stem}.csv")
    print("\n".join(lines))


def _atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=path.suffix)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m agents.evaluate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="10 episodes per room type instead of 150")
    ap.add_argument("--per-type", type=int, default=0, help="episodes per room type (overrides --quick; default 150)")
    ap.add_argument("--g-checkpoint", default="checkpoints/aion-g.pt", help="AION-g checkpoint (default %(default)s)")
    ap.add_argument("--out", type=Path, default=Path("results"), help="output folder (default %(default)s)")
    args = ap.parse_args(argv)
    per_type = args.per_type or (10 if args.quick else 150)
    if not 1 <= per_type <= 150:
        ap.error(f"--per-type {per_type} must be in 1..150")
    args.quick = per_type < 150
    episodes = episode_list(per_type)
    rows = []
    summary = {k: math.nan for k in SUMMARY_KEYS}
    if Path(args.g_checkpoint).exists():
        from .aion_policy import AionPolicy

        g = AionPolicy(args.g_checkpoint)
        res = run_policy(g, episodes, f"AION-g ({g.steps_trained} steps)")
        rows += table2_rows(f"AION-g ({g.steps_trained:,} training steps)", res)
        r184 = rows[-2]
        summary |= {"g_sr_seen": r184["seen_sr"], "g_sr_unseen": r184["unseen_sr"], "g_spl_seen": r184["seen_spl"],
                    "g_spl_unseen": r184["unseen_spl"], "g_cr": (r184["seen_cr"] + r184["unseen_cr"]) / 2}
    else:
        print(f"no AION-g checkpoint at {args.g_checkpoint}: its rows are missing (train with `make train-g`)")
    rows += table2_rows("scripted pilot (reference floor, no learning)", run_policy(ScriptedPolicy(), episodes, "scripted"))
    write_table2(rows, args.out, args.quick)
    print("eval: " + " ".join(f"{k}={v:.1f}" for k, v in summary.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
