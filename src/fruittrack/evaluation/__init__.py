"""Evaluation against ground truth: the Tables I, III, IV (and II's runtime) of Lobefaro et al. 2025, counting
(Lee et al.; the CoTracker fruit-tracking paper), trajectory error, and HOTA/CLEAR/Identity as TrackEval computes
them, with a MOTChallenge export.

Pure functions returning result dataclasses live in the submodules; :func:`run_eval` reads the folders, composes
them and writes ``metrics.json``, ``metrics.md`` and ``mot/``.
"""

from .counting import CountingResult, FieldCountResult, evaluate_counting, evaluate_field_count, run_eval_count
from .detection import (AssociationResult, DetectionResult, FrameMatch, InterAssociationResult,
                        evaluate_detection, evaluate_inter_association, evaluate_intra_association,
                        gt_to_pred_mapping, match_frame, match_frames)
from .frames import FrameInstances, FrameSet, frame_instances, load_frame_set
from .map_level import MapAssociationResult, Spheres, associate_spheres, evaluate_map_association, \
    instance_spheres, sphere_iou
from .mot import (ClearResult, HotaResult, IdentityResult, MotResult, clear, evaluate_mot, hota, identity,
                  mot_data, run_trackeval, write_motchallenge)
from .report import EvalReport, RuntimeResult
from .run import run_eval
from .trajectory import TrajectoryResult, evaluate_trajectory

__all__ = [
    "run_eval", "EvalReport", "RuntimeResult",
    "FrameInstances", "FrameSet", "frame_instances", "load_frame_set",
    "FrameMatch", "match_frame", "match_frames", "DetectionResult", "evaluate_detection", "AssociationResult",
    "evaluate_intra_association", "gt_to_pred_mapping", "InterAssociationResult", "evaluate_inter_association",
    "Spheres", "instance_spheres", "sphere_iou", "associate_spheres", "MapAssociationResult",
    "evaluate_map_association",
    "CountingResult", "evaluate_counting", "FieldCountResult", "evaluate_field_count", "run_eval_count",
    "TrajectoryResult", "evaluate_trajectory",
    "HotaResult", "ClearResult", "IdentityResult", "MotResult", "mot_data", "hota", "clear", "identity",
    "evaluate_mot", "write_motchallenge", "run_trackeval",
]
