import math

import numpy as np
import pytest

from agents.features import DIST_MAX_M, NO_RANGE_M, f_dist, f_roi, target_range_m
from agents.perception import DetectorNoise, FeatureExtractor, SimPerception
from agents.text import TextEncoder
from agents.wrappers import geometry_of
from sim.world import CameraConfig, World
from tests.helpers import box_object, empty_room

CAM = CameraConfig()
GEO = geometry_of(CAM)


def _render(spec, pos, yaw):
    w = World(spec, CAM)
    try:
        return w.render(np.array(pos, float), yaw), w
    finally:
        w.close()


def test_wall_at_known_distance_gives_expected_sectors():
    spec = empty_room(10.0, 4.0)
    d_wall = 2.0
    x = 10.0 - 0.05 - d_wall  # inner face of the +x wall is at 9.95
    (rgb, depth, inst), _ = _render(spec, (x, 2.0, 1.2), 0.0)
    fd = f_dist(GEO, depth, 1.2)
    half = GEO.hfov_rad / 2
    centres = -half + (np.arange(30) + 0.5) * (2 * half / 30)
    # the nearest point of each sector is at its edge closest to straight ahead
    edge = np.minimum(np.abs(centres - half / 30), np.abs(centres + half / 30))
    edge[14:16] = 0.0
    expected = np.minimum(d_wall / np.cos(edge), DIST_MAX_M) / DIST_MAX_M
    np.testing.assert_allclose(fd, expected, atol=0.02)
    assert fd[15] == pytest.approx(d_wall / 3, abs=0.01)


def test_open_space_fills_sectors_with_max():
    depth = np.full((CAM.height_px, CAM.width_px), np.nan, np.float32)
    np.testing.assert_array_equal(f_dist(GEO, depth, 1.0), np.ones(30, np.float32))
    depth = np.full((CAM.height_px, CAM.width_px), np.inf, np.float32)
    roi = f_roi(GEO, depth, 1.0)
    np.testing.assert_array_equal(roi, [-1, -1, -1, 1.0])


def test_obstacle_on_the_left_shows_in_left_sectors():
    spec = empty_room(10.0, 6.0, objects=(box_object(1, "Cabinet", (4.0, 3.9, 0.0), (0.6, 2.0, 0.6)),))
    (rgb, depth, inst), _ = _render(spec, (3.0, 3.0, 1.0), 0.0)
    fd = f_dist(GEO, depth, 1.0)
    # box centre is 1 m ahead and 0.9 m to the left: about 42 deg left -> first sectors
    assert fd[:8].min() < 0.5 and fd[22:].min() > 0.9


def test_roi_points_down_an_open_corridor():
    spec = empty_room(14.0, 1.6, ceiling=2.5)
    (rgb, depth, _), _ = _render(spec, (1.0, 0.8, 1.2), 0.0)
    roi = f_roi(GEO, depth, 1.2)
    assert abs(roi[0]) < 0.05, roi
    assert roi[2] > 0.5  # far end ~12 m away (clipped at 10 m -> 1.0 scale)
    (rgb, depth, _), _ = _render(spec, (1.0, 0.8, 1.2), math.radians(25))
    turned = f_roi(GEO, depth, 1.2)
    assert turned[0] > roi[0] + 0.1, (roi, turned)  # turned left: the corridor is now to the right
    assert roi[3] == pytest.approx(1.2)


def test_box_around_a_known_object():
    spec = empty_room(8.0, 4.0, objects=(box_object(1, "Toaster", (3.0, 2.0, 0.8), (0.3, 0.3, 0.3)),))
    (rgb, depth, inst), w = _render(spec, (1.5, 2.0, 1.3), 0.0)
    wld = World(spec, CAM)
    sem = wld.class_seg(inst)
    wld.close()
    ex = FeatureExtractor(GEO, SimPerception(DetectorNoise.exact()), TextEncoder())
    ex.reset("Toaster", 0)
    f = ex(rgb, depth, sem, 1.3)
    cx, cy, bw, bh, area, alt = f["f_bbox"]
    assert cx == pytest.approx(0.5, abs=0.03)
    # centre 1.5 m ahead and 0.35 m below: 30 deg pitch puts it above the image centre
    assert cy < 0.5 and bw > 0.05 and area == pytest.approx(bw * bh)
    assert f["detected"][0] == 1.0 and ex.detection_count == 1
    # the range to its visible faces: nearer than its centre (1.58 m), farther than its front face (1.35 m ahead)
    assert 1.35 < f["target_range_m"][0] < math.dist((1.5, 2.0, 1.3), (3.0, 2.0, 0.8))
    assert np.argmax(f["f_semantic"]) in (1, 4)  # the top-middle or centre patch
    assert f["f_semantic"].max() > np.median(f["f_semantic"]) + 0.05  # the patch showing it stands out


def test_target_range_is_the_median_3d_range_inside_the_box():
    """Depth is along the optical axis; the range is along each pixel's ray, the median over the box,
    invalid depth read as far; no box, or one off the image, gives NO_RANGE_M."""
    depth = np.full((CAM.height_px, CAM.width_px), 2.0, np.float32)
    z = GEO.valid_depth(depth)
    cx, cy = int(CAM.cx_px), int(CAM.cy_px)
    assert target_range_m(GEO, z, np.array([cx - 2, cy - 2, cx + 2, cy + 2])) == pytest.approx(2.0, abs=1e-3)
    corner = target_range_m(GEO, z, np.array([0, 0, 4, 4]))
    assert corner == pytest.approx(2.0 * math.sqrt(1 + (CAM.cx_px / CAM.fx_px) ** 2 + (CAM.cy_px / CAM.fy_px) ** 2), rel=0.03)
    depth[:, : cx] = np.nan  # the box's left half invalid: its median moves to the far value
    assert target_range_m(GEO, GEO.valid_depth(depth), np.array([cx - 10, cy - 2, cx + 8, cy + 2])) > 10.0
    assert target_range_m(GEO, z, None) == NO_RANGE_M == target_range_m(GEO, z, np.array([CAM.width_px + 5, 0, CAM.width_px + 9, 4]))


def test_nan_depth_is_far_not_a_crash():
    depth = np.full((CAM.height_px, CAM.width_px), 1.5, np.float32)
    depth[:, :64] = np.nan
    fd = f_dist(GEO, depth, 1.0)
    assert np.isfinite(fd).all()
    assert fd[:14].min() == pytest.approx(1.0)


def test_detector_noise_is_seeded_and_misses_more_in_the_dark():
    sem = np.full((32, 32), -1, np.int32)
    sem[10:20, 10:20] = 0
    bright = np.full((32, 32, 3), 150, np.uint8)
    dark = np.full((32, 32, 3), 20, np.uint8)
    from sim.catalog import CLASS_NAMES

    target = CLASS_NAMES[0]
    noise = DetectorNoise(miss_rate=0.2, box_jitter=0.1, false_positive_rate=0.0, dim_miss_factor=4.0)
    a, b = SimPerception(noise, seed=3), SimPerception(noise, seed=3)
    ra = [a.detect_target(bright, sem, target) for _ in range(50)]
    rb = [b.detect_target(bright, sem, target) for _ in range(50)]
    assert all((x is None and y is None) or np.array_equal(x, y) for x, y in zip(ra, rb, strict=True))
    p = SimPerception(noise, seed=1)
    miss_bright = sum(p.detect_target(bright, sem, target) is None for _ in range(400))
    miss_dark = sum(p.detect_target(dark, sem, target) is None for _ in range(400))
    assert miss_dark > 2 * miss_bright


def test_unknown_target_embedding_uses_live_model_only_when_allowed():
    with pytest.raises(ValueError, match="not in the embedding table"):
        TextEncoder(allow_live=False)("Hovercraft")
