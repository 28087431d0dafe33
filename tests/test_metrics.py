import math

import numpy as np
import pytest

from sim.metrics import CoverageMap, EpisodeRecord, collision_rate, spl, success_rate, summarize
from sim.navgrid import NavGrid
from sim.world import CameraConfig, World
from tests.helpers import box_object, empty_room


def test_spl_and_sr_on_hand_made_cases():
    recs = [
        EpisodeRecord(True, 2.0, 2.0, 0, 10),  # optimal -> 1
        EpisodeRecord(True, 2.0, 4.0, 1, 10),  # twice as long -> 0.5
        EpisodeRecord(False, 2.0, 1.0, 0, 5),  # failure -> 0
        EpisodeRecord(True, 0.0, 0.0, 0, 0),  # started in the success region -> 1
    ]
    assert spl(recs) == pytest.approx(100 * (1 + 0.5 + 0 + 1) / 4)
    assert success_rate(recs) == pytest.approx(75.0)
    assert collision_rate(recs) == pytest.approx(100 * 1 / 25)
    assert summarize(recs)["episodes"] == 4


def test_geodesic_in_an_empty_room_is_close_to_straight_line():
    spec = empty_room(8.0, 4.0, objects=(box_object(1, "Toaster", (7.0, 2.0, 0.0), (0.3, 0.3, 0.3)),))
    g = NavGrid.build(spec)
    goal = g.success_nodes("Toaster", math.radians(30), math.radians(90))
    d = g.distances_from(goal)
    start = g.nearest_node(np.array([1.0, 1.0, 1.05]))
    xyz = g.node_xyz(goal)
    delta = xyz - g.node_xyz(np.array([start]))[0]
    # moves are horizontal or vertical, never both: the straight path is |dxy| + |dz|
    straight = np.min(np.linalg.norm(delta[:, :2], axis=1) + np.abs(delta[:, 2]))
    # 16-neighbour lattice: within ~5 % of that, never shorter
    assert straight - 1e-6 <= d[start] <= straight * 1.05


def test_geodesic_goes_around_a_wall():
    wall = box_object(2, "Cabinet", (4.0, 1.5, 0.0), (0.2, 3.0, 3.0))  # floor-to-ceiling, y 0..3
    spec = empty_room(8.0, 4.0, objects=(wall, box_object(1, "Toaster", (6.5, 1.0, 0.8), (0.3, 0.3, 0.3))))
    g = NavGrid.build(spec)
    d = g.distances_from(g.success_nodes("Toaster", math.radians(30), math.radians(90)))
    start = g.nearest_node(np.array([1.5, 1.0, 1.05]))
    assert d[start] > 5.0 - 1.5 + 1.0  # must detour through the 1 m gap at y 3..4


def test_coverage_grows_with_turning_and_is_a_fraction():
    spec = empty_room(6.0, 6.0)
    g = NavGrid.build(spec)
    cam = CameraConfig()
    cov = CoverageMap(g, cam)
    w = World(spec, cam)
    pos = np.array([3.0, 3.0, 1.2])
    vals = []
    for k in range(12):
        _, depth, _ = w.render(pos, k * math.pi / 6)
        cov.update(pos, k * math.pi / 6, depth)
        vals.append(cov.fcr())
    w.close()
    assert all(b >= a for a, b in zip(vals, vals[1:], strict=False))
    assert 0 < vals[0] < 0.5 < vals[-1] <= 1.0
