"""Counting and trajectory metrics on hand-built cases."""

import numpy as np
import pytest

from fruittrack.errors import InputError
from fruittrack.evaluation import evaluate_counting, evaluate_trajectory, frame_instances, match_frames
from fruittrack.evaluation.counting import read_gt_fruits
from fruittrack.geometry import make_T, quat_xyzw_to_R


def m(*rects, shape=(10, 40)):
    a = np.zeros(shape, np.int32)
    for i, x0 in rects:
        a[2:6, x0:x0 + 4] = i
    return a


def test_counting_breakdown_and_relative_error():
    # GT fruits 1, 2, 3. Pred: 10 tracks 1 (re-identified later as 11: a double count), 2 never detected,
    # 12 tracks 3, 50 is spurious (background).
    seq = [(m((1, 0), (2, 10), (3, 20)), m((10, 0), (12, 20), (50, 32))),
           (m((1, 0), (3, 20)), m((11, 0), (12, 20))),
           (m((1, 0)), m((11, 0)))]
    frames = [frame_instances(g, p) for g, p in seq]
    c = evaluate_counting(frames, match_frames(frames), n_observations=np.array([1, 2, 2, 1, 5]), min_observations=2)
    assert (c.gt_count, c.gt_source, c.pred_ids_in_masks) == (3, "masks", 4)
    assert (c.missed_fruits, c.duplicate_tracks, c.spurious_tracks) == (1, 1, 1)
    assert c.pred_ids_in_masks == c.gt_count - c.missed_fruits + c.duplicate_tracks + c.spurious_tracks
    assert (c.pred_count, c.pred_source, c.pred_count_confirmed) == (5, "fruits.csv", 3)
    assert c.relative_error == pytest.approx(2 / 3) and c.relative_error_confirmed == pytest.approx(0.0)
    # without fruits.csv, the predicted count is the distinct ids in the masks
    c = evaluate_counting(frames, match_frames(frames))
    assert (c.pred_count, c.pred_source, c.pred_count_confirmed) == (4, "masks", None)


def test_counting_from_gt_fruits_csv(tmp_path):
    p = tmp_path / "gt_fruits.csv"
    p.write_text("id,x,y,z,diameter_m,color,status\n1,0,0,0,0.08,red,present\n2,0,0,0,0.07,green,new\n"
                 "3,0,0,0,0.08,red,harvested\n")
    gt = read_gt_fruits(p)
    c = evaluate_counting(n_observations=np.array([3, 3, 1]), gt_fruits=gt, min_observations=3)
    assert (c.gt_count, c.gt_source, c.gt_count_fruits_csv) == (2, "gt_fruits.csv", 2)
    assert c.relative_error == pytest.approx(0.5) and c.relative_error_confirmed == pytest.approx(0.0)
    assert evaluate_counting().gt_count is None and evaluate_counting().relative_error is None
    p.write_text("id,x,y,z,diameter_m,color,status\n1,0,0,0,0.08,red,eaten\n")
    with pytest.raises(InputError, match="eaten"):
        read_gt_fruits(p)
    p.write_text("id,x\n1,0\n")
    with pytest.raises(InputError, match="header"):
        read_gt_fruits(p)


def straight(n=41, step=0.1, yaw_deg=0.0):
    R = quat_xyzw_to_R(np.array([0, 0, np.sin(np.radians(yaw_deg) / 2), np.cos(np.radians(yaw_deg) / 2)]))
    return np.stack([make_T(R, [k * step, 0.0, 1.0]) for k in range(n)])


def test_trajectory_perfect_and_rigidly_moved():
    gt = straight()
    r = evaluate_trajectory(gt, gt.copy(), [1.0, 2.0, 10.0], 10)
    assert r.ate_rmse_m == pytest.approx(0, abs=1e-9) and r.rpe_trans_rmse_m == pytest.approx(0, abs=1e-9)
    assert r.drift_m == pytest.approx(0, abs=1e-9) and r.path_length_m == pytest.approx(4.0)
    assert set(r.kitti_segments) == {"1", "2"}  # no 10 m segment on a 4 m path
    assert r.kitti_segments["1"]["segments"] == 3  # starts 0, 10, 20 (frame 30 + 1 m would be beyond the end)
    # the same trajectory in another world frame: ATE (Umeyama) and drift (first-pose alignment) are zero.
    # (A curve: on a straight line the positions leave the rotation about the line free, so ARE is ill-defined.)
    gt = gt.copy()
    gt[:, 1, 3] = 0.3 * np.sin(np.arange(len(gt)) / 6)
    W = make_T(quat_xyzw_to_R(np.array([0.1, 0.2, 0.3, 0.9])), [5, -2, 1])
    r = evaluate_trajectory(gt, W[None] @ gt)
    assert r.ate_rmse_m == pytest.approx(0, abs=1e-9) and r.are_rmse_deg == pytest.approx(0, abs=1e-5)
    assert r.drift_m == pytest.approx(0, abs=1e-9) and r.rpe_rot_rmse_deg == pytest.approx(0, abs=1e-5)
    # a straight row in another world frame: ARE stays 0 (orientation alignment, not the positions' Umeyama)
    line = straight()
    r = evaluate_trajectory(line, W[None] @ line)
    assert r.ate_rmse_m == pytest.approx(0, abs=1e-9) and r.are_rmse_deg == pytest.approx(0, abs=1e-6)
    assert r.rpe_rot_mean_deg == pytest.approx(0, abs=1e-6)


def test_are_known_value():
    gt = straight(n=10)
    pred = gt.copy()
    Rz2 = quat_xyzw_to_R(np.array([0, 0, np.sin(np.radians(1.0)), np.cos(np.radians(1.0))]))  # 2 deg yaw
    pred[::2, :3, :3] = pred[::2, :3, :3] @ Rz2  # every other frame off by 2 deg: best alignment is 1 deg
    r = evaluate_trajectory(gt, pred)
    assert r.are_rmse_deg == pytest.approx(1.0, abs=1e-6)
    assert r.rpe_rot_mean_deg == pytest.approx(2.0, abs=1e-6)


def test_trajectory_scale_error_known_values():
    gt = straight(n=11, step=0.1)  # 1 m
    pred = gt.copy()
    pred[:, 0, 3] *= 1.1  # 10 % too long: every step 1 cm too long
    r = evaluate_trajectory(gt, pred, [0.5], 5)
    assert r.rpe_trans_mean_m == pytest.approx(0.01) and r.rpe_trans_rmse_m == pytest.approx(0.01)
    assert r.drift_m == pytest.approx(0.1) and r.drift_percent == pytest.approx(10.0)
    # segments from frames 0 and 5: the end is the first frame beyond 0.5 m, 6 steps: 6 cm over 0.5 m
    assert r.kitti_segments["0.5"]["segments"] == 1
    assert r.kitti_trans_percent == pytest.approx(100 * 0.06 / 0.5)
    # Umeyama without scale centres the error: positions error 1.1*x - x - mean = 0.1*(x - 0.5)
    x = np.arange(11) * 0.1
    assert r.ate_rmse_m == pytest.approx(np.sqrt(np.mean((0.1 * (x - 0.5)) ** 2)))


def test_trajectory_rejects_bad_shapes():
    with pytest.raises(ValueError):
        evaluate_trajectory(straight(5), straight(4))
    with pytest.raises(ValueError):
        evaluate_trajectory(straight(1), straight(1))
