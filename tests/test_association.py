"""Inter-session association (fruittrack.association): the assignment rules and the associators."""

from dataclasses import replace

import numpy as np
import pytest

from fruittrack.association import GreedyAssociator, HungarianAssociator, hungarian_gated
from fruittrack.config import AssociationConfig, TrackingConfig

from helpers import observations as obs

T = TrackingConfig(gate_m=0.07)  # the intra-session gate of these cases (the inter-session one: the default 0.2345)


def A(**settings) -> AssociationConfig:
    return replace(AssociationConfig(), **settings)


def test_hungarian_gated_minimises_cost_with_unpaired_penalty():
    cost = np.array([[0.1, 0.2], [0.15, 9.0]])
    assert sorted(hungarian_gated(cost, 1.0)) == [(0, 1), (1, 0)]  # 0.35 < 0.1 + two unpaired (1.0)
    # a far second pair is not forced: the near pair (0.03) beats two pairs of 0.15 + 0.17
    cost = np.array([[0.03, 0.15], [0.17, 9.0]])
    assert hungarian_gated(cost, 0.2345) == [(0, 0)]
    assert hungarian_gated(cost, 0.02) == []
    assert hungarian_gated(np.zeros((0, 3)), 1.0) == []


def test_inter_session_ids_reference_new_and_missing():
    ref_ids = np.array([1, 2, 5])
    ref_c = np.array([[0, 0, 0], [0.5, 0, 0], [2.0, 0, 0]])
    for mode in (HungarianAssociator, GreedyAssociator):
        a = mode(ref_ids, ref_c, A(), T)
        a.step(obs(0, [[0.1, 0, 0], [0.55, 0.05, 0]]))
        a.step(obs(1, [[0.11, 0, 0], [1.2, 0, 0]]))  # a new fruit far from all references
        a.step(obs(2, [[1.21, 0, 0]]))
        res = a.finish()
        assert set(res.final_ids) == {1, 2, 6}, mode
        assert res.status[6] == "new" and res.status[1] == "matched"
        assert list(res.missing_ref_ids) == [5]


def test_adaptive_gate_tukey_fence_with_floor():
    from fruittrack.association import adaptive_gate

    d = np.array([0.01, 0.02, 0.02, 0.03, 0.03, 0.03, 0.04, 0.04, 0.05, 0.06, 0.18])
    q1, q3 = np.percentile(d, [25, 75])
    assert adaptive_gate(d, 0.2345, 10) == pytest.approx(q3 + 3 * (q3 - q1))
    assert adaptive_gate(d, 0.2345, 10) < 0.18  # the far pair is refused
    assert adaptive_gate(d[:5], 0.2345, 10) == 0.2345  # too few pairs to judge
    assert adaptive_gate(d * 0.01, 0.2345, 10, floor=0.07) == 0.07
    assert adaptive_gate(d * 10, 0.2345, 10) == 0.2345


def test_distance_ratio_leaves_a_fruit_with_a_close_rival_unmatched():
    from fruittrack.association import distinct_pairs

    cost = np.array([[0.05, 0.06], [0.30, 0.02]])
    assert distinct_pairs(cost, [(0, 0), (1, 1)], 1.0) == [(0, 0), (1, 1)]
    # row 0's rival (0.06) is within 1/0.7 of its pair (0.05); pair (1, 1) has no rival nearer than 0.06 / 0.02
    assert distinct_pairs(cost, [(0, 0), (1, 1)], 0.7) == [(1, 1)]
    assert distinct_pairs(cost[:1, :1], [(0, 0)], 0.5) == [(0, 0)]  # nothing to compare with
    ref_ids, ref_c = np.array([1, 2]), np.array([[0.0, 0, 0], [0.12, 0, 0]])
    for ratio, expect in ((1.0, {1: "matched"}), (0.7, {3: "new"})):
        a = HungarianAssociator(ref_ids, ref_c, A(max_distance_ratio=ratio), T)
        a.step(obs(0, [[0.05, 0, 0]]))  # 5 cm from fruit 1, 7 cm from fruit 2
        res = a.finish()
        assert res.status == expect and a.n_ambiguous == (ratio < 1)


def test_ripeness_hue_and_one_way_ripening_refuses_green_successor():
    from fruittrack.tracking import ripeness_hue_deg

    assert ripeness_hue_deg([0, 200, 0]) == pytest.approx(120)
    assert ripeness_hue_deg([220, 220, 0]) == pytest.approx(60)
    assert ripeness_hue_deg([220, 0, 0]) == pytest.approx(0)
    assert ripeness_hue_deg([220, 0, 20]) < 0  # purplish red continues below 0
    ref_ids, ref_c = np.array([1]), np.array([[0.0, 0, 0]])
    red, green = np.array([[200.0, 20, 20]]), np.array([[40.0, 160, 40]])
    for cur_color, expect in ((red, "matched"), (green, "new")):
        a = HungarianAssociator(ref_ids, ref_c, A(), T, ref_hue_deg=np.array([ripeness_hue_deg(red[0])]))
        o = obs(0, [[0.05, 0, 0]])
        o.colors_rgb = cur_color
        a.step(o)
        res = a.finish()
        assert list(res.status.values()) == [expect]
    # a green reference fruit may ripen to red
    a = HungarianAssociator(ref_ids, ref_c, A(), T, ref_hue_deg=np.array([ripeness_hue_deg(green[0])]))
    o = obs(0, [[0.05, 0, 0]])
    o.colors_rgb = red
    a.step(o)
    assert list(a.finish().status.values()) == ["matched"]


def test_size_rule_refuses_a_far_pair_whose_fruit_shrank_and_keeps_near_ones():
    """Fruits grow: a later fruit 12 cm from the reference (beyond the 7 cm intra-session gate) that measures
    3 cm against the reference's 8 cm is another fruit; at 8 cm it keeps the id, and so does a small one within
    the intra-session gate (a partly hidden view of the same fruit)."""
    ref_ids, ref_c, ref_d = np.array([1]), np.array([[0.0, 0, 0]]), np.array([0.08])
    cases = (([0.12, 0, 0], 0.03, "new"), ([0.12, 0, 0], 0.08, "matched"), ([0.04, 0, 0], 0.03, "matched"),
             ([0.12, 0, 0], float("nan"), "matched"))
    for centre, diameter, expect in cases:
        a = HungarianAssociator(ref_ids, ref_c, A(min_size_ratio=0.6), T, ref_diameter_m=ref_d)
        assert a.wants_sizes
        a.step(obs(0, [centre]))
        (track,) = a.tracks()
        res = a.finish({track.id: diameter})
        assert list(res.status.values()) == [expect], (centre, diameter)
        assert res.n_shrunk == (expect == "new")
    # two accepted sphere fits are trusted further: 0.69x is another fruit for them, not for a silhouette
    for fitted, expect in ((True, "new"), (False, "matched")):
        a = HungarianAssociator(ref_ids, ref_c, A(min_size_ratio=0.6, min_size_ratio_fitted=0.8), T,
                                ref_diameter_m=ref_d, ref_fitted=np.array([True]))
        a.step(obs(0, [[0.12, 0, 0]]))
        (track,) = a.tracks()
        res = a.finish({track.id: 0.69 * 0.08}, {track.id: fitted})
        assert list(res.status.values()) == [expect], fitted
    off = HungarianAssociator(ref_ids, ref_c, A(min_size_ratio=0.0), T, ref_diameter_m=ref_d)
    assert not off.wants_sizes
