"""Perception from pixels: frames without ground truth, the learned detector's backend, its training targets
and the detector metrics."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.detector import DetectorMeta, LearnedPerception, OpenVocabNet, load_detector, save_detector
from agents.eval_perception import average_precision
from agents.perception_data import FrameSet, render_frames, trainable_classes
from agents.train_perception import Targets, _augment, box_iou, losses
from sim import catalog


@pytest.fixture(scope="module")
def tiny_detector(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained detector, saved as train_perception saves one: enough to exercise every seam."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("det") / "detector.pt"
    return save_detector(path, OpenVocabNet(), DetectorMeta("18/4", list(trainable_classes("18/4")), threshold=0.0))


@pytest.fixture(scope="module")
def frames() -> FrameSet:
    return render_frames(("kitchen_2", "living_room_3"), 6, seed=0, progress=False)


def test_frame_without_ground_truth_round_trips_and_half_ground_truth_is_refused():
    from aion_msgs import CameraIntrinsics, Header, MessageError, RgbdFrame

    def frame(**kw):
        return RgbdFrame(header=Header(seq=0, stamp_ns=1, source="cam"), episode_id=1, rgb=np.zeros((8, 8, 3), np.uint8),
                         depth_m=np.ones((8, 8), np.float32), intrinsics=CameraIntrinsics(4.0, 4.0, 4.0, 4.0, 8, 8),
                         camera_pitch_rad=0.5, altitude_m=1.0, target_class="Mug", **kw)

    f = frame()
    back = RgbdFrame.from_bytes(f.to_bytes())
    assert back.instance_seg is None and back.instance_classes is None and back.gt_pose is None and not back.has_ground_truth
    assert frame(instance_seg=np.full((8, 8), -1, np.int32), instance_classes={}).has_ground_truth
    with pytest.raises(MessageError, match="instance_classes"):
        frame(instance_seg=np.full((8, 8), -1, np.int32))
    with pytest.raises(MessageError, match="RgbdFrame.instance_seg"):
        frame(instance_seg=np.full((4, 8), -1, np.int32), instance_classes={})


def test_empty_image_is_refused_at_parse_time():
    from aion_msgs import CameraIntrinsics, Header, MessageError, RgbdFrame

    with pytest.raises(MessageError, match=r"RgbdFrame\.(rgb|intrinsics)"):
        RgbdFrame(header=Header(seq=0, stamp_ns=1, source="cam"), episode_id=1, rgb=np.zeros((0, 8, 3), np.uint8),
                  depth_m=np.ones((0, 8), np.float32), intrinsics=CameraIntrinsics(4.0, 4.0, 4.0, 4.0, 8, 1),
                  camera_pitch_rad=0.5, altitude_m=1.0, target_class="Mug")


def test_learned_backend_loads_weights_only_and_answers_from_pixels_alone(tiny_detector: Path, frames: FrameSet):
    from agents.features import DepthGeometry
    from agents.perception import FeatureExtractor, make_backend

    backend = make_backend("learned", weights=tiny_detector)
    assert isinstance(backend, LearnedPerception) and backend.meta.split == "18/4"
    ex = FeatureExtractor(DepthGeometry(128, 128, 64.0, 64.0, 64.0, 64.0, math.radians(30)), backend, objects=True)
    ex.reset("Toaster", seed=0)
    out = ex(frames.rgb[0], frames.depth_m[0].astype(np.float32), None, 1.2)  # no class map at all
    assert out["f_semantic"].shape == (9,) and np.all(np.abs(out["f_semantic"]) <= 1.0 + 1e-5)
    assert out["f_objects"].shape == (len(catalog.CLASS_NAMES), 4)
    assert out["detected"][0] in (0.0, 1.0) and out["f_bbox"].shape == (6,)
    # threshold 0 on an untrained net: the best candidate is taken, inside the image
    box = backend.detect_target(frames.rgb[1], None, "Mug")
    assert box is not None and 0 <= box[0] < box[2] <= 128 and 0 <= box[1] < box[3] <= 128


def test_sim_backend_names_what_a_frame_without_masks_lacks():
    from agents.perception import SimPerception

    with pytest.raises(ValueError, match="--backend learned"):
        SimPerception().detect_target(np.zeros((8, 8, 3), np.uint8), None, "Mug")


def test_missing_weights_and_unknown_backend_are_clear_errors(tmp_path: Path):
    from agents.perception import make_backend
    from services.perception import PerceptionConfig

    with pytest.raises(FileNotFoundError, match="no-such.pt"):
        load_detector(tmp_path / "no-such.pt")
    with pytest.raises(ValueError, match=r"weights='.*nope.pt': no such file"):
        PerceptionConfig(backend="learned", weights=str(tmp_path / "nope.pt"))
    with pytest.raises(ValueError, match="unknown; valid: \\['clip', 'dinov2', 'learned', 'owlvit', 'sim', 'yolo'\\]"):
        make_backend("yolo-world")
    with pytest.raises(ValueError, match="backend 'yolo-world' unknown"):
        PerceptionConfig(backend="yolo-world")
    with pytest.raises(ValueError, match="backend='yolo' needs --weights"):
        PerceptionConfig(backend="yolo")
    with pytest.raises(ValueError, match="backend='clip' needs --weights"):
        PerceptionConfig(backend="clip")
    with pytest.raises(ValueError, match="is for --backend learned/owlvit/clip/dinov2/yolo, not 'sim'"):
        PerceptionConfig(backend="sim", weights=str(tmp_path))


def test_targets_leave_unseen_classes_unlabelled_and_flip_with_the_image(frames: FrameSet):
    tg = Targets(frames, "18/4")
    unseen = {catalog.CLASS_INDEX[c] for c in catalog.split_classes("18/4", "unseen")}
    seen_boxes = [b for b in frames.boxes if int(b[1]) not in unseen]
    assert len(seen_boxes) and (tg.cls >= 0).sum() > 0
    assert "Toaster" not in tg.vocab and "Mug" in tg.vocab
    for f, _c, x0, y0, x1, y1, _ in seen_boxes:  # every labelled centre peaks at 1
        gx, gy = min(int((x0 + x1) / 16), 15), min(int((y0 + y1) / 16), 15)
        assert tg.heat[int(f), gy, gx] == pytest.approx(1.0)
    # the histogram of a cell counts its 64 pixels; patches count all pixels
    assert np.all(tg.cell_hist.sum(-1) == 64) and np.all(tg.patch_hist.sum((-1, -2)) == 128 * 128)
    # a centre on a cell edge (x0 + x1 a multiple of 16) lands in the cell to its right both ways: leave those out
    off_edge = FrameSet(frames.rgb, frames.depth_m, frames.semantic, frames.altitude_m,
                        frames.boxes[((frames.boxes[:, 2] + frames.boxes[:, 4]) % 16) != 0], frames.scene_ids)
    frames, tg = off_edge, Targets(off_edge, "18/4")
    t = {"heat": torch.from_numpy(tg.heat), "box": torch.from_numpy(tg.box), "cls": torch.from_numpy(tg.cls),
         "cell_hist": torch.from_numpy(tg.cell_hist), "patch_hist": torch.from_numpy(tg.patch_hist)}
    x = torch.from_numpy(frames.rgb).permute(0, 3, 1, 2).float() / 255
    mirrored = FrameSet(frames.rgb[:, :, ::-1].copy(), frames.depth_m[:, :, ::-1].copy(), frames.semantic[:, :, ::-1].copy(), frames.altitude_m,
                        np.column_stack([frames.boxes[:, :2], 128 - frames.boxes[:, 4], frames.boxes[:, 3], 128 - frames.boxes[:, 2], frames.boxes[:, 5:]]),
                        frames.scene_ids)
    tm = Targets(mirrored, "18/4")
    xf, tf = _augment(x.clone(), t, torch.Generator().manual_seed(3))
    n_flipped = 0
    for i in range(len(x)):
        same = {k: np.array_equal(tf[k][i].numpy(), t[k][i].numpy()) for k in ("heat", "patch_hist")}
        if all(same.values()):
            continue
        n_flipped += 1
        assert np.allclose(tf["heat"][i].numpy(), tm.heat[i], atol=1e-5)
        # the 3x3 patches split 128 px as 43/43/42 (agents.perception), so a mirror moves one pixel column per edge
        assert np.abs(tf["patch_hist"][i].numpy().astype(int) - tm.patch_hist[i]).sum() <= 2 * 2 * 128
        assert np.array_equal(tf["cell_hist"][i].numpy(), tm.cell_hist[i])
        pos = tm.cls[i] >= 0
        assert np.array_equal(tf["cls"][i].numpy(), tm.cls[i])
        assert np.allclose(tf["box"][i].numpy()[:, pos], tm.box[i][:, pos], atol=1e-4)
    assert n_flipped, "half the batch is flipped"


def test_losses_are_finite_and_fall_when_the_net_fits_one_batch(frames: FrameSet):
    from agents.text import STRUCTURE_NAME, TextEncoder

    torch.manual_seed(0)
    frames = FrameSet(frames.rgb[:3], frames.depth_m[:3], frames.semantic[:3], frames.altitude_m[:3], frames.boxes[frames.boxes[:, 0] < 3],
                      frames.scene_ids[:3])
    tg = Targets(frames, "18/4")
    t = {"heat": torch.from_numpy(tg.heat), "box": torch.from_numpy(tg.box), "cls": torch.from_numpy(tg.cls),
         "cell_hist": torch.from_numpy(tg.cell_hist), "patch_hist": torch.from_numpy(tg.patch_hist)}
    text = torch.nn.functional.normalize(torch.from_numpy(TextEncoder().matrix([*tg.vocab, STRUCTURE_NAME])), dim=-1)
    x = torch.from_numpy(frames.rgb).permute(0, 3, 1, 2).float() / 255
    net = OpenVocabNet()
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    first = None
    for _ in range(15):
        parts = losses(net(x), t, text)
        total = sum(parts.values())
        assert all(torch.isfinite(v) for v in parts.values())
        first = float(total.detach()) if first is None else first
        opt.zero_grad()
        total.backward()
        opt.step()
    assert float(total.detach()) < 0.7 * first


def test_average_precision_and_iou_by_hand():
    # detections 0.9 hit, 0.8 miss, 0.7 hit; 2 boxes: precision 1 up to recall 0.5, 2/3 up to 1.0
    assert average_precision(np.array([0.9, 0.8, 0.7]), np.array([True, False, True]), 2) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert average_precision(np.array([0.9]), np.array([False]), 1) == 0.0
    assert math.isnan(average_precision(np.zeros(0), np.zeros(0, bool), 0))
    iou = box_iou(np.array([[0, 0, 10, 10.0]]), np.array([[5, 0, 15, 10.0], [20, 20, 30, 30.0]]))
    assert iou[0, 0] == pytest.approx(50 / 150) and iou[0, 1] == 0.0


def _frame(node, rgb, depth, seq: int, **gt):  # noqa: ANN001, ANN202
    from aion_msgs import CameraIntrinsics, Header, RgbdFrame

    h, w = depth.shape
    return RgbdFrame(header=Header(seq=seq, stamp_ns=node.now_ns(), source="cam-1"), episode_id=1, rgb=rgb, depth_m=depth,
                     intrinsics=CameraIntrinsics(64.0, 64.0, w / 2, h / 2, w, h), camera_pitch_rad=math.radians(30), altitude_m=1.2,
                     target_class="Toaster", **gt)


def _step_until(svc, timeout_s: float = 5.0):  # noqa: ANN001, ANN202
    t0 = time.monotonic()
    while (out := svc.step()) is None and time.monotonic() - t0 < timeout_s:
        time.sleep(0.005)
    return out


def test_perception_service_runs_on_frames_without_ground_truth(tiny_detector: Path, frames: FrameSet):
    """--backend learned: frames with RGB, depth, intrinsics and altitude alone give Features; a frame carrying
    ground truth is counted (the stack asserts none); NaN depth is read as invalid; the sim backend counts and drops
    a frame without masks; a frame whose depth is not its RGB's size never reaches the service (decode error, counted)."""
    from aion_msgs import keys as K
    from services.common import Node, free_port
    from services.perception import PerceptionConfig, PerceptionService

    depth = frames.depth_m[0].astype(np.float32)
    cfg = PerceptionConfig(backend="learned", weights=str(tiny_detector), connect="", listen=f"tcp/127.0.0.1:{free_port()}", ns="pixtest")
    with Node("perception", cfg) as node:
        svc = PerceptionService(cfg, node)
        node.publish(K.frames(cfg.ns), _frame(node, frames.rgb[0], depth, 0), large=True)
        out = _step_until(svc)
        assert out is not None and out.f_semantic.shape == (9,) and out.target_class == "Toaster"
        assert node.counters["frames_with_ground_truth"] == 0
        nan_depth = depth.copy()
        nan_depth[:, :64] = np.nan
        node.publish(K.frames(cfg.ns), _frame(node, frames.rgb[1], nan_depth, 1), large=True)
        out = _step_until(svc)
        assert out is not None and np.all(np.isfinite(out.f_dist))
        gt = {"instance_seg": np.full(depth.shape, -1, np.int32), "instance_classes": {}}
        node.publish(K.frames(cfg.ns), _frame(node, frames.rgb[2], depth, 2, **gt), large=True)
        assert _step_until(svc) is not None and node.counters["frames_with_ground_truth"] == 1
        # a malformed frame (as bytes: the constructor would refuse it) is counted as a decode error
        import msgpack

        from aion_msgs.codec import TYPE_KEY

        wire = _frame(node, frames.rgb[3], depth, 3)._to_wire()
        wire["depth_m"] = _frame(node, frames.rgb[3][:64], depth[:64], 3)._to_wire()["depth_m"]
        wire[TYPE_KEY] = "RgbdFrame"
        node.session.put(K.frames(cfg.ns), msgpack.packb(wire, use_bin_type=True))
        t0 = time.monotonic()
        while not any(k.startswith("decode_errors/") for k in node.counters) and time.monotonic() - t0 < 5:
            svc.step()
            time.sleep(0.005)
        assert any(k.startswith("decode_errors/") and v == 1 for k, v in node.counters.items())

    cfg = PerceptionConfig(backend="sim", connect="", listen=f"tcp/127.0.0.1:{free_port()}", ns="pixtest2")
    with Node("perception", cfg) as node:
        svc = PerceptionService(cfg, node)
        node.publish(K.frames(cfg.ns), _frame(node, frames.rgb[0], depth, 0), large=True)
        assert _step_until(svc, 1.0) is None and node.counters["frames_without_ground_truth"] == 1


def _tiny_hf(kind: str, folder: Path) -> Path:
    """A tiny randomly initialised CLIP or OWL-ViT with a character-level CLIP tokenizer, saved as a real one is."""
    import json
    import string

    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer, OwlViTConfig, OwlViTForObjectDetection

    chars = [*string.ascii_lowercase, *string.digits, ".", ",", "-", "'"]
    vocab = {c: i for i, c in enumerate(chars)} | {c + "</w>": len(chars) + i for i, c in enumerate(chars)}
    vocab |= {"<|startoftext|>": len(vocab), "<|endoftext|>": len(vocab) + 1}
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt")).save_pretrained(folder)
    torch.manual_seed(0)
    text = {"vocab_size": len(vocab), "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2,
            "max_position_embeddings": 16, "bos_token_id": len(vocab) - 2, "eos_token_id": len(vocab) - 1, "pad_token_id": len(vocab) - 1}
    vision = {"image_size": 32, "patch_size": 8, "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2}
    model = (CLIPModel(CLIPConfig(text_config=text, vision_config=vision, projection_dim=16)) if kind == "clip"
             else OwlViTForObjectDetection(OwlViTConfig(text_config=text, vision_config=vision, projection_dim=32)))
    model.save_pretrained(folder)
    return folder


@pytest.mark.parametrize("kind", ["owlvit", "clip"])
def test_pretrained_backends_load_a_saved_folder_and_answer_from_pixels(kind: str, tmp_path: Path, frames: FrameSet):
    """The seams for real weights: a folder save_pretrained wrote loads through the backend interface and gives
    every feature from pixels alone; a folder without config.json is a one-line error."""
    from agents.features import DepthGeometry
    from agents.perception import FeatureExtractor, make_backend

    backend = make_backend(kind, weights=_tiny_hf(kind, tmp_path / kind), threshold=0.0)
    ex = FeatureExtractor(DepthGeometry(128, 128, 64.0, 64.0, 64.0, 64.0, math.radians(30)), backend, objects=True)
    ex.reset("Toaster", seed=0)
    out = ex(frames.rgb[0], frames.depth_m[0].astype(np.float32), None, 1.2)
    assert out["f_semantic"].shape == (9,) and np.all(np.abs(out["f_semantic"]) <= 1.0 + 1e-5) and np.ptp(out["f_semantic"]) > 0
    assert out["f_objects"].shape == (len(catalog.CLASS_NAMES), 4) and out["f_objects"][:, 0].any()  # threshold 0: every class
    box = backend.detect_target(frames.rgb[0], None, "Toaster")  # a random OWL-ViT may draw empty boxes, which are no detection
    assert (box is None and kind == "owlvit") or (box is not None and 0 <= box[0] < box[2] <= 128 and 0 <= box[1] < box[3] <= 128)
    again = ex(frames.rgb[0].copy(), frames.depth_m[0].astype(np.float32), None, 1.2)
    assert np.allclose(again["f_semantic"], out["f_semantic"]) and np.allclose(again["f_bbox"], out["f_bbox"])
    with pytest.raises(FileNotFoundError, match="config.json"):
        make_backend(kind, weights=tmp_path)
    with pytest.raises(ValueError, match="needs --weights"):
        make_backend(kind)


def test_dinov2_heads_train_on_a_frozen_backbone_and_answer_from_pixels(tmp_path: Path, frames: FrameSet):
    """The DINOv2 seam: heads trained on rendered frames over a saved (tiny) DINOv2, which neither trains nor
    goes into the heads' file; the dinov2 backend then gives every feature from pixels alone."""
    from transformers import Dinov2Config, Dinov2Model

    from agents.detector import load_detector
    from agents.features import DepthGeometry
    from agents.perception import FeatureExtractor, make_backend
    from agents.pretrained import dinov2_head_path
    from agents.train_perception import train

    folder = tmp_path / "dinov2"
    torch.manual_seed(0)
    Dinov2Model(Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, patch_size=14,
                             image_size=224)).save_pretrained(folder)
    with pytest.raises(FileNotFoundError, match="agents.train_perception --split 18/4 --backbone"):
        make_backend("dinov2", weights=folder, split="18/4")
    before = {k: v.clone() for k, v in Dinov2Model.from_pretrained(folder).state_dict().items()}
    head = train("18/4", 1, 12, 6, 1e-3, tmp_path, tmp_path / "run", dinov2_head_path(folder, "18/4"),
                 sets={"train-rooms": frames, "train-houses": frames, "val-houses": frames}, backbone=str(folder))
    saved = torch.load(head, map_location="cpu", weights_only=True)["weights"]
    assert "proj.0.weight" in saved and "heat.2.bias" in saved and not any("embeddings" in k or "encoder" in k for k in saved)
    after = Dinov2Model.from_pretrained(folder).state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    backend = make_backend("dinov2", weights=folder, split="18/4")
    trained = backend.net._backbone[0].state_dict()
    assert all(torch.equal(before[k], trained[k]) for k in before)  # training left the backbone as loaded
    backend.threshold = 0.0
    ex = FeatureExtractor(DepthGeometry(128, 128, 64.0, 64.0, 64.0, 64.0, math.radians(30)), backend, objects=True)
    ex.reset("Toaster", seed=0)
    out = ex(frames.rgb[0], frames.depth_m[0].astype(np.float32), None, 1.2)
    assert out["f_semantic"].shape == (9,) and np.all(np.abs(out["f_semantic"]) <= 1.0 + 1e-5) and np.ptp(out["f_semantic"]) > 0
    assert out["f_objects"].shape == (len(catalog.CLASS_NAMES), 4)
    with pytest.raises(ValueError, match="--backend dinov2"):
        load_detector(head)


def _tiny_yolo_onnx(path: Path, names: dict[int, str] | None, side: int = 64) -> Path:
    """A YOLO-shaped ONNX file as Ultralytics exports one: input 'images' 1x3xSxS, output 'output0'
    1 x (4 + classes) x candidates (cx, cy, w, h in input pixels, then class scores), 'names' in the
    metadata. Its output is fixed: a laptop at (32, 16) 16x8 px scored 0.9 and a tv at (16, 48) 8x8 px, 0.6."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    pred = np.zeros((1, 7, 5), np.float32)
    pred[0, :4, 0], pred[0, 5, 0] = (32, 16, 16, 8), 0.9
    pred[0, :4, 1], pred[0, 6, 1] = (16, 48, 8, 8), 0.6
    nodes = [helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0), helper.make_node("Mul", ["m", "zero"], ["z"]),
             helper.make_node("Add", ["pred", "z"], ["output0"])]  # the output depends on the input, as a real model's does
    graph = helper.make_graph(nodes, "tiny_yolo", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, side, side])],
                              [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 7, 5])],
                              [numpy_helper.from_array(pred, "pred"), numpy_helper.from_array(np.zeros((), np.float32), "zero")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if names is not None:
        helper.set_model_props(model, {"names": repr(names), "imgsz": f"[{side}, {side}]"})
    onnx.save(model, path)
    return path


def test_yolo_backend_reads_an_ultralytics_onnx_export_and_answers_by_class_name(tmp_path: Path):
    """The YOLO seam: boxes come back in frame pixels through the letterbox, a queried name is answered by
    the nearest YOLO class name (Television -> tv) or not at all (no class near ToiletPaper), and
    f_semantic peaks in the patch the target's box covers."""
    from agents.features import DepthGeometry
    from agents.perception import FeatureExtractor, make_backend
    from agents.text import TextEncoder

    path = _tiny_yolo_onnx(tmp_path / "yolo.onnx", {0: "toaster", 1: "laptop", 2: "tv"})
    yolo = make_backend("yolo", weights=path)
    square = np.zeros((128, 128, 3), np.uint8)
    assert np.allclose(yolo.detect_target(square, None, "Laptop"), [48, 24, 80, 40])
    assert np.allclose(yolo.detect_target(square, None, "Television"), [24, 88, 40, 104])
    assert yolo.detect_target(square, None, "Toaster") is None and yolo.detect_target(square, None, "ToiletPaper") is None
    wide = np.zeros((96, 128, 3), np.uint8)  # letterboxed: 8 px of grey above and below the 64 x 48 image
    assert np.allclose(yolo.detect_target(wide, None, "Laptop"), [48, 8, 80, 24])
    sim = yolo.patch_similarity(square, None, TextEncoder()("Laptop"))
    assert sim.shape == (9,) and int(sim.argmax()) == 1 and np.all(np.abs(sim) <= 1 + 1e-5)
    objects = yolo.detect_objects(square, None)
    found = {catalog.CLASS_NAMES[i] for i in np.flatnonzero(objects[:, 0])}
    assert found == {"Laptop", "Television"}
    ex = FeatureExtractor(DepthGeometry(128, 128, 64.0, 64.0, 64.0, 64.0, math.radians(30)), yolo, objects=True)
    ex.reset("Laptop", seed=0)
    out = ex(square, np.full((128, 128), 2.0, np.float32), None, 1.2)
    assert out["f_bbox"][0] > 0 and int(out["f_semantic"].argmax()) == 1
    with pytest.raises(ValueError, match="names"):
        make_backend("yolo", weights=_tiny_yolo_onnx(tmp_path / "bare.onnx", None))
    with pytest.raises(FileNotFoundError, match="onnx"):
        make_backend("yolo", weights=tmp_path / "yolov8n.pt")
    with pytest.raises(ValueError, match="needs --weights"):
        make_backend("yolo")
