"""Shared fixtures: small simulated two-session rows, rendered once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

SIM_ROW_LENGTH_M = 2.0
SIM_FRAMES = 100
SIM_SEED = 0


def small_sim_config(noise: bool = True):
    """The configuration of the ``sim_pair`` fixtures: a 2 m row, the rest at the defaults."""
    from fruittrack.config import Config

    cfg = Config()
    cfg.simulation.row_length_m = SIM_ROW_LENGTH_M
    cfg.simulation.noise = noise
    cfg.simulation.mot_files = False  # only the track-video tests read them; they simulate their own
    return cfg


def _simulate(tmp_path_factory, name: str, noise: bool) -> list[Path]:
    from fruittrack.simulation import simulate

    out = tmp_path_factory.mktemp(name) / "sim"
    return simulate(out, small_sim_config(noise), sessions=2, seed=SIM_SEED, frames=SIM_FRAMES, regime=None,
                    contact_sheet=False, overwrite=False, progress=None)


@pytest.fixture(scope="session")
def sim_pair(tmp_path_factory) -> list[Path]:
    """Two sessions (noise on) of a 2 m simulated row, 100 frames each: [session_0, session_1] folders."""
    return _simulate(tmp_path_factory, "sim_pair", noise=True)


@pytest.fixture(scope="session")
def sim_pair_clean(tmp_path_factory) -> list[Path]:
    """As ``sim_pair`` but without sensor noise (exact depth, no holes, no colour noise)."""
    return _simulate(tmp_path_factory, "sim_pair_clean", noise=False)
