"""Table 5 format: the dual policy through the four-service stack, unseen targets, held-out houses.

    python -m services.dual_eval [--impls aion,mjo,ssnet] [--episodes 5] [--out results]

For each goal-reaching policy paired with AION-e (``--impl`` of the policy
service), a fresh stack in lockstep on the sim clock (dynamic mode: the
paper's velocity references, 0.5 s holds, 2.7 Hz inference) flies the same
seeded episodes: every unseen target (18/4) present in each held-out house,
``--episodes`` times from seeded starts. Writes table5.md / table5.csv /
table5.json; agents.evaluate folds the JSON into its summary line.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from agents.aion_policy import GUARD_AHEAD_M, RANGE_STOP_M
from agents.baselines import LABELS
from agents.cli import int_in
from agents.detector import detector_path
from agents.dual import SWITCH_AFTER_DETECTIONS, SWITCH_WINDOW_DECISIONS
from agents.files import write_csv, write_text
from agents.paths import RESULTS, display_path
from agents.provenance import begin_run, checkpoints_id, episodes_sha256, markdown, stamp
from sim import catalog, houses
from sim.envs import load_scene
from sim.metrics import CR_DEFINITION

from .monitor import VETO_COUNTS, LatencyMonitor, veto_shares
from .policy import AION_G_STACK, E_MAP_CHECKPOINT, IMPLS, default_g_checkpoint
from .policy import E_CHECKPOINT as POLICY_E_CHECKPOINT
from .shield import GUIDE_DEG
from .stack import ServiceDied, Stack, StackSpec, add_stack_args, exit_died, spec_args
from .sweep import fly_episodes


def episode_list(per_target: int, seed: int, house_ids: tuple[str, ...] = houses.EVAL_HOUSES) -> list[tuple[str, str, int]]:
    rng = np.random.default_rng(seed)
    unseen = catalog.split_classes("18/4", "unseen")
    out = []
    for house in house_ids:
        for target in (t for t in unseen if t in load_scene(house).target_classes()):
            out += [(house, target, int(rng.integers(2**31))) for _ in range(per_target)]
    return out


E_CHECKPOINT = Path(POLICY_E_CHECKPOINT)
SCRIPTED_EXPLORER = "scripted-explorer"
"""Pairing suffix: the scripted explorer (no learning) in AION-e's seat, a reference for the explorer's share."""
DONE_GATE = "done-gate"
"""Pairing suffix: the goal policy's Done masked until the detected box is centred (policy --done-gate)."""
PAPER_HANDOVER = "paper-handover"
"""Pairing suffix: hand over on any two detections of the episode (policy --switch-window 0), not two in a row."""
RANGE_STOP = "range-stop"
"""Pairing suffix: the goal policy says Done once the centred detection is within RANGE_STOP_M (policy --range-stop-m)."""
MAP_EXPLORER = "map-explorer"
"""Pairing suffix: the explorer that reads f_map (E_MAP_CHECKPOINT) in AION-e's seat, perception --memory placing the map
by the vehicle's odometry."""
GUARD = "guard"
"""Pairing suffix: both trained seats with the forward guard at GUARD_AHEAD_M (policy --guard-m)."""
SHIELD = "shield"
"""Pairing suffix: flight control's shield on (services.shield); every other row flies with it off, the paper's setup."""
GUIDED = "guided"
"""Pairing suffix (with +shield): the shield also turns a command with an obstacle within reach up to PX4's 30 deg
toward the most room (flight control --shield-guide-deg, services.shield.GUIDE_DEG); by default it only slows or stops it."""
SHIELD_AWARE = "shield-aware"
"""Pairing suffix: both trained seats' Forward masked at the decision after one the shield held back (policy --shield-aware)."""
LEARNED = "learned"
"""Pairing suffix: perception on the learned detector (agents.detector) from pixels alone; the sim sends no ground truth."""
SUFFIXES = (SCRIPTED_EXPLORER, DONE_GATE, PAPER_HANDOVER, RANGE_STOP, MAP_EXPLORER, GUARD, SHIELD, GUIDED, SHIELD_AWARE, LEARNED)


def parse_pairing(pairing: str) -> tuple[str, set[str]]:
    """'aion+done-gate' -> ('aion', {'done-gate'}): the policy --impl and the pairing's suffixes."""
    impl, *mods = pairing.split("+")
    return impl, set(mods)


def label(pairing: str, g_checkpoint: str = "") -> str:
    impl, mods = parse_pairing(pairing)
    goal = "AION-g" if impl == "aion" else LABELS.get(impl, impl)
    if g_checkpoint and impl == "aion":
        goal += f" ({Path(g_checkpoint).stem})"
    if DONE_GATE in mods:
        goal += " + Done gate"
    if RANGE_STOP in mods:
        goal += " + range stop"
    if PAPER_HANDOVER in mods:
        goal += ", hand-over on any 2 detections"
    if MAP_EXPLORER in mods:
        explorer = "AION-e with f_map"
    elif SCRIPTED_EXPLORER not in mods and not E_CHECKPOINT.is_file():
        explorer = f"scripted explorer (no {display_path(E_CHECKPOINT)})"
    else:
        explorer = "scripted explorer" if SCRIPTED_EXPLORER in mods else "AION-e"
    return (f"{explorer} & {goal}" + (", trained seats with the forward guard" if GUARD in mods else "")
            + (", shield in flight control" if SHIELD in mods else "") + (", guided" if GUIDED in mods else "")
            + (", seats shield-aware" if SHIELD_AWARE in mods else "") + (", learned perception" if LEARNED in mods else ""))


def policy_args(pairing: str, g_checkpoint: str = "") -> list[str]:
    impl, mods = parse_pairing(pairing)
    return ["--impl", impl, *(["--e-checkpoint", ""] if SCRIPTED_EXPLORER in mods else []),
            *(["--e-checkpoint", E_MAP_CHECKPOINT] if MAP_EXPLORER in mods else []),
            *(["--done-gate"] if DONE_GATE in mods else []),
            *(["--switch-window", "0"] if PAPER_HANDOVER in mods else []),
            *(["--range-stop-m", str(RANGE_STOP_M)] if RANGE_STOP in mods else []),
            *(["--guard-m", str(GUARD_AHEAD_M)] if GUARD in mods else []),
            *(["--shield-aware"] if SHIELD_AWARE in mods else []),
            *(["--g-checkpoint", g_checkpoint] if g_checkpoint and impl == "aion" else [])]


def g_path(pairing: str, g_checkpoint: str = "") -> Path:
    """The goal seat's checkpoint of a pairing."""
    impl = parse_pairing(pairing)[0]
    return Path(g_checkpoint if g_checkpoint and impl == "aion" else default_g_checkpoint(impl))


def seats_id(pairing: str, g_checkpoint: str = "") -> str:
    """The provenance of a pairing's rows: the explorer's and the goal seat's checkpoints with their hashes."""
    mods = parse_pairing(pairing)[1]
    e_seat = "scripted" if SCRIPTED_EXPLORER in mods or not E_CHECKPOINT.is_file() else (
        E_MAP_CHECKPOINT if MAP_EXPLORER in mods else E_CHECKPOINT)
    return checkpoints_id(e_seat, g_path(pairing, g_checkpoint), *([detector_path("18/4")] if LEARNED in mods else []))


def run(impls: list[str], episodes: list[tuple[str, str, int]], max_steps: int, logs: Path, g_checkpoint: str = "",
        ports: dict | None = None) -> tuple[list[dict], dict[str, dict[str, int]]]:
    """Table 5's rows, and per shielded pairing the judge's count of the shield's obstacle vetoes and of the false ones."""
    rows, shield = [], {}
    flown = episodes_sha256([{"scene_id": h, "target_class": t, "seed": s, "max_steps": max_steps} for h, t, s in episodes])
    with tqdm(total=len(impls) * len(episodes), desc="dual policy (stack)", unit="ep") as bar:
        for impl in impls:
            mods = parse_pairing(impl)[1]
            spec = StackSpec(**(ports or {}), clock="sim", log_dir=logs / impl, extra={
                "policy": policy_args(impl, g_checkpoint),
                "perception": [*(["--memory"] if MAP_EXPLORER in mods else []), *(["--backend", "learned"] if LEARNED in mods else [])],
                "flight_control": ["--shield", "on" if SHIELD in mods else "off", *(["--shield-guide-deg", str(GUIDE_DEG)] if GUIDED in mods else [])], **({"sim": ["--no-ground-truth"]} if LEARNED in mods else {})},
                record_meta={"pairing": impl, "episodes": json.dumps(episodes), "checkpoints": seats_id(impl, g_checkpoint)})
            with Stack(spec) as st:
                assert st.node is not None
                results = fly_episodes(st, episodes, max_steps, LatencyMonitor(st.node), bar, impl)
                counters = st.counters()
                if LEARNED in mods and (leaked := st.counters("perception").get("frames_with_ground_truth", 0)):
                    raise RuntimeError(f"{impl}: {leaked} frame(s) with ground truth reached learned perception")
            if spec.record:
                tqdm.write(f"  {impl}: recorded {spec.record_path}")
            if SHIELD in mods:
                shield[label(impl, g_checkpoint)] = {k: int(counters.get(f"shield_{k}", 0)) for k in VETO_COUNTS}
            seats = seats_id(impl, g_checkpoint)
            for (house, target, _), r in zip(episodes, results, strict=True):
                rows.append(stamp({"pairing": label(impl, g_checkpoint), "impl": impl, "house": house, "target": target, "success": bool(r.success),
                                   "collisions": r.collisions, "move_steps": r.move_steps, "steps": r.steps}, seats, flown))
    return rows, shield


def merge_earlier(rows: list[dict], earlier: Path, flown: dict) -> list[dict]:
    """The rows of ``earlier`` (a table5.json) whose pairings were not flown now, when they flew the same episode list
    (``flown``: per_target, max_steps, seed, houses), each pairing in its old place; else just ``rows``."""
    if not earlier.is_file():
        return rows
    old = json.loads(earlier.read_text())
    defaults = {"seed": 0, "houses": list(houses.EVAL_HOUSES)}  # tables written before these were recorded used them
    if any(old.get(k, defaults.get(k)) != v for k, v in flown.items()):
        return rows
    fresh = {p: [r for r in rows if r["pairing"] == p] for p in dict.fromkeys(r["pairing"] for r in rows)}
    out: list[dict] = []
    for p in dict.fromkeys(r["pairing"] for r in old["rows"]):
        out += fresh.pop(p, []) or [r for r in old["rows"] if r["pairing"] == p]
    return out + [r for rr in fresh.values() for r in rr]


def write(rows: list[dict], out: Path, flown: dict, g_checkpoint: str = "", shield: dict[str, dict[str, int]] | None = None) -> dict[str, float]:
    """Table 5 from ``rows``; ``flown`` (per_target, max_steps, seed, houses) names the episode list and goes into the JSON."""
    out.mkdir(parents=True, exist_ok=True)
    pairings = list(dict.fromkeys(r["pairing"] for r in rows))
    house_ids = flown["houses"]
    where = "validation houses (no table reports them)" if set(house_ids) <= set(houses.VAL_HOUSES) else "held-out houses"
    lines = [f"# Table 5 format: dual policy through the four-service stack (dynamic mode, lockstep), unseen targets (18/4), {where}, "
             f"{flown['per_target']} episode(s) per target and house, at most {flown['max_steps']} actions", "",
             "| Pairing | Object | " + " | ".join(f"{h} SR | {h} CR" for h in house_ids) + " |",
             "|---|---|" + "---|---|" * len(house_ids)]
    overall: dict[str, float] = {}
    for p in pairings:
        mine = [r for r in rows if r["pairing"] == p]
        for target in dict.fromkeys(r["target"] for r in mine):
            cells = []
            for h in house_ids:
                rr = [r for r in mine if r["house"] == h and r["target"] == target]
                if not rr:
                    cells.append("- | -")
                    continue
                moves = sum(r["move_steps"] for r in rr)
                cr = 100.0 * sum(r["collisions"] for r in rr) / moves if moves else 0.0
                cells.append(f"{sum(r['success'] for r in rr)}/{len(rr)} | {cr:.1f}")
            lines.append(f"| {p} | {target} | " + " | ".join(cells) + " |")
        moves = sum(r["move_steps"] for r in mine)
        overall[p] = 100.0 * sum(r["success"] for r in mine) / len(mine)
        lines.append(f"| {p} | **all** | SR {overall[p]:.1f} % over {len(mine)} episodes, CR "
                     f"{100.0 * sum(r['collisions'] for r in mine) / max(moves, 1):.1f} % |" + " |" * (2 * len(house_ids) - 1))
    map_seat = f", AION-e with f_map {display_path(E_MAP_CHECKPOINT)} (perception --memory, placed by the vehicle's odometry)" if any(
        MAP_EXPLORER in parse_pairing(r["impl"])[1] for r in rows) else ""
    lines += ["", CR_DEFINITION, "", f"Seats: AION-e {display_path(E_CHECKPOINT)}{map_seat}; AION-g {display_path(g_path('aion', g_checkpoint))} in the aion pairings "
              "(the stack's AION-g: checkpoints/aion-g-dynamic.pt taught the goal seat's task by imitation); a baseline checkpoints/<name>.pt. "
              f"Hand-over: the target detected in {SWITCH_AFTER_DETECTIONS} of any {SWITCH_WINDOW_DECISIONS} consecutive decisions "
              "(agents.dual; not the paper's any two), unless the pairing says otherwise.", "",
              markdown(list({r["pairing"]: r for r in rows}.values()), name_key="pairing")]
    shield = {p: v for p, v in (shield or {}).items() if p in pairings}
    lines += [""] + [f"Shield vetoes ({p}, obstacle vetoes: guided, clamped or stopped, first per action): {veto_shares(v)}"
                     for p, v in shield.items()] if shield else []
    write_text(out / "table5.md", "\n".join(lines))
    write_text(out / "table5.json", json.dumps({"rows": rows, "overall_sr": overall, **flown, "shield": shield}, indent=1))
    write_csv(out / "table5.csv", rows)
    print("\n".join(lines))
    return overall


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.dual_eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--impls", default=f"aion,mjo,ssnet,aion+{SCRIPTED_EXPLORER},aion+{GUARD},aion+{LEARNED}",
                    help="goal-reaching policies paired with AION-e, as policy --impl; '+scripted-explorer' seats the scripted explorer "
                         "instead, '+done-gate' masks the goal policy's Done until the detected box is centred, '+paper-handover' hands over on "
                         "any two detections of the episode instead of two in a row, '+range-stop' has the goal policy say Done once the centred "
                         "detection is within the calibrated range, '+map-explorer' seats the explorer that reads f_map "
                         f"({display_path(E_MAP_CHECKPOINT)}, perception --memory), '+guard' masks both trained seats' Forward while f_dist shows "
                         f"a return in the body's corridor within {GUARD_AHEAD_M:.2f} m, '+shield' turns flight control's shield on (every other "
                         "row flies without it, the paper's setup), '+guided' with it also turns a command past an obstacle "
                         "(PX4's CP_GUIDE_ANG), '+shield-aware' with it masks the trained seats' Forward at the decision after one it held back, "
                         "'+learned' flies perception on the learned detector "
                         "(checkpoints/perception/) with no ground truth in the frames (default %(default)s)")
    ap.add_argument("--g-checkpoint", default="", help=f"AION-g checkpoint for the aion pairings (default {display_path(AION_G_STACK)}, the stack's; "
                    "another one is named in the pairing's label)")
    ap.add_argument("--episodes", type=int_in(1, 100), default=5, help="episodes per (house, unseen target) (paper: 5; default %(default)s)")
    ap.add_argument("--max-steps", type=int_in(1, 1000), default=150, help="actions per episode, each held 0.5 s (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the episode list (default %(default)s)")
    ap.add_argument("--houses", default="", help=f"houses to fly (default: the held-out {','.join(houses.EVAL_HOUSES)}; with --validation "
                    f"{','.join(houses.VAL_HOUSES)})")
    ap.add_argument("--validation", action="store_true", help="fly the validation houses, where the shield's and the hand-over's settings are "
                    "chosen, into results/validation/ (the tables never report them)")
    ap.add_argument("--out", type=Path, default=None, help="table folder (default: the repository's results/, or results/validation/ "
                    "with --validation)")
    ap.add_argument("--logs", type=Path, default=Path("runs/dual_eval"), help="service logs (default %(default)s)")
    ap.add_argument("--keep-others", action=argparse.BooleanOptionalAction, default=True,
                    help="keep the rows of pairings not flown now from an earlier table5.json in --out that flew the same episode list "
                         "(so --impls mjo re-evaluates one pairing); --no-keep-others writes only this run's (default %(default)s)")
    add_stack_args(ap)
    args = ap.parse_args(argv)
    ports = spec_args(ap, args)
    impls = [i for i in args.impls.split(",") if i]
    parsed = {i: parse_pairing(i) for i in impls}
    if bad := [i for i, (g, mods) in parsed.items() if g not in IMPLS or g == "scripted" or not mods <= set(SUFFIXES)
               or {SCRIPTED_EXPLORER, MAP_EXPLORER} <= mods or ({GUIDED, SHIELD_AWARE} & mods and SHIELD not in mods)]:
        ap.error(f"--impls {bad} unknown; valid: {[i for i in IMPLS if i != 'scripted']}, each optionally with "
                 f"{' and/or '.join('+' + m for m in SUFFIXES)} (one explorer at most; +{GUIDED} and +{SHIELD_AWARE} only with +{SHIELD})")
    if args.g_checkpoint and not Path(args.g_checkpoint).is_file():
        ap.error(f"--g-checkpoint {args.g_checkpoint!r}: no such file")
    if missing := [i for i in impls if not g_path(i, args.g_checkpoint).is_file()
                   or (LEARNED in parse_pairing(i)[1] and not detector_path("18/4").is_file())]:
        print(f"no checkpoint for {missing}: left out (train them first)")
        impls = [i for i in impls if i not in missing]
    if not impls or args.episodes < 1 or args.max_steps < 1:
        ap.error("need >= 1 trained goal policy, --episodes >= 1 and --max-steps >= 1")
    allowed = houses.VAL_HOUSES if args.validation else houses.EVAL_HOUSES
    house_ids = tuple(h for h in args.houses.split(",") if h) or allowed
    if bad_h := [h for h in house_ids if h not in allowed]:
        ap.error(f"--houses {bad_h} unknown{' with --validation' if args.validation else ''}; valid: {list(allowed)}")
    args.out = args.out or (RESULTS / "validation" if args.validation else RESULTS)
    logging.basicConfig(level=logging.WARNING)
    print(f"dual_eval: each pairing's stack on {StackSpec(**ports).describe()}")
    begin_run()
    t0 = time.monotonic()
    try:
        rows, shield = run(impls, episode_list(args.episodes, args.seed, house_ids), args.max_steps, args.logs, args.g_checkpoint, ports)
    except ServiceDied as e:
        return exit_died(e)
    flown = {"per_target": args.episodes, "max_steps": args.max_steps, "seed": args.seed, "houses": list(house_ids)}
    if args.keep_others:
        rows = merge_earlier(rows, args.out / "table5.json", flown)
        earlier = args.out / "table5.json"
        shield = {**(json.loads(earlier.read_text()).get("shield", {}) if earlier.is_file() else {}), **shield}
    overall = write(rows, args.out, flown, args.g_checkpoint, shield)
    print(f"dual_eval took {time.monotonic() - t0:.0f} s: " + ", ".join(f"{k} SR {v:.1f} %" for k, v in overall.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
