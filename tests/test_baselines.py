"""Table 2 baselines: shapes, the relation graph, zero-shot masking, training smoke, checkpoint round trip."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from agents.aion_policy import AionPolicy
from agents.baselines import ARCHS, SsNet, relation_graph
from agents.networks import NetConfig, obs_keys, obs_to_tensors
from agents.perception import N_OBJECTS, DetectorNoise, SimPerception
from agents.registry import make_net
from agents.train import load_checkpoint
from sim import catalog


def _obs(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    objects = np.zeros((N_OBJECTS, 4), np.float32)
    objects[catalog.CLASS_INDEX["CounterTop"]] = (1, 0.5, 0.7, 0.2)
    objects[catalog.CLASS_INDEX["Mug"]] = (1, 0.4, 0.5, 0.01)
    return {"rgb": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), "f_bbox": np.array([0.4, 0.5, 0.1, 0.1, 0.01, 1.0], np.float32),
            "f_objects": objects, "target_embedding": rng.normal(size=384).astype(np.float32)}


# published LSTM input sizes (with f_bbox's 64 added), see the class docstrings
@pytest.mark.parametrize("arch,lstm_in", [("basemodel", 3200), ("sceneprior", 3712), ("mjo", 778), ("ssnet", 202)])
def test_forward_shapes(arch, lstm_in):
    net = make_net(NetConfig(kind="g", arch=arch))
    assert net.input_size == lstm_in
    logits, value, (h, c) = net(obs_to_tensors(_obs(), obs_keys(net.cfg)), torch.tensor([6]), net.initial_state())
    assert logits.shape == (1, 6) and value.shape == (1,) and h.shape == (1, 512) and c.shape == (1, 512)


def test_baselines_are_goal_reaching_only():
    with pytest.raises(ValueError, match="kind must be 'g'"):
        NetConfig(kind="e", arch="mjo")
    with pytest.raises(ValueError, match="arch 'nope' unknown"):
        NetConfig(arch="nope")


def test_relation_graph_links_parents_and_room_mates():
    a = relation_graph()
    i = catalog.CLASS_INDEX
    assert a.shape == (N_OBJECTS, N_OBJECTS) and np.allclose(a, a.T)
    assert a[i["Laptop"], i["Desk"]] > 0  # parent prior
    assert a[i["Toaster"], i["Fridge"]] > 0  # same room type
    assert a[i["Toaster"], i["Toilet"]] == 0  # kitchen vs bathroom
    assert np.linalg.eigvalsh(a).max() == pytest.approx(1.0, abs=1e-4)  # symmetric normalisation of A + I


def test_ssnet_hidden_classes_do_not_change_the_output():
    torch.manual_seed(0)
    net: SsNet = make_net(NetConfig(kind="g", arch="ssnet"))  # type: ignore[assignment]
    net.hide_objects(["Mug"])
    obs = _obs()
    base = net(obs_to_tensors(obs, obs_keys(net.cfg)), torch.tensor([6]), net.initial_state())[0]
    obs["f_objects"][catalog.CLASS_INDEX["Mug"]] = (1, 0.9, 0.9, 0.5)  # a hidden class's state moves
    moved = net(obs_to_tensors(obs, obs_keys(net.cfg)), torch.tensor([6]), net.initial_state())[0]
    assert torch.allclose(base, moved, atol=1e-6)
    net.hide_objects([])
    shown = net(obs_to_tensors(obs, obs_keys(net.cfg)), torch.tensor([6]), net.initial_state())[0]
    assert not torch.allclose(base, shown, atol=1e-6)
    assert "hidden_mask" not in net.state_dict()  # training-time only: a checkpoint evaluates with every class


def test_object_states_from_masks_and_their_own_noise_stream():
    sem = np.full((40, 60), -1, np.int32)
    sem[10:20, 30:60] = catalog.CLASS_INDEX["Sofa"]
    rgb = np.full((40, 60, 3), 128, np.uint8)
    p = SimPerception(DetectorNoise.exact())
    p.reset(3)
    s = p.detect_objects(rgb, sem)
    assert s.shape == (N_OBJECTS, 4)
    assert s[catalog.CLASS_INDEX["Sofa"]] == pytest.approx([1.0, 0.75, 0.375, 300 / 2400])
    assert s[:, 0].sum() == 1.0
    # object states never shift the target detector's draws (AION's episodes stay as they were)
    q = SimPerception(DetectorNoise(miss_rate=0.5))
    q.reset(7)
    with_objects = [(q.detect_objects(rgb, sem), q.detect_target(rgb, sem, "Sofa"))[1] for _ in range(20)]
    q.reset(7)
    without = [q.detect_target(rgb, sem, "Sofa") for _ in range(20)]
    assert all((a is None and b is None) or (a is not None and b is not None and np.allclose(a, b)) for a, b in zip(with_objects, without, strict=True))


@pytest.mark.parametrize("arch", [a if a in ("mjo", "ssnet") else pytest.param(a, marks=pytest.mark.slow) for a in ARCHS])  # the rest: make test-all
def test_training_smoke_and_checkpoint_round_trip(tmp_path, arch):
    out = tmp_path / arch
    r = subprocess.run([sys.executable, "-m", "agents.train", "--policy", "g", "--arch", arch, "--workers", "1", "--rollout", "8",
                        "--total-steps", "16", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    data = load_checkpoint(out / "checkpoint.pt")
    assert data["net"]["arch"] == arch and data["steps"] >= 16
    policy = AionPolicy(out / "checkpoint.pt")
    assert policy.name == arch
    for k, v in policy.net.state_dict().items():
        assert torch.equal(v, data["model"][k])
    obs = _obs()
    a1 = [policy.act(obs) for _ in range(3)]
    policy.reset()
    assert [policy.act(obs) for _ in range(3)] == a1  # greedy and stateful: reset replays
    with pytest.raises(ValueError, match="f_objects"):
        policy.act({k: v for k, v in obs.items() if k != "f_objects"})


def test_evaluate_gives_a_baseline_its_table2_row(tmp_path):
    from tests.helpers import untrained_checkpoint

    ckpts = tmp_path / "checkpoints"
    untrained_checkpoint(ckpts / "mjo.pt", arch="mjo")  # training is tested above
    r = subprocess.run([sys.executable, "-m", "agents.evaluate", "--per-type", "1", "--tables", "2", "--checkpoints", str(ckpts), "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "MJO (w/ f_bbox)" in (tmp_path / "table2_quick.md").read_text()
    last = r.stdout.strip().splitlines()[-1]
    assert "mjo_sr_seen=nan" not in last and "g_sr_seen=nan" in last
    # --only re-evaluates one model and keeps the others' rows (and their figures in the eval line)
    from agents.evaluate import read_rows
    from agents.files import write_csv

    rows = read_rows(tmp_path / "table2_quick.csv")
    kept = dict(rows[0], model="AION-g (9 steps)", seen_sr=42.0, run_commit="an-earlier-commit", checkpoints="checkpoints/aion-g.pt sha256=ab steps=9")
    write_csv(tmp_path / "table2_quick.csv", [kept, *[dict(r, model="MJO (w/ f_bbox) (1 steps)", seen_sr=-1.0) for r in rows if r["model"].startswith("MJO")],
                                              *[r for r in rows if r["model"].startswith("scripted")]])
    r = subprocess.run([sys.executable, "-m", "agents.evaluate", "--per-type", "1", "--tables", "2", "--only", "mjo", "--checkpoints", str(ckpts), "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    merged = read_rows(tmp_path / "table2_quick.csv")
    models = [m["model"] for m in merged]
    # every row names where it came from; the kept one keeps its own run and checkpoint, the new one names the file flown
    from agents.provenance import display_path, git_commit, sha256_file

    assert merged[0]["run_commit"] == "an-earlier-commit" and merged[0]["checkpoints"].endswith("steps=9")
    assert merged[1]["checkpoints"] == f"{display_path(ckpts / 'mjo.pt')} sha256={sha256_file(ckpts / 'mjo.pt')} steps=8"
    assert merged[1]["run_commit"] == git_commit() and "--only mjo" in merged[1]["run_command"]
    assert merged[1]["episodes_sha256"] == merged[0]["episodes_sha256"] and len(merged[1]["episodes_sha256"]) == 64
    md = (tmp_path / "table2_quick.md").read_text()
    assert "## Provenance" in md and sha256_file(ckpts / "mjo.pt") in md and "an-earlier" in md
    assert models[0] == "AION-g (9 steps)" and models[1].startswith("MJO (w/ f_bbox) (8 steps)") and models[-1].startswith("scripted")
    assert len(models) == 4 and "g_sr_seen=42.0" in r.stdout.strip().splitlines()[-1]
    r = subprocess.run([sys.executable, "-m", "agents.evaluate", "--tables", "2", "--only", "ssnet", "--checkpoints", str(ckpts), "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "--only ssnet" in r.stderr and "valid: mjo,scripted" in r.stderr
