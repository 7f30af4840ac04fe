"""Surface tension (not in the paper): the level set's normals and curvature, the
interface's measures, redistancing, the Laplace jump of a static drop and the rising
bubble of Hysing et al. (2009)."""
import io
import json
import math
import os
import subprocess

import numpy as np
import pytest

from mpisph import metrics
from mpisph import operators as ops
from mpisph import redistance
from mpisph import rising_bubble
from mpisph import surface_tension as st
from mpisph.case import load_case
from mpisph.errors import CaseError
from mpisph.parallel import global_max, global_sum
from mpisph.simulation import Simulation

from conftest import MPI_ENV, PETSc, PYTHON, REPO
from sph_setup import periodic_cloud, periodic_cloud_with_halo

RUNS = os.path.join(REPO, "runs")


def circle_cloud(comm, dim, n, radius, perturb=0.0):
    """A decomposed periodic cloud of the unit box (its halo as ``cloud.halo``) and phi,
    the signed distance to the circle (sphere) of ``radius`` about the box's centre,
    negative inside."""
    cloud, halo = periodic_cloud_with_halo(comm, dim, n, perturb=perturb, seed=3)
    cloud.halo = halo
    phi = np.linalg.norm(cloud.x - 0.5, axis=1) - radius
    return cloud, phi


def with_halo(cloud, owned):
    return np.concatenate((owned, cloud.halo.exchange(owned)))


def kappa_of(cloud, phi):
    gc = ops.corrected_gradients(cloud.geometry, cloud.volume)
    grad, normal = st.level_set_normals(gc, cloud.volume, phi)
    distance = st.distance_to_interface(phi[:cloud.n_owned], grad)
    return st.curvature(gc, cloud.volume, with_halo(cloud, normal), distance)


# -- the curvature ----------------------------------------------------------------------

@pytest.mark.mpi3
@pytest.mark.parametrize("dim,n,perturb,mean_tol,spread_tol", [
    (2, 40, 0.0, 0.005, 0.005),     # measured 0.0024 and 0.0025
    (2, 80, 0.0, 0.0012, 0.0012),   # 0.0006 and 0.0006: second order
    (2, 40, 0.2, 0.002, 0.13),      # a perturbed lattice: 0.0004 and 0.067
    (3, 20, 0.0, 0.001, 0.08),      # a sphere of radius 5 spacings: 0.00003 and 0.058
])
def test_curvature_of_a_circle_and_a_sphere(comm, dim, n, perturb, mean_tol, spread_tol):
    """kappa = div(grad phi / |grad phi|) moved to the interface is (d - 1) / R on the
    particles within 3h of a circle (sphere) of radius R = 0.25, on any rank count."""
    radius = 0.25
    cloud, phi = circle_cloud(comm, dim, n, radius, perturb)
    kappa = kappa_of(cloud, phi)
    band = np.abs(phi[:cloud.n_owned]) < 3.0 * cloud.h
    ratio = kappa[band] * radius / (dim - 1)
    total, count = global_sum(comm, np.array([ratio.sum(), band.sum()]))
    worst = global_max(comm, float(np.max(np.abs(ratio - 1.0), initial=0.0)))
    assert abs(total / count - 1.0) < mean_tol
    assert worst < spread_tol


def test_the_curvature_is_moved_to_the_interface(comm):
    """The divergence of the normal at a particle is the curvature of the level set
    through it, 1 / (R + phi) on concentric circles; curvature() moves it to phi = 0."""
    radius = 0.3
    cloud, phi = circle_cloud(comm, 2, 40, radius)
    gc = ops.corrected_gradients(cloud.geometry, cloud.volume)
    normal = st.level_set_normals(gc, cloud.volume, phi)[1]
    divergence = ops.divergence(gc, cloud.volume, with_halo(cloud, normal))
    owned = phi[:cloud.n_owned]
    band = np.abs(owned) < 3.0 * cloud.h
    assert np.allclose(divergence[band] * (radius + owned[band]), 1.0, atol=0.01)
    moved = st.curvature(gc, cloud.volume, with_halo(cloud, normal), owned)
    assert np.allclose(moved[band] * radius, 1.0, atol=0.01)
    # the same from a level set three times as steep: the distance is phi / |grad phi|
    steep = 3.0 * phi
    grad, normal = st.level_set_normals(gc, cloud.volume, steep)
    distance = st.distance_to_interface(steep[:cloud.n_owned], grad)
    assert np.allclose(distance[band], owned[band], atol=0.01 * cloud.dx)   # 0.003 dx
    again = st.curvature(gc, cloud.volume, with_halo(cloud, normal), distance)
    assert np.allclose(again[band] * radius, 1.0, atol=0.01)
    assert global_max(comm, float(np.max(np.abs(divergence[band] * radius - 1.0),
                                         initial=1.0))) > 0.2   # 3h / R = 0.25 apart


def test_the_normal_is_zero_where_the_level_set_is_flat(comm):
    """A constant phi (a bubble's centre, far from the interface) gives no normal."""
    cloud = periodic_cloud(comm, 2, 20)
    phi = np.full(len(cloud.x), -0.3)
    gc = ops.corrected_gradients(cloud.geometry, cloud.volume)
    grad, normal = st.level_set_normals(gc, cloud.volume, phi)
    assert np.all(normal == 0.0)


# -- the force and the jump -----------------------------------------------------------

def test_the_force_is_the_projections_gradient_of_sigma_kappa_H(comm):
    """a = -sigma kappa (1/rho) grad H in operators.pressure_acceleration's form, zero
    away from the interface, pointing inwards on a circle of phase 0, and with a constant
    kappa the projection's gradient of p = -sigma kappa H (the projection then leaves v*
    as it is)."""
    cloud, phi = circle_cloud(comm, 2, 40, 0.25)
    colour = st.indicator(phi)
    rho = np.where(colour > 0, 1000.0, 100.0)
    kappa = np.full(len(cloud.x), 4.0)
    a = st.acceleration(cloud.geometry, cloud.volume, rho, colour, kappa, 24.5)
    pressure = -24.5 * 4.0 * colour
    gradient = ops.pressure_acceleration(cloud.geometry, cloud.volume, rho, pressure)
    assert np.allclose(a, gradient, atol=1e-9 * np.abs(a).max(initial=1.0))
    owned_phi = phi[:cloud.n_owned]
    far = np.abs(owned_phi) > 3.0 * cloud.h
    assert np.all(a[far] == 0.0)
    radial = np.einsum("ik,ik->i", a, cloud.x[:cloud.n_owned] - 0.5)
    assert np.all(radial[~far] <= 1e-12)


def test_the_pair_terms_take_the_pairs_mean_curvature(comm):
    """With a varying kappa the force and the jump's right-hand side are the pair sums
    with kappa_ij = (kappa_i + kappa_j) / 2, written out pair by pair here; the jump's
    terms cancel in pairs, so their sum over all particles vanishes (equal volumes)."""
    cloud, phi = circle_cloud(comm, 2, 30, 0.25, perturb=0.1)
    colour = st.indicator(phi)
    rho = np.where(colour > 0, 1000.0, 100.0)
    kappa = 4.0 + np.sin(7.0 * cloud.x[:, 0]) * np.cos(5.0 * cloud.x[:, 1])
    g = cloud.geometry
    i, j = g.i, g.j
    pair_kappa = 0.5 * (kappa[i] + kappa[j])
    weight = cloud.volume[j] * 2.0 / (rho[i] + rho[j]) * pair_kappa * (colour[j] - colour[i])
    expected = -2.0 * g.sum_over_j(weight[:, None] * g.grad_w)
    assert np.allclose(st.acceleration(g, cloud.volume, rho, colour, kappa, 2.0), expected,
                       atol=1e-9)
    coefficients = ops.pressure_laplacian_coefficients(g, cloud.volume, np.ones(len(cloud.x)))
    rhs = st.jump_rhs(g, coefficients, colour, kappa)
    assert np.allclose(rhs, g.sum_over_j(coefficients * pair_kappa * (colour[j] - colour[i])),
                       atol=1e-9)
    total = global_sum(comm, np.array([rhs.sum(), np.abs(rhs).sum()]))
    assert abs(total[0]) < 1e-9 * total[1]


def test_capillary_limit():
    """0.25 sqrt(rho_mean h^3 / (2 pi sigma)) (Brackbill et al.); none without sigma."""
    dt = st.capillary_dt(np.array([100.0, 1000.0]), 0.0125, 24.5, 0.25)
    assert dt == pytest.approx(0.25 * math.sqrt(550.0 * 0.0125 ** 3 / (2 * math.pi * 24.5)))
    assert st.capillary_dt(np.array([1.0, 1.0]), 0.1, 0.0, 0.25) == math.inf


# -- the measures and redistancing -------------------------------------------------

@pytest.mark.parametrize("n,tol", [(40, 0.004), (80, 0.0015)])   # measured 0.0019, 0.0005
def test_circularity_of_a_circle(comm, n, tol):
    """The level set's perimeter and area (a smoothed delta of half-width 2h, the area's
    smoothing corrected) give the circularity 1 of a circle of radius 10 and 20 spacings."""
    cloud, phi = circle_cloud(comm, 2, n, 0.25)
    gc = ops.corrected_gradients(cloud.geometry, cloud.volume)
    width = rising_bubble.MEASURE_WIDTH * cloud.h
    length, area = global_sum(comm, np.array(st.interface_measures(gc, cloud.volume, phi, width)))
    assert area - rising_bubble.STEINER * width ** 2 == pytest.approx(math.pi * 0.25 ** 2, rel=1e-4)
    assert length == pytest.approx(2 * math.pi * 0.25, rel=tol)
    assert abs(st.circularity(length, area - rising_bubble.STEINER * width ** 2, 2) - 1) < tol


def stretched(cloud, radius):
    """A level set with the circle's zero set but |grad phi| from 0.2 to 4: what a flow
    makes of a material level set."""
    x = cloud.x - 0.5
    r = np.linalg.norm(x, axis=1)
    angle = np.arctan2(x[:, 1], x[:, 0])
    return (r - radius) * (1.0 + 0.7 * np.sin(3.0 * angle)) * np.exp(3.0 * (r - radius))


@pytest.mark.mpi3
@pytest.mark.parametrize("n", [40, 80])
def test_redistancing_makes_a_stretched_level_set_a_distance(comm, n):
    """redistance.redistanced gives the distance to the circle within the band, to
    0.05 dx rms and 0.3 dx at most (measured 0.029 / 0.13 and 0.017 / 0.22 dx on a
    perturbed lattice), keeps every particle's sign, and the curvature from it is
    within 1% of 1/R (from the stretched level set: 4%)."""
    radius = 0.25
    cloud, halo = periodic_cloud_with_halo(comm, 2, n, perturb=0.2, seed=1)
    cloud.halo = halo
    phi = stretched(cloud, radius)
    exact = np.linalg.norm(cloud.x - 0.5, axis=1) - radius
    band = 9.0 * cloud.h
    n_owned = cloud.n_owned
    pairs = _pairs(cloud)
    box = _unit_box(2)
    redistanced = redistance.redistanced(comm, pairs, cloud.x, phi, n_owned, cloud.h, box, band)
    assert np.array_equal(redistanced < 0, phi[:n_owned] < 0)
    inside = np.abs(exact[:n_owned]) < 0.9 * band
    error = (redistanced - exact[:n_owned])[inside] / cloud.dx
    sums = global_sum(comm, np.array([np.sum(error ** 2), inside.sum()]))
    assert math.sqrt(sums[0] / sums[1]) < 0.05
    assert global_max(comm, float(np.max(np.abs(error), initial=0.0))) < 0.3
    # outside the band the level set keeps its sign and is at least the band in size
    outside = np.abs(exact[:n_owned]) > 1.2 * band
    assert np.all(np.abs(redistanced[outside]) >= band)
    kappa = kappa_of(cloud, with_halo(cloud, redistanced))
    near = np.abs(exact[:n_owned]) < 3.0 * cloud.h
    total, count = global_sum(comm, np.array([kappa[near].sum() * radius, near.sum()]))
    assert abs(total / count - 1.0) < 0.01


def wound_up(cloud, radius):
    """A level set with the circle's zero set, the distance within 1.5h of it, and what a
    bubble's circulation leaves of a material level set beyond: inside, the interface's
    small values (-0.01 to -0.02) across the whole bubble; outside, a level set five
    times too steep."""
    r = np.linalg.norm(cloud.x - 0.5, axis=1)
    exact = r - radius
    near = np.abs(exact) < 1.5 * cloud.h
    inside = -0.01 - 0.01 * np.cos(20.0 * r)
    return np.where(near, exact, np.where(exact < 0.0, inside, 5.0 * exact)), exact


@pytest.mark.mpi3
def test_far_field_redistancing_keeps_the_interface_and_unwinds_the_rest(comm):
    """redistance.far_field_redistanced (surface_tension.redistance_every) on a wound-up
    level set: within keep = 1.5 h of the interface every particle keeps its phi exactly,
    beyond it phi is the distance to the circle to 0.3 dx (measured 0.08 dx), every sign
    is kept, and the mean curvature within 3h of the interface from the result is within
    1% of 1/R (measured kappa R = 1.0002; from the wound-up level set 1.75).  The same on
    1, 2 and 3 ranks."""
    radius = 0.25
    cloud, halo = periodic_cloud_with_halo(comm, 2, 40, perturb=0.2, seed=1)
    cloud.halo = halo
    phi, exact = wound_up(cloud, radius)
    n = cloud.n_owned
    out = redistance.far_field_redistanced(comm, _pairs(cloud), cloud.x, phi, n, cloud.h,
                                           _unit_box(2), 1.5)
    assert np.array_equal(out < 0, phi[:n] < 0)
    kept = np.abs(exact[:n]) < 1.4 * cloud.h
    assert np.array_equal(out[kept], phi[:n][kept])
    far = (np.abs(exact[:n]) > 1.6 * cloud.h) & (np.abs(exact[:n]) < 7.0 * cloud.h)
    assert global_sum(comm, float(far.sum())) > 500
    assert global_max(comm, float(np.max(np.abs(out - exact[:n])[far], initial=0.0))) \
        < 0.3 * cloud.dx
    near = np.abs(exact[:n]) < 3.0 * cloud.h

    def mean_kappa_r(level_set):
        kappa = kappa_of(cloud, with_halo(cloud, level_set))
        total, count = global_sum(comm, np.array([kappa[near].sum() * radius, near.sum()]))
        return total / count

    assert abs(mean_kappa_r(out) - 1.0) < 0.01
    assert abs(mean_kappa_r(phi[:n]) - 1.0) > 0.1


def test_interface_points_lie_on_the_interface_once(comm):
    """One point per crossing pair (phi_i < 0 <= phi_j) within 1.5h, on the zero of phi
    interpolated along the pair: on a straight interface exactly on it, and no pair
    gives two points (its two listings have opposite signs)."""
    cloud = periodic_cloud(comm, 2, 30, perturb=0.2, seed=5)
    phi = cloud.x[:, 1] - 0.4321 + 0.1 * (cloud.x[:, 0] - 0.5)   # a straight line
    points = redistance.interface_points(_pairs(cloud), cloud.x, phi, cloud.h)
    assert global_sum(comm, float(len(points))) > 0
    assert np.allclose(points[:, 1] - 0.4321 + 0.1 * (points[:, 0] - 0.5), 0.0, atol=1e-12)
    everything = np.concatenate(comm.allgather(points))
    rounded = np.round(everything, 12)
    assert len(np.unique(rounded, axis=0)) == len(rounded)


def test_periodic_images_of_the_points():
    """A point near a periodic face gets its image beyond the opposite one."""
    box = _unit_box(2)
    points = np.array([[0.02, 0.5], [0.5, 0.5], [0.99, 0.995]])
    out = redistance.with_periodic_images(points, box, 0.05)
    assert any(np.allclose(p, [1.02, 0.5]) for p in out)
    assert any(np.allclose(p, [-0.01, 0.995]) for p in out)
    assert any(np.allclose(p, [-0.01, -0.005]) for p in out)   # the corner's
    assert not any(np.allclose(p, [1.5, 0.5]) for p in out)


def test_distance_across_a_periodic_face(comm):
    """A circle through the face x = 0 of a periodic box: particles near x = 1 see the
    part of it beyond the face."""
    radius = 0.2
    cloud = periodic_cloud(comm, 2, 40)
    centre = np.array([0.02, 0.5])
    d = cloud.x - centre
    d[:, 0] -= np.rint(d[:, 0])   # the nearest image of the centre
    exact = np.linalg.norm(d, axis=1) - radius
    phi = exact * 2.0   # a level set twice too steep
    band = 6.0 * cloud.h
    out = redistance.redistanced(comm, _pairs(cloud), cloud.x, phi, cloud.n_owned, cloud.h,
                                 _unit_box(2), band)
    inside = np.abs(exact[:cloud.n_owned]) < 0.8 * band
    assert global_max(comm, float(np.max(np.abs(out - exact[:cloud.n_owned])[inside],
                                         initial=0.0))) < 0.1 * cloud.dx


def _pairs(cloud):
    from mpisph.kernel import SUPPORT
    from mpisph.neighbours import find_pairs
    return find_pairs(cloud.x, cloud.n_owned, SUPPORT * cloud.h)


def _unit_box(dim):
    from mpisph.domain import Box
    return Box(np.zeros(dim), np.ones(dim), (True,) * dim)


# -- the case ----------------------------------------------------------------------

def test_the_case_checks_surface_tension():
    """sigma needs an interface and a momentum equation; it cannot be negative; the
    rising-bubble benchmark loads in 2D and in 3D."""
    with pytest.raises(CaseError, match="surface_tension.coefficient.*needs two phases"):
        load_case(os.path.join(RUNS, "taylor_green.toml"), ["surface_tension.coefficient=1.0"])
    with pytest.raises(CaseError, match="surface_tension.coefficient"):
        load_case(os.path.join(RUNS, "static_drop.toml"), ["surface_tension.coefficient=-1.0"])
    with pytest.raises(CaseError, match="flow.prescribed"):
        load_case(os.path.join(RUNS, "reversed_vortex.toml"), ["surface_tension.coefficient=1.0"])
    case = load_case(os.path.join(RUNS, "rising_bubble.toml"), [])
    assert case.surface_tension.coefficient == 24.5
    assert case.time.capillary_factor == 0.25
    case = load_case(os.path.join(RUNS, "rising_bubble_3d.toml"), [])
    assert case.dimension == 3 and case.analytic.kind == "rising_bubble"
    with pytest.raises(CaseError, match="surface_tension.redistance_every.*coefficient > 0"):
        load_case(os.path.join(RUNS, "two_phase_hydrostatic.toml"),
                  ["surface_tension.redistance_every=10"])
    with pytest.raises(CaseError, match="surface_tension.redistance_keep"):
        load_case(os.path.join(RUNS, "static_drop.toml"), ["surface_tension.redistance_keep=0"])


def test_the_capillary_limit_sets_the_step(comm, mpi_tmp_path):
    """The static drop's adaptive step is the capillary limit once the viscous one is
    lifted (the implicit viscous step; at dx = 1/40 the explicit one is below it)."""
    case = load_case(os.path.join(RUNS, "static_drop.toml"),
                     ["time.max_steps=1", 'viscosity.scheme="implicit"'])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        limits = sim.dt_limits(0.0)
        assert limits["capillary"] == pytest.approx(st.capillary_dt(
            np.array([100.0, 1000.0]), 0.025, 24.5, 0.25))
        assert "viscous" not in limits and sim.stable_dt(0.0) == limits["capillary"]


# -- the static drop ----------------------------------------------------------------

def drop_pressure_jump(comm, particles, radius, h):
    """Collective: mean p within R - 3h less mean p beyond R + 3h."""
    r = np.linalg.norm(particles["x"] - 0.5, axis=1)
    p = particles["p"]
    inner, outer = r < radius - 3 * h, r > radius + 3 * h
    sums = global_sum(comm, np.array([p[inner].sum(), inner.sum(), p[outer].sum(), outer.sum()]))
    return sums[0] / sums[1] - sums[2] / sums[3]


@pytest.mark.mpi3
def test_static_drop_holds_the_laplace_pressure(comm, mpi_tmp_path):
    """runs/static_drop.toml (density 100 in 1000, R = 10 spacings) for 100 steps: the
    pressure inside is higher by sigma / R to 1% (measured 0.2%) and the parasitic
    currents stay below 2e-5 (measured 4e-6 at t = 0.5; with the force in v* instead of
    the jump: 0.024 and two thirds of the jump, surface_tension.py)."""
    case = load_case(os.path.join(RUNS, "static_drop.toml"), ["time.max_steps=100"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        sim.run()
        jump = drop_pressure_jump(comm, sim.particles, 0.25, case.h)
        speed = sim.peak_speed
    assert jump == pytest.approx(24.5 / 0.25, rel=0.01)
    assert speed < 2e-5


# -- the rising bubble ----------------------------------------------------------------

def test_benchmark_figures_of_a_history():
    """The greatest rise velocity at the parabola's vertex, the least circularity of the
    rows that measured it, the centroid at t = 3 interpolated."""
    t = np.linspace(0.0, 3.0, 301)
    velocity = 0.25 - (t - 0.9) ** 2
    centroid = 0.5 + 0.2 * t
    roundness = np.full_like(t, np.nan)
    roundness[::10] = 1.0 - 0.1 * np.exp(-(t[::10] - 1.9) ** 2)
    figures = rising_bubble.benchmark_figures(np.column_stack((t, centroid, velocity, roundness)))
    assert figures["rise_velocity_max"] == pytest.approx(0.25, abs=1e-12)
    assert figures["time_rise_velocity_max"] == pytest.approx(0.9, abs=1e-9)
    assert figures["circularity_min"] == pytest.approx(0.9, abs=1e-3)
    assert figures["time_circularity_min"] == pytest.approx(1.9, abs=0.05)
    assert figures["centroid_t3"] == pytest.approx(1.1)
    errors = rising_bubble.reference_errors(figures, {
        "circularity_min": np.array([0.9013]), "time_circularity_min": np.array([1.9041]),
        "rise_velocity_max": np.array([0.2417]), "time_rise_velocity_max": np.array([0.9213]),
        "centroid_t3": np.array([1.0813])})
    assert errors["rise_velocity_max_error"] == pytest.approx(abs(0.25 - 0.2417) / 0.2417)
    assert errors["centroid_t3_reference"] == 1.0813


def test_second_maximum_of_test_case_2s_rise_velocity():
    """Two peaks, 0.25 at t = 0.75 and 0.24 at t = 2.05 with a dip between and a fall
    below the dip after the second: the second at its vertex; none while the velocity is
    still rising where the search ends, or with a single peak (test case 1's shape)."""
    t = np.linspace(0.0, 3.0, 601)
    two_peaks = np.where(t < 1.4, 0.25 - 0.2 * (t - 0.75) ** 2, 0.24 - 0.05 * (t - 2.05) ** 2)
    two_peaks = np.where(t > 2.05, 0.24 - 0.5 * (t - 2.05) ** 2, two_peaks)
    assert two_peaks[np.searchsorted(t, 2.39)] < two_peaks[np.searchsorted(t, 1.4)]
    value, when = rising_bubble.second_maximum(t, two_peaks, 2.06)
    # the parabola through three samples of a peak ten times steeper on its right side
    assert value == pytest.approx(0.24, abs=2e-6)
    assert when == pytest.approx(2.05, abs=0.005)
    rising = t < 1.9
    assert math.isnan(rising_bubble.second_maximum(t[rising], two_peaks[rising], 2.06)[0])
    one_peak = 0.25 - 0.02 * (t - 0.9) ** 2
    assert math.isnan(rising_bubble.second_maximum(t, one_peak, 2.06)[0])
    errors = rising_bubble.reference_errors({"rise_velocity_max2": value,
                                             "time_rise_velocity_max2": when},
                                            {"rise_velocity_max2": np.array([0.2393]),
                                             "time_rise_velocity_max2": np.array([2.06])})
    assert errors["rise_velocity_max2_error"] == pytest.approx(abs(value - 0.2393) / 0.2393)


@pytest.mark.serial
@pytest.mark.parametrize("case_file, rtol", [("rising_bubble.toml", "1e-12"),
                                             ("rising_bubble_case2.toml", "1e-10")])
def test_rising_bubble_is_rank_invariant(tmp_path, case_file, rtol):
    """runs/rising_bubble.toml (test case 1, the explicit viscous step) and
    runs/rising_bubble_case2.toml (test case 2, the implicit step of the coupled whole
    stress, the PPE's density-invariance term) at dx = 1/40 for 30 steps on 1, 2 and 3
    ranks (solvers' rtol 1e-12, but test case 2's PPE at its case's 1e-10: by CG, at
    densities 1000 / 1, it stops on round-off's floor at a true residual of 5e-11, with
    DIVERGED_INDEFINITE_PC; the level set redistanced at steps 10, 20 and 30): the
    centroid, rise velocity and circularity histories agree to 1e-8 (test case 2's
    measured to 1.5e-13)."""
    histories = []
    for n in (1, 2, 3):
        out = tmp_path / f"n{n}"
        run = subprocess.run(
            ["mpirun", "-n", str(n), PYTHON, "-m", "mpisph", os.path.join(RUNS, case_file),
             "-o", str(out), "--set", "particles.spacing=0.025", "--set", "time.max_steps=30",
             "--set", f"solver.rtol={rtol}", "--set", "viscosity.rtol=1e-12",
             "--set", "output.every=0"],
            capture_output=True, text=True, cwd=REPO, timeout=300, env=dict(os.environ, **MPI_ENV))
        assert run.returncode == 0, run.stderr
        m = json.loads((out / "summary.json").read_text())["metrics"]
        histories.append((np.array([m["history_centroid"], m["history_rise_velocity"]]),
                          np.array(m["history_circularity"])))
    (reference, roundness) = histories[0]
    assert reference[1, -1] > 0.01   # it has started to rise
    for other, other_roundness in histories[1:]:
        assert np.allclose(other, reference, rtol=0, atol=1e-8)
        assert np.allclose(other_roundness, roundness, rtol=0, atol=1e-8)


@pytest.mark.serial
@pytest.mark.validation   # make validate, not make test: minutes on one core
def test_oscillating_drop_swings_at_lambs_period(comm, tmp_path):
    """runs/oscillating_drop.toml at dx = 1/40 (R = 10 spacings) to t = 0.16: the n = 2
    mode's second moment sum V (x^2 - y^2) first crosses zero within 15% of Lamb's quarter
    period 0.1134 (measured 0.1265, 11.6% long at R = 10 spacings: the smeared force
    slows it, README, surface tension)."""
    case = load_case(os.path.join(RUNS, "oscillating_drop.toml"),
                     ["time.end=0.16", "output.every=5"])
    with Simulation(comm, case, str(tmp_path), PETSc, overwrite=True, out=io.StringIO()) as sim:
        sim.run()
    from mpisph.io import read_snapshot
    import glob as globbing
    times, moments = [], []
    for path in sorted(globbing.glob(os.path.join(str(tmp_path), "snapshots", "step_*.h5"))):
        snap = read_snapshot(path)
        drop = snap["phase"] == 0
        times.append(snap["attrs"]["time"])
        moments.append(metrics.drop_mode_moment(snap["x"][drop],
                                                snap["mass"][drop] / snap["rho"][drop]))
    assert moments[0] > 0.005
    crossing = metrics.zero_crossings(times, moments)[0]
    quarter = 0.25 * metrics.lamb_period(2, 1.0, 1.0, 1.0, 0.25)
    assert abs(crossing / quarter - 1.0) < 0.15


def test_redistancing_keeps_a_coarse_bubble_rising(comm, mpi_tmp_path):
    """runs/rising_bubble.toml at dx = 1/20 (the radius 5 spacings, 800 particles, 20 s)
    to t = 2.75 with surface_tension.redistance_every = 10: the bubble's circulation no
    longer slows it late.  Its rise velocity at t = 2.75 measured 0.2021, 5.3% above
    Hysing et al.'s 0.192 (their curve as Lethe digitised it) and 0.77 of its own
    greatest (theirs 0.79); without the redistancing 0.1641, 15% below, and 0.64.  The
    bounds: within 8% of 0.192 and at least 0.72 of the greatest.  On 1 and 2 ranks, the
    volumes kept."""
    case = load_case(os.path.join(RUNS, "rising_bubble.toml"),
                     ["particles.spacing=0.05", "time.end=2.75", "output.every=0",
                      "surface_tension.redistance_every=10"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        summary = sim.run()
    m = summary["metrics"]
    assert m["max_volume_deviation"] < 1e-10
    t, v = np.array(m["history_time"]), np.array(m["history_rise_velocity"])
    assert abs(t[-1] - 2.75) < 1e-12
    assert abs(v[-1] / 0.192 - 1.0) < 0.08
    assert v[-1] / v.max() > 0.72


@pytest.mark.serial
@pytest.mark.validation   # make validate, not make test: minutes on one core
def test_rising_bubble_against_hysing_at_dx_1_40(comm, tmp_path):
    """runs/rising_bubble.toml at dx = 1/40 (the bubble's radius 10 spacings) to t = 3
    (2,112 steps, about 70 s) against Hysing et al.'s test case 1 (TP2D, h = 1/640), with
    the whole viscous stress (viscosity.stress = "full") and the level set redistanced
    every 10 steps (the case's): measured the least circularity 0.8954 at t = 1.875
    (0.66% and 1.5% off), the greatest rise velocity 0.2528 at t = 0.911 (4.6% and 1.1%),
    the centroid at t = 3 1.0863 (0.46%; 0.8% low without the redistancing); dx = 1/80
    in the README.  The bounds are about 1.5 times those: with eq. (7) alone the
    circularity is 4.4% off (0.8613; by CG 0.8616), and the test fails."""
    case = load_case(os.path.join(RUNS, "rising_bubble.toml"),
                     ["particles.spacing=0.025", "output.every=0"])
    with Simulation(comm, case, str(tmp_path), PETSc, overwrite=True, out=io.StringIO()) as sim:
        m = sim.run()["metrics"]
    assert m["max_volume_deviation"] < 1e-10
    assert abs(m["circularity_initial"] - 1.0) < 0.004
    assert m["circularity_min_error"] < 0.01
    assert m["time_circularity_min_error"] < 0.065
    assert m["rise_velocity_max_error"] < 0.06
    assert m["time_rise_velocity_max_error"] < 0.025
    assert m["centroid_t3_error"] < 0.007


def test_rising_bubble_in_3d_starts_as_the_benchmark_does(comm, mpi_tmp_path):
    """runs/rising_bubble_3d.toml (Adelsberger et al. 2014: test case 1 in 3D, no-slip
    walls) at dx = 1/20 (16,000 particles, the radius 5 spacings) to t = 0.25, 47 steps:
    the volumes kept, the circularity not measured (2D only), and the rise velocity and
    centroid at t = 0.25 against group DROPS's series (0.215784 and 0.529796 there, in
    Lethe's copy, runs/data/adelsberger2014_case1.csv): measured 4.2% low and 1.1% high
    (the rear's particles that switch phase move the centroid up; 3.8% low without the
    case's redistancing every 10 steps); the bounds about 1.5 times those.  On 1 and 2 ranks.  The whole run: README, rising bubble in 3D."""
    case = load_case(os.path.join(RUNS, "rising_bubble_3d.toml"),
                     ["particles.spacing=0.05", "time.end=0.25", "output.every=0"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        summary = sim.run()
    m = summary["metrics"]
    assert m["max_volume_deviation"] < 1e-10
    assert m["history_circularity"] == [] and "circularity_min" not in m
    assert abs(m["history_time"][-1] - 0.25) < 1e-12
    velocity, centroid = m["history_rise_velocity"][-1], m["history_centroid"][-1]
    assert abs(velocity - 0.215784) / 0.215784 < 0.06
    assert abs(centroid - 0.529796) / 0.529796 < 0.017
    assert m["rise_velocity_max_reference"] == 0.357013   # the reference file's first row
    if comm.rank == 0:   # the figure: the middle slice x-z, no circularity panel
        from mpisph import plot
        figure = os.path.join(str(mpi_tmp_path), "rising_bubble_3d.png")
        plot.rising_bubble_figure(str(mpi_tmp_path), figure, case)
        assert os.path.getsize(figure) > 10_000


@pytest.mark.serial
def test_rising_bubble_case_2_at_dx_1_40(comm, tmp_path):
    """runs/rising_bubble_case2.toml (Hysing et al.'s test case 2: density 1000 / 1,
    viscosity 10 / 0.1) at dx = 1/40 to t = 3 (477 steps, about 30 s): the implicit step
    of the coupled whole stress, the PPE's density-invariance term and the level set
    redistanced every 10 steps, against TP2D's two maxima of the rise velocity and its
    centroid at t = 3.  Measured with the case's CG (session 28): the first maximum 0.2557
    at t = 0.765 (2.2% and 4.6% off 0.2502 at 0.7317), the second 0.2432 at 1.944 (1.6%
    and 5.6% off 0.2393 at 2.06), the centroid 1.1401 (0.22% off 1.1376).  The second
    maximum lies in the late flow's scatter: GMRES, whose true residual stayed up to
    3,400 times above rtol, gave 0.2412 (0.8%) and 0.2422 (1.2%) re-run, CG at 1/80
    0.2378 (0.6%), and without the redistancing 0.2543 (6.3%; by CG as by GMRES), which
    the bound of 1.5 times the measured 1.6% still fails (it was twice GMRES's 0.8% until
    the switch to CG).  The other bounds about 1.5 times the measured (the centroid's the
    variants': 0.2-0.35% with rtol 1e-8 or two ranks, before the redistancing).  Without
    the density-invariance term and the redistancing this run broke down at t = 2.945 (a
    particle at 123; README): the fastest particle stays below 1.5 (measured 0.78) and the
    bubble deforms more than test case 1's (least circularity 0.73 against 0.90)."""
    case = load_case(os.path.join(RUNS, "rising_bubble_case2.toml"),
                     ["particles.spacing=0.025", "output.every=0"])
    with Simulation(comm, case, str(tmp_path), PETSc, overwrite=True, out=io.StringIO()) as sim:
        m = sim.run()["metrics"]
    assert m["max_volume_deviation"] < 1e-10
    assert m["rise_velocity_max_error"] < 0.04
    assert m["time_rise_velocity_max_error"] < 0.1
    assert m["rise_velocity_max2_error"] < 0.025
    assert m["time_rise_velocity_max2_error"] < 0.15
    assert m["centroid_t3_error"] < 0.005
    assert m["circularity_min"] < 0.85
    speeds = metrics.read_columns(os.path.join(str(tmp_path), "diagnostics.csv"))["max_speed"]
    assert np.nanmax(speeds) < 1.5
