"""The observer's transition e^{S h} in closed form (no scipy): equal to the matrix exponential."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest

from labctl.core.observer import discretise, gpio_gains, shift_transition

RNG = np.random.default_rng(15)
CASES = [
    (float(RNG.uniform(0.3, 10.0)), float(RNG.uniform(1.0, 200.0)), int(RNG.integers(1, 5)), float(RNG.uniform(1e-4, 0.05)))
    for _ in range(40)
]


def _shift(n: int) -> np.ndarray:
    return np.diag(np.ones(n - 1), 1)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6])
def test_closed_form_equals_the_series(n):
    """Σ_{k<n} (S h)ᵏ / k! by matrix powers, and the semigroup law e^{S a} e^{S b} = e^{S (a+b)}."""
    for h in (1e-4, 0.005, 0.1, 1.0, 3.0):
        series = sum(np.linalg.matrix_power(_shift(n) * h, k) / math.factorial(k) for k in range(n))
        assert np.max(np.abs(shift_transition(n, h) - series)) <= 1e-12 * max(1.0, np.max(np.abs(series)))
    product = shift_transition(n, 0.3) @ shift_transition(n, 0.7)
    assert np.allclose(product, shift_transition(n, 1.0), rtol=1e-13, atol=1e-13)


@pytest.mark.skipif(importlib.util.find_spec("scipy") is None, reason="scipy not installed (no longer a dependency)")
@pytest.mark.parametrize(("zeta", "omega", "m", "h"), CASES)
def test_discretisation_equals_scipy_expm(zeta, omega, m, h):
    """The whole (Ad, Bd) design matches the former scipy.linalg.expm path to 1e-12 (relative)."""
    from scipy.linalg import expm

    gains = gpio_gains(zeta, omega, m)
    n = len(gains)
    reference_phi = expm(_shift(n) * h)
    assert np.max(np.abs(shift_transition(n, h) - reference_phi)) <= 1e-12
    ad, bd = discretise(gains, h)
    c = np.zeros(n)
    c[0] = 1.0
    q = np.real(np.poly(np.exp(np.roots(np.concatenate([[1.0], gains])) * h)))
    q_of_phi = sum(coef * np.linalg.matrix_power(reference_phi, n - i) for i, coef in enumerate(q))
    observability = np.vstack([c @ np.linalg.matrix_power(reference_phi, i) for i in range(n)])
    gain = q_of_phi @ np.linalg.solve(observability, np.eye(n)[-1])
    scale = max(1.0, float(np.max(np.abs(gain))))
    assert np.max(np.abs(ad - (reference_phi - np.outer(gain, c)))) <= 1e-12 * scale
    assert np.max(np.abs(bd[:, 1] - gain)) <= 1e-12 * scale
