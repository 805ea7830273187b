"""The loop certificate (labctl.stability): the issue's figures, the margins' meaning, the shipped
profiles, the refusals of sim/run/agent as child processes, and agreement with the simulator."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from labctl.core.observer import DiscreteGPIO
from labctl.profile import parse_profile
from labctl.sim.experiment import simulate
from labctl.stability import LoopGains, analyse_loop, certify_profile
from labctl.stability.loop import adrc_controller, channel_plant, closed_loop, pi_controller, spectral_radius
from tests.conftest import PROFILES, profile_dict

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
H = 0.005
PAPER_LEADER = {"zeta": 7.0, "omega": 40.0, "wbar": 1.2}
SHIPPED = sorted(p.stem for p in PROFILES.glob("*.yaml"))


def _labctl(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "labctl", *args], capture_output=True, text=True, timeout=timeout, env=ENV, check=False)


def _leader(m: int, **kw) -> LoopGains:
    return LoopGains("adrc", extended_states=m, **{**PAPER_LEADER, **kw})


def _with_states(data: dict, m: int) -> dict:
    return {**data, "leader_gains": {**data["leader_gains"], "extended_states": m},
            "follower_gains": {**data["follower_gains"], "extended_states": m}}


# -- the issue's figures ---------------------------------------------------------------------------

@pytest.mark.parametrize("m, lag, delay, rho", [
    (3, 0.02, 1, 1.0066), (4, 0.02, 1, 1.0575), (3, 0.0, 0, 0.9928), (4, 0.0, 0, 0.9928),
])
def test_issue_spectral_radii(m, lag, delay, rho):
    """Leader at the paper's gains on labctl's plant (20 ms lag, one tick of delay) and without them."""
    assert analyse_loop(_leader(m), H, lag, delay).spectral_radius == pytest.approx(rho, abs=5e-5)


def test_unstable_mode_is_the_reported_oscillation():
    """m = 3 on labctl's plant: the growing mode is the ~7 Hz one, where the phase margin is negative."""
    a = analyse_loop(_leader(3), H, 0.02, 1)
    ctrl = adrc_controller(7.0, 40.0, 1.2, 3, H)
    eig = np.linalg.eigvals(closed_loop(channel_plant(H, 0.02, 1, 1.0), ctrl))
    worst = eig[np.argmax(np.abs(eig))]
    assert abs(np.angle(worst)) / (2 * math.pi * H) == pytest.approx(7.0, abs=0.5)
    assert a.crossover_hz == pytest.approx(7.0, abs=0.5) and a.phase_margin_deg < 0.0


def test_controller_model_is_the_code_s_update_order():
    """The closed-loop matrix steps exactly like DiscreteGPIO.step + b = −(K e + ẑ₁) against the plant."""
    gpio = DiscreteGPIO.design(7.0, 40.0, H, 2)
    plant = channel_plant(H, 0.02, 1, 1.0)
    a_cl = closed_loop(plant, adrc_controller(7.0, 40.0, 1.2, 2, H))
    xp = np.zeros(plant.a.shape[0])
    xp[0] = 0.01
    x = gpio.initial(0.0)
    state = np.concatenate([xp, x])
    for _ in range(200):
        e = float(plant.c @ xp)
        b = -(1.44 * e + x[1])
        x = gpio.step(x, b, e)
        xp = plant.a @ xp + plant.b * b
        state = a_cl @ state
        assert np.allclose(state, np.concatenate([xp, x]), atol=1e-12)


# -- what the margins mean ---------------------------------------------------------------------------

@pytest.mark.parametrize("gains", [_leader(1), _leader(2), LoopGains("adrc", 1.2, 4.0, 30.0, 3), LoopGains("pi", 1.2)])
def test_margins_are_where_the_loop_goes_unstable(gains):
    """×10^(GM/20) loop gain (wheel-speed scale) is the stability boundary; so is the delay margin in ticks."""
    a = analyse_loop(gains, H, 0.02, 1)
    ctrl = pi_controller(1.2, H) if gains.controller == "pi" else adrc_controller(
        gains.zeta, gains.omega, gains.wbar, gains.extended_states, H)

    def rho(scale=1.0, delay=1):
        return spectral_radius(closed_loop(channel_plant(H, 0.02, delay, scale), ctrl))

    k = 10 ** (a.gain_margin_db / 20)
    assert rho(k * 0.97) < 1.0 < rho(k * 1.03)
    if gains.controller == "adrc" and gains.extended_states >= 2:  # conditionally stable: less gain is unstable too
        low = 10 ** (-a.gain_reduction_margin_db / 20)
        assert rho(low * 0.97) > 1.0 > rho(low * 1.03)
    else:
        assert math.isinf(a.gain_reduction_margin_db)
    extra = math.floor(a.delay_margin_ticks)
    assert rho(delay=1 + extra) < 1.0 < rho(delay=2 + extra)
    assert 0.0 < a.phase_margin_deg < 90.0


# -- profiles ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_profiles_pass_with_room(name):
    data = profile_dict(name)
    cert = certify_profile(parse_profile(data, name))
    assert cert.passed and not cert.failures(), [c.summary() for c in cert.failures()]
    graph_size = len(data["robots"])
    assert len(cert.loops) == 2 * graph_size
    lim = cert.limits
    for loop in cert.loops:
        assert loop.gain_margin_db > 2 * lim["min_gain_margin_db"]
        assert loop.phase_margin_deg > 1.5 * lim["min_phase_margin_deg"]
        assert loop.delay_margin_ticks > 10 * lim["min_delay_margin_ticks"]
    if data.get("controller", "adrc") == "adrc":
        for m in (3, 4):
            bad = certify_profile(parse_profile(_with_states(data, m), name))
            assert not bad.passed
            assert not any(c.passed for c in bad.loops if c.channel in ("x", "y"))


def test_limits_are_configurable():
    data = {**profile_dict("paper-exp1-adrc"), "certificate": {"min_phase_margin_deg": 80.0}}
    cert = certify_profile(parse_profile(data))
    assert not cert.passed
    assert "phase margin" in cert.refusal() and "certificate.min_phase_margin_deg 80" in cert.refusal()


def test_certify_is_fast_enough_for_an_optimiser():
    profile = parse_profile(_with_states(profile_dict("paper-exp1-adrc"), 2))
    certify_profile(profile)
    t0 = time.perf_counter()
    for _ in range(20):
        certify_profile(profile)
    assert (time.perf_counter() - t0) / 20 < 0.05  # a few ms expected: 10x room for a busy machine


# -- the commands --------------------------------------------------------------------------------------

def _write(tmp_path, name: str, data: dict):
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump({**data, "name": name}))
    return str(path)


@pytest.mark.parametrize("m, command", [(3, ("sim",)), (4, ("run", "--virtual")), (3, ("run", "--dry-run"))])
def test_sim_and_run_refuse_an_unstable_loop(tmp_path, m, command):
    path = _write(tmp_path, f"exp1-m{m}", _with_states(profile_dict("paper-exp1-adrc"), m))
    out = tmp_path / "sessions"
    proc = _labctl(*command, path, "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert "robot R3 channel x" in lines[0] and f"m={m}" in lines[0] and "ζ=7" in lines[0]
    assert "spectral radius" in lines[0] and "unstable" in lines[0]
    assert not out.exists()  # refused before anything started


def test_agent_refuses_an_unstable_loop(tmp_path):
    path = _write(tmp_path, "agents-m3", _with_states(profile_dict("zenoh-agents-exp1-adrc"), 3))
    proc = _labctl("agent", path, "--robot", "R3", "--out", str(tmp_path / "sessions"))
    assert proc.returncode == 2, proc.stderr
    assert "robot R3 channel x" in proc.stderr and "m=3" in proc.stderr
    assert not (tmp_path / "sessions").exists()


def test_allow_uncertified_warns_and_records(tmp_path):
    path = _write(tmp_path, "exp1-m3", _with_states(profile_dict("paper-exp1-adrc"), 3))
    out = tmp_path / "sessions"
    proc = _labctl("sim", path, "--duration", "0.5", "--out", str(out), "-q", "--allow-uncertified")
    assert proc.returncode == 0, proc.stderr
    assert "WARNING" in proc.stderr and "--allow-uncertified" in proc.stderr
    (session,) = [p for p in out.iterdir() if (p / "session.json").is_file()]
    record = json.loads((session / "session.json").read_text())["certificate"]
    assert record["passed"] is False and record["allowed_uncertified"] is True
    assert any("robot R3 channel x" in f for f in record["failures"])


def test_check_prints_the_certificate(tmp_path):
    proc = _labctl("check", "paper-exp1-adrc", "--json")
    assert proc.returncode == 0, proc.stderr
    cert = json.loads(proc.stdout)["certificate"]
    assert cert["passed"] is True and len(cert["loops"]) == 6
    first = cert["loops"][0]
    assert (first["robot"], first["channel"]) == ("R3", "x")
    for key in ("spectral_radius", "gain_margin_db", "phase_margin_deg", "delay_margin_s", "delay_margin_ticks"):
        assert math.isfinite(first[key])
    assert "Loop certificate" in proc.stderr and "pass" in proc.stderr
    bad = _labctl("check", _write(tmp_path, "exp1-m4", _with_states(profile_dict("paper-exp1-adrc"), 4)))
    assert bad.returncode == 2 and "FAIL" in bad.stdout and "loop not certified" in bad.stderr


# -- agreement with the simulator -------------------------------------------------------------------

def _hp_rms(e: np.ndarray, start: int, stop: int, width: int = 20) -> float:
    """RMS [m] of the error minus its 0.1 s moving average: the oscillation, not the slow tracking lag."""
    kernel = np.ones(width) / width
    smooth = np.stack([np.convolve(e[:, i], kernel, mode="same") for i in range(2)], axis=1)
    r = (e - smooth)[start:stop]
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1))))


GRID = [(m, omega, lag, delay) for m in (1, 2, 3, 4) for omega in (20.0, 40.0) for lag in (0.0, 0.02) for delay in (0, 1)]


def test_certificate_agrees_with_simulation():
    """Leader alone, noise-free, 3 s, 20 substeps (the simulator close to the continuous plant the
    certificate models): certified-unstable loops keep oscillating (a limit cycle at the wheel
    acceleration limit, mm), certified-stable ones settle (µm)."""
    base = profile_dict("paper-exp1-adrc")
    verdicts = []
    for m, omega, lag, delay in GRID:
        data = {**base, "robots": base["robots"][:1], "duration_s": 3.0,
                "leader_gains": {**base["leader_gains"], "omega": [omega, omega], "extended_states": m},
                "plant": {**base["plant"], "substeps": 20, "motor_time_constant_s": lag, "command_delay_ticks": delay,
                          "slip": {}, "position_noise_m": 0.0, "heading_noise_rad": 0.0}}
        profile = parse_profile(data)
        rho = certify_profile(profile).loops[0].spectral_radius
        e = simulate(profile).error[:, 0, :]
        n = len(e)
        early, late = _hp_rms(e, n // 4, n // 2), _hp_rms(e, 3 * n // 4, n - 10)
        case = (m, omega, lag, delay, round(rho, 4), early, late)
        if rho >= 1.0:
            assert late > 2e-4 and late > 0.9 * early, case
        else:
            assert late < 5e-5 and late < early, case
        verdicts.append(rho >= 1.0)
    assert 3 <= sum(verdicts) < len(GRID)  # the grid holds both kinds
