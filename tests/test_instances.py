"""From detections to fruit observations (fruittrack.instances) on a synthetic frame, against hand computation."""

import numpy as np
import pytest

from fruittrack.instances import FrameObservations, observe_instances, paint_labels
from fruittrack.segmentation.base import Detections, boxes_from_windows, mask_windows

H, W = 40, 60
K = np.array([[100.0, 0, 30], [0, 100.0, 20], [0, 0, 1]])
T_WORLD_FROM_BASE = np.eye(4)
T_WORLD_FROM_BASE[:3, 3] = [1.0, 2.0, 3.0]


def frame():
    """Four instances: a full square at 0.8 m, a ring on the right border (its centre pixel is the hole) at 0.5 m on
    its left half and 0.75 m on its right half, one behind the fruit gate (1.5 m) and one without valid depth."""
    masks = np.zeros((4, H, W), bool)
    depth = np.zeros((H, W), np.float32)
    rgb = np.zeros((H, W, 3), np.uint8)
    masks[0, 10:20, 20:30] = True
    depth[10:20, 20:30] = 0.8
    rgb[10:20, 20:30] = (200, 50, 30)
    masks[1, 5:15, 50:60] = True
    masks[1, 8:12, 53:57] = False  # the hole holds the box centre (u 55, v 10)
    depth[5:15, 50:55] = 0.5
    depth[5:15, 55:60] = 0.75
    masks[2, 25:30, 5:10] = True
    depth[25:30, 5:10] = 1.5
    masks[3, 30:35, 30:35] = True  # depth 0 (invalid)
    windows = mask_windows(masks)
    det = Detections(masks, boxes_from_windows(windows), np.array([0.9, 0.8, 0.7, 0.6], np.float32),
                     np.zeros(4, np.int32), windows=windows)
    return det, depth, rgb


def observe(centroid="surface"):
    det, depth, rgb = frame()
    return observe_instances(det, depth, K, T_WORLD_FROM_BASE, np.eye(4), 7, 0.4, 1.0, centroid, rgb)


def test_observations_of_a_synthetic_frame_by_hand():
    obs, keep = observe()
    assert isinstance(obs, FrameObservations) and len(obs) == 2 and obs.frame_index == 7
    assert list(keep) == [0, 1]  # behind the gate and without depth: dropped
    assert [int(m.sum()) for m in obs.masks] == [100, 84]  # 10 x 10; 10 x 10 minus the 4 x 4 hole
    np.testing.assert_array_equal(obs.boxes_xyxy, [[20, 10, 30, 20], [50, 5, 60, 15]])
    # square: its box centre (25, 15) is on the mask at 0.8 m
    p0 = np.array([(25 - 30) * 0.8 / 100, (15 - 20) * 0.8 / 100, 0.8])
    # ring: (55, 10) is the hole, so the mask's median depth, (0.5 + 0.75) / 2 over 42 + 42 pixels
    p1 = np.array([(55 - 30) * 0.625 / 100, (10 - 20) * 0.625 / 100, 0.625])
    np.testing.assert_allclose(obs.centroids_world, [p0 + [1, 2, 3], p1 + [1, 2, 3]], atol=1e-6)
    # silhouette diameter w z / (f - w / 2), w = sqrt(10 * 10) px
    np.testing.assert_allclose(obs.diameters_m, [10 * 0.8 / 95, 10 * 0.625 / 95], rtol=1e-6)
    assert list(obs.touches_border) == [False, True]  # x2 = 60 is the image border
    np.testing.assert_allclose(obs.colors_rgb[0], [200, 50, 30])
    np.testing.assert_array_equal(obs.T_world_from_base, T_WORLD_FROM_BASE)


def test_center_rule_moves_the_surface_point_one_radius_along_the_ray():
    surface, _ = observe()
    center, _ = observe("center")
    p_cam = surface.centroids_world[0] - [1, 2, 3]
    expect = p_cam * (1 + 0.5 * surface.diameters_m[0] / np.linalg.norm(p_cam))
    np.testing.assert_allclose(center.centroids_world[0] - [1, 2, 3], expect, atol=1e-9)
    assert np.linalg.norm(center.centroids_world[0] - surface.centroids_world[0]) == pytest.approx(
        surface.diameters_m[0] / 2)


def test_paint_labels_the_more_confident_mask_wins_overlaps():
    masks = np.zeros((2, 4, 4), bool)
    masks[0, :2, :3] = True
    masks[1, 1:3, 1:4] = True
    out = paint_labels(masks, np.array([5, 9]), np.array([0.4, 0.9]), (4, 4))
    assert out[1, 1] == 9 and out[0, 0] == 5 and out[3, 3] == 0
    out = paint_labels(masks, np.array([5, 9]), np.array([0.9, 0.4]), (4, 4))
    assert out[1, 1] == 5 and out[2, 3] == 9
