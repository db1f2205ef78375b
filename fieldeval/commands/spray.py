"""``fieldeval spray simulate``: the spray-height sweep of Zhou et al. 2021 (Fig 11-13).

Defaults run the paper's full sweep (heights 0.1-0.5 m, 5-100 droplets per step, 10 repeats,
nozzle at 1 m/s for 0.15 s in 0.01 s steps) on the procedural cabbage; a few seconds.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace

from ..errors import FieldevalError

# Choices and defaults of the options, here so that building the parser (``fieldeval --help``)
# imports no numpy or scipy; tests/test_startup.py checks them against the modules that own them.
PATTERNS = ("flat_fan", "full_cone", "hollow_cone", "stain")          # droplets.PATTERNS
DRAG_LAWS = ("stokes", "schiller_naumann", "none")                      # dynamics.DRAG_LAWS
CRITERIA = ("capsule", "ellipsoid")                                     # hits.CRITERIA
DEFAULT_POINTS_PER_AREA = 100                                           # metrics.DEFAULT_POINTS_PER_AREA
PAPER_SPACING_M = 0.002                                                 # canopy.PAPER_SPACING_M
PAPER_HEIGHTS_M = (0.1, 0.2, 0.3, 0.4, 0.5)                             # sweep.PAPER_HEIGHTS_M
PAPER_DROPLET_COUNTS = (5, 10, 20, 30, 50, 80, 100)                     # sweep.PAPER_DROPLET_COUNTS
PAPER_REPEATS = 10                                                      # sweep.PAPER_REPEATS


def _floats(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not vals or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected comma-separated finite numbers, got {text!r}")
    return vals


def _ints(text: str) -> list[int]:
    vals = _floats(text)
    if any(v != int(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}")
    return [int(v) for v in vals]


def add_subcommands(subparsers) -> None:
    spray = subparsers.add_parser("spray", help="Monte Carlo spray deposition on a plant (Zhou 2021 Eq 8-22)",
                                  epilog="example:\n  fieldeval spray simulate --out spray/")
    sub = spray.add_subparsers(dest="spray_command", metavar="SUBCOMMAND")
    spray.set_defaults(func=lambda args: (spray.print_help(), 1)[1])
    p = sub.add_parser(
        "simulate",
        help="spray-height x droplet-count sweep: deposition rate xi and c_v (Fig 11)",
        description="Run Zhou et al. 2021's simulation experiment and print xi and c_v per height and droplet count.",
        epilog="example:\n"
               "  fieldeval spray simulate --out spray/                      # the paper's sweep, Fig 11-13\n"
               "  fieldeval spray simulate --heights 0.2,0.4 --droplets 20,80 --repeats 3 --json sweep.json",
    )
    p.add_argument(
        "--heights",
        type=_floats,
        default=list(PAPER_HEIGHTS_M),
        metavar="M,M,...",
        help="spray heights above the ground, m (default 0.1..0.5)",
    )
    p.add_argument(
        "--droplets",
        type=_ints,
        default=list(PAPER_DROPLET_COUNTS),
        metavar="N,N,...",
        help="droplets per spray step (default 5,10,20,30,50,80,100)",
    )
    p.add_argument("--repeats", type=int, default=PAPER_REPEATS, help="repeats per setting (default 10)")
    p.add_argument(
        "--speed", type=float, default=1.0, metavar="M_S", help="nozzle speed along the row, m/s (default 1)"
    )
    p.add_argument("--duration", type=float, default=0.15, metavar="S", help="spray time, s (default 0.15)")
    p.add_argument("--step", type=float, default=0.01, metavar="S", help="spray step, s (default 0.01)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--plant", metavar="FILE", help="plant point cloud (PLY, XYZ, CSV, NPY); default: procedural cabbage"
    )
    p.add_argument(
        "--plant-scale", type=float, default=1.0, metavar="F", help="file unit to metres (0.001 for mm)"
    )
    p.add_argument(
        "--spacing",
        type=float,
        default=PAPER_SPACING_M,
        metavar="M",
        help="downsampling distance d_s, m (default 0.002; 0 keeps the cloud)",
    )
    p.add_argument(
        "--points-per-area",
        type=int,
        default=DEFAULT_POINTS_PER_AREA,
        metavar="N",
        help="cloud points per c_v target area, n_cv (Eq 22)",
    )
    p.add_argument("--pattern", choices=PATTERNS, default="flat_fan", help="spray pattern (default flat_fan)")
    p.add_argument(
        "--stain-image", metavar="IMAGE", help="water-sensitive-paper image for --pattern stain (Eq 8-10)"
    )
    p.add_argument("--spray-angle", type=float, default=90.0, metavar="DEG", help="spray angle (default 90)")
    p.add_argument(
        "--pressure-bar",
        type=float,
        default=1.5,
        help="spray pressure; droplet exit speed = Bernoulli speed (default 1.5)",
    )
    p.add_argument(
        "--drag", choices=DRAG_LAWS, default="stokes", help="air drag law (default stokes, the paper's)"
    )
    p.add_argument(
        "--wind", type=_floats, default=[0.0, 0.0, 0.0], metavar="X,Y,Z", help="wind velocity, m/s"
    )
    p.add_argument(
        "--criterion",
        choices=CRITERIA,
        default="capsule",
        help="hit test: capsule distance or Eq 19 ellipsoid",
    )
    p.add_argument("--json", metavar="OUT", help="write {rows, parameters} as JSON")
    p.add_argument("--out", metavar="DIR", help="write the CSV and Fig 11-13-style figures here")
    p.set_defaults(func=cmd_simulate)


def cmd_simulate(args: argparse.Namespace) -> int:
    from ..io import write_json
    from ..report.spray import write_outputs
    from ..spray.canopy import load_point_cloud, place_on_ground, prepare_cloud
    from ..spray.droplets import SourceParams, bernoulli_speed_m_s, load_stain_image, stain_droplets
    from ..spray.flight import FlightParams
    from ..spray.sweep import SweepSpec, run

    if len(args.wind) != 3:
        raise FieldevalError(f"--wind needs three components X,Y,Z in m/s, got {args.wind}")
    if args.spacing < 0:
        raise FieldevalError(f"--spacing must be >= 0 m, got {args.spacing}")
    source = SourceParams(
        pattern=args.pattern, spray_angle_deg=args.spray_angle,
        exit_speed_m_s=bernoulli_speed_m_s(args.pressure_bar * 1e5),
    )  # fmt: skip
    if args.pattern == "stain":
        if not args.stain_image:
            raise FieldevalError("--pattern stain needs --stain-image IMAGE")
        dirs, diam, _ = stain_droplets(load_stain_image(args.stain_image), spray_angle_deg=args.spray_angle)
        source = replace(source, stain_directions=dirs, stain_diameters_m=diam)
    elif args.stain_image:
        raise FieldevalError("--stain-image is used only with --pattern stain")
    flight = FlightParams(drag=args.drag, wind_m_s=tuple(args.wind), criterion=args.criterion)
    plant, plant_name, spacing = None, "procedural cabbage", args.spacing or None
    if args.plant:
        cloud = place_on_ground(load_point_cloud(args.plant, scale=args.plant_scale))
        plant, plant_name = prepare_cloud(cloud, args.spacing), str(args.plant)
    elif not args.spacing:
        raise FieldevalError(
            "--spacing 0 applies only to a --plant file; the procedural cabbage needs a spacing > 0"
        )
    spec = SweepSpec(args.heights, args.droplets, args.repeats, args.speed, args.duration, args.step, args.seed,
                     source, flight, spacing, args.points_per_area)
    rows = run(spec, plant)
    print(f"{'height_m':>8} {'droplets':>8} {'xi':>7} {'xi_std':>7} {'c_v':>7} {'c_v_std':>7}")
    for r in rows:
        cells = [r["deposition_rate"], r["deposition_rate_std"], r["cv"], r["cv_std"]]
        print(
            f"{r['height_m']:8.3f} {r['droplets']:8d} "
            + " ".join("    n/a" if not math.isfinite(v) else f"{v:7.3f}" for v in cells)
        )
    if args.json:
        params = spec.parameters(plant_name)
        if args.stain_image:
            params["stain_image"] = str(args.stain_image)
        write_json(args.json, {"rows": rows, "parameters": params})
        print(f"wrote {args.json}")
    if args.out:
        paths = write_outputs(rows, args.out, spec, plant)
        for path in paths.values():
            print(f"wrote {path}")
    return 0
