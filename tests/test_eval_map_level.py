"""Table I: sphere IoU, pred2gt association and the TN/FN/TPM/WPM/FP classification."""

import numpy as np
import pytest

from fruittrack.evaluation import Spheres, associate_spheres, evaluate_map_association, instance_spheres, sphere_iou
from fruittrack.evaluation.map_level import classify_map_associations


def V(r):
    return 4 / 3 * np.pi * r**3


def test_sphere_iou_analytic_cases():
    c0 = np.zeros((1, 3))
    assert sphere_iou(c0, [1.0], c0, [1.0])[0, 0] == pytest.approx(1.0)
    assert sphere_iou(c0, [1.0], [[3.0, 0, 0]], [1.0])[0, 0] == 0.0  # disjoint
    assert sphere_iou(c0, [1.0], [[2.0, 0, 0]], [1.0])[0, 0] == pytest.approx(0.0)  # touching
    assert sphere_iou(c0, [1.0], [[0.2, 0, 0]], [0.5])[0, 0] == pytest.approx(V(0.5) / V(1.0))  # inside
    # equal unit spheres at distance 1: lens volume 5*pi/12
    lens = 5 * np.pi / 12
    assert sphere_iou(c0, [1.0], [[1.0, 0, 0]], [1.0])[0, 0] == pytest.approx(lens / (2 * V(1.0) - lens))
    assert sphere_iou(c0, [0.0], c0, [0.0])[0, 0] == 0.0  # degenerate: empty union


def test_instance_spheres_centre_and_radius():
    pts = np.array([[0, 0, 0], [2, 0, 0], [5, 5, 5], [9, 9, 9.0]])
    s = instance_spheres(pts, np.array([3, 3, 0, 4]))
    assert s.ids.tolist() == [3, 4]
    assert s.centers[0].tolist() == [1, 0, 0] and s.radii.tolist() == [1.0, 0.0]
    assert len(instance_spheres(pts, np.zeros(4))) == 0


def S(ids, centers, r=0.04):
    return Spheres(np.array(ids), np.array(centers, float), np.full(len(ids), r), np.ones(len(ids), int))


def test_associate_threshold_and_conflicts():
    pred = S([7, 8], [[0.005, 0, 0], [1, 1, 1]])
    gt = S([1, 2], [[0, 0, 0], [0.02, 0, 0]])
    # both GT spheres pick pred 7 (IoU 0.83 and 0.57); the higher IoU keeps it (the reference: the last GT)
    assert associate_spheres(pred, gt, 0.25) == {7: 1}
    assert associate_spheres(pred, S([1], [[0.06, 0, 0]]), 0.25) == {}  # IoU too low
    assert associate_spheres(S([], np.zeros((0, 3))), gt) == {}


def test_classification_every_case():
    ref = {10: 1, 11: 2, 12: 3}
    cur = {10: 1,  # TPM
           11: 3,  # WPM (3 is in the reference, matched to 12)
           12: 9,  # FP (pred known, gt 9 not in the reference)
           20: 8,  # TN: new pred id, new fruit
           21: 2}  # FN: new pred id for a fruit the reference knew
    assert classify_map_associations(cur, ref) == {"tpm": 1, "wpm": 1, "tn": 1, "fn": 1, "fp": 1}


def test_map_result_accuracy_eq1_vs_reference_total():
    r = 0.04
    ref_gt = S([1, 2, 3], [[0, 0, 0], [1, 0, 0], [2, 0, 0]], r)
    ref_pred = S([10, 11, 12], [[0, 0, 0], [1, 0, 0], [2, 0, 0]], r)
    # current: fruit 3 harvested, fruit 4 new
    gt = S([1, 2, 4], [[0, 0, 0], [1, 0, 0], [3, 0, 0]], r)
    pred = S([10, 30, 31], [[0, 0, 0], [1, 0, 0], [3, 0, 0]], r)  # 10 TPM, 30 on fruit 2 is FN, 31 on new 4 is TN
    m = evaluate_map_association(pred, gt, ref_pred, ref_gt, 0.25)
    assert (m.tpm, m.wpm, m.tn, m.fn, m.fp) == (1, 0, 1, 1, 0)
    assert m.accuracy == pytest.approx((1 + 1) / (1 + 0 + 1))  # Eq. (1): 1.0
    assert m.accuracy_total == pytest.approx(2 / 3)
    assert m.precision == pytest.approx(1.0) and m.recall == pytest.approx(0.5)
    assert m.f1 == pytest.approx(2 / 3)
    empty = evaluate_map_association(S([], np.zeros((0, 3))), gt, ref_pred, ref_gt)
    assert empty.total == 0 and empty.accuracy is None and empty.f1 is None
