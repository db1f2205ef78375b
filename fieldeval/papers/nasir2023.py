"""Nasir et al. 2023: the tobacco log's run summary, Table 5 (detectors), and Tables 4, 6, 7
and Fig 12 from the boom hydraulics under the cascaded controller with and without the
feed-forward (Eq 8-11)."""

from __future__ import annotations

from pathlib import Path

from ..hydraulics.experiments import (
    DT_S,
    P_REF_PA,
    TABLE4_COLUMNS,
    TABLE6_COLUMNS,
    TABLE7_COLUMNS,
    TABLE67_CLOSED,
    fig12_experiment,
    table4_rows,
    table6_rows,
    table7_rows,
)
from ..io import atomic_write_bytes
from ..report.tables import write_table, write_tables_json
from ..units import NS, PA_PER_PSI
from .common import SUMMARY_COLUMNS, SUMMARY_NOTE, logs_for, run_all, say, summary_rows


def build(out_dir: Path, logs: list[str] | None, runs_dir: Path, progress: bool,
              timings: bool = False) -> list[Path]:
    """The tobacco log's run summary, and Tables 4, 6, 7 and Fig 12 from the boom hydraulics
    under the cascaded controller with and without the feed-forward (Eq 8-11)."""
    chosen = logs_for("nasir2023", logs)
    runs = run_all(chosen, runs_dir, progress)
    metrics = {name: run.metrics for name, run in runs.items()}
    tables = {"summary": summary_rows("nasir2023", metrics)}
    which = ("the tobacco sample log (nasir2023_tobacco.mcap)" if not logs
             else "the log(s) " + ", ".join(p.name for p in chosen.values()))
    written = list(write_table(tables["summary"], SUMMARY_COLUMNS, out_dir, "summary",
                               caption=f"Targeted spraying of {which}: correct spray, coverage, saving versus "
                                       f"uniform spray, detection. {SUMMARY_NOTE}").values())
    say(progress, "boom hydraulics (Nasir Tables 4, 6, 7 and Fig 12) ...")
    written += write_hydraulics_tables(out_dir)  # tables 4, 6, 7, fig 12 (and a tables.json we replace)
    tables.update(hydraulics_tables())
    from .nasir2023_table5 import write_table5

    say(progress, f"detectors on the frames of {len(chosen)} log(s) (Nasir Table 5"
                   + (", with frames/s)" if timings else ")") + " ...")
    tables["table5"], files = write_table5(chosen, out_dir, timings=timings)  # Table 5 (+ table5_fps)
    written += files
    written.append(write_tables_json(tables, out_dir / "tables.json"))
    return sorted(set(written))


def plot_fig12(path: str | Path) -> Path:
    """Fig 12-style plot: (a) cascaded controller, 1/2/3 valves closed at 2 s and reopened at 5 s;
    (b) cascaded versus feed-forward-assisted cascaded, 2 valves closed. Filtered sensor pressure."""
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ..hydraulics.indices import lowpass

    path = Path(path)
    fig = Figure(figsize=(10.0, 4.0))
    FigureCanvasAgg(fig)
    ax_a, ax_b = fig.subplots(1, 2, sharey=True)

    def trace(df):
        t = df["t_ns"].to_numpy() / NS
        return t, lowpass(df["pressure_meas_pa"].to_numpy(), 1.0 / DT_S, 10.0, order=1) / PA_PER_PSI

    for closed in (1, 2, 3):
        t, p = trace(fig12_experiment(closed, "cascaded")[0])
        ax_a.plot(t, p, lw=1.0, label=f"{closed} valve{'s' if closed > 1 else ''} closed")
    for c, lab in (("cascaded", "cascaded"), ("df_cascaded", "cascaded + disturbance attenuation")):
        t, p = trace(fig12_experiment(TABLE67_CLOSED, c)[0])
        ax_b.plot(t, p, lw=1.0, label=lab)
    for ax, title in ((ax_a, "(a) cascaded controller"), (ax_b, f"(b) {TABLE67_CLOSED} valves closed")):
        ax.axhline(P_REF_PA / PA_PER_PSI, color="0.5", lw=0.6, ls="--",
                   label=f"set point {P_REF_PA / PA_PER_PSI:.0f} psi")
        ax.set_xlabel("time (s)")
        ax.set_title(title)
        ax.legend(loc="lower right", fontsize=8)
        ax.grid(alpha=0.3)
    ax_a.set_ylabel("boom pressure (psi, 10 Hz low-pass)")
    fig.suptitle("Boom pressure after valves close at t = 0 (Nasir et al. 2023, Fig 12; simulated boom)", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fmt = path.suffix.lower().lstrip(".") or "png"
    fig.savefig(buf, format=fmt, dpi=150, metadata={"Software": None} if fmt == "png" else None)
    return atomic_write_bytes(path, buf.getvalue())


def hydraulics_tables() -> dict[str, list[dict]]:
    """``{"table4": ..., "table6": ..., "table7": ...}`` for tables.json."""
    return {"table4": table4_rows(), "table6": table6_rows(), "table7": table7_rows()}


def write_hydraulics_tables(out_dir: str | Path) -> list[Path]:
    """Tables 4, 6, 7 (Markdown, LaTeX, CSV), fig12.png and their rows in tables.json."""
    out = Path(out_dir)
    t = hydraulics_tables()
    spec = {
        "table4": (TABLE4_COLUMNS, "Pressure-flow response for open solenoid valves (simulated boom, 20 psi; "
                                   "Nasir et al. 2023 Table 4)."),
        "table6": (TABLE6_COLUMNS, "Objective functions of the pressure control (Fig 12 test, 2 valves closed; "
                                   "e in psi, t in s; Nasir et al. 2023 Table 6)."),
        "table7": (TABLE7_COLUMNS, "Start-up step of the pressure control with the ISE (Nasir et al. 2023 Table 7)."),
    }
    written: list[Path] = []
    for name, (cols, caption) in spec.items():
        written += write_table(t[name], cols, out, name, caption=caption).values()
    written.append(plot_fig12(out / "fig12_pressure.png"))
    written.append(write_tables_json(t, out / "tables.json"))
    return written
