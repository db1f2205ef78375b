"""``report.html`` of runs (issue 24): the page of :mod:`fieldeval.report.html` filled from run
folders: summary line, data quality, tables, figures, and the evidence cards of
:mod:`fieldeval.runs.evidence` with their decision frames (read from the log, one pass, no
replay). Used by ``fieldeval run`` (``OUT/report.html``) and ``fieldeval report`` (``DIR/report.html``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ..errors import FieldevalError
from ..io import atomic_write_bytes
from .evidence import load_run_tables, plant_evidence, read_frames, select_plants
from .registry import flatten_metrics

#: what a card costs is measured and kept here (seconds per card of the last page written)
LAST_TIMINGS: dict[str, float] = {}
HASH_LIMIT_BYTES = 512 * 1024 * 1024


def data_quality_html(metrics: Mapping[str, Any]) -> str:
    """What was dropped, skipped, salvaged (``data_quality``) and what the log could not judge (``coverage``)."""
    import pandas as pd

    from ..report.html import kv_table, rows_table

    dq = dict(metrics.get("data_quality") or {})
    topics = dq.pop("topics", {}) or {}
    flat = flatten_metrics(dq)
    cov = metrics.get("coverage") or {}
    items = [(k, k, v if not isinstance(v, bool) else ("yes" if v else "no"), "") for k, v in sorted(flat.items())
             if not isinstance(v, (list, dict))]
    items += [(f"coverage.{k}", f"coverage.{k}", v, "") for k, v in sorted(flatten_metrics(cov).items())
              if isinstance(v, (int, float)) and not isinstance(v, bool)]
    rows = pd.DataFrame([{"topic": t, "count": s.get("count"), "rate_hz": s.get("rate_hz"), "gaps": s.get("gaps"),
                          "longest_gap_s": s.get("longest_gap_s")} for t, s in sorted(topics.items())])
    cols = [("topic", "topic"), ("count", "messages"), ("rate_hz", "rate Hz"), ("gaps", "gaps"), ("longest_gap_s", "longest gap s")]
    return ("<h2>Data quality</h2>" + kv_table(items)
            + ("<h4>Topics of the log</h4>" + rows_table(rows, cols) if len(rows) else ""))


def find_log(rt) -> Path | None:
    """The run's log: manifest.json ``log.path`` as given, else relative to a folder above the
    run folder (a run made elsewhere); a regular file must match the recorded sha256 (up to
    :data:`HASH_LIMIT_BYTES`; a bag folder is taken as found)."""
    import hashlib

    given = rt.log_path()
    cands = [given] if given.is_absolute() else [given, *(a / given for a in rt.run_dir.resolve().parents)]
    want = (rt.manifest.get("log") or {}).get("sha256")
    for c in cands:
        if c.is_dir():
            return c
        if c.is_file():
            if not want or c.stat().st_size > HASH_LIMIT_BYTES:
                return c
            h = hashlib.sha256()
            with c.open("rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            if h.hexdigest() == want:
                return c
    return None


def _log_frames(rt, evs: Sequence[Mapping[str, Any]]) -> tuple[dict[int, Any], str | None]:
    wanted = sorted({f["frame_index"] for ev in evs for f in ev["frames"]})
    if not wanted:
        return {}, None
    try:
        path = find_log(rt)
        if path is None:
            return {}, f"log {rt.log_path()} not found (from {Path.cwd()} or above {rt.run_dir}): cards show no frames"
        damaged = bool(((rt.metrics.get("data_quality") or {}).get("damage") or {}).get("damaged"))
        return read_frames(path, wanted, salvage=damaged), None
    except FieldevalError as exc:
        return {}, f"decision frames not read: {exc}"


def cards_html(run_dir: Path, out_dir: Path, prefix: str) -> tuple[str, int]:
    """The evidence cards of one run folder, frame crops into ``out_dir/report_files/``; (html, n cards)."""
    rt = load_run_tables(run_dir)
    t = rt.t
    sel = select_plants(t["evaluate.plant_deviations"], t["footprint.bands"], t["read.gt_plants"])
    cards, problem = plant_cards(rt, sel, out_dir, prefix)
    return (f'<p class="small">{_esc(problem)}</p>' if problem else "") + "".join(cards.values()), len(cards)


def plant_cards(rt, sel: Sequence[tuple[int, Sequence[str]]], out_dir: Path, prefix: str) -> tuple[dict[int, str], str | None]:
    """``{plant_id: card html}`` for ``sel`` = ``[(plant_id, why)]``, and why frames are missing (or None)."""
    from ..report.html import FILES_DIR, card_html, frame_crop_jpeg

    t = rt.t
    evs = [plant_evidence(rt, pid, why) for pid, why in sel]
    frames, problem = _log_frames(rt, evs)
    span = (rt.metrics.get("data_quality") or {}).get("pose_span_ns") or [int(t["detect.frames"]["stamp_ns"].min())]
    t0 = int(span[0])
    out = {}
    for ev in evs:
        keys = ev["tracks"]["plant_key"].astype(int).tolist()
        files = []
        for fr in ev["frames"]:
            img = frames.get(fr["frame_index"])
            if img is None:
                continue
            name = f"{FILES_DIR}/{prefix}plant{ev['plant_id']:03d}_frame{fr['frame_index']:05d}.jpg"
            atomic_write_bytes(out_dir / name, frame_crop_jpeg(img, fr, keys, ev["trigger_line_frac"]))
            files.append((name, f"frame {fr['frame_index']} (t = {(fr['stamp_ns'] - t0) * 1e-9:.3f} s): {fr['label']}"))
        out[ev["plant_id"]] = card_html(ev, files, t0)
    return out, problem


def changed_plants(a, b, n: int = 10) -> list[tuple[int, list[str]]]:
    """The plants of two runs of one log whose deviation changed most, ``max(|d_u B - d_u A|,
    |d_l B - d_l A|)`` over the plants evaluated in both, and every plant sprayed in one run only."""
    da = a.t["evaluate.plant_deviations"].set_index("plant_id")
    db = b.t["evaluate.plant_deviations"].set_index("plant_id")
    both = da.index[da["evaluated"].astype(bool)].intersection(db.index[db["evaluated"].astype(bool)])
    ch = ((db.loc[both, ["d_u_mm", "d_l_mm"]] - da.loc[both, ["d_u_mm", "d_l_mm"]]).abs().max(axis=1)).dropna()
    out: dict[int, list[str]] = {}
    for pid, v in ch.sort_values(ascending=False, kind="stable").head(n).items():
        out.setdefault(int(pid), []).append(f"deviation changed by {v:.1f} mm")
    flip = [p for p in both if bool(da.loc[p, "sprayed"]) != bool(db.loc[p, "sprayed"])]
    for pid in flip:
        out.setdefault(int(pid), []).append("sprayed in one run only")
    return list(out.items())


def write_compare_html(path: str | Path, a: tuple[str, Path, Mapping[str, Any]], b: tuple[str, Path, Mapping[str, Any]],
                       rows: Sequence[Mapping[str, Any]], *, summary: Callable[[str, Mapping[str, Any]], str] | None = None,
                       n: int = 10) -> Path:
    """``fieldeval compare A B --html FILE``: both summary lines, the metric rows (A, B, B - A),
    and for the plants whose deviation changed most, A's and B's cards side by side (frame
    crops in ``report_files/`` beside FILE). Both runs must have replayed the same log."""
    from ..report.html import write_page

    path = Path(path)
    ra, rb = load_run_tables(a[1]), load_run_tables(b[1])
    sha = [((r.manifest.get("log") or {}).get("sha256")) for r in (ra, rb)]
    if sha[0] != sha[1]:
        raise FieldevalError(f"--html {path}: A and B replayed different logs ({a[1]}, {b[1]}): the page pairs "
                             "each plant's cards, which needs one log")
    sel = changed_plants(ra, rb, n)
    ca, pa = plant_cards(ra, sel, path.parent, "A_")
    cb, pb = plant_cards(rb, [(p, w) for p, w in sel], path.parent, "B_")
    sections = [f'<p class="summary">A = <code>{_esc(summary(a[0], a[2]) if summary else a[0])}</code><br>'
                f'B = <code>{_esc(summary(b[0], b[2]) if summary else b[0])}</code></p>']
    sections += [f'<p class="small">{_esc(x)}</p>' for x in (pa, pb) if x]
    body = "".join(f'<tr><td class="t">{_esc(r["metric"])}</td>' + "".join(
        f"<td>{'-' if r[k] is None else f'{r[k]:.6g}'}</td>" for k in ("a", "b", "diff")) + "</tr>" for r in rows)
    sections.append('<h2>Metrics</h2><div class="wrap"><table><thead><tr><th class="t">metric</th><th>A</th><th>B</th>'
                    f"<th>B - A</th></tr></thead><tbody>{body}</tbody></table></div>")
    sections.append("<h2>Plants that changed most (A left, B right)</h2>" + "".join(
        f'<div class="pair" id="pair-{pid}"><div>{ca[pid]}</div><div>{cb[pid]}</div></div>' for pid, _ in sel))
    return write_page(path, f"fieldeval compare: {a[0]} vs {b[0]}", sections)


def write_html(out_dir: str | Path, runs: Sequence[tuple[str, Path, Mapping[str, Any]]],
               tables: Mapping[str, tuple[Sequence[Mapping[str, Any]], Sequence[str], str]],
               figures: Sequence[tuple[str, str]], *, summary: Callable[[str, Mapping[str, Any]], str] | None = None,
               title: str = "fieldeval run report") -> Path:
    """``out_dir/report.html``: ``runs`` = ``[(label, run folder, metrics)]``; ``tables`` =
    ``{title: (rows, columns, caption)}``; ``figures`` = ``[(src relative to out_dir, caption)]``."""
    from ..report.html import table_html, write_page

    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    sections = []
    for label, _, m in runs:
        line = summary(label, m) if summary else label
        sections.append(f'<p class="summary"><code>{_esc(line)}</code></p>')
    if len(runs) == 1:
        sections.append(data_quality_html(runs[0][2]))
    for name, (rows, cols, cap) in tables.items():
        sections.append(f"<h2>{_esc(name)}</h2>" + table_html(rows, cols, cap))
    if figures:
        sections.append("<h2>Figures</h2>" + "".join(f'<figure><img src="{_esc(src)}" alt="{_esc(cap)}">'
                                                     f"<figcaption>{_esc(cap)}</figcaption></figure>" for src, cap in figures))
    n_cards, t_cards = 0, time.perf_counter()
    for i, (label, run_dir, m) in enumerate(runs):
        if len(runs) > 1:
            sections.append(data_quality_html(m).replace("<h2>Data quality</h2>", f"<h2>Data quality: {_esc(label)}</h2>"))
        body, n = cards_html(Path(run_dir), out_dir, f"run{i:02d}_" if len(runs) > 1 else "")
        sections.append(f"<h2>Evidence cards{': ' + _esc(label) if len(runs) > 1 else ''}</h2>"
                        "<p class=\"small\">The worst plants by |d_u| or |d_l|, every plant missed, sharing a band, or "
                        "nearest a stray band; the first line of a card is the first rule that fired "
                        "(fieldeval/runs/evidence.py; docs/compare.md).</p>" + body)
        n_cards += n
    LAST_TIMINGS.update(cards=n_cards, cards_s=time.perf_counter() - t_cards, total_s=time.perf_counter() - t_start)
    return write_page(out_dir / "report.html", title, sections)


def _esc(x: Any) -> str:
    import html

    return html.escape(str(x), quote=True)


def write_run_html(run_dir: str | Path, *, summary: Callable[[str, Mapping[str, Any]], str] | None = None) -> Path:
    """``run_dir/report.html`` of one run folder (``fieldeval run``), its figures in ``report_files/``."""
    from ..report.html import FILES_DIR
    from ..report.tables import TABLE1_COLUMNS, run_summary_rows, zhou_table1_rows
    from .compare import own_band_deviations
    from .report import SUMMARY_COLUMNS, write_figures

    run_dir = Path(run_dir)
    rt = load_run_tables(run_dir)
    label = (rt.metrics.get("log") or {}).get("file") or run_dir.name
    mm = {label: rt.metrics}
    cap1 = "Spray deviation (mm) of the evaluated plants with a band of their own."
    tables = {"Table 1 (Zhou et al. 2021), d_u and d_l pooled": (zhou_table1_rows(mm, "pooled"), TABLE1_COLUMNS, cap1),
              "Run summary": (run_summary_rows(mm), SUMMARY_COLUMNS, "Rates are fractions (docs/metrics.md).")}
    dev = own_band_deviations(run_dir)
    figs, t0 = [], time.perf_counter()
    if dev is not None and len(dev):
        written = write_figures({label: dev}, run_dir / FILES_DIR)
        figs = [(f"{FILES_DIR}/{p.name}", p.stem.replace("_", " ")) for p in written]
    t_figures = time.perf_counter() - t0
    page = write_html(run_dir, [(label, run_dir, rt.metrics)], tables, figs, summary=summary)
    LAST_TIMINGS.update(figures_s=t_figures, total_s=time.perf_counter() - t0)
    return page
