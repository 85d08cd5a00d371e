"""Growth curves (PNG, drawn with OpenCV: a dependency already, where matplotlib would add one for two line
charts) and the one-page static HTML report of a season (relative links only, opens from the folder).
"""

from __future__ import annotations

import datetime as _dt
import html
from pathlib import Path

import numpy as np

W, H, MARGIN = 900, 480, (80, 30, 40, 60)  # picture size; left, right, top, bottom margins (px)
INK, GRID = (40, 40, 40), (225, 225, 225)


def _days(dates: list[str]) -> np.ndarray:
    """Days since the first of ``dates`` (ISO dates or date-times, manifest.py), fractional for times."""
    t = [_dt.datetime.fromisoformat(d) for d in dates]
    return np.array([(x - min(t)).total_seconds() / 86400.0 for x in t])


def _tick(date: str) -> str:
    return date[5:10] + (" " + date[11:16] if len(date) > 10 else "")


class _Axes:
    """A plot area on a white picture: data to pixels, grid, ticks and labels."""

    def __init__(self, img, box, x_range, y_range, title: str, y_label: str):
        import cv2

        self.cv2, self.img, self.box = cv2, img, box
        (x0, x1), (y0, y1) = x_range, y_range
        self.x0, self.xs = x0, (box[2] - box[0]) / max(x1 - x0, 1e-9)
        self.y0, self.ys = y0, (box[3] - box[1]) / max(y1 - y0, 1e-9)
        step = _nice_step((y1 - y0) / 5)
        for v in np.arange(np.ceil(y0 / step) * step, y1 + 1e-9, step):
            v = 0.0 if abs(v) < 1e-6 * step else v  # no "-0" label
            y = self.py(v)
            cv2.line(img, (box[0], y), (box[2], y), GRID, 1)
            self.text(f"{v:.0f}" if step >= 1 else f"{v:.1f}", (box[0] - 8, y + 4), right=True)
        cv2.rectangle(img, box[:2], box[2:], INK, 1)
        self.text(f"{title} ({y_label})", (box[0], box[1] - 12), scale=0.55)

    def px(self, x: float) -> int:
        return int(round(self.box[0] + (x - self.x0) * self.xs))

    def py(self, y: float) -> int:
        return int(round(self.box[3] - (y - self.y0) * self.ys))

    def text(self, s: str, at, scale: float = 0.42, right: bool = False, color=INK) -> None:
        font = self.cv2.FONT_HERSHEY_SIMPLEX
        if right:
            at = (at[0] - self.cv2.getTextSize(s, font, scale, 1)[0][0], at[1])
        self.cv2.putText(self.img, s, at, font, scale, color, 1, self.cv2.LINE_AA)

    def x_ticks(self, days, labels) -> None:
        for d, s in zip(days, labels):
            x = self.px(d)
            self.cv2.line(self.img, (x, self.box[1]), (x, self.box[3]), GRID, 1)
            self.text(s, (x - 18, self.box[3] + 18))

    def series(self, xs, ys, color, marker: bool = True) -> None:
        pts = [(self.px(x), self.py(y)) for x, y in zip(xs, ys)]
        for a, b in zip(pts, pts[1:]):
            self.cv2.line(self.img, a, b, color, 2, self.cv2.LINE_AA)
        for p in pts if marker else ():
            self.cv2.circle(self.img, p, 3, color, -1, self.cv2.LINE_AA)

    def cross(self, x, y, color) -> None:
        p = (self.px(x), self.py(y))
        for d in ((-5, -5, 5, 5), (-5, 5, 5, -5)):
            self.cv2.line(self.img, (p[0] + d[0], p[1] + d[1]), (p[0] + d[2], p[1] + d[3]), color, 2)


def _nice_step(raw: float) -> float:
    """The tick spacing of 1, 2 or 5 times a power of ten nearest above ``raw``."""
    e = 10.0 ** np.floor(np.log10(max(raw, 1e-9)))
    return float(next(m * e for m in (1, 2, 5, 10) if m * e >= raw))


def _range(values, pad: float = 0.08) -> tuple[float, float]:
    v = np.asarray([x for x in values if np.isfinite(x)], float)
    if len(v) == 0:
        return 0.0, 1.0
    lo, hi = float(v.min()), float(v.max())
    span = max(hi - lo, 1e-3 * max(abs(hi), 1.0), 1.0)
    return lo - pad * span, hi + pad * span


def _num(s) -> float:
    try:
        return float(s)
    except (TypeError, ValueError):
        return float("nan")


def growth_picture(lines: list[dict], dates: list[str], title: str) -> np.ndarray:
    """Diameter (mm) over time of every fruit of one row, in its map colour (visualize.instance_colors); a cross
    where it was last seen before it went missing."""
    from ..visualize import instance_colors

    img = np.full((H, W, 3), 255, np.uint8)
    day = dict(zip(dates, _days(dates)))
    by_fruit: dict = {}
    for ln in lines:
        by_fruit.setdefault(int(ln["fruit_id"]), []).append(ln)
    mm = [1000 * _num(ln.get("diameter_m")) for ln in lines]
    ax = _Axes(img, (MARGIN[0], MARGIN[2], W - MARGIN[1], H - MARGIN[3]), _range(day.values(), 0.04), _range(mm),
               title, "diameter mm")
    ax.x_ticks(list(day.values()), [_tick(d) for d in dates])
    ids = sorted(by_fruit)
    for fid, rgb in zip(ids, instance_colors(np.array(ids, np.int64)) if ids else []):
        color = tuple(int(c) for c in rgb[::-1])  # OpenCV draws BGR
        seen = [ln for ln in sorted(by_fruit[fid], key=lambda d: d["date"]) if np.isfinite(_num(ln.get("diameter_m")))]
        ax.series([day[ln["date"]] for ln in seen], [1000 * _num(ln["diameter_m"]) for ln in seen], color)
        gone = [ln for ln in by_fruit[fid] if ln["status"] == "missing"]
        if seen and gone:
            ax.cross(day[gone[0]["date"]], 1000 * _num(seen[-1]["diameter_m"]), color)
    ax.text(f"{len(ids)} fruits; x: not found again", (MARGIN[0], H - 18))
    return img[:, :, ::-1].copy()  # RGB for io.write_png


def summary_picture(rows: dict, dates_of: dict) -> np.ndarray:
    """Per row: median diameter (mm) of the fruits seen, and the number of fruits on the plants (present + new),
    at each visit."""
    from ..visualize import instance_colors

    img = np.full((H, W, 3), 255, np.uint8)
    all_dates = sorted({d for ds in dates_of.values() for d in ds})
    day = dict(zip(all_dates, _days(all_dates))) if all_dates else {}
    stats = {}
    for row, lines in rows.items():
        med, count = [], []
        for d in dates_of[row]:
            seen = [1000 * _num(ln["diameter_m"]) for ln in lines if ln["date"] == d and ln["status"] in
                    ("present", "new")]
            size = [s for s in seen if np.isfinite(s)]
            med.append(float(np.median(size)) if size else float("nan"))
            count.append(len(seen))
        stats[row] = (med, count)
    half = W // 2
    boxes = ((MARGIN[0], MARGIN[2], half - 20, H - MARGIN[3]), (half + 60, MARGIN[2], W - MARGIN[1], H - MARGIN[3]))
    panels = [("median diameter per row", "mm", 0), ("fruits on the plants per row", "fruits", 1)]
    colors = instance_colors(np.arange(1, len(rows) + 1)) if rows else []
    for box, (title, unit, k) in zip(boxes, panels):
        values = [v for med_count in stats.values() for v in med_count[k]]
        y_range = _range(values + ([0.0] if k else []))
        ax = _Axes(img, box, _range(day.values(), 0.04), (max(y_range[0], 0.0), y_range[1]), title, unit)
        ax.x_ticks(list(day.values()), [_tick(d) for d in all_dates])
        for (row, s), rgb in zip(stats.items(), colors):
            color = tuple(int(c) for c in rgb[::-1])
            ok = [(day[d], v) for d, v in zip(dates_of[row], s[k]) if np.isfinite(v)]
            ax.series([x for x, _ in ok], [v for _, v in ok], color)
    for i, (row, rgb) in enumerate(zip(rows, colors)):
        x = MARGIN[0] + 130 * i
        img[H - 24:H - 14, x:x + 10] = np.asarray(rgb)[::-1]
        ax.text(row, (x + 14, H - 14))
    return img[:, :, ::-1].copy()


# ----------------------------------------------------------------------------------------------- HTML

CSS = ("body{font-family:sans-serif;margin:2em;max-width:1200px}table{border-collapse:collapse;margin:.5em 0}"
       "td,th{border:1px solid #ccc;padding:2px 6px;font-size:12px;text-align:right}th{background:#eee}"
       "img{max-width:100%;border:1px solid #ddd}img.thumb{width:360px}figure{display:inline-block;margin:.3em;vertical-align:top}"
       ".failed,.blocked{background:#fdd}.new{background:#dfd}.missing,.harvested{background:#eee;color:#888}"
       "section.row{border-top:2px solid #888;margin-top:2em}")


def _e(s) -> str:
    return html.escape(str(s), quote=True)


def _table(header: list, body: list[list], classes: list | None = None) -> str:
    out = ["<table><tr>" + "".join(f"<th>{_e(h)}</th>" for h in header) + "</tr>"]
    for i, cells in enumerate(body):
        cls = f' class="{_e(classes[i])}"' if classes and classes[i] else ""
        out.append(f"<tr{cls}>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    return "\n".join(out) + "</table>"


def _figure(src: str, caption: str, thumb: bool = False) -> str:
    """A picture with its caption; ``thumb``: shown small, a click opens it at full size."""
    img = f'<img src="{_e(src)}" alt="{_e(caption)}"' + (' class="thumb"' if thumb else "") + ">"
    if thumb:
        img = f'<a href="{_e(src)}">{img}</a>'
    return f"<figure>{img}<figcaption>{_e(caption)}</figcaption></figure>"


def _fruit_table(lines: list[dict], dates: list[str]) -> str:
    """Fruit x visit: diameter in mm, or the status where there is no size."""
    cells: dict = {}
    for ln in lines:
        d = _num(ln.get("diameter_m"))
        text = f"{1000 * d:.1f}" if np.isfinite(d) else ln["status"]
        mark = " (new)" if ln["status"] == "new" else ""
        span = f'<span class="{_e(ln["status"])}">{_e(text + mark)}</span>'
        cells.setdefault(int(ln["fruit_id"]), {})[ln["date"]] = span
    body = [[str(fid)] + [cells[fid].get(d, "") for d in dates] for fid in sorted(cells)]
    return _table(["fruit"] + [f"{d} mm" for d in dates], body)


def _visit(r) -> str:
    """A step's row and date, and its session name where it is not the date."""
    return f"{r.row} {r.date}" + ("" if r.session == r.date.replace(":", "") else f" ({r.session})")


def report_html(title: str, records: list, rows: dict, dates_of: dict, rel) -> str:
    """The page: a summary (visits per row and what each step did), then each row with its growth curves, its
    first map, each later session's association picture and its fruit table, then the steps table.
    ``rel(path)`` gives a path relative to the report's folder."""
    by_row: dict = {}
    for r in records:
        by_row.setdefault(r.row, []).append(r)
    head = ["row"] + sorted({d for ds in dates_of.values() for d in ds})
    body, parts = [], []
    for row, recs in by_row.items():
        lines = rows.get(row, [])
        cell = {}
        for r in recs:
            n = sum(1 for ln in lines if ln["date"] == r.date and ln["status"] in ("present", "new"))
            cell[r.date] = f"{n} fruits" if r.ok else f'<span class="failed">{_e(r.status)}</span>'
        body.append([f'<a href="#row-{_e(row)}">{_e(row)}</a>'] + [cell.get(d, "") for d in head[1:]])
        figs = [_figure(rel(Path(f"rows/{row}/growth.png")), f"{row}: growth")]
        for r in recs:
            if r.ok:
                pic = "map.png" if r.step == "map" else "association.png"
                figs.append(_figure(rel(r.out / pic), _visit(r) + f": {r.step}", thumb=True))
        failed = [r for r in recs if not r.ok]
        note = "".join(f'<p class="failed">{_e(r.date)} {_e(r.session)} ({_e(r.step)}) {_e(r.status)}: '
                       f"{_e(r.error)}</p>" for r in failed)
        parts.append(f'<section class="row" id="row-{_e(row)}"><h2>Row {_e(row)}</h2>{note}\n' + "\n".join(figs)
                     + "\n" + _fruit_table(lines, dates_of[row]) + "</section>")
    steps = _table(["row", "date", "session", "step", "status", "frames", "fruits", "error", "log"],
                   [[_e(r.row), _e(r.date), _e(r.session), _e(r.step), _e(r.status), str(r.frames), str(r.fruits),
                     _e(r.error), f'<a href="{_e(rel(Path("logs") / r.row / (r.session + ".log")))}">log</a>']
                    for r in records], [r.status if not r.ok else "" for r in records])
    return ("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>" + _e(title) + "</title><style>" + CSS
            + "</style></head><body>\n<h1>" + _e(title) + "</h1>\n<p>Season table: <a href=\"season.csv\">season.csv"
            "</a>; steps: <a href=\"steps.csv\">steps.csv</a></p>\n"
            + _figure("growth_summary.png", "all rows") + "\n" + _table(head, body) + "\n" + "\n".join(parts)
            + "\n<h2>Steps</h2>\n" + steps + "\n</body></html>\n")
