"""Spray simulation speed (Zhou et al. 2021 Monte Carlo): prints figures, asserts nothing.

Target: 100,000 droplets flown against a ~4,574-point cloud in <= 1 s on one core.
Run: ``.venv/bin/python benchmarks/bench_spray.py`` (set OMP_NUM_THREADS=1 for one core).
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from fieldeval.spray import canopy, droplets, flight, hits, metrics, sweep  # noqa: E402


def best_of(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    t = time.perf_counter()
    dense = canopy.procedural_cabbage(0)
    t_gen = time.perf_counter() - t
    t = time.perf_counter()
    cloud = canopy.prepare_cloud(dense, 0.002)
    t_down = time.perf_counter() - t
    t = time.perf_counter()
    index = hits.build_index(cloud, spacing_m=0.002)
    t_index = time.perf_counter() - t
    print(
        f"plant: {len(dense)} -> {len(cloud)} points at 2 mm; generate {t_gen:.3f} s, downsample {t_down:.3f} s, index {t_index:.3f} s"
    )

    n = 100_000
    for height in (0.2, 0.5):
        rng = np.random.default_rng(0)
        nozzles = sweep.nozzle_positions_m(height, 1.0, 0.15, 0.01)
        pos, vel, diam = sweep.release(nozzles, n // len(nozzles) + 1, rng, droplets.SourceParams(), 1.0)
        pos, vel, diam = pos[:n], vel[:n], diam[:n]
        for drag in ("stokes", "schiller_naumann"):
            params = flight.FlightParams(drag=drag)
            sec = best_of(lambda p=params: flight.fly(pos, vel, diam, index, p))  # noqa: B023
            lnd = flight.fly(pos, vel, diam, index, params)
            xi = metrics.deposition_rate(lnd.mass_kg, lnd.on_plant)
            print(
                f"fly {n} droplets, h = {height} m, {drag:16s}: {sec:.3f} s  (xi = {xi:.3f}, "
                f"{np.bincount(lnd.fate, minlength=4).tolist()} ground/plant/rest/air)"
            )

    rng = np.random.default_rng(1)
    a = cloud[rng.integers(0, len(cloud), n)] + rng.normal(0, 0.004, (n, 3))
    b = a + rng.normal(0, 0.003, (n, 3))
    sec = best_of(lambda: hits.segment_hits(index, a, b))
    print(f"segment_hits: {n} segments near the plant: {sec:.3f} s")

    sec = best_of(
        lambda: sweep.run(sweep.SweepSpec()), 1
    )
    print(f"paper sweep (5 heights x 7 droplet counts x 10 repeats, 221,250 droplets): {sec:.2f} s")


if __name__ == "__main__":
    main()
