"""Crop canopy point clouds: loading, a procedural cabbage, downsampling (Zhou et al. 2021, "Crop modeling").

The paper scanned a Chinese cabbage (45,235 points) and reduced it so that no two points are
closer than ``d_s = 2 mm`` (4,574 points), the spacing the hit test (Eq 15-19) relies on.
Clouds are (N, 3) float arrays in metres, z up, the ground at z = 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..errors import FieldevalError

CLOUD_SUFFIXES = (".ply", ".xyz", ".txt", ".pts", ".csv", ".npy")

#: The paper's downsampling distance d_s.
PAPER_SPACING_M = 0.002


# --- loading ---------------------------------------------------------------------------------

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def _read_ply(path: Path) -> np.ndarray:
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise FieldevalError(f"{path}: not a PLY file (expected a 'ply' header ending in 'end_header')")
    body_start = data.index(b"\n", end) + 1
    header = data[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str, bool]]]] = []
    for line in header[1:]:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property" and elements:
            if parts[1] == "list":
                elements[-1][2].append((parts[-1], parts[3], True))
            else:
                if parts[1] not in _PLY_TYPES:
                    raise FieldevalError(f"{path}: unknown PLY property type {parts[1]!r}")
                elements[-1][2].append((parts[2], parts[1], False))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise FieldevalError(f"{path}: unsupported PLY format {fmt!r} (expected ascii or binary_*_endian)")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise FieldevalError(f"{path}: PLY has no 'vertex' element")
    vi = names.index("vertex")
    _, n_vertex, props = elements[vi]
    pnames = [p[0] for p in props]
    if not {"x", "y", "z"} <= set(pnames) or any(p[2] for p in props):
        raise FieldevalError(f"{path}: PLY vertex element needs scalar properties x, y, z (has {pnames})")
    if any(prop[2] for e in elements[:vi] for prop in e[2]):
        raise FieldevalError(f"{path}: PLY elements with list properties before 'vertex' are not supported")
    if fmt == "ascii":
        lines = data[body_start:].decode("ascii", errors="replace").splitlines()
        skip = sum(e[1] for e in elements[:vi])
        rows = lines[skip : skip + n_vertex]
        if len(rows) < n_vertex:
            raise FieldevalError(f"{path}: PLY declares {n_vertex} vertices but holds {len(rows)}")
        cols = [pnames.index(c) for c in "xyz"]
        try:
            table = np.array([[float(r.split()[c]) for c in cols] for r in rows], dtype=float)
        except (ValueError, IndexError) as exc:
            raise FieldevalError(f"{path}: bad ASCII PLY vertex row ({exc})") from None
        return table.reshape(-1, 3)
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = body_start
    for _, count, eprops in elements[:vi]:
        offset += count * np.dtype([(p[0], order + _PLY_TYPES[p[1]]) for p in eprops]).itemsize
    dtype = np.dtype([(p[0], order + _PLY_TYPES[p[1]]) for p in props])
    if len(data) < offset + n_vertex * dtype.itemsize:
        raise FieldevalError(f"{path}: PLY is truncated ({n_vertex} vertices declared)")
    rec = np.frombuffer(data, dtype=dtype, count=n_vertex, offset=offset)
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(float)


def _read_csv(path: Path) -> np.ndarray:
    with path.open("r", encoding="utf-8", errors="replace") as f:
        first = f.readline()
    cells = [c.strip().strip('"').lower() for c in first.split(",")]
    try:
        [float(c) for c in cells]
        skip, cols = 0, (0, 1, 2)
    except ValueError:
        skip = 1
        cols = tuple(cells.index(c) for c in "xyz") if {"x", "y", "z"} <= set(cells) else (0, 1, 2)
    return np.loadtxt(path, delimiter=",", skiprows=skip, usecols=cols, ndmin=2, comments="#")


def load_point_cloud(path: str | Path, *, scale: float = 1.0) -> np.ndarray:
    """Read a point cloud (N, 3) in metres from PLY (ascii/binary), XYZ/TXT/PTS, CSV or NPY.

    XYZ/TXT/PTS: whitespace-separated, first three columns, ``#`` comments. CSV: comma-separated,
    columns ``x, y, z`` by header name, else the first three. NPY: an (N, >=3) array.
    ``scale`` converts the file's unit to metres (0.001 for a scan in millimetres).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if not (np.isfinite(scale) and scale > 0):
        raise FieldevalError(f"{path}: point-cloud unit scale must be > 0, got {scale}")
    if suffix not in CLOUD_SUFFIXES:
        raise FieldevalError(
            f"{path}: unknown point-cloud type {suffix!r}; expected one of {', '.join(CLOUD_SUFFIXES)}"
        )
    if not path.is_file():
        raise FieldevalError(f"{path}: point-cloud file not found")
    try:
        if suffix == ".ply":
            pts = _read_ply(path)
        elif suffix == ".npy":
            pts = np.load(path, allow_pickle=False)
        elif suffix == ".csv":
            pts = _read_csv(path)
        else:
            pts = np.loadtxt(path, usecols=(0, 1, 2), ndmin=2, comments="#")
    except FieldevalError:
        raise
    except (ValueError, OSError, IndexError, UnicodeDecodeError) as exc:
        raise FieldevalError(
            f"{path}: cannot read point cloud ({exc}); expected rows of x y z numbers"
        ) from None
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] < 3 or pts.shape[0] == 0 or not np.issubdtype(pts.dtype, np.number):
        raise FieldevalError(
            f"{path}: expected an (N, 3) array of x, y, z coordinates, got shape {pts.shape}"
        )
    pts = pts[:, :3].astype(float) * scale
    if not np.all(np.isfinite(pts)):
        raise FieldevalError(f"{path}: point cloud has non-finite coordinates")
    return pts


def write_ply(path: str | Path, points_m: np.ndarray, *, binary: bool = True) -> Path:
    """Write points (N, 3) as a PLY file (float64 x, y, z)."""
    from ..io import atomic_write_bytes

    pts = np.asarray(points_m, dtype="<f8").reshape(-1, 3)
    fmt = "binary_little_endian" if binary else "ascii"
    head = (
        f"ply\nformat {fmt} 1.0\ncomment fieldeval spray plant\nelement vertex {len(pts)}\n"
        "property double x\nproperty double y\nproperty double z\nend_header\n"
    ).encode("ascii")
    body = pts.tobytes() if binary else "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in pts.tolist()).encode()
    return atomic_write_bytes(path, head + body)


# --- procedural plant ------------------------------------------------------------------------


def procedural_cabbage(
    seed: int | Sequence[int] = 0,
    *,
    n_points: int = 45_235,
    canopy_radius_m: float = 0.075,
    height_m: float = 0.08,
    n_leaves: int = 11,
) -> np.ndarray:
    """A cabbage-like rosette of cupped, drooping leaves, sampled uniformly on each leaf (N, 3).

    Leaf k (0 = outermost) sits at the golden angle from the previous one; inner leaves are
    smaller and more upright. Each leaf is an obovate blade over a midrib that rises at its
    elevation angle and droops parabolically, with margins curled up (cupping). The cloud is
    centred on the origin, rests on the ground (min z >= 0), reaches ``canopy_radius_m`` from
    the stem axis and ``height_m`` at its top. Points come leaf by leaf (like a scan's order).
    Default: 45,235 points as the paper's scan; ``downsample(..., 0.002)`` gives 4,581 points (the paper: 4,574).
    """
    if n_points < n_leaves or n_leaves < 2 or canopy_radius_m <= 0 or height_m <= 0:
        raise FieldevalError(
            f"procedural cabbage needs n_points >= n_leaves >= 2 and positive size, got "
            f"{n_points}, {n_leaves}, {canopy_radius_m} m, {height_m} m"
        )
    rng = np.random.default_rng(seed)
    frac = np.arange(n_leaves) / (n_leaves - 1)  # 0 outer .. 1 inner
    azimuth = np.arange(n_leaves) * np.radians(137.508) + rng.normal(0.0, 0.15, n_leaves)
    elevation = np.radians(12.0 + 58.0 * frac) + rng.normal(0.0, 0.04, n_leaves)
    length = (1.0 - 0.5 * frac) * rng.uniform(0.92, 1.08, n_leaves)
    width = 0.985 * length
    droop = 0.22 * (1.0 - frac) + 0.03
    cup = 0.35
    area = length * width
    counts = np.floor(n_points * area / area.sum()).astype(int)
    counts[0] += n_points - counts.sum()
    leaves = []
    for k in range(n_leaves):
        m = int(counts[k])
        s_all, u_all = rng.random(4 * m + 64), rng.uniform(-1.0, 1.0, 4 * m + 64)
        half = np.sqrt(np.clip(1.0 - ((s_all - 0.58) / 0.58) ** 2, 0.0, None))
        ok = np.abs(u_all) <= half
        s, u = s_all[ok][:m], u_all[ok][:m]
        lateral = u * width[k] / 2.0
        radial = 0.03 + length[k] * s * np.cos(elevation[k])
        z = 0.05 + length[k] * s * np.sin(elevation[k]) - droop[k] * length[k] * s**2
        z = z + cup * lateral**2 / width[k]
        ca, sa = np.cos(azimuth[k]), np.sin(azimuth[k])
        leaves.append(np.stack([radial * ca - lateral * sa, radial * sa + lateral * ca, z], axis=1))
    pts = np.concatenate(leaves)
    pts[:, 2] = np.clip(pts[:, 2], 0.0, None)
    pts[:, :2] *= canopy_radius_m / np.linalg.norm(pts[:, :2], axis=1).max()
    pts[:, 2] *= height_m / pts[:, 2].max()
    return pts


# --- downsampling and ordering ---------------------------------------------------------------


def downsample(points_m: np.ndarray, spacing_m: float, method: str = "poisson") -> np.ndarray:
    """Reduce a cloud to a spacing, keeping the input order.

    ``poisson`` (default; the paper's criterion "the distance between two points would not be
    less than d_s"): greedy in input order, a point is kept unless a kept point lies within
    ``spacing_m``. The result is a maximal set: every input point is within ``spacing_m`` of
    a kept one. ``voxel``: the first point of every ``spacing_m`` cube (faster, no minimum
    distance guarantee).
    """
    pts = np.asarray(points_m, dtype=float)
    if spacing_m <= 0:
        raise FieldevalError(f"downsampling spacing must be > 0 m, got {spacing_m}")
    if method == "voxel":
        keys = np.floor((pts - pts.min(axis=0)) / spacing_m).astype(np.int64)
        _, first = np.unique(keys, axis=0, return_index=True)
        return pts[np.sort(first)]
    if method != "poisson":
        raise FieldevalError(f"unknown downsampling method {method!r}; expected 'poisson' or 'voxel'")
    pairs = cKDTree(pts).query_pairs(spacing_m, output_type="ndarray")
    keep = np.ones(len(pts), dtype=bool)
    if len(pairs):
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]  # i < j, grouped by i
        starts = np.searchsorted(pairs[:, 0], np.arange(len(pts) + 1))
        later = pairs[:, 1]
        for i in np.unique(pairs[:, 0]).tolist():
            if keep[i]:
                keep[later[starts[i] : starts[i + 1]]] = False
    return pts[keep]


def _spread_bits(v: np.ndarray) -> np.ndarray:
    v = v.astype(np.uint64) & np.uint64(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):  # fmt: skip
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


def morton_order(points_m: np.ndarray, cell_m: float) -> np.ndarray:
    """Indices that sort points along a Z-order (Morton) curve of ``cell_m`` cubes.

    Consecutive points are then spatially close, so Eq 22's target areas (blocks of ``n_cv``
    consecutive cloud points) are compact patches whatever order the file had.
    """
    pts = np.asarray(points_m, dtype=float)
    q = np.floor((pts - pts.min(axis=0)) / cell_m).astype(np.int64)
    if q.max(initial=0) >= 1 << 21:
        raise FieldevalError(f"cloud spans more than 2^21 cells of {cell_m} m; use a larger cell")
    code = (
        _spread_bits(q[:, 0])
        | (_spread_bits(q[:, 1]) << np.uint64(1))
        | (_spread_bits(q[:, 2]) << np.uint64(2))
    )
    return np.argsort(code, kind="stable")


def place_on_ground(points_m: np.ndarray) -> np.ndarray:
    """Translate a cloud so its x-y bounding-box centre is at the origin and its lowest point at z = 0."""
    pts = np.asarray(points_m, dtype=float)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return pts - np.array([(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, lo[2]])


def scale_to_extent(
    points_m: np.ndarray, x_min_m: float, x_max_m: float, y_min_m: float, y_max_m: float
) -> np.ndarray:
    """Map a cloud's x-y bounding box onto a field-frame plant box; heights scale by sqrt(sx sy)."""
    if not (x_max_m > x_min_m and y_max_m > y_min_m):
        raise FieldevalError(
            f"plant extent must have x_max > x_min and y_max > y_min, "
            f"got x [{x_min_m}, {x_max_m}], y [{y_min_m}, {y_max_m}]"
        )
    pts = place_on_ground(points_m)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    sx = (x_max_m - x_min_m) / (hi[0] - lo[0])
    sy = (y_max_m - y_min_m) / (hi[1] - lo[1])
    out = np.empty_like(pts)
    out[:, 0] = x_min_m + (pts[:, 0] - lo[0]) * sx
    out[:, 1] = y_min_m + (pts[:, 1] - lo[1]) * sy
    out[:, 2] = pts[:, 2] * np.sqrt(sx * sy)
    return out


def prepare_cloud(
    points_m: np.ndarray, spacing_m: float = PAPER_SPACING_M, method: str = "poisson"
) -> np.ndarray:
    """Downsample to ``spacing_m`` (skipped for 0) and put the points in Morton order."""
    pts = np.asarray(points_m, dtype=float)
    if spacing_m > 0:
        pts = downsample(pts, spacing_m, method)
        cell = spacing_m
    else:
        cell = max(float(np.ptp(pts, axis=0).max()) / 1e5, 1e-9)
    return pts[morton_order(pts, cell)]


@lru_cache(maxsize=8)
def _default_cabbage(seed: int, spacing_m: float) -> np.ndarray:
    pts = prepare_cloud(procedural_cabbage(seed), spacing_m)
    pts.setflags(write=False)
    return pts


def default_cabbage(seed: int = 0, spacing_m: float = PAPER_SPACING_M) -> np.ndarray:
    """The procedural cabbage, downsampled to ``spacing_m`` and Morton-ordered (cached, read-only)."""
    return _default_cabbage(int(seed), float(spacing_m))
