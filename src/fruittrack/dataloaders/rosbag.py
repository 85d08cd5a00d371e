"""ROS 1 bags (also RealSense viewer .bag files) and ROS 2 bags (sqlite3 or mcap) through the pure-Python
``rosbags`` package, without a ROS installation.

Colour: ``sensor_msgs/Image`` (rgb8, bgr8, mono8, rgba8, bgra8) or ``CompressedImage`` (jpeg/png); depth: ``Image``
16UC1/mono16 (millimetres, or ``dataset.depth_scale`` per metre) or 32FC1 (metres), or a ``compressedDepth`` PNG;
intrinsics from ``CameraInfo``; poses (``odometry.mode given``) from TF or ``nav_msgs/Odometry``. Topics are found
by message type (and image encoding) unless named. Colour and depth are paired one to one by header stamp.

Reading is lazy: opening the bag reads every message of the image topics once to index the header stamps (memory
per frame: a few integers); frames are then read in order through one streaming iterator that is restarted only
when an earlier frame is asked for.

Why one long module: both bag generations, their message layouts and the topic choice share one reader and its
checks.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import Camera, Frame
from .base import FrameSelection
from .tum import pair_times

log = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
INFO = "sensor_msgs/msg/CameraInfo"
TF = "tf2_msgs/msg/TFMessage"
TRANSFORM = "geometry_msgs/msg/Transform"  # RealSense viewer bags: <stream>/tf/<reference> extrinsics
ODOMETRY = "nav_msgs/msg/Odometry"
COLOUR_ENCODINGS = {"rgb8", "bgr8", "mono8", "rgba8", "bgra8", "8uc3"}
DEPTH_ENCODINGS = {"16uc1", "mono16", "32fc1"}


def is_bag(path: Path) -> bool:
    return (path.is_file() and path.suffix in (".bag", ".mcap", ".db3")) or (path.is_dir() and (path / "metadata.yaml").is_file())


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _raw_stamp_ns(raw, ros2: bool) -> int:
    """Header stamp of a serialised message that starts with a std_msgs/Header, without deserialising the rest
    (ROS 1: seq, sec, nsec; CDR: 4-byte encapsulation, sec, nanosec)."""
    import struct

    if ros2:
        sec, nsec = struct.unpack_from("<iI" if raw[1] == 1 else ">iI", raw, 4)
    else:
        sec, nsec = struct.unpack_from("<II", raw, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


def _pose_T(translation, rotation) -> np.ndarray:
    from ..geometry import make_T, quat_xyzw_to_R

    q = np.array([rotation.x, rotation.y, rotation.z, rotation.w], dtype=np.float64)
    return make_T(quat_xyzw_to_R(q), np.array([translation.x, translation.y, translation.z], dtype=np.float64))


def decode_image(msg, msgtype: str, where: str, depth: bool, depth_scale: float) -> np.ndarray:
    """One image message -> RGB uint8 (H,W,3) or depth float32 metres (H,W), 0 = no measurement."""
    import cv2

    if msgtype == COMPRESSED:
        fmt = str(msg.format).lower()
        data = np.asarray(msg.data, dtype=np.uint8)
        if "compresseddepth" in fmt:
            data = data[12:]  # compressed_depth_image_transport's ConfigHeader (format + 2 floats) before the PNG
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(where, f"undecodable CompressedImage (format {msg.format!r}); expected JPEG or PNG")
        if depth:
            if img.ndim != 2 or img.dtype != np.uint16:
                raise InputError(where, f"expected a 16-bit single-channel depth image, got {img.dtype} {img.shape} "
                                        f"(format {msg.format!r}); an 8-bit image cannot hold depth")
            return img.astype(np.float32) / np.float32(depth_scale)
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        return np.ascontiguousarray(img[:, :, 2::-1]) if img.dtype == np.uint8 else \
            (img[:, :, 2::-1] // 257).astype(np.uint8)
    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    raw = np.asarray(msg.data, dtype=np.uint8)
    if depth:
        if enc in ("16uc1", "mono16"):
            a = raw.reshape(h, step)[:, : 2 * w].copy().view(">u2" if msg.is_bigendian else "<u2")
            return a.astype(np.float32) / np.float32(depth_scale)
        if enc == "32fc1":
            a = raw.reshape(h, step)[:, : 4 * w].copy().view(">f4" if msg.is_bigendian else "<f4").astype(np.float32)
            a[~np.isfinite(a) | (a < 0)] = 0.0
            return a
        raise InputError(where, f"depth encoding {msg.encoding!r}; expected 16UC1 (mm) or 32FC1 (m)"
                                + (" (an 8-bit image cannot hold depth)" if enc in ("8uc1", "mono8") else ""))
    ch = {"rgb8": 3, "bgr8": 3, "8uc3": 3, "mono8": 1, "rgba8": 4, "bgra8": 4}.get(enc)
    if ch is None:
        raise InputError(where, f"colour encoding {msg.encoding!r}; expected rgb8, bgr8, mono8, rgba8 or bgra8")
    a = raw.reshape(h, step)[:, : ch * w].reshape(h, w, ch)
    if ch == 1:
        return np.repeat(a, 3, axis=2)
    if enc in ("bgr8", "bgra8", "8uc3"):
        return np.ascontiguousarray(a[:, :, 2::-1])
    return np.ascontiguousarray(a[:, :, :3])


def register_depth(depth_m: np.ndarray, K_depth: np.ndarray, K_colour: np.ndarray, T_colour_from_depth: np.ndarray,
                   size_colour: tuple[int, int]) -> np.ndarray:
    """Depth of a separate depth camera re-projected into the colour camera (W,H = ``size_colour``): each depth
    pixel is back-projected, moved into the colour camera and splatted over its footprint there (the nearest
    surface wins), as RealSense's align-to-colour does. float32 metres (H,W), 0 where no depth lands."""
    w, h = size_colour
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u].astype(np.float64)
    pts = np.stack([(u - K_depth[0, 2]) * z / K_depth[0, 0], (v - K_depth[1, 2]) * z / K_depth[1, 1], z], axis=1)
    pts = pts @ T_colour_from_depth[:3, :3].T + T_colour_from_depth[:3, 3]
    front = pts[:, 2] > 1e-6
    pts = pts[front]
    uc = K_colour[0, 0] * pts[:, 0] / pts[:, 2] + K_colour[0, 2]
    vc = K_colour[1, 1] * pts[:, 1] / pts[:, 2] + K_colour[1, 2]
    # footprint of one depth pixel in the colour image (the colour camera is often finer)
    foot = max(1, int(np.ceil(max(K_colour[0, 0] / K_depth[0, 0], K_colour[1, 1] / K_depth[1, 1]) - 1e-6)))
    out = np.full((h, w), np.inf, dtype=np.float64)
    u0 = np.round(uc - (foot - 1) / 2.0).astype(np.int64)
    v0 = np.round(vc - (foot - 1) / 2.0).astype(np.int64)
    for du in range(foot):
        for dv in range(foot):
            uu, vv = u0 + du, v0 + dv
            ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            np.minimum.at(out, (vv[ok], uu[ok]), pts[ok, 2])
    out[~np.isfinite(out)] = 0.0
    return out.astype(np.float32)


def _rank_colour(topic: str, msgtype: str) -> tuple:
    t = topic.lower()
    return (-(("color" in t) + ("colour" in t) + ("rgb" in t)) + 2 * ("infra" in t or "/ir" in t),
            msgtype == COMPRESSED, topic)


def _rank_depth(topic: str, msgtype: str) -> tuple:
    t = topic.lower()
    return (-2 * ("aligned" in t) - ("depth" in t), msgtype == COMPRESSED, topic)


def _common_prefix(a: str, b: str) -> int:
    n = 0
    for x, y in zip(a.split("/"), b.split("/")):
        if x != y:
            break
        n += 1
    return n


@dataclass(frozen=True)
class _Msg:
    time_ns: int  # bag (receive) time: where the streaming iterator finds it
    dup: int  # earlier messages of its topic at the same bag time
    stamp_ns: int  # header stamp

    @property
    def ordinal(self) -> tuple:
        return (self.time_ns, self.dup)


def _open_reader(root: Path):
    """A rosbags ``AnyReader`` on a ROS 1 .bag file or a ROS 2 bag folder (or its .mcap / .db3 file), opened."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not root.exists():
        raise InputError(root, "missing; expected a ROS 1 .bag file or a ROS 2 bag folder")
    ros2_file = root.suffix in (".mcap", ".db3") and (root.parent / "metadata.yaml").is_file()
    try:
        reader = AnyReader([root.parent if ros2_file else root], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except Exception as e:  # rosbags raises its own error types for unreadable bags
        raise InputError(root, f"not a readable ROS bag ({type(e).__name__}: {e})") from None
    return reader


@dataclass
class _Index:
    """What the index pass of :class:`BagSequence` collects: image messages (stamps only), camera infos per topic,
    /tf transforms, odometry per topic, RealSense depth units and extrinsics."""

    rgb: list = field(default_factory=list)
    depth: list = field(default_factory=list)
    infos: dict = field(default_factory=dict)
    tfs: list = field(default_factory=list)  # (static, stamp ns, parent, child, T_parent_from_child)
    odo: dict = field(default_factory=dict)
    units: float | None = None
    rs_ext: dict = field(default_factory=dict)

    def add(self, c, msg) -> None:
        if c.msgtype == INFO:
            self.infos.setdefault(c.topic, msg)
        elif c.msgtype == TRANSFORM:
            self.rs_ext.setdefault(c.topic, _pose_T(msg.translation, msg.rotation))
        elif c.msgtype == TF:
            static = "static" in c.topic
            for tr in msg.transforms:
                self.tfs.append((static, _stamp_ns(tr.header), tr.header.frame_id.lstrip("/"),
                                 tr.child_frame_id.lstrip("/"), _pose_T(tr.transform.translation,
                                                                        tr.transform.rotation)))
        elif c.msgtype == ODOMETRY:
            self.odo.setdefault(c.topic, []).append((_stamp_ns(msg.header), msg.header.frame_id.lstrip("/"),
                                                     msg.child_frame_id.lstrip("/"),
                                                     _pose_T(msg.pose.pose.position, msg.pose.pose.orientation)))
        elif self.units is None:
            self.units = float(msg.data)


class BagSequence:
    """A ROS 1 / ROS 2 bag read lazily. See the module docstring."""

    format = "rosbag"

    def __init__(self, path: str | Path, depth_scale: float | None = None, selection: FrameSelection = FrameSelection(),
                 tolerance_s: float = 0.02, pairing: str = "in_order", rgb_topic: str | None = None,
                 depth_topic: str | None = None, info_topic: str | None = None, pose_topic: str | None = None,
                 base_frame: str | None = None, camera_frame: str | None = None):
        self.root = Path(path)
        self._reader = _open_reader(self.root)
        # Instance masks of a bag's frames (named by frame number): beside it, or segmentation.masks_dir.
        self.masks_dir = (self.root.parent / f"{self.root.stem}_instances_masks" if self.root.is_file()
                          else self.root / "instances_masks")
        self._lock = threading.Lock()
        self._stream = None
        by_topic: dict[str, list] = {}
        for c in self._reader.connections:
            by_topic.setdefault(c.topic, []).append(c)
        self.topics = {t: cs[0].msgtype for t, cs in by_topic.items()}
        self._rgb_topic, self._depth_topic = self._pick_image_topics(by_topic, rgb_topic, depth_topic)
        self._rgb_conns, self._depth_conns = by_topic[self._rgb_topic], by_topic[self._depth_topic]
        self._rgb_type, self._depth_type = self.topics[self._rgb_topic], self.topics[self._depth_topic]
        self.info_topic = self._pick_info_topic(by_topic, info_topic)
        self.depth_info_topic = self._pick_info_topic(by_topic, None, self._depth_topic) if self.info_topic else None
        index = self._index(self._side_connections(by_topic, pose_topic))
        # Depth per metre of 16-bit depth: --set dataset.depth_scale, a RealSense viewer bag's Depth Units, or mm.
        scale = float(depth_scale) if depth_scale else (1.0 / index.units if index.units else 1000.0)
        pairs = self._pair(index.rgb, index.depth, tolerance_s, pairing)
        idx = selection.indices(len(pairs))
        self._pairs = [pairs[k] for k in idx]
        self.stems = [f"{k:06d}" for k in idx]
        self.timestamps = np.array([r.stamp_ns * 1e-9 for r, _ in self._pairs])
        self._depth_scale = scale
        self.camera_frame = (camera_frame or self._rgb_frame_id or "").lstrip("/")
        tree = _TfTree(index.tfs)
        T_base_from_cam, base = tree.static_chain(self.camera_frame, base_frame)
        self.camera = self._camera(index.infos.get(self.info_topic), T_base_from_cam, scale)
        self._registration = self._depth_registration(index.infos.get(self.depth_info_topic), tree, index.rs_ext)
        self.base_frame = base
        self.poses = self._poses(tree, index.odo, base)
        self.gt_poses = None

    def _side_connections(self, by_topic: dict, pose_topic: str | None) -> list:
        """The connections read besides the images: camera infos, poses (/tf, or nav_msgs/Odometry topics),
        RealSense viewer extrinsics and depth units."""
        conns = self._reader.connections
        pose_conns = []
        if TF in self.topics.values() and pose_topic in (None, "tf"):
            pose_conns = [c for c in conns if c.msgtype == TF]
        odo_topics = sorted(t for t, ty in self.topics.items() if ty == ODOMETRY)
        if pose_topic not in (None, "tf"):
            if self.topics.get(pose_topic) != ODOMETRY:
                raise InputError(self.root, f"pose topic {pose_topic!r} is not a nav_msgs/Odometry topic "
                                            f"(Odometry topics: {odo_topics or 'none'})")
            odo_topics = [pose_topic]
        pose_conns += [c for t in odo_topics for c in by_topic[t]]
        info_conns = [c for t in {self.info_topic, self.depth_info_topic} - {None} for c in by_topic[t]]
        rs_tf = [c for c in conns if c.msgtype == TRANSFORM and "/tf/" in c.topic]
        depth_units = [c for c in conns if c.topic.endswith("Depth Units/value")]  # RealSense viewer bags
        return info_conns + pose_conns + depth_units + rs_tf

    def _index(self, side_connections: list) -> "_Index":
        """The index pass: one read of the image topics' messages (header stamps only kept) and the rest."""
        ix = _Index()
        rgb_ids = {c.id for c in self._rgb_conns}
        depth_ids = {c.id for c in self._depth_conns}
        self._rgb_frame_id = self._depth_frame_id = None
        ros2, checked = bool(self._reader.is2), set()
        for c, t, raw in self._reader.messages(connections=self._rgb_conns + self._depth_conns + side_connections):
            if c.id in rgb_ids or c.id in depth_ids:
                lst = ix.rgb if c.id in rgb_ids else ix.depth
                dup = lst[-1].dup + 1 if lst and lst[-1].time_ns == t else 0
                if c.id in checked:  # the image itself is read later, when its frame is asked for
                    stamp = _raw_stamp_ns(raw, ros2)
                else:
                    msg = self._reader.deserialize(raw, c.msgtype)
                    stamp = _stamp_ns(msg.header)
                    if _raw_stamp_ns(raw, ros2) == stamp:
                        checked.add(c.id)
                    if c.id in rgb_ids:
                        self._rgb_frame_id = self._rgb_frame_id or msg.header.frame_id
                    else:
                        self._depth_frame_id = self._depth_frame_id or msg.header.frame_id
                lst.append(_Msg(t, dup, stamp))
            else:
                ix.add(c, self._reader.deserialize(raw, c.msgtype))
        if not ix.rgb or not ix.depth:
            raise InputError(self.root, f"no messages on {self._rgb_topic if not ix.rgb else self._depth_topic}")
        return ix

    def _pair(self, rgb: list, depth: list, tolerance_s: float, pairing: str) -> list:
        """(colour, depth) message pairs by header stamp (:func:`~.tum.pair_times`)."""
        t_rgb = np.array([m.stamp_ns for m in rgb], dtype=np.float64) * 1e-9
        t_depth = np.array([m.stamp_ns for m in depth], dtype=np.float64) * 1e-9
        pairs = pair_times(t_rgb, t_depth, tolerance_s, pairing)
        if not pairs:
            raise InputError(self.root, f"no {self._depth_topic} message within {tolerance_s} s (header stamps) of a "
                                        f"{self._rgb_topic} message; raise input.sync_tolerance_s if the clocks differ")
        log.info("%s: colour %s (%d), depth %s (%d), %d pairs", self.root, self._rgb_topic, len(rgb),
                 self._depth_topic, len(depth), len(pairs))
        return [(rgb[i], depth[j]) for i, j in pairs]

    def describe_topics(self) -> str:
        """One line: which topics the reader took (``fruittrack check`` prints it)."""
        reg = " re-projected into the colour camera" if self._registration is not None else ""
        return (f"colour {self._rgb_topic}, depth {self._depth_topic}{reg}, CameraInfo {self.info_topic}; "
                f"{len(self.topics)} topics in the bag (--rgb-topic/--depth-topic/--info-topic choose others)")

    # ----------------------------------------------------------------------------------------- topics

    def _pick_image_topics(self, by_topic: dict, rgb_topic, depth_topic) -> tuple[str, str]:
        images = {t: cs for t, cs in by_topic.items() if cs[0].msgtype in (IMAGE, COMPRESSED)}
        for name, given in (("--rgb-topic", rgb_topic), ("--depth-topic", depth_topic)):
            if given is not None and given not in images:
                raise InputError(self.root, f"{name} {given!r} is not an Image/CompressedImage topic of the bag "
                                            f"(image topics: {', '.join(sorted(images)) or 'none'})")
        colour, depth = [], []
        for t, cs in images.items():
            kind = self._image_kind(cs)
            (colour if kind == "colour" else depth if kind == "depth" else []).append((t, cs[0].msgtype))
        topics = self._topic_list(by_topic)
        if rgb_topic is None:
            rgb_topic = self._choose(colour, _rank_colour, "colour", "--rgb-topic",
                                     "no colour image topic (sensor_msgs/Image rgb8/bgr8/mono8 or "
                                     f"CompressedImage); topics: {topics}")
        if depth_topic is None:
            depth_topic = self._choose(depth, _rank_depth, "depth", "--depth-topic",
                                       "no depth image topic (sensor_msgs/Image 16UC1 or 32FC1, or compressedDepth);"
                                       f" topics: {topics}; name it with --depth-topic")
        return rgb_topic, depth_topic

    def _choose(self, candidates: list, rank, what: str, flag: str, missing: str) -> str:
        """The best-ranked of ``candidates`` ((topic, msgtype) pairs); the others are logged."""
        if not candidates:
            raise InputError(self.root, missing)
        topic = min(candidates, key=lambda x: rank(*x))[0]
        if len(candidates) > 1:
            log.info("%s topic %s (also: %s; choose with %s)", what, topic,
                     ", ".join(t for t, _ in candidates if t != topic), flag)
        return topic

    def _image_kind(self, conns) -> str | None:
        """colour / depth from the first message's encoding (CompressedImage: its format)."""
        for c, _, raw in self._reader.messages(connections=conns):
            msg = self._reader.deserialize(raw, c.msgtype)
            if c.msgtype == COMPRESSED:
                return "depth" if "compresseddepth" in str(msg.format).lower() else "colour"
            enc = str(msg.encoding).lower()
            return "colour" if enc in COLOUR_ENCODINGS else "depth" if enc in DEPTH_ENCODINGS else None
        return None

    def _pick_info_topic(self, by_topic: dict, info_topic, image_topic: str | None = None) -> str | None:
        infos = sorted(t for t, cs in by_topic.items() if cs[0].msgtype == INFO)
        if info_topic is not None:
            if info_topic not in infos:
                raise InputError(self.root, f"--info-topic {info_topic!r} is not a CameraInfo topic "
                                            f"(CameraInfo topics: {', '.join(infos) or 'none'})")
            return info_topic
        if not infos:
            return None
        image_topic = image_topic or self._rgb_topic
        return max(infos, key=lambda t: (_common_prefix(t, image_topic), -len(t)))

    def _topic_list(self, by_topic: dict) -> str:
        return ", ".join(f"{t} ({cs[0].msgtype})" for t, cs in sorted(by_topic.items())) or "none"

    # ----------------------------------------------------------------------------------------- camera and poses

    def _camera(self, info, T_base_from_cam: np.ndarray, scale: float) -> Camera:
        if info is None:
            raise InputError(self.root, f"no sensor_msgs/CameraInfo topic for {self._rgb_topic}: the intrinsics are "
                                        "unknown; record the camera_info topic or name it with --info-topic")
        K = np.asarray(info.k if hasattr(info, "k") else info.K, dtype=np.float64).reshape(3, 3)
        w, h = int(info.width), int(info.height)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError(self.root, f"{self.info_topic}: CameraInfo K has no focal length (uncalibrated camera)")
        if w <= 0 or h <= 0:  # some drivers leave the size empty: take it from the first colour image
            img = self.read_rgb_raw(0)
            h, w = img.shape[:2]
        return Camera(w, h, K, T_base_from_cam, scale)

    def _depth_registration(self, info, tree: "_TfTree", rs_ext: dict):
        """(K_depth, T_colour_from_depth) when the depth topic has its own camera (a RealSense viewer bag's raw
        depth stream, /camera/depth/image_rect_raw), else None (depth already registered to colour)."""
        if info is None or self.depth_info_topic == self.info_topic:
            return None
        K_d = np.asarray(info.k if hasattr(info, "k") else info.K, dtype=np.float64).reshape(3, 3)
        same = np.allclose(K_d, self.camera.K) and (int(info.width), int(info.height)) == (self.camera.width,
                                                                                           self.camera.height)
        if same:
            return None
        # RealSense viewer bags: <stream prefix>/tf/<ref> holds T_ref_from_stream (librealsense ros_writer).
        pre_c = self._rgb_topic.rsplit("/image/", 1)[0]
        pre_d = self._depth_topic.rsplit("/image/", 1)[0]
        for topic, T_ref_from_d in rs_ext.items():
            stream, ref = topic.rsplit("/tf/", 1)
            if stream == pre_d and f"{pre_c}/tf/{ref}" in rs_ext:
                from ..geometry import invert

                T = invert(rs_ext[f"{pre_c}/tf/{ref}"]) @ T_ref_from_d
                log.info("%s: registering depth (%s) to colour with the RealSense extrinsics", self.root,
                         self._depth_topic)
                return K_d, T
        fc, fd = self.camera_frame, (self._depth_frame_id or "").lstrip("/")
        if fc and fd and tree.knows(fc) and tree.knows(fd):
            from ..geometry import invert

            T_rc, root_c = tree.static_chain(fc, None)
            T_rd, root_d = tree.static_chain(fd, None)
            if root_c == root_d:
                log.info("%s: registering depth (%s) to colour through TF %s -> %s", self.root, self._depth_topic,
                         fd, fc)
                return K_d, invert(T_rc) @ T_rd
        raise InputError(self.root, f"depth topic {self._depth_topic} has its own camera (CameraInfo "
                                    f"{self.depth_info_topic}: {info.width}x{info.height}, fx {K_d[0, 0]:.1f}), not "
                                    f"the colour camera's, and the bag holds no extrinsics between them (TF or "
                                    f"RealSense tf topics): record depth aligned to colour (RealSense: "
                                    f"aligned_depth_to_color) or pass --depth-topic")

    def _poses(self, tree: "_TfTree", odo: dict, base: str) -> np.ndarray | None:
        """world_from_base at each frame's colour stamp (TF chain from its root to ``base``, or Odometry)."""
        ts = np.array([r.stamp_ns for r, _ in self._pairs], dtype=np.int64)
        if tree.has_dynamic(base):
            return tree.world_from(base, ts)
        for topic, rows in odo.items():
            times = np.array([r[0] for r in rows], dtype=np.int64)
            T = np.array([r[3] for r in rows])
            child = rows[0][2]
            poses = _interpolate(times, T, ts)
            if poses is None:
                log.warning("%s: %s does not cover the frames' stamps; no given poses", self.root, topic)
                continue
            if child and child != base and tree.knows(child):
                T_child_from_base, _ = tree.static_chain(base, child)
                poses = poses @ T_child_from_base
            return poses
        return None

    # ----------------------------------------------------------------------------------------- frames

    def __len__(self) -> int:
        return len(self._pairs)

    def _read(self, which: int, i: int):
        """Raw message of frame i (0: colour, 1: depth) through the streaming iterator."""
        want = self._pairs[i][which]
        with self._lock:
            st = self._stream
            key = (which, want.ordinal)
            if st is None or st.passed(key) or (key not in st.buffer and st.pos_time > want.time_ns):
                st = self._stream = _Stream(self._reader, self._rgb_conns + self._depth_conns,
                                            {c.id for c in self._rgb_conns}, want.time_ns)
            needed = {(w, p[w].ordinal) for p in self._pairs[i: i + 8] for w in (0, 1)}
            return st.take(key, needed)

    def read_rgb_raw(self, i: int) -> np.ndarray:
        c, msg = self._read(0, i)
        return decode_image(msg, c.msgtype, f"{self.root}:{c.topic}", False, self._depth_scale)

    def read_rgb(self, i: int) -> np.ndarray:
        img = self.read_rgb_raw(i)
        self._check_size(self._rgb_topic, img)
        return img

    def read_depth(self, i: int) -> np.ndarray:
        c, msg = self._read(1, i)
        d = decode_image(msg, c.msgtype, f"{self.root}:{c.topic}", True, self._depth_scale)
        if self._registration is not None:
            K_d, T = self._registration
            d = register_depth(d, K_d, self.camera.K, T, (self.camera.width, self.camera.height))
        self._check_size(self._depth_topic, d)
        return d

    def frame(self, i: int) -> Frame:
        return Frame(i, self.stems[i], self.read_rgb(i), self.read_depth(i))

    def __iter__(self):
        for i in range(len(self)):
            yield self.frame(i)

    @property
    def has_masks(self) -> bool:
        return self.masks_dir.is_dir()

    def _check_size(self, topic: str, img: np.ndarray) -> None:
        h, w = img.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            raise InputError(f"{self.root}:{topic}", f"expected {self.camera.width}x{self.camera.height} "
                                                     f"(CameraInfo {self.info_topic}), got {w}x{h}")

    def close(self) -> None:
        self._stream = None
        self._reader.close()


class _Stream:
    """One pass over the image topics from a bag time on, keeping only messages that frames soon ask for."""

    def __init__(self, reader, conns, rgb_ids: set, start_ns: int):
        self.reader = reader
        self.it = reader.messages(connections=conns, start=start_ns)
        self.rgb_ids = rgb_ids
        self.pos_time = start_ns
        self.last: dict = {}  # which -> (time_ns, dup) of the last message seen
        self.buffer: dict = {}

    def passed(self, key) -> bool:
        """Whether the stream is beyond ``key`` (which, (time_ns, dup)) without having kept it."""
        last = self.last.get(key[0])
        return key not in self.buffer and last is not None and key[1] <= last

    def take(self, key, needed: set):
        if key in self.buffer:
            return self.buffer.pop(key)
        for c, t, raw in self.it:
            which = 0 if c.id in self.rgb_ids else 1
            prev = self.last.get(which)
            dup = prev[1] + 1 if prev is not None and prev[0] == t else 0
            self.last[which] = (t, dup)
            self.pos_time = t
            k = (which, (t, dup))
            if k == key:
                return c, self.reader.deserialize(raw, c.msgtype)
            if k in needed:
                self.buffer[k] = (c, self.reader.deserialize(raw, c.msgtype))
            for old in [b for b in self.buffer if b not in needed]:
                del self.buffer[old]
        raise InputError(str(key), "frame message not found in the bag (was it truncated?)")


def _interpolate(times: np.ndarray, T: np.ndarray, query: np.ndarray, slack_ns: int = 50_000_000) -> np.ndarray | None:
    """Poses (Q,4,4) at ``query`` ns: linear in translation, slerp in rotation; None outside the range."""
    from scipy.spatial.transform import Rotation, Slerp

    order = np.argsort(times, kind="stable")
    times, T = times[order], T[order]
    times, keep = np.unique(times, return_index=True)
    T = T[keep]
    if len(times) == 0 or query.min() < times[0] - slack_ns or query.max() > times[-1] + slack_ns:
        return None
    if len(times) == 1:
        return np.repeat(T[:1], len(query), axis=0)
    q = np.clip(query, times[0], times[-1])
    out = np.tile(np.eye(4), (len(q), 1, 1))
    exact = np.searchsorted(times, q)
    hit = (exact < len(times)) & (times[np.minimum(exact, len(times) - 1)] == q)
    out[hit] = T[exact[hit]]
    if (~hit).any():
        tq = (q[~hit] - times[0]).astype(np.float64)
        tt = (times - times[0]).astype(np.float64)
        out[~hit, :3, :3] = Slerp(tt, Rotation.from_matrix(T[:, :3, :3]))(tq).as_matrix()
        for a in range(3):
            out[~hit, a, 3] = np.interp(tq, tt, T[:, a, 3])
    return out


class _TfTree:
    """The TF tree of a bag: static edges (tf_static, or dynamic edges that never change) and moving edges."""

    def __init__(self, tfs: list):
        self.parent: dict = {}
        self.static: dict = {}
        self.dynamic: dict = {}
        for static, t, parent, child, T in tfs:
            self.parent.setdefault(child, parent)
            if static:
                self.static[child] = T
            else:
                self.dynamic.setdefault(child, []).append((t, T))
        for child, rows in list(self.dynamic.items()):
            if all(np.array_equal(rows[0][1], r[1]) for r in rows):  # a "moving" edge that never moves
                self.static[child] = rows[0][1]
                del self.dynamic[child]

    def knows(self, frame: str) -> bool:
        return frame in self.parent

    def has_dynamic(self, frame: str) -> bool:
        f = frame
        while f in self.parent:
            if f in self.dynamic:
                return True
            f = self.parent[f]
        return False

    def static_chain(self, camera: str, base: str | None) -> tuple[np.ndarray, str]:
        """T_base_from_cam through static edges from ``camera`` up to ``base`` (None: the first frame whose
        edge to its parent moves, else the root)."""
        T = np.eye(4)
        f = camera
        while f in self.parent and f != base and (base is not None or f not in self.dynamic):
            if f in self.dynamic:
                raise InputError(camera, f"the TF chain from {camera} to {base} moves ({f}); "
                                         "choose --base-frame below the moving link")
            T = self.static[f] @ T
            f = self.parent[f]
        if base is not None and f != base:
            raise InputError(camera, f"no TF chain from camera frame {camera!r} to base frame {base!r}")
        return T, f

    def world_from(self, frame: str, ts: np.ndarray) -> np.ndarray | None:
        """root_from_frame at times ``ts`` (ns), composing every edge up to the tree's root."""
        out = np.tile(np.eye(4), (len(ts), 1, 1))
        f = frame
        while f in self.parent:
            if f in self.dynamic:
                rows = self.dynamic[f]
                E = _interpolate(np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows]), ts)
                if E is None:
                    return None
            else:
                E = self.static[f][None]
            out = E @ out
            f = self.parent[f]
        return out
