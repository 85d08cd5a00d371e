"""Dataloaders behind one interface (``base.SequenceReader``): the fruittrack folder layout, TUM RGB-D folders
and ROS 1 / ROS 2 bags. ``open_sequence`` guesses the format from the path; ``input.format`` overrides it."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import InputError
from .base import FrameSelection, SequenceReader, timestamps_of

if TYPE_CHECKING:
    from ..config import Config

__all__ = ["FORMATS", "FrameSelection", "SequenceReader", "guess_format", "open_sequence", "open_from_config",
           "timestamps_of"]

FORMATS = ("folder", "tum", "rosbag")


def guess_format(path: str | Path) -> str:
    """folder (params.yaml + rgb/), tum (rgb.txt + depth.txt), rosbag (.bag / .mcap / .db3 or a folder with a
    ROS 2 metadata.yaml)."""
    from .rosbag import is_bag
    from .tum import is_tum_folder

    path = Path(path)
    if not path.exists():
        raise InputError(path, "missing; expected a sequence folder, a TUM RGB-D folder or a ROS bag")
    if is_bag(path):
        return "rosbag"
    if is_tum_folder(path):
        return "tum"
    if path.is_dir():
        return "folder"
    raise InputError(path, "unknown input: expected a sequence folder (rgb/, depth/, params.yaml), a TUM RGB-D "
                           "folder (rgb.txt, depth.txt), a ROS 1 .bag or a ROS 2 bag (folder, .mcap, .db3)")


def open_sequence(path: str | Path, format: str | None = None, *, depth_scale: float | None = None,
                  max_frames: int = -1, start: int = 0, step: int = 1, tolerance_s: float = 0.02,
                  pairing: str = "in_order", tum_camera: str | None = None, rgb_topic: str | None = None,
                  depth_topic: str | None = None, info_topic: str | None = None, pose_topic: str | None = None,
                  base_frame: str | None = None, camera_frame: str | None = None) -> SequenceReader:
    """The reader of ``path`` (format guessed when None); frames start, start+step, ... (max_frames of them)."""
    fmt = format or guess_format(path)
    sel = FrameSelection(start, step, max_frames)
    if fmt == "folder":
        from .folder import FolderSequence

        return FolderSequence(path, depth_scale, sel)
    if fmt == "tum":
        from .tum import TumSequence

        return TumSequence(path, depth_scale, sel, tolerance_s, tum_camera, pairing)
    if fmt == "rosbag":
        from .rosbag import BagSequence

        return BagSequence(path, depth_scale, sel, tolerance_s, pairing, rgb_topic, depth_topic, info_topic,
                           pose_topic, base_frame, camera_frame)
    raise InputError(path, f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")


def open_from_config(path: str | Path, cfg: "Config") -> SequenceReader:
    """``open_sequence`` with the settings of ``cfg.input`` and ``cfg.dataset``."""
    i = cfg.input
    return open_sequence(path, i.format, depth_scale=cfg.dataset.depth_scale, max_frames=cfg.dataset.max_frames,
                         start=i.start_frame, step=i.frame_step, tolerance_s=i.sync_tolerance_s, pairing=i.pairing,
                         tum_camera=i.tum_camera, rgb_topic=i.rgb_topic, depth_topic=i.depth_topic,
                         info_topic=i.info_topic, pose_topic=i.pose_topic, base_frame=i.base_frame,
                         camera_frame=i.camera_frame)
