"""The validation split: disjoint from every test episode, and what make validate writes from it."""

import json
import subprocess
import sys

import pytest

from agents import validate as V
from agents.paths import ROOT  # noqa: E402
from sim import catalog, houses, rooms


def test_validation_lists_share_nothing_with_the_test_episodes():
    test = json.loads((ROOT / "data" / "episodes" / "objectnav_test.json").read_text())["episodes"]
    test_rooms = {e["scene_id"] for e in test}
    for split in catalog.SPLITS:
        eps = V.goal_episodes(split)
        assert len(eps) == 25 * len(catalog.ROOM_TYPES)
        assert {e["scene_id"] for e in eps} <= set(rooms.room_ids("train")) and not {e["scene_id"] for e in eps} & test_rooms
        assert {e["target_class"] for e in eps} <= set(catalog.split_classes(split, "seen"))  # never an unseen class
        assert len({e["seed"] for e in eps}) == len(eps)
    runs = V.explore_runs()
    trained = set(houses.house_ids())
    assert runs and not {r["scene_id"] for r in runs} & (trained | set(houses.EVAL_HOUSES))
    first = V.goal_episodes("18/4", 2)
    assert first == [e for t in catalog.ROOM_TYPES for e in [x for x in V.goal_episodes("18/4") if x["room_type"] == t][:2]]
    assert len(V.explore_runs(1)) == len({r["scene_id"] for r in runs})


def test_the_lists_regenerate_byte_for_byte(tmp_path, monkeypatch):
    sys.path.insert(0, str(ROOT / "scripts"))
    import make_episode_lists as M

    for name, make in (("objectnav_val", M.goal_val_list), ("explore_val", M.explore_val_list)):
        assert json.dumps(make(), indent=1) + "\n" == (ROOT / "data" / "episodes" / f"{name}.json").read_text()


def row(ckpt, rule, **kw):
    return {"checkpoint": ckpt, "rule": rule, "sr": 0.0, "spl": 0.0, "fcr": 0.0, "cr": 0.0, **kw}


def test_pick_prefers_spl_for_goals_and_fcr_within_the_cr_bound_for_explorers():
    goal = [row("a", "none", spl=50.0, sr=90.0), row("a", "stop 1.2", spl=60.0, sr=88.5), row("a", "stop 1.5", spl=70.0, sr=85.0),
            row("b", "none", spl=10.0)]
    assert V.pick(goal, "goal")["a"]["rule"] == "stop 1.2"  # SPL bought with more than 2 points of SR is refused
    assert V.pick(goal, "goal")["b"]["rule"] == "none"
    explore = [row("e", "none", fcr=60.0, cr=2.0), row("e", "guard", fcr=55.0, cr=0.5), row("f", "none", fcr=40.0, cr=3.0)]
    assert V.pick(explore, "explore")["e"]["rule"] == "guard"  # the unsafe rule loses however well it covers
    assert V.pick(explore, "explore")["f"]["rule"] == "none"  # none within the bound: the best of all
    merged = V.merge([row("a", "none", spl=1.0), row("b", "none")], [row("a", "none", spl=2.0), row("c", "none")])
    assert [(r["checkpoint"], r["spl"]) for r in merged] == [("a", 2.0), ("b", 0.0), ("c", 0.0)]


def test_a_checkpoint_is_chosen_on_the_perception_it_was_trained_on():
    """Rows flown on learned perception sit beside the sim rows of the same checkpoint and rule, and only a
    checkpoint trained on learned perception has its rule picked from them."""
    sim_row, learned_row = row("a", "none", spl=10.0), row("a", "none", spl=90.0, perception="learned")
    assert len(V.merge([sim_row], [learned_row])) == 2
    assert V.merge([sim_row, learned_row], [row("a", "none", spl=20.0)])[0]["spl"] == 20.0  # an old row without the column is sim
    rows = [sim_row, learned_row, row("a", "stop", spl=30.0, perception="learned"),
            row("ft", "none", spl=5.0, perception="learned", trained_perception="learned"),
            row("ft", "stop", spl=50.0, perception="learned", trained_perception="learned")]
    chosen = V.pick(rows, "goal")
    assert chosen["a"]["spl"] == 10.0 and chosen["ft"]["rule"] == "stop"


def test_validate_entry_point_scores_a_checkpoint_with_provenance(tmp_path):
    from agents.provenance import sha256_file
    from tests.helpers import untrained_checkpoint

    ckpt = untrained_checkpoint(tmp_path / "g.pt", steps=5)
    r = subprocess.run([sys.executable, "-m", "agents.validate", "--goal", str(ckpt), "--per-type", "1", "--range-stop-m", "0,1.2",
                        "--explore", "none", "--jobs", "1", "--out", str(tmp_path / "v")], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    from agents.evaluate import read_rows

    rows = read_rows(tmp_path / "v" / "quick" / "goal.csv")  # a subset is written apart from the full validation
    assert [x["rule"] for x in rows] == ["none (the paper's)", "range stop 1.20 m"] and all(x["n"] == 4 for x in rows)
    assert all(sha256_file(ckpt) in x["checkpoints"] and x["episodes_sha256"] == rows[0]["episodes_sha256"] for x in rows)
    assert "Preferred" in (tmp_path / "v" / "quick" / "goal.md").read_text()


BAD = [(["--per-type", "-1"], "--per-type"), (["--runs-per-house", "9"], "--runs-per-house"), (["--range-stop-m", "nan"], "--range-stop-m"),
       (["--guard-m", "-1"], "--guard-m"), (["--goal", "no/such.pt"], "--goal"), (["--jobs", "0"], "--jobs")]


def test_validate_refuses_bad_values_in_one_line(monkeypatch, capsys):
    from tests.test_entrypoints import run_entry

    for args, field in BAD:
        code, _, err = run_entry("agents.validate", args, monkeypatch, capsys)
        assert code == 2 and field in err.strip().splitlines()[-1] and "Traceback" not in err, (args, err[-500:])


def test_selection_is_recorded_per_file_and_lapses_when_the_file_changes(tmp_path):
    from agents.aion_policy import selected_rule
    from agents.provenance import sha256_file
    from tests.helpers import untrained_checkpoint

    ckpt = untrained_checkpoint(tmp_path / "g.pt", steps=3)
    rows = [row(str(ckpt), "none (the paper's)", sr=95.0, spl=50.0, range_stop_m=0.0, n=100),
            row(str(ckpt), "range stop 1.20 m", sr=94.0, spl=62.0, range_stop_m=1.2, n=100),
            row(str(ckpt), "range stop 1.50 m", sr=80.0, spl=64.0, range_stop_m=1.5, n=100)]  # better SPL, 15 points of SR: never
    record = tmp_path / "selection.json"
    V.record_selection(rows, "goal", record)
    entry = json.loads(record.read_text())[str(ckpt)]
    assert entry["rule"] == "range stop 1.20 m" and entry["sha256"] == sha256_file(ckpt) and entry["validation"]["spl"] == 62.0
    assert selected_rule(ckpt, record)["range_stop_m"] == 1.2
    untrained_checkpoint(ckpt, steps=4)  # retrained: what was chosen for the old file no longer applies
    assert selected_rule(ckpt, record) is None


def test_the_stacks_validation_list_shares_nothing_with_table_5():
    """dual_eval --validation: the generated validation houses, never a held-out or exploration-training house,
    with every unseen 18/4 target each holds; a house of the other list is refused in one line."""
    from services.dual_eval import episode_list, main

    val = episode_list(1, 0, houses.VAL_HOUSES)
    test = episode_list(1, 0)
    assert len(val) == 11 and {h for h, _, _ in val} <= set(houses.VAL_HOUSES) - set(houses.house_ids()) - set(houses.EVAL_HOUSES)
    assert {t for _, t, _ in val} <= set(catalog.split_classes("18/4", "unseen")) and not {h for h, _, _ in val} & {h for h, _, _ in test}
    with pytest.raises(SystemExit):
        main(["--validation", "--houses", "Chemistry"])


def test_the_stack_flies_the_goal_seat_and_hand_over_that_validation_chose():
    """checkpoints/selection.json ["stack"] (services.select_stack, on the validation houses) names exactly the
    goal seat file and the hand-over rule the stack flies by default."""
    from agents.paths import CHECKPOINTS, display_path
    from agents.provenance import sha256_file
    from services.policy import AION_G_STACK, SWITCH_WINDOW_DECISIONS

    chosen = json.loads((CHECKPOINTS / "selection.json").read_text())["stack"]
    assert chosen["goal_seat"] == display_path(AION_G_STACK) and chosen["sha256"] == sha256_file(AION_G_STACK)
    assert chosen["switch_window"] == SWITCH_WINDOW_DECISIONS
    assert all(set(c["run_command"].split()) >= {"--validation"} for c in chosen["validation"])


def test_stack_choice_takes_the_best_sr_then_the_lowest_cr_then_the_default():
    from services.select_stack import choose

    def cand(seat, pairing, sr, cr):
        return {"goal_seat": seat, "pairing": pairing, "sr": sr, "cr": cr, "episodes_sha256": "e"}

    seat, other = "checkpoints/aion-g-seat.pt", "checkpoints/aion-g-dynamic.pt"
    assert choose([cand(seat, "aion", 40.0, 1.0), cand(other, "aion", 50.0, 3.0)])["goal_seat"] == other
    assert choose([cand(seat, "aion", 49.0, 2.0), cand(other, "aion", 50.0, 1.0)])["goal_seat"] == other  # within 2 points: CR
    assert choose([cand(other, "aion+paper-handover", 50.0, 1.0), cand(seat, "aion", 50.0, 1.0)])["pairing"] == "aion"  # a tie: the default
    with pytest.raises(ValueError, match="different episode lists"):
        choose([cand(seat, "aion", 50.0, 1.0), {**cand(other, "aion", 50.0, 1.0), "episodes_sha256": "f"}])
