"""Write a session as a ROS 1 or ROS 2 bag with ``rosbags`` (tests, benchmarks, sharing with ROS users).

Topics: /camera/color/image_raw (Image rgb8/bgr8) or /camera/color/image_raw/compressed (CompressedImage
png/jpeg), /camera/aligned_depth_to_color/image_raw (16UC1 mm or 32FC1 m), /camera/color/camera_info, /tf
(world -> base per frame, from the poses) and /tf_static (base -> camera, from the extrinsics).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from ..io import Camera


class _Messages:
    """The ROS messages of one bag, built with the ``rosbags`` type store of ROS 1 (Noetic) or ROS 2 (Humble)."""

    def __init__(self, ros: int):
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self.ros = ros
        self.store = ts = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in ts.types:
            ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
        self.T = ts.types
        self.serialize: Callable = ts.serialize_ros1 if ros == 1 else ts.serialize_cdr

    def header(self, ns: int, frame: str):
        T = self.T
        stamp = T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        if self.ros == 1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def _pose_parts(self, t, q):
        G = "geometry_msgs/msg/"
        return (self.T[G + "Vector3"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
                self.T[G + "Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))

    def tf(self, ns: int, parent: str, child: str, t, q):
        """A tf2_msgs/TFMessage with the one transform parent -> child."""
        G = "geometry_msgs/msg/"
        v, r = self._pose_parts(t, q)
        stamped = self.T[G + "TransformStamped"](header=self.header(ns, parent), child_frame_id=child,
                                                 transform=self.T[G + "Transform"](translation=v, rotation=r))
        return self.T["tf2_msgs/msg/TFMessage"](transforms=[stamped])

    def colour(self, hd, rgb: np.ndarray, encoding: str):
        """sensor_msgs/Image (rgb8, bgr8) or CompressedImage (png, jpeg) of an RGB image."""
        import cv2

        if encoding in ("png", "jpeg"):
            ok, buf = cv2.imencode("." + ("png" if encoding == "png" else "jpg"), rgb[:, :, ::-1])
            return self.T["sensor_msgs/msg/CompressedImage"](header=hd, format=encoding, data=buf.reshape(-1))
        img = rgb if encoding == "rgb8" else rgb[:, :, ::-1]
        h, w = img.shape[:2]
        return self.T["sensor_msgs/msg/Image"](header=hd, height=h, width=w, encoding=encoding, is_bigendian=0,
                                               step=3 * w, data=np.ascontiguousarray(img).reshape(-1))

    def depth(self, hd, depth_m: np.ndarray, encoding: str, depth_scale: float):
        """sensor_msgs/Image of depth: 16UC1 (``depth_scale`` per metre) or 32FC1 (metres)."""
        if encoding == "16UC1":
            raw = np.clip(np.round(depth_m.astype(np.float64) * depth_scale), 0, 65535).astype("<u2")
        else:
            raw = depth_m.astype("<f4")
        h, w = raw.shape
        return self.T["sensor_msgs/msg/Image"](header=hd, height=h, width=w, encoding=encoding, is_bigendian=0,
                                               step=raw.itemsize * w, data=raw.view(np.uint8).reshape(-1))

    def camera_info(self, camera: Camera) -> Callable:
        """A function of a header giving the camera's sensor_msgs/CameraInfo (pinhole, no distortion)."""
        T = self.T
        P = np.zeros((3, 4))
        P[:, :3] = camera.K
        names = ("D", "K", "R", "P") if self.ros == 1 else ("d", "k", "r", "p")
        kw = dict(height=camera.height, width=camera.width, distortion_model="plumb_bob", binning_x=0, binning_y=0,
                  roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                           do_rectify=False))
        kw.update(dict(zip(names, (np.zeros(5), np.asarray(camera.K, np.float64).reshape(-1), np.eye(3).reshape(-1),
                                   P.reshape(-1)))))
        return lambda hd: T["sensor_msgs/msg/CameraInfo"](header=hd, **kw)

    def odometry(self, ns: int, world_frame: str, base_frame: str, T_world_from_base: np.ndarray):
        """nav_msgs/Odometry with the pose (zero twist and covariances)."""
        from ..geometry import R_to_quat_xyzw

        T, G = self.T, "geometry_msgs/msg/"
        v, r = self._pose_parts(T_world_from_base[:3, 3], R_to_quat_xyzw(T_world_from_base[:3, :3]))
        pose = T[G + "PoseWithCovariance"](pose=T[G + "Pose"](position=T[G + "Point"](x=v.x, y=v.y, z=v.z),
                                                              orientation=r), covariance=np.zeros(36))
        zero = T[G + "Vector3"](x=0.0, y=0.0, z=0.0)
        twist = T[G + "TwistWithCovariance"](twist=T[G + "Twist"](linear=zero, angular=zero), covariance=np.zeros(36))
        return T["nav_msgs/msg/Odometry"](header=self.header(ns, world_frame), child_frame_id=base_frame, pose=pose,
                                          twist=twist)


def _open_writer(path: Path, ros: int, storage: str):
    if ros == 1:
        from rosbags.rosbag1 import Writer

        return Writer(path)
    from rosbags.rosbag2 import StoragePlugin, Writer

    return Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)


def write_bag(path: str | Path, camera: Camera, frames: Iterable, *, ros: int = 1, storage: str = "sqlite3",
              colour: str = "rgb8", depth: str = "16UC1", poses: np.ndarray | None = None, rate_hz: float = 30.0,
              t0_s: float = 1_700_000_000.0, quat_base_from_cam: np.ndarray | None = None,
              depth_scale: float = 1000.0, base_frame: str = "base_link", world_frame: str = "odom",
              camera_frame: str = "camera_color_optical_frame", pose_source: str = "tf") -> Path:
    """``frames``: (rgb uint8 (H,W,3), depth_m float32 (H,W)) per frame, stamped t0 + k / rate.

    colour: rgb8, bgr8, png or jpeg (CompressedImage); depth: 16UC1 (``depth_scale`` per metre) or 32FC1 (m).
    ``quat_base_from_cam`` (xyzw): the extrinsics' quaternion as given (default: from the rotation matrix).
    ``pose_source``: the poses as /tf (world -> base) or as a nav_msgs/Odometry topic /odom.
    """
    from ..geometry import R_to_quat_xyzw

    path = Path(path)
    m = _Messages(ros)
    compressed = colour in ("png", "jpeg")
    with _open_writer(path, ros, storage) as writer:
        def connection(topic: str, msgtype: str):
            c = writer.add_connection(topic, msgtype, typestore=m.store)
            return lambda ns, msg: writer.write(c, ns, m.serialize(msg, msgtype))

        put_rgb = connection("/camera/color/image_raw" + ("/compressed" if compressed else ""),
                             "sensor_msgs/msg/" + ("CompressedImage" if compressed else "Image"))
        put_depth = connection("/camera/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image")
        put_info = connection("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo")
        put_tf = put_odo = None
        if poses is not None and pose_source == "tf":
            put_tf = connection("/tf", "tf2_msgs/msg/TFMessage")
        elif poses is not None:
            put_odo = connection("/odom", "nav_msgs/msg/Odometry")
        put_static = connection("/tf_static", "tf2_msgs/msg/TFMessage")
        Tbc = camera.T_base_from_cam
        q = quat_base_from_cam if quat_base_from_cam is not None else R_to_quat_xyzw(Tbc[:3, :3])
        ns0 = int(round(t0_s * 1e9))
        put_static(ns0, m.tf(ns0, base_frame, camera_frame, Tbc[:3, 3], q))
        info = m.camera_info(camera)
        for k, (rgb, depth_m) in enumerate(frames):
            ns = ns0 + int(round(k * 1e9 / rate_hz))
            hd = m.header(ns, camera_frame)
            put_rgb(ns, m.colour(hd, rgb, colour))
            put_depth(ns, m.depth(hd, depth_m, depth, depth_scale))
            put_info(ns, info(hd))
            if put_odo is not None:
                put_odo(ns, m.odometry(ns, world_frame, base_frame, poses[k]))
            if put_tf is not None:
                Tw = poses[k]
                put_tf(ns, m.tf(ns, world_frame, base_frame, Tw[:3, 3], R_to_quat_xyzw(Tw[:3, :3])))
    return path
