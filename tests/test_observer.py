"""GPIO observers (eqs. 11, 13, 21, 23) discretised exactly for the tick."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labctl.core.observer import DiscreteGPIO, continuous_matrices, gpio_gains
from labctl.errors import ConfigurationError

H = 0.005


def _run(obs: DiscreteGPIO, disturbance, seconds: float, b_of_t=lambda t: 0.3 * math.sin(2 * t)):
    """Integrate the true channel e' = b + Φ(t) finely and feed the observer at every tick."""
    n = int(round(seconds / H))
    fine = 20
    e, x = 0.0, obs.initial(0.0)
    est, truth = [], []
    for k in range(n):
        t = k * H
        b = b_of_t(t)
        x = obs.step(x, b, e)
        for j in range(fine):
            e += (b + disturbance(t + j * H / fine)) * H / fine
        est.append(x[1])
        truth.append(disturbance(t + H))
    return np.array(est), np.array(truth)


def test_gains_match_eq13_and_eq23():
    assert gpio_gains(7.0, 40.0) == pytest.approx((560.0, 1600.0))
    assert gpio_gains(4.0, 30.0) == pytest.approx((240.0, 900.0))


def test_higher_order_poles_are_placed():
    gains = gpio_gains(4.0, 30.0, extended_states=3)
    f, _ = continuous_matrices(gains)
    poles = np.sort_complex(np.linalg.eigvals(f))
    wanted = np.sort_complex(np.concatenate([np.roots([1, 240, 900]), [-30.0, -30.0]]))
    assert np.allclose(poles, wanted, rtol=1e-3, atol=1e-2)


@pytest.mark.parametrize("zeta,omega", [(7.0, 40.0), (4.0, 30.0), (20.0, 200.0)])
def test_discrete_observer_is_stable_at_paper_gains(zeta, omega):
    obs = DiscreteGPIO.design(zeta, omega, H)
    assert obs.spectral_radius() < 1.0
    # forward Euler would not be: the fast pole times h leaves the unit circle
    fast = max(abs(np.roots([1, 2 * zeta * omega, omega**2])))
    if fast * H > 2.0:
        euler = np.eye(2) + H * continuous_matrices(gpio_gains(zeta, omega))[0]
        assert max(abs(np.linalg.eigvals(euler))) > 1.0


def test_discrete_poles_are_exact():
    obs = DiscreteGPIO.design(7.0, 40.0, H)
    continuous = np.roots([1, 560, 1600])
    assert np.allclose(np.sort(np.abs(np.linalg.eigvals(np.array(obs.ad)))), np.sort(np.exp(continuous * H)))


@pytest.mark.parametrize("zeta,omega", [(7.0, 40.0), (4.0, 30.0)])
def test_converges_to_constant_disturbance(zeta, omega):
    obs = DiscreteGPIO.design(zeta, omega, H)
    est, truth = _run(obs, lambda t: 0.08, 5.0)
    assert est[-1] == pytest.approx(0.08, abs=1e-6)


def test_ramp_lag_with_one_extended_state_is_2zeta_a_over_omega():
    zeta, omega, a = 4.0, 30.0, 0.02
    obs = DiscreteGPIO.design(zeta, omega, H)
    est, truth = _run(obs, lambda t: a * t, 8.0)
    lag = truth[-1] - est[-1]
    assert lag == pytest.approx(2 * zeta * a / omega, rel=0.05)


def test_ramp_tracked_without_lag_with_two_extended_states():
    a = 0.02
    obs = DiscreteGPIO.design(4.0, 30.0, H, extended_states=2)
    est, truth = _run(obs, lambda t: a * t, 8.0)
    assert abs(truth[-1] - est[-1]) < 0.05 * (2 * 4.0 * a / 30.0)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_parameters_rejected(bad):
    with pytest.raises(ConfigurationError):
        DiscreteGPIO.design(bad, 30.0, H)
    with pytest.raises(ConfigurationError):
        DiscreteGPIO.design(4.0, bad, H)
    with pytest.raises(ConfigurationError):
        DiscreteGPIO.design(4.0, 30.0, bad)
