"""Fit motor lag, command delay and wheel-speed scale to a run's measured poses (output error).

The run is cut into blocks of a few tenths of a second per robot. In each block the measured
heading and position are fitted against the motion the model predicts from the commands
(labctl.identification.model), integrated over the block rather than differentiated, so the
0.5 mm / 2 mrad measurement noise stays white in the residuals:

    θ_k = θ₀ + s · Θ_k + noise                 (Θ_k: the model's heading change since the block start, at s = 1)
    p_k = p₀ + c₁ · E₁,k + c₂ · E₂,k + noise   (E: the model's travel along / across the measured heading)

with a free offset (θ₀, p₀) per block, one scale s for the whole run, and per block c₁ = 1 − slip
along the heading, c₂ = slip across it (so slip that varies slowly is absorbed, not fitted into
τ). For a candidate (τ, delay) the fit is linear; the pair minimising the concentrated
likelihood N_θ log RSS_θ + N_p log RSS_p is the estimate. Per-block sums are kept so a block
bootstrap (labctl.identification.bootstrap) re-weights blocks without refitting the model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labctl.errors import LabctlError
from labctl.identification.model import Wheels, body_travel, tick_travel, wheel_targets

MIN_BLOCK_TRAVEL_M = 0.002
"""A block is fitted only if its commands move the robot at least this far [m] (2 mm: 4× the noise)."""


class IdentificationError(LabctlError, ValueError):
    """A run cannot be identified: too short, no motion, no usable poses; says which."""


@dataclass(frozen=True)
class RunData:
    """What the fit uses of a run: commands (ticks, robots, 2) = (v [m/s], ω [rad/s]), applied;
    body poses (ticks, robots, 3) [m, m, rad] as measured (heading unwrapped); ``fresh``
    (ticks, robots): the pose is a new measurement (not held from an earlier frame); ``drift``
    (ticks, robots, 2) [m, world frame]: known displacement per tick besides the wheels' (the
    profile's slopes), subtracted from the measured motion."""

    command: np.ndarray
    pose: np.ndarray
    fresh: np.ndarray
    wheels: Wheels
    drift: np.ndarray | None = None


@dataclass(frozen=True)
class BlockFit:
    """The fit of one candidate. Per used segment (segments × robots, flattened): the sufficient
    sums of the heading fit (Σxx, Σxy, Σyy, block means removed) and the position RSS [m²] summed
    over its blocks; per used position block: the slip coefficients (c₁, c₂) and the model's travel
    [m]. heading_n / position_n: the scalar equations behind them."""

    sxx: np.ndarray
    sxy: np.ndarray
    syy: np.ndarray
    rss_p: np.ndarray
    c: np.ndarray
    travel_m: np.ndarray
    heading_n: int
    position_n: int


def prepare(command: np.ndarray, pose: np.ndarray, wheels: Wheels, drift: np.ndarray | None = None) -> RunData:
    """RunData from a run log's applied commands and measured body poses; a missing command
    (NaN) holds the previous one (as the simulated floor does), a missing pose is not fresh."""
    command = np.array(command, dtype=float)
    pose = np.array(pose, dtype=float)
    if command.ndim != 3 or pose.ndim != 3 or command.shape[:2] != pose.shape[:2]:
        raise IdentificationError(f"commands {command.shape} and poses {pose.shape} do not have matching (ticks, robots)")
    n = command.shape[0]
    for k in range(n):
        bad = ~np.isfinite(command[k])
        if bad.any():
            command[k][bad] = command[k - 1][bad] if k else 0.0
    finite = np.isfinite(pose).all(axis=2)
    fresh = finite.copy()
    fresh[1:] &= (pose[1:] != pose[:-1]).any(axis=2)
    for j in range(pose.shape[1]):
        ok = np.flatnonzero(finite[:, j])
        if ok.size:
            pose[ok, j, 2] = np.unwrap(pose[ok, j, 2])
    return RunData(command, pose, fresh, wheels, None if drift is None else np.nan_to_num(np.asarray(drift, dtype=float)))


def _smooth(x: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average along axis 0 (edges averaged over what exists)."""
    kernel = np.ones(width)
    pad = width // 2
    num = np.apply_along_axis(lambda c: np.convolve(c, kernel, "full")[pad : pad + c.size], 0, x)
    den = np.convolve(np.ones(x.shape[0]), kernel, "full")[pad : pad + x.shape[0]]
    return num / den.reshape((-1,) + (1,) * (x.ndim - 1))


class BlockFitter:
    """The fits of one run for candidate (τ [s], delay [ticks], scale).

    Heading is fitted per segment of ``segment_ticks`` (long: the closed loop makes the commands
    react to the measurement noise, and a short block's offset, estimated from the same noise,
    biases τ low by about the loop's reaction within a block), position per block of
    ``block_ticks`` (short enough for the slip to be constant in it). Segments are also the
    bootstrap's unit. Ticks without a fresh pose are left out of the sums.
    """

    def __init__(self, data: RunData, block_ticks: int = 100, segment_ticks: int = 400) -> None:
        n, r = data.command.shape[:2]
        if block_ticks < 8 or segment_ticks % block_ticks:
            raise IdentificationError(f"blocks of {block_ticks} ticks in segments of {segment_ticks}: expected at least 8 ticks, whole blocks per segment")
        self.data = data
        self.block, self.segment = block_ticks, segment_ticks
        self.per_segment = segment_ticks // block_ticks
        self.n_segments = n // segment_ticks
        if self.n_segments < 4:
            raise IdentificationError(
                f"{n} ticks ({n * data.wheels.h:g} s) make {self.n_segments} segments of {segment_ticks * data.wheels.h:g} s: "
                f"expected a run of at least {4 * segment_ticks} ticks"
            )
        self.m = self.n_segments * segment_ticks
        mask = data.fresh[: self.m].astype(float)
        travel = np.abs(data.command[: self.m, :, 0]) * data.wheels.h
        seg_mask = mask.reshape(self.n_segments, segment_ticks, r)
        moving = travel.reshape(self.n_segments, segment_ticks, r).sum(axis=1) > MIN_BLOCK_TRAVEL_M * self.per_segment
        self.used = moving & (seg_mask.sum(axis=1) >= segment_ticks / 2)  # (segments, robots)
        block_mask = self._blocks(mask)
        block_used = np.repeat(self.used, self.per_segment, axis=0) & (block_mask.sum(axis=1) >= block_ticks / 2)
        block_used &= self._blocks(travel).sum(axis=1) > MIN_BLOCK_TRAVEL_M
        self.block_used = block_used
        self.seg_mask, self.block_mask = seg_mask, block_mask
        heading = np.where(data.fresh, data.pose[..., 2], np.nan)
        for j in range(r):
            ok = np.isfinite(heading[:, j])
            heading[:, j] = np.interp(np.arange(n), np.flatnonzero(ok), heading[ok, j]) if ok.any() else 0.0
        mid = _smooth(heading, 5)
        mid = 0.5 * (mid + np.concatenate([mid[1:], mid[-1:]]))
        self.cos, self.sin = np.cos(mid[: self.m]), np.sin(mid[: self.m])
        self.theta = self._centred(heading[: self.m], seg_mask, segment_ticks)
        xy = np.nan_to_num(data.pose[: self.m, :, :2])
        if data.drift is not None:
            xy = xy - (np.cumsum(data.drift, axis=0) - data.drift)[: self.m]
        self.xy = self._centred(xy, block_mask, block_ticks)
        self.seg_of_block = np.cumsum(self.used.ravel()).reshape(self.used.shape) - 1

    def _blocks(self, x: np.ndarray, length: int | None = None) -> np.ndarray:
        """(blocks, ticks per block, robots, ...) view of the first segments·S ticks."""
        length = length or self.block
        return x[: self.m].reshape((self.m // length, length) + x.shape[1:])

    def _centred(self, x: np.ndarray, mask: np.ndarray, length: int) -> np.ndarray:
        """x in blocks of ``length`` with each block's masked mean removed, masked ticks zeroed."""
        b = self._blocks(x, length)
        w = mask.reshape(mask.shape + (1,) * (b.ndim - mask.ndim))
        mean = (w * b).sum(axis=1, keepdims=True) / np.maximum(w.sum(axis=1, keepdims=True), 1.0)
        return (b - mean) * w

    def _cumulative(self, per_tick: np.ndarray, mask: np.ndarray, length: int) -> np.ndarray:
        """Σ_{j<k} per_tick[j] within each block of ``length``, centred like the measurements."""
        b = self._blocks(per_tick, length)
        cum = np.cumsum(b, axis=1) - b
        return self._centred(cum.reshape(per_tick[: self.m].shape), mask, length)

    def fit(self, tau: float, delay: int, scale: float) -> BlockFit:
        data = self.data
        targets = wheel_targets(data.command, data.wheels, scale)
        distance, turn = body_travel(tick_travel(targets, tau, delay, data.wheels), data.wheels)
        distance, turn = distance[: self.m], turn[: self.m]
        x = self._cumulative(turn / scale, self.seg_mask, self.segment)
        y = self.theta
        along = np.stack([distance * self.cos, distance * self.sin], axis=-1)
        side = np.stack([-distance * self.sin, distance * self.cos], axis=-1)
        e1, e2 = self._cumulative(along, self.block_mask, self.block), self._cumulative(side, self.block_mask, self.block)
        p = self.xy
        g11, g12, g22, b1, b2, pp = (np.einsum("nbrc,nbrc->nr", u, v) for u, v in ((e1, e1), (e1, e2), (e2, e2), (e1, p), (e2, p), (p, p)))
        det = g11 * g22 - g12 * g12
        safe = np.where(det > 1e-18, det, math.inf)
        c1 = (g22 * b1 - g12 * b2) / safe
        c2 = (g11 * b2 - g12 * b1) / safe
        rss_block = np.where(self.block_used, pp - c1 * b1 - c2 * b2, 0.0)
        rss_seg = rss_block.reshape(self.n_segments, self.per_segment, -1).sum(axis=1)
        u, bu = self.used, self.block_used
        return BlockFit(
            sxx=(x * x).sum(axis=1)[u],
            sxy=(x * y).sum(axis=1)[u],
            syy=(y * y).sum(axis=1)[u],
            rss_p=rss_seg[u],
            c=np.stack([c1, c2], axis=-1)[bu],
            travel_m=np.abs(self._blocks(distance)).sum(axis=1)[bu],
            heading_n=int((self.seg_mask.sum(axis=1) - 1)[u].sum()),
            position_n=int((2 * (self.block_mask.sum(axis=1) - 2))[bu].sum()),
        )

    def segment_index(self) -> tuple[np.ndarray, np.ndarray]:
        """(time segment, robot) of each used segment, in BlockFit order."""
        return np.nonzero(self.used)

    def block_index(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(time block, robot, index of its segment in BlockFit order) of each used position block."""
        tb, rb = np.nonzero(self.block_used)
        return tb, rb, self.seg_of_block[tb // self.per_segment, rb]


def cost(fit: BlockFit, weights: np.ndarray | None = None) -> tuple[float, float]:
    """(concentrated −2 log-likelihood up to a constant, scale s) for segment weights (default all 1)."""
    w = np.ones(fit.sxx.size) if weights is None else weights
    sxx, sxy, syy = (w * fit.sxx).sum(), (w * fit.sxy).sum(), (w * fit.syy).sum()
    if sxx <= 0.0:
        return math.inf, math.nan
    s = sxy / sxx
    rss_theta = max(syy - s * sxy, 1e-300)
    rss_p = max(float((w * fit.rss_p).sum()), 1e-300)
    share = w.sum() / w.size
    return share * (fit.heading_n * math.log(rss_theta) + fit.position_n * math.log(rss_p)), float(s)
