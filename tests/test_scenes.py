import math

import numpy as np
import pytest

from sim import catalog, houses, rooms
from sim.envs import load_scene
from sim.navgrid import NavGrid

PITCH, VFOV = math.radians(30), math.radians(90)
SAMPLE_ROOMS = ["kitchen_1", "kitchen_24", "living_room_2", "living_room_30", "bedroom_7", "bedroom_21", "bathroom_3", "bathroom_29"]


def test_catalog_splits_match_table_1():
    assert len(catalog.TARGETS) == 22
    assert set(catalog.split_classes("18/4", "unseen")) == {"Toaster", "Laptop", "Pillow", "ToiletPaper"}
    assert len(catalog.split_classes("14/8", "seen")) == 14
    for split in catalog.SPLITS:
        assert not set(catalog.split_classes(split, "seen")) & set(catalog.split_classes(split, "unseen"))
    with pytest.raises(ValueError, match="valid"):
        catalog.split_classes("9/9", "seen")


def test_room_ids_and_bad_ids():
    assert len(rooms.room_ids("train")) == 80 and len(rooms.room_ids("test")) == 40
    assert not set(rooms.room_ids("train")) & set(rooms.room_ids("test"))
    with pytest.raises(ValueError, match="valid"):
        load_scene("kitchen_31")
    with pytest.raises(ValueError, match="valid"):
        load_scene("garage_1")
    with pytest.raises(ValueError, match="valid targets"):
        catalog.check_target("Hovercraft")


def test_same_id_same_scene():
    a = rooms._draw_room("kitchen_3", "kitchen", rooms._rng("ithor", "kitchen", 3))
    b = rooms._draw_room("kitchen_3", "kitchen", rooms._rng("ithor", "kitchen", 3))
    assert a.signature() == b.signature()
    rooms.make_room.cache_clear()
    houses.make_house.cache_clear()
    r1 = rooms.make_room("bedroom_4").signature()
    rooms.make_room.cache_clear()
    assert rooms.make_room("bedroom_4").signature() == r1
    assert rooms.make_room("bedroom_5").signature() != r1
    h1 = houses.make_house("house_17").signature()
    houses.make_house.cache_clear()
    assert houses.make_house("house_17").signature() == h1


def test_rooms_are_cluttered_and_sized_like_ithor():
    n_objects, n_distractors = [], []
    for rid in rooms.room_ids("all"):
        spec = rooms.make_room(rid)
        n_objects.append(len(spec.objects))
        rt = spec.rooms[0].room_type
        assert set(catalog.ROOM_TARGETS[rt]) <= set(spec.target_classes()), rid
        distractors = [o for o in spec.objects if o.class_name not in catalog.ROOM_TARGETS[rt]]
        n_distractors.append(len(distractors))
        assert len(spec.objects) >= 12, rid
    assert np.mean(n_objects) >= 20
    assert sum(n_distractors) > 0.6 * sum(n_objects)
    areas = {rt: np.mean([rooms.make_room(r).floor_area_m2 for r in rooms.room_ids("all", rt)]) for rt in catalog.ROOM_TYPES}
    assert areas["bathroom"] < areas["kitchen"] < areas["bedroom"] < areas["living_room"]


@pytest.mark.parametrize("rid", SAMPLE_ROOMS)
def test_every_target_reachable_and_visible(rid):
    spec = rooms.make_room(rid)
    grid = NavGrid.build(spec)
    starts = grid.start_nodes()
    for t in spec.target_classes():
        goal = grid.success_nodes(t, PITCH, VFOV)
        assert len(goal) > 0, (rid, t)
        d = grid.distances_from(goal)
        assert np.isfinite(d[starts]).all(), (rid, t)


def test_training_houses_are_distinct_and_eval_houses_held_out():
    sigs = {houses.make_house(f"house_{i}").signature() for i in range(0, 10_000, 500)}
    assert len(sigs) == 20
    assert len(houses.house_ids()) >= 10_000
    assert not set(houses.EVAL_HOUSES) & set(houses.house_ids())
    with pytest.raises(ValueError, match="valid"):
        load_scene("house_x")


@pytest.mark.parametrize("hid", [*houses.EVAL_HOUSES, "house_3", "house_42"])
def test_houses_are_connected(hid):
    spec = houses.make_house(hid)
    assert 2 <= len(spec.rooms) <= 8
    if hid in houses.EVAL_HOUSES:
        assert spec.floor_area_m2 >= 60
    grid = NavGrid.build(spec)
    reach = grid.reachable.any(axis=0)
    ys = grid.origin[1] + 0.15 * np.arange(grid.ny)
    xs = grid.origin[0] + 0.15 * np.arange(grid.nx)
    for room in spec.rooms:  # every room holds reachable free space
        inside = np.zeros_like(reach)
        for x0, y0, x1, y1 in room.rects:
            inside |= ((xs > x0) & (xs < x1))[None, :] & ((ys > y0) & (ys < y1))[:, None]
        assert (reach & inside).sum() > 0.3 * inside.sum(), (hid, room.index)
    # and the house's reachable free space is most of its free space
    assert grid.reachable.sum() > 0.9 * grid.free.sum()
