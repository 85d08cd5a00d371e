"""The ``color`` segmenter on synthetic scenes with known fruits, and (when present) on the real orchard frame."""

from __future__ import annotations

import csv
import types

import cv2
import numpy as np
import pytest
from conftest import DATA, needs_shared

from fruittrack.config import ColorConfig, SegmentationConfig
from fruittrack.errors import ConfigError
from fruittrack.io import Frame
from fruittrack.segmentation import make_segmenter
from fruittrack.segmentation.color import ColorSegmenter

ORCHARD = DATA / "grap_orchard" / "t121804"

RED, ORANGE, YELLOW, CRIMSON = (200, 30, 30), (230, 120, 20), (220, 200, 30), (200, 30, 90)
LEAF, UNRIPE, WHITE = (40, 120, 40), (120, 200, 60), (240, 240, 240)


def scene(h=480, w=640, seed=0):
    rng = np.random.default_rng(seed)
    img = np.empty((h, w, 3), np.int16)
    img[:] = LEAF
    img += rng.integers(-12, 13, (h, w, 1)).astype(np.int16)
    return img


def disc(img, centre, r, colour):
    cv2.circle(img, centre, r, colour, thickness=-1)
    return img


def as_frame(img):
    rgb = np.clip(img, 0, 255).astype(np.uint8)
    return Frame(0, "000000", rgb, np.zeros(rgb.shape[:2], np.float32))


def disc_mask(shape, centre, r):
    m = np.zeros(shape[:2], np.uint8)
    cv2.circle(m, centre, r, 1, thickness=-1)
    return m.astype(bool)


def mask_iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_ripe_colours_found_green_and_white_not():
    img = scene()
    fruits = [((100, 100), 30, RED), ((250, 120), 25, ORANGE), ((420, 110), 28, YELLOW), ((550, 300), 30, CRIMSON)]
    for c, r, col in fruits:
        disc(img, c, r, col)
    disc(img, (150, 350), 30, UNRIPE)  # green fruit on green leaves: not found (documented)
    disc(img, (350, 350), 30, WHITE)   # e.g. a tennis ball
    det = ColorSegmenter(ColorConfig())(as_frame(img))
    assert len(det) == len(fruits)
    assert det.masks.shape == (4, 480, 640) and det.masks.dtype == bool
    assert det.boxes_xyxy.dtype == np.float32 and det.classes.dtype == np.int32 and det.class_names == {0: "fruit"}
    for c, r, _ in fruits:
        gt = disc_mask(img.shape, c, r)
        best = max(mask_iou(m, gt) for m in det.masks)
        assert best > 0.9
    k = int(np.argmax([m[100, 100] for m in det.masks]))
    assert np.allclose(det.boxes_xyxy[k], [70, 70, 131, 131], atol=2)
    assert ((det.scores > 0) & (det.scores <= 1)).all()


def test_touching_fruits_are_split():
    img = scene()
    a, b = (200, 240), (252, 240)  # r 30: they overlap by 8 px, a visible neck
    disc(disc(img, a, 30, RED), b, 30, RED)
    for x in (420, 466, 512):  # a row of three, r 25, 46 px apart
        disc(img, (x, 240), 25, RED)
    det = ColorSegmenter(ColorConfig(split_touching=False))(as_frame(img))
    assert len(det) == 2
    det = ColorSegmenter(ColorConfig())(as_frame(img))
    assert len(det) == 5
    for centre, r in ((a, 30), (b, 30)):
        gt = disc_mask(img.shape, centre, r)
        m = det.masks[int(np.argmax([m[centre[1], centre[0]] for m in det.masks]))]
        assert mask_iou(m, gt) > 0.8
    assert not (det.masks.sum(axis=0) > 1).any()  # parts do not overlap


def test_one_fruit_is_not_split():
    img = scene()
    cv2.ellipse(img, (200, 240), (60, 30), 20, 0, 360, RED, thickness=-1)  # elongated fruit
    disc(disc(img, (450, 240), 30, RED), (470, 240), 30, RED)  # heavy overlap: no neck, one instance
    img[230:236, 195:205] = WHITE  # specular highlight: a hole that is filled
    det = ColorSegmenter(ColorConfig())(as_frame(img))
    assert len(det) == 2
    k = int(np.argmax([m[240, 200] for m in det.masks]))
    assert det.masks[k][232, 200]  # the highlight is inside the mask
    assert abs(det.masks[k].sum() / (np.pi * 60 * 30) - 1) < 0.05


def test_small_blobs_and_speckle_dropped():
    img = scene()
    disc(img, (100, 100), 5, RED)  # ~80 px < min_area_px 150
    rng = np.random.default_rng(3)
    ys, xs = rng.integers(0, 480, 300), rng.integers(0, 640, 300)
    img[ys, xs] = RED  # isolated red pixels
    disc(img, (400, 300), 20, RED)
    det = ColorSegmenter(ColorConfig(min_area_px=150))(as_frame(img))
    assert len(det) == 1
    assert det.masks[0][300, 400]


def test_empty_scene_and_border_fruit():
    det = ColorSegmenter(ColorConfig())(as_frame(scene(240, 320)))
    assert len(det) == 0 and det.masks.shape == (0, 240, 320) and det.class_names == {0: "fruit"}
    img = disc(scene(240, 320), (0, 0), 40, RED)  # a quarter disc in the corner
    det = ColorSegmenter(ColorConfig())(as_frame(img))
    assert len(det) == 1 and det.masks[0][0, 0] and det.boxes_xyxy[0][0] == 0 and det.boxes_xyxy[0][1] == 0


def test_thresholds_are_configurable():
    img = disc(scene(), (300, 240), 30, (150, 110, 100))  # dull brownish red: saturation ~85
    assert len(ColorSegmenter(ColorConfig())(as_frame(img))) == 0
    assert len(ColorSegmenter(ColorConfig(min_saturation=60))(as_frame(img))) == 1
    img = disc(scene(), (300, 240), 30, CRIMSON)  # hue ~339 degrees
    assert len(ColorSegmenter(ColorConfig(hue_wrap_min_deg=350))(as_frame(img))) == 0
    with pytest.raises(ConfigError, match="min_saturation"):
        ColorSegmenter(ColorConfig(min_saturation=300))
    with pytest.raises(ConfigError, match="min_area_px"):
        ColorSegmenter(ColorConfig(min_area_px=0))


def test_factory_builds_the_color_segmenter(tmp_path):
    cfg = SegmentationConfig(method="color")
    cfg.color.min_saturation = 70
    cfg.color.split_touching = False
    seg = make_segmenter(cfg, types.SimpleNamespace(masks_dir=tmp_path))
    assert isinstance(seg, ColorSegmenter) and seg.min_saturation == 70 and not seg.split_touching
    assert seg.hue_wrap_min_deg == cfg.color.hue_wrap_min_deg


@needs_shared(ORCHARD)
def test_orchard_frame_recall():
    """Real red apples: at least 80% of the 26 annotated apples get a box with IoU >= 0.5 (measured: 23 of 26)."""
    from fruittrack.io import read_rgb

    with open(ORCHARD / "boxes.csv") as f:
        rows = list(csv.DictReader(f))
    boxes = {r["id"]: [float(r["x"]), float(r["y"]), float(r["x"]) + float(r["w"]), float(r["y"]) + float(r["h"])]
             for r in rows}
    det = ColorSegmenter(ColorConfig())(read_rgb(ORCHARD / "rgb" / "000000.png"))

    def best_iou(gt):
        gt, b = np.asarray(gt, float), det.boxes_xyxy.astype(float)
        iw = np.clip(np.minimum(gt[:, None, 2], b[None, :, 2]) - np.maximum(gt[:, None, 0], b[None, :, 0]), 0, None)
        ih = np.clip(np.minimum(gt[:, None, 3], b[None, :, 3]) - np.maximum(gt[:, None, 1], b[None, :, 1]), 0, None)
        inter = iw * ih
        union = (((gt[:, 2] - gt[:, 0]) * (gt[:, 3] - gt[:, 1]))[:, None]
                 + ((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]))[None, :] - inter)
        return (inter / union).max(axis=1)

    apples = [v for k, v in boxes.items() if k not in ("18", "19")]  # 18, 19: tennis balls
    assert len(apples) == 26
    found = (best_iou(apples) >= 0.5).sum()
    assert found >= 0.8 * len(apples), f"found {found} of {len(apples)}"
    assert (best_iou([boxes["18"], boxes["19"]]) < 0.1).all()  # white balls are never fruit
