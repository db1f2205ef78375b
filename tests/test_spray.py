"""Monte Carlo spray deposition (Zhou et al. 2021, Eq 8-22): physics, hit test, metrics, sweep, stage, CLI."""

from __future__ import annotations

import argparse
import json
import struct

import numpy as np
import pandas as pd
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq
from scipy.spatial import cKDTree

from fieldeval.commands.spray import add_subcommands
from fieldeval.errors import FieldevalError
from fieldeval.report.spray import write_outputs
from fieldeval.spray import canopy, droplets, dynamics, event_deposition, flight, hits, metrics, sweep

G = dynamics.G_M_S2
MU = dynamics.MU_AIR_PA_S


# --- dynamics (Eq 11-14) --------------------------------------------------------------------


@pytest.mark.parametrize("rule", ["exact", "trapezoid"])
def test_no_drag_path_is_a_parabola(rule):
    p0 = np.array([[0.1, -0.2, 0.5]])
    v0 = np.array([[2.0, 1.0, 3.0]])
    t, pos, vel = dynamics.integrate(p0, v0, 300e-6, 0.2, 0.01, drag="none", position_rule=rule)
    g = np.array([0.0, 0.0, -G])
    expect = p0[0] + v0[0] * t[:, None] + 0.5 * g * t[:, None] ** 2
    np.testing.assert_allclose(pos[:, 0], expect, rtol=0, atol=1e-13)
    np.testing.assert_allclose(vel[:, 0], v0[0] + g * t[:, None], rtol=0, atol=1e-13)


def test_no_drag_droplet_lands_where_the_parabola_meets_the_ground():
    # from h = 0.5 m with vx = 2 m/s: t* = sqrt(2 h / g) = 0.319330 s, x = 0.638660 m
    lnd = flight.fly(
        [[0.0, 0.0, 0.5]], [[2.0, 0.0, 0.0]], 300e-6, None, flight.FlightParams(drag="none", dt_max_s=0.007)
    )
    assert lnd.fate[0] == flight.GROUND
    assert lnd.time_s[0] == pytest.approx(0.31932995678, abs=1e-10)
    np.testing.assert_allclose(lnd.position_m[0], [0.6386599135621, 0.0, 0.0], atol=1e-10)


@pytest.mark.parametrize("d_m, v_expected", [(100e-6, 0.2990197), (300e-6, 2.6911773)])
def test_stokes_terminal_speed_matches_analytic_value(d_m, v_expected):
    # v_t = rho g D^2 / (18 mu), hand-computed with mu = 1.822e-5 Pa s, rho = 1000, g = 9.80665
    assert dynamics.stokes_terminal_speed_m_s(d_m) == pytest.approx(v_expected, rel=1e-6)
    tau = dynamics.stokes_relaxation_time_s(d_m)
    _, _, vel = dynamics.integrate([[0, 0, 0]], [[3.0, 0.0, 5.0]], d_m, 40 * tau, tau / 3, drag="stokes")
    np.testing.assert_allclose(vel[-1, 0], [0.0, 0.0, -v_expected], atol=1e-6)


def test_exact_exponential_update_matches_an_ode_solver_with_wind():
    d, wind = 250e-6, np.array([1.5, -0.5, 0.2])
    tau = dynamics.stokes_relaxation_time_s(d)
    p0, v0 = np.array([0.0, 0.0, 0.4]), np.array([0.5, 2.0, -12.0])

    def rhs(_t, y):
        return np.r_[y[3:], (wind - y[3:]) / tau + [0.0, 0.0, -G]]

    ref = solve_ivp(rhs, (0.0, 0.05), np.r_[p0, v0], rtol=1e-12, atol=1e-14).y[:, -1]
    for dt in (0.05, 0.01, 0.001):  # exact for any step: one big step equals many small ones
        _, pos, vel = dynamics.integrate([p0], [v0], d, 0.05, dt, drag="stokes", wind_m_s=wind)
        np.testing.assert_allclose(pos[-1, 0], ref[:3], atol=1e-10)
        np.testing.assert_allclose(vel[-1, 0], ref[3:], atol=1e-9)
    # Eq 13's sign: without gravity and wind the speed decays as exp(-t / tau)
    _, _, vel = dynamics.integrate([p0], [v0], d, 0.05, 0.05, g_m_s2=0.0)
    np.testing.assert_allclose(vel[-1, 0], v0 * np.exp(-0.05 / tau), rtol=1e-12)


def test_trapezoid_rule_is_second_order():
    d, p0, v0 = 200e-6, np.array([[0.0, 0.0, 1.0]]), np.array([[3.0, 0.0, -10.0]])
    _, exact, _ = dynamics.integrate(p0, v0, d, 0.08, 0.08, position_rule="exact")
    err = []
    for dt in (0.004, 0.002):
        _, pos, _ = dynamics.integrate(p0, v0, d, 0.08, dt, position_rule="trapezoid")
        err.append(np.linalg.norm(pos[-1, 0] - exact[-1, 0]))
    assert 3.6 < err[0] / err[1] < 4.4


def _schiller_naumann_terminal(d_m):
    """Independent force balance: C_D(Re) 1/2 rho_a v^2 (pi D^2 / 4) = m g."""
    rho_a, m = dynamics.RHO_AIR_KG_M3, 1000.0 * np.pi / 6 * d_m**3

    def balance(v):
        re = rho_a * v * d_m / MU
        cd = 24.0 / re * (1.0 + 0.15 * re**0.687)
        return cd * 0.5 * rho_a * v * v * np.pi * d_m**2 / 4.0 - m * G

    return brentq(balance, 1e-3, 10.0, xtol=1e-14)


def test_schiller_naumann_terminal_speed_matches_force_balance_and_measurement():
    d = 300e-6
    _, _, vel = dynamics.integrate([[0, 0, 0]], [[0.0, 0.0, -8.0]], d, 2.0, 2e-3, drag="schiller_naumann")
    v_t = -vel[-1, 0, 2]
    assert v_t == pytest.approx(_schiller_naumann_terminal(d), rel=1e-6)
    assert v_t == pytest.approx(1.17, rel=0.10)  # Gunn & Kinzer (1949): 0.3 mm water drop, 1.17 m/s
    assert dynamics.stokes_terminal_speed_m_s(d) > 2 * v_t  # Stokes overestimates it at Re >> 1


def test_schiller_naumann_local_update_converges_to_the_nonlinear_ode():
    d, p0, v0 = 300e-6, np.array([0.0, 0.0, 0.5]), np.array([4.0, 1.0, -15.0])
    rho_a, tau0 = dynamics.RHO_AIR_KG_M3, dynamics.stokes_relaxation_time_s(d)

    def rhs(_t, y):
        v = y[3:]
        re = rho_a * np.linalg.norm(v) * d / MU
        return np.r_[v, -v * (1 + 0.15 * re**0.687) / tau0 + [0.0, 0.0, -G]]

    ref = solve_ivp(rhs, (0.0, 0.03), np.r_[p0, v0], rtol=1e-12, atol=1e-14).y[:, -1]
    err = []
    for dt in (1e-3, 5e-4):
        _, pos, vel = dynamics.integrate([p0], [v0], d, 0.03, dt, drag="schiller_naumann")
        err.append(np.linalg.norm(pos[-1, 0] - ref[:3]))
    assert err[0] < 2e-5  # 20 um after 0.19 m of flight at the default 1 ms step
    assert 3.0 < err[0] / err[1] < 5.0  # second order


def test_drag_factor_laws():
    assert dynamics.drag_factor(np.array([0.0, 50.0]), "stokes").tolist() == [1.0, 1.0]
    assert dynamics.drag_factor(np.array([100.0]), "schiller_naumann")[0] == pytest.approx(
        1 + 0.15 * 100**0.687
    )
    assert dynamics.drag_factor(np.array([2000.0]), "schiller_naumann")[0] == pytest.approx(0.44 * 2000 / 24)
    with pytest.raises(FieldevalError, match="drag law"):
        dynamics.drag_factor(np.array([1.0]), "newton")


# --- droplet source (Eq 8-10) ---------------------------------------------------------------


def test_stain_peaks_recover_the_stains_of_a_synthetic_paper():
    bw, centres, radii = droplets.synthetic_stain_image((160, 160), 40, (2, 6), seed=3)
    assert len(radii) >= 30
    found, heights = droplets.stain_peaks(bw)
    assert sorted(map(tuple, found.tolist())) == sorted(map(tuple, centres.astype(float).tolist()))
    # the distance-transform height of a digital disk of radius R lies in [R, R + 1)
    by_centre = {tuple(c): r for c, r in zip(centres.tolist(), radii.tolist())}
    for c, h in zip(found.astype(int).tolist(), heights.tolist()):
        assert by_centre[tuple(c)] <= h < by_centre[tuple(c)] + 1


def test_touching_stains_are_split_at_their_peaks():
    rr, cc = np.mgrid[0:40, 0:50]
    bw = ((rr - 20) ** 2 + (cc - 15) ** 2 <= 49) | ((rr - 20) ** 2 + (cc - 27) ** 2 <= 49)
    from scipy import ndimage

    assert ndimage.label(bw)[1] == 1  # one connected blob
    found, _ = droplets.stain_peaks(bw)
    assert sorted(map(tuple, found.tolist())) == [(20.0, 15.0), (20.0, 27.0)]


def test_stain_directions_follow_eq8_9():
    bw = np.zeros((101, 101), dtype=np.uint8)
    rr, cc = np.mgrid[0:101, 0:101]
    bw[(rr - 50) ** 2 + (cc - 90) ** 2 <= 4] = 1  # stain right of centre
    bw[(rr - 10) ** 2 + (cc - 50) ** 2 <= 9] = 1  # stain ahead (image top = +y)
    dirs, diam, p = droplets.stain_droplets(
        bw, spray_angle_deg=90.0, nozzle_height_m=0.2, diameter_min_m=200e-6, diameter_max_m=400e-6
    )
    pix = 2 * 0.2 * np.tan(np.pi / 4) / 101  # image spans the 90 degree pattern at 0.2 m
    # sorted by height: the radius-3 stain (ahead) first
    np.testing.assert_allclose(p, [[0.0, 40 * pix, 0.0], [40 * pix, 0.0, 0.0]], atol=1e-15)
    v = np.array([[0.0, 40 * pix, -0.2], [40 * pix, 0.0, -0.2]])
    np.testing.assert_allclose(dirs, v / np.linalg.norm(v, axis=1, keepdims=True), atol=1e-15)
    np.testing.assert_allclose(diam, [400e-6, 200e-6])  # largest stain -> D_max, smallest -> D_min (Eq 10)


def test_stain_diameters_are_linear_in_stain_height():
    bw, _, _ = droplets.synthetic_stain_image((200, 200), 50, (2, 7), seed=1)
    _, heights = droplets.stain_peaks(bw)
    _, diam, _ = droplets.stain_droplets(bw, diameter_min_m=1e-4, diameter_max_m=5e-4)
    expect = 1e-4 + (heights - heights.min()) / (heights.max() - heights.min()) * 4e-4
    np.testing.assert_allclose(diam, expect, rtol=1e-12)


def test_stain_pattern_draws_measured_pairs():
    bw, _, _ = droplets.synthetic_stain_image((120, 120), 20, (2, 5), seed=2)
    dirs, diam, _ = droplets.stain_droplets(bw)
    src = droplets.SourceParams(pattern="stain", stain_directions=dirs, stain_diameters_m=diam)
    d2, dm2 = droplets.sample_directions(500, src, np.random.default_rng(0))
    pairs = {(tuple(a), b) for a, b in zip(dirs.tolist(), diam.tolist())}
    assert all((tuple(a), b) in pairs for a, b in zip(d2.tolist(), dm2.tolist()))


@pytest.mark.parametrize("pattern", ["flat_fan", "full_cone", "hollow_cone"])
def test_patterns_stay_inside_the_spray_angle(pattern):
    src = droplets.SourceParams(
        pattern=pattern, spray_angle_deg=80.0, fan_depth_deg=4.0, hollow_fraction=0.25
    )
    d, diam = droplets.sample_directions(20_000, src, np.random.default_rng(5))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert np.all((diam >= 200e-6) & (diam <= 400e-6))
    x, y = d[:, 0] / -d[:, 2], d[:, 1] / -d[:, 2]  # stain position on a sheet 1 m below
    t = np.tan(np.radians(40.0))
    if pattern == "flat_fan":
        assert np.abs(x).max() <= t and np.abs(y).max() <= np.tan(np.radians(2.0))
        assert np.mean(np.abs(x) < t / 2) == pytest.approx(0.5, abs=0.02)  # uniform across the fan
    else:
        r = np.hypot(x, y)
        assert r.max() <= t + 1e-12
        if pattern == "full_cone":
            assert np.mean(r < t / 2) == pytest.approx(0.25, abs=0.02)  # area-uniform disk
        else:
            assert r.min() >= 0.75 * t - 1e-12


def test_emit_adds_the_nozzle_velocity():
    src = droplets.SourceParams(exit_speed_m_s=10.0)
    pos, vel, _ = droplets.emit([0.0, 0.0, 0.3], 50, src, np.random.default_rng(0), (0.0, 1.0, 0.0))
    np.testing.assert_allclose(pos, np.tile([0.0, 0.0, 0.3], (50, 1)))
    np.testing.assert_allclose(np.linalg.norm(vel - [0.0, 1.0, 0.0], axis=1), 10.0)
    assert droplets.bernoulli_speed_m_s(1.5e5) == pytest.approx(17.3205, rel=1e-5)


# --- plant clouds -----------------------------------------------------------------------------


def test_point_cloud_formats_round_trip(tmp_path):
    pts = np.random.default_rng(0).normal(size=(7, 3))
    canopy.write_ply(tmp_path / "a.ply", pts)
    canopy.write_ply(tmp_path / "b.ply", pts, binary=False)
    # big-endian float32 PLY with an extra property and a preceding element, written by hand
    head = (
        "ply\nformat binary_big_endian 1.0\nelement camera 1\nproperty float f\n"
        f"element vertex {len(pts)}\nproperty uchar red\nproperty float z\nproperty float x\nproperty float y\n"
        "element face 0\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    body = struct.pack(">f", 1.0) + b"".join(struct.pack(">Bfff", 7, z, x, y) for x, y, z in pts.tolist())
    (tmp_path / "c.ply").write_bytes(head + body)
    np.savetxt(tmp_path / "d.xyz", np.c_[pts, np.ones(7)])
    (tmp_path / "e.csv").write_text(
        "id,z,y,x\n" + "".join(f"{i},{z!r},{y!r},{x!r}\n" for i, (x, y, z) in enumerate(pts.tolist()))
    )
    np.save(tmp_path / "f.npy", pts)
    for name in ("a.ply", "b.ply", "d.xyz", "e.csv", "f.npy"):
        np.testing.assert_allclose(canopy.load_point_cloud(tmp_path / name), pts, rtol=0, atol=1e-15)
    np.testing.assert_allclose(canopy.load_point_cloud(tmp_path / "c.ply"), pts, rtol=1e-6)
    np.testing.assert_allclose(canopy.load_point_cloud(tmp_path / "f.npy", scale=0.001), pts * 0.001)


def test_point_cloud_errors_name_the_file(tmp_path):
    (tmp_path / "bad.xyz").write_text("1 2\n3 4\n")
    (tmp_path / "bad.ply").write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n2\n"
    )
    (tmp_path / "cut.ply").write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 9\n"
        b"property float x\nproperty float y\nproperty float z\nend_header\n\0\0"
    )
    (tmp_path / "x.obj").write_text("v 1 2 3\n")
    for name, pattern in [("bad.xyz", "cannot read"), ("bad.ply", "x, y, z"), ("cut.ply", "truncated"),
                          ("x.obj", "unknown point-cloud type"), ("missing.npy", "not found")]:  # fmt: skip
        with pytest.raises(FieldevalError, match=pattern) as exc:
            canopy.load_point_cloud(tmp_path / name)
        assert name in str(exc.value)


def test_poisson_downsampling_keeps_the_minimum_distance_and_covers_the_cloud():
    dense = canopy.procedural_cabbage(0)
    assert dense.shape == (45_235, 3) and dense[:, 2].min() >= 0.0
    sparse = canopy.downsample(dense, 0.002)
    nn, _ = cKDTree(sparse).query(sparse, k=2)
    assert nn[:, 1].min() >= 0.002  # no two kept points closer than d_s
    cover, _ = cKDTree(sparse).query(dense)
    assert cover.max() <= 0.002  # maximal: every dropped point lies within d_s of a kept one
    assert 4000 <= len(sparse) <= 5200  # the paper: 45,235 -> 4,574 points at 2 mm
    # greedy in input order: the first point is always kept, the order is preserved
    idx = cKDTree(dense).query(sparse)[1]
    assert idx[0] == 0 and np.all(np.diff(idx) > 0)


def test_voxel_downsampling_keeps_one_point_per_cube():
    pts = np.random.default_rng(1).random((5000, 3)) * 0.02
    out = canopy.downsample(pts, 0.005, method="voxel")
    keys = np.floor((out - pts.min(axis=0)) / 0.005).astype(int)
    assert len(out) == len(np.unique(keys, axis=0)) == 64


def test_morton_order_of_a_cube():
    g = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], dtype=float)[::-1]
    order = canopy.morton_order(g, 1.0)
    # Z-order interleaves x (bit 0), y (bit 1), z (bit 2)
    np.testing.assert_array_equal(g[order], [[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)])


def test_scale_to_extent_maps_the_bounding_box():
    out = canopy.scale_to_extent(canopy.procedural_cabbage(1, n_points=3000), -0.1, 0.12, 1.4, 1.63)
    np.testing.assert_allclose(out.min(axis=0)[:2], [-0.1, 1.4])
    np.testing.assert_allclose(out.max(axis=0)[:2], [0.12, 1.63])
    assert out[:, 2].min() == pytest.approx(0.0, abs=1e-15)


# --- hit test (Eq 15-19) --------------------------------------------------------------------


def _brute_force_hits(points, a, b, r, criterion):
    out = np.full(len(a), -1)
    for i in range(len(a)):
        A, B, C = points, a[i], b[i]
        if criterion == "ellipsoid":
            ok = np.linalg.norm(A - B, axis=1) + np.linalg.norm(A - C, axis=1) - np.linalg.norm(C - B) < 2 * r
        else:
            bc = C - B
            t = np.clip((A - B) @ bc / max(bc @ bc, 1e-300), 0, 1)
            ok = np.linalg.norm(A - (B + t[:, None] * bc), axis=1) < r
        if ok.any():  # highest; ties: nearest the segment, then lowest index
            bc = C - B
            t = np.clip((A - B) @ bc / max(bc @ bc, 1e-300), 0, 1)
            dist = np.linalg.norm(A - (B + t[:, None] * bc), axis=1)
            cand = sorted(np.flatnonzero(ok), key=lambda j: (-A[j, 2], dist[j], j))
            out[i] = cand[0]
    return out


@pytest.mark.parametrize("criterion", ["capsule", "ellipsoid"])
def test_kd_tree_hit_test_equals_brute_force(criterion):
    cloud = canopy.default_cabbage()
    index = hits.build_index(cloud, spacing_m=0.002)
    rng = np.random.default_rng(7)
    a = np.r_[rng.uniform(cloud.min(0) - 0.01, cloud.max(0) + 0.01, size=(300, 3)),
              cloud[rng.integers(0, len(cloud), 300)] + rng.normal(0, 0.004, size=(300, 3))]  # fmt: skip
    a = a[rng.permutation(600)]
    length = np.r_[np.full(400, 0.004), np.full(150, 0.02), np.full(50, 0.15)]  # short .. very long
    d = rng.normal(size=(600, 3))
    b = a + d / np.linalg.norm(d, axis=1, keepdims=True) * length[:, None]
    got = hits.segment_hits(index, a, b, criterion)
    want = _brute_force_hits(cloud, a, b, index.hit_radius_m, criterion)
    np.testing.assert_array_equal(got, want)
    assert (got >= 0).sum() > 100


def test_eq19_ellipsoid_versus_capsule_by_hand():
    # segment of length L = 10 mm, r = 2 mm: Eq 19 accepts a point at distance d from the middle
    # iff 2 sqrt((L/2)^2 + d^2) - L < 2 r, i.e. d < sqrt(r L + r^2) = 4.899 mm
    pts = np.array([[0.0048, 0.0, 0.0], [0.0049, 0.0, 0.01], [0.0019, 0.0, 0.02]])
    index = hits.build_index(pts, hit_radius_m=0.002)
    a = np.array([[0.0, -0.005, 0.0], [0.0, -0.005, 0.01], [0.0, -0.005, 0.02]])
    b = a + [0.0, 0.01, 0.0]
    assert hits.segment_hits(index, a, b, "ellipsoid").tolist() == [0, -1, 2]
    assert hits.segment_hits(index, a, b, "capsule").tolist() == [-1, -1, 2]
    assert hits.hit_radius_for_spacing(0.002) == pytest.approx(np.sqrt(5) * 0.001)


def test_droplet_aimed_straight_down_hits_the_highest_point_below():
    xs = np.arange(0.0, 0.05, 0.002)
    grid = np.array([[x, y] for x in xs for y in xs])
    cloud = np.r_[np.c_[grid, np.full(len(grid), 0.05)], np.c_[grid, np.full(len(grid), 0.10)]]
    index = hits.build_index(cloud, spacing_m=0.002)
    target = [0.02, 0.03]
    for drag in ("stokes", "none"):
        lnd = flight.fly([[*target, 0.3]], [[0.0, 0.0, -5.0]], 300e-6, index, flight.FlightParams(drag=drag))
        assert lnd.fate[0] == flight.PLANT
        hit = cloud[lnd.point_index[0]]
        np.testing.assert_allclose(hit, [*target, 0.10], atol=1e-12)  # the upper layer, right below
        np.testing.assert_allclose(lnd.position_m[0], hit)


def test_deposition_rate_is_zero_without_a_plant():
    rng = np.random.default_rng(0)
    lnd = sweep.simulate_pass(None, 0.2, 50, rng)
    assert np.all(lnd.fate == flight.GROUND) and metrics.deposition_rate(lnd.mass_kg, lnd.on_plant) == 0.0
    far = hits.build_index(canopy.default_cabbage() + [5.0, 0.0, 0.0], spacing_m=0.002)
    lnd = sweep.simulate_pass(far, 0.2, 50, rng)
    assert metrics.deposition_rate(lnd.mass_kg, lnd.on_plant) == 0.0
    np.testing.assert_allclose(lnd.position_m[:, 2], 0.0)


def test_lifecycle_ends_at_rest_and_in_the_air():
    # a droplet at rest in still air with no gravity: speed zero -> REST; one drifting sideways -> AIRBORNE
    params = flight.FlightParams(g_m_s2=0.0, max_time_s=0.05)
    lnd = flight.fly([[0, 0, 0.3], [0, 0, 0.3]], [[0, 0, 0], [1.0, 0, 0]], 300e-6, None, params)
    assert lnd.fate.tolist() == [flight.REST, flight.AIRBORNE]
    assert lnd.time_s[1] == pytest.approx(0.05)
    with pytest.raises(FieldevalError, match="below the ground"):
        flight.fly([[0, 0, -0.1]], [[0, 0, 0]], 300e-6)


# --- metrics (Eq 20-22) ---------------------------------------------------------------------


def test_deposition_rate_eq20_by_hand():
    assert metrics.deposition_rate([1.0, 2.0, 3.0, 4.0], [True, False, True, False]) == pytest.approx(0.4)


def test_cv_eq21_22_by_hand():
    # 6 cloud points, n_cv = 2 -> areas {0,1}, {2,3}, {4,5}; deposits on points 0, 1, 3, 3, 4
    point = np.array([0, 1, 3, 3, 4, -1])
    mass = np.array([1.0, 2.0, 1.0, 1.0, 6.0, 9.0])
    dep = metrics.point_deposit_kg(point, mass, 6)
    np.testing.assert_allclose(dep, [1, 2, 0, 2, 6, 0])
    labels = metrics.area_labels(6, 2)
    np.testing.assert_array_equal(labels, [0, 0, 1, 1, 2, 2])
    w = metrics.area_deposit_kg(dep, labels)
    np.testing.assert_allclose(w, [3, 2, 6])
    # mean 11/3, sample std sqrt(((3-11/3)^2 + (2-11/3)^2 + (6-11/3)^2) / 2) = sqrt(13/3)
    assert metrics.coefficient_of_variation(w) == pytest.approx(np.sqrt(13 / 3) / (11 / 3))
    assert metrics.deposition_cv(point, mass, 6, 2) == pytest.approx(np.sqrt(13 / 3) / (11 / 3))
    assert np.isnan(metrics.coefficient_of_variation([0.0, 0.0]))


def test_area_labels_partition_into_nearly_equal_blocks():
    labels = metrics.area_labels(4505, 100)
    sizes = np.bincount(labels)
    assert len(sizes) == 45 and sizes.max() - sizes.min() <= 1 and np.all(np.diff(labels) >= 0)


def test_deposit_map_sums_the_mass():
    m = metrics.deposit_map_kg(
        [[0.01, 0.01], [0.01, 0.03], [0.5, 0.5]],
        [1.0, 2.0, 4.0],
        np.array([0, 0.02, 0.04]),
        np.array([0, 0.02, 0.04]),
    )
    np.testing.assert_allclose(m, [[1.0, 0.0], [2.0, 0.0]])


# --- sweep, figures, stage, CLI ---------------------------------------------------------------


def test_sweep_is_seeded_row_independent_and_xi_falls_with_height(tmp_path):
    rows = sweep.run(sweep.SweepSpec(heights_m=(0.1, 0.3), droplet_counts=(10, 30), repeats=3, seed=4))
    assert [(r["height_m"], r["droplets"]) for r in rows] == [(0.1, 10), (0.1, 30), (0.3, 10), (0.3, 30)]
    assert all(r["steps"] == 15 and r["repeats"] == 3 for r in rows)
    assert (
        rows[0]["deposition_rate"] > 2 * rows[2]["deposition_rate"] > 0
    )  # lower nozzle -> more on the plant
    assert all(0 < r["deposition_rate"] < 1 and r["cv"] > 0 for r in rows)
    again = sweep.run(sweep.SweepSpec(heights_m=(0.3,), droplet_counts=(30,), repeats=3, seed=4))
    assert again == [rows[3]]
    other = sweep.run(sweep.SweepSpec(heights_m=(0.3,), droplet_counts=(30,), repeats=3, seed=5))
    assert other[0]["deposition_rate"] != rows[3]["deposition_rate"]
    paths = write_outputs(rows, tmp_path, sweep.SweepSpec(seed=4), view_droplets=10)
    assert set(paths) == {
        "csv",
        "fig11_sweep",
        "fig11_height",
        "fig12_top_views",
        "fig13_views",
        "deposit_maps",
    }
    table = pd.read_csv(paths["csv"])
    # the CSV keeps 4 decimals of a fraction (docs/metrics.md, "Precision of the reports")
    np.testing.assert_allclose(table["deposition_rate"], [r["deposition_rate"] for r in rows], rtol=0, atol=5e-5)
    assert all(paths[k].stat().st_size > 10_000 for k in paths if k != "csv")


def test_sweep_rejects_bad_input():
    with pytest.raises(FieldevalError, match="spray height"):
        sweep.run(sweep.SweepSpec(heights_m=(-0.1,), droplet_counts=(10,), repeats=1))
    with pytest.raises(FieldevalError, match="positive integer"):
        sweep.run(sweep.SweepSpec(heights_m=(0.2,), droplet_counts=(0,), repeats=1))
    with pytest.raises(FieldevalError, match="repeats"):
        sweep.run(sweep.SweepSpec(heights_m=(0.2,), droplet_counts=(10,), repeats=0))


def test_sweep_spec_parameters_and_frozen():
    """The spec records its own parameters, derives the nozzle line and cannot be changed."""
    import dataclasses

    spec = sweep.SweepSpec(heights_m=(0.3, 0.1), droplet_counts=(10,), repeats=2, seed=4, speed_m_s=0.5)
    params = spec.parameters("cloud.ply")
    assert params["heights_m"] == [0.3, 0.1] and params["steps"] == 15          # 0.15 s / 0.01 s
    np.testing.assert_allclose(spec.nozzles_m(0.3)[[0, -1], 1], [0.5 * (0.005 - 0.075), 0.5 * (0.145 - 0.075)])
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.seed = 5  # type: ignore[misc]
    with pytest.raises(FieldevalError, match="nozzle speed"):
        sweep.run(dataclasses.replace(spec, speed_m_s=-1.0))


def _plants():
    return pd.DataFrame({"plant_id": [0, 1], "x_min_m": [-0.11, 0.15], "x_max_m": [0.12, 0.33],
                         "y_min_m": [1.40, 2.00], "y_max_m": [1.63, 2.18]})  # fmt: skip


def test_stage_deposition_per_event():
    events = pd.DataFrame({
        "nozzle": [1, 2, 1, 0], "plant_id": [0, 1, 0, None],
        "t_on_ns": [10**9, 2 * 10**9, 3 * 10**9, 4 * 10**9],
        "t_off_ns": [10**9 + 250_000_000, 2 * 10**9 + 200_000_000, 3 * 10**9 + 100_000_000, 4 * 10**9 + 50_000_000],
        "y_start_m": [1.38, 1.98, 3.50, 2.5], "y_end_m": [1.65, 2.20, 3.60, 2.55],
    })  # fmt: skip
    kw = dict(nozzle_height_m=0.3, speed_m_s=1.0, droplets_per_step=20, seed=1)
    res = event_deposition.deposition_for_events(events, _plants(), **kw)
    assert res["n_events"] == 4 and len(res["per_event"]) == 4
    ev = res["per_event"]
    assert [e["steps"] for e in ev] == [25, 20, 10, 5]
    assert 0.05 < ev[0]["deposition_rate"] < 1 and 0.05 < ev[1]["deposition_rate"] < 1 and ev[0]["cv"] > 0
    assert ev[2]["deposition_rate"] == 0.0 and ev[2]["cv"] is None  # sprayed 2 m past its plant
    assert ev[3]["plant_id"] is None and ev[3]["deposition_rate"] == 0.0
    assert res["mean_deposition_rate"] == pytest.approx(np.mean([e["deposition_rate"] for e in ev]))
    assert res["mean_cv"] == pytest.approx(np.mean([ev[0]["cv"], ev[1]["cv"]]))
    # seeded per event: the same event alone gives the same answer
    alone = event_deposition.deposition_for_events(events.iloc[[1]], _plants(), **kw)
    assert alone["per_event"][0] == ev[1]
    json.dumps(res)  # JSON-ready


def test_stage_rejects_bad_tables():
    kw = dict(nozzle_height_m=0.3, speed_m_s=1.0, droplets_per_step=5, seed=0)
    ev = pd.DataFrame(
        {
            "nozzle": [0],
            "plant_id": [7],
            "t_on_ns": [0],
            "t_off_ns": [10**8],
            "y_start_m": [0.0],
            "y_end_m": [0.1],
        }
    )
    with pytest.raises(FieldevalError, match="plant_id 7 not in the plants table"):
        event_deposition.deposition_for_events(ev, _plants(), **kw)
    with pytest.raises(FieldevalError, match="lacks column"):
        event_deposition.deposition_for_events(ev.drop(columns="y_end_m"), _plants(), **kw)
    with pytest.raises(FieldevalError, match="nozzle height"):
        event_deposition.deposition_for_events(ev, _plants(), **{**kw, "nozzle_height_m": -0.2})
    empty = event_deposition.deposition_for_events(ev.iloc[:0], _plants(), **kw)
    assert empty == {"n_events": 0, "mean_deposition_rate": None, "mean_cv": None, "per_event": []}


def _cli(argv):
    parser = argparse.ArgumentParser(prog="fieldeval")
    add_subcommands(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_simulate_writes_json_and_figures(tmp_path, capsys):
    out = tmp_path / "sweep.json"
    assert (
        _cli(
            [
                "spray",
                "simulate",
                "--heights",
                "0.2,0.4",
                "--droplets",
                "10",
                "--repeats",
                "2",
                "--json",
                str(out),
                "--out",
                str(tmp_path / "figs"),
            ]
        )
        == 0
    )
    doc = json.loads(out.read_text())
    assert [r["height_m"] for r in doc["rows"]] == [0.2, 0.4]
    assert doc["parameters"]["steps"] == 15 and doc["parameters"]["flight"]["drag"] == "stokes"
    spec = sweep.SweepSpec(heights_m=(0.2, 0.4), droplet_counts=(10,), repeats=2)
    assert doc["rows"] == json.loads(json.dumps(sweep.run(spec)))
    assert (tmp_path / "figs" / "fig11_sweep.png").is_file()
    assert "height_m" in capsys.readouterr().out


def test_cli_stain_pattern_and_plant_file(tmp_path):
    import cv2

    bw, _, _ = droplets.synthetic_stain_image((150, 150), 40, (2, 5), seed=0)
    cv2.imwrite(str(tmp_path / "wsp.png"), np.where(bw > 0, 40, 230).astype(np.uint8))  # dark stains
    np.save(tmp_path / "plant.npy", canopy.procedural_cabbage(2, n_points=20_000) * 1000.0)  # in mm
    out = tmp_path / "s.json"
    argv = ["spray", "simulate", "--heights", "0.2", "--droplets", "20", "--repeats", "1", "--pattern", "stain",
            "--stain-image", str(tmp_path / "wsp.png"), "--plant", str(tmp_path / "plant.npy"),
            "--plant-scale", "0.001", "--json", str(out)]  # fmt: skip
    assert _cli(argv) == 0
    row = json.loads(out.read_text())["rows"][0]
    assert 0 < row["deposition_rate"] < 1
    with pytest.raises(FieldevalError, match="--stain-image"):
        _cli(["spray", "simulate", "--pattern", "stain"])
    with pytest.raises(FieldevalError, match="spray height"):
        _cli(["spray", "simulate", "--heights", "-0.1"])
