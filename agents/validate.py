"""Validation: score checkpoints and inference-time rules on episodes no table reports (docs/evaluation.md).

    python -m agents.validate                                  # the shipped goal policies and explorer, with and without their rules
    python -m agents.validate --goal runs/train-g/best.pt,runs/train-g/checkpoint.pt --explore none
    python -m agents.validate --range-stop-m 0,0.8,1.0,1.2 --explore none
    python -m agents.validate --goal checkpoints/aion-g.pt,runs/train-g-gate-learned/best.pt --explore none --perception learned

Every choice that shapes a reported figure (which checkpoint ships, best or last, a threshold,
an inference-time rule) is made here, never on the test episodes of Tables 2-5:
- goal-reaching policies (AION-g, the baselines) fly data/episodes/objectnav_val.json: the
  training rooms 1-20 with their split's seen classes as targets, on seeds of their own, 100 actions,
  discrete motion, greedy, each checkpoint on the split it was trained on;
- explorers fly data/episodes/explore_val.json: generated houses outside the exploration
  training ids, 150 actions, dynamic mode, a target absent from the house.
Writes results/validation/goal.{md,csv} and explore.{md,csv}; a row of a checkpoint and rule
flown again replaces its old row, other rows are kept with their own provenance. Each table names,
per checkpoint, the rule the criterion prefers (goal: the highest SPL within 2 points of the best SR;
explore: the highest FCR with CR <= 1 %); ``--select`` records that choice in checkpoints/selection.json,
which Tables 2-5 and the stack then fly.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from sim.metrics import CR_DEFINITION, FCR_DEFINITION, SPL_DEFINITION, summarize

from .aion_policy import GUARD_AHEAD_M, RANGE_STOP_M, AionPolicy
from .cli import floats_in, int_in
from .evaluate import first_of_each, read_rows
from .files import write_csv, write_text
from .parallel import map_spawned
from .paths import CHECKPOINTS, EPISODES, RESULTS, ROOT, display_path
from .provenance import begin_run, markdown, stamp

GOAL_LIST = EPISODES / "objectnav_val.json"
EXPLORE_LIST = EPISODES / "explore_val.json"
OUT = RESULTS / "validation"
GOAL_STEPS = 100
"""Actions per validation goal episode, as Table 2 flies."""
EXPLORE_CR_MAX = 1.0
"""An explorer rule is preferred only while its CR stays within this (the CR <= 1 % target of Table 4)."""
SR_TOLERANCE = 2.0
"""A goal rule may trade at most this many points of SR (about one standard error over 100 episodes) for SPL."""
SELECTION = CHECKPOINTS / "selection.json"
"""What validation chose for each shipped checkpoint (its sha256, the rule, the figures and their provenance); the
policies and the tables read the rule from here (agents.aion_policy.selected_rule)."""


def goal_episodes(split: str, per_type: int = 0) -> list[dict]:
    """The split's validation episodes: the first ``per_type`` of each room type (0: all)."""
    return first_of_each(json.loads(GOAL_LIST.read_text())["splits"][split], "room_type", per_type)


def explore_runs(runs_per_house: int = 0) -> list[dict]:
    """The validation exploration runs: the first ``runs_per_house`` in each house (0: all)."""
    return first_of_each(json.loads(EXPLORE_LIST.read_text())["runs"], "scene_id", runs_per_house)


def rule_name(range_stop_m: float = 0.0, guard_m: float = 0.0) -> str:
    if range_stop_m:
        return f"range stop {range_stop_m:.2f} m"
    return f"forward guard {guard_m:.3f} m" if guard_m else "none (the paper's)"


def goal_row(path: Path, range_stop_m: float, per_type: int, perception: str = "sim") -> dict:
    """One goal checkpoint with one rule over its split's validation episodes, on ``perception`` (sim: the
    simulator's masks; learned: its split's detector on pixels alone)."""
    from .detector import detector_path
    from .evaluate import label_of, policy_checkpoints, run_policy
    from .provenance import checkpoint_id

    policy = AionPolicy(path, range_stop_m=range_stop_m)
    episodes = goal_episodes(policy.train_split, per_type)
    results, _ = run_policy(policy, episodes, f"{path.name} ({rule_name(range_stop_m)}, {perception})", perception=perception)
    s = summarize([r for _, r in results])
    row = {"model": label_of(policy), "checkpoint": display_path(path), "split": policy.train_split, "rule": rule_name(range_stop_m),
           "range_stop_m": range_stop_m, "perception": perception, "trained_perception": policy.train_perception,
           "sr": s["sr"], "spl": s["spl"], "cr": s["cr"], "n": len(results)}
    ckpts = policy_checkpoints(policy)
    if perception == "learned":
        ckpts += "; " + checkpoint_id(detector_path(policy.train_split))
    return stamp(row, ckpts, episodes)


def perception_of(row: dict) -> str:
    """What a row was flown on (rows written before the column existed: the simulator's masks)."""
    return str(row.get("perception") or "sim")


def explore_row(path: Path, guard_m: float, runs_per_house: int) -> dict:
    """One explorer with one rule over the validation runs: mean FCR, and CR over all moves."""
    from .evaluate import label_of, policy_checkpoints, run_explore

    policy = AionPolicy(path, guard_m=guard_m)
    runs = explore_runs(runs_per_house)
    fcr, coll, moves = [], 0, 0
    for run in runs:  # each run its own seed, as listed
        row = run_explore(policy, label_of(policy), 1, 15.0, house_ids=(run["scene_id"],), seed0=run["seed"], target=run["target_class"])[0][0]
        fcr.append(row["fcr"])
        coll, moves = coll + row["collisions"], moves + row["move_steps"]
    out = {"model": label_of(policy), "checkpoint": display_path(path), "rule": rule_name(guard_m=guard_m), "guard_m": guard_m,
           "fcr": sum(fcr) / len(fcr), "cr": 100.0 * coll / moves if moves else 0.0, "collisions": coll, "move_steps": moves, "runs": len(runs)}
    return stamp(out, policy_checkpoints(policy), [{**r, "steps": 150, "motion": "dynamic", "turn_deg": 15.0} for r in runs])


def merge(old: list[dict], new: list[dict]) -> list[dict]:
    """Old rows with each (checkpoint, rule) flown now replaced in place; new ones appended."""
    def key(r: dict) -> tuple[str, str, str]:
        return r["checkpoint"], r["rule"], perception_of(r)

    fresh = {key(r): r for r in new}
    out = [fresh.pop(key(r), r) for r in old]
    return out + list(fresh.values())


def pick(rows: list[dict], kind: str) -> dict[str, dict]:
    """Per checkpoint, the row the criterion prefers among those flown on the perception it was trained on.
    Goal: the highest SPL among rules whose SR is within SR_TOLERANCE of the best SR (SR first, as the paper
    ranks; then the path). Explore: the highest FCR among rules with CR <= EXPLORE_CR_MAX (all rules when none is)."""
    best: dict[str, dict] = {}
    own = [r for r in rows if perception_of(r) == str(r.get("trained_perception") or "sim")]
    for ckpt in dict.fromkeys(r["checkpoint"] for r in own):
        mine = [r for r in own if r["checkpoint"] == ckpt]
        if kind == "goal":
            top = max(r["sr"] for r in mine)
            best[ckpt] = max((r for r in mine if r["sr"] >= top - SR_TOLERANCE), key=lambda r: (r["spl"], r["sr"]))
        else:
            safe = [r for r in mine if r["cr"] <= EXPLORE_CR_MAX] or mine
            best[ckpt] = max(safe, key=lambda r: r["fcr"])
    return best


def record_selection(rows: list[dict], kind: str, path: Path = SELECTION) -> dict[str, dict]:
    """Write each checkpoint's preferred rule into the selection record, with the row that chose it."""
    from .provenance import sha256_file

    record = json.loads(path.read_text()) if path.is_file() else {}
    for ckpt, row in pick(rows, kind).items():
        record[ckpt] = {"sha256": sha256_file(ROOT / ckpt),
                        "rule": row["rule"], "range_stop_m": float(row.get("range_stop_m") or 0.0), "guard_m": float(row.get("guard_m") or 0.0),
                        "criterion": (f"highest SPL among rules within {SR_TOLERANCE:.0f} points of the best validation SR" if kind == "goal"
                                      else f"highest validation FCR among rules with CR <= {EXPLORE_CR_MAX:.0f} %"),
                        "validation": {k: row[k] for k in ("sr", "spl", "cr", "fcr", "n", "runs", "episodes_sha256", "run_command", "run_commit", "run_date")
                                       if k in row}}
    write_text(path, json.dumps(dict(sorted(record.items())), indent=1) + "\n")
    return record


def write_goal(rows: list[dict], out: Path) -> None:
    lines = ["# Validation: goal reaching in the training rooms, seen classes (data/episodes/objectnav_val.json)", "",
             "Never a test episode: these pick checkpoints and rules; Tables 2-3 report the test rooms.", "",
             "| Model | Checkpoint | Split | Perception | Rule | SR | SPL | CR | n |", "|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['model']} | {r['checkpoint']} | {r['split']} | {perception_of(r)} | {r['rule']} | {r['sr']:.1f} | {r['spl']:.1f} | {r['cr']:.1f} | {r['n']} |"
              for r in rows]
    lines += ["", f"Preferred (highest SPL among rules within {SR_TOLERANCE:.0f} points of the best SR, on the perception each checkpoint "
              "was trained on): " + "; ".join(f"{c}: {r['rule']}" for c, r in pick(rows, "goal").items()), "",
              "Perception: sim, the simulator's masks through the detector-error model; learned, the split's detector of "
              "checkpoints/perception/ on pixels alone (agents.detector).", "",
              CR_DEFINITION, "", SPL_DEFINITION, "", markdown(rows, group_key="rule")]
    write_text(out / "goal.md", "\n".join(lines))
    write_csv(out / "goal.csv", rows)
    print("\n".join(lines[:-1]))


def write_explore(rows: list[dict], out: Path) -> None:
    houses = sorted({r["scene_id"] for r in explore_runs()})
    lines = [f"# Validation: exploration in generated houses outside the training ids ({', '.join(houses)}; data/episodes/explore_val.json)", "",
             "Never a test episode: these pick explorers and rules; Table 4 reports the held-out houses. 150 actions, dynamic mode, target absent.", "",
             "| Model | Checkpoint | Rule | FCR | CR | collisions / moves | runs |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['model']} | {r['checkpoint']} | {r['rule']} | {r['fcr']:.1f} | {r['cr']:.1f} | {r['collisions']} / {r['move_steps']} | {r['runs']} |"
              for r in rows]
    lines += ["", f"Preferred (highest FCR with CR <= {EXPLORE_CR_MAX:.0f} %): " + "; ".join(f"{c}: {r['rule']}" for c, r in pick(rows, "explore").items()),
              "", FCR_DEFINITION, "", CR_DEFINITION, "", markdown(rows, group_key="rule")]
    write_text(out / "explore.md", "\n".join(lines))
    write_csv(out / "explore.csv", rows)
    print("\n".join(lines[:-1]))


def paths(text: str, default: list[Path], field: str, ap: argparse.ArgumentParser) -> list[Path]:
    if text == "none":
        return []
    out = [Path(p) for p in text.split(",") if p.strip()] if text else default
    if missing := [str(p) for p in out if not p.is_file()]:
        ap.error(f"{field} {','.join(missing)}: no such checkpoint file")
    return out


def main(argv: list[str] | None = None) -> int:
    from .evaluate import goal_checkpoints, one_thread_per_process

    ap = argparse.ArgumentParser(prog="python -m agents.validate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--goal", default="", help="goal-reaching checkpoints, comma-separated; 'none' for none "
                    "(default: AION-g and every baseline in checkpoints/)")
    ap.add_argument("--explore", default="", help="explorer checkpoints, comma-separated; 'none' for none (default: checkpoints/aion-e.pt)")
    ap.add_argument("--range-stop-m", type=floats_in(0.0, 5.0, "m"), default=f"0,{RANGE_STOP_M}", help="range-stop thresholds flown for each AION-g checkpoint, m "
                    "(0: the rule off; default %(default)s)")
    ap.add_argument("--guard-m", type=floats_in(0.0, 5.0, "m"), default=f"0,{GUARD_AHEAD_M}", help="forward-guard reaches flown for each explorer, m (0: off; default %(default)s)")
    ap.add_argument("--per-type", type=int_in(0, 25), default=0, help="goal episodes per room type, 1-25 (default 0: all 25)")
    ap.add_argument("--runs-per-house", type=int_in(0, 3), default=0, help="exploration runs per house, 1-3 (default 0: all 3)")
    ap.add_argument("--perception", choices=("sim", "learned"), default="sim", help="what the goal checkpoints' features come from: sim "
                    "(the simulator's masks) or learned (their split's detector on pixels alone; default %(default)s)")
    ap.add_argument("--jobs", type=int_in(1, 64), default=min(2, os.cpu_count() or 1), help="goal rows flown in parallel processes (default %(default)s)")
    ap.add_argument("--out", type=Path, default=OUT, help="output folder (default results/validation)")
    ap.add_argument("--select", action="store_true", help="write each checkpoint's preferred rule into checkpoints/selection.json "
                    "(full validation lists only), which the tables and the stack then fly")
    args = ap.parse_args(argv)
    goal = paths(args.goal, goal_checkpoints(CHECKPOINTS), "--goal", ap)
    explore = paths(args.explore, [CHECKPOINTS / "aion-e.pt"], "--explore", ap)
    stops, guards = args.range_stop_m, args.guard_m
    one_thread_per_process()
    begin_run()
    if goal or (args.select and (args.out / "goal.csv").is_file()):  # --goal none --select: choose again from the rows kept
        todo = [(p, s) for p in goal for s in (stops if AionPolicy(p).name == "aion-g" else [0.0])]
        rows = run_goal(todo, args.per_type, args.jobs, args.perception)
        if not args.per_type:
            rows = merge(read_rows(args.out / "goal.csv"), rows)
        write_goal(rows, args.out if not args.per_type else args.out / "quick")
        if args.select and not args.per_type:
            record_selection(rows, "goal")
    if explore or (args.select and (args.out / "explore.csv").is_file()):
        rows = [explore_row(p, g, args.runs_per_house) for p in explore for g in guards]
        if not args.runs_per_house:
            rows = merge(read_rows(args.out / "explore.csv"), rows)
        write_explore(rows, args.out if not args.runs_per_house else args.out / "quick")
        if args.select and not args.runs_per_house:
            record_selection(rows, "explore")
    return 0


def run_goal(todo: list[tuple[Path, float]], per_type: int, jobs: int, perception: str = "sim") -> list[dict]:
    return map_spawned(goal_row, [(p, s, per_type, perception) for p, s in todo], jobs)


if __name__ == "__main__":
    raise SystemExit(main())
