"""One channel's discrete-time loop as state-space matrices: plant, controller, closed loop.

Linearisation (what is assumed): after the input decoupling u = −A_n⁻¹ r (leader, eq. 24) or
u = B_ij⁻¹ r (follower, eq. 14) each channel c is an integrator ė_c = ν_c + Φ_c driven by the
virtual input b_c = (A_n u)_c or (−B_ij u)_c, held over the tick. The motor lag acts on the
wheel speeds, i.e. on (v, ω) linearly, so with A_n(θ) or B_ij(η) frozen over the loop's time
scale (θ and η change far slower than the ~7 Hz dynamics analysed here) the realised input is
ν_c = scale · lag(delay(b_c)): the same first-order lag τ [s], the same command delay D [ticks]
and the same wheel-speed scale for every channel. Wheel saturation, slip and slopes are
disturbances (in Φ_c), not part of the linear loop; the two channels are decoupled.

Time convention (as labctl.sim.experiment and the daemon): e_k is measured at t = k·h, the
command b_k is computed from e_k and the observer state x_k, sent, and — after D ticks of
command delay — held by the plant over one tick. The observer advances with the command it
sent: x_{k+1} = Ad x_k + Bd (b_k, e_k) (labctl.core.observer), so the loop broken at the plant
input has the controller's own b inside the controller.

The plant is the continuous one (a real robot). The simulator (labctl.sim.plant) integrates it in
``substeps`` steps per tick with the wheel speed at the end of each step, a little less lag: with
its default 2 substeps the paper's m = 3 leader has ρ ≈ 0.99997 instead of 1.0066 (still
oscillating, on the nonlinear floor); with 20 substeps it agrees with this model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labctl.core.control import pi_gains
from labctl.core.observer import DiscreteGPIO


@dataclass(frozen=True)
class StateSpace:
    """x_{k+1} = a x_k + b u_k, y_k = c x_k + d u_k (single input, single output)."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: float = 0.0

    def transfer(self) -> tuple[np.ndarray, np.ndarray]:
        """(numerator, denominator) polynomials in z of c (zI − a)⁻¹ b + d.

        Uses det(zI − a + b c) = det(zI − a) · (1 + c (zI − a)⁻¹ b), exact for a SISO system.
        """
        den = np.poly(self.a) if self.a.size else np.ones(1)
        num = (np.poly(self.a - np.outer(self.b, self.c)) - den) if self.a.size else np.zeros(1)
        return np.polyadd(num, self.d * den), den


def channel_plant(h: float, lag_s: float, delay_ticks: int, scale: float) -> StateSpace:
    """The channel e_{k+1} from the command b_k [m/s or rad/s]: integrator, motor lag, delay, scale.

    Exact zero-order-hold discretisation over h [s] of ė = ν, τ ν̇ = scale·b − ν (τ = lag_s;
    ν = scale·b when τ = 0), with b delayed by ``delay_ticks`` (a shift register).
    State (e, ν, b_{k−1}, …, b_{k−D}); output e.
    """
    if lag_s > 0.0:
        a = math.exp(-h / lag_s)
        core_a = np.array([[1.0, lag_s * (1.0 - a)], [0.0, a]])
        core_b = np.array([scale * (h - lag_s * (1.0 - a)), scale * (1.0 - a)])
    else:
        core_a = np.array([[1.0]])
        core_b = np.array([scale * h])
    n = core_a.shape[0]
    size = n + delay_ticks
    a_mat = np.zeros((size, size))
    b_vec = np.zeros(size)
    a_mat[:n, :n] = core_a
    if delay_ticks == 0:
        b_vec[:n] = core_b
    else:
        a_mat[:n, size - 1] = core_b  # the oldest buffered command drives the plant
        for i in range(delay_ticks - 1):
            a_mat[n + i + 1, n + i] = 1.0
        b_vec[n] = 1.0
    c_vec = np.zeros(size)
    c_vec[0] = 1.0
    return StateSpace(a_mat, b_vec, c_vec)


def adrc_controller(zeta: float, omega: float, wbar: float, extended_states: int, h: float) -> StateSpace:
    """The ADRC channel from e_k to b_k: b = −(K e + ẑ₁), K = W̄² (eqs. 16/27, 14/24), GPIO (11)/(21).

    The observer x = (ê, z₁, …, z_m) of labctl.core.observer (pole-mapped, eqs. 13/23) is fed
    with the b it sent, so x_{k+1} = (Ad − Bd_b c_z) x_k + (Bd_e − K Bd_b) e_k.
    """
    gpio = DiscreteGPIO.design(zeta, omega, h, extended_states)
    ad, bd = np.array(gpio.ad), np.array(gpio.bd)
    k = wbar * wbar
    select = np.zeros(extended_states + 1)
    select[1] = 1.0
    return StateSpace(ad - np.outer(bd[:, 0], select), bd[:, 1] - k * bd[:, 0], -select, -k)


def pi_controller(wbar: float, h: float) -> StateSpace:
    """The PI channel from e_k to b_k (section 4.1): b = −(K_P e + K_I I), I_{k+1} = I_k + h e_k.

    Anti-windup (integration frozen while saturated) is outside the linear loop.
    """
    (kp, _), (ki, _) = pi_gains((wbar, wbar))
    return StateSpace(np.eye(1), np.array([h]), np.array([-ki]), -kp)


def closed_loop(plant: StateSpace, controller: StateSpace) -> np.ndarray:
    """The closed-loop transition matrix of (plant state, controller state), e = plant output, b = controller output."""
    n, q = plant.a.shape[0], controller.a.shape[0]
    a = np.zeros((n + q, n + q))
    a[:n, :n] = plant.a + controller.d * np.outer(plant.b, plant.c)
    a[:n, n:] = np.outer(plant.b, controller.c)
    a[n:, :n] = np.outer(controller.b, plant.c)
    a[n:, n:] = controller.a
    return a


def loop_transfer(plant: StateSpace, controller: StateSpace) -> tuple[np.ndarray, np.ndarray]:
    """(numerator, denominator) in z of the loop gain L = −C P broken at the plant input.

    The closed loop is stable when 1 + L has its roots inside the unit circle (negative feedback).
    """
    num_p, den_p = plant.transfer()
    num_c, den_c = controller.transfer()
    return -np.polymul(num_c, num_p), np.polymul(den_c, den_p)


def spectral_radius(a: np.ndarray) -> float:
    """Largest |eigenvalue| of a transition matrix (< 1: every mode decays)."""
    return float(np.max(np.abs(np.linalg.eigvals(a))))
