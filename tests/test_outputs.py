import numpy as np
import plyfile
import pytest

from fruittrack.outputs import (FruitTable, MapProducts, read_labelled_ply, read_map_output, write_map_products)


def test_map_products_round_trip_ply_npz_csv(tmp_path):
    rng = np.random.default_rng(0)
    n = 500
    pts = rng.normal(size=(n, 3))
    cols = rng.integers(0, 255, (n, 3)).astype(np.uint8)
    labels = rng.choice([0, 1, 2, 65535, 65536, 2_000_000], n)
    fruits = FruitTable(np.array([1, 2, 70000]), rng.normal(size=(3, 3)), np.array([3, 4, 5]), np.array([0, 1, 2]),
                        np.array([5, 6, 7]), np.array([0.07, 0.08, 0.09]))
    poses = np.tile(np.eye(4), (4, 1, 1))
    write_map_products(tmp_path, MapProducts(pts, cols, labels, poses, ["a", "b", "c", "d"], fruits))
    out = read_map_output(tmp_path)
    np.testing.assert_allclose(out.points, pts.astype(np.float32))
    assert (out.labels == labels).all() and out.stems == ["a", "b", "c", "d"]
    # Open3D tensor API
    p3, c3, l3 = read_labelled_ply(tmp_path / "map.ply")
    assert (l3 == out.labels).all() and (c3 == cols).all()
    # plyfile
    v = plyfile.PlyData.read(str(tmp_path / "map.ply"))["vertex"]
    assert v["instance_id"].dtype == np.int32
    assert (v["instance_id"] == out.labels).all()
    assert (np.stack([v["red"], v["green"], v["blue"]], 1) == cols).all()
    np.testing.assert_allclose(out.fruits.centroids, fruits.centroids, atol=1e-6)
    assert list(out.fruits.ids) == [1, 2, 70000] and list(out.fruits.n_observations) == [3, 4, 5]
    header = (tmp_path / "fruits.csv").read_text().splitlines()[0]
    assert header == "id,x,y,z,n_observations,first_frame,last_frame,diameter_m"


def test_fruit_table_from_joined_tracks_by_hand():
    from fruittrack.tracking import SessionResult, Track

    a = Track(3, np.zeros(3), [np.array([0.0, 0, 0]), np.array([0.02, 0, 0])], [0.08, 0.20], [True, False], [1, 2],
              [np.array([200.0, 20, 20]), np.array([180.0, 40, 40])], 1, 2)
    b = Track(8, np.zeros(3), [np.array([0.04, 0, 0])], [float("nan")], [True], [7], [np.array([190.0, 30, 30])], 7, 7)
    c = Track(5, np.ones(3), [np.array([1.0, 1, 1])], [0.1], [False], [4], [], 4, 4)
    res = SessionResult({8: 3}, {5: [c], 3: [a, b]})  # track 8 is a fragment of fruit 3
    table = FruitTable.from_fruits(res.fruits())
    assert list(table.ids) == [3, 5] and list(table.n_observations) == [3, 1]
    assert list(table.first_frame) == [1, 4] and list(table.last_frame) == [7, 4]
    np.testing.assert_allclose(table.centroids, [[0.02, 0, 0], [1, 1, 1]])  # median of the observations
    # fruit 3: the one complete view with a size (0.20 touched the border, nan has none); fruit 5: no complete view
    np.testing.assert_allclose(table.diameter_m, [0.08, 0.1])
    assert table.hue_deg[0] == pytest.approx(0.0) and np.isnan(table.hue_deg[1])  # median colour (190, 30, 30)
    assert table.to_csv().splitlines()[1:] == ["3,0.020000,0.000000,0.000000,3,1,7,0.080000",
                                               "5,1.000000,1.000000,1.000000,1,4,4,0.100000"]
    assert len(FruitTable.from_fruits(SessionResult({}, {}).fruits())) == 0
