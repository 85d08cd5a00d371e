"""The one typed configuration schema of fruittrack.

Defaults live here, in code, with units in the names. A YAML file overrides them (``--config FILE``) and
``--set section.key=value`` flags override the file. Only factories read this object: components take plain typed
arguments. Where a default comes from Lobefaro et al. 2025 or the authors' code it says so; see docs in README for
how a user should set the thresholds that matter.

Why one long module: every default and range check of every stage lives in this one schema, on purpose, and about
half of it is the comments that say how to set each value.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

from .errors import ConfigError


# --------------------------------------------------------------------------------------------- value ranges


@dataclass(frozen=True)
class Range:
    """Allowed values of a numeric setting (``Annotated[float, Range(0, None, lo_open=True)]``: > 0).

    Checked by :func:`validate` for every field that declares one (each element of a list field); a float field
    without a Range is still checked to be finite. None means unbounded on that side.
    """

    lo: Optional[float] = None
    hi: Optional[float] = None
    lo_open: bool = False
    hi_open: bool = False

    def contains(self, v: float) -> bool:
        if self.lo is not None and (v < self.lo or (self.lo_open and v == self.lo)):
            return False
        if self.hi is not None and (v > self.hi or (self.hi_open and v == self.hi)):
            return False
        return True

    def __str__(self) -> str:
        fmt = lambda x: f"{x:g}"  # noqa: E731
        lo = "(-inf" if self.lo is None else ("(" if self.lo_open else "[") + fmt(self.lo)
        hi = "inf)" if self.hi is None else fmt(self.hi) + (")" if self.hi_open else "]")
        return f"{lo}, {hi}"


Pos = Annotated[float, Range(0, None, lo_open=True)]  # > 0
NonNeg = Annotated[float, Range(0, None)]  # >= 0
Fraction = Annotated[float, Range(0, 1)]  # [0, 1]
PosInt = Annotated[int, Range(1, None)]  # >= 1
NonNegInt = Annotated[int, Range(0, None)]  # >= 0


@dataclass
class DatasetConfig:
    # Sec. III-A/B: only the current row is of interest; the authors' code's config keeps depth in (0.4, 1.0) m.
    depth_min_m: NonNeg = 0.4
    depth_max_m: Pos = 1.0
    # Every 8th pixel row and column, as the authors' code's paper config (config/default.yaml, image_stride 8).
    image_stride: PosInt = 8
    # Move the stride grid's origin every frame (R2 sequence over the stride cell; geometry.stride_offset). Off
    # (the authors' fixed grid): since each voxel keeps a random point, not the first in pixel order, the fixed grid
    # no longer biases the heading, and the moving one does: its offset steps by a near-constant amount each frame,
    # and with depth-weighted residuals on random simulated rows it drifted 1.2-3.3x more (benchmarks/results/
    # odometry_scenes.md).
    stride_jitter: bool = False
    # None: take depth_scale from params.yaml, else 1000 (millimetres), as the authors' code.
    depth_scale: Optional[Pos] = None
    # -1: all frames.
    max_frames: Annotated[int, Range(-1, None)] = -1
    # Synthetic depth corruption for robustness studies (Lobefaro et al. 2025, Table VI): Gaussian noise, then a
    # fraction of pixels set invalid; noisy values are clipped to [0, max depth] as in the authors' code. Seeded by
    # ``seed``.
    noise_sigma_m: NonNeg = 0.0
    noise_invalid_fraction: Annotated[float, Range(0, 1, hi_open=True)] = 0.0
    # Frames read and segmented ahead in background threads while the current one is registered and mapped, and
    # label PNGs waiting for the writer thread (0 = everything in one thread). Same results either way.
    prefetch_frames: NonNegInt = 2
    # Threads that decode the frames' colour, depth and mask PNGs (0: one per core). Same results either way.
    read_workers: NonNegInt = 0


@dataclass
class OnnxConfig:
    """Ultralytics YOLO segmentation/detection model exported to ONNX (see docs/onnx.md)."""

    model_path: Optional[str] = None
    # A detection needs score > conf_threshold. The authors' code hard-codes 0.5; Ultralytics' predict default is
    # 0.25 (more, less certain fruits). On the orchard frame 0.5 finds 25 of the 26 annotated apples, 0.25 all 26.
    conf_threshold: Fraction = 0.5
    # NMS: a box overlapping a higher-scoring box of the same class by IoU > this is dropped (Ultralytics: 0.7).
    iou_threshold: Fraction = 0.7
    max_det: PosInt = 300
    # onnxruntime intra-op threads (0: all cores).
    threads: NonNegInt = 2
    # Class names to keep; empty keeps every class (the authors' code keeps every detection).
    classes: list = field(default_factory=list)
    # polygon: Ultralytics' masks.xy polygons filled at the image resolution (what the authors' code uses);
    # input: its mask bitmaps (masks.data) resized to the image; native: its retina_masks=True path.
    mask_mode: Literal["polygon", "input", "native"] = "polygon"


@dataclass
class QuantizeConfig:
    """``fruittrack quantize``: a faster copy of a YOLO-seg ONNX model (segmentation/onnx_yolo/quantize.py; its
    accuracy against the FP32 model is in benchmarks/results/onnx_speedups.md)."""

    # static: INT8 weights and activations (QDQ), activation ranges calibrated on frames of --calib (the fast one);
    # dynamic: INT8 weights only, no calibration (onnxruntime's dynamic conv is not faster than FP32 on x86);
    # none: FP32, only the input-size rewrite below.
    method: Literal["static", "dynamic", "none"] = "static"
    # Calibration frames, spread evenly over the --calib sequence.
    calibration_frames: PosInt = 16
    calibration: Literal["minmax", "entropy", "percentile"] = "minmax"
    per_channel: bool = True
    # static: keep FP32 the first convolution (it reads the image) and the last one before each output (the class
    # logits the score threshold reads, box distributions, mask coefficients, prototypes); quantize.py
    # first_last_convs. On x86 without VNNI (AVX2), onnxruntime's u8 x s8 kernel sums pairs of products in int16,
    # which saturates in exactly these two layers: the class scores sink by 0.02-0.05 and the detections just
    # above conf 0.5 are lost (recall against FP32 95.0 / 95.1 %, orchard / simulated, all convolutions INT8;
    # 100 / 100 % with this). 2.5 % of the multiply-adds, 1-2 % slower (docs/STATUS.md session 11,
    # benchmarks/results/int8_sensitivity.md).
    fp32_first_last: bool = True
    # Off by default (the written model sees what the FP32 model sees). true: the input takes the frames' aspect
    # at the model's scale (640x480 frames: 640x480 instead of 640x640, no letterbox pad).
    fit_input_to_frames: bool = False
    # 0: keep the model's scale. > 0: scale the input down as far as the smallest fruit the FP32 model finds in the
    # calibration frames (5th percentile of the box sides) keeps this many pixels across (e.g. 24).
    min_fruit_px: NonNeg = 0.0


@dataclass
class EmulatorConfig:
    """Ground truth degraded to a YOLO-like detector (Lobefaro et al. 2025, Table III: precision ~0.9, recall ~0.5)."""

    recall: Fraction = 0.5
    # ~0.8 blobs per frame gives precision ~0.9 on the simulated rows (about 15 detectable fruits per frame)
    false_positives_per_frame: NonNeg = 0.8
    mask_morph_px: NonNegInt = 2
    box_jitter_px: NonNeg = 3.0
    min_visible_px: NonNegInt = 30
    seed: NonNegInt = 0
    # Misses of a real detector last several frames (same occlusion, glare, viewpoint); 0 = independent per frame.
    # 2.5 frames gives P(detected | detected in the previous frame) ~0.88, which is what the paper's 2D baselines
    # imply (Table III: previous-frame matching keeps 83-89 % of the ids with the authors' YOLO).
    miss_correlation_frames: NonNeg = 2.5


@dataclass
class ColorConfig:
    """Classical colour-threshold segmenter (no model file); see segmentation/color.py for its limits.

    Finds red, orange and yellow fruit; green fruit on green leaves is not found.
    """

    # OpenCV HSV, 0-255.
    min_saturation: Annotated[int, Range(0, 255)] = 90
    min_value: Annotated[int, Range(0, 255)] = 60
    # Fruit hues: 0..hue_max_deg (red, orange, yellow) and hue_wrap_min_deg..360 (crimson, pink-red: the orchard
    # apples have hues 310-350 degrees).
    hue_max_deg: Annotated[float, Range(0, 360)] = 60.0
    hue_wrap_min_deg: Annotated[float, Range(0, 360)] = 300.0
    min_area_px: PosInt = 150
    # Morphological opening / closing disc diameters (pixels).
    open_px: NonNegInt = 5
    close_px: NonNegInt = 7
    # Split touching fruits (distance transform + watershed) where the outline narrows below neck_ratio x radius.
    split_touching: bool = True
    neck_ratio: Fraction = 0.8


@dataclass
class SegmentationConfig:
    method: Literal["masks", "emulator", "color", "onnx"] = "masks"
    # Folder of instance-id PNGs for ``masks`` (None: the sequence's instances_masks/).
    masks_dir: Optional[str] = None
    onnx: OnnxConfig = field(default_factory=OnnxConfig)
    emulator: EmulatorConfig = field(default_factory=EmulatorConfig)
    color: ColorConfig = field(default_factory=ColorConfig)


@dataclass
class OdometryConfig:
    # "icp": frame-to-local-map ICP (Sec. III-A); "given": poses.txt of the sequence (mapping-only mode).
    mode: Literal["icp", "given"] = "icp"
    # point_to_point: the paper's / KISS-ICP's residual. point_to_plane (default): the same ICP with the residual
    # along the map point's normal (map points without a planar neighbourhood keep point-to-point); it cuts the drift
    # several-fold on the simulated glasshouse row (measured: docs/defaults.md).
    residual: Literal["point_to_plane", "point_to_point"] = "point_to_plane"
    # Depth range of the points the ICP of `map` uses: (dataset.depth_min_m, max(dataset.depth_max_m, this)). The
    # fruit gate (dataset.depth_max_m) keeps the current row's fruits; registration wants more: a heading error
    # shows as parallax between near and far structure, and within 0.4-1.0 m of a row the scene is nearly one
    # surface, so a sideways translation and a small turn look alike (2.0 m against 1.0 m on simulated rows:
    # docs/defaults.md). Set it to where the sensor still measures static structure (next row, floor, pipes) to
    # ~1-2 cm, clear of a structure rather than through it (a next row at 3.18 m with this at 3.0 m and 2 cm voxels:
    # 5.9-6.3 % drift on every seed; docs/defaults.md, session 11); set it to dataset.depth_max_m for a close-up
    # scene with nothing static behind it. What the ICP
    # registers beyond the fruit gate is saved with the map (map.npz far_points): `associate` registers against it;
    # on a reference without it (older outputs, or this set to the fruit gate) `associate` uses the fruit gate only,
    # as current points without a reference counterpart would lock in the start offset.
    depth_max_m: Pos = 2.0
    # Pixel stride of the points the ICP registers (at least dataset.image_stride; a denser map stride keeps this
    # one for the ICP). The ICP thins the frame to 1-3 cm voxels anyway: at 8 (the authors' paper setting) a 1 cm
    # voxel still gets a pixel up to ~0.8 m, and denser pixels cost time without improving the pose.
    image_stride: PosInt = 8
    # None: the authors' code's rule on the ICP's depth range, voxel_size = depth_max / 100 (0.02 m at 2 m), frame
    # downsampling 1.5 voxels (the authors' code at depth_max 1.0 m: 0.01 / 0.015).
    voxel_size_m: Optional[Pos] = None
    frame_voxel_size_m: Optional[Pos] = None
    max_points_per_voxel: PosInt = 5
    # The authors' code: local_map_size = 3 * depth_max.
    local_map_radius_m: Pos = 3.0
    # A frame enters the local map only once the camera has moved keyframe_distance_m or turned keyframe_angle_deg
    # since the last frame that did (0 and 0: every frame, as KISS-ICP and the authors' code). Every integration
    # writes that frame's pose error into the map the next frames register against; bounded per metre instead of
    # per frame, this feedback no longer grows with the frame rate (30 frames/s at 0.1 m/s integrate every 3 mm).
    # 5 cm is 2.5 map voxels at the 2 m range and 5-12 % of the view's width at 0.4-0.9 m from a row; a 3 degree
    # turn moves a point 1 m away as far. Lower both for close-up scenes (a view much narrower than 0.5 m). Measured
    # on the random 6 m rows and TUM fr1/xyz: docs/defaults.md.
    keyframe_distance_m: NonNeg = 0.05
    keyframe_angle_deg: NonNeg = 3.0
    # KISS-ICP adaptive threshold sigma (correspondences up to 3 sigma, robust kernel of scale sigma). The
    # authors' code's values (initial 2.0 m, min_motion 0.01 m) are LiDAR-scale: at glasshouse speed almost no model
    # error exceeds 1 cm, so sigma stays ~2 m and nothing is ever rejected. Scaled to a 1 m depth range instead (the
    # initial value is the uncertainty of the first guesses: the first motion, the start offset of a later session):
    initial_threshold_m: Pos = 0.05
    min_motion_m: NonNeg = 0.001
    max_iterations: PosInt = 500
    convergence_eps: Pos = 1.0e-4
    # A frame whose correction from the guess exceeds these is treated as failed (keeps the guess, not integrated).
    max_correction_m: Pos = 0.25
    max_correction_deg: Annotated[float, Range(0, 180, lo_open=True)] = 15.0
    # A frame with fewer valid points than this keeps the guess.
    min_points: Annotated[int, Range(3, None)] = 50
    # ... and so does a frame whose inlier fraction (points within 3 * frame_voxel_size_m of the map) is below this.
    min_fitness: Fraction = 0.1
    # Pre-ICP guess: constant_velocity (Sec. III-A) or features (ORB matches + depth + RANSAC between consecutive
    # colour frames, for large motions; falls back to constant velocity when it finds too few inliers).
    initial_guess: Literal["constant_velocity", "features"] = "constant_velocity"
    # Weight every residual by the inverse variance of its depth, sigma(z) = base + quadratic * z^2 (structured
    # light, stereo and ToF cameras lose precision with the square of the range; Kinect: ~1.5 mm at 1 m, 2.5 cm at
    # 4 m, Khoshelham and Elberink 2012); set the two from the sensor's datasheet (only their ratio matters). The
    # far points (the next row, a wall) carry the parallax that tells a turn from a sideways move, but their noise
    # and sparse normals bias the turn when they weigh as much as the near ones (measured on random simulated rows
    # and TUM fr1/xyz: docs/defaults.md). Off: every residual weighs the same (KISS-ICP, the authors' code).
    depth_weighting: bool = True
    depth_noise_base_m: NonNeg = 0.001
    depth_noise_quadratic_per_m: NonNeg = 0.0015
    # Degeneracy (Zhang et al. 2016): directions whose eigenvalue of the ICP's Hessian (rotations scaled by the
    # frame's radius) is below this fraction of the largest get no update and keep the guess, e.g. along a flat wall
    # of leaves. 0 = plain Gauss-Newton.
    min_eigen_ratio: Annotated[float, Range(0, 1, hi_open=True)] = 0.002
    # Register only the points the last integrated frame (keyframe) had in its image and depth range. The rest is
    # ground the map has not seen: its nearest map points lie on the map's border, behind it, and pull the
    # estimate back along the motion, more so the more the camera moves per frame (measured: docs/defaults.md).
    # Ignored while a reference map is registered against (it covers that ground too).
    seen_points_only: bool = True


@dataclass
class TrackingConfig:
    # centers3d: 3D nearest neighbour (Lobefaro et al. 2025); centers2d / iou: the paper's 2D baselines (Table III).
    method: Literal["centers3d", "centers2d", "iou"] = "centers3d"
    # The authors' code: instance_centers_th = 0.005 m^2 on squared distance, i.e. 0.0707 m.
    gate_m: Pos = 0.0707
    # surface: the box-centre pixel's 3D point, as the paper (it lies on the fruit's visible skin); center: that
    # point pushed one estimated radius further along the viewing ray, i.e. the fruit's centre for a round fruit,
    # which does not depend on where the fruit was seen from.
    centroid: Literal["surface", "center"] = "center"
    # overwrite: the stored centroid is replaced by the newest (Sec. III-B, Fig. 3); cma: running mean (Lee et al.,
    # Eq. 7).
    update: Literal["overwrite", "cma"] = "overwrite"
    # The authors' code, centers2d: squared pixel distance <= 300.
    gate_px: Pos = 17.32
    # The authors' code, IoU method: box IoU >= 0.1.
    min_iou: Annotated[float, Range(0, 1, lo_open=True)] = 0.1
    # After the session, join tracks of one fruit seen in two stretches (centroids within gate_m, never seen in
    # the same frame), e.g. when it was hidden by a leaf and its centroid moved more than the gate meanwhile.
    merge_fragments: bool = True


@dataclass
class MappingConfig:
    # Voxel edge of the labelled map (the authors' code: depth_max / 100).
    voxel_size_m: Pos = 0.01


@dataclass
class MeasurementConfig:
    """Per-fruit size from the map (:mod:`fruittrack.fruit_size`): a robust sphere fitted to each fruit's own map
    points (the voxels that carry its id). Where the fit is not trusted, ``fruits.csv``'s ``diameter_m`` is the
    silhouette estimate and its ``quality`` column says why."""

    # Fewest map points (voxels of mapping.voxel_size_m) for a sphere fit: 4 parameters, and several points per
    # parameter before a robust fit can set outliers aside. Fewer: quality few_points. At least 5: the radius's
    # standard error needs a residual degree of freedom beyond the 4 parameters.
    min_points: Annotated[int, Range(5, None)] = 12
    # Largest standard error of the fitted radius, as a fraction of it, for quality ok (else partial): 0.05 keeps
    # the 2-sigma interval within the 10 % a grower reads as a size class. Raise it to accept flatter caps.
    max_radius_rel_std: Pos = 0.05
    # Huber's tuning constant in units of the robust residual scale (Holland & Welsch 1977: 1.345 = 95 %
    # efficiency under Gaussian noise).
    huber_k: Pos = 1.345
    # Gauss-Newton iterations of the robust refinement (it converges in a few on a fruit's cap).
    max_iterations: PosInt = 30
    # Write fruits/<id>.ply, each fruit's own map points with colours in the world frame (--export-fruits).
    export_fruits: bool = False


@dataclass
class AlignmentConfig:
    # Stable features (Sec. III-D): reference-map points in this band along the world up axis (plant bases, pots,
    # pipes). The authors' code uses z in [0.0, 1.2] m.
    stable_min_m: float = 0.0
    stable_max_m: float = 1.2
    up_axis: Annotated[int, Range(0, 2)] = 2
    # A later session is registered to the reference by submaps, not frames (registration.py): the first
    # bootstrap_m of travel (at most bootstrap_max_frames frames) is mapped by odometry alone and registered as one
    # submap. A plant spacing is 0.3-0.5 m: a submap must span more than two for the pots and stems to fix the pose
    # along the row. Where it still fits in more than one place (a start offset near a plant spacing, and too few
    # fruits seen to tell), the submap grows by bootstrap_m up to bootstrap_max_m before the session is refused.
    # bootstrap_max_frames only bounds a camera that hardly moves (30 s at 30 frames/s).
    bootstrap_m: Pos = 1.0
    bootstrap_max_m: Pos = 3.0
    bootstrap_max_frames: PosInt = 900
    # The bootstrap refines the paper's same-start guess and also tries start offsets on the ground plane within
    # search_radius_m and turns within search_yaw_deg (a robot parked elsewhere: up to ~0.5 m and ~20 deg), in
    # steps of about one coarse anchor voxel (4 ICP voxels) and a few degrees; the guess wins among near-equal fits.
    search_radius_m: NonNeg = 0.6
    search_yaw_deg: Annotated[float, Range(0, 180)] = 25.0
    search_step_m: Pos = 0.08
    search_yaw_step_deg: Pos = 2.5
    # When no hypothesis fits, FPFH + RANSAC global registration is tried too (global_voxel_size_m: None = adapt
    # to the points).
    global_registration: bool = True
    global_voxel_size_m: Optional[Pos] = None
    # Along the session the last submap_length_m is registered again every check_interval_m of travel. A check
    # corrects the odometry's drift (< 2 % of the distance): a correction beyond these limits is a jump to another
    # fit, refused. After max_unregistered_m without an accepted check the session is re-localised (search around
    # the current estimate), and refused when that fails.
    check_interval_m: Pos = 0.5
    submap_length_m: Pos = 1.0
    max_check_correction_m: Pos = 0.1
    max_check_correction_deg: Annotated[float, Range(0, 180, lo_open=True)] = 3.0
    max_unregistered_m: Pos = 1.5
    # A submap fits when this fraction of its points lies within 1.5 ICP voxels of the reference's static points;
    # checks along the session also need min_relative_fitness of the last accepted fit's fitness (the scene's own
    # level where the estimate was last right: leaves redrawn between sessions lower it, and by how much changes
    # along a row; a lost estimate drops at once). Below min_coverage of the submap near any reference point the
    # place is outside the reference (a longer row): not checked, not refused.
    min_submap_fitness: Fraction = 0.15
    min_relative_fitness: Fraction = 0.6
    min_coverage: Fraction = 0.3
    # The paper's coupling: the reference's static points also enter every frame's ICP (off: changed leaves pull
    # each frame; the submap checks do the anchoring).
    anchors_in_odometry: bool = False
    ransac_max_iterations: PosInt = 100000
    ransac_confidence: Annotated[float, Range(0, 1, lo_open=True, hi_open=True)] = 0.999
    # Refuse a bootstrap (or a re-localisation) when an alternative transform (a plant spacing along the row, say)
    # fits this fraction as well as the chosen one.
    max_ambiguity: Annotated[float, Range(0, 1, lo_open=True)] = 0.9
    # Where the fitness and the fruits leave the bootstrap ambiguous, the camera's free space decides: a fit that
    # puts reference structure where the current frames saw through to something behind it (the row's first plant
    # under a plant-spacing alias) is ruled out (registration.free_space_evidence). The bootstrap keeps one depth
    # image every free_space_view_step_m of travel for it (every 2nd pixel: ~1.2 MB per 640x480 view).
    free_space_check: bool = True
    free_space_view_step_m: Pos = 0.05


@dataclass
class AssociationConfig:
    # The authors' code: instance_centers_th + 0.05 = 0.055 m^2 on squared distance, i.e. 0.2345 m.
    ref_gate_m: Pos = 0.2345
    # hungarian: one-to-one assignment of whole tracks at the end of the session; greedy: the paper's per-frame rule.
    final_assignment: Literal["hungarian", "greedy"] = "hungarian"
    # Narrow the gate to what this pair of sessions shows: after a first assignment, pairs farther than Q3 + 3 IQR
    # of the matched displacements (Tukey's far-out fence, about 4x the mean for gamma-like displacements; Lobefaro
    # et al. 2025, Table V: std ~ mean) are refused, so a young fruit that appeared near a harvested one (which
    # neither the ripening order nor the size rule below can tell apart) does not inherit its id. A wrong id
    # corrupts two growth curves, a lost one splits one: on a simulated season it keeps every harvested fruit's id
    # off other fruits (14 of 14, 11 of 14 without), at the cost of cutting a true pair that moved far more than the
    # rest of its row (measured: docs/defaults.md). Off for rows where some plants were handled and others not
    # (their far movers would be cut). At 17 cm mean the fence stays above ref_gate_m. Needs adaptive_min_pairs.
    adaptive_gate: bool = True
    adaptive_min_pairs: PosInt = 10
    # Fruits ripen (green -> yellow/orange -> red) and never turn back: a pair whose current colour is greener
    # than the reference colour by more than this many degrees of hue is refused (e.g. a young green fruit
    # beside the place of a harvested red one). Lighting moves hue by a few degrees; off for colourless data.
    ripening_order: bool = True
    max_hue_regress_deg: Annotated[float, Range(0, 360)] = 30.0
    # Fruits grow: a pair farther apart than the intra-session gate (tracking.gate_m) whose later fruit measures
    # less than this fraction of the reference's diameter (sphere fit, else silhouette; fruits.csv diameter_m) is
    # refused, e.g. a young fruit beside the place of a harvested one. Nearer pairs keep their id whatever their
    # size: a partly hidden fruit's measured diameter can fall well below its true one (0.2-0.6x on simulated
    # rows), and one fruit seen twice lies within that gate. 0 = off. Lower it for measurements you trust less.
    min_size_ratio: Fraction = 0.6
    # The same rule where both diameters come from accepted sphere fits (fruits.csv quality "ok"): their p90 error is
    # ~12 % (benchmarks/results/fruit_size.md), so a fruit that grew cannot measure below ~(1 - 0.12) / (1 + 0.12),
    # about 0.8x, of its reference. Lower it for a sensor whose fits you trust less.
    min_size_ratio_fitted: Fraction = 0.8
    # Lowe's ratio test on the final pairs: a pair is kept only when its distance is below this times the distance
    # to the next candidate of either fruit; the others get new ids. 1 = off (the paper keeps every pair in the
    # gate). Lower it when a wrong id costs more than a lost one (growth curves); what 0.5 trades is in
    # docs/defaults.md.
    max_distance_ratio: Annotated[float, Range(0, 1, lo_open=True)] = 1.0
    # Between two visits a few days to weeks apart most fruits stay (the paper's rows: 80-90 %). When fewer than
    # this fraction of the fruits (of the smaller of the two sessions, each with at least min_fruits_to_judge)
    # get a reference id, the sessions do not show the same fruits (another row that looks alike, a wrong
    # registration): refused rather than written as all new. 0 = never refuse (e.g. after a full harvest).
    min_matched_fraction: Fraction = 0.2
    min_fruits_to_judge: NonNegInt = 10


@dataclass
class EvaluationConfig:
    # Lobefaro et al. 2025, Sec. IV-B: predicted and ground-truth instances match when sphere IoU > 0.25.
    sphere_iou_threshold: Annotated[float, Range(0, 1, hi_open=True)] = 0.25
    # Lee et al.: a fruit counts once it was observed N_min = 3 times.
    min_observations: NonNegInt = 3
    # TrackEval CLEAR / Identity similarity threshold.
    mot_threshold: Annotated[float, Range(0, 1, lo_open=True)] = 0.5
    # Per-frame similarity of HOTA/CLEAR/Identity: IoU of the masks' bounding boxes ("box", TrackEval's
    # MotChallenge2DBox) or of the masks themselves ("mask").
    mot_similarity: Literal["box", "mask"] = "box"
    # A second prediction on a GT fruit already matched in the same frame: "fp" counts it as a false positive
    # (an extra instance); "ignore" drops it silently, as the authors' code does.
    duplicate_predictions: Literal["fp", "ignore"] = "fp"
    # Table I: move the predicted maps into the GT world frame by the first poses (gt_0 * pred_0^-1, the reference
    # session's for both maps of a pair) before matching spheres; needs gt_poses.txt. Off: compare maps as stored.
    align_maps_first_pose: bool = True
    # KITTI-style RPE: segment lengths along the GT path (the authors' code uses 1, 5, 10, 20 m on 34 m rows) and the
    # step between segment starts in frames (the authors' code: 10). Lengths longer than the path are left out.
    rpe_segment_lengths_m: Annotated[list, Range(0, None, lo_open=True)] = field(
        default_factory=lambda: [1.0, 2.0, 5.0, 10.0, 20.0])
    rpe_step_frames: PosInt = 10
    # Also run TrackEval (when importable) on the exported MOTChallenge files; its figures go to metrics.json.
    trackeval_crosscheck: bool = False
    # Rows evaluated when the GT folder has gt_visibility.csv (id,row,...; 0 = the row of interest, as the simulator
    # writes it): GT fruits of other rows become ignore regions (neither FN nor, when predicted, FP), since the
    # pipeline drops them by its depth gate (Sec. III-A). Empty: every GT fruit counts.
    gt_rows: Annotated[list, Range(0, None)] = field(default_factory=lambda: [0])


@dataclass
class SimulationConfig:
    """Synthetic glasshouse row (fruittrack simulate; see simulation/__init__.py for frames and conventions).

    Scene frame: x along the row, z up, floor at z = 0; the camera starts at x = 0, y = 0 and looks toward +y at
    the row of plants standing at y = camera_distance_m (the robot's left side).
    """

    # --- the row (Lobefaro et al. 2025, Sec. IV-A: sweet peppers in a glasshouse)
    row_length_m: Pos = 4.0
    plant_spacing_m: Pos = 0.4
    fruits_per_plant: NonNeg = 8.0
    fruit_min_height_m: NonNeg = 0.3
    fruit_max_height_m: Pos = 1.8
    fruit_min_diameter_m: Pos = 0.06
    fruit_max_diameter_m: Pos = 0.10
    leaves_per_plant: NonNegInt = 40
    leaf_min_length_m: Pos = 0.12
    leaf_max_length_m: Pos = 0.25
    pot_height_m: NonNeg = 0.3
    plant_height_m: Pos = 2.0
    # A second row behind the first, beyond the 0.4-1.0 m depth gate, with its own fruits.
    second_row: bool = True
    second_row_distance_m: Pos = 1.6
    # --- the camera (RealSense D435i-like colour stream, side view, mounted on a robot moving along the row)
    camera_distance_m: Pos = 0.6
    camera_height_m: Pos = 0.7
    # Negative looks down (sees the pots and the lower fruit zone).
    camera_pitch_deg: Annotated[float, Range(-90, 90)] = -20.0
    speed_mps: Pos = 0.2
    fps: Pos = 15.0
    width: Annotated[int, Range(16, None)] = 640
    height: Annotated[int, Range(16, None)] = 480
    focal_px: Pos = 615.0
    # Camera rotated 90 deg about its optical axis (image height x width swapped).
    portrait: bool = False
    # Smooth trajectory jitter (amplitudes): height, lateral, heading.
    jitter_height_m: NonNeg = 0.005
    jitter_lateral_m: NonNeg = 0.005
    jitter_heading_deg: NonNeg = 0.5
    # --- sensor noise (off: exact depth, no holes, no colour noise)
    noise: bool = True
    # MOTChallenge gt/gt.txt and det/det.txt per session (for track-video and its eval): the masks and colour are
    # read back and the detector emulator runs per frame, about half the rendering's time again.
    mot_files: bool = True
    # Depth sigma = depth_noise_base_m + depth_noise_quadratic_per_m * z^2 (z = depth in metres).
    depth_noise_base_m: NonNeg = 0.001
    depth_noise_quadratic_per_m: NonNeg = 0.0025
    # Random invalid pixels, and invalid pixels at depth jumps larger than depth_edge_jump_m (with this probability).
    depth_hole_fraction: Fraction = 0.015
    depth_edge_jump_m: Pos = 0.03
    depth_edge_hole_probability: Fraction = 0.6
    depth_min_range_m: NonNeg = 0.2
    depth_max_range_m: Pos = 6.0
    color_noise_std: NonNeg = 3.0
    # --- between sessions: mean fruit displacement (Lobefaro et al. 2025, Table V: ~3-5 cm easy, ~17 cm for row 4)
    displacement_m: NonNeg = 0.03
    harvest_fraction: Fraction = 0.15
    new_fraction: Fraction = 0.15
    # Mean relative growth of a fruit's size per session.
    growth_fraction: NonNeg = 0.1
    # Mean ripening per session (ripeness 0 green .. 1 final colour).
    ripening_per_session: NonNeg = 0.3
    # The robot's start differs between sessions by this translation and heading.
    start_offset_m: NonNeg = 0.03
    start_offset_deg: NonNeg = 1.5
    # Voxel size of gt_map.ply (points on the visible surfaces inside the dataset depth gate).
    gt_map_voxel_size_m: Pos = 0.005
    # --- scene variation (fruittrack simulate --scene; these defaults give the original scene, byte for byte)
    # Share of the leaves redrawn between sessions: each leaf is removed with this probability and new ones grow
    # (Poisson, the same share of leaves_per_plant per plant); 0 keeps every leaf, 1 draws every leaf anew.
    leaf_redraw_fraction: Fraction = 0.1
    # Scale of the between-session movement of the leaves that stay (azimuth 0.25 rad, elevation 0.15 rad, ...).
    leaf_motion_scale: NonNeg = 1.0
    # Floor: default (grey tiles), white_foil (bright white plastic, almost no texture), concrete, soil.
    floor: Literal["default", "white_foil", "concrete", "soil"] = "default"
    # Heating pipes: the rail pair between the rows (with a second row) and the growing pipe along the plants.
    pipes: bool = True
    # A flat wall behind the rows at this distance from the camera path (none: open glasshouse).
    far_wall_distance_m: Optional[Pos] = None
    # None: a later session keeps its start heading offset along the whole row (fine for a degree or two); a
    # distance: the heading offset returns smoothly to the row axis within it, the path staying parallel to the row
    # (a robot that starts askew and straightens up; needed for offsets of 10-20 deg).
    start_heading_recovery_m: Optional[Pos] = None
    # Sessions after the first show a different row (other plants, pots, stems; the same floor and pipe layout):
    # a session that cannot be registered to the first.
    later_sessions_other_row: bool = False


@dataclass
class InputConfig:
    """How a recording is read (``fruittrack.dataloaders``): the format and, for ROS bags, which topics."""

    # None: guess from the path (a folder with params.yaml, a TUM folder with rgb.txt, a ROS 1 .bag file or a
    # ROS 2 bag folder / .mcap / .db3); else one of the readers.
    format: Optional[Literal["folder", "tum", "rosbag"]] = None
    # Frames start_frame, start_frame + frame_step, ... (then dataset.max_frames of them).
    start_frame: int = 0
    frame_step: int = 1
    # Colour/depth pairing (and ground truth for TUM) by nearest timestamp, one to one; TUM's associate.py uses
    # 0.02 s (the Kinect's depth and colour are ~1/60 s apart at most when the streams run at 30 Hz).
    sync_tolerance_s: float = 0.02
    # in_order: each colour frame in time order takes the nearest depth frame not yet taken, as a reader of a live
    # stream or a bag must (it cannot look ahead), and it keeps more frames (TUM fr1/xyz's first 37: 35 pairs);
    # closest_first: the closest pairs of the whole recording first, TUM's associate.py (32 pairs there), for
    # comparing with figures computed on associate.py's output.
    pairing: Literal["in_order", "closest_first"] = "in_order"
    # TUM camera: fr1, fr2, fr3 (the benchmark's published intrinsics); None: params.yaml in the folder if present,
    # else guessed from the folder name (freiburg1/fr1 ...).
    tum_camera: Optional[Literal["fr1", "fr2", "fr3"]] = None
    # ROS bags: None finds the topic by message type (sensor_msgs/Image by encoding, CompressedImage, CameraInfo).
    rgb_topic: Optional[str] = None
    depth_topic: Optional[str] = None
    info_topic: Optional[str] = None
    # Poses for odometry.mode given: "tf" (tf2_msgs/TFMessage), a nav_msgs/Odometry topic name, or None (TF if the
    # bag has a moving chain to the camera, else the first Odometry topic).
    pose_topic: Optional[str] = None
    # TF frames: the robot base (poses are world_from_base) and the camera (None: the colour image's frame_id).
    base_frame: Optional[str] = None
    camera_frame: Optional[str] = None
    # Run the cheap checks of ``fruittrack check`` before map/associate start (errors stop the run).
    preflight: bool = True


@dataclass
class CheckConfig:
    """Thresholds of ``fruittrack check`` (dataloaders/check.py). They come from what RGB-D cameras measure."""

    # Frames read, spread evenly over the sequence.
    frames: int = 5
    # Median valid depth outside this range cannot be an RGB-D camera at a crop row (stereo/ToF/structured light
    # measure ~0.1-10 m, and beyond ~8 m their noise, growing with depth squared, leaves nothing to map): the
    # depth scale is wrong. A warning outside the typical 0.3-5 m.
    depth_median_min_m: float = 0.2
    depth_median_max_m: float = 8.0
    depth_typical_min_m: float = 0.3
    depth_typical_max_m: float = 5.0
    # Share of pixels with depth: below the warning level ICP and centroids get weak; below the error level
    # there is nothing to map.
    valid_depth_warn_fraction: float = 0.3
    valid_depth_error_fraction: float = 0.01
    # Depth-edge vs colour-edge alignment: shifts searched and the shift above which depth counts as misaligned.
    max_shift_px: int = 30
    shift_warn_px: int = 4
    shift_error_px: int = 8
    # A shift counts only if its score is this many times the median score over all shifts (cluttered foliage
    # gives flat curves up to ~1.4; a clear misregistration ~2).
    shift_min_contrast: float = 1.6
    # A timestamp gap longer than this many median frame intervals is reported (dropped frames).
    gap_factor: float = 3.0
    # Share of valid depth inside the fruit gate below which the gate is reported as wrong (0: none -> error).
    gate_warn_fraction: float = 0.05


@dataclass
class CountingConfig:
    """``fruittrack count``: fruit counting and density maps over multi-pass drives (Lee et al., Sec. 4).

    The association gate follows Lee et al.'s rule: d_th = 0.075 m for pears of 83.2-95.1 mm, i.e. just below the
    smallest fruit diameter, so two touching fruits never share an instance while a few centimetres of
    localisation error still associate. Default here: ``gate_fraction_of_diameter`` x ``fruit_min_diameter_m``
    (0.9 x 0.06 m = 0.054 m for the simulated sweet peppers; 0.9 x 0.083 m = 0.075 m for Lee et al.'s pears).
    """

    # Smallest width of the counted fruit (metres; the simulated sweet peppers 0.06, Lee et al.'s pears 0.083):
    # sets the default gate, the frustum's depth band and, for input B, how near a box's fruit can be
    # (bound_depth_by_size). docs/defaults.md: how to set it for a crop.
    fruit_min_diameter_m: float = 0.06
    gate_fraction_of_diameter: float = 0.9
    # None: gate_fraction_of_diameter * fruit_min_diameter_m. Lee et al.: 0.075 m.
    gate_m: Optional[float] = None
    # Confirmation: an instance counts once it was observed N_min times (Lee et al. Sec. 4.3: 3) in one run of
    # frames whose gaps are at most confirm_max_gap_frames (SORT's consecutive hits, allowing a missed detection
    # or two; 0: the count alone, as Lee et al.). A false detection repeats at one spot only by chance, frames
    # apart. Raise it for a detector that misses a fruit for many frames in a row; frames, not seconds, since the
    # chance repeats are per frame at any rate.
    min_observations: int = 3
    confirm_max_gap_frames: int = 3
    # global: one fruit database over the whole drive (Lee et al. Sec. 4.2); per_pass: a fresh database at every
    # pass (SEQ/passes.txt), the frame-to-frame tracker's behaviour after a turn (the double-counting baseline).
    scope: Literal["global", "per_pass"] = "global"
    # Duplicate merge after the drive (Lee et al.'s future work: drift at turns left 23 of 53 double counts): two
    # confirmed instances are one fruit if they lie within gate + max_drift_m of each other and were never
    # observed in the same frame (two fruits seen together are two fruits); closest pairs first, and a merged group
    # never holds two instances seen in one frame. Set max_drift_m to the drift your SLAM shows at turns (Lee et
    # al. measured 0.085 m); 0 turns the merge off.
    merge_duplicates: bool = True
    max_drift_m: float = 0.10
    # Before the merge each pass is shifted onto the earlier ones by the displacement most of its fruits agree on
    # (drift at a turn moves a whole pass). Passes come from SEQ/passes.txt, else from the poses: a new pass
    # where the travel along the row turns back by more than pass_min_travel_m (above the robot's sway, below a
    # row's length).
    align_passes: bool = True
    pass_min_travel_m: float = 0.5
    # Input B: when the pass alignment shifted a pass, the observations are associated again with every pass
    # shifted by its offset, then confirmed and merged (counting/run._reassociate: associated in the drifted
    # frame, a neighbour one drift away takes over a fruit's instance for a pass, and the fruit's two instances
    # are then seen together, which the merge refuses). Input A keeps the single association (not measured).
    reassociate_aligned_passes: bool = True
    # Two instances may share up to this fraction of the less observed one's frames and still be merged: a stray
    # detection (a neighbour's, a false one) can open an instance beside a fruit in one frame, and that instance
    # then takes the fruit's observations of a drifted pass. Two distinct neighbours are in view together in most
    # of their frames. 0: never merge instances seen together.
    merge_max_shared_fraction: float = 0.1
    # Input B (LiDAR map + boxes): keep the map points that project into the central part of each box holding
    # this fraction of its area (Lee et al. Sec. 4.1: the central 10 %). When none fall there, the whole box is
    # used; a box with no map point at all is dropped (counted in summary.json as unlocalised).
    center_area_fraction: float = 0.1
    # Only map points the camera sees count (a z-buffer with each point splatted over map_spacing_m at its depth;
    # None: the map's median nearest-neighbour distance). Of the visible central points, the fruit's surface is
    # those within this fraction of the fruit's estimated diameter of their median depth.
    map_spacing_m: Optional[float] = None
    depth_band_fraction_of_diameter: float = 0.5
    # A box (not cut by the image border) whose size at the found depth means a fruit smaller than this fraction of
    # fruit_min_diameter_m is refused: a fruit further back seen through a gap, localised on the leaves in front.
    min_size_fraction_of_diameter: float = 0.5
    # Input B: keep only the box's map points no nearer than a fruit fruit_min_diameter_m wide spanning the box's
    # pixels would be (z >= f D_min / w), and of those the farthest surface in the box's ellipse: a leaf in front
    # of a partly hidden fruit is nearer than the fruit, so it is refused instead of becoming an instance of its
    # own. false: the median of the box's central points (session 6).
    bound_depth_by_size: bool = True
    # With bound_depth_by_size: a box cut by the image border is completed beyond the image to the fruit's disc
    # (its diameter from the box's two sides: a circle cut by a line), so it is bounded and its ellipse lies on
    # the fruit. false: cut boxes have no size bound (session 7): a fruit of the row behind at
    # the image edge was localised on the leaves in front of it.
    complete_cut_boxes: bool = True
    # Input B, a map whose points carry their scan time (lidar_io.TIME_FIELDS, the poses' clock): each image is
    # localised on the points scanned in its own pass only (passes as for align_passes). Drift at a turn shifts
    # everything the SLAM adds afterwards, so a global map holds each surface once per pass, offset by the
    # drift; the points of the image's own pass carry the same pose error as the image and project onto its
    # fruit. They are also the side the camera sees (no backs of fruits scanned from the row's other side).
    # Without times in the map the whole map is used (logged).
    map_per_pass: bool = True
    # surface: the centroid of those points (Lee et al.); center: moved one estimated radius further along the
    # viewing ray, so views from both sides of a row agree (the RGB-D path's tracking.centroid does the same).
    position: Literal["surface", "center"] = "center"
    # Map points farther than this from the camera are not projected (speed). It must reach past the fruit depth
    # gate to what lies behind the counted fruit (the z-buffer tells a far fruit seen through a gap by it).
    max_range_m: float = 2.5
    # An image is paired with the pose interpolated at its timestamp; farther than this outside the pose stream
    # it is skipped (logged).
    max_time_gap_s: float = 0.2
    # Density grid in the map's ground plane (Lee et al. Sec. 5.3: 2 m x 2 m cells); cells are anchored at the
    # world origin so the grids of two runs (or of the ground truth) line up cell by cell.
    cell_size_m: float = 2.0
    up_axis: int = 2
    # GeoJSON is WGS84 longitude/latitude (RFC 7946): the map's origin is put at this place, its x axis rotated
    # heading_deg counter-clockwise from east (local tangent plane). The default places the field at 0 N 0 E.
    geo_origin_lat_deg: float = 0.0
    geo_origin_lon_deg: float = 0.0
    geo_heading_deg: float = 0.0
    # Heatmap PNG: pixels per metre of the top view.
    heatmap_px_per_m: float = 100.0
    # eval-count: a counted fruit matches a ground-truth fruit within this distance. None: gate plus the largest
    # drift offset the ground truth records (gt_count.json max_drift_offset_m), else gate + max_drift_m: positions
    # live in the drifted frame of the robot's poses, the ground truth in the true one.
    eval_match_radius_m: Optional[float] = None

    def resolved_gate_m(self) -> float:
        return float(self.gate_m) if self.gate_m is not None else self.gate_fraction_of_diameter * \
            self.fruit_min_diameter_m


@dataclass
class MultipassConfig:
    """``fruittrack simulate-field``: multi-pass drives of the simulated row (simulation/multipass.py)."""

    # Frames per second of the multi-pass drive (the simulation section's speed_mps is kept).
    fps: float = 7.5
    # Robot speed in turns and lifts (m/s).
    turn_speed_mps: float = 0.3
    # Stop at a reversal (seconds): out_and_back and passes3 drive back in reverse.
    reversal_stop_s: float = 1.0
    # passes3: pass offset along the image's vertical (height for the side-looking camera); None: half the view
    # height on the row plane, i.e. 50 % overlap, as Lee et al.'s 1.5 m spacing for a 3 m wide view.
    pass_spacing_m: Optional[float] = None
    passes: int = 3
    # Drift injected into poses.txt and the LiDAR poses/map at each turn: a ground-plane offset of this size in a
    # random direction, ramped in over the turn and kept afterwards (gt_poses.txt stays exact).
    drift_m: float = 0.0
    # LiDAR-like map: a spinning sensor at the camera's position (z up) with this many beams over
    # [lidar_min_elevation_deg, lidar_max_elevation_deg] and this azimuth resolution, at lidar_rate_hz; points are
    # accumulated with the (drifted) poses into a voxel map of lidar_voxel_m, with Gaussian range noise.
    lidar: bool = True
    lidar_rate_hz: float = 5.0
    lidar_beams: int = 64
    lidar_min_elevation_deg: float = -50.0
    lidar_max_elevation_deg: float = 60.0
    lidar_azimuth_step_deg: float = 0.5
    lidar_range_m: float = 6.0
    lidar_noise_m: float = 0.005
    lidar_voxel_m: float = 0.01
    # Ground truth: a fruit is countable when at least min_visible_px of it are seen, with its mean depth inside
    # the dataset depth gate, in at least counting.min_observations frames.
    min_visible_px: int = 30


@dataclass
class MonocularConfig:
    """``fruittrack track-video``: fruit tracks and 3D fruit positions from colour frames alone (the
    CoTracker fruit-tracking paper: point tracks in short windows drive both the MOT and the SfM)."""

    # sfm: the windowed point-track loop with structure from motion; iou / centers2d: the 2D baselines of
    # tracking.py on the same boxes (previous-frame matching), for comparison.
    method: Literal["sfm", "iou", "centers2d"] = "sfm"
    # Where the per-frame boxes come from: det_file (MOTChallenge det.txt, det_path), onnx (segmentation.onnx
    # model), none (no fruits: camera poses and generic points only).
    boxes: Literal["det_file", "onnx", "none"] = "det_file"
    det_path: Optional[str] = None
    # Rows of det.txt scoring below this are ignored. 0 keeps every row (the file's writer already thresholded);
    # the method discards raw YOLOv5 boxes below 0.7 (Sec. 2.2).
    det_min_score: float = 0.0
    # T: frames per point-tracking window (Sec. 2.3: CoTracker's window, T ~ 8).
    window_frames: int = 8
    # A new point track becomes a landmark when visible in at least this many window frames (Sec. 2.5: T/2 = 4).
    min_visible_in_window: int = 4
    # V_min: fruit landmarks in fewer boxes than this are dropped after the video (Sec. 2.8: V_min = T = 8).
    min_frames_per_fruit: int = 8
    # Pyramidal Lucas-Kanade: a 21 px window over 3 pyramid levels (OpenCV's sample tracker) follows up to
    # ~21 * 2^3 / 2 ~ 80 px of motion per frame; the simulated row moves ~14 px per frame at 0.6 m.
    lk_window_px: int = 21
    lk_levels: int = 3
    # OpenCV's defaults (30 iterations, 0.01 px, minimum eigenvalue 1e-4).
    lk_max_iterations: int = 30
    lk_epsilon_px: float = 0.01
    lk_min_eigenvalue: float = 1.0e-4
    # Forward-backward check (Kalal et al. 2010): a step whose backward track misses its start by this many pixels
    # is a lost point. 1 px: Lucas-Kanade is sub-pixel on texture, so a larger error means the patch changed.
    fb_threshold_px: float = 1.0
    # Generic corner tracks for the SfM (Sec. 4.1's extension: supplementary landmarks beside the fruits), topped up
    # to this many per window; 0 = fruits only, as the method (then a frame needs >= min_pnp_inliers fruits).
    generic_points: int = 300
    # Shi-Tomasi corners: OpenCV's usual quality 0.01 of the best corner, 10 px apart.
    corner_quality: float = 0.01
    corner_min_distance_px: float = 10.0
    # RANSAC inlier thresholds: the five-point essential matrix on tracked points (sub-pixel tracks: 1 px, OpenCV's
    # default), PnP on landmarks observed at box centres (a few px of box jitter: 3 px).
    essential_threshold_px: float = 1.0
    pnp_threshold_px: float = 3.0
    # Fewest PnP inliers for a pose (6 is the minimum of the linear solution; twice that against degenerate sets).
    min_pnp_inliers: int = 12
    # Initialisation: at least this many common tracks, moving by a median of this many pixels between the pair
    # (~5 % of a 640 px image: with less, the translation direction of E is dominated by the track noise).
    init_min_points: int = 30
    init_min_parallax_px: float = 30.0
    # Triangulate a landmark once its rays span this angle and its largest reprojection error is below this. Depth
    # error per pixel of noise ~ 1 / (f * angle): at f ~ 600 px, 3 deg gives ~3 % (1 deg: ~10 %; the scale drift
    # each gave on a simulated row: docs/defaults.md).
    min_triangulation_angle_deg: float = 3.0
    triangulation_max_error_px: float = 3.0
    # Bundle adjustment over the last ba_local_windows windows every ba_interval_windows windows, and over everything
    # at the end (Sec. 2.7 optimises whenever landmarks are added: every window). Sparser or smaller adjustments
    # lost the poses on a simulated row (docs/defaults.md).
    ba_interval_windows: int = 1
    ba_local_windows: int = 3
    # Robust loss (scipy least_squares) with its scale in pixels: residuals up to ~2 px are the tracking and
    # box-centre noise (YOLO boxes jitter by a few px), larger ones are down-weighted.
    ba_loss: Literal["huber", "soft_l1", "cauchy", "linear"] = "huber"
    ba_loss_scale_px: float = 2.0
    ba_max_evaluations: int = 15
    # The final pass starts from locally adjusted windows and only spreads their corrections: a fixed budget.
    ba_final_max_evaluations: int = 20
    # Boxes of one fruit in consecutive frames overlap at least this much (IoU; the old box first moved with the
    # fruit's tracked point): a box the fruit's point lands in that does not continue its box means the point left
    # the fruit for an occluder; a lost point's fruit continues in the box overlapping its old one. A fruit emerging
    # from behind an edge grows by its image motion per frame (~14 px on the simulated rows): IoU >= 0.3 once the
    # visible part is 6 px wide. Not tuned.
    box_continuity_min_iou: Annotated[float, Range(0, 1, lo_open=True)] = 0.3
    # Give a box to a triangulated landmark whose projection falls inside it (keeps ids through occlusions).
    reidentify: bool = True
    # Join fruit landmarks of one fruit after the video (never in boxes of the same frame, each one's point projects,
    # in the median frame, within half the fruit's extent of the other's box centre: the box diagonal, or the
    # fruit's diameter from its largest box when larger).
    merge_fragments: bool = True
    # Re-identify a fruit that returns after an occlusion as a new landmark (after the video, once the poses are
    # final): two fruit landmarks never in boxes of the same frame are one fruit when one sphere holds the boxes of
    # both (the smallest sphere whose image contains each box: the fruit's centre and size, whatever part of it a box
    # shows) and its radius exceeds the larger one's own sphere by at most returning_max_growth times the smaller
    # one's radius. Geometric, not tuned: the boxes of one fruit lie inside its sphere (growth 0, up to box noise and
    # the fruit's shape); the smallest sphere around two disjoint balls (a touching neighbour, or a part of it) has at
    # least the sum of their radii (growth >= 1); 0.5 is halfway.
    reidentify_returning: bool = True
    returning_max_growth: Annotated[float, Range(0, None)] = 0.5
    # Noise of a fruit observation (its tracked point or box centre standing for the fruit's centre) as a fraction of
    # its box diagonal: a leaf over part of the fruit moves the box centre by up to ~1/3 of the box, i.e. 3 sigma.
    # A fruit no point explains to triangulation_max_error_px pixels gets a loose point within that many sigmas
    # (for re-identification and joining, never for the poses).
    fruit_sigma_box_fraction: float = 0.1
    # Fruit landmarks (confirmed in min_frames_per_fruit boxes, and a point explains them to the pixel) enter
    # resection and bundle adjustment beside the corners (the method's SfM has only fruits; without corners they
    # always do). Measured: docs/defaults.md.
    fruits_carry_poses: bool = True
    # Scale of the reconstruction: none (arbitrary units: the initialisation baseline is 1), camera_height_m (the
    # camera's height above the dominant plane of generic points below it), distance_m (the camera's path length
    # over the video), depth_first_frame (the median ratio of the first frame's depth image to the landmark depths).
    scale_from: Literal["none", "camera_height_m", "distance_m", "depth_first_frame"] = "none"
    scale_value_m: Optional[float] = None
    # Frames per second of the output (TUM timestamps); None: 15 or the video file's rate.
    fps: Optional[float] = None


@dataclass
class PlantSimulationConfig:
    """Simulated laser scans of one potted plant over several epochs (``fruittrack simulate-plants``).

    Plant frame: z up, origin on the soil surface at the stem; a box pot below (its top at z = 0), floor at
    z = -pot_height_m. Survey positions as Paffenholz & Harmening 2014 Fig. 3 (three, 120 deg apart).
    """

    leaves: int = 12
    leaf_min_length_m: float = 0.12
    leaf_max_length_m: float = 0.25
    stem_height_m: float = 0.7
    # First leaf this high above the soil.
    first_leaf_height_m: float = 0.08
    pot_size_m: float = 0.3
    pot_height_m: float = 0.25
    # Survey positions: horizontal distance to the stem, azimuths (deg), scanner pitch (negative looks down).
    survey_distance_m: float = 1.0
    survey_azimuths_deg: list = field(default_factory=lambda: [0.0, 120.0, 240.0])
    survey_pitch_deg: float = -35.0
    # Point spacing at 1 m (angle step) and between scan lines (the lift's vertical step). The paper's SICK at
    # 0.1667 deg gives 2.9 mm at 1 m.
    spacing_m: float = 0.003
    # Range noise (std along the beam; the paper's Table 1: 3-4 mm residual std on a leaf, incl. its shape).
    range_noise_m: float = 0.0015
    # Error of the a-priori survey poses (laser pointers on signalled points, Sec. 3.2) and of each epoch's frame.
    apriori_translation_m: float = 0.01
    apriori_rotation_deg: float = 1.0
    # Between epochs (hours to a week): leaves grow by up to this fraction in length, turn by this std (rad)
    # about the stem, change elevation and droop a little; no leaf is removed.
    growth_fraction: float = 0.08
    turn_std_rad: float = 0.06
    elevation_std_rad: float = 0.05


@dataclass
class OrgansConfig:
    """Plant organs over time (``fruittrack organs``; Paffenholz & Harmening 2014, Sec. 3-4).

    Lengths are in metres after scaling the input by ``input_unit_m``. The defaults assume a laser scan with a
    few mm point spacing and leaves of 5-30 cm, as the paper's SICK LMS500 at ~1 m (0.1667 deg = 2.9 mm spacing,
    std 3-4 mm on a leaf, Table 1).
    """

    # Metres per input coordinate unit (0.001 for millimetres, 0.01 for centimetres). Our map outputs are metres.
    input_unit_m: float = 1.0
    # Index of the vertical axis of the input frame (heights below, the normal of the organ table).
    up_axis: int = 2
    # --- referencing (Sec. 3.2-3.3): survey positions to position 0, then each epoch to epoch 0 on stable areas
    # ICP correspondences up to this distance, then a third of it: the a-priori poses must be this good (laser
    # pointers on signalled points: ~1-3 cm, Sec. 3.2).
    icp_max_distance_m: float = 0.03
    icp_max_iterations: int = 60
    # Stable areas: points below ground_height_m + ground_margin_m (pot, box, floor: they do not grow). Fewer
    # than this many stable points: the epochs are taken as already registered (logged).
    min_stable_points: int = 200
    # --- spatial segmentation (Sec. 4.1)
    # Voxel grid the graph is built on: at least the point spacing (2.9 mm for the paper's scanner at 1 m) and
    # at most ~1/10 of the narrowest leaf (5 cm leaves: 4 mm; 2 cm leaflets: 2 mm). Labels go back to every point.
    voxel_size_m: float = 0.004
    # Radius of the PCA neighbourhood of the normals: ~3 voxels (enough points to average the range noise), well
    # below a leaf's curvature radius and half the narrowest leaf.
    normal_radius_m: float = 0.012
    # Radius graph (Sec. 4.1 "radius search"): 2-2.5 voxels, above sqrt(3) voxels so that diagonal neighbours on
    # a surface connect, below the gap between leaves that do not touch (docs/organs.md: sensitivity).
    graph_radius_m: float = 0.009
    # Felzenszwalb-Huttenlocher constant of tau(C) = k / |C| (Eq. 3), radians x voxels: a segment of |C| voxels
    # may bridge k / |C| rad more than its own largest edge; k = 8 lets a 16-voxel patch grow over a 0.5 rad
    # step. Small values over-segment, which the region merging repairs (the paper's choice); too large ones
    # join touching leaves (docs/organs.md).
    fh_k: float = 8.0
    # Region merging: adjacent segments are joined when one quadric surface fits their union almost as well as
    # each alone: variance of the joint residuals / pooled variance of the separate fits <= this (a variance-ratio
    # test; with thousands of points a classical F quantile would reject any leaf that is not exactly a quadric).
    merge_max_variance_ratio: float = 1.6
    # ... and they touch along at least this many graph edges.
    merge_min_contact_edges: int = 4
    # Error class (not an organ): segments with fewer points, longer than max_organ_length_m (floor, walls, pipes),
    # thinner than min_width_ratio x their length (stems, petioles, wires), or below ground_height_m +
    # ground_margin_m along up_axis (soil, pot, floor; null = no height rule).
    min_organ_points: int = 30
    max_organ_length_m: float = 0.6
    min_width_ratio: float = 0.15
    ground_height_m: Optional[float] = 0.0
    ground_margin_m: float = 0.01
    # --- temporal segmentation (Sec. 4.2)
    # Douglas-Peucker tolerance of the boundary polylines.
    dp_tolerance_m: float = 0.004
    # Grid cell of the boundary and area rasters (None: 2 x voxel_size_m, so no hole between sampled points).
    boundary_cell_m: Optional[float] = None
    # Candidates: segments of the other epoch whose centroid is within this radius (how far a leaf moves between
    # epochs: mm in minutes, a few cm in a day).
    match_radius_m: float = 0.08
    # Accept a correspondence when its normalised warping cost (Eq. 5, metres per boundary vertex) is below this:
    # how far a boundary point moves about the leaf's centroid between epochs, ~L/2 x (turn in rad + growth
    # fraction) for a leaf of length L: 25 cm, a week (0.15 rad, 20 %): 4.4 cm. At 3 cm a week's change lost
    # 8-25 % of the links on simulated plants (docs/organs.md).
    max_dtw_cost_m: float = 0.05
    # Up to this many adjacent segments are combined into one candidate (over-segmentation).
    max_combine: int = 2


@dataclass
class Config:
    seed: NonNegInt = 0
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    measurement: MeasurementConfig = field(default_factory=MeasurementConfig)
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    association: AssociationConfig = field(default_factory=AssociationConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    input: InputConfig = field(default_factory=InputConfig)
    check: CheckConfig = field(default_factory=CheckConfig)
    counting: CountingConfig = field(default_factory=CountingConfig)
    multipass: MultipassConfig = field(default_factory=MultipassConfig)
    monocular: MonocularConfig = field(default_factory=MonocularConfig)
    organs: OrgansConfig = field(default_factory=OrgansConfig)
    plant_simulation: PlantSimulationConfig = field(default_factory=PlantSimulationConfig)
    quantize: QuantizeConfig = field(default_factory=QuantizeConfig)


# --------------------------------------------------------------------------------------------- loading


_YAML11_MISSED_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if origin is Annotated:
        base, *meta = typing.get_args(tp)
        try:
            return _coerce(value, base, key)
        except ConfigError as e:
            rng = next((m for m in meta if isinstance(m, Range)), None)
            raise ConfigError(f"{e} (allowed: {rng})" if rng is not None else str(e)) from None
    if origin in (Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _coerce(value, args[0], key)
    if origin is Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{key}: expected one of {', '.join(map(str, allowed))}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping of settings, got {value!r}")
        return _build(tp, value, key)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str) and _YAML11_MISSED_FLOAT.fullmatch(value.strip()):
            return float(value)  # YAML 1.1 (PyYAML) reads 1e-6 as a string: it wants 1.0e-6
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return str(value)
    if tp is list or origin is list:
        if value is None:
            return []
        if not isinstance(value, list):
            value = [value]
        return list(value)
    return value


def _build(cls: type, data: dict, prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls, include_extras=True)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        where = f" in section '{prefix}'" if prefix else ""
        raise ConfigError(f"unknown setting{where}: {', '.join(sorted(map(str, unknown)))} "
                          f"(known: {', '.join(sorted(names))})")
    kwargs = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        kwargs[name] = _coerce(value, hints[name], key)
    default = cls()
    for f in dataclasses.fields(cls):
        if f.name not in kwargs:
            kwargs[f.name] = getattr(default, f.name)
    return cls(**kwargs)


def _merge(base: dict, override: dict) -> dict:
    out = dict(base)
    for k, v in override.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(data: dict) -> Config:
    """A validated Config from a (partial) nested mapping; missing keys keep the defaults."""
    cfg = _build(Config, _merge(to_dict(Config()), data or {}))
    validate(cfg)
    return cfg


# --------------------------------------------------------------------------------------------- validation


def _field_range(tp: Any) -> tuple[Any, Optional[Range]]:
    """(base type, declared Range or None) of an annotation, through Optional[...] and Annotated[...]."""
    rng = None
    while True:
        origin = typing.get_origin(tp)
        if origin is Annotated:
            base, *meta = typing.get_args(tp)
            rng = next((m for m in meta if isinstance(m, Range)), rng)
            tp = base
        elif origin in (Union, types.UnionType):
            tp = next(a for a in typing.get_args(tp) if a is not type(None))
        else:
            return tp, rng


def _check_value(key: str, v: Any, base: Any, rng: Optional[Range]) -> None:
    import math

    if isinstance(v, bool) or not isinstance(v, (int, float)):
        if rng is not None or base in (int, float):
            raise ConfigError(f"{key}: expected a number in {rng or '(-inf, inf)'}, got {v!r}")
        return
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"{key}: expected a finite number{f' in {rng}' if rng else ''}, got {v!r}")
    if rng is not None and not rng.contains(v):
        raise ConfigError(f"{key}: expected a value in {rng}, got {v!r}")


def check_ranges(obj: Any, prefix: str = "") -> None:
    """Every numeric field of the (nested) config dataclass ``obj``: finite, and inside its declared Range."""
    hints = typing.get_type_hints(type(obj), include_extras=True)
    for f in dataclasses.fields(obj):
        key = f"{prefix}.{f.name}" if prefix else f.name
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            check_ranges(v, key)
            continue
        base, rng = _field_range(hints[f.name])
        if v is None or base in (bool, str) or typing.get_origin(base) is Literal:
            continue
        if base is list or typing.get_origin(base) is list:
            if rng is not None:
                for k, item in enumerate(v):
                    _check_value(f"{key}[{k}]", item, base, rng)
            continue
        if base in (int, float):
            _check_value(key, v, base, rng)


def validate(cfg: Config) -> None:
    """Ranges of every field (:func:`check_ranges`) and the rules that tie fields together; raises ConfigError
    with the dotted key. Called by :func:`from_dict` (so by :func:`load_config` and every command)."""
    check_ranges(cfg)

    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise ConfigError(msg)

    d, a, s = cfg.dataset, cfg.alignment, cfg.simulation
    need(d.depth_min_m < d.depth_max_m, f"dataset.depth_min_m: expected below dataset.depth_max_m "
                                        f"({d.depth_max_m!r}), got {d.depth_min_m!r}")
    need(d.max_frames == -1 or d.max_frames >= 1,
         f"dataset.max_frames: expected -1 (all frames) or at least 1, got {d.max_frames!r}")
    need(a.bootstrap_m <= a.bootstrap_max_m, f"alignment.bootstrap_m: expected at most alignment.bootstrap_max_m "
                                             f"({a.bootstrap_max_m!r}), got {a.bootstrap_m!r}")
    need(a.stable_min_m < a.stable_max_m, f"alignment.stable_min_m: expected below alignment.stable_max_m "
                                          f"({a.stable_max_m!r}), got {a.stable_min_m!r}")
    for lo, hi in (("fruit_min_diameter_m", "fruit_max_diameter_m"), ("leaf_min_length_m", "leaf_max_length_m"),
                   ("fruit_min_height_m", "fruit_max_height_m"), ("depth_min_range_m", "depth_max_range_m")):
        need(getattr(s, lo) <= getattr(s, hi), f"simulation.{lo}: expected at most simulation.{hi} "
                                               f"({getattr(s, hi)!r}), got {getattr(s, lo)!r}")
    need(s.pot_height_m < s.plant_height_m, f"simulation.pot_height_m: expected below simulation.plant_height_m "
                                            f"({s.plant_height_m!r}), got {s.pot_height_m!r}")
    need(s.fruit_min_height_m < s.plant_height_m, "simulation.fruit_min_height_m: expected below "
                                                  f"simulation.plant_height_m ({s.plant_height_m!r}), "
                                                  f"got {s.fruit_min_height_m!r}")
    if s.second_row:
        need(s.second_row_distance_m > s.camera_distance_m + 0.3,
             "simulation.second_row_distance_m: expected at least 0.3 m beyond simulation.camera_distance_m "
             f"({s.camera_distance_m!r}), got {s.second_row_distance_m!r}")


def resolve(cfg: Config, gate_only: bool = False) -> dict:
    """The values derived from the configuration, computed once by the functions that use them and recorded
    under ``derived:`` in ``config.yaml`` and ``summary.json``. ``gate_only``: an ``associate`` run on a
    reference without far points (the ICP registers within the fruit gate)."""
    from .session import icp_input

    given = cfg.odometry.mode == "given"
    out: dict = {"odometry_mode": cfg.odometry.mode, "fruit_gate_m": [cfg.dataset.depth_min_m, cfg.dataset.depth_max_m],
                 "map_image_stride": cfg.dataset.image_stride, "map_voxel_size_m": cfg.mapping.voxel_size_m}
    if not given:
        v = icp_input(cfg, gate_only)
        out.update({"icp_depth_range_m": [float(v.depth_min_m), float(v.depth_max_m)],
                    "icp_voxel_size_m": float(v.voxel_size_m), "icp_frame_voxel_size_m": float(v.frame_voxel_size_m),
                    "icp_image_stride": int(v.image_stride), "icp_gate_only": bool(gate_only)})
    return out


def parse_set(item: str) -> dict:
    """``section.key=value`` (value parsed as YAML) to a nested dict."""
    import yaml

    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected section.key=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {item!r}: expected section.key=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    nested: Any = value
    for part in reversed(key.split(".")):
        nested = {part: nested}
    return nested


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Defaults < YAML file < ``--set`` overrides."""
    from .errors import InputError
    from .io import read_yaml

    data: dict = {}
    if path is not None:
        p = Path(path)
        loaded = read_yaml(p, "a YAML mapping of config sections (see configs/default.yaml)")
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise InputError(p, "expected a YAML mapping of config sections")
        loaded.pop("derived", None)  # recorded by a run (config.yaml of an output); recomputed, never read
        try:
            data = _merge(data, loaded)
            from_dict(data)
        except ConfigError as e:
            raise ConfigError(f"{p}: {e}") from None
    for item in overrides:
        data = _merge(data, parse_set(item))
    return from_dict(data)


def dump_yaml(cfg: Config, derived: Optional[dict] = None) -> str:
    """The configuration as YAML; ``derived`` (see :func:`resolve`) is appended under ``derived:`` for the record
    (:func:`load_config` ignores it)."""
    import yaml

    data = to_dict(cfg)
    if derived is not None:
        data["derived"] = derived
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=False)
