"""KISS-ICP's adaptive correspondence threshold (Vizzo et al. 2023, Sec. III-B)."""

from __future__ import annotations

import numpy as np

from ..geometry import rotation_angle
from .settings import ThresholdSettings


class AdaptiveThreshold:
    """``sigma = sqrt(sse / n)``, with ``sse`` starting at ``initial_threshold**2`` and ``n`` at 1; every model
    deviation (correction of the prediction) whose error ``|t| + 2 max_range sin(theta / 2)`` exceeds ``min_motion``
    adds its square to ``sse``. Correspondences reach up to ``3 sigma``, the robust kernel has scale ``sigma``."""

    def __init__(self, settings: ThresholdSettings):
        self.min_motion_m = settings.min_motion_m
        self.max_range_m = settings.max_range_m
        self.sse = settings.initial_threshold_m ** 2
        self.num_samples = 1

    def model_error(self, deviation: np.ndarray) -> float:
        theta = rotation_angle(deviation[:3, :3])
        return float(np.linalg.norm(deviation[:3, 3]) + 2.0 * self.max_range_m * np.sin(theta / 2.0))

    def update(self, deviation: np.ndarray) -> None:
        e = self.model_error(deviation)
        if e > self.min_motion_m:
            self.sse += e * e
            self.num_samples += 1

    @property
    def sigma(self) -> float:
        return float(np.sqrt(self.sse / self.num_samples))
