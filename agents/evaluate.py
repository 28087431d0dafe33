"""Evaluation in the paper's table formats; results under results/ (Markdown + CSV + PNG).

    python -m agents.evaluate [--quick] [--tables 2,3,4,5] [--checkpoints checkpoints]

Table 2: SR/SPL/CR of the goal-reaching policies (AION-g, the baselines with a
checkpoint, the scripted pilot as a floor) on the test rooms (21-30 of each
type), seen and unseen classes, both splits, over the committed episode list
(data/episodes/objectnav_test.json, 150 per room type; --quick: 10).
--only sceneprior,aion-g-14-8 evaluates just those checkpoints and merges their rows
into the existing table (two policies' 600 episodes each took 12 min on 2 cores, all seven ~1 h);
--goal-motion dynamic flies the same episodes as the stack does (table2_dynamic, table3_dynamic);
--done-gate adds rows of the goal policies with Done masked until the detected box is centred;
AION-g is also flown with the range stop (Done once the centred detection is within --range-stop-m),
rows '+ range stop', eval-line keys gs_*.
Table 3: AION-g against its ablations (checkpoints/ablations/aion-g-no-*.pt, made with
`make train-g ARGS="--no-input bbox"` or `ARGS="--no-reward parent"`; each row is named from
what its checkpoint was trained without: w/o f_bbox, w/o R_parent), same episodes, 18/4; with --tables 3 alone,
--only aion-g-no-dist evaluates just that ablation and merges its row into table3;
--tables 2,3 --only aion-g evaluates AION-g once and replaces its row in both tables.
Table 4: FCR/CR of AION-e against the goal policies in the held-out houses,
150 steps (--explore-steps), the target set to a class absent from the house (paper: 5 runs
per house; --quick: 2), in dynamic mode as the paper's IsaacSim runs
(--explore-motion discrete for 0.15 m moves); other AION-e variants in
checkpoints/ablations/aion-e-*.pt get rows of their own; AION-e and the egocentric-map
variant are also flown with the forward guard (rows '+ forward guard', names aion-e+guard and
aion-e-egocentric-map+guard; AION-e's under eval-line keys eg_*); --tables 4 --only mjo,ssnet
flies just those rows again (stems as in checkpoints/, or scripted-explorer,
oracle-explorer) and merges them into the existing table4.csv.
Table 5: the dual policy through the four-service stack (services.dual_eval,
run as its own process: the services sit above agents).
Trajectory figures: trajectories_rooms.png (AION-g, per room type) and
trajectories_houses.png (AION-e and AION-g, per house).

Fewer Table 4 runs or Table 5 episodes than the paper's 5 (--quick among them) write table4_quick.* and
trajectories_houses_quick.png, and table5_quick/, beside the committed tables, never over them
(Tables 2-3 below 150 episodes a room type: table2_quick, table3_quick, trajectories_rooms_quick.png).

The last line is machine-readable; a figure not computed prints as nan.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sim import catalog, houses
from sim.envs import EnvConfig, ExplorationEnv, ObjectNavEnv, load_scene
from sim.metrics import CR_DEFINITION, FCR_DEFINITION, SPL_DEFINITION, EpisodeRecord, summarize

from . import paths
from .aion_policy import GUARD_AHEAD_M, GUARD_HALF_WIDTH_M, RANGE_STOP_M, AionPolicy, selected_rule
from .baselines import ARCHS, LABELS
from .cli import float_in, int_in
from .detector import detector_path
from .figures import Track, plot_tracks
from .files import write_csv, write_text
from .memory import reads_map
from .oracle import OracleExplorer
from .parallel import map_spawned
from .provenance import begin_run, checkpoint_id, checkpoints_id, episodes_sha256, markdown, stamp
from .scripted import ScriptedPolicy
from .wrappers import AionFeatures

EPISODES = paths.EPISODES / "objectnav_test.json"
SUMMARY_KEYS = ("g_sr_seen", "g_sr_unseen", "g_spl_seen", "g_spl_unseen", "g_cr", "e_fcr_min", "e_cr_max", "g_fcr_max", "dual_sr",
                "learned_g_sr_seen", "learned_g_sr_unseen", "learned_tuned_g_sr_seen", "learned_tuned_g_sr_unseen", "learned_dual_sr",
                "gs_sr_seen", "gs_sr_unseen", "gs_spl_seen", "gs_spl_unseen", "gs_cr", "eg_fcr_min", "eg_cr_max", "dual_sr_guard",
                *(f"{a}_{m}" for a in ARCHS for m in ("sr_seen", "spl_seen", "cr")))
NOTES = ("A trained policy is scored only on the split it was trained on (under the other split some of its 'unseen' classes "
         "were training targets); rows for the 14/8 split need policies trained with --split 14/8. Perception: simulator masks through the detector-error model (as the reference builds f_bbox from ground truth); "
         "f_semantic from MiniLM class-name embeddings instead of CLIP. Baselines: MiniLM embeddings instead of GloVe, "
         "a CNN trained with the policy instead of frozen ResNet-18 features (agents/baselines.py). "
         "'+ Done gate': Done masked unless the detected box is centred; '+ range stop': Done called as soon as the detected box "
         "is centred and the median depth range inside it is within the checkpoint's threshold (chosen on the validation episodes, "
         "results/validation/goal.md, recorded in checkpoints/selection.json); neither is in the paper. "
         "'+ learned perception': features from the split's detector (checkpoints/perception/, agents.detector) on pixels alone, no "
         "ground truth read; 'fine-tuned on learned perception': the shipped checkpoint trained on with those features "
         "(agents.train --perception learned; which file ships chosen on the validation episodes flown on learned perception).")


def first_of_each(items: list[dict], key: str, n: int) -> list[dict]:
    """The first ``n`` items of each value of ``key``, in order (0: all): a list's subset that stays its prefix."""
    if not n:
        return items
    seen: dict[str, int] = {}
    out = []
    for item in items:
        seen[item[key]] = seen.get(item[key], 0) + 1
        if seen[item[key]] <= n:
            out.append(item)
    return out


def episode_list(per_type: int) -> list[dict]:
    """The first ``per_type`` episodes of each room type of the committed list."""
    return first_of_each(json.loads(EPISODES.read_text())["episodes"], "room_type", per_type)


def load_policy(path: Path, **kw):  # noqa: ANN003, ANN201
    from .aion_policy import AionPolicy

    return AionPolicy(path, **kw)


def model_label(name: str) -> str:
    """A policy's name in the tables: AION-g, AION-e, or a baseline with the f_bbox it was given."""
    return {"aion-g": "AION-g", "aion-e": "AION-e"}.get(name) or f"{LABELS.get(name, name)} (w/ f_bbox)"


def steps_text(policy) -> str:  # noqa: ANN001
    """How much training a policy had: A3C steps, after behaviour-cloning steps when it was warm-started;
    and the start range of its last run when that was narrowed (``--start-geodesic-m``)."""
    if getattr(policy, "imitation_steps", 0):
        before = f"{policy.steps_before_imitation:,} A3C + " if getattr(policy, "steps_before_imitation", 0) else ""
        return f"{before}{policy.imitation_steps:,} imitation + {policy.steps_trained:,} A3C steps"
    if starts := getattr(policy, "start_geodesic_m", ""):
        lo, hi = starts.split(",")
        return f"{policy.steps_trained:,} steps, last run from starts {lo}-{hi} m"
    return f"{policy.steps_trained:,} steps"


GATE = " + Done gate"
"""Suffix of a row flown with the Done gate (agents.aion_policy.box_centred)."""
STOP = " + range stop"
"""Suffix of a row flown with the range stop (agents.aion_policy.in_range)."""
LEARNED = " + learned perception"
"""Suffix of a row flown on the learned detector of its split (agents.detector) instead of the simulator's masks."""
GUARD = " + forward guard"
"""Suffix of a row flown with the forward guard (agents.aion_policy.GUARD_AHEAD_M)."""
TUNED = " fine-tuned on learned perception"
"""After the model's name: a checkpoint trained on (or fine-tuned to) learned-perception features (agents.train --perception learned)."""
TUNED_STEM = "-learned"
"""A shipped goal checkpoint's fine-tune on learned perception: aion-g-learned.pt beside aion-g.pt; flown on learned perception only."""


GUARD_NOTE = (f"'{GUARD.strip()}': Forward masked while f_dist shows a return within {GUARD_HALF_WIDTH_M:.2f} m either side of the "
              f"path and {GUARD_AHEAD_M:.2f} m ahead (a Forward's stopping distance from full speed), the policy's next choice flown "
              "instead (agents.aion_policy; checked in training houses, scripts/forward_guard.py); not in the paper.")


def label_of(policy) -> str:  # noqa: ANN001
    gate = GATE if getattr(policy, "done_gate", False) else ""
    stop = STOP if getattr(policy, "range_stop_m", 0.0) else ""
    guard = GUARD if getattr(policy, "guard_m", 0.0) else ""
    tuned = TUNED if getattr(policy, "train_perception", "sim") == "learned" else ""
    return f"{model_label(policy.name)}{tuned}{gate}{stop}{guard} ({steps_text(policy)})"


def policy_checkpoints(policy) -> str:  # noqa: ANN001
    """The provenance cell of a policy's rows: its checkpoint with hash and steps, or what it is when it has none."""
    if (path := getattr(policy, "checkpoint_path", None)) is not None:
        return checkpoint_id(path)
    return "none (privileged oracle)" if getattr(policy, "privileged", False) else "none (scripted)"


def run_policy(policy, episodes: list[dict], desc: str, tracks_per_type: int = 0,  # noqa: ANN001
               motion: str = "discrete", ends: list[dict] | None = None, perception: str = "sim") -> tuple[list[tuple[dict, EpisodeRecord]], list[Track]]:
    """Fly ``episodes`` greedily; ``ends``, when given, collects each episode's last step info and whether it ended by Done;
    ``perception`` learned: features from the policy's split's detector on pixels alone (agents.detector)."""
    objects = getattr(policy, "cfg", None) is not None and policy.cfg.arch != "aion"
    scenes = tuple(sorted({e["scene_id"] for e in episodes}))
    backend = None
    if perception == "learned":
        from .detector import LearnedPerception

        backend = LearnedPerception(split=policy.train_split)
    env = AionFeatures(ObjectNavEnv(EnvConfig(scene_ids=scenes, max_steps=100, motion=motion)), objects=objects, backend=backend)
    out, tracks, shown = [], [], dict.fromkeys(catalog.ROOM_TYPES, 0)
    for e in tqdm(episodes, desc=desc, unit="ep"):
        obs, info = env.reset(seed=e["seed"], options={"scene_id": e["scene_id"], "target_class": e["target_class"]})
        if getattr(policy, "privileged", False):
            policy.attach(env)  # it reads the simulator's maps (agents/oracle.py)
        policy.reset()
        poses, done = [info["pose"]], False
        while not done:
            obs, _, term, trunc, info = env.step(policy.act(obs))
            poses.append(info["pose"])
            done = term or trunc
        rec = EpisodeRecord(info["success"], info["shortest_path_m"], info["path_length_m"], info["collisions"], info["move_steps"])
        out.append((e, rec))
        if ends is not None:
            ends.append({**info, "done_called": term})
        if shown[e["room_type"]] < tracks_per_type:
            shown[e["room_type"]] += 1
            spec = env.unwrapped.world.spec  # type: ignore[attr-defined]
            tracks.append(Track(spec, np.array(poses), f"{e['scene_id']} -> {e['target_class']}: {'success' if rec.success else 'fail'}", e["target_class"]))
    env.close()
    return out, tracks


def split_rows(name: str, results: list[tuple[dict, EpisodeRecord]], splits: tuple[str, ...] = tuple(catalog.SPLITS),
               checkpoints: str = "unknown") -> list[dict]:
    """One row per split: SR/SPL/CR over its seen and its unseen targets, stamped with the checkpoints and the episodes flown."""
    rows = []
    episodes_hash = episodes_sha256([e for e, _ in results])
    for split in splits:
        unseen = set(catalog.split_classes(split, "unseen"))
        row: dict[str, object] = {"model": name, "split": split}
        for which in ("seen", "unseen"):
            recs = [r for e, r in results if (e["target_class"] in unseen) == (which == "unseen")]
            s = summarize(recs)
            row |= {f"{which}_sr": s["sr"], f"{which}_spl": s["spl"], f"{which}_cr": s["cr"], f"{which}_n": len(recs)}
        rows.append(stamp(row, checkpoints, episodes_hash))
    return rows


def write_split_table(rows: list[dict], out: Path, stem: str, title: str, note: str = "") -> None:
    lines = [f"# {title}", "", *([note, ""] if note else []),
             "| Model | Split | Seen SR | Seen SPL | Seen CR | Unseen SR | Unseen SPL | Unseen CR | n seen/unseen |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['model']} | {r['split']} | {r['seen_sr']:.1f} | {r['seen_spl']:.1f} | {r['seen_cr']:.1f} | "
                     f"{r['unseen_sr']:.1f} | {r['unseen_spl']:.1f} | {r['unseen_cr']:.1f} | {r['seen_n']}/{r['unseen_n']} |")
    lines += ["", CR_DEFINITION, "", SPL_DEFINITION, "", NOTES, "", markdown(rows, group_key="split")]
    write_text(out / f"{stem}.md", "\n".join(lines))
    write_csv(out / f"{stem}.csv", rows)
    print("\n".join(lines))


def explore_target(house: str) -> str:
    """A catalog class absent from the house (Sofa when it is, as in the paper's IsaacSim runs), so nothing ends the search."""
    present = {o.class_name for o in load_scene(house).objects}
    return next(c for c in ("Sofa", *catalog.CLASS_NAMES) if c not in present)


EXPLORE_STEPS = 150
"""Actions per Table 4 run: the paper's exploration budget."""


def run_explore(policy, name: str, runs: int, turn_deg: float, objects: bool = False, motion: str = "dynamic",  # noqa: ANN001
                house_ids: tuple[str, ...] = houses.EVAL_HOUSES, seed0: int = 1000, target: str = "",
                steps: int = EXPLORE_STEPS, odometry_drift: float = 0.0) -> tuple[list[dict], list[Track]]:
    """``runs`` seeded episodes of ``steps`` actions per house (seeds seed0, seed0 + 1, ...), the target a class
    absent from the house unless given; FCR, CR and the raw counts per house. ``odometry_drift``: how far off
    the pose a memory policy's f_map is placed by is (agents.memory.Odometry)."""
    cfg = EnvConfig(scene_ids=house_ids, max_steps=steps, turn_deg=turn_deg, geodesics=False, motion=motion)
    env = AionFeatures(ExplorationEnv(cfg), objects=objects, memory=reads_map(policy),
                       odometry_drift=odometry_drift)
    rows, tracks = [], []
    ckpt = policy_checkpoints(policy)
    for house in house_ids:
        goal = target or explore_target(house)
        fcrs, coll, moves = [], 0, 0
        for k in tqdm(range(runs), desc=f"{name} in {house}", unit="ep", leave=False):
            obs, info = env.reset(seed=seed0 + k, options={"scene_id": house, "target_class": goal})
            if getattr(policy, "privileged", False):
                policy.attach(env)  # it reads the simulator's maps (agents/oracle.py)
            policy.reset()
            poses, done = [info["pose"]], False
            while not done:
                obs, _, term, trunc, info = env.step(min(policy.act(obs), 4))
                poses.append(info["pose"])
                done = term or trunc
            fcrs.append(100.0 * info["fcr"])
            coll += info["collisions"]
            moves += info["move_steps"]
            if k == 0:
                spec = env.unwrapped.world.spec  # type: ignore[attr-defined]
                tracks.append(Track(spec, np.array(poses), f"{name}\n{house}: FCR {fcrs[-1]:.0f} %, {info['collisions']} collisions"))
        flown = [{"scene_id": house, "target_class": goal, "seed": seed0 + k, "steps": steps, "motion": motion, "turn_deg": turn_deg}
                 for k in range(runs)]
        rows.append(stamp({"model": name, "house": house, "target_absent": goal, "runs": runs, "steps": steps, "fcr": float(np.mean(fcrs)),
                           "cr": 100.0 * coll / moves if moves else 0.0, "collisions": coll, "move_steps": moves}, ckpt, flown))
    env.close()
    return rows, tracks


def write_table4(rows: list[dict], out: Path, motion: str, steps: int, stem: str = "table4") -> None:
    models = list(dict.fromkeys(r["model"] for r in rows))
    hs = houses.EVAL_HOUSES
    lines = [f"# Table 4 format: exploration in the held-out houses, {steps} steps, target absent ({rows[0]['runs']} runs per house, {motion} mode)", "",
             "| Algorithm | " + " | ".join(f"{h} FCR | {h} CR" for h in hs) + " |", "|---|" + "---|---|" * len(hs)]
    for m in models:
        by = {r["house"]: r for r in rows if r["model"] == m}
        lines.append(f"| {m} | " + " | ".join(f"{by[h]['fcr']:.1f} | {by[h]['cr']:.1f}" for h in hs) + " |")
    lines += ["", FCR_DEFINITION, "", CR_DEFINITION, "",
              MOTION_NOTE[motion] + " A goal policy's Done is masked (exploration runs never end early).", ""]
    if any(GUARD in str(r["model"]) for r in rows):
        lines += [GUARD_NOTE, ""]
    lines += [markdown(rows, group_key="house")]
    write_text(out / f"{stem}.md", "\n".join(lines))
    write_csv(out / f"{stem}.csv", rows)
    print("\n".join(lines))


def goal_checkpoints(ckpts: Path) -> list[Path]:
    """AION-g and the baselines, 18/4-trained (<name>.pt) and 14/8-trained (<name>-14-8.pt), those that exist."""
    names = ("aion-g", *ARCHS)
    return [p for p in (*(ckpts / f"{n}.pt" for n in names), *(ckpts / f"{n}-14-8.pt" for n in names)) if p.exists()]


Job = tuple[str, str, tuple[str, ...], list[tuple[dict, EpisodeRecord]], list[Track], str]


def goal_job(path: Path | None, episodes: list[dict], tracks_per_type: int, motion: str = "discrete", done_gate: bool = False,
             range_stop_m: float = 0.0, perception: str = "sim") -> Job:
    """One goal-reaching policy over the episodes (a checkpoint, or None for the scripted pilot):
    label, name, the splits it may be scored on, results, tracks, its checkpoint's provenance. A trained policy is scored only on
    the split it was trained on: under another split some of its 'unseen' classes were training targets.
    done_gate: the policy's Done masked unless the detected box is centred (AionPolicy), its own rows;
    range_stop_m: Done called once the centred detection is that near (AionPolicy), its own rows, named '<name>+range-stop';
    perception learned: on the split's learned detector, its own rows, named '<name>+learned'."""
    if perception == "learned":
        assert path is not None, "the scripted pilot has no learned-perception rows"
        policy = load_policy(path)
        res, _ = run_policy(policy, episodes, label_of(policy) + LEARNED, 0, motion, perception="learned")
        return (label_of(policy).replace(" (", LEARNED + " (", 1), policy.name + "+learned", (policy.train_split,), res, [],
                checkpoints_id(policy.checkpoint_path, detector_path(policy.train_split)))
    if path is None:
        res = run_policy(ScriptedPolicy(), episodes, "scripted", motion=motion)[0]
        return "scripted pilot (reference floor, no learning)", "scripted", tuple(catalog.SPLITS), res, [], "none (scripted)"
    policy = load_policy(path, done_gate=done_gate, range_stop_m=range_stop_m)
    tracks_per_type = tracks_per_type if policy.name == "aion-g" and not (done_gate or range_stop_m) else 0
    res, tracks = run_policy(policy, episodes, label_of(policy), tracks_per_type, motion)
    return (label_of(policy), policy.name + ("+range-stop" if range_stop_m else ""), (policy.train_split,), res, tracks,
            policy_checkpoints(policy))


def run_jobs(paths: list[Path | None], episodes: list[dict], jobs: int, motion: str = "discrete", done_gate: bool = False,
             stops_m: list[float] | None = None, ray: str = "", perceptions: list[str] | None = None) -> list[Job]:
    """Each policy's episodes in its own spawned process when jobs > 1, or Ray task with ``ray`` (results come back
    in order); stops_m: each path's range stop (none by default); perceptions: each path's backend (sim by default)."""
    stops_m = stops_m or [0.0] * len(paths)
    perceptions = perceptions or ["sim"] * len(paths)
    return map_spawned(goal_job, [(p, episodes, 2, motion, done_gate, r, q) for p, r, q in zip(paths, stops_m, perceptions, strict=True)],
                       jobs, ray)


def learned_paths(paths: list[Path | None], args: argparse.Namespace) -> list[Path]:
    """AION-g checkpoints to fly again on learned perception: those of the splits with a detector in checkpoints/perception/,
    each followed by its fine-tune on learned perception (aion-g-learned.pt) where one ships."""
    if "learned" not in args.perception or args.done_gate:
        return []
    base = [p for p in paths if p is not None and p.stem in ("aion-g", "aion-g-14-8")]
    out = [q for p in base for q in (p, p.with_name(p.stem + TUNED_STEM + p.suffix)) if q.is_file()]
    missing = sorted({load_policy(p).train_split for p in out} - {s for s in catalog.SPLITS if detector_path(s).is_file()})
    if missing:
        why = f"no detector for split(s) {', '.join(missing)} in checkpoints/perception/ (make train-perception)"
        if "sim" not in args.perception:
            raise SystemExit(f"--perception learned: {why}")
        print(f"learned-perception rows left out: {why}")
        return [p for p in out if load_policy(p).train_split not in missing]
    return out


def range_stop_for(path: Path, asked_m: float | None) -> float:
    """The range stop a checkpoint's '+ range stop' rows fly: --range-stop-m when given, else the threshold validation
    chose for exactly this file (checkpoints/selection.json; 0 when it chose none), else RANGE_STOP_M."""
    if asked_m is not None:
        return asked_m
    chosen = selected_rule(path)
    return RANGE_STOP_M if chosen is None else float(chosen["range_stop_m"])


def table2_paths(args: argparse.Namespace) -> list[Path | None]:
    """The checkpoints Table 2 evaluates (None is the scripted pilot): all of them, or those --only names."""
    paths: list[Path | None] = [*goal_checkpoints(args.checkpoints), *([] if args.done_gate else [None])]
    if not args.only:
        return paths
    names = {p.stem if p else "scripted": p for p in paths}
    if bad := sorted(set(args.only) - set(names)):
        raise SystemExit(f"--only {','.join(bad)}: no such checkpoint in {args.checkpoints}; valid: {','.join(names)}")
    return [names[n] for n in args.only]


def model_key(row: dict, by: str = "split") -> tuple[str, str]:
    """A table row's identity: the model without its step count, and the split (Table 4: the house)."""
    return re.sub(r" \([^()]*steps[^()]*\)$", "", str(row["model"])), str(row[by])


def _cell(text: str) -> int | float | str:
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def read_rows(csv_path: Path) -> list[dict]:
    """Rows of an earlier table CSV (counts as ints, rates as floats, names as text); none when it does not exist."""
    if not csv_path.exists():
        return []
    with open(csv_path, newline="") as f:
        return [{k: _cell(v) for k, v in r.items()} for r in csv.DictReader(f)]


REWARD_SYMBOLS = {"distance": "R_d", "parent": "R_parent", "bbox": "R_bbox", "collision": "R_c", "success": "R_success", "step": "R_step"}
"""Reward terms (agents.rewards.GoalRewardConfig) by the paper's names, for Table 3's rows."""


def ablation_label(policy: AionPolicy, path: Path) -> str:
    """A Table 3 row's name from what the checkpoint was trained without, as the paper writes it (w/o f_bbox, w/o R_c)."""
    inputs, rewards = policy.ablated
    off = [f"f_{n}" for n in inputs] + [REWARD_SYMBOLS.get(n, f"R_{n}") for n in rewards]
    return f"w/o {', '.join(off) if off else path.stem} ({policy.steps_trained:,} steps)"


def merge_rows(old: list[dict], new: list[dict], by: str = "split", refs: tuple[str, ...] = ("scripted",),
               replaces: dict[tuple[str, str], tuple[str, str]] | None = None) -> list[dict]:
    """Old rows with each re-evaluated model replaced in place (an old row keyed in ``replaces`` gives
    its place to the new row named there); models new to the table go before the references (refs)."""
    fresh, replaces = {model_key(r, by): r for r in new}, replaces or {}
    gone, out = set(fresh) | set(replaces), []
    for r in old:
        k = model_key(r, by)
        if (to := replaces.get(k, k)) in fresh:
            out.append(fresh.pop(to))
        elif k not in gone:
            out.append(r)
    at = next((i for i, r in enumerate(out) if str(r["model"]).startswith(refs)), len(out))
    return out[:at] + list(fresh.values()) + out[at:]


def gate_replaces(new: list[dict], gated_flag: bool) -> dict[tuple[str, str], tuple[str, str]]:
    """The ungated rows a gate-trained checkpoint makes stale, each mapped to its new row: flown without
    --done-gate it still reads '+ Done gate' (it always flies gated), so the ungated row under its name
    came from an earlier checkpoint."""
    keys = [] if gated_flag else [model_key(r) for r in new]
    return {(m.removesuffix(GATE), split): (m, split) for m, split in keys if m.endswith(GATE)}


def table2_summary(rows: list[dict]) -> dict[str, float]:
    """The eval line's Table 2 figures, from the 18/4 rows of AION-g and the baselines: each model's
    ungated row, or its gated one where it has none (a checkpoint trained with the gate); AION-g's
    range-stop row under gs_."""
    keys = {model_label("aion-g"): "g", model_label("aion-g") + STOP: "gs", model_label("aion-g") + LEARNED: "learned_g",
            model_label("aion-g") + TUNED + LEARNED: "learned_tuned_g",
            **{model_label(a): a for a in ARCHS}}
    picked: dict[str, dict] = {}
    for r in rows:
        model, split = model_key(r)
        learned = LEARNED if model.endswith(LEARNED) else ""
        stop = STOP if model.removesuffix(LEARNED).endswith(STOP) else ""
        base = model.removesuffix(LEARNED).removesuffix(STOP).removesuffix(GATE) + stop + learned
        if split == "18/4" and base in keys and (model == base or base not in picked):
            picked[base] = r
    out: dict[str, float] = {}
    for model, r in picked.items():
        key = keys[model]
        if key.startswith("learned_"):  # the eval line holds its success rates alone
            out |= {f"{key}_sr_seen": r["seen_sr"], f"{key}_sr_unseen": r["unseen_sr"]}
            continue
        out |= {f"{key}_sr_seen": r["seen_sr"], f"{key}_spl_seen": r["seen_spl"], f"{key}_cr": (r["seen_cr"] + r["unseen_cr"]) / 2}
        if key in ("g", "gs"):
            out |= {f"{key}_sr_unseen": r["unseen_sr"], f"{key}_spl_unseen": r["unseen_spl"]}
    return out


def tables_2_3(args: argparse.Namespace, summary: dict[str, float]) -> None:
    episodes = episode_list(args.per_type)
    quick = args.per_type < 150
    rows, ablation_rows, g_results, g_ckpt = [], [], None, "unknown"
    if 2 in args.tables:
        paths = table2_paths(args)
        stops = [(p, r) for p in paths if p is not None and p.stem.startswith("aion-g") and (r := range_stop_for(p, args.range_stop_m))
                 ] if not args.done_gate else []
        stem = ("table2_quick" if quick else "table2") + MOTION_SUFFIX[args.goal_motion]
        learned = learned_paths(paths, args)
        if "sim" not in args.perception:
            paths, stops = [], []
        flown = [*paths, *(p for p, _ in stops), *learned]
        for label, name, splits, res, tracks, ckpt in run_jobs(flown, episodes, args.jobs, args.goal_motion, args.done_gate,
                                                               [0.0] * len(paths) + [r for _, r in stops] + [0.0] * len(learned), args.ray,
                                                               ["sim"] * (len(flown) - len(learned)) + ["learned"] * len(learned)):
            rows += split_rows(label, res, splits, ckpt)
            if name == "aion-g" and "18/4" in splits and not args.done_gate:
                g_results, g_ckpt = res, ckpt
                plot_tracks(tracks, args.out / f"trajectories_rooms{'_quick' if quick else ''}{MOTION_SUFFIX[args.goal_motion]}.png",
                            suptitle=f"{label} in the test rooms (green start, X end)",
                            drawn_from={"checkpoints": ckpt, "episodes_sha256": episodes_sha256(episodes)})
        if args.only or args.done_gate or "sim" not in args.perception:
            rows = merge_rows(read_rows(args.out / f"{stem}.csv"), rows, replaces=gate_replaces(rows, args.done_gate))
        if args.goal_motion == "discrete":  # the eval line holds the paper's protocol
            summary |= table2_summary(rows)
        if not (args.checkpoints / "aion-g.pt").exists():
            print(f"no AION-g checkpoint in {args.checkpoints}: its rows are missing (train with `make train-g`)")
        n = f"quick subset, {args.per_type}" if quick else "150"
        write_split_table(rows, args.out, stem, f"Table 2 format: goal reaching on the test rooms ({n} episodes per room type)", goal_note(args))
    ablations = sorted((args.checkpoints / "ablations").glob("aion-g-no-*.pt")) if 3 in args.tables else []
    g_path = args.checkpoints / "aion-g.pt"
    with_g = g_path.exists()
    merge3 = bool(args.only) and bool(ablations)  # re-evaluate some rows of Table 3, keep the others
    if merge3:
        # with Table 2 beside it, --only names Table 2 stems: AION-g, once evaluated there, is replaced in both tables
        if 2 not in args.tables and (bad := sorted(set(args.only) - {p.stem for p in ablations} - {"aion-g"})):
            raise SystemExit(f"--only {','.join(bad)}: no such ablation in {args.checkpoints / 'ablations'}; valid: aion-g,{','.join(p.stem for p in ablations)}")
        ablations, with_g = [p for p in ablations if p.stem in args.only], with_g and "aion-g" in args.only
    if ablations or (merge3 and with_g):
        todo: list[Path | None] = [*([g_path] if g_results is None and with_g else []), *ablations]
        done = run_jobs(todo, episodes, args.jobs, args.goal_motion, ray=args.ray)
        if g_results is not None:
            ablation_rows += split_rows(label_of(load_policy(g_path)), g_results, ("18/4",), g_ckpt)
        for path, (label, _, _, res, _, ckpt) in zip(todo, done, strict=True):
            assert path is not None
            if path == g_path:
                ablation_rows += split_rows(label, res, ("18/4",), ckpt)
                continue
            ablation_rows += split_rows(ablation_label(load_policy(path), path), res, ("18/4",), ckpt)
        stem3 = ("table3_quick" if quick else "table3") + MOTION_SUFFIX[args.goal_motion]
        if merge3:
            ablation_rows = merge_rows(read_rows(args.out / f"{stem3}.csv"), ablation_rows, replaces=gate_replaces(ablation_rows, False))
        write_split_table(ablation_rows, args.out, stem3, "Table 3 format: ablations of AION-g's inputs and reward terms (18/4)", goal_note(args))
    elif merge3:
        print(f"--only {','.join(args.only)} names no ablation and not aion-g: Table 3 left as it is")
    elif 3 in args.tables:
        print(f"no ablation checkpoints in {args.checkpoints / 'ablations'}: Table 3 skipped "
              "(train e.g. `make train-g ARGS=\"--no-input bbox\"`, then `python scripts/export_checkpoint.py "
              "runs/train-g-no-bbox/checkpoint.pt checkpoints/ablations/aion-g-no-bbox.pt`)")


MOTION_NOTE = {
    "dynamic": "Dynamic mode, as the paper's IsaacSim runs: each action is a velocity reference held 0.5 s (Forward 0.8 m/s, "
               "Ascend/Descend 0.15 m/s, turns 25 deg/s), so a step flies up to 0.4 m and turns 12.5 deg.",
    "discrete": "Discrete mode: 0.15 m moves; each policy turns by the angle it was trained with (AION-e 15 deg, goal policies 30 deg).",
}


MOTION_SUFFIX = {"discrete": "", "dynamic": "_dynamic"}
"""Tables 2/3 in dynamic mode are written beside the paper-protocol (discrete) ones, not over them."""


def goal_note(args: argparse.Namespace) -> str:
    return "" if args.goal_motion == "discrete" else MOTION_NOTE[args.goal_motion] + " At most 100 actions an episode."


PAPER_RUNS = 5
"""Table 4 runs per house and Table 5 episodes per (house, target), as the paper flies them; fewer are a quick
run, whose tables are written apart (table4_quick.*, table5_quick/) so they never replace the committed ones."""


def explore_runs(args: argparse.Namespace) -> int:
    return int(args.explore_runs or (2 if args.quick else PAPER_RUNS))  # None: the default


def dual_episodes(args: argparse.Namespace) -> int:
    return int(args.dual_episodes or (1 if args.quick else PAPER_RUNS))


def table5_out(args: argparse.Namespace) -> Path:
    """Where Table 5 is written: --out, or its table5_quick/ folder for fewer episodes than the paper's."""
    return args.out if dual_episodes(args) >= PAPER_RUNS else args.out / "table5_quick"


GUARDED_VARIANTS = ("aion-e-egocentric-map",)
"""Table 4 variants also flown with the forward guard, rows '<stem>+guard' (AION-e's own is 'aion-e+guard')."""


REFERENCE_EXPLORERS = {"scripted-explorer": "scripted explorer (reference, no learning)",
                       "oracle-explorer": "oracle explorer (privileged: true map and pose; upper reference)"}
"""Table 4's reference rows: name -> label."""


def explore_job(name: str, path: Path | None, turn_deg: float, guard_m: float, no_done: bool, runs: int, motion: str,
                steps: int) -> tuple[list[dict], list[Track]]:
    """One Table 4 row's runs, from picklable arguments only (a spawned process or a Ray task flies it): a checkpoint,
    or a reference explorer by name (path None)."""
    if path is None:
        ref = ScriptedPolicy(allow_done=False) if name == "scripted-explorer" else OracleExplorer()
        return run_explore(ref, REFERENCE_EXPLORERS[name], runs, 15.0, motion=motion, steps=steps)
    kw: dict[str, Any] = {"guard_m": guard_m} if guard_m else {}
    if no_done:
        kw["no_done"] = True
    pol = load_policy(path, **kw)
    label = label_of(pol)
    if path.parent.name == "ablations":
        label = f"AION-e, {path.stem.removeprefix('aion-e-').replace('-', ' ')}{GUARD if pol.guard_m else ''} ({steps_text(pol)})"
    return run_explore(pol, label, runs, turn_deg, objects=pol.cfg.arch != "aion", motion=motion, steps=steps)


def table4_runs(args: argparse.Namespace) -> list[tuple[str, tuple[Any, ...]]]:
    """Table 4's rows in order, each as (checkpoint stem or reference name, explore_job's arguments)."""
    runs, motion, steps = explore_runs(args), args.explore_motion, args.explore_steps

    def row(name: str, path: Path | None, turn_deg: float = 15.0, guard_m: float = 0.0, no_done: bool = False) -> tuple[str, tuple[Any, ...]]:
        return name, (name, path, turn_deg, guard_m, no_done, runs, motion, steps)

    e_path = args.checkpoints / "aion-e.pt"
    todo = [row("aion-e", e_path), row("aion-e+guard", e_path, guard_m=GUARD_AHEAD_M)] if e_path.exists() else []
    if not todo:
        print(f"no AION-e checkpoint at {e_path}: its rows are missing (train with `make train-e`)")
    for p in sorted((args.checkpoints / "ablations").glob("aion-e-*.pt")):
        todo.append(row(p.stem, p))
        if p.stem in GUARDED_VARIANTS:
            todo.append(row(p.stem + "+guard", p, guard_m=GUARD_AHEAD_M))
    todo += [row(p.stem, p, 30.0, no_done=True) for p in goal_checkpoints(args.checkpoints) if p.stem in ("aion-g", "mjo", "ssnet")]
    return todo + [row(name, None) for name in REFERENCE_EXPLORERS]


def table4_summary(rows: list[dict]) -> dict[str, float]:
    """The eval line's Table 4 figures: AION-e's lowest FCR and highest CR over the houses (e_*), the same
    with the forward guard (eg_*), and AION-g's highest FCR."""
    by_algo = {a: [r for r in rows if model_key(r, "house")[0] == a] for a in ("AION-e", "AION-e" + GUARD, "AION-g")}
    out: dict[str, float] = {}
    for algo, key in (("AION-e", "e"), ("AION-e" + GUARD, "eg")):
        if by_algo[algo]:
            out |= {f"{key}_fcr_min": min(x["fcr"] for x in by_algo[algo]), f"{key}_cr_max": max(x["cr"] for x in by_algo[algo])}
    if by_algo["AION-g"]:
        out["g_fcr_max"] = max(x["fcr"] for x in by_algo["AION-g"])
    return out


def table_4(args: argparse.Namespace, summary: dict[str, float]) -> None:
    """FCR/CR in the held-out houses; with --only, just the named rows are flown again and merged into table4.csv."""
    todo = table4_runs(args)
    if args.only:
        names = [n for n, _ in todo]
        todo = [(n, call) for n, call in todo if n in args.only]
        if not todo:
            print(f"--only {','.join(args.only)} names no Table 4 row ({','.join(names)}): Table 4 left as it is")
            return
    stem = "table4" if explore_runs(args) >= PAPER_RUNS else "table4_quick"
    kept = [{**r, "steps": int(r.get("steps") or EXPLORE_STEPS)} for r in read_rows(args.out / f"{stem}.csv")] if args.only else []
    flown_with = {r["steps"] for r in kept}  # a table written before the column existed was flown with 150
    if flown_with - {args.explore_steps}:
        raise SystemExit(f"--explore-steps {args.explore_steps}: {args.out / f'{stem}.csv'} holds runs of {sorted(flown_with)} steps; "
                         "--only merges rows flown with the same budget (fly them all again without --only)")
    rows, tracks = [], []
    for (name, _), (r, t) in zip(todo, map_spawned(explore_job, [call for _, call in todo], args.jobs, args.ray), strict=True):
        rows += r
        if name in ("aion-e", "aion-g"):
            tracks += t
    if args.only:
        rows = merge_rows(kept, rows, by="house", refs=("scripted", "oracle"))
    summary |= table4_summary(rows)
    write_table4(rows, args.out, args.explore_motion, args.explore_steps, stem)
    if tracks and (not args.only or {"aion-e", "aion-g"} <= set(args.only)):  # the figure shows AION-e and AION-g side by side: both or neither
        drawn = sorted({str(r.get("checkpoints")) for r in rows if model_key(r, "house")[0] in ("AION-e", "AION-g")})
        plot_tracks(tracks, args.out / f"trajectories_houses{stem.removeprefix('table4')}.png", cols=3,
                    suptitle=f"Exploration in the held-out houses, {args.explore_steps} steps, target absent",
                    drawn_from={"checkpoints": " | ".join(drawn)})


def start_table_5(args: argparse.Namespace) -> subprocess.Popen:
    """The stack-based Table 5 runs as its own process tree, started first so it overlaps Tables 2-4."""
    cmd = [sys.executable, "-m", "services.dual_eval", "--episodes", str(dual_episodes(args)),
           "--max-steps", str(args.dual_max_steps), "--houses", args.dual_houses, "--out", str(table5_out(args)), "--logs", str(args.logs),
           *(["--impls", args.dual_impls] if args.dual_impls else [])]
    args.dual_log.parent.mkdir(parents=True, exist_ok=True)
    print(f"Table 5 (dual policy through the stack) started alongside, log {args.dual_log}: " + " ".join(cmd))
    return subprocess.Popen(cmd, stdout=open(args.dual_log, "w"), stderr=subprocess.STDOUT)  # noqa: SIM115 - owned by the child


def finish_table_5(proc: subprocess.Popen, args: argparse.Namespace, summary: dict[str, float]) -> None:
    rc = proc.wait()
    log = args.dual_log.read_text()
    print(log[log.find("# Table 5"):] if "# Table 5" in log else log[-3000:])
    if rc != 0:
        print(f"dual-policy evaluation failed (exit {rc}); log: {args.dual_log}")
        return
    overall = json.loads((table5_out(args) / "table5.json").read_text())["overall_sr"]
    summary["dual_sr"] = overall.get("AION-e & AION-g", math.nan)
    summary["learned_dual_sr"] = overall.get("AION-e & AION-g, learned perception", math.nan)  # services.dual_eval.label("aion+learned")
    summary["dual_sr_guard"] = overall.get("AION-e & AION-g, trained seats with the forward guard", math.nan)  # services.dual_eval.label("aion+guard")


def one_thread_per_process() -> None:
    """Tables 2-4 fly up to --jobs processes beside Table 5's four-service stack; with torch's default of a
    thread per core they fight over the cores (make eval QUICK=1 on 2 cores: 28.0 min, against 17.2
    with one thread each). A set OMP_NUM_THREADS wins; the spawned jobs and the stack inherit it."""
    import torch

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if os.environ["OMP_NUM_THREADS"].isdigit() and int(os.environ["OMP_NUM_THREADS"]) > 0:
        torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m agents.evaluate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a small seeded subset: 10 episodes per room type, 2 runs per house, 1 dual episode per target")
    ap.add_argument("--per-type", type=int_in(1, 150), default=None, help="Table 2/3 episodes per room type, 1-150 (overrides --quick; default 150)")
    ap.add_argument("--tables", default="2,3,4,5", help="which tables to make (default %(default)s)")
    ap.add_argument("--only", default="", help="Table 2: evaluate only these checkpoint stems (e.g. sceneprior,aion-g-14-8; 'scripted' "
                    "for the floor) and merge their rows into the existing table, keeping the other models' rows; with --tables 3 "
                    "alone, the same for ablations (e.g. aion-g-no-semantic); Table 4: the same for its rows (aion-e, aion-g, mjo, ssnet, "
                    "aion-e-<variant>, scripted-explorer, oracle-explorer)")
    ap.add_argument("--done-gate", action="store_true", help="Table 2 only: fly the goal policies with Done masked unless the detected "
                    "target box is centred (not in the paper; agents.aion_policy.box_centred); their rows, named '+ Done gate', "
                    "are merged into the existing table beside the ungated ones")
    ap.add_argument("--range-stop-m", type=float_in(0.0, 5.0, "m"), default=None, help="Table 2: AION-g also flown with Done called once the centred "
                    "detection's measured range is within this (not in the paper; agents.aion_policy.in_range), rows named '+ range stop'; "
                    f"0: not flown (default: each checkpoint's validation-selected threshold, checkpoints/selection.json, else {RANGE_STOP_M:.1f} m)")
    ap.add_argument("--perception", default="sim,learned", help="Table 2: which perception AION-g flies on: sim (the simulator's masks "
                    "through the detector-error model), learned (its split's detector of checkpoints/perception/ on pixels alone; rows "
                    f"'{LEARNED.strip()}'), or both; learned alone merges its rows into the existing table (default %(default)s)")
    ap.add_argument("--explore-runs", type=int_in(1, 100), default=None, help="Table 4 runs per house, 1-100 (default 5, quick 2)")
    ap.add_argument("--explore-steps", type=int_in(1, 1000), default=EXPLORE_STEPS, help="Table 4 actions per run (default %(default)s, the paper's)")
    ap.add_argument("--explore-motion", choices=tuple(MOTION_NOTE), default="dynamic",
                    help="Table 4 motion: dynamic (velocity references held 0.5 s, the paper's IsaacSim protocol) or discrete (default %(default)s)")
    ap.add_argument("--goal-motion", choices=tuple(MOTION_NOTE), default="discrete",
                    help="Tables 2/3 motion: discrete (0.15 m moves, the paper's AI2-THOR protocol) or dynamic (as the stack flies; "
                         "written as table2_dynamic / table3_dynamic, left out of the eval line) (default %(default)s)")
    ap.add_argument("--dual-episodes", type=int_in(1, 100), default=None, help="Table 5 episodes per (house, target), 1-100 (default 5, quick 1)")
    ap.add_argument("--jobs", type=int_in(1, 64), default=min(2, os.cpu_count() or 1), help="Tables 2-4: policies evaluated in parallel processes (default %(default)s)")
    ap.add_argument("--ray", default="", help="Tables 2-4: each policy's episodes as a Ray task, on a local cluster (auto) or a "
                    "running one (host:port; docs/training.md); Table 5's stack stays on this machine")
    ap.add_argument("--dual-max-steps", type=int_in(1, 1000), default=150, help="Table 5 actions per episode (default %(default)s)")
    ap.add_argument("--dual-impls", default="", help="Table 5 pairings, as services.dual_eval --impls (default: its default, the four pairings; "
                    "dual_sr needs 'aion')")
    ap.add_argument("--dual-houses", default=",".join(houses.EVAL_HOUSES), help="Table 5 houses (default %(default)s)")
    ap.add_argument("--checkpoints", type=Path, default=paths.CHECKPOINTS, help="folder of aion-g.pt, aion-e.pt, <baseline>.pt, ablations/ "
                    "(default: the repository's checkpoints/)")
    ap.add_argument("--out", type=Path, default=paths.RESULTS, help="output folder (default: the repository's results/)")
    ap.add_argument("--logs", type=Path, default=Path("runs/dual_eval"), help="Table 5 stack logs (default %(default)s)")
    args = ap.parse_args(argv)
    args.per_type = args.per_type or (10 if args.quick else 150)
    try:
        args.tables = {int(t) for t in args.tables.split(",") if t}
    except ValueError:
        ap.error(f"--tables {args.tables!r} must be comma-separated numbers from 2, 3, 4, 5")
    if not args.tables or not args.tables <= {2, 3, 4, 5}:
        ap.error(f"--tables {sorted(args.tables)} must be a subset of [2, 3, 4, 5]")
    args.only = [n.strip().removesuffix(".pt") for n in args.only.split(",") if n.strip()]
    args.perception = {p.strip() for p in args.perception.split(",") if p.strip()}
    if not args.perception or not args.perception <= {"sim", "learned"}:
        ap.error(f"--perception {','.join(sorted(args.perception))}: choose from sim, learned (comma-separated)")
    if args.done_gate and args.tables != {2}:
        ap.error(f"--done-gate is for Table 2 alone (--tables 2), not --tables {','.join(map(str, sorted(args.tables)))}")
    args.out.mkdir(parents=True, exist_ok=True)
    args.dual_log = args.logs / "table5.log"
    one_thread_per_process()
    begin_run()
    summary = dict.fromkeys(SUMMARY_KEYS, math.nan)
    dual = start_table_5(args) if 5 in args.tables else None
    try:
        if args.tables & {2, 3}:
            tables_2_3(args, summary)
        if 4 in args.tables:
            table_4(args, summary)
    finally:
        if dual is not None:
            finish_table_5(dual, args, summary)
    print("eval: " + " ".join(f"{k}={v:.1f}" for k, v in summary.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
