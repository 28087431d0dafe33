import importlib.util
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from agents import rewards as R
from agents.networks import AionNet, NetConfig, obs_to_tensors
from agents.train import load_checkpoint
from sim.drone import FORWARD, TURN_LEFT


def script(name: str):  # noqa: ANN201
    """A module of scripts/ (not a package), loaded by path."""
    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parent.parent / "scripts" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_goal_reward_terms_match_the_formula():
    t = R.goal_reward(R.GoalRewardConfig(), prev_dist_m=2.0, dist_m=1.85, target="Laptop", newly_seen_parents={"Desk", "Wall"},
                      bbox_area=0.3, success=False, collided=True)
    assert t["distance"] == pytest.approx(0.15)
    assert t["parent"] == pytest.approx(0.43)  # Laptop -> Desk prior; Wall gives nothing
    assert t["bbox"] == pytest.approx(0.1)  # min(area, 0.1)
    assert t["success"] == 0.0 and t["collision"] == pytest.approx(-0.1) and t["step"] == pytest.approx(-0.02)
    assert t["total"] == pytest.approx(0.15 + 0.43 + 0.1 - 0.1 - 0.02)
    s = R.goal_reward(R.GoalRewardConfig(), prev_dist_m=1.0, dist_m=1.0, target="Laptop", newly_seen_parents=set(), bbox_area=0.02, success=True, collided=False)
    assert s["success"] == 5.0 and s["bbox"] == pytest.approx(0.02)


def test_goal_reward_ablation_switches_terms_off():
    off = R.GoalRewardConfig(collision=False, bbox=False)
    t = R.goal_reward(off, prev_dist_m=2.0, dist_m=2.0, target="Laptop", newly_seen_parents=set(), bbox_area=0.3, success=False, collided=True)
    assert t["collision"] == 0.0 and t["bbox"] == 0.0 and t["total"] == pytest.approx(-0.02)


def test_explore_reward_terms_match_the_formula():
    fd = np.ones(30, np.float32)
    fd[5] = 0.2  # 0.6 m: inside the 1 m safety threshold
    t = R.explore_reward(R.ExploreRewardConfig(), prev_roi=np.array([0, 0, 0.4, 1]), roi=np.array([0.3, 0.1, 0.7, 1]), f_dist=fd, action=FORWARD)
    assert t["forward"] == pytest.approx(0.2)  # clipped from 0.3
    d = math.hypot(0.3, 0.2)
    assert t["direction"] == pytest.approx(-0.75 * d)
    assert t["safety"] == pytest.approx(1 - math.exp(2 * (1 / 3 - 0.2)))
    assert t["step"] == pytest.approx(-0.01)
    calm = R.explore_reward(R.ExploreRewardConfig(), prev_roi=np.array([0, 0, 0.4, 1]), roi=np.array([0.1, 0.05, 0.3, 1]), f_dist=np.ones(30), action=TURN_LEFT)
    assert calm["forward"] == 0.0 and calm["direction"] == 0.0 and calm["safety"] == 0.0  # not Forward; d = 0.14 <= 0.3
    no_roi = R.r_direction(-1.0, -1.0)
    assert no_roi == 0.0


@pytest.mark.parametrize("kind,size,n", [("g", 265, 6), ("e", 224, 5)])
def test_network_shapes_match_the_reference(kind, size, n):
    net = AionNet(NetConfig(kind=kind))
    assert net.input_size == size
    obs = {"rgb": np.zeros((64, 64, 3), np.uint8), "f_semantic": np.zeros(9, np.float32), "f_bbox": np.zeros(6, np.float32),
           "f_roi": np.zeros(4, np.float32), "f_dist": np.ones(30, np.float32)}
    logits, value, (h, c) = net(obs_to_tensors(obs), torch.tensor([n]), net.initial_state())
    assert logits.shape == (1, n) and value.shape == (1,) and h.shape == (1, 512)


def test_rgb_norm_keeps_f_rgb_at_unit_scale():
    from agents.networks import SmallCnn

    torch.manual_seed(0)
    cnn, old = SmallCnn(norm=True), SmallCnn()
    for m in (cnn, old):  # blow the last layer up, as training did to AION-e's encoder
        m.net[-2].weight.data *= 100
    rgb = torch.from_numpy(np.random.default_rng(0).integers(0, 255, (2, 64, 64, 3), dtype=np.uint8))
    f = cnn(rgb)
    assert f.shape == (2, 128) and torch.allclose(f.std(dim=1, unbiased=False), torch.ones(2), atol=1e-3)
    assert old(rgb).abs().max() > 10 * f.abs().max() / 3  # without the norm the scale follows the weights
    assert not AionNet(NetConfig(kind="e")).cfg.rgb_norm  # old checkpoints (no rgb_norm key) load as they were trained


def test_dist_bearing_tells_left_from_right():
    from agents.networks import DistEncoder
    from agents.train import TrainConfig

    torch.manual_seed(0)
    left, right = torch.ones(1, 30), torch.ones(1, 30)
    left[0, 8], right[0, 20] = 0.1, 0.1  # one obstacle, away from the borders
    mean, bearing = DistEncoder(), DistEncoder(bearing=True)
    assert torch.allclose(mean(left), mean(right))  # the reference average cannot say where it is
    assert not torch.allclose(bearing(left), bearing(right), atol=1e-4)
    assert bearing(left).shape == mean(left).shape == (1, 32)
    assert TrainConfig(policy="e", dist_bearing=True).run_name() == "train-e-bearing"
    with pytest.raises(ValueError, match="dist_bearing"):
        TrainConfig(arch="mjo", dist_bearing=True)


def test_ablation_shrinks_the_input():
    assert AionNet(NetConfig(kind="g", bbox=False)).input_size == 265 - 64
    with pytest.raises(ValueError, match="kind"):
        NetConfig(kind="x")


def test_frozen_encoder_seam(tmp_path):
    class Tiny(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x.mean(dim=(2, 3)).repeat(1, 4)  # 12-d "embedding"

    path = tmp_path / "tiny_encoder.pt"
    torch.jit.script(Tiny()).save(str(path))
    net = AionNet(NetConfig(kind="g", rgb_encoder=str(path)))
    obs = {"rgb": np.full((64, 64, 3), 128, np.uint8), "f_semantic": np.zeros(9, np.float32), "f_bbox": np.zeros(6, np.float32), "f_dist": np.ones(30, np.float32)}
    logits, _, _ = net(obs_to_tensors(obs), torch.tensor([6]), net.initial_state())
    assert logits.shape == (1, 6)
    assert not any(p.requires_grad for p in net.rgb_enc.encoder.parameters())


@pytest.mark.parametrize("policy", ["g", pytest.param("e", marks=pytest.mark.slow)])  # e: the same path for AION-e, in make test-all
def test_training_entry_point_tiny_budget_and_resume(tmp_path, policy):
    out = tmp_path / f"train-{policy}"
    cmd = [sys.executable, "-m", "agents.train", "--policy", policy, "--workers", "1", "--rollout", "8", "--out", str(out)]
    r = subprocess.run([*cmd, "--total-steps", "24"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    first = load_checkpoint(out / "checkpoint.pt")
    assert first["steps"] >= 24 and first["net"]["kind"] == policy
    assert first["optim"]["param_groups"][0]["lr"] == 1e-4
    r = subprocess.run([*cmd, "--total-steps", "40", "--lr", "5e-5"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "resuming" in r.stdout
    assert "learning rate 0.0001 -> 5e-05" in r.stdout  # a continuation may go more gently than its start
    second = load_checkpoint(out / "checkpoint.pt")
    assert second["steps"] > first["steps"] and second["optim"]["param_groups"][0]["lr"] == 5e-5
    changed = any(not torch.equal(first["model"][k], second["model"][k]) for k in first["model"])
    assert changed  # it learned something (the weights moved)
    assert (out / "progress.csv").read_text().count("\n") >= 2
    r = subprocess.run([*cmd, "--total-steps", "48", "--no-rgb-norm"], capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "rgb_norm=True; pass --rgb-norm" in r.stderr  # a checkpoint continues only as the network it is


def test_recent_score_ranks_only_a_full_window():
    from agents.train import RECENT_EPISODES, recent_score

    episodes = [(0, 1.0, 10, i % 4 == 0, 0.5) for i in range(RECENT_EPISODES)]
    assert recent_score(episodes[:-1], "g") is None  # too few to rank weights by
    assert recent_score(episodes, "g") == 25.0
    assert recent_score(episodes, "e") == 50.0  # AION-e is ranked by FCR, not SR


def test_recent_means_are_nan_without_episodes_or_fcr():
    import math

    from agents.train import recent_means

    assert all(math.isnan(v) for v in recent_means([]).values())  # the first ticks, before any episode ends
    m = recent_means([(0, 2.0, 10, True, math.nan), (1, 0.0, 30, False, math.nan)])  # AION-g reports no FCR
    assert (m["sr"], m["return"], m["length"]) == (50.0, 1.0, 20.0) and math.isnan(m["fcr"])


@pytest.mark.slow  # minutes of training on 2 cores: make test-all
def test_training_keeps_the_best_weights_across_resumes(tmp_path):
    out = tmp_path / "best-run"
    cmd = [sys.executable, "-m", "agents.train", "--policy", "g", "--workers", "1", "--rollout", "8", "--max-episode-steps", "2",
           "--checkpoint-every", "40", "--out", str(out)]
    r = subprocess.run([*cmd, "--total-steps", "240"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    first = load_checkpoint(out / "best.pt")
    assert 0 <= first["recent_score"] <= 100 and first["steps"] <= load_checkpoint(out / "checkpoint.pt")["steps"]
    assert "best weights so far" in r.stdout
    r = subprocess.run([*cmd, "--total-steps", "360"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert load_checkpoint(out / "best.pt")["recent_score"] >= first["recent_score"]  # a resumed run never keeps worse weights


def test_evaluate_entry_point_tiny(tmp_path):
    r = subprocess.run([sys.executable, "-m", "agents.evaluate", "--per-type", "1", "--tables", "2,3", "--checkpoints", str(tmp_path / "none"),
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    last = r.stdout.strip().splitlines()[-1]
    assert last.startswith("eval: g_sr_seen=") and "dual_sr=" in last
    md = (tmp_path / "table2_quick.md").read_text()
    assert "scripted pilot" in md and "CR (collision rate)" in md
    # the stack's motion is written beside the paper-protocol table, not over it
    r = subprocess.run([sys.executable, "-m", "agents.evaluate", "--per-type", "1", "--tables", "2", "--goal-motion", "dynamic",
                        "--checkpoints", str(tmp_path / "none"), "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "table2_quick.md").read_text() == md
    dyn = (tmp_path / "table2_quick_dynamic.md").read_text()
    assert "Dynamic mode" in dyn and "scripted pilot" in dyn


def gate_copy(dst: Path, gate: bool) -> Path:
    """The shipped AION-g saved as trained with (or without) the Done gate, whichever way it was trained."""
    data = torch.load(Path(__file__).resolve().parent.parent / "checkpoints" / "aion-g.pt", map_location="cpu", weights_only=True)
    data["train"] = {**data.get("train", {}), "done_gate": gate}
    torch.save(data, dst)
    return dst


@pytest.mark.slow  # ~40 s on 2 cores: make test-all
def test_evaluate_done_gate_adds_rows_beside_the_ungated_ones(tmp_path):
    """--done-gate flies the named checkpoints gated and merges their '+ Done gate' rows into the table,
    leaving the ungated rows as they were; it is refused beside Tables 3-5."""
    import csv

    ckpts = tmp_path / "ckpts"
    ckpts.mkdir()
    gate_copy(ckpts / "aion-g.pt", gate=False)
    cmd = [sys.executable, "-m", "agents.evaluate", "--per-type", "1", "--tables", "2", "--checkpoints", str(ckpts), "--out", str(tmp_path)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    before = list(csv.DictReader((tmp_path / "table2_quick.csv").open()))
    r = subprocess.run([*cmd, "--done-gate"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    after = list(csv.DictReader((tmp_path / "table2_quick.csv").open()))
    gated = [row for row in after if "+ Done gate" in row["model"]]
    assert [row["split"] for row in gated] == ["18/4"] and [row for row in after if row not in gated] == before
    r = subprocess.run([*cmd[:-6], "--tables", "2,3", "--done-gate"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--done-gate is for Table 2 alone" in r.stderr


def test_training_writes_tensorboard_and_curve(tmp_path):
    out = tmp_path / "tb-run"
    r = subprocess.run([sys.executable, "-m", "agents.train", "--policy", "g", "--workers", "1", "--rollout", "8", "--total-steps", "24", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert any((out / "tb").iterdir()) and (out / "learning_curve.png").stat().st_size > 1000


def test_evaluation_runs_one_torch_thread_a_process_unless_told(monkeypatch):
    import os

    from agents.evaluate import one_thread_per_process

    before = torch.get_num_threads()
    monkeypatch.setenv("OMP_NUM_THREADS", "unset by the test")  # recorded, so the teardown leaves the env as it was
    try:
        monkeypatch.delenv("OMP_NUM_THREADS")
        one_thread_per_process()
        assert os.environ["OMP_NUM_THREADS"] == "1" and torch.get_num_threads() == 1  # the spawned jobs and the stack inherit it
        monkeypatch.setenv("OMP_NUM_THREADS", "2")
        one_thread_per_process()
        assert os.environ["OMP_NUM_THREADS"] == "2" and torch.get_num_threads() == 2  # a user's setting wins
    finally:
        torch.set_num_threads(before)


def test_ablation_flags_are_validated_and_named():
    from agents.train import TrainConfig

    assert TrainConfig(no_input="bbox", no_reward="collision").run_name() == "train-g-no-bbox-no-collision-reward"
    assert TrainConfig(no_input="bbox").run_name() != TrainConfig(no_reward="bbox").run_name()
    assert TrainConfig(goal_scenes="houses", start_geodesic_m="2,8", motion="dynamic").run_name() == "train-g-dynamic-houses-start2-8"
    assert TrainConfig(start_geodesic_m="2,8").start_range_m() == (2.0, 8.0)
    assert TrainConfig(goal_scenes="houses", start_geodesic_m="2,8", start_in_view=True).run_name() == "train-g-houses-start2-8-inview"
    with pytest.raises(ValueError, match="start_in_view"):
        TrainConfig(policy="e", start_in_view=True)
    for bad in ({"goal_scenes": "castles"}, {"start_geodesic_m": "8"}, {"start_geodesic_m": "8,2"}, {"policy": "e", "goal_scenes": "houses"}):
        with pytest.raises(ValueError, match=next(iter(bad.keys() - {"policy"}))):
            TrainConfig(**bad)
    assert not TrainConfig(no_input="bbox").net_config().bbox
    assert not TrainConfig(no_reward="collision").reward_config().collision  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="no_input.*valid"):
        TrainConfig(no_input="lidar")
    with pytest.raises(ValueError, match="no_reward.*valid"):
        TrainConfig(policy="e", no_reward="collision")  # exploration has no collision term
    assert TrainConfig(split="14/8").run_name() == "train-g-14-8"
    assert TrainConfig(done_gate=True, perception="learned").run_name() == "train-g-gate-learned"
    for bad in ({"perception": "lidar"}, {"policy": "e", "perception": "learned"}, {"arch": "mjo", "perception": "learned"}):
        with pytest.raises(ValueError, match="perception"):
            TrainConfig(**bad)



def test_a_learned_perception_run_trains_on_the_detector_and_names_it():
    from agents.detector import LearnedPerception
    from agents.train import TrainConfig, detector_id, make_env

    cfg = TrainConfig(done_gate=True, perception="learned", split="14/8")
    env, unseen = make_env(cfg, 0)
    assert isinstance(env.env.extractor.backend, LearnedPerception) and env.env.extractor.backend.meta.split == "14/8"
    obs, _ = env.reset(seed=0)
    from sim import catalog

    assert obs["f_semantic"].shape == (9,) and unseen == set(catalog.split_classes("14/8", "unseen"))
    assert detector_id("14/8").startswith("checkpoints/perception/detector-14-8.pt sha256=")
    env.close()


def test_mixed_goal_scenes_give_even_workers_rooms_and_odd_workers_the_house_task():
    from agents.train import TrainConfig, make_env
    from sim import houses, rooms

    cfg = TrainConfig(goal_scenes="mixed", start_geodesic_m="2,8", start_in_view=True, motion="dynamic")
    assert cfg.run_name() == "train-g-dynamic-mixed-start2-8-inview"
    configs = []
    for worker in (0, 1, 2, 3):
        env, unseen = make_env(cfg, worker)
        configs.append(env.unwrapped.config)
        assert unseen and not unseen & set(env.unwrapped.config.target_classes)
        env.close()
    for c in configs[0::2]:  # the paper's room task, so the fine-tune keeps what it generalised from
        assert set(c.scene_ids) == set(rooms.room_ids("train")) and c.start_geodesic_m is None and not c.start_in_view
    for c in configs[1::2]:
        assert set(c.scene_ids) == set(houses.house_ids()) and c.start_geodesic_m == (2.0, 8.0) and c.start_in_view
    with pytest.raises(ValueError, match="workers=1"):
        TrainConfig(goal_scenes="mixed", workers=1)


def test_forward_sign_flips_only_the_forward_term():
    from agents.train import TrainConfig

    prev, roi, fd = np.array([0, 0, 0.5, 1]), np.array([0, 0, 0.45, 1]), np.ones(30)
    paper = R.explore_reward(R.ExploreRewardConfig(), prev_roi=prev, roi=roi, f_dist=fd, action=FORWARD)
    approach = R.explore_reward(R.ExploreRewardConfig(forward_sign=-1), prev_roi=prev, roi=roi, f_dist=fd, action=FORWARD)
    assert paper["forward"] == pytest.approx(-0.05) and approach["forward"] == pytest.approx(0.05)
    assert paper["direction"] == approach["direction"] and paper["step"] == approach["step"]
    assert R.r_forward(0.1, 0.9, FORWARD, sign=-1) == pytest.approx(-R.FORWARD_REWARD_CLIP)
    assert TrainConfig(policy="e", forward_sign=-1).run_name() == "train-e-approach"
    with pytest.raises(ValueError, match="forward_sign"):
        R.ExploreRewardConfig(forward_sign=0)
    with pytest.raises(ValueError, match="AION-e"):
        TrainConfig(policy="g", forward_sign=-1)


def test_forward_depth_in_metres_scales_only_the_forward_term():
    from agents.train import TrainConfig, main

    prev, roi, fd = np.array([0, 0, 0.5, 1]), np.array([0, 0, 0.49, 1]), np.ones(30)
    ref = R.explore_reward(R.ExploreRewardConfig(forward_sign=-1), prev_roi=prev, roi=roi, f_dist=fd, action=FORWARD)
    metres = R.explore_reward(R.ExploreRewardConfig(forward_sign=-1, forward_depth_m=True), prev_roi=prev, roi=roi, f_dist=fd, action=FORWARD)
    assert ref["forward"] == pytest.approx(0.01) and metres["forward"] == pytest.approx(0.1)  # 0.1 m closer to the ROI
    assert ref["direction"] == metres["direction"] and ref["safety"] == metres["safety"]
    far = R.explore_reward(R.ExploreRewardConfig(forward_depth_m=True), prev_roi=prev, roi=np.array([0, 0, 0.9, 1]), f_dist=fd, action=FORWARD)
    assert far["forward"] == pytest.approx(R.FORWARD_REWARD_CLIP)  # still clipped at 0.2
    assert TrainConfig(policy="e", forward_sign=-1, forward_depth_m=True).run_name() == "train-e-approach-metres"
    with pytest.raises(ValueError, match="AION-e"):
        TrainConfig(policy="g", forward_depth_m=True)
    none = np.array([-1, -1, -1, 1])
    assert R.explore_reward(R.ExploreRewardConfig(), prev_roi=prev, roi=none, f_dist=fd, action=FORWARD)["direction"] == 0.0
    pen = R.explore_reward(R.ExploreRewardConfig(no_roi_penalty=True), prev_roi=prev, roi=none, f_dist=fd, action=FORWARD)
    assert pen["direction"] == pytest.approx(-0.75 * 5 ** 0.5) and pen["forward"] == 0.0
    assert TrainConfig(policy="e", no_roi_penalty=True).run_name() == "train-e-roipen"
    assert TrainConfig(policy="e", reward_scale=0.1).run_name() == "train-e-rs0.1"
    with pytest.raises(ValueError, match="reward_scale"):
        TrainConfig(reward_scale=0.0)
    with pytest.raises(SystemExit):  # a boolean flag on the command line: --forward-depth-m / --no-forward-depth-m
        main(["--policy", "g", "--forward-depth-m", "--total-steps", "1"])


def test_coverage_reward_pays_per_square_metre_first_seen():
    from agents.train import TrainConfig

    prev, roi, fd = np.array([0, 0, 0.5, 1]), np.array([0, 0, 0.5, 1]), np.ones(30)
    paper = R.explore_reward(R.ExploreRewardConfig(), prev_roi=prev, roi=roi, f_dist=fd, action=FORWARD, new_area_m2=2.0)
    cov = R.explore_reward(R.ExploreRewardConfig(coverage_per_m2=0.5), prev_roi=prev, roi=roi, f_dist=fd, action=FORWARD, new_area_m2=2.0)
    assert paper["coverage"] == 0.0 and cov["coverage"] == pytest.approx(1.0)
    assert cov["total"] == pytest.approx(paper["total"] + 1.0)
    with pytest.raises(ValueError, match="coverage_per_m2"):
        R.ExploreRewardConfig(coverage_per_m2=-1.0)
    assert TrainConfig(policy="e", coverage_per_m2=1.0, motion="dynamic").run_name() == "train-e-cov1-dynamic"
    with pytest.raises(ValueError, match="AION-e"):
        TrainConfig(policy="g", coverage_per_m2=1.0)
    with pytest.raises(ValueError, match="motion"):
        TrainConfig(motion="teleport")


def test_coverage_reward_sums_to_the_area_seen_after_reset():
    from agents.wrappers import AionFeatures
    from sim.envs import EnvConfig, ExplorationEnv

    env = R.ExploreReward(AionFeatures(ExplorationEnv(EnvConfig(scene_ids=("house_2",), max_steps=20, turn_deg=15))),
                          R.ExploreRewardConfig(coverage_per_m2=2.0))
    _, info = env.reset(seed=1)
    start_m2, total = info["observed_free_m2"], 0.0
    for _ in range(20):
        _, _, _, _, info = env.step(TURN_LEFT)
        total += info["reward_terms"]["coverage"]
    assert start_m2 > 0 and info["observed_free_m2"] > start_m2
    assert total == pytest.approx(2.0 * (info["observed_free_m2"] - start_m2))
    assert info["observed_free_m2"] == pytest.approx(info["fcr"] * env.unwrapped.coverage.free.sum() * 0.15**2)
    env.close()


@pytest.mark.slow  # ~40 s on 2 cores: make test-all
def test_table3_from_an_ablation_checkpoint(tmp_path):
    """Rows are named from what the checkpoint was trained without (its training config), as the paper's Table 3."""

    from tests.helpers import untrained_checkpoint as untrained

    ckpts = tmp_path / "checkpoints"
    (ckpts / "ablations").mkdir(parents=True)

    def table3(*only: str) -> str:
        r = subprocess.run([sys.executable, "-m", "agents.evaluate", "--per-type", "1", "--tables", "3", "--jobs", "1", *only,
                            "--checkpoints", str(ckpts), "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        return (tmp_path / "table3_quick.md").read_text()

    untrained(ckpts / "ablations" / "aion-g-no-bbox.pt", no_input="bbox")
    md = table3()
    assert "w/o f_bbox (" in md and "| 18/4 |" in md and "| 14/8 |" not in md
    untrained(ckpts / "ablations" / "aion-g-no-parent-reward.pt", no_reward="parent")  # --only: one more row, the old ones kept
    (tmp_path / "table3_quick.csv").write_text((tmp_path / "table3_quick.csv").read_text().replace("w/o f_bbox", "w/o f_bbox earlier run"))
    md = table3("--only", "aion-g-no-parent-reward")
    assert "w/o f_bbox earlier run (" in md and "w/o R_parent (" in md and md.split("## Provenance")[0].count("w/o f_bbox") == 1
    untrained(ckpts / "aion-g.pt")  # --tables 2,3 --only aion-g: evaluated once, its row replaced in both tables
    md = table3("--tables", "2,3", "--only", "aion-g")
    assert "| AION-g (" in md and "w/o f_bbox earlier run (" in md and "w/o R_parent (" in md
    assert "| AION-g (" in (tmp_path / "table2_quick.md").read_text()


@pytest.mark.slow  # ~40 s on 2 cores: make test-all
def test_evaluate_runs_table5_beside_the_others(tmp_path):
    r = subprocess.run([sys.executable, "-m", "agents.evaluate", "--tables", "5", "--dual-episodes", "1", "--dual-max-steps", "3",
                        "--dual-houses", "Ihlen", "--dual-impls", "aion,aion+guard", "--out", str(tmp_path), "--logs", str(tmp_path / "logs")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "# Table 5 format" in r.stdout and (tmp_path / "table5_quick" / "table5.csv").exists()  # 1 episode: apart from the paper's 5
    assert not (tmp_path / "table5.csv").exists()
    last = r.stdout.strip().splitlines()[-1]
    assert "dual_sr=0.0 " in last and "dual_sr_guard=0.0 " in last  # 3 actions never reach the target
    assert "--impls aion" in r.stdout and "AION-e & MJO" not in (tmp_path / "table5_quick" / "table5.md").read_text()


@pytest.mark.slow  # minutes of training on 2 cores: make test-all
def test_imitation_learns_a_teacher_and_hands_over_to_a3c(tmp_path):
    from agents import imitate
    from agents.networks import obs_keys
    from agents.registry import make_net
    from agents.train import TrainConfig

    assert np.allclose(imitate.discounted(np.array([1.0, 0.0, 2.0]), 0.5), [1.5, 1.0, 2.0])
    cfg = TrainConfig(policy="e").net_config()
    net, keys = make_net(cfg), obs_keys(cfg)
    rng = np.random.default_rng(0)
    eps = []
    for _ in range(4):  # a teacher that turns when obstacles are near, else flies forward
        f_dist = np.repeat(rng.uniform(0, 1, (30, 1)), 30, axis=1).astype(np.float32)
        label = np.where(f_dist[:, 0] < 0.5, TURN_LEFT, FORWARD)
        eps.append({"rgb": np.zeros((30, 64, 64, 3), np.uint8), "f_roi": np.zeros((30, 4), np.float32), "f_dist": f_dist,
                    "label": label, "prev_action": np.r_[5, label[:-1]], "reward": np.zeros(30, np.float32)})
    torch.manual_seed(0)
    _, acc = imitate.fit(net, eps, keys, epochs=20, batch=1, lr=1e-3, gamma=0.99, value_coef=0.5, rng=rng)
    assert acc > 0.9
    r = subprocess.run([sys.executable, "-m", "agents.imitate", "--rounds", "2", "--episodes", "1", "--epochs", "1", "--episode-steps", "30",
                        "--chunk", "10", "--out", str(tmp_path / "bc")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    data = load_checkpoint(tmp_path / "bc" / "checkpoint.pt")
    assert data["steps"] == 0 and data["imitation"]["env_steps"] == 60 and len(data["imitation"]["rounds"]) == 2
    assert data["imitation"]["chunk"] == 10
    confusion = script("label_confusion")
    counts = confusion.confusion(confusion.AionPolicy(tmp_path / "bc" / "checkpoint.pt"), imitate.load_round(tmp_path / "bc" / "data" / "round01.npz"))
    assert counts.shape == (5, 5) and counts.sum() == 30  # every step of the round's one episode, once
    assert counts.sum(axis=1).tolist() == np.bincount(imitate.load_round(tmp_path / "bc" / "data" / "round01.npz")[0]["label"], minlength=5).tolist()
    r = subprocess.run([sys.executable, "-m", "agents.imitate", "--init-from", str(tmp_path / "bc" / "checkpoint.pt"), "--rounds", "1", "--episodes", "1",
                        "--epochs", "1", "--episode-steps", "30", "--greedy", "--out", str(tmp_path / "bc2")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    more = load_checkpoint(tmp_path / "bc2" / "checkpoint.pt")["imitation"]
    assert more["env_steps"] == 90 and [x["round"] for x in more["rounds"]] == [0, 1, 2]  # the record grows, the rounds go on
    assert more["rounds"][-1]["episodes"] == 3  # round 2 trained on rounds 0 and 1 again: the aggregation went on
    assert sorted(f.name for f in (tmp_path / "bc2" / "data").iterdir()) == ["round00.npz", "round01.npz", "round02.npz"]
    first = imitate.load_round(tmp_path / "bc" / "data" / "round00.npz")[0]
    assert first["rgb"].shape == (30, 64, 64, 3) and first["label"].shape == (30,)  # kept whole, as flown
    r = subprocess.run([sys.executable, "-m", "agents.train", "--policy", "e", "--init-from", str(tmp_path / "bc" / "checkpoint.pt"), "--motion", "dynamic",
                        "--coverage-per-m2", "1", "--workers", "1", "--rollout", "8", "--total-steps", "8", "--out", str(tmp_path / "rl")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "starting from the weights of" in r.stdout
    assert load_checkpoint(tmp_path / "rl" / "checkpoint.pt")["imitation"]["env_steps"] == 60  # the warm start is not forgotten
    r = subprocess.run([sys.executable, "-m", "agents.imitate", "--init-from", str(tmp_path / "rl" / "checkpoint.pt"), "--out", str(tmp_path / "bc3")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode != 0 and "no imitation checkpoint" in r.stderr
    from agents.evaluate import label_of, load_policy

    assert label_of(load_policy(tmp_path / "rl" / "checkpoint.pt")) == "AION-e (60 imitation + 8 A3C steps)"
    (tmp_path / "ckpts" / "ablations").mkdir(parents=True)  # an AION-e variant gets a Table 4 row of its own
    (tmp_path / "ckpts" / "ablations" / "aion-e-imitation-only.pt").write_bytes((tmp_path / "bc" / "checkpoint.pt").read_bytes())
    r = subprocess.run([sys.executable, "-m", "agents.evaluate", "--tables", "3,4", "--explore-runs", "1", "--explore-steps", "20", "--checkpoints", str(tmp_path / "ckpts"),
                        "--out", str(tmp_path / "eval")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "| AION-e, imitation only (60 imitation + 0 A3C steps) |" in (tmp_path / "eval" / "table4_quick.md").read_text()  # 1 run: quick
    assert "Table 3 skipped" in r.stdout  # an AION-e variant is no AION-g ablation


def test_oracle_explorer_needs_the_env_and_outsees_the_scripted_one():
    from agents.oracle import OracleExplorer
    from agents.scripted import ScriptedPolicy
    from agents.wrappers import AionFeatures
    from sim.envs import EnvConfig, ExplorationEnv

    with pytest.raises(RuntimeError, match="attach"):
        OracleExplorer().act({})
    env = AionFeatures(ExplorationEnv(EnvConfig(scene_ids=("house_12",), max_steps=60, turn_deg=15.0, geodesics=False, motion="dynamic")))
    fcr = {}
    for policy in (OracleExplorer(), ScriptedPolicy(allow_done=False)):
        if isinstance(policy, OracleExplorer):
            policy.attach(env)
        runs = []
        for seed in (0, 1):
            obs, _ = env.reset(seed=seed, options={"target_class": "Toaster"})
            policy.reset()
            for _ in range(60):
                obs, _, _, trunc, info = env.step(min(policy.act(obs), 4))
            runs.append(info["fcr"])
        fcr[policy.name] = float(np.mean(runs))
    env.close()
    assert fcr["oracle explorer"] > fcr["scripted"] + 0.1, fcr  # the true map buys coverage: an upper reference


def test_goal_oracle_reaches_an_in_view_target_in_the_dynamic_mode():
    # the goal seat's task (a house, 2-8 m, target in view, 0.5 s velocity holds): the teacher agents.imitate
    # --goal-scenes houses copies must succeed there, not only with the discrete moves it was written for
    from agents.oracle import GoalOracle
    from agents.wrappers import AionFeatures
    from sim.envs import EnvConfig, ObjectNavEnv

    env = AionFeatures(ObjectNavEnv(EnvConfig(scene_ids=("house_11",), max_steps=40, motion="dynamic", start_geodesic_m=(2.0, 8.0),
                                              start_in_view=True, geodesics=True)))
    ends = {}
    for within_m in (None, 0.9):  # a Done margin: the teacher closes in past the judge's 1.5 m before it says Done
        oracle = GoalOracle(within_m)
        oracle.attach(env)
        obs, info = env.reset(seed=900, options={"target_class": "AlarmClock"})
        start_m, done = info["distance_to_target_m"], False
        while not done:
            obs, _, term, trunc, info = env.step(oracle.act(obs))
            done = term or trunc
        assert info["success"] and info["steps"] < 40 and info["collisions"] == 0, (within_m, start_m, info)
        ends[within_m] = info["distance_to_target_m"]
    env.close()
    assert ends[0.9] <= 0.9 < ends[None], ends
    with pytest.raises(ValueError, match="done_within_m"):
        GoalOracle(2.0)


def test_greedy_dagger_flies_the_students_argmax():
    """--greedy rollouts do not depend on the sampling stream; sampled ones do."""
    from agents import imitate
    from agents.networks import obs_keys
    from agents.registry import make_net
    from agents.train import TrainConfig, make_env

    cfg = TrainConfig(policy="e")
    net_cfg = cfg.net_config()
    torch.manual_seed(0)
    net, keys = make_net(net_cfg), obs_keys(net_cfg)
    env, _ = make_env(cfg, 0)
    teacher = imitate.make_teacher("scripted", env)
    flown = {(greedy, s): imitate.fly(env, teacher, net, 0.0, 3, keys, net_cfg.n_actions, np.random.default_rng(s), greedy)["prev_action"]
             for greedy, s in ((True, 0), (True, 1), (False, 1))}
    env.close()
    assert np.array_equal(flown[True, 0], flown[True, 1])
    assert not np.array_equal(flown[True, 1], flown[False, 1])
    with pytest.raises(ValueError, match="teacher"):
        imitate.make_teacher("human", env)


def test_dual_policy_hands_over_once_and_logs_it(caplog):
    """Explore (no Done) until the second detection, then the goal policy for good; the hand-over step is logged.
    By default the two detections must be in consecutive decisions; switch_window=0 counts them over the episode."""
    import logging

    from agents.dual import DualPolicy

    class Fixed:
        def __init__(self, name: str, action: int) -> None:
            self.name, self.action, self.resets = name, action, 0

        def reset(self) -> None:
            self.resets += 1

        def act(self, obs: dict) -> int:
            return self.action

    def seen(flag: int) -> dict:
        return {"detected": np.array([float(flag)], np.float32)}

    dual = DualPolicy(Fixed("explorer", 5), Fixed("goal", 5), switch_window=0)
    with caplog.at_level(logging.INFO, logger="aion.dual"):
        actions = [dual.act(seen(d)) for d in (0, 1, 0, 1, 0, 0)]
    assert actions == [4, 4, 4, 5, 5, 5]  # the explorer's Done is masked; the goal seat keeps the drone after the target is lost
    assert [r.getMessage() for r in caplog.records] == ["hand-over to goal at decision 4 (2 detections)"]
    dual.reset()
    assert dual.mode == "explore" and dual.steps == 0 and dual.detections == 0 and dual.act(seen(1)) == 4

    paired = DualPolicy(Fixed("explorer", 5), Fixed("goal", 5))  # two in a row: isolated (false) detections never hand over
    assert [paired.act(seen(d)) for d in (1, 0, 1, 0, 1, 0, 1, 1, 0)] == [4] * 7 + [5, 5]
    assert paired.detections == 5 and paired.mode == "goal"
    wide = DualPolicy(Fixed("explorer", 5), Fixed("goal", 5), switch_window=3)
    assert [wide.act(seen(d)) for d in (1, 0, 0, 1, 0, 1)] == [4, 4, 4, 4, 4, 5]
    with pytest.raises(ValueError, match="switch_window=1"):
        DualPolicy(Fixed("explorer", 5), Fixed("goal", 5), switch_window=1)


def test_row_label_names_a_narrowed_start_range_and_keeps_the_row_identity():
    from types import SimpleNamespace

    from agents.evaluate import label_of, model_key

    p = SimpleNamespace(name="mjo", steps_trained=412_345, imitation_steps=0, start_geodesic_m="0.5,50")
    label = label_of(p)
    assert label == "MJO (w/ f_bbox) (412,345 steps, last run from starts 0.5-50 m)"
    assert model_key({"model": label, "split": "18/4"}) == model_key({"model": "MJO (w/ f_bbox) (60,009 steps)", "split": "18/4"})
    assert label_of(SimpleNamespace(name="aion-g", steps_trained=5, imitation_steps=0, start_geodesic_m="")) == "AION-g (5 steps)"


def test_goal_oracle_reaches_the_target_on_the_shortest_path_without_collisions():
    from agents.oracle import GoalOracle
    from agents.train import TrainConfig, make_env
    from sim.drone import DONE

    with pytest.raises(RuntimeError, match="attach"):
        GoalOracle().act({})
    env, _ = make_env(TrainConfig(policy="g", start_geodesic_m="1,50"), 0)
    oracle = GoalOracle()
    oracle.attach(env)
    for seed in (0, 1, 2):
        obs, _ = env.reset(seed=seed)
        actions = []
        for _ in range(50):
            actions.append(oracle.act(obs))
            obs, _, term, trunc, info = env.step(actions[-1])
            if term or trunc:
                break
        assert info["success"] and actions[-1] == DONE and info["collisions"] == 0, (seed, info)
        assert info["path_length_m"] <= 1.3 * info["shortest_path_m"] + 0.3  # the geodesic, not a search
    env.close()
    from agents.wrappers import AionFeatures
    from sim.envs import EnvConfig, ObjectNavEnv

    env = AionFeatures(ObjectNavEnv(EnvConfig(scene_ids=("bedroom_3",), max_steps=100)))
    obs, _ = env.reset(seed=791, options={"target_class": "Blinds"})  # a path through a node the lattice calls free but the drone hits
    oracle = GoalOracle()
    oracle.attach(env)
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(oracle.act(obs))
        done = term or trunc
    assert info["success"] and info["collisions"] == 0 and oracle._blocked  # it re-planned around that node instead of pushing
    env.close()


def test_imitation_fit_trains_every_step_of_episodes_of_different_lengths():
    from agents import imitate
    from agents.networks import obs_keys
    from agents.registry import make_net
    from agents.train import TrainConfig

    cfg = TrainConfig(policy="e").net_config()
    net, keys = make_net(cfg), obs_keys(cfg)

    def episode(f_dist: np.ndarray) -> dict:
        n = len(f_dist)
        label = np.where(f_dist < 0.5, TURN_LEFT, FORWARD)
        return {"rgb": np.zeros((n, 64, 64, 3), np.uint8), "f_roi": np.zeros((n, 4), np.float32),
                "f_dist": np.repeat(f_dist[:, None], 30, axis=1).astype(np.float32), "label": label,
                "prev_action": np.r_[5, label[:-1]], "reward": np.zeros(n, np.float32)}

    short = episode(np.full(3, 0.2))
    long = episode(np.r_[np.full(3, 0.2), np.full(27, 0.9)])  # its FORWARD steps lie past the short one's end
    torch.manual_seed(0)
    imitate.fit(net, [short, long], keys, epochs=15, batch=2, lr=1e-3, gamma=0.99, value_coef=0.5, rng=np.random.default_rng(0))
    net.eval()
    with torch.no_grad():
        state, hits = net.initial_state(), 0
        for t in range(30):
            obs = {k: torch.from_numpy(long[k][t : t + 1]) for k in keys}
            logits, _, state = net(obs, torch.tensor([long["prev_action"][t]]), state)
            hits += int(logits.argmax(1).item() == long["label"][t])
    assert hits >= 27  # a batch is not cut to its shortest episode


def test_imitation_of_the_goal_oracle_writes_an_aion_g_checkpoint(tmp_path):
    cmd = [sys.executable, "-m", "agents.imitate", "--policy", "g", "--rounds", "2", "--episodes", "2", "--epochs", "1", "--out", str(tmp_path / "g")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    data = load_checkpoint(tmp_path / "g" / "checkpoint.pt")
    assert data["net"]["kind"] == "g" and data["imitation"]["teacher"] == "geodesic oracle"
    assert [x["round"] for x in data["imitation"]["rounds"]] == [0, 1] and "sr_flown" in data["imitation"]["rounds"][0]
    assert sorted(f.name for f in (tmp_path / "g" / "students").iterdir()) == ["round00.pt", "round01.pt"]  # every round's student
    assert "--policy g --init-from" in r.stdout
    r = subprocess.run([*cmd[:-2], "--teacher", "scripted", "--out", str(tmp_path / "bad")], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "cannot teach --policy g" in r.stderr


@pytest.mark.slow  # ~40 s on 2 cores: make test-all
def test_imitation_can_start_from_an_a3c_policy_and_says_so(tmp_path):
    from agents import imitate
    from agents.evaluate import label_of, load_policy

    # the goal seat's own task beside the rooms: episode 0 in a room, episode 1 in a house (2-8 m, in view)
    r = subprocess.run([sys.executable, "-m", "agents.imitate", "--policy", "g", "--student-from", "checkpoints/aion-g-dynamic.pt", "--rounds", "1",
                        "--episodes", "2", "--epochs", "1", "--goal-scenes", "mixed", "--start-geodesic-m", "2,8", "--start-in-view",
                        "--motion", "dynamic", "--episode-steps", "10", "--out", str(tmp_path / "g")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    data = load_checkpoint(tmp_path / "g" / "checkpoint.pt")
    shipped = load_checkpoint("checkpoints/aion-g-dynamic.pt")
    assert data["imitation"]["student_steps"] == shipped["steps"] and data["net"]["rgb_norm"] is False  # the network as it was trained
    assert label_of(load_policy(tmp_path / "g" / "checkpoint.pt")).startswith(f"AION-g + Done gate ({shipped['steps']:,} A3C + ")
    train = data["train"]  # the gate the student was trained under is kept, so it flies gated as before
    assert train["done_gate"] and train["goal_scenes"] == "mixed" and train["start_in_view"] and train["max_episode_steps"] == 10
    flown = imitate.load_round(tmp_path / "g" / "data" / "round00.npz")
    assert len(flown) == 2 and all(1 <= len(e["label"]) <= 10 for e in flown)
    assert "--goal-scenes mixed --done-gate" in r.stdout
    r = subprocess.run([sys.executable, "-m", "agents.imitate", "--policy", "g", "--init-from", str(tmp_path / "g" / "checkpoint.pt"), "--rounds", "1",
                        "--episodes", "1", "--epochs", "1", "--goal-scenes", "houses", "--start-geodesic-m", "2,8", "--start-in-view",
                        "--motion", "dynamic", "--episode-steps", "5", "--out", str(tmp_path / "g")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]  # continued without restating the ancestor's network or gate
    more = load_checkpoint(tmp_path / "g" / "checkpoint.pt")
    assert more["train"]["done_gate"] and more["net"]["rgb_norm"] is False and [x["round"] for x in more["imitation"]["rounds"]] == [0, 1]
    r = subprocess.run([sys.executable, "-m", "agents.imitate", "--policy", "g", "--student-from", "checkpoints/aion-e.pt", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "aion-e network, not aion-g" in r.stderr


def test_done_gate_masks_done_until_the_detected_box_is_centred(tmp_path):
    """With the gate, a policy whose net prefers Done flies its next-best action while the detected
    target box is absent or off-centre, and says Done once it is centred; without it, Done at once."""
    from agents.aion_policy import AionPolicy, box_centred
    from agents.evaluate import label_of, model_key
    from sim.drone import DONE

    def box(cx: float, cy: float, area: float = 0.01) -> np.ndarray:
        return np.array([cx, cy, 0.1, 0.1, area, 1.5], np.float32)

    assert box_centred(box(0.5, 0.5)) and box_centred(box(0.1, 0.9))
    assert not box_centred(box(0.05, 0.5)) and not box_centred(box(0.5, 0.95)) and not box_centred(box(0.5, 0.5, area=0.0))

    class PrefersDone(torch.nn.Module):
        """Stands in for the trained net: Done first, Forward second."""

        def forward(self, obs, prev, state):  # noqa: ANN001, ANN201
            logits = torch.zeros(1, 6)
            logits[0, DONE], logits[0, FORWARD] = 2.0, 1.0
            return logits, torch.zeros(1, 1), state

    ckpt = gate_copy(tmp_path / "plain.pt", gate=False)
    gated, plain = AionPolicy(ckpt, done_gate=True), AionPolicy(ckpt)
    assert AionPolicy(gate_copy(tmp_path / "gate.pt", gate=True)).done_gate and not AionPolicy(tmp_path / "gate.pt", no_done=True).done_gate
    for p in (gated, plain):
        p.net = PrefersDone()
    rest = {k: np.zeros(1, np.float32) for k in gated.keys}  # the stand-in net reads none of them

    def obs(f_bbox: np.ndarray) -> dict[str, np.ndarray]:
        return rest | {"f_bbox": f_bbox}

    assert plain.act(obs(box(0.95, 0.5))) == DONE and gated.act(obs(box(0.95, 0.5))) == FORWARD
    assert gated.act(obs(box(0.5, 0.5, area=0.0))) == FORWARD
    assert gated.act(obs(box(0.5, 0.5))) == DONE
    assert " + Done gate (" in label_of(gated) and model_key({"model": label_of(gated), "split": "18/4"}) != model_key({"model": label_of(plain), "split": "18/4"})


def test_range_stop_says_done_once_the_centred_detection_is_near(tmp_path):
    """With the range stop, a policy whose net never says Done does so at the first frame where the
    detected box is centred and its range within the threshold; not before, not off-centre, and never
    when the stop is off. Its rows are named apart, and it refuses an observation without the range."""
    from agents.aion_policy import RANGE_STOP_M, AionPolicy, in_range
    from agents.evaluate import STOP, label_of, table2_summary
    from sim.drone import DONE
    from sim.navgrid import SUCCESS_DIST_M

    class PrefersForward(torch.nn.Module):
        def forward(self, obs, prev, state):  # noqa: ANN001, ANN201
            logits = torch.zeros(1, 6)
            logits[0, FORWARD] = 2.0
            return logits, torch.zeros(1, 1), state

    ckpt = gate_copy(tmp_path / "g.pt", gate=True)
    stop, plain = AionPolicy(ckpt, range_stop_m=RANGE_STOP_M), AionPolicy(ckpt)
    assert 0 < RANGE_STOP_M < SUCCESS_DIST_M and not AionPolicy(ckpt, range_stop_m=1.2, no_done=True).range_stop_m
    for p in (stop, plain):
        p.net = PrefersForward()
    rest = {k: np.zeros(1, np.float32) for k in stop.keys}

    def obs(cx: float, range_m: float) -> dict[str, np.ndarray]:
        return rest | {"f_bbox": np.array([cx, 0.5, 0.1, 0.1, 0.01, 1.2], np.float32), "target_range_m": np.array([range_m], np.float32)}

    assert [stop.act(obs(0.5, r)) for r in (3.0, 1.5, RANGE_STOP_M + 0.05)] == [FORWARD] * 3
    assert stop.act(obs(0.95, 0.8)) == FORWARD and stop.act(obs(0.5, -1.0)) == FORWARD  # off-centre; no range measured
    assert stop.act(obs(0.5, 1.0)) == DONE and plain.act(obs(0.5, 1.0)) == FORWARD
    assert in_range(obs(0.5, RANGE_STOP_M - 0.01), RANGE_STOP_M) and not in_range(obs(0.5, 1.0) | {"f_bbox": np.zeros(6, np.float32)}, 2.0)
    with pytest.raises(ValueError, match="target_range_m"):
        stop.act(rest | {"f_bbox": obs(0.5, 1.0)["f_bbox"]})
    with pytest.raises(ValueError, match="range_stop_m=-1"):
        AionPolicy(ckpt, range_stop_m=-1.0)
    assert label_of(stop).startswith("AION-g + Done gate + range stop (") and STOP not in label_of(plain)

    def row(model: str, sr: float) -> dict:
        return {"model": model, "split": "18/4", "seen_sr": sr, "seen_spl": 60.0, "seen_cr": 2.0, "unseen_sr": sr, "unseen_spl": 1.0, "unseen_cr": 4.0}

    s = table2_summary([row("AION-g + Done gate (10 steps)", 90.0), row("AION-g + Done gate + range stop (10 steps)", 93.0)])
    assert (s["g_sr_seen"], s["gs_sr_seen"], s["gs_spl_seen"], s["gs_cr"]) == (90.0, 93.0, 60.0, 3.0)
    s = table2_summary([row("AION-g + Done gate + learned perception (10 steps)", 50.0),
                        row("AION-g fine-tuned on learned perception + Done gate + learned perception (20 steps)", 70.0)])
    assert (s["learned_g_sr_seen"], s["learned_tuned_g_sr_seen"], s["learned_tuned_g_sr_unseen"]) == (50.0, 70.0, 70.0) and "g_sr_seen" not in s


def test_a_gate_trained_checkpoint_takes_the_place_of_its_ungated_row():
    """A checkpoint trained with the gate always flies gated: its '+ Done gate' row replaces the old ungated
    row under its name (and the old gated one) in place, and the eval line then reads it; an ungated row,
    where there is one, stays the eval line's, whatever the order."""
    from agents.evaluate import gate_replaces, merge_rows, table2_summary

    def row(model: str, split: str, sr: float) -> dict:
        return {"model": model, "split": split, "seen_sr": sr, "seen_spl": 1.0, "seen_cr": 2.0, "unseen_sr": sr, "unseen_spl": 1.0, "unseen_cr": 4.0}

    old = [row("AION-g (374,135 steps)", "18/4", 68.5), row("AION-g + Done gate (374,135 steps)", "18/4", 79.3),
           row("AION-g (242,453 steps)", "14/8", 69.7), row("MJO (w/ f_bbox) (374,216 steps)", "18/4", 59.3), row("scripted pilot (reference)", "18/4", 8.0)]
    assert table2_summary(old)["g_sr_seen"] == 68.5 and table2_summary(old[::-1])["g_sr_seen"] == 68.5
    new = [row("AION-g + Done gate (500,000 steps)", "18/4", 90.0)]
    merged = merge_rows(old, new, replaces=gate_replaces(new, gated_flag=False))
    assert [r["model"] for r in merged] == ["AION-g + Done gate (500,000 steps)", "AION-g (242,453 steps)", "MJO (w/ f_bbox) (374,216 steps)",
                                            "scripted pilot (reference)"]
    assert table2_summary(merged)["g_sr_seen"] == 90.0 and table2_summary(merged)["g_cr"] == 3.0 and table2_summary(merged)["mjo_sr_seen"] == 59.3
    kept = merge_rows(old, new, replaces=gate_replaces(new, gated_flag=True))  # --done-gate on an ungated checkpoint: its ungated row stays
    assert [r["model"] for r in kept][:2] == ["AION-g (374,135 steps)", "AION-g + Done gate (500,000 steps)"]


@pytest.mark.slow  # ~40 s on 2 cores: make test-all
def test_training_under_the_done_gate_masks_uncentred_dones(tmp_path):
    """The trainer's masked logits give Done no probability while the detected box is off-centre; an
    untrained policy, saying Done about every sixth step, then flies far longer episodes; and the
    checkpoint flies with the gate."""
    import csv

    from agents.aion_policy import AionPolicy, gated_logits
    from agents.train import TrainConfig
    from sim.drone import DONE

    logits = torch.zeros(1, 6)
    off, centred = np.array([0.95, 0.5, 0.1, 0.1, 0.01, 1.5], np.float32), np.array([0.5, 0.5, 0.1, 0.1, 0.01, 1.5], np.float32)
    assert torch.softmax(gated_logits(logits, off, True), 1)[0, DONE] < 1e-6
    assert torch.equal(gated_logits(logits, centred, True), logits) and torch.equal(gated_logits(logits, off, False), logits)

    def mean_length(*extra: str) -> float:
        out = tmp_path / ("gate" if extra else "plain")
        r = subprocess.run([sys.executable, "-m", "agents.train", "--policy", "g", "--workers", "1", "--rollout", "8", "--total-steps", "96",
                            "--checkpoint-every", "8", "--out", str(out), *extra], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        return float(list(csv.DictReader((out / "progress.csv").open()))[-1]["recent_len"])

    assert mean_length("--done-gate") > 2 * mean_length()  # measured: 50 against 6
    assert AionPolicy(tmp_path / "gate" / "checkpoint.pt").done_gate and not AionPolicy(tmp_path / "plain" / "checkpoint.pt").done_gate
    with pytest.raises(ValueError, match="done_gate"):
        TrainConfig(policy="e", done_gate=True)


def test_range_stop_replay_ends_each_flight_at_its_first_stop():
    """scripts/range_stop.py scores a threshold by cutting each recorded flight at the first step
    in range: success then is whether Done would have succeeded there, with the path and counts so far."""
    mod = script("range_stop")

    def step(range_m: float, ok: bool, path_m: float) -> dict:
        obs = {"f_bbox": np.array([0.5, 0.5, 0.1, 0.1, 0.01, 1.2], np.float32), "target_range_m": np.array([range_m], np.float32)}
        return {"obs": obs, "ok": ok, "path_m": path_m, "collisions": 1, "moves": int(path_m / 0.15)}

    flight = {"target_class": "Mug", "l": 0.3, "steps": [step(2.0, False, 0.0), step(1.3, True, 0.3), step(0.9, True, 0.6)],
              "end": (True, 0.9, 2, 6)}
    assert mod.replay([flight], None) == [("Mug", 0.3, True, 0.9, 2, 6)]
    assert mod.replay([flight], 1.4) == [("Mug", 0.3, True, 0.3, 1, 2)]
    assert mod.replay([flight], 1.0) == [("Mug", 0.3, True, 0.6, 1, 4)]
    assert mod.replay([flight], 0.5) == [("Mug", 0.3, True, 0.9, 2, 6)]  # never in range: as flown
    assert "100.0" in mod.figures(mod.replay([flight], 1.4))


def test_oracle_explorer_flies_the_dual_policys_objectnav_env():
    """scripts/dual_diagnose.py --e-checkpoint oracle: the privileged explorer plans on a coverage map that
    the ObjectNav env (six actions, Done judged) keeps too; its flight sees more of the house as it goes."""
    from agents.oracle import OracleExplorer
    from services.dual_eval import episode_list
    from sim.envs import EnvConfig

    mod = script("dual_diagnose")
    house, target, seed = episode_list(1, 0, ("house_11",))[0]
    env = mod.covered_env(EnvConfig(scene_ids=(house,), max_steps=30, motion="dynamic", geodesics=False))
    try:
        assert env.action_space.n == 6
        env.reset(seed=seed, options={"scene_id": house, "target_class": target})
        oracle = OracleExplorer()
        oracle.attach(env)
        oracle.reset()
        seen = [env.coverage.fcr()]
        for _ in range(30):
            _, _, term, trunc, _ = env.step(oracle.act({}))
            seen.append(env.coverage.fcr())
            if term or trunc:
                break
        assert seen[-1] > seen[0] + 0.2, seen  # share of the house's free floor seen (measured: 0.02 -> 0.41)
        assert all(b >= a for a, b in zip(seen, seen[1:], strict=False))
    finally:
        env.close()


def test_policy_spec_picks_greedy_or_sampled_and_names_a_bad_suffix():
    from agents.aion_policy import policy_from_spec

    assert policy_from_spec("checkpoints/aion-e.pt").greedy
    assert not policy_from_spec("checkpoints/aion-e.pt:sampled").greedy
    with pytest.raises(ValueError, match=r"aion-e.pt:greedy.*only 'sampled'"):
        policy_from_spec("checkpoints/aion-e.pt:greedy")


def test_forward_blocked_reads_the_body_corridor_from_the_scan():
    """A return dead ahead inside the reach blocks, one beyond it does not; a return at the scan's edge
    blocks only when it is within the corridor's half width of the path; an empty scan never blocks."""
    from agents.features import DIST_MAX_M, N_SECTORS, forward_blocked

    def scan(sector: int, range_m: float) -> np.ndarray:
        s = np.ones(N_SECTORS, np.float32)
        s[sector] = range_m / DIST_MAX_M
        return s

    assert not forward_blocked(np.ones(N_SECTORS, np.float32), 0.15, 0.8)
    assert forward_blocked(scan(15, 0.5), 0.15, 0.8) and not forward_blocked(scan(15, 1.0), 0.15, 0.8)
    assert forward_blocked(scan(0, 0.18), 0.15, 0.8) and forward_blocked(scan(N_SECTORS - 1, 0.18), 0.15, 0.8)  # 42 deg: 0.12 m aside
    assert not forward_blocked(scan(0, 0.5), 0.15, 0.8)  # 0.33 m aside: clear of the body
    assert not forward_blocked(scan(15, 0.5), 0.15, 0.0)  # reach 0: nothing is ahead within it


def test_forward_guard_flies_the_next_choice_when_forward_is_blocked(tmp_path):
    """With the guard a policy preferring Forward turns instead when the corridor is blocked, and flies on
    when it is clear; without it, it flies into the wall. The veto is counted and fed back as the previous
    action; rows are named apart and the eval line's eg_* keys come from the guarded row."""
    from agents.aion_policy import GUARD_AHEAD_M, AionPolicy
    from agents.evaluate import GUARD, label_of, table4_summary
    from tests.helpers import forward_then_left_net
    from tests.helpers import untrained_checkpoint as untrained

    ckpt = untrained(tmp_path / "e.pt", policy="e")
    guarded, plain = AionPolicy(ckpt, guard_m=GUARD_AHEAD_M), AionPolicy(ckpt)
    for p in (guarded, plain):
        p.net = forward_then_left_net()
    rest = {k: np.zeros(1, np.float32) for k in guarded.keys}
    wall, clear = np.full(30, 0.4 / 3.0, np.float32), np.ones(30, np.float32)
    assert guarded.act(rest | {"f_dist": wall}) == TURN_LEFT and int(guarded.prev.item()) == TURN_LEFT and guarded.guard_vetoes == 1
    assert guarded.act(rest | {"f_dist": clear}) == FORWARD and guarded.guard_vetoes == 1
    assert plain.act(rest | {"f_dist": wall}) == FORWARD
    with pytest.raises(ValueError, match="f_dist"):
        guarded.act({k: v for k, v in rest.items() if k != "f_dist"})
    with pytest.raises(ValueError, match="guard_m=-1"):
        AionPolicy(ckpt, guard_m=-1.0)
    assert GUARD in label_of(guarded) and GUARD not in label_of(plain)

    def row(model: str, house: str, fcr: float, cr: float) -> dict:
        return {"model": model, "house": house, "fcr": fcr, "cr": cr}

    s = table4_summary([row("AION-e (5 steps)", "A", 60.0, 2.0), row("AION-e (5 steps)", "B", 70.0, 1.0),
                        row(f"AION-e{GUARD} (5 steps)", "A", 55.0, 0.5), row(f"AION-e{GUARD} (5 steps)", "B", 65.0, 0.0)])
    assert s == {"e_fcr_min": 60.0, "e_cr_max": 2.0, "eg_fcr_min": 55.0, "eg_cr_max": 0.5}


def test_forward_guard_keeps_a_forward_flying_drone_off_the_walls_in_the_dynamic_mode(tmp_path):
    """In a real house in the dynamic mode (0.8 m/s references, velocity tracking that coasts), a policy that
    always prefers Forward hits walls; guarded by its own rendered f_dist it hits none and still flies forward."""
    from agents.aion_policy import GUARD_AHEAD_M, AionPolicy
    from agents.wrappers import AionFeatures
    from sim.envs import EnvConfig, ExplorationEnv
    from tests.helpers import forward_then_left_net
    from tests.helpers import untrained_checkpoint as untrained

    ckpt = untrained(tmp_path / "e.pt", policy="e")
    env = AionFeatures(ExplorationEnv(EnvConfig(scene_ids=("house_1",), max_steps=60, turn_deg=15.0, geodesics=False, motion="dynamic")))
    flown = {}
    for guard_m in (0.0, GUARD_AHEAD_M):
        pol = AionPolicy(ckpt, guard_m=guard_m)
        pol.net = forward_then_left_net()
        hits = forwards = 0
        for seed in (3, 4):
            obs, info = env.reset(seed=seed)
            pol.reset()
            done = False
            while not done:
                a = pol.act(obs)
                forwards += a == FORWARD
                obs, _, term, trunc, info = env.step(a)
                done = term or trunc
            hits += info["collisions"]
        flown[guard_m] = (hits, forwards, pol.guard_vetoes)
    env.close()
    (hits, _, _), (guarded_hits, guarded_forwards, vetoes) = flown[0.0], flown[GUARD_AHEAD_M]
    assert hits >= 3 and guarded_hits == 0 and vetoes > 0 and guarded_forwards >= 40, flown


class _ConstCritic(torch.nn.Module):
    """Two actions, uniform; the critic says 5.0 everywhere."""

    def forward(self, obs, prev_a, state):  # noqa: ANN001, ANN201
        return torch.zeros(len(prev_a), 2), torch.full((len(prev_a),), 5.0), state


class _ScriptedEnv:
    """Reward 1 a step; the episode ends after ``length`` steps, truncated or terminated."""

    def __init__(self, length: int, terminated: bool) -> None:
        self.length, self.terminated, self.t = length, terminated, 0

    def reset(self, seed=None):  # noqa: ANN001, ANN201
        self.t = 0
        return {"x": np.zeros(1, np.float32)}, {}

    def step(self, action):  # noqa: ANN001, ANN201
        self.t += 1
        end = self.t >= self.length
        return {"x": np.zeros(1, np.float32)}, 1.0, end and self.terminated, end and not self.terminated, {"success": False}


def _group(*envs):  # noqa: ANN002, ANN202
    from agents.rollout import EnvGroup

    return EnvGroup(list(envs), ("x",), 2, (torch.zeros(len(envs), 1), torch.zeros(len(envs), 1)), list(range(len(envs))))


def _value_targets(batch, gamma):  # noqa: ANN001, ANN202
    """d loss / d value at value 0 is -value_coef * R: the value target of every step, read off the gradient."""
    from agents.rollout import a3c_loss

    batch.value = torch.zeros_like(batch.reward, requires_grad=True)
    batch.logp = torch.zeros_like(batch.reward)
    a3c_loss(batch, gamma, 1.0, 0.0, 1.0).backward()
    return -batch.value.grad


@pytest.mark.parametrize("terminated", [False, True])
def test_a_step_limit_is_bootstrapped_from_the_critic_and_a_terminal_state_is_not(terminated):
    b = _group(_ScriptedEnv(2, terminated)).rollout(_ConstCritic(), 8)
    assert b.steps == 2 and len(b.episodes) == 1  # one env: the rollout stops at the episode's end
    end = 0.0 if terminated else 5.0
    assert b.end_value[-1].item() == end and b.cont[-1].item() == 0
    r1 = 1 + 0.5 * end  # hand-worked: R1 = 1 + gamma * bootstrap, R0 = 1 + gamma * R1
    assert _value_targets(b, 0.5)[:, 0].tolist() == pytest.approx([1 + 0.5 * r1, r1])


def test_a_rollout_cut_short_of_the_episode_end_is_bootstrapped():
    b = _group(_ScriptedEnv(10, True)).rollout(_ConstCritic(), 3)
    assert b.steps == 3 and not b.episodes and b.boot.tolist() == [5.0]
    assert _value_targets(b, 0.5)[:, 0].tolist() == pytest.approx([1 + 0.5 * (1 + 0.5 * (1 + 0.5 * 5)), 1 + 0.5 * (1 + 0.5 * 5), 1 + 0.5 * 5])


def test_batched_envs_run_on_across_episode_ends_and_returns_never_cross_them():
    b = _group(_ScriptedEnv(2, True), _ScriptedEnv(3, False)).rollout(_ConstCritic(), 4)
    assert b.steps == 8 and len(b.episodes) == 3  # env 0 ended twice, env 1 once (cut at its step limit)
    assert b.cont[:, 0].tolist() == [1, 0, 1, 0] and b.cont[:, 1].tolist() == [1, 1, 0, 1]
    v = _value_targets(b, 0.5)
    assert v[:, 0].tolist() == pytest.approx([1.5, 1.0, 1.5, 1.0])  # terminal: nothing after the end
    assert v[:, 1].tolist() == pytest.approx([1 + 0.5 * (1 + 0.5 * 3.5), 1 + 0.5 * 3.5, 3.5, 3.5])  # cut: 1 + 0.5 * 5, then boot
