"""Paper-style tables: one list of row dicts written as Markdown, LaTeX (booktabs) and CSV.

Every float is rounded to the decimals its column's measurement supports
(:data:`DECIMALS`, :func:`decimals_of`; docs/metrics.md, "Precision of the reports") in all
four formats (Markdown, LaTeX, CSV, tables.json), so that last-bit differences between CPUs
and library builds cannot change a committed table; metrics.json keeps full precision. Ints
are written as digits, ``-0.0`` as ``0.0``, missing values (None, NaN) as ``n/a`` in
Markdown/LaTeX and an empty CSV field. A 2-item list/tuple is an interval: ``[lo, hi]`` in
Markdown/LaTeX, two CSV columns ``<col>_lo, <col>_hi``.
"""

from __future__ import annotations

import csv
import io
import math
import numbers
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FieldevalError
from ..io import atomic_write_text, write_json

#: Zhou et al. 2021 Table 1 (mm), pooled d_u and d_l per experiment. E3's 0.95CI lower
#: bound reads "9" in the extracted text; the article's prose says -9 mm (the minus sign was
#: lost in extraction), and -9 is used here.
ZHOU_TABLE1: dict[str, dict[str, Any]] = {
    "E1": {"AE": 15, "ME": 18, "RMSE": 15, "ci80": [13, 17], "ci95": [12, 17]},
    "E2": {"AE": 14, "ME": 28, "RMSE": 15, "ci80": [10, 19], "ci95": [0, 25]},
    "E3": {"AE": 17, "ME": 35, "RMSE": 20, "ci80": [0, 28], "ci95": [-9, 29]},
}

TABLE1_COLUMNS = ["experiment", "plants", "shared_band_plants", "n", "AE", "ME", "RMSE",
                  "ci80_lo", "ci80_hi", "ci95_lo", "ci95_hi"]
COMPARISON_COLUMNS = ["experiment", "statistic", "paper_mm", "measured_mm", "difference_mm"]
_TABLE1_STATS = ["AE", "ME", "RMSE", "ci80_lo", "ci80_hi", "ci95_lo", "ci95_hi"]

#: Decimals a reported figure keeps, by column name (docs/metrics.md, "Precision of the
#: reports"); columns not named here go by their unit suffix (:data:`DECIMALS_BY_SUFFIX`).
DECIMALS: dict[str, int] = {
    **dict.fromkeys(_TABLE1_STATS, 1),                       # Zhou Table 1, mm
    **dict.fromkeys(["correct_rate", "correct_rate_ci95", "full_coverage_rate", "saving", "precision", "recall",
                     "f1", "map50", "map50_95", "mean_iou", "deposition_rate", "deposition_rate_std", "cv",
                     "cv_std"], 4),                          # fractions
    **dict.fromkeys(["ISE", "IAE", "ITSE", "ITAE"], 3),      # Nasir Tables 6-7, psi^2 s, psi s, ...
    "pwm": 1,                                                # Nasir's 0..255 duty scale
    "fps": 1,
}
#: Decimals by unit suffix: 0.1 mm, 1 ms, 1 mm, 0.1 mL, 1 mL/min, 0.01 psi, 0.01 %.
DECIMALS_BY_SUFFIX: dict[str, int] = {"_mm": 1, "_s": 3, "_m": 3, "_l": 4, "_lpm": 3, "_psi": 2, "_pct": 2}
_WHICH = {"pooled": "pooled_mm", "d_u": "d_u_mm", "d_l": "d_l_mm"}
_MISSING = "n/a"
_TEX_ESCAPES = {
    "\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
    "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
}
_TEX_RE = re.compile("|".join(re.escape(k) for k in _TEX_ESCAPES))


def tex_escape(text: str) -> str:
    """Escape LaTeX's special characters (``\\ & % $ # _ { } ~ ^``)."""
    return _TEX_RE.sub(lambda m: _TEX_ESCAPES[m.group(0)], text)


def _is_missing(v: Any) -> bool:
    return v is None or (isinstance(v, numbers.Real) and not isinstance(v, numbers.Integral) and math.isnan(float(v)))


def _is_interval(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and len(v) == 2


def decimals_of(column: str) -> int:
    """The decimals a float in ``column`` is reported with (:data:`DECIMALS`, else by its unit
    suffix); FieldevalError for a float column that declares neither (a new column must say
    what precision its measurement supports)."""
    if column in DECIMALS:
        return DECIMALS[column]
    for suffix, digits in DECIMALS_BY_SUFFIX.items():
        if column.endswith(suffix):
            return digits
    raise FieldevalError(f"table column {column!r} holds floats but declares no precision: name it in "
                         "fieldeval.report.tables.DECIMALS or give it a unit suffix of DECIMALS_BY_SUFFIX")


def _rounded(v: Any, column: str) -> Any:
    if _is_interval(v):
        return [_rounded(x, column) for x in v]
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real) or isinstance(v, numbers.Integral):
        return v
    f = float(v)
    if not math.isfinite(f):
        return f
    return round(f, decimals_of(column)) + 0.0          # + 0.0: -0.0 -> 0.0


def rounded_rows(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """``rows`` with every float rounded to its column's :func:`decimals_of` (intervals item by item)."""
    return [{k: _rounded(v, k) for k, v in r.items()} for r in rows]


def _fmt_scalar(v: Any, digits: int, csv_mode: bool) -> str:
    if _is_missing(v):
        return "" if csv_mode else _MISSING
    if isinstance(v, (bool, np.bool_)):
        return ("true" if v else "false") if csv_mode else ("yes" if v else "no")
    if isinstance(v, numbers.Integral):
        return str(int(v))
    if isinstance(v, numbers.Real):
        f = float(v)
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        if csv_mode:
            return repr(f)
        s = f"{f:.{digits}f}"
        return s[1:] if s.startswith("-") and float(s) == 0.0 else s
    return str(v)


def _fmt_cell(v: Any, digits: int) -> str:
    if _is_interval(v):
        return f"[{_fmt_scalar(v[0], digits, False)}, {_fmt_scalar(v[1], digits, False)}]"
    return _fmt_scalar(v, digits, False)


def _digits_if_float(v: Any, column: str) -> int:
    floats = v if _is_interval(v) else [v]
    is_float = any(isinstance(x, numbers.Real) and not isinstance(x, (numbers.Integral, np.bool_)) for x in floats)
    return decimals_of(column) if is_float else 0


def _cell_values(rows: Sequence[Mapping[str, Any]], columns: Sequence[str], stem: str) -> list[list[Any]]:
    out = []
    for i, row in enumerate(rows):
        missing = [c for c in columns if c not in row]
        if missing:
            raise FieldevalError(f"table {stem}: row {i} has no value for column(s) {', '.join(missing)}")
        out.append([row[c] for c in columns])
    return out


def _numeric_column(values: list[Any]) -> bool:
    present = [v for v in values if not _is_missing(v)]
    return bool(present) and all(
        _is_interval(v) or (isinstance(v, numbers.Real) and not isinstance(v, bool)) for v in present)


def _markdown(header: list[str], cells: list[list[str]], numeric: list[bool], caption: str) -> str:
    def line(items):
        return "| " + " | ".join(s.replace("|", r"\|") for s in items) + " |"
    rule = "|" + "|".join("---:" if n else ":---" for n in numeric) + "|"
    body = "\n".join(line(r) for r in cells)
    return f"**{caption}**\n\n{line(header)}\n{rule}\n" + (body + "\n" if body else "")


def _latex(header: list[str], cells: list[list[str]], numeric: list[bool], caption: str, stem: str) -> str:
    spec = "".join("r" if n else "l" for n in numeric)
    label = re.sub(r"[^A-Za-z0-9:_-]", "-", stem)
    rows = "".join("    " + " & ".join(tex_escape(s) for s in r) + r" \\" + "\n" for r in cells)
    return (
        "% generated by fieldeval (fieldeval.report.tables); needs \\usepackage{booktabs}\n"
        "\\begin{table}[htbp]\n"
        "  \\centering\n"
        f"  \\caption{{{tex_escape(caption)}}}\n"
        f"  \\label{{tab:{label}}}\n"
        f"  \\begin{{tabular}}{{{spec}}}\n"
        "    \\toprule\n"
        "    " + " & ".join(tex_escape(h) for h in header) + " \\\\\n"
        "    \\midrule\n"
        f"{rows}"
        "    \\bottomrule\n"
        "  \\end{tabular}\n"
        "\\end{table}\n"
    )


def _csv(columns: Sequence[str], values: list[list[Any]]) -> str:
    interval_cols = [any(_is_interval(r[j]) for r in values) for j in range(len(columns))]
    header: list[str] = []
    for c, iv in zip(columns, interval_cols):
        header += [f"{c}_lo", f"{c}_hi"] if iv else [c]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in values:
        out: list[str] = []
        for v, iv in zip(r, interval_cols):
            if iv:
                lo, hi = (v[0], v[1]) if _is_interval(v) else (None, None)
                out += [_fmt_scalar(lo, 0, True), _fmt_scalar(hi, 0, True)]
            else:
                out.append(_fmt_scalar(v, 0, True))
        w.writerow(out)
    return buf.getvalue()


def write_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str], out_dir: str | Path, stem: str, *,
                caption: str, headers: Mapping[str, str] | None = None) -> dict[str, Path]:
    """Write ``stem.md`` (GitHub Markdown), ``stem.tex`` (booktabs ``tabular`` in a ``table``
    with the caption, LaTeX-escaped) and ``stem.csv`` (plain, ``.`` decimal, no index) to
    ``out_dir``, each atomically, every float rounded to its column's :func:`decimals_of`.
    ``headers``: display names for md/tex (CSV keeps the column keys). Returns ``{"md":
    path, "tex": path, "csv": path}``.
    """
    if not columns:
        raise FieldevalError(f"table {stem}: no columns given")
    values = _cell_values(rounded_rows(rows), columns, stem)
    header = [str((headers or {}).get(c, c)) for c in columns]
    numeric = [_numeric_column([r[j] for r in values]) for j in range(len(columns))]
    cells = [[_fmt_cell(v, _digits_if_float(v, c)) for v, c in zip(r, columns)] for r in values]
    out = Path(out_dir)
    return {
        "md": atomic_write_text(out / f"{stem}.md", _markdown(header, cells, numeric, caption)),
        "tex": atomic_write_text(out / f"{stem}.tex", _latex(header, cells, numeric, caption, stem)),
        "csv": atomic_write_text(out / f"{stem}.csv", _csv(columns, values)),
    }


def _summary(metrics: Mapping[str, Any], experiment: str, key: str) -> Mapping[str, Any] | None:
    """``spray_deviation.<key>`` of one metrics.json; None when reported unavailable."""
    sd = metrics.get("spray_deviation")
    if not isinstance(sd, Mapping):
        raise FieldevalError(f"metrics of experiment {experiment}: no spray_deviation section")
    if sd.get("available") is False:
        return None
    s = sd.get(key)
    if not isinstance(s, Mapping):
        raise FieldevalError(f"metrics of experiment {experiment}: spray_deviation.{key} is missing")
    return s


def _interval(s: Mapping[str, Any] | None, key: str) -> tuple[Any, Any]:
    v = None if s is None else s.get(key)
    return (v[0], v[1]) if _is_interval(v) else (None, None)


def zhou_table1_rows(metrics_by_experiment: Mapping[str, Mapping[str, Any]], which: str) -> list[dict]:
    """Rows of Zhou 2021 Table 1 (``experiment, plants, shared_band_plants, n, AE, ME, RMSE,
    ci80_lo, ci80_hi, ci95_lo, ci95_hi``, mm) from one metrics.json per experiment, in the
    mapping's order: ``plants`` evaluated plants with a band of their own (the statistics'
    population; ``n`` counts their deviations), ``shared_band_plants`` evaluated plants that
    shared a band with a neighbour and are left out of the statistics. ``which``:
    ``"pooled"`` (d_u and d_l together, as the paper's table), ``"d_u"`` or ``"d_l"``."""
    if which not in _WHICH:
        raise FieldevalError(f"zhou_table1_rows: which must be one of {', '.join(_WHICH)}, got {which!r}")
    rows = []
    for exp, metrics in metrics_by_experiment.items():
        s = _summary(metrics, exp, _WHICH[which])
        c80, c95 = _interval(s, "ci80"), _interval(s, "ci95")
        get = (lambda k: None) if s is None else s.get
        sd = metrics.get("spray_deviation") or {}
        rows.append({"experiment": str(exp), "plants": sd.get("n_plants_own_band"),
                     "shared_band_plants": sd.get("n_plants_shared_band"),
                     "n": 0 if s is None else get("n"), "AE": get("AE"),
                     "ME": get("ME"), "RMSE": get("RMSE"), "ci80_lo": c80[0], "ci80_hi": c80[1],
                     "ci95_lo": c95[0], "ci95_hi": c95[1]})
    return rows


def zhou_table1_comparison(metrics_by_experiment: Mapping[str, Mapping[str, Any]], *, which: str = "pooled",
                           paper_names: Mapping[str, str] | None = None) -> list[dict]:
    """Paper versus measured, one row per (experiment, statistic): ``experiment, statistic,
    paper_mm, measured_mm, difference_mm`` (measured - paper). Experiments are matched to
    :data:`ZHOU_TABLE1` by name, or through ``paper_names`` (measured name -> paper name);
    experiments the paper does not have are left out."""
    rows = []
    for measured in zhou_table1_rows(metrics_by_experiment, which):
        name = measured["experiment"]
        paper_name = (paper_names or {}).get(name, name)
        if paper_name not in ZHOU_TABLE1:
            continue
        p = ZHOU_TABLE1[paper_name]
        paper = {"AE": p["AE"], "ME": p["ME"], "RMSE": p["RMSE"], "ci80_lo": p["ci80"][0], "ci80_hi": p["ci80"][1],
                 "ci95_lo": p["ci95"][0], "ci95_hi": p["ci95"][1]}
        for stat in _TABLE1_STATS:
            m = measured[stat]
            diff = None if _is_missing(m) else float(m) - float(paper[stat])
            rows.append({"experiment": name if paper_name == name else f"{name} ({paper_name})",
                         "statistic": stat, "paper_mm": paper[stat], "measured_mm": m, "difference_mm": diff})
    return rows


def _section(metrics: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    s = metrics.get(name)
    return s if isinstance(s, Mapping) and s.get("available") is not False else {}


def _not_evaluated(metrics: Mapping[str, Any]) -> int | None:
    """Surveyed targets the log could not judge (``coverage``): cut by the log's edges or damage."""
    cov = _section(metrics, "coverage")
    return None if not cov else int(cov["n_targets"]) - int(cov["n_evaluated"])


def run_summary_rows(metrics_by_experiment: Mapping[str, Mapping[str, Any]]) -> list[dict]:
    """One row per experiment: correct spray (Zhou: 525/530) over the evaluated targets
    (``n_not_evaluated`` more were surveyed but not covered by the log), full coverage, stray sprays,
    chemical saving (Zhou Fig 16, Nasir abstract) and detection P/R/F1 (Nasir Table 5);
    None where a section is missing or reported unavailable. Rates are fractions."""
    rows = []
    for exp, m in metrics_by_experiment.items():
        cs, ch, det = _section(m, "correct_spray"), _section(m, "chemical"), _section(m, "detection")
        rows.append({
            "experiment": str(exp), "n_targets": cs.get("n_targets"), "n_not_evaluated": _not_evaluated(m),
            "n_correct": cs.get("n_correct"),
            "correct_rate": cs.get("rate"), "correct_rate_ci95": cs.get("rate_ci95"),
            "full_coverage_rate": cs.get("full_coverage_rate"), "n_stray_sprays": cs.get("n_stray_sprays"),
            "saving": ch.get("saving"), "precision": det.get("precision"), "recall": det.get("recall"),
            "f1": det.get("f1"),
        })
    return rows


def write_tables_json(tables: Mapping[str, Sequence[Mapping[str, Any]]], path: str | Path) -> Path:
    """``tables.json``: ``{table name: [row objects]}`` as canonical JSON (sorted keys, NaN -> null),
    floats rounded as in the tables (:func:`rounded_rows`)."""
    return write_json(path, {str(k): rounded_rows(v) for k, v in tables.items()})
