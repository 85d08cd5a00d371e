import numpy as np

from fruittrack.mapping import VoxelLabelMap


def test_majority_label_mean_position_and_colour():
    m = VoxelLabelMap(0.01)
    m.integrate(np.array([[0.001, 0.001, 0.001], [0.003, 0.003, 0.003], [0.005, 0.005, 0.005]]),
                np.array([[0, 0, 0], [30, 30, 30], [60, 60, 60]]), np.array([4, 9, 9]))
    m.integrate(np.array([[0.505, 0.5, 0.5]]), np.array([[255, 0, 0]]), np.array([0]))
    pts, cols, labs = m.extract()
    assert len(pts) == 2
    k = int(np.argmin(pts[:, 0]))
    np.testing.assert_allclose(pts[k], [0.003, 0.003, 0.003])
    assert list(cols[k]) == [30, 30, 30] and labs[k] == 9
    assert labs[1 - k] == 0


def test_result_independent_of_order_and_folding():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.2, 0.2, (30000, 3))
    cols = rng.integers(0, 255, (30000, 3))
    labs = rng.integers(0, 4, 30000) + 70000  # ids beyond 16 bits survive
    a, b = VoxelLabelMap(0.05), VoxelLabelMap(0.05)
    a.integrate(pts, cols, labs)
    order = rng.permutation(len(pts))
    for chunk in np.array_split(order, 50):
        b.integrate(pts[chunk], cols[chunk], labs[chunk])
    pa, ca, la = a.extract()
    pb, cb, lb = b.extract()
    np.testing.assert_allclose(pa, pb)
    assert (la == lb).all() and (ca == cb).all() and la.min() >= 70000


def test_relabel_merges_counts():
    m = VoxelLabelMap(0.01)
    m.integrate(np.zeros((5, 3)), np.zeros((5, 3)), np.array([1, 1, 2, 3, 3]))
    assert m.extract()[2][0] == 1  # tie 1 vs 3 -> smaller label
    m.relabel({2: 3})  # 3 now has three votes
    assert m.extract()[2][0] == 3
