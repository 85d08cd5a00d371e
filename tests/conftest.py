"""Shared fixtures: small simulated two-session rows, rendered once per test run (shared by the xdist workers), the
folder of the real data and models some tests read, and the order and grouping that ``scripts/test.sh``
(``--dist loadgroup``) schedules the tests in.

Markers: ``slow`` marks the end-to-end runs (a pipeline over simulated or real sessions, or anything taking more than
~20 s): by hand where a test runs one, and here for every test that uses the shared simulated rows (``sim_pair*``,
built once in about a minute). ``pytest -m "not slow"`` runs the fast rest; CI (``scripts/test.sh``) runs
everything."""

from __future__ import annotations

import fcntl
import os
import pickle
import shutil
from contextlib import contextmanager
from pathlib import Path

import pytest

# Real data and models (not in the repository): ../shared next to the project folder, or $FRUITTRACK_SHARED. Tests
# that read them skip, naming the missing path, when they are absent.
SHARED = Path(os.environ.get("FRUITTRACK_SHARED") or Path(__file__).resolve().parents[2] / "shared")
DATA = SHARED / "data"
MODELS = SHARED / "models"


def absent_reason(*paths: Path) -> str:
    """The skip reason naming the missing shared paths."""
    missing = [str(p) for p in paths if not Path(p).exists()]
    return (f"shared test data absent: {', '.join(missing)} (set FRUITTRACK_SHARED to the folder holding data/ and "
            "models/)")


def needs_shared(*paths: Path):
    """Skip the test unless every path (under SHARED) exists."""
    return pytest.mark.skipif(not all(Path(p).exists() for p in paths), reason=absent_reason(*paths))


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


# --------------------------------------------------------------------------------------------- shared fixtures


def _shared_root(tmp_path_factory) -> Path:
    """A folder of this test run that every xdist worker sees (the workers' base temp folders sit side by side)."""
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "shared"
    root.mkdir(exist_ok=True)
    return root


@contextmanager
def _locked(path: Path):
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def shared_once(tmp_path_factory, name: str, build):
    """``build(folder)`` once per test run, whichever worker asks first; the others wait and reuse the folder and
    the (pickled) value ``build`` returned. A build that failed (no done marker) is redone from scratch."""
    root = _shared_root(tmp_path_factory)
    folder, done = root / name, root / f"{name}.done"
    with _locked(root / f"{name}.lock"):
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            done.write_bytes(pickle.dumps(build(folder)))
        return pickle.loads(done.read_bytes())


def _simulate(tmp_path_factory, name: str, noise: bool) -> list[Path]:
    from fruittrack.simulation import simulate

    def build(folder: Path) -> list[Path]:
        return simulate(folder / "sim", small_sim_config(noise), sessions=2, seed=SIM_SEED, frames=SIM_FRAMES,
                        regime=None, contact_sheet=False, overwrite=False, progress=None)

    return shared_once(tmp_path_factory, name, build)


@pytest.fixture(scope="session")
def sim_pair(tmp_path_factory) -> list[Path]:
    """Two sessions (noise on) of a 2 m simulated row, 100 frames each: [session_0, session_1] folders."""
    return _simulate(tmp_path_factory, "sim_pair", noise=True)


@pytest.fixture(scope="session")
def sim_pair_clean(tmp_path_factory) -> list[Path]:
    """As ``sim_pair`` but without sensor noise (exact depth, no holes, no colour noise)."""
    return _simulate(tmp_path_factory, "sim_pair_clean", noise=False)


@pytest.fixture(scope="session")
def sim_pair_map(sim_pair, tmp_path_factory) -> Path:
    """``fruittrack map`` of ``sim_pair[0]`` at the default configuration (read only: the map tests and the reference
    of the associate tests)."""
    from fruittrack.config import load_config
    from fruittrack.pipeline import run_map

    def build(folder: Path) -> Path:
        run_map(sim_pair[0], folder / "map0", load_config())
        return folder / "map0"

    return shared_once(tmp_path_factory, "sim_pair_map", build)


# --------------------------------------------------------------------------------------------- scheduling

# ``scripts/test.sh`` runs ``--dist loadgroup --no-loadscope-reorder``: a work unit is a module (the default group
# below, so that its module fixtures are built once) or a group of its own, handed to the workers in the order of
# UNITS (the longest first, so that no worker is left with a long unit at the end; the rest in file order).
# Tests that share an expensive fixture stay in one group; the associate scenes share none, so they spread.
GROUPS = {
    "tests/test_associate.py::test_easy_regime_masks_precision_recall": "associate_easy_pair",
    "tests/test_associate.py::test_associations_csv_statuses": "associate_easy_pair",
    "tests/test_associate.py::test_trajectory_in_reference_frame": "associate_sim_pair",
    "tests/test_associate.py::test_reference_far_points_anchor_the_later_session": "associate_sim_pair",
    "tests/test_associate.py::test_unrelated_sequence_is_refused": "associate_sim_pair",
    "tests/test_associate.py::test_real_orchard_hour_later_keeps_all_ids": "associate_orchard",
    "tests/test_associate_scenes.py::test_bootstrap_search_recovers_large_start_offset": "associate_start_offset",
    "tests/test_associate_scenes.py::test_three_sessions_chain": "associate_chain",
    "tests/test_associate_scenes.py::test_redrawn_leaves_and_far_next_row_keep_the_ids": "associate_redrawn",
    "tests/test_associate_scenes.py::test_session_of_another_aisle_is_refused": "associate_aisle",
}
# The measured order (CPU seconds, longest first). sim_pair is rendered inside test_simulation (second unit) and
# next needed by the sixth, so no worker waits for it.
UNITS = [
    "tests/test_season.py",  # 90 (2 rows x 4 sessions simulated and run 3 times, with Dask workers)
    "associate_redrawn",  # 85
    "tests/test_simulation.py",  # 70
    "associate_easy_pair",  # 65
    "associate_start_offset",  # 48
    "associate_aisle",  # 43
    "associate_sim_pair",  # 36 (with sim_pair_map)
    "associate_chain",  # 29
    "tests/test_alignment.py", "tests/test_map_pipeline.py", "tests/test_monocular.py", "tests/test_organs.py",
    "tests/test_dataloaders.py", "tests/test_fuzz.py", "tests/test_registration.py", "tests/test_odometry.py",
    "tests/test_count_cli.py", "tests/test_scenes.py", "tests/test_emulator.py", "associate_orchard",
]


def pytest_configure(config):
    config.addinivalue_line("markers", "xdist_group(name): tests/conftest.py's work units (pytest-xdist)")


SIM_FIXTURES = {"sim_pair", "sim_pair_clean", "sim_pair_map"}  # a test needing one of them is an end-to-end run


def pytest_collection_modifyitems(config, items):
    rank = {u: i for i, u in enumerate(UNITS)}
    groups = {}
    for item in items:
        if SIM_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
        nodeid = item.nodeid.split("[")[0]
        group = GROUPS.get(nodeid, item.nodeid.split("::")[0])
        groups[item.nodeid] = group
        item.add_marker(pytest.mark.xdist_group(group))
    items.sort(key=lambda it: rank.get(groups[it.nodeid], len(rank)))  # stable: file order within and after
