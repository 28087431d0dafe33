"""Provenance: every results file names the command, commit, date, checkpoints and episodes behind it."""

import hashlib
import json
import sys

import pytest

from agents import provenance as P
from agents.files import save_figure, write_csv


def test_command_line_is_what_a_user_types_again():
    assert P.command_line([str(P.ROOT / "agents" / "evaluate.py"), "--quick", "--only", "a b"]) == "python -m agents.evaluate --quick --only 'a b'"
    assert P.command_line([str(P.ROOT / "scripts" / "x.py"), "-n", "3"]) == "python scripts/x.py -n 3"
    assert P.command_line([str(P.ROOT / "services" / "__main__.py")]) == "python -m services"


def test_episode_hash_tells_a_subset_from_the_list():
    eps = [{"scene_id": "kitchen_21", "target_class": "Toaster", "seed": 1}, {"scene_id": "kitchen_22", "target_class": "Mug", "seed": 2}]
    assert P.episodes_sha256(eps) == P.episodes_sha256([dict(reversed(e.items())) for e in eps])  # key order does not matter
    assert P.episodes_sha256(eps[:1]) != P.episodes_sha256(eps) != P.episodes_sha256(eps[::-1])


def test_checkpoint_id_names_the_file_its_hash_and_steps(tmp_path):
    from tests.helpers import untrained_checkpoint

    path = untrained_checkpoint(tmp_path / "g.pt", steps=123)
    got = P.checkpoint_id(path)
    assert got == f"{path} sha256={hashlib.sha256(path.read_bytes()).hexdigest()} steps=123"
    assert P.checkpoint_id(f"{path}:sampled") == got
    untrained_checkpoint(path, steps=7)  # a new file at the same path is hashed again, not served from the cache
    assert P.checkpoint_id(path).endswith("steps=7") and P.checkpoint_id(path) != got
    assert P.checkpoints_id(None, path).startswith("none + ")
    with pytest.raises(FileNotFoundError):
        P.checkpoint_id(tmp_path / "missing.pt")


def test_stamped_rows_keep_their_own_origin_through_a_csv_and_markdown(tmp_path):
    old = {"model": "A", "sr": 1.0, "checkpoints": "old.pt sha256=aa steps=1", "episodes_sha256": "e0", "run_command": "python old",
           "run_commit": "c0", "run_date": "2026-01-01T00:00:00Z"}
    new = P.stamp({"model": "B", "sr": 2.0}, "new.pt sha256=bb steps=2", [{"seed": 1}])
    assert new["run_commit"] == P.git_commit() and new["episodes_sha256"] == P.episodes_sha256([{"seed": 1}])
    assert list(new)[-5:] == list(P.KEYS)
    bare = {"model": "C", "sr": 3.0}  # a row of a table written before provenance existed
    write_csv(tmp_path / "t.csv", [bare, old, new])
    from agents.evaluate import read_rows

    rows = read_rows(tmp_path / "t.csv")
    assert rows[1]["run_commit"] == "c0" and rows[2]["checkpoints"] == "new.pt sha256=bb steps=2" and rows[0]["checkpoints"] == ""
    md = P.markdown([bare, old, new])
    assert "| A | old.pt sha256=aa steps=1 | e0 | `python old` | c0 |" in md
    assert "| C | unknown |" in md and f"at commit `{P.git_commit()}`" in md


def test_figures_carry_their_provenance(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    path = save_figure(fig, tmp_path / "f.png", drawn_from={"csv": "results/x.csv"})
    meta = P.read_png_provenance(path)
    assert meta["csv"] == "results/x.csv" and meta["run_commit"] == P.git_commit() and meta["run_command"] == P.command_line(sys.argv)
    assert json.loads(json.dumps(meta)) == meta


def test_make_figures_redraws_from_the_kept_logs_and_names_them(tmp_path):
    sys.path.insert(0, str(P.ROOT / "scripts"))
    import make_figures as F

    for _, _, runs in F.FIGURES.values():  # every figure's logs are kept in results/
        for stem, _ in runs:
            assert (P.ROOT / "results" / f"{stem}_progress.csv").is_file(), stem
    rows = [{"steps": s, "wall_s": s, "episodes": s, "recent_sr": "nan", "recent_return": 0, "recent_len": 1, "recent_fcr": s / 1000}
            for s in range(0, 500, 10)]
    write_csv(tmp_path / "train-e_progress.csv", rows)
    png = F.draw("aion-e_fcr_curve.png", 5, results=tmp_path)
    meta = P.read_png_provenance(png)
    assert P.sha256_file(tmp_path / "train-e_progress.csv") in meta["progress_csv_sha256"] and meta["window_rows"] == "5"
    write_csv(tmp_path / "train-e_progress.csv", [dict(r, recent_fcr="nan") for r in rows])
    with pytest.raises(SystemExit, match="no rows with recent_fcr"):
        F.draw("aion-e_fcr_curve.png", 5, results=tmp_path)
