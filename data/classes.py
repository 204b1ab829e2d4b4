"""Name tables shared by every data source: detection, map and occupancy classes, cameras, commands."""

from __future__ import annotations

DETECTION_CLASSES: tuple[str, ...] = (
    "car", "truck", "construction_vehicle", "bus", "trailer",
    "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone",
)
"""The 10 nuScenes detection classes; ``Sample.labels`` indexes this tuple (mmdet3d's order)."""

NUSCENES_CATEGORY_TO_CLASS: dict[str, str] = {
    "vehicle.car": "car",
    "vehicle.truck": "truck",
    "vehicle.construction": "construction_vehicle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.trailer": "trailer",
    "movable_object.barrier": "barrier",
    "vehicle.motorcycle": "motorcycle",
    "vehicle.bicycle": "bicycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
}
"""nuScenes annotation category → detection class (mmdet3d's NameMapping); other categories are ignored."""

NUSCENES_IGNORED_CATEGORIES: frozenset[str] = frozenset({
    "animal", "human.pedestrian.personal_mobility", "human.pedestrian.stroller", "human.pedestrian.wheelchair",
    "movable_object.debris", "movable_object.pushable_pullable", "static_object.bicycle_rack",
    "vehicle.emergency.ambulance", "vehicle.emergency.police",
    # lidarseg-only categories (v1.0 with nuScenes-lidarseg / panoptic)
    "noise", "flat.driveable_surface", "flat.other", "flat.sidewalk", "flat.terrain", "static.manmade",
    "static.other", "static.vegetation", "vehicle.ego",
})
"""The other nuScenes categories: known, not detected. A category in neither table is bad data."""

MAP_CLASSES: tuple[str, ...] = (
    "drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider",
)
"""BEV map-segmentation classes (BEVFusion); channel c of ``Sample.map_masks`` is ``MAP_CLASSES[c]``."""

OCC_CLASSES: tuple[str, ...] = (
    "others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain",
    "manmade", "vegetation", "free",
)
"""The 18 Occ3D-nuScenes occupancy classes; value v of ``Sample.occupancy`` is ``OCC_CLASSES[v]``."""

OCC_FREE: int = OCC_CLASSES.index("free")
"""Occupancy value of an empty voxel (17)."""

DETECTION_TO_OCC: dict[int, int] = {i: OCC_CLASSES.index(name) for i, name in enumerate(DETECTION_CLASSES)}
"""Detection label → occupancy class of the voxels inside that object's box."""

CAMERA_NAMES: tuple[str, ...] = (
    "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
)
"""The 6 cameras in nuScenes / mmdet3d order; camera axis i of every ``Sample.cam_*`` field is ``CAMERA_NAMES[i]``."""

COMMANDS: tuple[str, ...] = ("right", "left", "straight")
"""Driving commands as VAD / UniAD number them: 0 = turn right, 1 = turn left, 2 = go straight."""

COMMAND_RIGHT, COMMAND_LEFT, COMMAND_STRAIGHT = 0, 1, 2
