"""The 7 radar classes and the Cityscapes trainIds they are grouped from (the paper's grouping)."""

from __future__ import annotations

import numpy as np

IGNORE = 255

RADAR_CLASSES: tuple[str, ...] = (
    "Empty", "Construction", "Pole-like", "Pedestrian", "Vehicle", "Bike-like", "Vegetation",
)
EMPTY, CONSTRUCTION, POLE, PEDESTRIAN, VEHICLE, BIKE, VEGETATION = range(7)
MOVING_CLASSES: tuple[int, ...] = (PEDESTRIAN, VEHICLE, BIKE)

# Cityscapes trainIds 0..18 (255 = void), in trainId order.
CITYSCAPES_TRAIN_IDS: tuple[str, ...] = (
    "road", "sidewalk", "building", "wall", "fence", "pole", "traffic light", "traffic sign",
    "vegetation", "terrain", "sky", "person", "rider", "car", "truck", "bus", "train",
    "motorcycle", "bicycle",
)
TRAIN_ID = {name: i for i, name in enumerate(CITYSCAPES_TRAIN_IDS)}

# Paper grouping, trainId name -> radar class name. stages.yaml carries the same table so a
# user can change it; this is the default and the reference for tests.
DEFAULT_GROUPING: dict[str, str] = {
    "road": "Empty", "sidewalk": "Empty", "terrain": "Empty", "sky": "Empty",
    "building": "Construction", "wall": "Construction", "fence": "Construction",
    "pole": "Pole-like", "traffic light": "Pole-like", "traffic sign": "Pole-like",
    "person": "Pedestrian",
    "car": "Vehicle", "truck": "Vehicle", "bus": "Vehicle", "train": "Vehicle",
    "rider": "Bike-like", "bicycle": "Bike-like", "motorcycle": "Bike-like",
    "vegetation": "Vegetation",
}
# Cityscapes also has caravan and trailer (no trainId: void in trainId maps); they map to
# Vehicle when a segmenter emits full label ids, which the trainId maps here never carry.


def trainid_lut(grouping: dict[str, str] | None = None) -> np.ndarray:
    """A 256-entry uint8 look-up table: trainId -> radar class (255 stays 255 = ignore)."""
    grouping = DEFAULT_GROUPING if grouping is None else grouping
    lut = np.full(256, IGNORE, dtype=np.uint8)
    for name, cls in grouping.items():
        if name not in TRAIN_ID:
            raise ValueError(f"unknown Cityscapes class {name!r} in class grouping")
        if cls not in RADAR_CLASSES:
            raise ValueError(f"unknown radar class {cls!r} in class grouping (one of {RADAR_CLASSES})")
        lut[TRAIN_ID[name]] = RADAR_CLASSES.index(cls)
    return lut
