"""``fruittrack organs``: the pipeline of Paffenholz & Harmening 2014 on several epochs of a plant.

Outputs in ``OUT``: ``epoch_<k>.ply`` (binary PLY, float x y z in metres in epoch 0's frame, uchar colours of the
organ, ``int instance_id`` = organ id, 0 = error class; points in input order), ``epoch_<k>.png`` (the same organ
in the same colour in every epoch, error class grey), ``organs.csv`` (the organ table), ``links.csv`` (organ ids
linked between consecutive epochs and their normalised warping cost, Eq. 5), ``referencing.json`` (poses and
residuals on the stable areas), ``summary.json`` (inputs, counts, seconds per stage), ``config.yaml``.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from ..errors import ConfigError, InputError
from .segmentation import Segmentation, SegmentationParams, group_indices, segment
from .shape import measure, surface_frame
from .temporal import MatchParams, match_epochs

log = logging.getLogger(__name__)

TABLE_HEADER = ("epoch,name,organ_id,points,area_m2,length_m,width_m,cx,cy,cz,nx,ny,nz")


@dataclass
class EpochResult:
    name: str
    points: np.ndarray  # (N,3) metres, epoch 0's frame
    organ_ids: np.ndarray  # (N,) 0 = error class
    segmentation: Segmentation
    table: list = field(default_factory=list)  # dicts, one per organ
    seconds: dict = field(default_factory=dict)


@dataclass
class OrgansResult:
    out: Path
    epochs: list
    links: list  # (epoch_from, epoch_to, organ_id, cost)
    referencing: dict
    seconds: float

    def summary_line(self) -> str:
        counts = ", ".join(f"{e.name}: {len(e.table)}" for e in self.epochs)
        return (f"organs: {len(self.epochs)} epochs ({counts} organs), {len(self.links)} links between epochs, "
                f"{self.seconds:.1f} s -> {self.out}")


def _check(c) -> None:
    for name in ("input_unit_m", "voxel_size_m", "normal_radius_m", "graph_radius_m", "fh_k", "match_radius_m",
                 "max_dtw_cost_m", "dp_tolerance_m", "icp_max_distance_m"):
        if not getattr(c, name) > 0:
            raise ConfigError(f"organs.{name}: expected a positive number, got {getattr(c, name)!r}")
    if c.graph_radius_m <= c.voxel_size_m:
        raise ConfigError(f"organs.graph_radius_m ({c.graph_radius_m}) must exceed organs.voxel_size_m "
                          f"({c.voxel_size_m}): otherwise the voxels have no neighbours")
    if c.up_axis not in (0, 1, 2):
        raise ConfigError(f"organs.up_axis: expected 0, 1 or 2, got {c.up_axis!r}")


def _transform(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def reference_epochs(epochs: list, c) -> tuple[list[np.ndarray], dict]:
    """Sec. 3.2-3.3: merge each epoch's survey positions, then register every epoch to epoch 0 on its stable
    areas. Returns the points of each epoch in epoch 0's frame and a JSON-able report."""
    from .referencing import icp, register_positions, stable_mask

    voxel = c.voxel_size_m
    clouds, report = [], {"epochs": []}
    for e in epochs:
        entry: dict = {"name": e.name, "positions": len(e.scans)}
        if len(e.scans) > 1:
            pts, poses, results = register_positions(e.scans, c.icp_max_distance_m, voxel, c.icp_max_iterations)
            entry["positions_icp"] = [{"fitness": r.fitness, "rmse_m": r.rmse_m, "fitness_apriori": r.fitness_before,
                                       "rmse_apriori_m": r.rmse_before_m} for r in results]
            entry["T_epoch_from_scanner"] = [T.tolist() for T in poses]
        else:
            pts = e.points
        clouds.append(pts)
        report["epochs"].append(entry)
    ref_stable = stable_mask(clouds[0], c.ground_height_m, c.ground_margin_m, c.up_axis)
    for k in range(1, len(clouds)):
        entry = report["epochs"][k]
        cur_stable = stable_mask(clouds[k], c.ground_height_m, c.ground_margin_m, c.up_axis)
        if ref_stable.sum() < c.min_stable_points or cur_stable.sum() < c.min_stable_points:
            log.info("epoch %s: %d / %d stable points (< organs.min_stable_points %d): taken as registered to %s",
                     entry["name"], int(cur_stable.sum()), int(ref_stable.sum()), c.min_stable_points,
                     report["epochs"][0]["name"])
            entry["temporal_icp"] = None
            continue
        r = icp(clouds[k][cur_stable], clouds[0][ref_stable], c.icp_max_distance_m, voxel, c.icp_max_iterations)
        if r.fitness < 0.3:
            log.warning("epoch %s: weak registration to %s on the stable areas (fitness %.2f, rmse %.1f mm)",
                        entry["name"], report["epochs"][0]["name"], r.fitness, 1000 * r.rmse_m)
        entry["temporal_icp"] = {"T_ref_from_epoch": r.T_target_from_source.tolist(), "fitness": r.fitness,
                                 "rmse_m": r.rmse_m, "fitness_before": r.fitness_before,
                                 "rmse_before_m": r.rmse_before_m, "stable_points": int(cur_stable.sum())}
        clouds[k] = _transform(r.T_target_from_source, clouds[k])
    return clouds, report


class _Ids:
    """Organ ids with union-find, so that two organs joined by a later epoch share one id everywhere."""

    def __init__(self) -> None:
        self.parent: dict = {}
        self.next = 1

    def new(self) -> int:
        i = self.next
        self.parent[i] = i
        self.next += 1
        return i

    def find(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def join(self, a: int, b: int) -> int:
        a, b = self.find(a), self.find(b)
        if a != b:
            a, b = min(a, b), max(a, b)
            self.parent[b] = a
        return a


def _segments(points: np.ndarray, labels: np.ndarray) -> dict:
    return {s: points[ix] for s, ix in group_indices(labels).items() if s > 0}


def organ_table(points: np.ndarray, ids: np.ndarray, up: np.ndarray) -> list[dict]:
    rows = []
    for oid, ix in sorted(group_indices(ids).items()):
        if oid <= 0:
            continue
        P = points[ix]
        frame = surface_frame(P, up)
        m = measure(P, frame)
        rows.append({"organ_id": int(oid), "points": int(len(ix)), "area_m2": m["area_m2"],
                     "length_m": m["length_m"], "width_m": m["width_m"], "centroid": P.mean(axis=0),
                     "normal": frame.axes[2]})
    return rows


def run_organs(inputs: list, out: str | Path, cfg, overwrite: bool = False,
               progress: Optional[Callable[[int, int], None]] = None) -> OrgansResult:
    """Referencing, spatial and temporal segmentation of the epochs ``inputs`` (oldest first) into ``out``."""
    from ..config import dump_yaml
    from ..io import atomic_output_dir
    from .io import read_epoch

    c = cfg.organs
    _check(c)
    if not inputs:
        raise InputError(Path("."), "expected at least one epoch (point cloud or folder)")
    t_start = time.perf_counter()
    epochs_in = [read_epoch(p, c.input_unit_m) for p in inputs]
    total = 2 * len(epochs_in) + 1
    done = 0
    clouds, report = reference_epochs(epochs_in, c)
    done += 1
    if progress:
        progress(done, total)
    up = np.eye(3)[c.up_axis]
    sp = SegmentationParams.from_config(c)
    mp = MatchParams(c.dp_tolerance_m, c.boundary_cell_m or 2 * c.voxel_size_m, c.match_radius_m,
                     c.max_dtw_cost_m, c.max_combine)
    results: list[EpochResult] = []
    ids = _Ids()
    raw_ids: list[np.ndarray] = []  # per epoch, per point, union-find organ id before resolution
    links_raw = []
    for k, (e, pts) in enumerate(zip(epochs_in, clouds)):
        t = time.perf_counter()
        seg = segment(pts, sp)
        seconds = dict(seg.seconds)
        t_match = time.perf_counter()
        lab = seg.labels
        organ = np.zeros(len(lab), np.int64)
        if k == 0:
            for s in range(1, int(lab.max()) + 1 if len(lab) else 1):
                organ[lab == s] = ids.new()
        else:
            prev_ids = _resolve(raw_ids[k - 1], ids)
            A = _segments(results[k - 1].points, prev_ids)
            B = _segments(pts, lab)
            adj_a = _adjacency_from_labels(results[k - 1].points, prev_ids, c.graph_radius_m)
            adj_b = set(seg.adjacency)
            links = match_epochs(A, adj_a, B, adj_b, mp, up)
            seg_to_organ: dict = {}
            for ln in links:
                a_ids = sorted(ln.a)
                root = a_ids[0]
                for other in a_ids[1:]:
                    root = ids.join(root, other)
                for s in ln.b:
                    seg_to_organ[s] = root
                links_raw.append((k - 1, k, root, ln.cost_m, sorted(ln.a), sorted(ln.b)))
            lut = np.zeros(int(lab.max()) + 1 if len(lab) else 1, np.int64)
            for s in range(1, len(lut)):
                lut[s] = seg_to_organ[s] if s in seg_to_organ else ids.new()
            organ = lut[lab]
        seconds["temporal"] = time.perf_counter() - t_match
        seconds["total"] = time.perf_counter() - t
        raw_ids.append(organ)
        results.append(EpochResult(e.name, pts, organ, seg, seconds=seconds))
        done += 1
        if progress:
            progress(done, total)
    for r, raw in zip(results, raw_ids):
        t = time.perf_counter()
        r.organ_ids = _resolve(raw, ids)
        r.table = organ_table(r.points, r.organ_ids, up)
        r.seconds["table"] = time.perf_counter() - t
        done += 1
        if progress:
            progress(done, total)
    links = [(a, b, ids.find(root), cost) for a, b, root, cost, _, _ in links_raw]
    with atomic_output_dir(out, overwrite=overwrite) as stage:
        _write(stage, results, links, report, cfg, dump_yaml, [str(p) for p in inputs])
    return OrgansResult(Path(out), results, links, report, time.perf_counter() - t_start)


def _resolve(raw: np.ndarray, ids: _Ids) -> np.ndarray:
    u, inv = np.unique(raw, return_inverse=True)
    roots = np.array([ids.find(int(x)) if x > 0 else 0 for x in u], np.int64)
    return roots[inv.reshape(-1)]


def _adjacency_from_labels(points: np.ndarray, labels: np.ndarray, radius: float) -> set:
    """Pairs of organs (a < b) that touch: some points of both closer than ``radius``, on one point per cell of
    radius / 2 and organ (a dense scan has thousands of points within the radius: memory, not evidence)."""
    from scipy.spatial import cKDTree

    from .segmentation import voxelize

    fg = np.flatnonzero(labels > 0)
    if not len(fg):
        return set()
    _, cell = voxelize(points[fg], radius / 2)
    key = cell.astype(np.int64) * (int(labels.max()) + 1) + labels[fg]
    _, first = np.unique(key, return_index=True)
    sub = fg[np.sort(first)]
    pairs = cKDTree(points[sub]).query_pairs(radius, output_type="ndarray")
    la, lb = labels[sub][pairs[:, 0]], labels[sub][pairs[:, 1]]
    sel = la != lb
    return {(int(min(a, b)), int(max(a, b))) for a, b in zip(la[sel], lb[sel])}


def _view(points: np.ndarray, up_axis: int):
    from ..visualize import View

    up = np.eye(3)[up_axis]
    right = np.eye(3)[(up_axis + 1) % 3]
    fwd = np.cross(up, right)
    return View(right, up, fwd)


def _write(stage: Path, results: list, links: list, report: dict, cfg, dump_yaml, inputs: list) -> None:
    from ..io import write_png
    from ..outputs import write_labelled_ply
    from ..visualize import label_colors, render_map

    c = cfg.organs
    lines = [TABLE_HEADER]
    view = _view(results[0].points, c.up_axis)
    for k, r in enumerate(results):
        colors = label_colors(r.organ_ids)
        write_labelled_ply(stage / f"epoch_{k}.ply", r.points, colors, r.organ_ids)
        write_png(stage / f"epoch_{k}.png", render_map(r.points, r.organ_ids, view, width_px=900, point_px=2))
        for row in r.table:
            cc, n = row["centroid"], row["normal"]
            lines.append(f"{k},{r.name},{row['organ_id']},{row['points']},{row['area_m2']:.8f},"
                         f"{row['length_m']:.6f},{row['width_m']:.6f},{cc[0]:.6f},{cc[1]:.6f},{cc[2]:.6f},"
                         f"{n[0]:.5f},{n[1]:.5f},{n[2]:.5f}")
    (stage / "organs.csv").write_text("\n".join(lines) + "\n")
    (stage / "links.csv").write_text("epoch_from,epoch_to,organ_id,dtw_cost_m\n" + "".join(
        f"{a},{b},{oid},{cost:.6f}\n" for a, b, oid, cost in links))
    (stage / "referencing.json").write_text(json.dumps(report, indent=2) + "\n")
    summary = {"inputs": inputs, "epochs": [{
        "name": r.name, "points": int(len(r.points)), "voxels": int(len(r.segmentation.voxel_points)),
        "fh_segments": r.segmentation.n_fh_segments, "merged_segments": r.segmentation.n_merged_segments,
        "organs": len(r.table), "error_class_points": int((r.organ_ids == 0).sum()),
        "seconds": {k: round(v, 4) for k, v in r.seconds.items()}} for r in results],
        "links": len(links)}
    (stage / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (stage / "config.yaml").write_text(dump_yaml(cfg))
