"""Gain, phase and delay margins of a discrete loop gain L(z) read on the unit circle z = e^{jωh}.

Classical (Bode) margins for the negative-feedback loop 1 + L = 0, valid when the closed loop
is stable (check the spectral radius first):

- gain margin [dB]: −20 log₁₀ |L| at the phase crossovers (∠L = −180° mod 360°) where |L| < 1,
  the smallest one: how much more loop gain (W̄², wheel-speed scale) the loop takes; the gain
  reduction margin [dB] is 20 log₁₀ |L| at the crossovers where |L| > 1 (loops with two or more
  integrators, m ≥ 2, are unstable again below some gain), also the smallest one;
- phase margin [deg]: 180° + ∠L at the gain crossovers (|L| = 1), the smallest one;
- delay margin [s]: phase margin [rad] / crossover frequency ω_c [rad/s], the smallest one; in
  ticks it is that over h (an extra delay of that many ticks makes the loop marginally stable).

Frequencies run over a log grid from 10⁻⁴·π/h to the Nyquist frequency π/h [rad/s]; crossings
are located between grid points by linear interpolation in log ω. Below that band the loop gain
of an integrating loop loses digits (poles at z = 1, |z − 1| ~ ωh), and a loop crossing over
there has ρ ≳ 1 − 3·10⁻⁴ anyway: the spectral-radius limit judges it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GRID_POINTS = 2000
LOWEST = 1e-4
"""The grid's lowest frequency as a fraction of the Nyquist frequency π/h."""


@dataclass(frozen=True)
class Margins:
    """gain_db, gain_reduction_db [dB], phase_deg [deg], delay_s [s], crossover_rad_s [rad/s] (of the
    worst phase margin); inf where the loop gain never crosses."""

    gain_db: float
    gain_reduction_db: float
    phase_deg: float
    delay_s: float
    crossover_rad_s: float


def _grid(h: float) -> np.ndarray:
    nyquist = math.pi / h
    return np.geomspace(LOWEST * nyquist, nyquist * (1.0 - 1e-9), GRID_POINTS)


def _crossings(values: np.ndarray, log_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices i and fractions f in [0, 1) where ``values`` changes sign between i and i+1."""
    sign = np.signbit(values)
    idx = np.nonzero(sign[:-1] != sign[1:])[0]
    frac = values[idx] / (values[idx] - values[idx + 1])
    return idx, frac


def loop_margins(num: np.ndarray, den: np.ndarray, h: float) -> Margins:
    """Margins of L(z) = num(z) / den(z) at tick h [s]."""
    w = _grid(h)
    z = np.exp(1j * w * h)
    response = np.polyval(num, z) / np.polyval(den, z)
    log_w = np.log(w)
    log_mag = np.log(np.abs(response))
    phase = np.unwrap(np.angle(response))

    gain_db = reduction_db = math.inf
    turns = (phase + math.pi) / (2.0 * math.pi)
    # a phase crossover is where turns passes an integer: the distance to the nearest integer changes sign
    offset = turns - np.round(turns[0])
    for k in range(int(np.floor(offset.min())), int(np.ceil(offset.max())) + 1):
        idx, frac = _crossings(offset - k, log_w)
        for i, f in zip(idx, frac):
            mag = log_mag[i] + f * (log_mag[i + 1] - log_mag[i])
            db = 20.0 * mag / math.log(10.0)
            if db < 0.0:
                gain_db = min(gain_db, -db)
            else:
                reduction_db = min(reduction_db, db)
    at_nyquist = complex(np.polyval(num, -1.0) / np.polyval(den, -1.0))
    if at_nyquist.real < 0.0 and abs(at_nyquist.imag) <= 1e-9 * abs(at_nyquist):
        db = 20.0 * math.log10(abs(at_nyquist))
        if db < 0.0:
            gain_db = min(gain_db, -db)
        else:
            reduction_db = min(reduction_db, db)

    phase_deg = delay_s = crossover = math.inf
    idx, frac = _crossings(log_mag, log_w)
    for i, f in zip(idx, frac):
        ph = phase[i] + f * (phase[i + 1] - phase[i])
        wc = math.exp(log_w[i] + f * (log_w[i + 1] - log_w[i]))
        pm = math.remainder(ph + math.pi, 2.0 * math.pi)
        dm = pm / wc if pm > 0.0 else 0.0
        if math.degrees(pm) < phase_deg:
            phase_deg, crossover = math.degrees(pm), wc
        delay_s = min(delay_s, dm)
    return Margins(gain_db, reduction_db, phase_deg, delay_s, crossover)
