"""Choose the stack's goal seat and hand-over rule on the validation houses, and record the choice.

    python -m services.dual_eval --validation --impls aion,aion+paper-handover --episodes 2 --g-checkpoint <seat> --out DIR
    python -m services.select_stack DIR            # reads DIR/table5.json, writes checkpoints/selection.json ["stack"]

Each (goal seat, hand-over) pairing flown in DIR is a candidate: the highest validation SR wins, and among those
within SR_TOLERANCE of it the lowest CR (Table 5 reports SR and CR); a tie keeps the current default
(services.policy.AION_G_STACK, two detections in a row). The record names the seat's sha256, the rule, every
candidate's figures and the runs that measured them; tests/test_validate.py holds the defaults to it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from agents.files import write_text
from agents.paths import CHECKPOINTS, RESULTS, ROOT, display_path
from agents.provenance import sha256_file
from agents.validate import SR_TOLERANCE
from sim import houses

from .policy import AION_G_STACK, SWITCH_WINDOW_DECISIONS

SELECTION = CHECKPOINTS / "selection.json"
KEY = "stack"
HANDOVERS = {"aion": SWITCH_WINDOW_DECISIONS, "aion+paper-handover": 0}
"""Pairing -> the policy's switch window: two detections in a row (the stack's), or any two of the episode (the paper's)."""


def candidates(rows: list[dict]) -> list[dict]:
    """One entry per (goal seat, hand-over) among the rows: SR, CR, episodes, and the provenance of its run."""
    out: dict[tuple[str, str], dict] = {}
    for r in rows:
        if r["impl"] not in HANDOVERS:
            continue
        seat = r["checkpoints"].split(" + ")[1].split(" ")[0]
        c = out.setdefault((seat, r["impl"]), {"goal_seat": seat, "pairing": r["impl"], "switch_window": HANDOVERS[r["impl"]], "n": 0,
                                                "successes": 0, "collisions": 0, "move_steps": 0,
                                                **{k: r[k] for k in ("episodes_sha256", "run_command", "run_commit", "run_date")}})
        c["n"] += 1
        c["successes"] += int(r["success"])
        c["collisions"] += int(r["collisions"])
        c["move_steps"] += int(r["move_steps"])
    for c in out.values():
        c["sr"] = 100.0 * c["successes"] / c["n"]
        c["cr"] = 100.0 * c["collisions"] / c["move_steps"] if c["move_steps"] else 0.0
    return list(out.values())


def choose(cands: list[dict]) -> dict:
    """The highest SR; within SR_TOLERANCE of it the lowest CR; then the current default."""
    if len({c["episodes_sha256"] for c in cands}) > 1:
        raise ValueError("the candidates flew different episode lists; fly them all on one (the same --episodes, --seed and houses)")
    top = max(c["sr"] for c in cands)
    default = (display_path(AION_G_STACK), "aion")
    return min((c for c in cands if c["sr"] >= top - SR_TOLERANCE), key=lambda c: (c["cr"], (c["goal_seat"], c["pairing"]) != default))


def record(cands: list[dict], path: Path = SELECTION) -> dict:
    best = choose(cands)
    entry = {"goal_seat": best["goal_seat"], "sha256": sha256_file(ROOT / best["goal_seat"]), "switch_window": best["switch_window"],
             "handover": "any two detections (the paper's)" if best["switch_window"] == 0 else f"{best['switch_window']} in a row",
             "criterion": f"highest validation SR, then the lowest CR among those within {SR_TOLERANCE:.0f} points, then the default",
             "validation": [{k: c[k] for k in ("goal_seat", "pairing", "sr", "cr", "n", "episodes_sha256", "run_command", "run_commit", "run_date")}
                            for c in cands]}
    data = json.loads(path.read_text()) if path.is_file() else {}
    data[KEY] = entry
    write_text(path, json.dumps(dict(sorted(data.items())), indent=1) + "\n")
    return entry


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.select_stack", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", type=Path, nargs="?", default=RESULTS / "validation" / "goal-seat",
                    help="a dual_eval --validation --out folder (default %(default)s)")
    args = ap.parse_args(argv)
    table = args.folder / "table5.json"
    if not table.is_file():
        ap.error(f"{table}: no such file (fly the candidates with python -m services.dual_eval --validation --out {args.folder})")
    data = json.loads(table.read_text())
    if not set(data["houses"]) <= set(houses.VAL_HOUSES):
        ap.error(f"{table} flew {data['houses']}: choose on the validation houses only")
    cands = candidates(data["rows"])
    if not cands:
        ap.error(f"{table}: no aion or aion+paper-handover rows")
    try:
        entry = record(cands)
    except ValueError as e:
        ap.error(str(e))
    for c in cands:
        print(f"{c['goal_seat']:32s} {c['pairing']:22s} SR {c['sr']:5.1f} %  CR {c['cr']:4.1f} %  n={c['n']}")
    print(f"chosen: {entry['goal_seat']} with {entry['handover']} ({entry['criterion']}); wrote {display_path(SELECTION)} [{KEY!r}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
