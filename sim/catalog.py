"""Object catalog: the 22 target classes of the paper's Table 1, their parents,
furniture and distractor props, with sizes, heights, looks and priors.

Sizes are W x H x D in metres (docs/reference.md section 4 where it gives them).
Heights of targets follow from their parents' surfaces, which are chosen so
that targets sit at the heights docs/reference.md section 4 lists (counter objects 0.9-1.0 m,
Painting 1.6 m, Television 1.2 m, ...).
"""

from __future__ import annotations

from dataclasses import dataclass

ROOM_TYPES: tuple[str, ...] = ("kitchen", "living_room", "bedroom", "bathroom")


@dataclass(frozen=True)
class ObjectClass:
    """How one class looks and where it goes.

    ``mount``: ``floor`` (stands on the floor against a wall or free),
    ``surface`` (sits on a parent's top), ``wall`` (hangs on a wall at
    ``mount_height_m``, centre height), ``attached`` (hangs on its parent,
    e.g. Blinds on a Window, Mirror above a Sink).
    ``look``: a shape preset of sim.world (box, cylinder, sphere, table,
    sofa, bed, chair, toilet, lamp, screen, panel, ...).
    ``texture``: a procedural pattern name, or "" for flat colour.
    """

    name: str
    size_m: tuple[float, float, float]
    color: tuple[float, float, float]
    look: str = "box"
    mount: str = "surface"
    mount_height_m: float = 0.0
    surface_m: float | None = None  # height of the top surface things can sit on
    texture: str = ""
    against_wall: bool = True


def _c(r: int, g: int, b: int) -> tuple[float, float, float]:
    return (r / 255.0, g / 255.0, b / 255.0)


# --- Targets (paper Table 1) -------------------------------------------------
TARGETS: dict[str, ObjectClass] = {
    c.name: c
    for c in [
        # kitchen
        ObjectClass("Spatula", (0.08, 0.04, 0.32), _c(40, 40, 40), "box"),
        ObjectClass("Bread", (0.28, 0.13, 0.14), _c(196, 140, 70), "box", texture="noise"),
        ObjectClass("Mug", (0.10, 0.11, 0.10), _c(230, 60, 60), "cylinder"),
        ObjectClass("CoffeeMachine", (0.44, 0.44, 0.44), _c(30, 30, 35), "box", texture="stripes"),
        ObjectClass("Apple", (0.10, 0.10, 0.10), _c(200, 20, 30), "sphere"),
        ObjectClass("Toaster", (0.22, 0.21, 0.36), _c(190, 190, 200), "box", texture="vstripes"),
        # living room
        ObjectClass("Painting", (0.90, 0.65, 0.04), _c(60, 120, 200), "panel", "wall", 1.6, texture="checker"),
        ObjectClass("Vase", (0.16, 0.32, 0.16), _c(40, 160, 150), "cylinder", texture="hstripes"),
        ObjectClass("RemoteControl", (0.06, 0.03, 0.20), _c(20, 20, 20), "box"),
        ObjectClass("ArmChair", (0.94, 0.88, 0.89), _c(150, 60, 50), "chair", "floor", texture="noise", against_wall=False),
        ObjectClass("Television", (1.14, 0.81, 0.31), _c(15, 15, 20), "screen"),
        ObjectClass("Laptop", (0.40, 0.29, 0.30), _c(160, 165, 175), "laptop"),
        # bedroom
        ObjectClass("Blinds", (1.20, 0.50, 0.05), _c(235, 225, 190), "panel", "attached", 2.1, texture="hstripes"),
        ObjectClass("DeskLamp", (0.20, 0.45, 0.20), _c(240, 200, 40), "lamp"),
        ObjectClass("Book", (0.18, 0.05, 0.25), _c(120, 30, 120), "box", texture="hstripes"),
        ObjectClass("AlarmClock", (0.14, 0.12, 0.08), _c(255, 120, 0), "box", texture="checker"),
        ObjectClass("Pillow", (0.43, 0.14, 0.35), _c(250, 250, 255), "box", texture="noise"),
        # bathroom
        ObjectClass("SoapBar", (0.09, 0.04, 0.06), _c(120, 220, 120), "box"),
        ObjectClass("Towel", (0.45, 0.60, 0.05), _c(80, 170, 230), "panel", "attached", 1.22, texture="vstripes"),
        ObjectClass("SprayBottle", (0.09, 0.26, 0.09), _c(0, 120, 255), "cylinder"),
        ObjectClass("Mirror", (0.70, 0.80, 0.03), _c(200, 220, 230), "panel", "attached", 1.55, texture="mirror"),
        ObjectClass("ToiletPaper", (0.11, 0.11, 0.11), _c(252, 252, 240), "cylinder"),
    ]
}

# --- Furniture (parents and big obstacles) -----------------------------------
FURNITURE: dict[str, ObjectClass] = {
    c.name: c
    for c in [
        ObjectClass("CounterTop", (2.00, 0.94, 0.62), _c(210, 200, 180), "box", "floor", surface_m=0.94, texture="noise"),
        ObjectClass("StoveBurner", (0.76, 0.94, 0.62), _c(70, 70, 75), "box", "floor", surface_m=0.94, texture="checker"),
        ObjectClass("Fridge", (0.80, 1.84, 0.72), _c(235, 235, 240), "box", "floor", surface_m=1.84),
        ObjectClass("DiningTable", (1.40, 0.75, 0.90), _c(140, 90, 50), "table", "floor", surface_m=0.75, against_wall=False),
        ObjectClass("Chair", (0.45, 0.90, 0.45), _c(120, 80, 40), "chair", "floor", against_wall=False),
        ObjectClass("Cabinet", (0.60, 0.90, 0.45), _c(180, 150, 110), "box", "floor", surface_m=0.90, texture="vstripes"),
        ObjectClass("Sofa", (2.20, 0.92, 0.93), _c(90, 90, 140), "sofa", "floor", surface_m=0.45, texture="noise"),
        ObjectClass("TVStand", (1.40, 0.80, 0.45), _c(60, 40, 30), "box", "floor", surface_m=0.80),
        ObjectClass("CoffeeTable", (1.00, 0.42, 0.60), _c(160, 110, 70), "table", "floor", surface_m=0.42, against_wall=False),
        ObjectClass("Desk", (1.39, 0.79, 0.62), _c(150, 120, 90), "table", "floor", surface_m=0.79),
        ObjectClass("Shelf", (0.90, 1.10, 0.35), _c(110, 70, 40), "box", "floor", surface_m=1.10, texture="hstripes"),
        ObjectClass("FloorLamp", (0.35, 1.60, 0.35), _c(220, 220, 200), "lamp", "floor"),
        ObjectClass("Bed", (1.37, 0.60, 2.10), _c(200, 180, 220), "bed", "floor", surface_m=0.60, texture="noise"),
        ObjectClass("Nightstand", (0.50, 0.60, 0.45), _c(130, 90, 60), "box", "floor", surface_m=0.60),
        ObjectClass("Dresser", (1.20, 0.90, 0.50), _c(170, 130, 90), "box", "floor", surface_m=0.90, texture="hstripes"),
        ObjectClass("Toilet", (0.53, 0.90, 0.70), _c(245, 245, 245), "toilet", "floor", surface_m=0.90),
        ObjectClass("Sink", (1.00, 0.90, 0.50), _c(225, 225, 220), "box", "floor", surface_m=0.90),
        ObjectClass("Bathtub", (1.60, 0.55, 0.75), _c(240, 240, 250), "box", "floor", surface_m=0.55),
        ObjectClass("TowelHolder", (0.60, 0.06, 0.08), _c(160, 160, 170), "box", "wall", 1.5),
        ObjectClass("GarbageCan", (0.30, 0.45, 0.30), _c(60, 60, 60), "cylinder", "floor", against_wall=False),
        ObjectClass("HousePlant", (0.40, 0.90, 0.40), _c(30, 140, 40), "plant", "floor", against_wall=False),
        ObjectClass("Window", (1.20, 1.20, 0.04), _c(170, 210, 240), "panel", "wall", 1.45, texture="checker"),
    ]
}

# --- Small distractor props (never targets) ----------------------------------
PROPS: dict[str, ObjectClass] = {
    c.name: c
    for c in [
        ObjectClass("Bowl", (0.18, 0.07, 0.18), _c(240, 240, 220), "cylinder"),
        ObjectClass("Plate", (0.25, 0.02, 0.25), _c(250, 250, 250), "cylinder"),
        ObjectClass("Pot", (0.28, 0.18, 0.28), _c(90, 90, 100), "cylinder"),
        ObjectClass("Pan", (0.30, 0.05, 0.30), _c(35, 35, 40), "cylinder"),
        ObjectClass("Kettle", (0.20, 0.24, 0.20), _c(200, 50, 50), "cylinder", texture="hstripes"),
        ObjectClass("Bottle", (0.08, 0.30, 0.08), _c(30, 110, 40), "cylinder"),
        ObjectClass("Tomato", (0.08, 0.08, 0.08), _c(230, 50, 20), "sphere"),
        ObjectClass("Potato", (0.09, 0.07, 0.07), _c(160, 120, 70), "sphere"),
        ObjectClass("Box", (0.35, 0.25, 0.30), _c(180, 140, 90), "box", texture="noise"),
        ObjectClass("Newspaper", (0.30, 0.02, 0.40), _c(220, 220, 210), "box", texture="hstripes"),
        ObjectClass("KeyChain", (0.06, 0.02, 0.06), _c(200, 180, 40), "box"),
        ObjectClass("CellPhone", (0.07, 0.01, 0.15), _c(20, 20, 30), "box"),
        ObjectClass("Statue", (0.15, 0.35, 0.15), _c(200, 190, 150), "cylinder"),
        ObjectClass("Candle", (0.07, 0.15, 0.07), _c(250, 240, 200), "cylinder"),
        ObjectClass("CD", (0.12, 0.01, 0.12), _c(200, 200, 220), "cylinder"),
        ObjectClass("Pen", (0.015, 0.015, 0.15), _c(20, 20, 160), "box"),
        ObjectClass("Watch", (0.05, 0.02, 0.05), _c(150, 120, 50), "cylinder"),
        ObjectClass("Cloth", (0.35, 0.03, 0.35), _c(200, 90, 160), "box", texture="checker"),
        ObjectClass("Plunger", (0.12, 0.45, 0.12), _c(120, 30, 20), "cylinder"),
        ObjectClass("ScrubBrush", (0.10, 0.30, 0.10), _c(50, 170, 60), "cylinder"),
        ObjectClass("Basket", (0.40, 0.30, 0.30), _c(190, 150, 80), "box", texture="checker"),
    ]
}

ALL_CLASSES: dict[str, ObjectClass] = {**TARGETS, **FURNITURE, **PROPS}
CLASS_NAMES: tuple[str, ...] = tuple(ALL_CLASSES)
CLASS_INDEX: dict[str, int] = {n: i for i, n in enumerate(CLASS_NAMES)}
"""Stable class index used in semantic segmentation images (-1 = structure)."""

# --- Splits (paper Table 1) ---------------------------------------------------
ROOM_TARGETS: dict[str, tuple[str, ...]] = {
    "kitchen": ("Spatula", "Bread", "Mug", "CoffeeMachine", "Apple", "Toaster"),
    "living_room": ("Painting", "Vase", "RemoteControl", "ArmChair", "Television", "Laptop"),
    "bedroom": ("Blinds", "DeskLamp", "Book", "AlarmClock", "Pillow"),
    "bathroom": ("SoapBar", "Towel", "SprayBottle", "Mirror", "ToiletPaper"),
}

SPLITS: dict[str, dict[str, tuple[str, ...]]] = {
    "18/4": {"unseen": ("Toaster", "Laptop", "Pillow", "ToiletPaper")},
    "14/8": {"unseen": ("Apple", "Toaster", "Television", "Laptop", "AlarmClock", "Pillow", "ToiletPaper", "Mirror")},
}
for _s in SPLITS.values():
    _s["seen"] = tuple(t for t in TARGETS if t not in _s["unseen"])


def split_classes(split: str, which: str) -> tuple[str, ...]:
    """Target classes of ``split`` ("18/4" or "14/8"), ``which`` in {"seen", "unseen"}."""
    if split not in SPLITS:
        raise ValueError(f"split {split!r} unknown; valid: {sorted(SPLITS)}")
    if which not in ("seen", "unseen"):
        raise ValueError(f"which {which!r} unknown; valid: ['seen', 'unseen']")
    return SPLITS[split][which]


# --- Parents and priors (MJO-style; docs/reference.md section 4) ----------------------
# Probability that a target sits on/near each parent. "Wall" means hung on any
# free wall and gives no parent reward (it is not an object).
PARENT_PRIORS: dict[str, dict[str, float]] = {
    "Spatula": {"CounterTop": 0.7, "DiningTable": 0.2, "StoveBurner": 0.1},
    "Bread": {"CounterTop": 0.6, "DiningTable": 0.3, "Fridge": 0.1},
    "Mug": {"CounterTop": 0.5, "DiningTable": 0.3, "Cabinet": 0.2},
    "CoffeeMachine": {"CounterTop": 1.0},
    "Apple": {"CounterTop": 0.4, "DiningTable": 0.4, "Fridge": 0.2},
    "Toaster": {"CounterTop": 0.7, "StoveBurner": 0.2, "Fridge": 0.1},
    "Painting": {"Wall": 0.5, "Sofa": 0.35, "TVStand": 0.15},
    "Vase": {"CoffeeTable": 0.3, "Shelf": 0.3, "TVStand": 0.2, "Cabinet": 0.2},
    "RemoteControl": {"Sofa": 0.4, "CoffeeTable": 0.4, "TVStand": 0.2},
    "ArmChair": {},
    "Television": {"TVStand": 0.9, "Cabinet": 0.1},
    "Laptop": {"Desk": 0.43, "CoffeeTable": 0.3, "Sofa": 0.27},
    "Blinds": {"Window": 1.0},
    "DeskLamp": {"Desk": 0.6, "Nightstand": 0.3, "Dresser": 0.1},
    "Book": {"Bed": 0.3, "Desk": 0.3, "Shelf": 0.3, "Nightstand": 0.1},
    "AlarmClock": {"Nightstand": 0.6, "Desk": 0.2, "Dresser": 0.2},
    "Pillow": {"Bed": 1.0},
    "SoapBar": {"Sink": 0.6, "Bathtub": 0.3, "Toilet": 0.1},
    "Towel": {"TowelHolder": 0.79, "Bathtub": 0.21},
    "SprayBottle": {"Sink": 0.4, "Toilet": 0.4, "Bathtub": 0.2},
    "Mirror": {"Sink": 1.0},
    "ToiletPaper": {"Toilet": 0.73, "Sink": 0.27},
}

# Furniture each room type gets: (class, min count, max count); required first.
ROOM_FURNITURE: dict[str, tuple[tuple[str, int, int], ...]] = {
    "kitchen": (("CounterTop", 1, 2), ("StoveBurner", 1, 1), ("Fridge", 1, 1), ("DiningTable", 0, 1),
                ("Chair", 0, 2), ("Cabinet", 0, 1), ("GarbageCan", 0, 1), ("Window", 0, 1)),
    "living_room": (("Sofa", 1, 1), ("TVStand", 1, 1), ("CoffeeTable", 1, 1), ("Desk", 1, 1), ("Shelf", 1, 1),
                    ("Cabinet", 0, 1), ("FloorLamp", 0, 1), ("HousePlant", 0, 2), ("Chair", 0, 1), ("Window", 0, 2)),
    "bedroom": (("Bed", 1, 1), ("Window", 1, 1), ("Nightstand", 1, 2), ("Desk", 1, 1), ("Dresser", 1, 1), ("Shelf", 0, 1),
                ("Chair", 0, 1), ("HousePlant", 0, 1), ("GarbageCan", 0, 1)),
    "bathroom": (("Sink", 1, 1), ("Toilet", 1, 1), ("TowelHolder", 1, 1), ("Bathtub", 0, 1), ("GarbageCan", 0, 1),
                 ("Cabinet", 0, 1), ("Window", 0, 1)),
}

ROOM_PROPS: dict[str, tuple[str, ...]] = {
    "kitchen": ("Bowl", "Plate", "Pot", "Pan", "Kettle", "Bottle", "Tomato", "Potato", "Box", "CellPhone", "Basket"),
    "living_room": ("Box", "Newspaper", "KeyChain", "CellPhone", "Statue", "Candle", "CD", "Bowl", "Basket", "Watch"),
    "bedroom": ("CellPhone", "CD", "Pen", "Watch", "Box", "Cloth", "Candle", "KeyChain", "Basket"),
    "bathroom": ("Cloth", "Plunger", "ScrubBrush", "Bottle", "Candle", "Basket", "Box"),
}

# Typical floor areas (docs/reference.md section 4) and the spread we draw from.
ROOM_AREA_M2: dict[str, tuple[float, float]] = {
    "kitchen": (12.0, 0.25),
    "living_room": (28.0, 0.2),
    "bedroom": (21.0, 0.2),
    "bathroom": (9.0, 0.2),
}


def get_class(name: str) -> ObjectClass:
    """Look a class up by name; an unknown name raises a ValueError listing the valid ones."""
    try:
        return ALL_CLASSES[name]
    except KeyError:
        raise ValueError(f"class {name!r} unknown; valid classes: {sorted(ALL_CLASSES)}") from None


def check_target(name: str) -> str:
    if name not in TARGETS:
        raise ValueError(f"target class {name!r} unknown; valid targets: {sorted(TARGETS)}")
    return name


def room_type_of_target(name: str) -> str:
    check_target(name)
    return next(rt for rt, ts in ROOM_TARGETS.items() if name in ts)


def _check_catalog() -> None:
    assert len(TARGETS) == 22, len(TARGETS)
    assert sum(len(v) for v in ROOM_TARGETS.values()) == 22
    for split, s in SPLITS.items():
        n_seen, n_unseen = (int(x) for x in split.split("/"))
        assert len(s["seen"]) == n_seen and len(s["unseen"]) == n_unseen, split
    for t, parents in PARENT_PRIORS.items():
        assert t in TARGETS
        for p in parents:
            assert p == "Wall" or p in FURNITURE, (t, p)
        if parents:
            assert abs(sum(parents.values()) - 1.0) < 1e-6, t


_check_catalog()
