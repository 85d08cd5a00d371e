"""Table III/IV figures on hand-built masks whose right answer is known by hand."""

import numpy as np
import pytest

from fruittrack.evaluation import (evaluate_detection, evaluate_inter_association, evaluate_intra_association,
                                   frame_instances, gt_to_pred_mapping, match_frame, match_frames)

H, W = 20, 30


def mask(*rects):
    """rects: (id, y0, y1, x0, x1) painted in order."""
    m = np.zeros((H, W), np.int32)
    for i, y0, y1, x0, x1 in rects:
        m[y0:y1, x0:x1] = i
    return m


A = (1, 2, 6, 2, 6)  # GT fruit 1: 4x4 at (2,2)
B = (2, 10, 14, 10, 14)  # GT fruit 2
C = (3, 2, 6, 20, 24)  # GT fruit 3


def relabel(rect, new_id, dy=0, dx=0):
    _, y0, y1, x0, x1 = rect
    return (new_id, y0 + dy, y1 + dy, x0 + dx, x1 + dx)


def test_frame_instances_boxes_areas_overlap():
    gt = mask(A, B)
    pred = mask(relabel(A, 7, dx=1), (9, 15, 17, 0, 3))
    f = frame_instances(gt, pred)
    assert f.gt_ids.tolist() == [1, 2] and f.pred_ids.tolist() == [7, 9]
    assert f.gt_areas.tolist() == [16, 16] and f.pred_areas.tolist() == [16, 6]
    assert f.gt_boxes[0].tolist() == [2, 2, 4, 4]
    assert f.pred_boxes[1].tolist() == [0, 15, 3, 2]
    assert f.overlap.tolist() == [[12, 0], [0, 0]]
    assert f.pred_background.tolist() == [4, 6]
    assert f.mask_iou()[0, 0] == pytest.approx(12 / 20)
    assert f.box_iou()[0, 0] == pytest.approx(12 / 20)


def test_match_counts_tp_fp_fn_and_background_prediction():
    gt = mask(A, B, C)
    # 5 matches A, 6 matches B, 8 lies mostly on background (covers 4 px of C, 12 px of background)
    pred = mask(relabel(A, 5), relabel(B, 6), (8, 2, 6, 22, 30))
    m = match_frame(frame_instances(gt, pred))
    assert dict(zip(m.gt_ids.tolist(), m.pred_ids.tolist())) == {1: 5, 2: 6}
    assert (m.tp, m.fp, m.fn, m.fp_background) == (2, 1, 1, 1)
    d = evaluate_detection([m])
    assert d.accuracy == pytest.approx(2 / 4)
    assert d.precision == pytest.approx(2 / 3)
    assert d.recall == pytest.approx(2 / 3)
    assert d.f1 == pytest.approx(4 / 6)


def test_half_on_background_is_fp_tie_goes_to_background():
    gt = mask(A)
    pred = mask((4, 2, 6, 4, 8))  # 8 px on fruit 1, 8 px on background
    m = match_frame(frame_instances(gt, pred))
    assert (m.tp, m.fp, m.fn) == (0, 1, 1)


def test_duplicate_predictions_rule():
    gt = mask((1, 0, 10, 0, 10))
    pred = mask((5, 0, 10, 0, 6), (6, 0, 10, 6, 10))  # two predictions on one fruit, 5 overlaps more
    f = frame_instances(gt, pred)
    m = match_frame(f, "fp")
    assert m.pred_ids.tolist() == [5]
    assert (m.tp, m.fp, m.fn, m.duplicates) == (1, 1, 0, 1)
    m = match_frame(f, "ignore")
    assert (m.tp, m.fp, m.fn, m.duplicates) == (1, 0, 0, 1)
    d = evaluate_detection([m])
    assert d.duplicates_rule == "ignore" and d.precision == 1.0 and d.duplicates == 1
    with pytest.raises(ValueError):
        match_frame(f, "maybe")


def test_empty_frames_no_predictions_and_all_wrong():
    empty = match_frame(frame_instances(np.zeros((H, W), int), np.zeros((H, W), int)))
    assert (empty.tp, empty.fp, empty.fn) == (0, 0, 0)
    nopred = match_frame(frame_instances(mask(A, B), np.zeros((H, W), int)))
    assert (nopred.tp, nopred.fp, nopred.fn) == (0, 0, 2)
    wrong = match_frame(frame_instances(mask(A), mask((3, 14, 18, 20, 28))))
    assert (wrong.tp, wrong.fp, wrong.fn) == (0, 1, 1)
    d = evaluate_detection([empty])
    assert d.accuracy is None and d.precision is None and d.recall is None and d.f1 is None
    d = evaluate_detection([empty, nopred, wrong])
    assert (d.tp, d.fp, d.fn) == (0, 1, 3) and d.accuracy == 0 and d.precision == 0 and d.recall == 0
    a = evaluate_intra_association(match_frames([]))
    assert a.recall is None and a.f1 is None


def test_intra_association_id_switch_and_regap():
    seq = [
        (mask(A, B), mask(relabel(A, 10), relabel(B, 20))),  # first sighting: not counted
        (mask(A, B), mask(relabel(A, 10), relabel(B, 21))),  # A TP, B switch -> FN
        (mask(B), mask(relabel(B, 21))),  # B TP (compares with the last id, 21)
        (mask(), mask()),  # empty frame
        (mask(A, B), mask(relabel(A, 10), relabel(B, 21))),  # A re-seen after a gap with its id: TP; B TP
        (mask(A), mask(relabel(A, 11))),  # A switches: FN
    ]
    matches = match_frames(frame_instances(g, p) for g, p in seq)
    a = evaluate_intra_association(matches)
    assert (a.tp, a.fn) == (4, 2)
    assert a.recall == pytest.approx(4 / 6)
    assert a.f1 == pytest.approx(8 / 10)
    assert gt_to_pred_mapping(matches) == {1: 10, 2: 21}


def test_mapping_tie_takes_lowest_id():
    seq = [(mask(A), mask(relabel(A, 9))), (mask(A), mask(relabel(A, 4)))]
    assert gt_to_pred_mapping(match_frames(frame_instances(g, p) for g, p in seq)) == {1: 4}


def test_inter_association_new_fruit_ignored_background_prediction_is_fp():
    ref = match_frames(frame_instances(g, p) for g, p in [
        (mask(A, B), mask(relabel(A, 10), relabel(B, 20))),
        (mask(A, B), mask(relabel(A, 10), relabel(B, 20))),
        (mask(A), mask(relabel(A, 12))),
    ])
    mapping = gt_to_pred_mapping(ref)
    assert mapping == {1: 10, 2: 20}
    cur = match_frames(frame_instances(g, p) for g, p in [
        # A keeps its reference id (TP), B gets a fresh id (FN), C is new in session 2 (ignored),
        # 99 lies on background: FP in detection, never a TP
        (mask(A, B, C), mask(relabel(A, 10), relabel(B, 30), relabel(C, 40), (99, 15, 19, 25, 29))),
        (mask(A, C), mask(relabel(A, 10), relabel(C, 40))),
    ])
    r = evaluate_inter_association(cur, mapping)
    assert (r.tp, r.fn, r.ignored, r.new_fruits, r.fruits_evaluated, r.reference_fruits) == (2, 1, 2, 1, 2, 2)
    assert r.recall == pytest.approx(2 / 3)
    assert r.f1 == pytest.approx(4 / 5)
    d = evaluate_detection(cur)
    assert (d.tp, d.fp, d.fn) == (5, 1, 0)


def test_ignored_gt_instances_are_neither_fn_nor_fp():
    gt = mask(A, B, C)
    # 5 on A; 6 on the ignored B: dropped; 7 covers C (16 px) and 4 px of B: kept, its 4 px on B count as background
    pred = mask(relabel(A, 5), relabel(B, 6), (7, 2, 6, 20, 24), (7, 10, 11, 10, 14))
    f = frame_instances(gt, pred, ignore_gt={2})
    assert f.gt_ids.tolist() == [1, 3] and f.pred_ids.tolist() == [5, 7]
    assert (f.ignored_gt, f.ignored_pred) == (1, 1)
    assert f.pred_background.tolist() == [0, 4]
    m = match_frame(f)
    assert (m.tp, m.fp, m.fn) == (2, 0, 0)
    assert frame_instances(gt, pred, ignore_gt={9}).gt_ids.tolist() == [1, 2, 3]
