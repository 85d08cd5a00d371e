"""The output folder of ``map`` and ``associate``: fixed file names that other tools and tests read.

- ``map.ply``: xyz float32, red/green/blue uchar, ``int instance_id`` (0 = background) per point.
- ``map.npz``: ``points (N,3) float32``, ``colors (N,3) uint8``, ``labels (N,) int32``, ``poses (F,4,4)``
  world_from_base, ``fruit_ids (M,) int32``, ``fruit_centroids (M,3)``, ``fruit_hue_deg (M,)``, ``stems (F,)``,
  ``far_points (K,3) float32``: what the odometry registered beyond the fruit gate (one point per ICP voxel), the
  static anchors of a later ``associate``.
- ``poses.txt`` (KITTI), ``fruits.csv`` (``id,x,y,z,n_observations,first_frame,last_frame,diameter_m,volume_m3,
  n_views,quality,hue_deg``; :mod:`fruittrack.fruit_size`): ``diameter_m`` is the sphere fit to the fruit's own
  map points where ``quality`` is ``ok``, else the silhouette estimate (:mod:`fruittrack.instances` rule 4);
  ``volume_m3`` the sphere of that diameter; ``n_views`` the frames that saw the fruit; ``hue_deg`` the circular
  mean hue of its map points (``map.npz``'s ``fruit_hue_deg`` is the hue of its median mask colour, which the
  association's ripening order uses). Files of older versions end at ``diameter_m`` and still read.
- ``fruits/<id>.ply`` (``--export-fruits``): each fruit's own map points, xyz float32 and colours, world frame.
- ``masks/<stem>.png``: uint16 tracked ids per frame (0 = background), written by the pipeline.
- ``config.yaml`` (resolved), ``summary.json``.
"""

from __future__ import annotations

import csv
import io as _io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError, OutputError
from .io import format_kitti_poses, import_open3d

FRUITS_HEADER = ["id", "x", "y", "z", "n_observations", "first_frame", "last_frame", "diameter_m"]
# The measurement columns (issue 16); a fruits.csv without them (older versions) still reads.
MEASUREMENT_HEADER = ["volume_m3", "n_views", "quality", "hue_deg"]
BACKGROUND_ID = 0
# The map.ply of a map without points (the same properties as Open3D writes for a non-empty one).
EMPTY_PLY = (b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
             b"property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
             b"property int instance_id\nend_header\n")


@dataclass
class FruitTable:
    ids: np.ndarray  # (M,) int
    centroids: np.ndarray  # (M,3) world
    n_observations: np.ndarray  # (M,)
    first_frame: np.ndarray  # (M,)
    last_frame: np.ndarray  # (M,)
    diameter_m: np.ndarray  # (M,)
    hue_deg: np.ndarray | None = None  # (M,) ripeness hue (tracking.ripeness_hue_deg), kept in map.npz
    # The measurement (fruit_size; None when read from an older fruits.csv):
    volume_m3: np.ndarray | None = None  # (M,)
    n_views: np.ndarray | None = None  # (M,) frames that saw the fruit
    quality: np.ndarray | None = None  # (M,) str: fruit_size.QUALITIES
    hue_mean_deg: np.ndarray | None = None  # (M,) circular mean hue of its map points: fruits.csv's hue_deg
    view_frames: list | None = None  # M int arrays: the frames that saw each fruit (not written)

    @staticmethod
    def empty() -> "FruitTable":
        z = np.zeros(0, np.int64)
        return FruitTable(z.copy(), np.zeros((0, 3)), z.copy(), z.copy(), z.copy(), np.zeros(0), np.zeros(0),
                          view_frames=[])

    @staticmethod
    def from_fruits(fruits: list) -> "FruitTable":
        """One row per fruit, each a :class:`~fruittrack.tracking.Track` (all observations of the fruit, e.g.
        ``SessionResult.fruits()``): median centroid, observation count, first and last frame, diameter and
        ripeness hue by the track's own rules."""
        if not fruits:
            return FruitTable.empty()
        return FruitTable(np.array([t.id for t in fruits], np.int64),
                          np.array([t.robust_centroid() for t in fruits]),
                          np.array([t.n_observations for t in fruits], np.int64),
                          np.array([t.first_frame for t in fruits], np.int64),
                          np.array([t.last_frame for t in fruits], np.int64),
                          np.array([t.diameter() for t in fruits]),
                          np.array([t.hue_deg() for t in fruits], dtype=np.float64),
                          view_frames=[np.unique(np.asarray(t.frames, np.int64)) for t in fruits])

    def __len__(self) -> int:
        return len(self.ids)

    def to_csv(self) -> str:
        buf = _io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        measured = self.quality is not None
        w.writerow(FRUITS_HEADER + (MEASUREMENT_HEADER if measured else []))
        for k in range(len(self.ids)):
            x, y, z = self.centroids[k]
            row = [int(self.ids[k]), f"{x:.6f}", f"{y:.6f}", f"{z:.6f}", int(self.n_observations[k]),
                   int(self.first_frame[k]), int(self.last_frame[k]), f"{self.diameter_m[k]:.6f}"]
            if measured:
                row += [f"{self.volume_m3[k]:.6e}", int(self.n_views[k]), str(self.quality[k]),
                        f"{self.hue_mean_deg[k]:.3f}"]
            w.writerow(row)
        return buf.getvalue()


def read_fruits_csv(path: Path) -> FruitTable:
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            header = reader.fieldnames
    except OSError as e:
        raise InputError(path, f"cannot read ({e.strerror}); expected fruits.csv") from None
    except (UnicodeDecodeError, csv.Error):
        raise InputError(path, f"not a text CSV; expected a CSV with header {','.join(FRUITS_HEADER)}") from None
    if not header or any(h not in header for h in FRUITS_HEADER):
        raise InputError(path, f"expected a CSV with header {','.join(FRUITS_HEADER)}"
                               + (" (the file is empty)" if not header else ""))
    try:
        return FruitTable(
            np.array([int(r["id"]) for r in rows], np.int64),
            np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in rows]).reshape(-1, 3),
            np.array([int(r["n_observations"]) for r in rows], np.int64),
            np.array([int(r["first_frame"]) for r in rows], np.int64),
            np.array([int(r["last_frame"]) for r in rows], np.int64),
            np.array([float(r["diameter_m"]) for r in rows]),
            **_read_measurement(path, rows, header),
        )
    except (KeyError, ValueError, TypeError):
        raise InputError(path, f"expected a CSV with header {','.join(FRUITS_HEADER)}"
                               f"[,{','.join(MEASUREMENT_HEADER)}]") from None


def _read_measurement(path: Path, rows: list, header: list) -> dict:
    """The measurement columns of a fruits.csv that has them all (FruitTable fields), else nothing."""
    if any(h not in header for h in MEASUREMENT_HEADER):
        return {}
    from .fruit_size import QUALITIES

    quality = np.array([r["quality"] for r in rows], dtype=str)
    unknown = [q for q in quality.tolist() if q not in QUALITIES]
    if unknown:
        raise InputError(path, f"quality {unknown[0]!r}; expected one of {', '.join(QUALITIES)}")
    return {"volume_m3": np.array([float(r["volume_m3"]) for r in rows]),
            "n_views": np.array([int(r["n_views"]) for r in rows], np.int64), "quality": quality,
            "hue_mean_deg": np.array([float(r["hue_deg"]) for r in rows])}


@dataclass
class MapProducts:
    points: np.ndarray  # (N,3) world
    colors: np.ndarray  # (N,3) uint8
    labels: np.ndarray  # (N,) int, 0 = background
    poses: np.ndarray  # (F,4,4) world_from_base
    stems: list
    fruits: FruitTable
    extra: dict = field(default_factory=dict)  # more arrays for map.npz


def write_labelled_ply(path: Path, points: np.ndarray, colors: np.ndarray, labels: np.ndarray) -> None:
    """Binary PLY with ``int instance_id`` (0 = background) through Open3D's tensor API."""
    if labels.size and (labels.max() > np.iinfo(np.int32).max or labels.min() < np.iinfo(np.int32).min):
        raise OutputError(f"{path}: instance ids do not fit int32")
    if len(points) == 0:  # Open3D refuses to write a cloud without points; an empty map is still a valid map
        Path(path).write_bytes(EMPTY_PLY)
        return
    o3d = import_open3d()
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32)))
    pcd.point.colors = o3d.core.Tensor(np.ascontiguousarray(colors, dtype=np.uint8))
    pcd.point["instance_id"] = o3d.core.Tensor(np.ascontiguousarray(labels, dtype=np.int32).reshape(-1, 1))
    if not o3d.t.io.write_point_cloud(str(path), pcd, write_ascii=False):
        raise OutputError(f"{path}: Open3D could not write the PLY file")


def read_labelled_ply(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not Path(path).is_file():
        raise InputError(path, "missing; expected a PLY point cloud")
    with open(path, "rb") as f:
        if f.read(len(EMPTY_PLY) + 1) == EMPTY_PLY:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.int64)
    o3d = import_open3d()
    pcd = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pcd.point:
        raise InputError(path, "expected a PLY point cloud with x, y, z")
    pts = pcd.point.positions.numpy().astype(np.float64)
    cols = pcd.point.colors.numpy() if "colors" in pcd.point else np.zeros((len(pts), 3), np.uint8)
    if "instance_id" not in pcd.point:
        raise InputError(path, "expected a per-point 'int instance_id' property")
    return pts, cols, pcd.point["instance_id"].numpy().reshape(-1).astype(np.int64)


def write_map_products(folder: Path, products: MapProducts) -> None:
    p = products
    write_labelled_ply(folder / "map.ply", p.points, p.colors, p.labels)
    np.savez_compressed(
        folder / "map.npz",
        points=p.points.astype(np.float32),
        colors=p.colors.astype(np.uint8),
        labels=p.labels.astype(np.int32),
        poses=p.poses.astype(np.float64),
        stems=np.array(p.stems, dtype=str),
        fruit_ids=p.fruits.ids.astype(np.int32),
        fruit_centroids=p.fruits.centroids.astype(np.float64),
        fruit_hue_deg=(np.full(len(p.fruits), np.nan) if p.fruits.hue_deg is None else p.fruits.hue_deg),
        **p.extra,
    )
    (folder / "poses.txt").write_text(format_kitti_poses(p.poses))
    (folder / "fruits.csv").write_text(p.fruits.to_csv())


@dataclass
class MapOutput:
    """A finished ``map``/``associate`` output folder, read back."""

    root: Path
    points: np.ndarray
    colors: np.ndarray
    labels: np.ndarray
    poses: np.ndarray
    stems: list
    fruits: FruitTable
    npz: dict

    @property
    def far_points(self) -> np.ndarray:
        """(K,3) world points registered beyond the fruit gate (empty for outputs without them)."""
        return self.npz.get("far_points", np.zeros((0, 3))).astype(np.float64).reshape(-1, 3)

    @property
    def masks_dir(self) -> Path:
        return self.root / "masks"

    def summary(self) -> dict:
        p = self.root / "summary.json"
        return json.loads(p.read_text()) if p.is_file() else {}


# Arrays of map.npz: name -> (trailing shape, must be finite, required). Older outputs lack the optional ones.
NPZ_ARRAYS = {
    "points": ((3,), True, True), "colors": ((3,), False, True), "labels": ((), False, True),
    "poses": ((4, 4), True, True), "fruit_ids": ((), False, True), "fruit_centroids": ((3,), True, True),
    "stems": ((), False, False), "fruit_hue_deg": ((), False, False), "far_points": ((3,), True, False),
}


def _check_npz(path: Path, data: dict) -> None:
    """Every array of map.npz present, of its shape, finite where it must be, of consistent lengths."""
    for name, (shape, finite, required) in NPZ_ARRAYS.items():
        if name not in data:
            if required:
                raise InputError(path, f"array '{name}' missing; expected the map.npz of 'fruittrack map' or "
                                       "'associate' (points, colors, labels, poses, fruit_ids, fruit_centroids)")
            continue
        a = data[name]
        if a.ndim != 1 + len(shape) or tuple(a.shape[1:]) != shape:
            want = "(N" + "".join(f",{k}" for k in shape) + ")"
            raise InputError(path, f"array '{name}': expected shape {want}, got {a.shape}")
        if name != "stems" and not np.issubdtype(a.dtype, np.number):
            raise InputError(path, f"array '{name}': expected numbers, got dtype {a.dtype}")
        if finite and not np.isfinite(a).all():
            raise InputError(path, f"array '{name}': expected finite numbers, got NaN or infinity")
    n, m = len(data["points"]), len(data["fruit_ids"])
    for name, want, what in (("colors", n, "points"), ("labels", n, "points"), ("fruit_centroids", m, "fruit_ids"),
                             ("fruit_hue_deg", m, "fruit_ids"), ("stems", len(data["poses"]), "poses")):
        if name in data and len(data[name]) != want:
            raise InputError(path, f"array '{name}': expected one entry per {what} ({want}), got {len(data[name])}")
    if len(np.unique(data["fruit_ids"])) != m:
        raise InputError(path, "array 'fruit_ids': expected distinct fruit ids")


def read_map_output(folder: str | Path) -> MapOutput:
    """A finished output folder of ``map`` or ``associate``, checked: every array of map.npz present, finite and
    of consistent length, and fruits.csv the same fruits as map.npz."""
    import zipfile
    import zlib

    folder = Path(folder)
    npz_path = folder / "map.npz"
    if not npz_path.is_file():
        raise InputError(npz_path, "missing; expected the output folder of 'fruittrack map' or 'associate'")
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        why = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputError(npz_path, f"unreadable or truncated ({why}); expected the map.npz of 'fruittrack map' "
                                   "or 'associate'") from None
    _check_npz(npz_path, data)
    points, colors, labels, poses = data["points"], data["colors"], data["labels"], data["poses"]
    csv_path = folder / "fruits.csv"
    fruits = read_fruits_csv(csv_path)
    ids = data["fruit_ids"].astype(np.int64)
    if len(fruits) != len(ids) or not np.array_equal(fruits.ids, ids):
        raise InputError(csv_path, f"expected the {len(ids)} fruit(s) of map.npz (fruit_ids), got {len(fruits)} "
                                   "row(s) with other ids; fruits.csv and map.npz come from different runs or one "
                                   "was edited")
    if not np.isfinite(fruits.centroids).all() or not np.allclose(fruits.centroids, data["fruit_centroids"],
                                                                   atol=1e-5):
        raise InputError(csv_path, "expected the fruit centroids of map.npz (fruit_centroids) in x, y, z")
    hue = data.get("fruit_hue_deg")
    if hue is not None:
        fruits.hue_deg = hue.astype(np.float64)
    stems = [str(s) for s in data.get("stems", np.array([], str))]
    return MapOutput(folder, points.astype(np.float64), colors, labels.astype(np.int64), poses, stems, fruits, data)
