"""Closed loop of the formation controller against the plant simulator, one tick at a time.

``SimulatedLab.step(k)`` is the whole tick at control time t = k·h: measure (noisy poses),
compute every controller, saturate, update observers with the applied commands, send
the commands to the plant, advance the plant by h, record. It never reads a clock, so a
run depends only on the profile and its seed.
"""

from __future__ import annotations

from typing import Callable

from labctl.build import build_formation_controller, build_plant
from labctl.core.kinematics import Vector2
from labctl.profile import Profile
from labctl.runlog import STATUS_CODES, RunLog, RunLogBuilder


class SimulatedLab:
    """The profile's formation on the simulated floor. Call ``step(k)`` for k = 0, 1, 2, …"""

    def __init__(self, profile: Profile) -> None:
        self.profile = profile
        self.controller = build_formation_controller(profile)
        self.plant = build_plant(profile)
        self.h = profile.tick_s
        self.names = self.controller.graph.order
        self.state: dict[str, object] = {}
        self.log = RunLogBuilder(
            list(self.names), dict(self.controller.graph.leader_of), profile.controller, profile.tick_s
        )
        self.last_commands: dict[str, Vector2] = {}

    def step(self, k: int) -> dict[str, Vector2]:
        """Run tick k; returns the applied commands (v [m/s], ω [rad/s]) per robot."""
        t = k * self.h
        truth = self.plant.true_poses()
        measured = self.plant.measure()
        self.state, results = self.controller.compute(self.state, t, measured)
        applied = {name: res.command for name, res in results.items()}
        self.state = self.controller.update(self.state, results, applied)
        self.plant.apply(applied)
        self.plant.advance()
        self._record(t, truth, measured, results)
        self.last_commands = applied
        return applied

    def _record(self, t, truth, measured, results) -> None:
        log = self.log
        log.t.append(t)
        disturbances = self.plant.disturbances()
        nan = RunLogBuilder.NAN_PAIR
        pairs = log.pairs
        for name in self.names:
            log.pose_true.extend(truth[name])
            log.pose_measured.extend(measured[name])
            res = results.get(name)
            if res is None:
                for key in RunLogBuilder.PAIRS:
                    pairs[key].extend(nan)
                log.status.append(STATUS_CODES["no_data"])
                log.saturated.append(False)
                continue
            out = res.output
            pairs["command"].extend(res.command)
            pairs["u_raw"].extend(out.u)
            pairs["measurement"].extend(res.measurement)
            pairs["reference"].extend((res.measurement[0] - out.e[0], res.measurement[1] - out.e[1]))
            pairs["error"].extend(out.e)
            pairs["z_hat"].extend(out.z_hat)
            pairs["disturbance"].extend(disturbances[name])
            log.status.append(STATUS_CODES[out.status])
            log.saturated.append(res.saturated)

    def result(self) -> RunLog:
        return self.log.build(
            {"profile": self.profile.name, "seed": self.profile.seed, "front_point_l": self.profile.geometry.front_point_l}
        )


def simulate(profile: Profile, progress: Callable[[int, int], None] | None = None) -> RunLog:
    """Run the whole profile as fast as the CPU allows; ``progress(done, total)`` every 200 ticks."""
    lab = SimulatedLab(profile)
    n = profile.n_ticks()
    for k in range(n):
        lab.step(k)
        if progress is not None and (k % 200 == 0 or k == n - 1):
            progress(k + 1, n)
    return lab.result()
