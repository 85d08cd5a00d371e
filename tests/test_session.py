"""The session loop's parts (fruittrack.session): prefetching, what the ICP sees, the pose sources."""

from types import SimpleNamespace

import numpy as np
import pytest

from fruittrack.config import Config, resolve
from fruittrack.errors import InputError
from fruittrack.session import FramePoints, GivenPoses, icp_input, map_points


def test_prefetched_keeps_order_propagates_errors_and_stops_early():
    """The session loop's read-and-segment-ahead thread: same items in the same order as without it, an error raised
    while loading item k reaches the caller after items 0..k-1, and leaving the loop early does not hang."""
    import threading

    from fruittrack.session import prefetched

    threads = set()

    def load(i):
        threads.add(threading.current_thread().name)
        return i * i

    assert list(prefetched(load, 6, 2)) == list(prefetched(load, 6, 0)) == [i * i for i in range(6)]
    assert any(t.startswith("fruittrack-read") for t in threads)

    def failing(i):
        if i == 3:
            raise InputError(f"rgb/{i:06d}.png", "an unreadable image")
        return i

    seen = []
    with pytest.raises(InputError, match="000003"):
        for item in prefetched(failing, 6, 2):
            seen.append(item)
    assert seen == [0, 1, 2]
    stream = prefetched(load, 1000, 2)
    assert next(stream) == 0
    stream.close()  # shuts the worker down


def test_prefetched_with_a_read_pool_keeps_order_and_runs_then_in_order_on_one_thread():
    """Several readers finish out of order (the later items are quicker); the ordered step still sees 0, 1, 2..."""
    import threading
    import time

    from fruittrack.session import prefetched

    def load(i):
        time.sleep(0.002 * (8 - i))
        return i

    seen, threads = [], set()

    def then(i):
        seen.append(i)
        threads.add(threading.current_thread().name)
        return -i

    assert list(prefetched(load, 8, 4, workers=3, then=then)) == [-i for i in range(8)]
    assert seen == list(range(8)) and len(threads) == 1 and threads.pop().startswith("fruittrack-segment")
    assert list(prefetched(load, 8, 0, then=then)) == [-i for i in range(8)]


def test_background_writer_writes_everything_and_raises_the_first_error(tmp_path):
    from fruittrack.errors import OutputError
    from fruittrack.session import BackgroundWriter

    for limit in (0, 2):
        w = BackgroundWriter(limit)
        for k in range(5):
            w.submit((tmp_path / f"{limit}_{k}.txt").write_text, str(k))
        w.close()
        assert [(tmp_path / f"{limit}_{k}.txt").read_text() for k in range(5)] == [str(k) for k in range(5)]

    def fail():
        raise OutputError("masks/000001.png: disk full")

    w = BackgroundWriter(2)
    w.submit(fail)
    with pytest.raises(OutputError, match="disk full"):
        w.close()


def test_icp_input_is_what_resolve_records():
    cfg = Config()
    cfg.dataset.image_stride, cfg.odometry.image_stride = 4, 8
    v = icp_input(cfg)
    assert (v.depth_min_m, v.depth_max_m, v.image_stride) == (0.4, 2.0, 8)
    assert (v.voxel_size_m, v.frame_voxel_size_m) == pytest.approx((0.02, 0.03))  # depth_max / 100, 1.5 voxels
    gate = icp_input(cfg, gate_only=True)
    assert gate.depth_max_m == cfg.dataset.depth_max_m and gate.voxel_size_m == pytest.approx(0.01)
    d = resolve(cfg, True)
    assert d["icp_depth_range_m"] == [gate.depth_min_m, gate.depth_max_m] and d["icp_image_stride"] == 8
    assert d["icp_voxel_size_m"] == gate.voxel_size_m and d["icp_gate_only"] is True


def test_given_poses_start_at_the_requested_pose_and_need_poses_txt(tmp_path):
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, 0, 3] = [1.0, 2.0, 4.0]
    T0 = np.eye(4)
    T0[1, 3] = 5.0
    poses = GivenPoses(SimpleNamespace(poses=T, root=tmp_path), Config(), T0)
    pts = FramePoints(np.zeros((20, 3)), np.zeros(20, int), np.zeros(20, int), np.ones(20, bool))
    T2, registered = poses.pose(2, None, pts)
    np.testing.assert_allclose(T2[:3, 3], [3.0, 5.0, 0.0])  # moved by T0 @ inv(first pose)
    assert len(pts.points_base[registered]) == 3 and poses.far_points().shape == (0, 3)
    with pytest.raises(InputError, match="poses.txt"):
        GivenPoses(SimpleNamespace(poses=None, root=tmp_path), Config(), T0)


def test_map_points_are_the_pose_sources_within_the_gate():
    cfg = Config()
    gate = np.array([True, False, True])
    pts = FramePoints(np.arange(9.0).reshape(3, 3), np.arange(3), np.arange(3), gate)
    kept = map_points(pts, cfg.dataset.image_stride, None, None, cfg, 0)
    np.testing.assert_array_equal(kept.points_base, [[0, 1, 2], [6, 7, 8]])
    assert list(kept.u) == [0, 2] and kept.in_gate.all()


def test_map_outputs_do_not_depend_on_read_ahead_or_readers(sim_pair, tmp_path):
    """Issue 19: frames decoded on several threads and masks written by the writer thread give the same bytes as
    one thread (config.yaml records the settings and summary.json the timings: those two differ)."""
    from fruittrack.config import load_config
    from fruittrack.pipeline import run_map

    outs = {}
    for name, sets in (("serial", ["dataset.prefetch_frames=0"]),
                       ("pool", ["dataset.prefetch_frames=3", "dataset.read_workers=3"])):
        outs[name] = tmp_path / name
        run_map(sim_pair[0], outs[name], load_config(None, ["dataset.max_frames=25", *sets]))
    files = sorted(p.relative_to(outs["serial"]) for p in outs["serial"].rglob("*") if p.is_file())
    assert len([f for f in files if f.parts[0] == "masks"]) == 25
    assert files == sorted(p.relative_to(outs["pool"]) for p in outs["pool"].rglob("*") if p.is_file())
    for f in files:
        if f.name not in ("config.yaml", "summary.json"):
            assert (outs["serial"] / f).read_bytes() == (outs["pool"] / f).read_bytes(), f


def test_map_reports_a_broken_frame_read_by_the_pool(sim_pair, tmp_path):
    """A truncated mask PNG decoded on a reader thread is the error the user sees, naming the file, and no output
    folder is left behind."""
    import shutil

    from fruittrack.config import load_config
    from fruittrack.pipeline import run_map

    seq = tmp_path / "seq"
    shutil.copytree(sim_pair[0], seq)
    bad = sorted((seq / "instances_masks").glob("*.png"))[5]
    bad.write_bytes(bad.read_bytes()[:200])
    with pytest.raises(InputError, match=bad.name):
        run_map(seq, tmp_path / "out", load_config(None, ["dataset.max_frames=10", "dataset.prefetch_frames=4"]))
    assert not (tmp_path / "out").exists()
