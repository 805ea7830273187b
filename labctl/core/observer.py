"""Error-domain GPIO (generalised proportional-integral observer), eqs. (11) and (21).

Per channel c (d and α for a follower, x and y for the leader) the observer is

    ê' = b + z₁ + λ₀ (e − ê)                                  (11a)/(21a)
    z₁' = z₂ + λ₁ (e − ê),  …,  z_m' = λ_m (e − ê)               (11b)/(21b)

where b is the known input term of the channel ((−B_ij u_i)_c or (A_n u_n)_c), e the
measured error and z₁ the total-disturbance estimate Φ̂. With m = 1 extended state this
is the paper's observer; m ≥ 2 adds integrators so ramp-like disturbances are tracked
without lag.

Gains come from (ζ, ω) per channel by matching the characteristic polynomial of the
estimation error to (s² + 2ζωs + ω²)(s + ω)^(m−1) — eqs. (13), (23) for m = 1:
λ₀ = 2ζω, λ₁ = ω².

Discretisation: the channel model e' = b + z₁, z₁' = z₂, … is discretised exactly for a
command held over the tick (what a robot receives), e_{k+1} = e_k + h b_k + …, and the
observer gain L is placed so the discrete estimation-error poles are exactly e^{p h} for
the continuous poles p of (13)/(23) (pole mapping, Ackermann's formula). So the observer
is stable for any tick, unbiased for a constant disturbance, and its poles are the
paper's — the leader observer (ζ = 7, ω = 40) has a pole at −557 rad/s, for which forward
Euler at h = 5 ms is unstable (|1 − 557·0.005| > 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from typing import TYPE_CHECKING

from labctl.errors import ConfigurationError

if TYPE_CHECKING:
    import numpy as np

ChannelState = tuple[float, ...]


def gpio_gains(zeta: float, omega: float, extended_states: int = 1) -> tuple[float, ...]:
    """Observer gains (λ₀, …, λ_m) from damping ζ [-] and natural frequency ω [rad/s].

    Eqs. (13), (23) for m = 1. For m > 1 the extra poles sit at −ω.
    """
    if not (math.isfinite(zeta) and zeta > 0.0):
        raise ConfigurationError(f"observer damping zeta must be a positive number, got {zeta!r}")
    if not (math.isfinite(omega) and omega > 0.0):
        raise ConfigurationError(f"observer frequency omega must be a positive number [rad/s], got {omega!r}")
    if extended_states < 1:
        raise ConfigurationError(f"extended_states must be >= 1, got {extended_states!r}")
    import numpy as np

    poly = np.array([1.0, 2.0 * zeta * omega, omega * omega])
    for _ in range(extended_states - 1):
        poly = np.convolve(poly, [1.0, omega])
    return tuple(float(c) for c in poly[1:])


def continuous_matrices(gains: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(F, G) of one channel: x' = F x + G [b, e] with x = (ê, z₁, …, z_m)."""
    import numpy as np

    n = len(gains)
    f = np.zeros((n, n))
    f[:, 0] = -np.asarray(gains)
    for i in range(n - 1):
        f[i, i + 1] = 1.0
    g = np.zeros((n, 2))
    g[0, 0] = 1.0
    g[:, 1] = gains
    return f, g


def shift_transition(n: int, h: float) -> np.ndarray:
    """e^{S h} for the n×n upper shift S (the chain e' = z₁, z₁' = z₂, …) over h [s], exactly.

    S is nilpotent (Sⁿ = 0), so the series stops: e^{S h} = Σ_{k<n} (S h)ᵏ / k!, the upper
    triangular matrix with h^(j−i) / (j−i)! at (i, j) for j ≥ i.
    """
    import numpy as np

    phi = np.zeros((n, n))
    for k in range(n):
        phi += np.eye(n, k=k) * (h**k / math.factorial(k))
    return phi


def discretise(gains: tuple[float, ...], h: float) -> tuple[np.ndarray, np.ndarray]:
    """(Ad, Bd) of one channel: x_{k+1} = Ad x_k + Bd (b_k, e_k), poles e^{p h} of F's poles p."""
    import numpy as np

    n = len(gains)
    phi = shift_transition(n, h)
    gamma = np.zeros(n)
    gamma[0] = h
    c = np.zeros(n)
    c[0] = 1.0
    continuous_poles = np.roots(np.concatenate([[1.0], gains]))
    q = np.real(np.poly(np.exp(continuous_poles * h)))
    q_of_phi = sum(coef * np.linalg.matrix_power(phi, n - i) for i, coef in enumerate(q))
    observability = np.vstack([c @ np.linalg.matrix_power(phi, i) for i in range(n)])
    unit = np.zeros(n)
    unit[-1] = 1.0
    gain = q_of_phi @ np.linalg.solve(observability, unit)
    ad = phi - np.outer(gain, c)
    bd = np.column_stack([gamma, gain])
    return ad, bd


@dataclass(frozen=True)
class DiscreteGPIO:
    """One observer channel discretised for tick h [s].

    ``step`` advances the state (ê, z₁, …, z_m) from tick k to k+1 given the input term b
    applied over the tick and the error e measured at tick k.
    """

    gains: tuple[float, ...]
    h: float
    ad: tuple[tuple[float, ...], ...]
    bd: tuple[tuple[float, float], ...]

    @classmethod
    def design(cls, zeta: float, omega: float, h: float, extended_states: int = 1) -> "DiscreteGPIO":
        """Gains from (ζ, ω) (eqs. 13, 23), discretised exactly for tick h [s]."""
        if not (math.isfinite(h) and h > 0.0):
            raise ConfigurationError(f"tick h must be a positive number of seconds, got {h!r}")
        gains = gpio_gains(zeta, omega, extended_states)
        ad, bd = discretise(gains, h)
        return cls(
            gains=gains,
            h=h,
            ad=tuple(tuple(float(v) for v in row) for row in ad),
            bd=tuple((float(row[0]), float(row[1])) for row in bd),
        )

    def initial(self, e0: float) -> ChannelState:
        """State at the first measurement: ê = e₀, disturbance estimates zero."""
        return (e0,) + (0.0,) * (len(self.gains) - 1)

    def step(self, x: ChannelState, b: float, e: float) -> ChannelState:
        """x_{k+1} = Ad x_k + Bd (b_k, e_k)."""
        if len(x) == 2:
            (a00, a01), (a10, a11) = self.ad
            (b00, b01), (b10, b11) = self.bd
            x0, x1 = x
            return (a00 * x0 + a01 * x1 + b00 * b + b01 * e, a10 * x0 + a11 * x1 + b10 * b + b11 * e)
        return tuple(
            sum(a * xi for a, xi in zip(row, x)) + bb * b + be * e
            for row, (bb, be) in zip(self.ad, self.bd)
        )

    def spectral_radius(self) -> float:
        """Largest |eigenvalue| of Ad (< 1 means the discrete observer is stable)."""
        import numpy as np

        return float(max(abs(np.linalg.eigvals(np.array(self.ad)))))


def disturbance_estimate(x: ChannelState) -> float:
    """Φ̂ of a channel: the first extended state z₁."""
    return x[1]
