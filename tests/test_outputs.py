import numpy as np
import plyfile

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
