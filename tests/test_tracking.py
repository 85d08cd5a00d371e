import numpy as np
import pytest

from fruittrack.tracking import Centers3DTracker, PreviousFrameTracker, greedy_one_to_one, merge_fragments

from helpers import observations as obs


def test_centers3d_keeps_ids_within_gate_and_founds_new_ones():
    tr = Centers3DTracker(gate_m=0.07, update="overwrite")
    a = tr.step(obs(0, [[0, 0, 0], [0.5, 0, 0]]))
    b = tr.step(obs(1, [[0.5, 0.02, 0], [0.01, 0, 0], [1.0, 0, 0]]))
    assert list(a) == [1, 2]
    assert list(b) == [2, 1, 3]
    c = tr.step(obs(2, [[0.2, 0, 0]]))  # beyond every gate -> new
    assert list(c) == [4]
    t1 = tr.book.tracks[1]
    assert t1.n_observations == 2 and t1.first_frame == 0 and t1.last_frame == 1
    np.testing.assert_allclose(t1.centroid, [0.01, 0, 0])  # overwrite rule


def test_no_two_detections_of_one_frame_share_an_id():
    tr = Centers3DTracker(gate_m=0.07, update="overwrite")
    tr.step(obs(0, [[0, 0, 0]]))
    ids = tr.step(obs(1, [[0.03, 0, 0], [0.01, 0, 0]]))
    assert sorted(ids) == [1, 2] and ids[1] == 1  # the nearer one keeps the id


def test_cma_update_is_running_mean():
    tr = Centers3DTracker(gate_m=0.07, update="cma")
    for f, x in enumerate([0.0, 0.02, 0.04]):
        tr.step(obs(f, [[x, 0, 0]]))
    np.testing.assert_allclose(tr.book.tracks[1].centroid, [0.02, 0, 0])


def test_greedy_one_to_one_is_deterministic_on_ties():
    cost = np.array([[1.0, 1.0], [1.0, 1.0]])
    assert greedy_one_to_one(cost, 2.0) == [(0, 0), (1, 1)]
    assert greedy_one_to_one(cost, 0.5) == []


def test_2d_baselines_match_previous_frame_only():
    tr = PreviousFrameTracker("centers2d", gate_px=17.32, min_iou=0.1, update="overwrite")
    a = tr.step(obs(0, [[0, 0, 0]], [[100, 100, 120, 120]]))
    b = tr.step(obs(1, [[0, 0, 0]], [[110, 100, 130, 120]]))  # centre moved 10 px
    c = tr.step(obs(2, [[0, 0, 0]], [[150, 100, 170, 120]]))  # moved 40 px
    assert a[0] == b[0] != c[0]
    tr = PreviousFrameTracker("iou", gate_px=17.32, min_iou=0.1, update="overwrite")
    a = tr.step(obs(0, [[0, 0, 0]], [[0, 0, 10, 10]]))
    b = tr.step(obs(1, [[0, 0, 0]], [[5, 0, 15, 10]]))  # IoU 1/3
    c = tr.step(obs(2, [[0, 0, 0]], [[14, 0, 24, 10]]))  # IoU 1/19 < 0.1
    assert a[0] == b[0] != c[0]


def test_merge_fragments_joins_disjoint_nearby_tracks_only():
    tr = Centers3DTracker(gate_m=0.05, update="overwrite")
    tr.step(obs(0, [[1, 0, 0]]))
    tr.step(obs(1, [[1.04, 0, 0]]))
    tr.step(obs(2, [[0.985, 0, 0]]))  # 5.5 cm from the overwritten centroid: a new track 2
    tr.step(obs(3, [[0.3, 0, 0], [0.32, 0, 0]]))  # two fruits seen together (tracks 3, 4): never joined
    assert len(tr.book.tracks) == 4
    joins = merge_fragments(list(tr.book.tracks.values()), 0.05)
    assert joins == {2: 1}


def test_finish_joins_fragments_only_when_asked_and_groups_their_tracks():
    from fruittrack.config import TrackingConfig
    from fruittrack.tracking import make_tracker

    for merge_gate_m, lut in ((0.05, {2: 1}), (None, {})):
        tr = Centers3DTracker(gate_m=0.05, update="overwrite", merge_gate_m=merge_gate_m)
        for f, x in enumerate([1.0, 1.04, 0.985]):  # the third is 5.5 cm from the overwritten centroid: track 2
            tr.step(obs(f, [[x, 0, 0]]))
        res = tr.finish()
        assert res.lut == lut and list(res.final_ids) == sorted({1, 2} - set(lut))
        assert [t.n_observations for t in res.fruits()] == ([3] if lut else [2, 1])
    tr = make_tracker(TrackingConfig(method="iou"))  # the 2D baselines join fragments with the 3D gate too
    tr.step(obs(0, [[1.0, 0, 0]], [[0, 0, 10, 10]]))
    tr.step(obs(1, [[1.01, 0, 0]], [[50, 0, 60, 10]]))  # no box overlap: a new track, 1 cm away in 3D
    assert tr.finish().lut == ({2: 1} if TrackingConfig().merge_fragments else {})
