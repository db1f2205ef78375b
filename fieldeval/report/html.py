"""``report.html``: one page a person opens (issue 24). Self-contained: no network, no
JavaScript; figures and frame crops are files in ``report_files/`` beside it, the band and
speed / pressure strips inline SVG (drawn here, as text: cheap).

Contents, in order: the run's summary line, data quality, Table 1 and the run summary (the
rows of :mod:`fieldeval.report.tables`, rounded as there), the figures, then one evidence card
per plant (the dicts of :func:`fieldeval.runs.evidence.plant_evidence`, with the decoded
decision frames). Every number of a card sits in an element with a ``data-key`` attribute
naming the table column it came from, so that a test can hold it against the tables.
"""

from __future__ import annotations

import html
import math
import numbers
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..io import atomic_write_bytes
from .tables import decimals_of, rounded_rows

FILES_DIR = "report_files"
#: frame crops are upscaled by this factor (320 x 240 frames are small on a screen)
CROP_SCALE = 2
CROP_PAD_PX = 24
JPEG_QUALITY = 85
SVG_W, LANE_H, SVG_PAD_L = 640, 18, 150

_CSS = """
body{font-family:sans-serif;margin:1.5em auto;max-width:1100px;padding:0 1em;color:#222}
h1{font-size:1.5em} h2{font-size:1.2em;margin-top:1.6em} h3{font-size:1.05em;margin:0 0 .4em}
table{border-collapse:collapse;font-size:.85em;margin:.4em 0} td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}
th{background:#f3f3f3;overflow-wrap:anywhere} td.t,th.t{text-align:left} .wrap{overflow-x:auto;max-width:100%}
.card{border:1px solid #bbb;border-radius:6px;padding:.8em;margin:1em 0;background:#fcfcfc}
.cause{font-weight:bold;color:#8a1c00} .why{color:#555;font-size:.9em}
.frames{display:flex;flex-wrap:wrap;gap:.6em} figure{margin:0} figcaption{font-size:.8em;color:#444;max-width:640px}
img{max-width:100%;height:auto} svg{max-width:100%;height:auto;display:block} .small{font-size:.8em;color:#555}
.cols{display:flex;flex-wrap:wrap;gap:1em} .cols>div{flex:1 1 320px;min-width:0}
.pair{display:flex;gap:.8em} .pair>div{flex:1 1 0;min-width:0}
"""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _fmt(v: Any, column: str) -> str:
    """A table cell as :mod:`.tables` prints it (its column's decimals, ``-`` when missing)."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, (list, tuple)) and len(v) == 2:
        return f"[{_fmt(v[0], column)}, {_fmt(v[1], column)}]"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, numbers.Integral):
        return str(int(v))
    if isinstance(v, numbers.Real):
        s = f"{float(v):.{decimals_of(column)}f}"
        return s[1:] if s.startswith("-") and float(s) == 0.0 else s
    return str(v)


def table_html(rows: Sequence[Mapping[str, Any]], columns: Sequence[str], caption: str = "") -> str:
    """Rows as an HTML table, rounded as :func:`.tables.rounded_rows`; each cell carries ``data-key``."""
    head = "".join(f'<th class="{"t" if c == "experiment" else ""}">{_e(c)}</th>' for c in columns)
    body = []
    for r in rounded_rows(rows):
        body.append("<tr>" + "".join(f'<td data-key="{_e(c)}" class="{"t" if c == "experiment" else ""}">'
                                     f'{_e(_fmt(r.get(c), c))}</td>' for c in columns) + "</tr>")
    cap = f"<caption class=\"small\">{_e(caption)}</caption>" if caption else ""
    return f'<div class="wrap"><table>{cap}<thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table></div>'


def kv_table(items: Sequence[tuple[str, str, Any, str]]) -> str:
    """A two-column table of ``(label, data-key, value, unit)``; floats as :func:`_fmt` (mm: 1 decimal)."""
    rows = "".join(f'<tr><th class="t">{_e(label)}</th><td data-key="{_e(key)}">{_e(_num(v, key))}</td>'
                   f'<td class="t">{_e(unit)}</td></tr>' for label, key, v, unit in items)
    return f"<table>{rows}</table>"


def _num(v: Any, key: str) -> str:
    if isinstance(v, str):
        return v
    digits = 1 if key.endswith(("_mm", "_ms")) else 3 if key.endswith(("_m", "_m_s", "_s")) else 2
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, (numbers.Integral, np.integer)) and not isinstance(v, bool):
        return str(int(v))
    return f"{float(v):.{digits}f}"


def frame_crop_jpeg(img: np.ndarray, frame: Mapping[str, Any], keys: Sequence[int], trigger_line_frac: float) -> bytes:
    """The frame with every detection (grey), the detections of the band's registered plants
    (orange, labelled with their key), their merged box (union, dashed yellow), the surveyed
    boxes (green, where recorded) and the trigger line (red), cropped to the boxes that matter
    (full height, so the trigger line shows) and upscaled by :data:`CROP_SCALE`."""
    h, w = img.shape[:2]
    sx, sy = w / max(1, frame["width_px"]), h / max(1, frame["height_px"])
    s = CROP_SCALE
    out = cv2.resize(img, (w * s, h * s), interpolation=cv2.INTER_NEAREST)

    def box(r, colour, thick):
        p0 = (int(round((r.x_min_px + 0.5) * sx * s)), int(round((r.y_min_px + 0.5) * sy * s)))
        p1 = (int(round((r.x_max_px + 0.5) * sx * s)), int(round((r.y_max_px + 0.5) * sy * s)))
        cv2.rectangle(out, p0, p1, colour, thick)
        return p0, p1

    gt = frame.get("gt_boxes")
    for r in ([] if gt is None else gt.itertuples()):
        box(r, (60, 200, 60), 1)
    dets = frame["detections"]
    for r in dets.itertuples():
        if r.plant_key < 0:
            box(r, (160, 160, 160), 1)
    mine = dets[dets["plant_key"].isin(list(keys))]
    for r in mine.itertuples():
        p0, _ = box(r, (0, 140, 255), 2)
        cv2.putText(out, str(int(r.plant_key)), (p0[0] + 2, max(12, p0[1] + 14)), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (0, 140, 255), 1, cv2.LINE_AA)
    y_line = int(round(trigger_line_frac * h * s))
    cv2.line(out, (0, y_line), (w * s - 1, y_line), (0, 0, 255), 1)
    if len(mine):
        x0, y0 = mine["x_min_px"].min(), mine["y_min_px"].min()
        x1, y1 = mine["x_max_px"].max(), mine["y_max_px"].max()
        _dashed_rect(out, (int((x0 + .5) * sx * s) - 3, int((y0 + .5) * sy * s) - 3),
                     (int((x1 + .5) * sx * s) + 3, int((y1 + .5) * sy * s) + 3), (0, 230, 255))
        c0 = max(0, int((x0 * sx - CROP_PAD_PX) * s))
        c1 = min(w * s, int((x1 * sx + CROP_PAD_PX) * s))
        if c1 - c0 < 200 * s // 2:
            mid = (c0 + c1) // 2
            c0, c1 = max(0, mid - 50 * s), min(w * s, mid + 50 * s)
        out = out[:, c0:c1]
    ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return buf.tobytes()


def _dashed_rect(img: np.ndarray, p0: tuple[int, int], p1: tuple[int, int], colour, dash: int = 6) -> None:
    (x0, y0), (x1, y1) = p0, p1
    for x in range(x0, x1, 2 * dash):
        cv2.line(img, (x, y0), (min(x + dash, x1), y0), colour, 1)
        cv2.line(img, (x, y1), (min(x + dash, x1), y1), colour, 1)
    for y in range(y0, y1, 2 * dash):
        cv2.line(img, (x0, y), (x0, min(y + dash, y1)), colour, 1)
        cv2.line(img, (x1, y), (x1, min(y + dash, y1)), colour, 1)


def _ticks(lo: float, hi: float, n: int = 6) -> list[float]:
    step = 10 ** math.floor(math.log10(max(hi - lo, 1e-9) / n))
    step *= next(m for m in (1, 2, 5, 10) if (hi - lo) / (step * m) <= n)
    return [k * step for k in range(math.ceil(lo / step), math.floor(hi / step) + 1)]


def svg_lanes(lanes: Sequence[tuple[str, Sequence[tuple[float, float, str, str]]]], lo: float, hi: float,
              axis: str, marks: Sequence[tuple[float, str, str]] = ()) -> str:
    """Horizontal lanes of intervals: ``lanes = [(label, [(start, end, colour, tooltip), ...])]``
    over [lo, hi] (axis label ``axis``); ``marks`` vertical lines ``(x, colour, tooltip)``."""
    width = SVG_W - SVG_PAD_L - 10
    h = LANE_H * len(lanes) + 30

    def px(v: float) -> float:
        return SVG_PAD_L + (min(max(v, lo), hi) - lo) / (hi - lo) * width

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{SVG_W}" height="{h}" viewBox="0 0 {SVG_W} {h}" '
             f'role="img" font-size="11" font-family="sans-serif">']
    for i, (label, items) in enumerate(lanes):
        y = 4 + i * LANE_H
        parts.append(f'<text x="{SVG_PAD_L - 6}" y="{y + 12}" text-anchor="end">{_e(label)}</text>')
        parts.append(f'<line x1="{SVG_PAD_L}" x2="{SVG_PAD_L + width}" y1="{y + LANE_H - 2}" y2="{y + LANE_H - 2}" stroke="#eee"/>')
        for a, b, colour, tip in items:
            parts.append(f'<rect x="{px(a):.1f}" y="{y + 2}" width="{max(1.0, px(b) - px(a)):.1f}" height="{LANE_H - 6}" '
                         f'fill="{colour}" fill-opacity="0.75"><title>{_e(tip)}</title></rect>')
    parts.append(_marks_and_axis(marks, px, lo, hi, 4 + len(lanes) * LANE_H, axis, tick_lines=True))
    return "".join(parts)


def _marks_and_axis(marks: Sequence[tuple[float, str, str]], px, lo: float, hi: float, y_axis: float, axis: str,
                    tick_lines: bool) -> str:
    """The dashed vertical marks (with their tooltips), the ticks of [lo, hi] and the axis label, closing the svg."""
    parts = [f'<line x1="{px(x):.1f}" x2="{px(x):.1f}" y1="2" y2="{y_axis}" stroke="{colour}" stroke-dasharray="3,2">'
             f'<title>{_e(tip)}</title></line>' for x, colour, tip in marks]
    for tk in _ticks(lo, hi):
        if tick_lines:
            parts.append(f'<line x1="{px(tk):.1f}" x2="{px(tk):.1f}" y1="{y_axis}" y2="{y_axis + 4}" stroke="#333"/>')
        parts.append(f'<text x="{px(tk):.1f}" y="{y_axis + 14}" text-anchor="middle">{tk:g}</text>')
    parts.append(f'<text x="{SVG_PAD_L - 6}" y="{y_axis + 14}" text-anchor="end">{_e(axis)}</text></svg>')
    return "".join(parts)


def svg_series(series: Sequence[tuple[str, np.ndarray, np.ndarray, str]], lo: float, hi: float, axis: str,
               marks: Sequence[tuple[float, str, str]] = (), height: int = 70) -> str:
    """Line strips, one per ``(label with unit, x, y, colour)``, each scaled to its own range
    (printed at its left), over the x range [lo, hi]."""
    width = SVG_W - SVG_PAD_L - 10
    h = height * len(series) + 24

    def px(v):
        return SVG_PAD_L + (np.clip(v, lo, hi) - lo) / (hi - lo) * width

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{SVG_W}" height="{h}" viewBox="0 0 {SVG_W} {h}" '
             f'role="img" font-size="11" font-family="sans-serif">']
    for i, (label, x, y, colour) in enumerate(series):
        top = 4 + i * height
        k = np.isfinite(y) & (x >= lo) & (x <= hi)
        parts.append(f'<text x="{SVG_PAD_L - 6}" y="{top + 12}" text-anchor="end">{_e(label)}</text>')
        if not k.any():
            continue
        y0, y1 = float(np.min(y[k])), float(np.max(y[k]))
        span = (y1 - y0) or 1.0
        py = top + height - 8 - (y[k] - y0) / span * (height - 16)
        pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(px(x[k]), py))
        parts.append(f'<text x="{SVG_PAD_L - 6}" y="{top + 26}" text-anchor="end" fill="#666">{y0:.3g} to {y1:.3g}</text>'
                     f'<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="1.2"/>')
    parts.append(_marks_and_axis(marks, px, lo, hi, 4 + len(series) * height, axis, tick_lines=False))
    return "".join(parts)


def write_page(path: str | Path, title: str, sections: Sequence[str]) -> Path:
    """The page: ``sections`` (HTML fragments) under a title, with the inline style sheet."""
    doc = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
           "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
           f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>"
           f"<h1>{_e(title)}</h1>{''.join(sections)}</body></html>\n")
    return atomic_write_bytes(Path(path), doc.encode("utf-8"))


def rows_table(df, cols: Sequence[tuple[str, str]]) -> str:
    """A DataFrame's columns ``[(column, header)]`` as a small table, each cell with ``data-key``."""
    if df is None or not len(df):
        return '<p class="small">none</p>'
    head = "".join(f"<th>{_e(h)}</th>" for _, h in cols)
    values = {c: df[c].tolist() for c, _ in cols}     # per column: an int column stays int
    body = "".join("<tr>" + "".join(f'<td data-key="{_e(c)}">{_e(_num(values[c][i], c))}</td>' for c, _ in cols) + "</tr>"
                   for i in range(len(df)))
    return f'<div class="wrap"><table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>'


def _ground_svg(ev: Mapping[str, Any]) -> str:
    p = ev["plant"]
    lo, hi = p["y_min_m"] - 0.3, p["y_max_m"] + 0.3
    for _, b in ev["bands"].iterrows():
        lo, hi = min(lo, b["y_start_m"] - 0.05), max(hi, b["y_end_m"] + 0.05)
    lanes = [("surveyed plant", [(p["y_min_m"], p["y_max_m"], "#2a9d2a", f"plant {ev['plant_id']}")])]
    for _, r in ev["tracks"].iterrows():
        lanes.append((f"registered {int(r['plant_key'])}", [(r["y_near_field_m"], r["y_far_field_m"], "#e07000",
                                                             f"registered plant {int(r['plant_key'])}, field frame")]))
    lanes.append(("replayed band", [(b["y_start_m"], b["y_end_m"], "#1f5fbf", "footprint.bands") for _, b in ev["bands"].iterrows()]))
    for name, df, colour in (("recorded band", ev.get("recorded"), "#7a3fbf"), ("surveyed stain", ev.get("stains"), "#555")):
        if df is not None:
            lanes.append((name, [(r["y_start_m"], r["y_end_m"], colour, name) for _, r in df.iterrows()]))
    return svg_lanes(lanes, lo, hi, "along track y (m)")


def _time_svgs(ev: Mapping[str, Any], t0_ns: int) -> str:
    def s(ns):
        return (float(ns) - t0_ns) * 1e-9
    c, lanes = ev["commands"], []
    if not len(c) and ev["t_decision_ns"] is None:
        return ""
    for _, r in c.iterrows():
        lanes.append((f"command {int(r['plant_key'])}", [(s(r["t_open_ns"]), s(r["t_close_ns"]), "#e07000", "schedule.commands")]))
    lanes.append(("valve (replayed)", [(s(r["t_on_ns"]), s(r["t_off_ns"]), "#1f5fbf", "actuate.events")
                                       for _, r in ev["events"].iterrows()]))
    rec = ev.get("recorded")
    if rec is not None and "t_open_ns" in rec:
        lanes.append(("recorded command", [(s(r["t_open_ns"]), s(r["t_close_ns"]), "#7a3fbf", "read.recorded_intervals")
                                           for _, r in rec.iterrows()]))
    marks = [(s(r["trigger_stamp_ns"]), "#c00", f"decision of registered plant {int(r['plant_key'])}")
             for _, r in ev["tracks"].iterrows()]
    allx = [a for _, items in lanes for a, b, *_ in items] + [b for _, items in lanes for a, b, *_ in items] + [m[0] for m in marks]
    lo, hi = (min(allx) - 0.15, max(allx) + 0.15) if allx else (s(ev["t_decision_ns"]) - 0.5, s(ev["t_decision_ns"]) + 0.5)
    out = svg_lanes(lanes, lo, hi, "time (s)", marks)
    series = []
    for key, label, col, scale, colour in (("speed_true", "true speed m/s", "speed_m_s", 1.0, "#2a9d2a"),
                                           ("speed_travel", "encoder speed m/s", "speed_m_s", 1.0, "#e07000"),
                                           ("pressure", "pressure kPa", "pressure_pa", 1e-3, "#1f5fbf")):
        df = ev.get(key)
        if df is not None and len(df):
            series.append((label, (df["t_ns"].to_numpy(np.float64) - t0_ns) * 1e-9, df[col].to_numpy(float) * scale, colour))
    return out + (svg_series(series, lo, hi, "time (s)", marks) if series else "")


def _latencies(ev: Mapping[str, Any]):
    import pandas as pd

    rows = []
    c = ev["commands"]
    for _, b in ev["bands"].iterrows():
        k = c[c["band_t_on_ns"] == b["t_on_ns"]]
        if len(k):
            rows.append({"what": "replayed", "open_latency_ms": (b["t_on_ns"] - k["interval_open_ns"].iloc[0]) * 1e-6,
                         "close_latency_ms": (b["t_off_ns"] - k["interval_close_ns"].iloc[0]) * 1e-6,
                         "planned_s": (k["interval_close_ns"].iloc[0] - k["interval_open_ns"].iloc[0]) * 1e-9,
                         "open_s": (b["t_off_ns"] - b["t_on_ns"]) * 1e-9})
    rec = ev.get("recorded")
    if rec is not None and "t_open_ns" in rec:
        for _, r in rec.iterrows():
            rows.append({"what": "recorded", "open_latency_ms": (r["t_on_ns"] - r["t_open_ns"]) * 1e-6,
                         "close_latency_ms": (r["t_off_ns"] - r["t_close_ns"]) * 1e-6,
                         "planned_s": (r["t_close_ns"] - r["t_open_ns"]) * 1e-9, "open_s": (r["t_off_ns"] - r["t_on_ns"]) * 1e-9})
    return pd.DataFrame(rows)


def _match_summary(ev: Mapping[str, Any]):
    import pandas as pd

    d, rows = ev["detections"], []
    for key, g in d.groupby("plant_key"):
        rows.append({"plant_key": int(key), "n_detections": len(g),
                     "frames": f"{int(g['frame_index'].min())}-{int(g['frame_index'].max())}",
                     "n_this_plant_iou50": int(((g["best_plant"] == ev["plant_id"]) & (g["best_iou"] >= 0.5)).sum()),
                     "n_no_surveyed_plant": int((g["best_iou"] < ev["no_match_iou"]).sum()) if ev["has_gt_boxes"] else "-",
                     "max_iou": float(g["best_iou"].max()) if ev["has_gt_boxes"] else float("nan")})
    return pd.DataFrame(rows)


_COMMAND_COLS = [("plant_key", "plant"), ("t_open_s", "open s"), ("t_close_s", "close s")]
_TRACK_COLS = [("plant_key", "plant"), ("n_observations", "obs"), ("trigger_frame", "decision frame"),
               ("y_near_field_m", "near y m"), ("y_far_field_m", "far y m")]
_MATCH_COLS = [("plant_key", "plant"), ("n_detections", "dets"), ("frames", "frames"),
               ("n_this_plant_iou50", "this plant IoU>=0.5"), ("n_no_surveyed_plant", "no surveyed plant"), ("max_iou", "max IoU")]
_LATENCY_COLS = [("what", ""), ("open_latency_ms", "open ms"), ("close_latency_ms", "close ms"), ("planned_s", "planned s"),
                 ("open_s", "open s")]


def card_html(ev: Mapping[str, Any], frame_files: Sequence[tuple[str, str]], t0_ns: int) -> str:
    """One evidence card (module docstring); ``frame_files``: ``[(src relative to the page, caption)]``."""
    p, d = ev["plant"], ev["dev"]
    head = ev["causes"][0]
    causes = "".join(f"<li>{_e(c['text'])}" + (f' <span class="small">(evidence: {_e(c["evidence"])})</span>' if c["evidence"] else "")
                     + "</li>" for c in ev["causes"])
    figs = "".join(f'<figure><img src="{_e(src)}" alt="frame: {_e(cap)}"><figcaption>{_e(cap)}</figcaption></figure>'
                   for src, cap in frame_files) or '<p class="small">no decision frame (no registered plant)</p>'
    numbers = kv_table([("d_l (band start)", "d_l_mm", d["d_l_mm"], "mm"), ("d_u (band end)", "d_u_mm", d["d_u_mm"], "mm"),
                        ("band start y", "y_start_m", d["y_start_m"], "m"), ("band end y", "y_end_m", d["y_end_m"], "m"),
                        ("plant y_min", "y_min_m", p["y_min_m"], "m"), ("plant y_max", "y_max_m", p["y_max_m"], "m"),
                        ("plants served by its band", "n_plants_in_group", int(d["n_plants_in_group"]), ""),
                        ("sprayed", "sprayed", "yes" if d["sprayed"] else "no", ""),
                        ("full coverage", "full_coverage", "yes" if d["full_coverage"] else "no", ""),
                        ("true speed at decision", "true_speed_m_s", ev["true_speed_m_s"], "m/s"),
                        ("schedule's speed at decision", "trigger_speed_m_s",
                         None if ev["decision"] is None else ev["decision"]["trigger_speed_m_s"], "m/s")])
    cmds = ev["commands"].assign(t_open_s=lambda c: (c["t_open_ns"] - t0_ns) * 1e-9,
                                 t_close_s=lambda c: (c["t_close_ns"] - t0_ns) * 1e-9)
    tracks = ev["tracks"]
    return (f'<section class="card" id="plant-{ev["plant_id"]}" data-plant="{ev["plant_id"]}">'
            f'<h3>Plant {ev["plant_id"]} (row {int(p["row"])}, y {p["y_min_m"]:.3f}-{p["y_max_m"]:.3f} m): '
            f'd_l {_num(d["d_l_mm"], "d_l_mm")} mm, d_u {_num(d["d_u_mm"], "d_u_mm")} mm</h3>'
            f'<p class="why">selected: {_e(", ".join(ev["why"]))}</p>'
            f'<p class="cause" data-rule="{_e(head["rule"])}">{_e(head["text"])}</p><ul class="small">{causes}</ul>'
            f'<div class="frames">{figs}</div>'
            f'<p class="small">Frames: grey = detections of other plants, orange = detections of the registered plants '
            f'this band served (their key), dashed yellow = their merged box, green = surveyed boxes, red = trigger line.</p>'
            f'<h4>On the ground (field frame, nozzle {ev["nozzle"]})</h4>{_ground_svg(ev)}'
            f'<h4>In time (s since the log start), with speed and pressure</h4>{_time_svgs(ev, t0_ns)}'
            f'<div class="cols"><div><h4>Numbers</h4>{numbers}</div>'
            f'<div><h4>Commands of its band</h4>{rows_table(cmds, _COMMAND_COLS)}'
            f'<h4>Registered plants (field frame)</h4>{rows_table(tracks, _TRACK_COLS)}'
            f'<h4>Detection matches (IoU with surveyed boxes)</h4>{rows_table(_match_summary(ev), _MATCH_COLS)}'
            f'<h4>Valve latencies</h4>{rows_table(_latencies(ev), _LATENCY_COLS)}'
            f'</div></div></section>')
