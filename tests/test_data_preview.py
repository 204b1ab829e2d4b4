"""``unilion data preview``: the command writes a PNG of the expected size whose BEV shows each box in its class
colour where the box is and the cameras show the projected wireframes; the numpy drawing primitives."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from unilion.data.boxes import box_corners
from unilion.data.classes import DETECTION_CLASSES
from unilion.data.draw import clip_segment, draw_line, fill_polygon, resize_nearest
from unilion.data.preview import CLASS_COLORS, bev_to_pixel, render_preview
from unilion.data.world.camera import CameraConfig
from unilion.data.world.png import decode_png
from unilion.data.world.scene import SceneConfig
from unilion.data.world.source import ProceduralDataset
from unilion.main import build_parser, main

BEV, CAM_W, RANGE = 240, 96, 54.0
ARGS = ["--num-frames", "1", "--num-sweeps", "0", "--camera-size", "64", "36", "--bev-size", str(BEV),
        "--camera-width", str(CAM_W), "--split", "val", "--seed", "3"]


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("preview") / "sub" / "frame.png"
    assert main(["data", "preview", *ARGS, "--out", str(out)]) == 0
    sample = ProceduralDataset(None, "val", num_scenes=1, first_seed=3,
                               config=SceneConfig(num_frames=1, num_sweeps=0, camera=CameraConfig(64, 36)))[0]
    return decode_png(out.read_bytes(), str(out)), sample


def _color_mask(image: np.ndarray, colors) -> np.ndarray:
    return np.logical_or.reduce([np.all(image == np.array(c, np.uint8), axis=-1) for c in colors])


def test_png_size_and_layout(written):
    image, sample = written
    cam_h = round(CAM_W * 36 / 64)  # 54: two camera rows fit beside the BEV
    assert image.shape == (BEV, BEV + 3 * CAM_W, 3) and image.dtype == np.uint8
    assert image[2 * cam_h:, BEV:].std() == 0  # below the camera rows: background only
    assert image[:2 * cam_h, BEV:].std() > 10


def test_bev_shows_boxes_in_class_colours_where_they_are(written):
    image, sample = written
    bev = image[:, :BEV]
    # independent of the preview's own mapping: +x right, +y (forward) up, RANGE m each way
    xy = box_corners(sample.boxes)[:, [0, 1, 3, 2], :2]
    scale = BEV / (2 * RANGE)
    quads = np.stack([(xy[..., 0] + RANGE) * scale - 0.5, (RANGE - xy[..., 1]) * scale - 0.5], axis=-1)
    np.testing.assert_allclose(bev_to_pixel(xy, BEV, RANGE), quads)
    near = np.zeros((BEV, BEV), bool)  # pixels within 2 px of some box's footprint
    checked = 0
    for quad, label in zip(quads, sample.labels):
        lo, hi = np.floor(quad.min(0)).astype(int) - 2, np.ceil(quad.max(0)).astype(int) + 2
        near[max(lo[1], 0):max(hi[1] + 1, 0), max(lo[0], 0):max(hi[0] + 1, 0)] = True
        if (lo >= 0).all() and (hi < BEV).all() and (quad.max(0) - quad.min(0)).max() >= 3:
            color = CLASS_COLORS[DETECTION_CLASSES[label]]
            window = bev[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
            assert _color_mask(window, [color]).sum() >= 3, (label, quad)
            checked += 1
    assert checked >= 5
    box_colored = _color_mask(bev, set(CLASS_COLORS.values()))
    assert box_colored.sum() > 50 and not (box_colored & ~near).any()


def test_cameras_show_projected_wireframes(written):
    image, sample = written
    cams = image[:, BEV:]
    with_boxes = _color_mask(cams, set(CLASS_COLORS.values())).sum()
    empty = dataclasses.replace(sample, boxes=sample.boxes[:0], labels=sample.labels[:0])
    bare = render_preview(empty, BEV, CAM_W, RANGE)
    assert with_boxes > 20 and _color_mask(bare, set(CLASS_COLORS.values())).sum() == 0


def test_intensity_colouring_and_no_images(written):
    _, sample = written
    by_height = render_preview(sample, 64, 0)
    by_intensity = render_preview(sample, 64, 0, color_by="intensity")
    assert by_height.shape == by_intensity.shape == (64, 64, 3) and not np.array_equal(by_height, by_intensity)
    blind = dataclasses.replace(sample, images=np.zeros((6, 0, 0, 3), np.uint8))
    assert render_preview(blind, 64, 96).shape == (64, 64, 3)
    with pytest.raises(ValueError, match="color_by"):
        render_preview(sample, 64, 0, color_by="rainbow")


def test_nuscenes_source(tmp_path):
    pytest.importorskip("nuscenes")
    from nuscenes_fixture import IMAGE_H, IMAGE_W, write_tiny_nuscenes

    tiny = write_tiny_nuscenes(tmp_path / "ns", map_expansion=True)
    out = tmp_path / "ns.png"
    assert main(["data", "preview", "--source", "nuscenes", "--dataroot", str(tiny.root), "--version", tiny.version,
                 "--scene-name", "scene-0002", "--frame", "3", "--bev-size", "100", "--camera-width", "48",
                 "--out", str(out)]) == 0
    image = decode_png(out.read_bytes())
    assert image.shape == (100, 100 + 3 * 48, 3) and 2 * round(48 * IMAGE_H / IMAGE_W) <= 100
    with pytest.raises(SystemExit):
        main(["data", "preview", "--source", "nuscenes", "--out", str(out)])  # no --dataroot


def test_other_subcommands_still_parse():
    parser = build_parser()
    assert parser.parse_args(["info"]).command == "info"
    assert parser.parse_args(["bench", "--quick"]).quick
    args = parser.parse_args(["data", "preview"])
    assert (args.source, args.frame, args.out) == ("procedural", 0, "preview.png")
    with pytest.raises(SystemExit):
        parser.parse_args(["data"])


def test_drawing_primitives():
    img = np.zeros((10, 12, 3), np.uint8)
    draw_line(img, (1, 1), (8, 1), (255, 0, 0))
    assert img[1, 1:9, 0].tolist() == [255] * 8 and img[:, :, 0].sum() == 8 * 255
    draw_line(img, (-50, 5), (50, 5), (0, 255, 0))  # clipped to the image
    assert img[5, :, 1].tolist() == [255] * 12
    assert clip_segment(np.array([-5.0, -5.0]), np.array([-1.0, 20.0]), 12, 10) is None
    a, b = clip_segment(np.array([-5.0, 4.0]), np.array([20.0, 4.0]), 12, 10)
    assert a.tolist() == [0.0, 4.0] and b.tolist() == [11.0, 4.0]
    diag = np.zeros((10, 10, 3), np.uint8)
    draw_line(diag, (0.4, 0.4), (7.6, 3.1), (7, 7, 7))
    assert [(diag[:, x, 0] == 7).sum() for x in range(10)] == [1] * 9 + [0]  # one pixel per column, no gap
    sq = np.zeros((10, 10, 3), np.uint8)
    fill_polygon(sq, np.array([[2.5, 2.5], [6.5, 2.5], [6.5, 6.5], [2.5, 6.5]]), (9, 9, 9))
    assert (sq[..., 0] == 9).sum() == 16 and (sq[3:7, 3:7, 0] == 9).all()
    tri = np.zeros((10, 10, 3), np.uint8)
    fill_polygon(tri, np.array([[0.0, 0.0], [9.0, 0.0], [0.0, 9.0]]), (1, 1, 1), alpha=1.0)
    assert tri[1, 1, 0] == 1 and tri[8, 8, 0] == 0
    big = resize_nearest(np.arange(6, dtype=np.uint8).reshape(2, 3, 1), 4, 6)
    assert big[:, :, 0].tolist() == [[0, 0, 1, 1, 2, 2]] * 2 + [[3, 3, 4, 4, 5, 5]] * 2
