#!/usr/bin/env python3
"""Run map / associate / eval / track-video on small built-in and shared data and print one sha256 per output file.

Used to show that a refactor changes no output byte (issue 13): run it before and after, then `diff` the two
listings. Timing fields of summary.json / eval JSON are dropped before hashing (they are measured, not computed).

    python scripts/output_digest.py OUT_DIR > digest.txt
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FRUITTRACK_SHARED", ROOT.parent / "shared")) / "data"
# keys whose "_"-separated words include one of these are measured, not computed
TIMING_WORDS = {"time", "runtime", "ms", "fps", "hz", "seconds", "elapsed", "duration", "wall", "cpu", "memory", "rss",
                "peak", "started", "finished", "date", "version", "machine", "host"}
TEXT = {".json", ".md", ".ini", ".yaml", ".txt", ".csv"}
# the per-stage milliseconds of metrics.md; seqinfo.ini of eval's MOT files carries the measured frame rate
STAGE_LIST = re.compile(r"\bread \d|^frameRate=")


def ft(*args: str) -> None:
    # the CLI's result lines (with measured frames/s) go to stderr: stdout is the digest only
    subprocess.run([sys.executable, "-m", "fruittrack.cli", "-q", *args], check=True, stdout=sys.stderr)


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if not TIMING_WORDS & set(k.lower().split("_"))}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def digest(path: Path, out: Path) -> str:
    data = path.read_bytes()
    if path.suffix in TEXT:  # outputs name the output folder: make them comparable across folders
        data = data.replace(str(out.resolve()).encode(), b"OUT").replace(str(out).encode(), b"OUT")
    if path.suffix in (".md", ".ini"):
        data = b"\n".join(line for line in data.split(b"\n") if not STAGE_LIST.search(line.decode("utf-8", "replace")))
    if path.suffix == ".json":
        try:
            data = json.dumps(_strip(json.loads(data)), sort_keys=True).encode()
        except ValueError:
            pass
    return hashlib.sha256(data).hexdigest()


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    sim = out / "sim"
    ft("simulate", str(sim), "--sessions", "2", "--frames", "60", "--seed", "3", "--no-contact-sheet", "--overwrite")
    s0, s1 = sim / "session_0", sim / "session_1"
    ft("map", str(s0), "--out", str(out / "map0"), "--overwrite")
    ft("map", str(s0), "--out", str(out / "map0_emu"), "--segmenter", "emulator", "--overwrite")
    ft("associate", str(out / "map0"), str(s1), "--out", str(out / "assoc1"), "--overwrite")
    ft("eval", str(s0), "--pred", str(out / "map0"), "--out", str(out / "eval0"), "--overwrite")
    ft("eval", str(s1), "--pred", str(out / "assoc1"), "--ref-gt", str(s0), "--ref-pred", str(out / "map0"),
       "--out", str(out / "eval1"), "--overwrite")
    if (SHARED / "tum_fr1_xyz").is_dir():
        ft("map", str(SHARED / "tum_fr1_xyz"), "--out", str(out / "tum"), "--segmenter", "color", "--max-frames",
           "40", "--overwrite")
    if (SHARED / "slambook_rgbd").is_dir():
        ft("map", str(SHARED / "slambook_rgbd"), "--out", str(out / "slambook"), "--segmenter", "color",
           "--overwrite")
    orchard = SHARED / "grap_orchard" / "t121804"
    if orchard.is_dir():
        ft("map", str(orchard), "--out", str(out / "orchard"), "--max-frames", "20", "--overwrite")
    ft("track-video", str(s0), "--out", str(out / "video"), "--overwrite")
    ft("eval", str(s0), "--pred", str(out / "video"), "--out", str(out / "eval_video"), "--overwrite")
    for p in sorted(out.rglob("*")):
        if p.is_file() and not p.is_relative_to(sim) and p.suffix != ".log":
            print(f"{digest(p, out)}  {p.relative_to(out)}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
