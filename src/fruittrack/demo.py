"""``fruittrack demo``: the whole tool on built-in simulated data (simulate, map, associate, evaluate)."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Callable, Iterator

from .config import Config


def run_demo(out: Path, cfg: Config, seed: int = 0, frames: int | None = None, overwrite: bool = True,
             progress_factory: Callable[[str], Callable] | None = None) -> Iterator[str]:
    """Yields one line per finished step for the CLI to show."""
    from .evaluation import run_eval
    from .pipeline import run_associate, run_map
    from .simulation import simulate

    pf = progress_factory or (lambda name: None)
    out = Path(out)
    sim_dir, ref_dir, cur_dir = out / "sim", out / "map_session_0", out / "associate_session_1"
    sessions = simulate(sim_dir, cfg, sessions=2, seed=seed, frames=frames, regime=None, contact_sheet=True,
                        overwrite=overwrite, progress=pf("simulate"))
    yield f"simulated {len(sessions)} sessions -> {sim_dir} (contact sheet: {sim_dir / 'contact_sheet.png'})"
    r = run_map(sessions[0], ref_dir, cfg, overwrite=overwrite, progress=pf("map"))
    yield f"map: {r.summary_line()} (picture: {ref_dir / 'map.png'})"
    a = run_associate(ref_dir, sessions[1], cur_dir, cfg, overwrite=overwrite, progress=pf("associate"))
    yield f"associate: {a.summary_line()} (picture: {cur_dir / 'association.png'})"
    ev_ref = run_eval(sessions[0], ref_dir, copy.deepcopy(cfg), overwrite=True)
    yield "evaluation of session 0 (map):\n" + ev_ref.to_table()
    ev_cur = run_eval(sessions[1], cur_dir, copy.deepcopy(cfg), ref_gt=sessions[0], ref_pred=ref_dir, overwrite=True)
    yield "evaluation of session 1 (associate on session 0):\n" + ev_cur.to_table()
