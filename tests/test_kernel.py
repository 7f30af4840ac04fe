"""Morris quintic kernel, eq. (9): normalisation, derivative, compact support."""
import numpy as np
import pytest

from mpisph import kernel


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_integral_is_one(dim):
    h = 0.37
    # radial quadrature: integral of W over R^d = S_d * int_0^{3h} W(r) r^(d-1) dr,
    # piecewise polynomial, so Gauss-Legendre on each unit interval of R is exact.
    nodes, weights = np.polynomial.legendre.leggauss(12)
    total = 0.0
    for a in range(3):
        R = a + 0.5 * (nodes + 1.0)
        r = R * h
        total += np.sum(0.5 * h * weights * kernel.value(r, h, dim) * r ** (dim - 1))
    surface = {1: 2.0, 2: 2.0 * np.pi, 3: 4.0 * np.pi}[dim]
    assert abs(surface * total - 1.0) < 1e-10


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_derivative_matches_finite_differences(dim):
    h = 0.8
    r = np.linspace(0.01, 3.2 * h, 400)
    eps = 1e-6
    fd = (kernel.value(r + eps, h, dim) - kernel.value(r - eps, h, dim)) / (2 * eps)
    scale = np.abs(kernel.derivative(r, h, dim)).max()
    assert np.abs(kernel.derivative(r, h, dim) - fd).max() < 1e-7 * scale


def test_gradient_is_radial_derivative():
    rng = np.random.default_rng(1)
    dx = rng.uniform(-2, 2, size=(50, 3))
    r = np.linalg.norm(dx, axis=1)
    h = 1.0
    g = kernel.gradient(dx, r, h, 3)
    eps = 1e-6
    for a in range(3):
        e = np.zeros(3)
        e[a] = eps
        fd = (kernel.value(np.linalg.norm(dx + e, axis=1), h, 3)
              - kernel.value(np.linalg.norm(dx - e, axis=1), h, 3)) / (2 * eps)
        assert np.allclose(g[:, a], fd, atol=1e-8)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_zero_beyond_support(dim):
    h = 0.5
    r = np.array([3.0 * h, 3.0 * h + 1e-12, 4 * h, 100.0])
    assert np.all(kernel.value(r, h, dim) == 0.0)
    assert np.all(kernel.derivative(r, h, dim) == 0.0)
    assert kernel.value(np.array([2.999 * h]), h, dim)[0] > 0.0


def test_one_dimensional_constant_is_corrected():
    # the paper prints 120/h: the correct a_1 is 1/(120 h)
    assert kernel.normalisation(1, 2.0) == pytest.approx(1.0 / 240.0)
