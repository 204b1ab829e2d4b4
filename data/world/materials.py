"""Appearance of every surface: RGB colour for the cameras and reflectivity (nuScenes intensity scale, 0–255)
for the LiDAR, per ground surface, paint, static kind and detection class."""

from __future__ import annotations

import numpy as np

from ..classes import DETECTION_CLASSES
from .town import BUILDING, CARPARK, GRASS, ROAD, TREE, WALK, WHITE, YELLOW

GROUND_RGB = {ROAD: (78, 78, 82), CARPARK: (96, 94, 98), WALK: (168, 164, 156), GRASS: (72, 118, 52)}
PAINT_RGB = {WHITE: (235, 235, 230), YELLOW: (225, 190, 40)}
GROUND_INTENSITY = {ROAD: 6.0, CARPARK: 8.0, WALK: 22.0, GRASS: 14.0}
PAINT_INTENSITY = {WHITE: 95.0, YELLOW: 80.0}

STATIC_RGB = {TREE: (46, 92, 38)}  # buildings draw from BUILDING_PALETTE
STATIC_INTENSITY = {BUILDING: 38.0, TREE: 12.0}
BUILDING_PALETTE = np.array([(180, 160, 130), (150, 80, 60), (160, 160, 165), (200, 190, 170), (120, 110, 100),
                             (190, 170, 150)], np.float64)

CLASS_RGB = {
    "car": None, "truck": (200, 200, 205), "construction_vehicle": (235, 180, 20), "bus": (40, 100, 200),
    "trailer": (150, 150, 150), "barrier": (220, 60, 50), "motorcycle": (30, 30, 35), "bicycle": (60, 160, 60),
    "pedestrian": None, "traffic_cone": (255, 110, 0),
}  # None: drawn per instance from VEHICLE_PALETTE / CLOTHES_PALETTE
VEHICLE_PALETTE = np.array([(200, 30, 30), (230, 230, 230), (20, 20, 25), (60, 70, 160), (150, 150, 155),
                            (90, 90, 90), (30, 90, 50)], np.float64)
CLOTHES_PALETTE = np.array([(40, 40, 90), (160, 40, 40), (50, 50, 50), (200, 180, 140), (30, 110, 140)],
                           np.float64)
CLASS_INTENSITY = {
    "car": 18.0, "truck": 25.0, "construction_vehicle": 30.0, "bus": 22.0, "trailer": 25.0, "barrier": 60.0,
    "motorcycle": 20.0, "bicycle": 20.0, "pedestrian": 14.0, "traffic_cone": 120.0,
}

STYLE_PLAIN, STYLE_BUILDING, STYLE_VEHICLE = 0, 1, 2  # camera detail: none, windows, glass band
VEHICLE_CLASSES = ("car", "truck", "construction_vehicle", "bus")

SKY_HORIZON = np.array([205.0, 218.0, 235.0])
SKY_ZENITH = np.array([110.0, 160.0, 225.0])
GLASS_RGB = np.array([40.0, 55.0, 70.0])


def ground_rgb_table() -> tuple[np.ndarray, np.ndarray]:
    """(surface code → RGB [4, 3], paint code → RGB [3, 3]; paint 0 unused) as float64."""
    surface = np.array([GROUND_RGB[k] for k in (ROAD, CARPARK, WALK, GRASS)], np.float64)
    paint = np.array([(0, 0, 0), PAINT_RGB[WHITE], PAINT_RGB[YELLOW]], np.float64)
    return surface, paint


def ground_intensity_table() -> tuple[np.ndarray, np.ndarray]:
    """(surface code → intensity [4], paint code → intensity [3]; paint 0 unused)."""
    return (np.array([GROUND_INTENSITY[k] for k in (ROAD, CARPARK, WALK, GRASS)]),
            np.array([0.0, PAINT_INTENSITY[WHITE], PAINT_INTENSITY[YELLOW]]))


def static_appearance(kind: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGB [N, 3], intensity [N] and camera style [N] of static prisms of ``kind`` [N]."""
    rgb = BUILDING_PALETTE[rng.integers(len(BUILDING_PALETTE), size=kind.size)]
    rgb[kind == TREE] = STATIC_RGB[TREE]
    rgb = rgb * rng.uniform(0.85, 1.1, size=(kind.size, 1))
    intensity = np.where(kind == TREE, STATIC_INTENSITY[TREE], STATIC_INTENSITY[BUILDING])
    style = np.where(kind == BUILDING, STYLE_BUILDING, STYLE_PLAIN)
    return np.clip(rgb, 0, 255), intensity, style


def agent_appearance(label: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGB [A, 3], intensity [A] and camera style [A] of agents with detection ``label`` [A]."""
    rgb = np.zeros((label.size, 3))
    intensity = np.zeros(label.size)
    style = np.full(label.size, STYLE_PLAIN)
    for c, name in enumerate(DETECTION_CLASSES):
        m = label == c
        if name == "car":
            rgb[m] = VEHICLE_PALETTE[rng.integers(len(VEHICLE_PALETTE), size=m.sum())]
        elif name == "pedestrian":
            rgb[m] = CLOTHES_PALETTE[rng.integers(len(CLOTHES_PALETTE), size=m.sum())]
        else:
            rgb[m] = CLASS_RGB[name]
        intensity[m] = CLASS_INTENSITY[name]
        if name in VEHICLE_CLASSES:
            style[m] = STYLE_VEHICLE
    return rgb, intensity, style
