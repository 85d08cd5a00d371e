"""Dataloaders (folder, TUM, ROS 1 / ROS 2 bags), ``fruittrack check`` and ``fruittrack export`` (issue 14)."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from fruittrack.cli import main
from fruittrack.config import Config
from fruittrack.dataloaders import SequenceReader, guess_format, open_sequence
from fruittrack.dataloaders.check import check_path, check_sequence
from fruittrack.io import read_image, write_png

from conftest import absent_reason, needs_shared, small_sim_config
from helpers import DATA

N_FRAMES = 8
pytest.importorskip("rosbags")


@pytest.fixture(scope="module")
def sim_seq(tmp_path_factory) -> Path:
    from fruittrack.simulation import simulate

    out = tmp_path_factory.mktemp("loaders") / "sim"
    return simulate(out, small_sim_config(), sessions=1, seed=3, frames=N_FRAMES, regime=None, contact_sheet=False,
                    overwrite=False, progress=None)[0]


def _bag(seq_dir: Path, path: Path, **kw) -> Path:
    from fruittrack.dataloaders.bagwriter import write_bag

    src = open_sequence(seq_dir)
    q = np.array(yaml.safe_load((seq_dir / "params.yaml").read_text())["extrinsics"][1])
    return write_bag(path, src.camera, ((f.rgb, f.depth_m) for f in src), poses=src.poses, quat_base_from_cam=q, **kw)


def _map(seq, out: Path, *extra: str) -> Path:
    assert main(["-q", "map", str(seq), "--out", str(out), *extra]) == 0
    return out


def _same_map(a: Path, b: Path) -> None:
    assert (a / "poses.txt").read_bytes() == (b / "poses.txt").read_bytes()
    assert (a / "fruits.csv").read_bytes() == (b / "fruits.csv").read_bytes()
    ma, mb = np.load(a / "map.npz"), np.load(b / "map.npz")
    assert sorted(ma.files) == sorted(mb.files)
    for k in ma.files:
        assert np.array_equal(ma[k], mb[k]), k


# --------------------------------------------------------------------------------------------- formats


def test_guess_format(sim_seq, tmp_path):
    assert guess_format(sim_seq) == "folder"
    bag = _bag(sim_seq, tmp_path / "a.bag", ros=1)
    assert guess_format(bag) == "rosbag"
    assert isinstance(open_sequence(bag), SequenceReader) and isinstance(open_sequence(sim_seq), SequenceReader)
    assert guess_format(_bag(sim_seq, tmp_path / "b", ros=2, storage="mcap")) == "rosbag"
    if (DATA / "tum_fr1_xyz_native").is_dir():
        assert guess_format(DATA / "tum_fr1_xyz_native") == "tum"


def _associate_py(first: dict, second: dict, offset: float, max_difference: float) -> list:
    """TUM's associate.py (Sturm et al. 2012), its algorithm as published: all pairs, sorted, greedy."""
    first_keys, second_keys = list(first), list(second)
    potential = [(abs(a - (b + offset)), a, b) for a in first_keys for b in second_keys
                 if abs(a - (b + offset)) < max_difference]
    potential.sort()
    matches = []
    for diff, a, b in potential:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    matches.sort()
    return matches


@needs_shared(DATA / "tum_fr1_xyz_native")
def test_tum_native_pairs_as_associate_py():
    from fruittrack.dataloaders.tum import associate, read_tum_list

    root = DATA / "tum_fr1_xyz_native"
    tr, _ = read_tum_list(root / "rgb.txt")
    td, _ = read_tum_list(root / "depth.txt")
    ref = _associate_py({t: 0 for t in tr}, {t: 0 for t in td}, 0.0, 0.02)
    assert [(tr[i], td[j]) for i, j in associate(tr, td, 0.02)] == ref
    seq = open_sequence(root, pairing="closest_first")
    assert len(seq) == len(ref) == 32
    assert seq.camera.depth_scale == 5000 and seq.camera.K[0, 0] == 517.3


@pytest.mark.slow
@needs_shared(DATA / "tum_fr1_xyz_native", DATA / "tum_fr1_xyz")
def test_tum_native_maps_like_converted_folder(tmp_path):
    """The converted copy paired each colour frame, in order, with the nearest free depth frame (the default)."""
    native = open_sequence(DATA / "tum_fr1_xyz_native")
    conv = open_sequence(DATA / "tum_fr1_xyz")
    assert native.stems == conv.stems and len(conv) == 35
    assert np.array_equal(native.camera.K, conv.camera.K) and native.camera.depth_scale == conv.camera.depth_scale
    assert np.allclose(native.gt_poses, conv.gt_poses, atol=1e-8)
    for i in (0, 17, 34):
        assert np.array_equal(native.read_depth(i), conv.read_depth(i))
        assert np.array_equal(native.read_rgb(i), conv.read_rgb(i))
    opts = ["--segmenter", "color", "--max-frames", "8", "--set", "dataset.depth_max_m=4"]
    a = _map(DATA / "tum_fr1_xyz_native", tmp_path / "native", *opts)
    b = _map(DATA / "tum_fr1_xyz", tmp_path / "conv", *opts)
    _same_map(a, b)


@pytest.mark.slow
@pytest.mark.parametrize("kw", [dict(ros=1, colour="rgb8", depth="16UC1"),
                                dict(ros=2, storage="sqlite3", colour="png", depth="32FC1"),
                                dict(ros=2, storage="mcap", colour="bgr8", depth="16UC1")],
                         ids=["ros1-rgb8-16UC1", "ros2-sqlite-png-32FC1", "ros2-mcap-bgr8-16UC1"])
def test_bag_maps_like_its_folder(sim_seq, tmp_path, kw):
    bag = _bag(sim_seq, tmp_path / ("s.bag" if kw["ros"] == 1 else "s"), **kw)
    seq, src = open_sequence(bag), open_sequence(sim_seq)
    assert seq.stems == src.stems
    assert np.array_equal(seq.camera.K, src.camera.K)
    assert np.array_equal(seq.camera.T_base_from_cam, src.camera.T_base_from_cam)
    assert np.allclose(seq.poses, src.poses, atol=1e-8)  # TF quaternions vs the 3x4 rows of poses.txt
    masks = ["--set", f"segmentation.masks_dir={sim_seq / 'instances_masks'}"]
    _same_map(_map(bag, tmp_path / "bag_map", *masks), _map(sim_seq, tmp_path / "dir_map"))
    assert len((tmp_path / "dir_map" / "fruits.csv").read_text().splitlines()) > 3  # a map with fruit in it
    if kw["ros"] == 1:  # given poses from TF
        a = np.loadtxt(_map(bag, tmp_path / "bag_given", "--poses", "given", *masks) / "poses.txt")
        b = np.loadtxt(_map(sim_seq, tmp_path / "dir_given", "--poses", "given") / "poses.txt")
        assert np.allclose(a, b, atol=1e-7)


def test_bag_jpeg_colour_and_topic_override(sim_seq, tmp_path):
    bag = _bag(sim_seq, tmp_path / "j.bag", ros=1, colour="jpeg", depth="32FC1")
    seq, src = open_sequence(bag), open_sequence(sim_seq)
    assert np.abs(seq.read_rgb(3).astype(int) - src.read_rgb(3)).mean() < 4  # JPEG is lossy
    assert np.array_equal(seq.read_depth(3), src.read_depth(3))
    with pytest.raises(Exception, match="--rgb-topic '/nope' is not an Image"):
        open_sequence(bag, rgb_topic="/nope")
    assert main(["map", str(bag), "--out", str(tmp_path / "x"), "--rgb-topic", "/nope"]) == 1


def test_start_step_max_frames(sim_seq, tmp_path):
    bag = _bag(sim_seq, tmp_path / "s.bag", ros=1)
    full = open_sequence(sim_seq).stems
    for path in (sim_seq, bag):
        seq = open_sequence(path, start=2, step=3, max_frames=3)
        assert seq.stems == full[2::3][:3]
        assert np.allclose(seq.poses, open_sequence(sim_seq).poses[2::3][:3], atol=1e-8)
        assert np.array_equal(seq.read_depth(1), open_sequence(sim_seq).read_depth(5))
    if (DATA / "tum_fr1_xyz_native").is_dir():
        tum = open_sequence(DATA / "tum_fr1_xyz_native")
        sub = open_sequence(DATA / "tum_fr1_xyz_native", start=1, step=2, max_frames=4)
        assert sub.stems == tum.stems[1::2][:4]
    out = _map(bag, tmp_path / "m", "--start", "2", "--step", "3", "--max-frames", "3",
               "--set", f"segmentation.masks_dir={sim_seq / 'instances_masks'}")
    assert sorted(p.stem for p in (out / "masks").iterdir()) == full[2::3][:3]


def test_bag_poses_from_odometry(sim_seq, tmp_path):
    """Given poses from nav_msgs/Odometry of the base, the camera placed by the static TF base -> camera."""
    bag = _bag(sim_seq, tmp_path / "odo", ros=2, storage="mcap", pose_source="odometry")
    seq, src = open_sequence(bag), open_sequence(sim_seq)
    assert np.allclose(seq.poses, src.poses, atol=1e-8)
    assert np.array_equal(seq.camera.T_base_from_cam, src.camera.T_base_from_cam)
    sub = open_sequence(bag, start=1, step=2)  # interpolated at the frames' stamps
    assert np.allclose(sub.poses, src.poses[1::2], atol=1e-8)


def test_bag_random_access_matches_streaming(sim_seq, tmp_path):
    seq = open_sequence(_bag(sim_seq, tmp_path / "s", ros=2))
    src = open_sequence(sim_seq)
    for i in (5, 6, 2, 7, 0):  # backwards restarts the stream
        assert np.array_equal(seq.read_rgb(i), src.read_rgb(i))


# --------------------------------------------------------------------------------------------- export


def test_export_round_trip(sim_seq, tmp_path):
    out = tmp_path / "exp"
    assert main(["-q", "export", str(sim_seq), "--out", str(out)]) == 0
    a, b = open_sequence(sim_seq), open_sequence(out)
    assert a.stems == b.stems and np.array_equal(a.camera.K, b.camera.K)
    assert np.allclose(a.camera.T_base_from_cam, b.camera.T_base_from_cam, atol=1e-12)
    assert np.allclose(a.poses, b.poses, atol=1e-8) and np.allclose(a.gt_poses, b.gt_poses, atol=1e-8)
    for i in range(len(a)):
        assert np.array_equal(a.read_rgb(i), b.read_rgb(i)) and np.array_equal(a.read_depth(i), b.read_depth(i))
        assert np.array_equal(a.read_mask(i), b.read_mask(i))
    bag_out = tmp_path / "from_bag"
    bag = _bag(sim_seq, tmp_path / "s.bag", ros=1, depth="32FC1")
    assert main(["-q", "export", str(bag), "--out", str(bag_out), "--step", "2"]) == 0
    c = open_sequence(bag_out)
    assert c.stems == a.stems[::2]
    assert np.allclose(np.diff(c.timestamps), 2 / 30.0)  # the bag's stamps, through timestamps.txt
    assert np.array_equal(c.read_depth(1), a.read_depth(2))
    assert (bag_out / "timestamps.txt").is_file()


# --------------------------------------------------------------------------------------------- check


def _variant(src: Path, dst: Path, params=None, depth=None) -> Path:
    shutil.copytree(src, dst)
    if params is not None:
        p = yaml.safe_load((dst / "params.yaml").read_text())
        params(p)
        (dst / "params.yaml").write_text(yaml.safe_dump(p))
    if depth is not None:
        for f in sorted((dst / "depth").iterdir()):
            write_png(f, depth(read_image(f)))
    return dst


def _severity(path: Path, name: str, cfg: Config | None = None) -> str:
    return check_path(path, cfg or Config()).get(name).severity


def test_check_passes_clean_simulated_data(sim_seq):
    rep = check_path(sim_seq, Config())
    assert rep.ok and all(c.severity == "ok" for c in rep.checks), rep.to_text()
    assert rep.depth_shift_px is not None and max(map(abs, rep.depth_shift_px)) <= 2


def test_check_flags_each_failure(sim_seq, tmp_path):
    x10 = _variant(sim_seq, tmp_path / "x10", params=lambda p: p.update(depth_scale=10000.0))
    rep = check_path(x10, Config())
    assert rep.get("depth scale").severity == "error" and "x0.1" in rep.get("depth scale").message
    big_k = _variant(sim_seq, tmp_path / "k", params=lambda p: p.update(
        intrinsics=[[2 * v for v in p["intrinsics"][0]], [2 * v for v in p["intrinsics"][1]], [0, 0, 1]]))
    rep = check_path(big_k, Config())  # intrinsics of another resolution: params.yaml itself is refused when read
    bad = rep.get("intrinsics") or rep.get("open")
    assert bad.severity == "error" and ("principal point" in bad.message or "intrinsics" in bad.message), bad

    def shift(d):
        out = np.zeros_like(d)
        out[:, 20:] = d[:, :-20]
        return out

    shifted = _variant(sim_seq, tmp_path / "shift", depth=shift)
    rep = check_path(shifted, Config())
    assert rep.get("alignment").severity == "error" and abs(rep.depth_shift_px[0] - 20) <= 2, rep.to_text()
    eight = _variant(sim_seq, tmp_path / "u8", depth=lambda d: (d // 256).astype(np.uint8))
    rep = check_path(eight, Config())
    assert not rep.ok and "uint16" in rep.errors[0].message
    cfg = Config()
    cfg.dataset.depth_min_m, cfg.dataset.depth_max_m = 8.0, 9.0
    rep = check_path(sim_seq, cfg)
    assert rep.get("gate").severity == "error" and rep.suggested_gate_m is not None
    lo, hi = rep.suggested_gate_m
    assert 0.1 <= lo < hi <= 3.0
    # map runs the cheap checks first: exit 1 with the reason, nothing written
    assert main(["map", str(x10), "--out", str(tmp_path / "o")]) == 1
    assert not (tmp_path / "o").exists()
    assert main(["check", str(big_k)]) == 1


def test_check_given_poses_missing(sim_seq, tmp_path):
    bare = _variant(sim_seq, tmp_path / "bare")
    (bare / "poses.txt").unlink()
    cfg = Config()
    cfg.odometry.mode = "given"
    assert _severity(bare, "poses", cfg) == "error"


@pytest.mark.parametrize("name", ["tum_fr1_xyz", "tum_fr1_xyz_native", "grap_orchard/t121804",
                                  "grap_orchard/t123505", "slambook_rgbd"])
def test_check_passes_shared_data(name, caplog):
    path = DATA / name
    if not path.is_dir():
        pytest.skip(absent_reason(path))
    rep = check_path(path, Config())
    assert rep.ok, rep.to_text()
    if name.startswith("grap_orchard"):  # the default gate holds little of this data: say so, with a gate
        assert rep.get("gate").severity == "warn"
        lo, hi = rep.suggested_gate_m
        assert lo <= 1.0 and hi >= 1.85  # the annotated fruits lie at 1.0-1.85 m
        from fruittrack.dataloaders.check import preflight

        with caplog.at_level(logging.WARNING, logger="fruittrack"):  # map's preflight names the suggested gate
            preflight(open_sequence(path), Config())
        assert f"suggests {lo:.1f}-{hi:.1f} m" in caplog.text


# --------------------------------------------------------------------------------------------- RealSense viewer bag


def _realsense_viewer_bag(seq_dir: Path, path: Path, frames: int = 3, extrinsics: bool = True,
                          depth_units: float = 1e-4) -> tuple:
    """A ROS 1 bag laid out as the RealSense viewer records (librealsense's ros_writer): raw colour and depth
    streams of two cameras, /device_0/sensor_k/<Stream>_0/{image/data, info/camera_info, tf/0}, and the Depth
    Units option. The depth camera is 320x240, 15 mm beside the colour camera (the depth stream is the reference)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    from fruittrack.dataloaders.rosbag import register_depth
    from fruittrack.geometry import R_to_quat_xyzw, invert, make_T

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    src = open_sequence(seq_dir)
    Kc = src.camera.K
    Kd = Kc.copy()
    Kd[:2] /= 2.0
    T_c_from_d = make_T(None, np.array([0.015, 0.0, 0.0]))
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)

    def info(K, w, h, hd):
        return T["sensor_msgs/msg/CameraInfo"](header=hd, height=h, width=w, distortion_model="Brown Conrady",
                                               D=np.zeros(5), K=K.reshape(-1), R=np.eye(3).reshape(-1),
                                               P=np.zeros(12), binning_x=0, binning_y=0, roi=roi)

    def tf_msg(M):
        q = R_to_quat_xyzw(M[:3, :3])
        return T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
                                                rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))

    depth_originals = []
    with Writer(path) as w:
        c_img = w.add_connection("/device_0/sensor_1/Color_0/image/data", "sensor_msgs/msg/Image", typestore=ts)
        c_cinfo = w.add_connection("/device_0/sensor_1/Color_0/info/camera_info", "sensor_msgs/msg/CameraInfo",
                                   typestore=ts)
        c_dimg = w.add_connection("/device_0/sensor_0/Depth_0/image/data", "sensor_msgs/msg/Image", typestore=ts)
        c_dinfo = w.add_connection("/device_0/sensor_0/Depth_0/info/camera_info", "sensor_msgs/msg/CameraInfo",
                                   typestore=ts)
        c_units = w.add_connection("/device_0/sensor_0/option/Depth Units/value", "std_msgs/msg/Float32", typestore=ts)
        t0 = 1_000_000_000
        hd0 = T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="")
        w.write(c_units, t0, ts.serialize_ros1(T["std_msgs/msg/Float32"](data=depth_units), "std_msgs/msg/Float32"))
        w.write(c_cinfo, t0, ts.serialize_ros1(info(Kc, 640, 480, hd0), "sensor_msgs/msg/CameraInfo"))
        w.write(c_dinfo, t0, ts.serialize_ros1(info(Kd, 320, 240, hd0), "sensor_msgs/msg/CameraInfo"))
        if extrinsics:
            for topic, M in (("/device_0/sensor_0/Depth_0/tf/0", np.eye(4)),
                             ("/device_0/sensor_1/Color_0/tf/0", invert(T_c_from_d))):
                c = w.add_connection(topic, "geometry_msgs/msg/Transform", typestore=ts)
                w.write(c, t0, ts.serialize_ros1(tf_msg(M), "geometry_msgs/msg/Transform"))
        for k in range(frames):
            f = src.frame(k)
            ns = t0 + (k + 1) * 33_333_333
            hd = T["std_msgs/msg/Header"](seq=k, stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9,
                                                                                        nanosec=ns % 10**9), frame_id="")
            w.write(c_img, ns, ts.serialize_ros1(T["sensor_msgs/msg/Image"](
                header=hd, height=480, width=640, encoding="rgb8", is_bigendian=0, step=1920,
                data=f.rgb.reshape(-1)), "sensor_msgs/msg/Image"))
            d_dcam = register_depth(f.depth_m, Kc, Kd, invert(T_c_from_d), (320, 240))
            raw = np.round(d_dcam / depth_units).astype("<u2")
            w.write(c_dimg, ns + 2_000_000, ts.serialize_ros1(T["sensor_msgs/msg/Image"](
                header=hd, height=240, width=320, encoding="mono16", is_bigendian=0, step=640,
                data=raw.view(np.uint8).reshape(-1)), "sensor_msgs/msg/Image"))
            depth_originals.append(f.depth_m)
    return path, depth_originals


def test_realsense_viewer_bag_depth_registered_to_colour(sim_seq, tmp_path):
    bag, originals = _realsense_viewer_bag(sim_seq, tmp_path / "rs.bag")
    seq = open_sequence(bag)
    assert (seq.camera.width, seq.camera.height) == (640, 480) and len(seq) == 3
    for i, ref in enumerate(originals):
        d = seq.read_depth(i)
        both = (d > 0) & (ref > 0)
        assert both.sum() > 0.8 * (ref > 0).sum()  # the coarser depth camera leaves a few holes
        assert np.median(np.abs(d[both] - ref[both])) < 0.005  # Depth Units 0.1 mm read from the option topic
    rep = check_sequence(seq, Config(), frames=3)
    assert rep.get("alignment").severity == "ok" and rep.get("depth scale").severity == "ok", rep.to_text()
    bare, _ = _realsense_viewer_bag(sim_seq, tmp_path / "rs_noext.bag", frames=1, extrinsics=False)
    with pytest.raises(Exception, match="has its own camera"):
        open_sequence(bare)
