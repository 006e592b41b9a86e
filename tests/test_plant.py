"""Tests for nlsoft_min.plant: every effect of the twin checked by its signature.

Only the public API is used (``SoftActuator``, ``PlantParams``, ``Observation``,
``static_position_mm``, ``calibration_max``, ``check_param`` / ``check_mass`` and the
module constants), so the tests say
what a user of the twin can rely on, not how it is built. docs/plant.md lists the
equations and a table of the numbers measured here.

Conventions:
- "quiet" plants have sensor_noise = sensor_drift = mocap_noise_mm = 0, so mechanical
  effects are measured noise-free and the thresholds are deterministic.
- Positions are in mm, angles in rad, times in s; t90 is reported at sample resolution
  (the first sample at or past 90 %, 8.33 ms steps).
- Every assertion message prints the measured quantity and its threshold.
The whole file runs in about 80 s on two cores, 2 min in one process (docs/plant.md).
"""

import time
import warnings
from dataclasses import fields

import numpy as np
import pytest

from nlsoft_min.errors import InputError
from nlsoft_min.plant import (
    ADC_FULL_SCALE,
    DT_S,
    MAX_LOAD_G,
    MAX_MATERIAL_SCALE,
    NON_NEGATIVE_PARAMS,
    POSITIVE_PARAMS,
    RX64_RAD_PER_TICK,
    THETA_SLACK_RAD,
    W_SENSORS,
    PlantParams,
    SoftActuator,
    check_mass,
    check_param,
)

WORKSPACE_TARGET_MM = np.array([40.4, 28.3, 35.0])  # paper, "Materials and Methods"
EM_CHANNEL_IDS = [7, 8, 9, 10]  # channels the magnets disturb (docs/plant.md, "Sensors")


def quiet(**overrides) -> PlantParams:
    """PlantParams without sensor noise, drift or motion-capture noise."""
    kw = dict(sensor_noise=0.0, sensor_drift=0.0, mocap_noise_mm=0.0)
    kw.update(overrides)
    return PlantParams(**kw)


def samples(seconds: float) -> int:
    return int(round(seconds / DT_S))


def hold(plant: SoftActuator, u_rad, n: int):
    """Step n samples with a fixed command; return stacked sensors, positions, servos."""
    obs = [plant.step(u_rad) for _ in range(n)]
    return (np.array([o.sensors for o in obs]), np.array([o.position_mm for o in obs]),
            np.array([o.servo_rad for o in obs]))


def step_response(du_rad, hold_s: float, **overrides):
    """Position change (n, 3) [mm] after a step du_rad (2,) from the settled start pose."""
    p = quiet(**overrides)
    plant = SoftActuator(p)
    u0 = np.asarray(p.u_start_rad, float)
    y_before = plant.step(u0).position_mm.copy()
    _, y, _ = hold(plant, u0 + du_rad, samples(hold_s))
    return y - y_before


def t90_ms(d):
    """Time [ms] at which the dominant axis first reaches 90 % of its value at the end of d."""
    axis = int(np.argmax(np.abs(d[-1])))
    frac = d[:, axis] / d[-1, axis]
    return (int(np.argmax(frac >= 0.9)) + 1) * DT_S * 1e3


def triangle_gap(period_s: float = 20.0, **overrides):
    """Widest up/down gap in y2 at equal u0 and the y2 swing [mm], u0 swept over its range.

    u1 stays at its start value; u0 runs start -> max, then one full max -> min -> max cycle
    of period period_s. The down branch starts from the saturated top of the loop, so both
    branches compared are on the steady loop.
    """
    p = quiet(**overrides)
    plant = SoftActuator(p)
    lo, hi, u1 = p.u_min_rad[0], p.u_max_rad[0], p.u_start_rad[1]
    n = samples(period_s / 2)
    down = np.linspace(hi, lo, n)  # (n,) u0 [rad]
    for a in np.linspace(p.u_start_rad[0], hi, n // 2):
        plant.step(np.array([a, u1]))
    y_down = np.array([plant.step(np.array([a, u1])).position_mm[2] for a in down])
    y_up = np.array([plant.step(np.array([a, u1])).position_mm[2] for a in down[::-1]])[::-1]
    swing = max(y_down.max(), y_up.max()) - min(y_down.min(), y_up.min())
    return float(np.max(np.abs(y_down - y_up))), float(swing)


def rich_excitation(params: PlantParams, batch: int = 64, n: int = 1200, seed: int = 5):
    """Sensors (batch*n, 11) and positions (batch*n, 3) under random smoothed holds.

    Each plant jumps to a new uniform random goal in the servo range every 30 samples
    (0.25 s) and the command approaches it with a first-order filter, so the data mix
    static poses, transients, hysteresis branches and creep.
    """
    plant = SoftActuator(params, seed=seed, batch=batch)
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(params.u_min_rad), np.asarray(params.u_max_rad)
    u = np.tile(np.asarray(params.u_start_rad, float), (batch, 1))  # (B, 2)
    sensors, positions = [], []
    for k in range(n):
        if k % 30 == 0:
            goal = lo + (hi - lo) * rng.random((batch, 2))
        u = u + 0.2 * (goal - u)
        o = plant.step(u)
        sensors.append(o.sensors)
        positions.append(o.position_mm)
    return np.concatenate(sensors), np.concatenate(positions)


def linear_r2(sensors, positions):
    """Per-axis R^2 (3,) of the least-squares fit positions ~ [sensors, 1]."""
    design = np.c_[sensors, np.ones(len(sensors))]
    coef, *_ = np.linalg.lstsq(design, positions, rcond=None)
    residual = positions - design @ coef
    return 1.0 - residual.var(axis=0) / positions.var(axis=0)


# ----------------------------------------------------------------------------- servos
def test_start_pose_after_reset():
    plant = SoftActuator()
    start = np.deg2rad([-70.0, -50.0])
    assert np.allclose(plant.reset().servo_rad, start, atol=1e-12)
    hold(plant, np.deg2rad([20.0, 10.0]), 60)
    max_diff = np.max(np.abs(plant.reset().servo_rad - start))
    assert max_diff < 1e-12, f"servo after reset differs from (-70, -50) deg by {max_diff} rad"


def test_commands_beyond_limits_are_clipped():
    p = quiet()
    plant = SoftActuator(p)
    for u in ([10.0, -10.0], [-10.0, 10.0]):
        _, _, servo = hold(plant, np.array(u), samples(1.5))
        below = np.max(p.u_min_rad - servo)
        above = np.max(servo - p.u_max_rad)
        assert below <= 1e-12 and above <= 1e-12, (
            f"servo left [u_min, u_max]: {below:.3g} below, {above:.3g} above (limit 0)")
        expected = np.where(np.array(u) > 0, p.u_max_rad, p.u_min_rad)
        err = np.max(np.abs(servo[-1] - expected))
        assert err <= RX64_RAD_PER_TICK, f"servo settles {err:.4f} rad from the limit (> 1 tick)"


def test_rate_limit():
    p = quiet()
    plant = SoftActuator(p)
    _, _, servo = hold(plant, np.asarray(p.u_max_rad), 60)  # 120 deg / 100 deg steps
    moves = np.abs(np.diff(np.vstack([p.u_start_rad, servo]), axis=0))  # (60, 2)
    limit = p.servo_speed_rad_s * DT_S
    assert moves.max() <= limit * (1 + 1e-9), f"servo moved {moves.max():.5f} rad > {limit:.5f}"
    assert moves.max() >= 0.99 * limit, f"largest move {moves.max():.5f}: limit never reached"


def test_first_order_lag_and_tick_rounding():
    p = quiet()
    plant = SoftActuator(p)
    start = np.asarray(p.u_start_rad, float)
    _, _, servo = hold(plant, start + 0.05, samples(1.0))  # below the rate limit's reach
    final = servo[-1]
    ticks = final / RX64_RAD_PER_TICK
    assert np.max(np.abs(ticks - np.round(ticks))) < 1e-6, f"servo not on a tick: {ticks}"
    frac = (servo[:6] - start) / (final - start)  # (6, 2)
    t_s = DT_S * np.arange(1, 7)
    lag = 1.0 - np.exp(-t_s / p.servo_lag_s)
    err = np.max(np.abs(frac - lag[:, None]))
    assert err < 0.03, f"servo step deviates {err:.3f} from 1-exp(-t/servo_lag_s) (limit 0.03)"
    assert frac[0].max() < 0.5, f"{frac[0].max():.2f} of the step after one sample: no lag seen"


# ----------------------------------------------------------------------------- tendons
def test_slack_tendon_dead_zone():
    """Below its slack angle a tendon cannot push: servo 0 moves nothing there."""
    plant = SoftActuator(quiet())
    u1 = np.deg2rad(-50.0)
    # u_min .. 1 deg below the slack angle (over 3 ticks, so the goal's rounding stays below)
    slack = np.linspace(np.deg2rad(-100.0), THETA_SLACK_RAD[0] - np.deg2rad(1.0), 11)
    x_slack = plant.static_position_mm(np.c_[slack, np.full_like(slack, u1)])
    spread = np.max(np.abs(x_slack - x_slack[0]))
    assert spread < 1e-6, f"position moved {spread:.3g} mm with tendon 0 slack (limit 1e-6)"
    taut = np.deg2rad([-60.0, -40.0])
    x_taut = plant.static_position_mm(np.c_[taut, np.full_like(taut, u1)])
    moved = np.linalg.norm(x_taut[1] - x_taut[0])
    assert moved > 5.0, f"position moved only {moved:.2f} mm from u0 -60 to -40 deg (limit 5)"


# ----------------------------------------------------------------------------- step response
@pytest.mark.parametrize("du_rad", [0.6, 0.05, -0.05])
def test_step_response_time(du_rad):
    d = step_response(np.array([du_rad, du_rad]), hold_s=1.0)
    t90 = t90_ms(d)
    assert 30.0 <= t90 <= 300.0, f"step {du_rad} rad: t90 = {t90:.1f} ms, allowed 30-300 ms"


# ----------------------------------------------------------------------------- mesh
def test_hardening_under_load():
    """Each extra 100 g moves the end effector less (elastic only: no hysteresis, no creep)."""
    p = quiet(hysteresis_scale=0.0, creep_scale=0.0)
    plant = SoftActuator(p)
    y2 = []
    for load_g in (0.0, 100.0, 200.0, 300.0):
        p.load_g = load_g
        y2.append(plant.static_position_mm(np.asarray(p.u_start_rad)[None])[0, 2])
    increments = -np.diff(y2)  # (3,) [mm per 100 g], positive = downward
    assert np.all(np.diff(increments) < 0), f"y2 drop per 100 g not decreasing: {increments}"
    assert increments[-1] < 0.5 * increments[0], (
        f"drop per 100 g {increments[-1]:.2f} mm at 300 g vs {increments[0]:.2f} at 0 g "
        "(limit: half)")


def test_hardening_under_pull():
    """Tendon 0 alone (u1 slack): each extra 10 deg of winding moves the end effector less.

    The tendon is a linear spring in series with the mesh. With a linear isotropic mesh the
    end effector would slide along the line from its rest point to the anchor and every
    10 deg would give the same displacement (ratio 1); a stiffening mesh puts more of each
    pull into the tendon's stretch.
    """
    plant = SoftActuator(quiet(hysteresis_scale=0.0, creep_scale=0.0))
    u0 = np.deg2rad(np.arange(-80.0, 51.0, 10.0))
    x = plant.static_position_mm(np.c_[u0, np.full_like(u0, np.deg2rad(-100.0))])
    per_10deg = np.linalg.norm(np.diff(x, axis=0), axis=1)  # (13,) [mm]
    ratio = per_10deg[-1] / per_10deg[0]
    assert ratio < 0.85, f"last/first displacement per 10 deg = {ratio:.2f} (limit 0.85)"


def test_nonlinear_damping():
    """A larger release rings relatively less: damping grows with speed.

    The load is held, then removed at once (load_g -> 0, so the mass is the same in every
    case); the relative overshoot of y2 past its new rest is compared for a small and a
    large release. Hysteresis and creep are off. With linear damping the relative overshoot
    would not fall with amplitude; hardening (higher stiffness, so less damping ratio) and
    a tendon going slack on the upswing would both raise it, so the fall is the drag.
    """
    overshoot = {}
    for load_g in (10.0, 300.0):
        p = quiet(hysteresis_scale=0.0, creep_scale=0.0, load_g=load_g)
        plant = SoftActuator(p)
        u = np.asarray(p.u_start_rad)
        _, y_loaded, _ = hold(plant, u, samples(3.0))
        p.load_g = 0.0
        _, y, _ = hold(plant, u, samples(2.0))
        rest, release = y[-1, 2], y[-1, 2] - y_loaded[-1, 2]
        overshoot[load_g] = (y[:, 2].max() - rest) / release
    small, large = overshoot[10.0], overshoot[300.0]
    assert small > 0.05, f"small release overshoot {small:.3f} (limit > 0.05): no ringing seen"
    assert large < 0.6 * small, (
        f"relative overshoot {large:.3f} for 300 g vs {small:.3f} for 10 g (limit 0.6x)")


def test_hysteresis_loop():
    gap, swing = triangle_gap()
    assert gap / swing >= 0.10, f"hysteresis gap {gap:.2f} / swing {swing:.2f} mm < 10 %"
    # Without Bouc-Wen the creep branches leave a small rate-dependent loop (about 3 % at
    # this 20 s period); without both the loop closes.
    gap0, swing0 = triangle_gap(hysteresis_scale=0.0)
    assert gap0 / swing0 < 0.04, f"hysteresis_scale=0: gap {gap0:.2f} / {swing0:.2f} mm >= 4 %"
    gap00, swing00 = triangle_gap(hysteresis_scale=0.0, creep_scale=0.0)
    assert gap00 / swing00 < 0.01, (
        f"no hysteresis, no creep: gap {gap00:.3f} / {swing00:.2f} mm >= 1 %")


def test_creep():
    d = step_response(np.array([0.6, 0.6]), hold_s=30.0)
    axis = int(np.argmax(np.abs(d[samples(1.0) - 1])))
    creep = (d[-1, axis] - d[samples(1.0) - 1, axis]) / d[samples(1.0) - 1, axis]
    assert abs(creep) >= 0.02, f"creep 1 s -> 30 s on y{axis} = {creep:.2%} of the step (< 2 %)"
    d0 = step_response(np.array([0.6, 0.6]), hold_s=30.0, creep_scale=0.0)
    creep0 = (d0[-1, axis] - d0[samples(1.0) - 1, axis]) / d0[samples(1.0) - 1, axis]
    assert abs(creep0) < 0.005, f"creep_scale=0: creep {creep0:.2%} (limit 0.5 %)"


def test_workspace_range():
    plant = SoftActuator(quiet())
    g = np.deg2rad(np.linspace(-100.0, 50.0, 16))
    grid = np.array([[a, b] for a in g for b in g])  # (256, 2)
    x = plant.static_position_mm(grid)
    span = x.max(axis=0) - x.min(axis=0)
    ratio = span / WORKSPACE_TARGET_MM
    assert np.all(np.abs(ratio - 1.0) <= 0.25), (
        f"workspace range {span.round(1)} mm vs target {WORKSPACE_TARGET_MM} (+/-25 %)")


def test_load_along_gravity():
    p = quiet()
    plant = SoftActuator(p)
    u = np.asarray(p.u_start_rad)
    _, y, _ = hold(plant, u, samples(2.0))
    p.load_g = 137.0  # changed mid-run: step() reads params afresh
    _, y_loaded, _ = hold(plant, u, samples(4.0))
    dy2 = y_loaded[-1, 2] - y[-1, 2]
    assert dy2 <= -2.0, f"+137 g moved y2 by {dy2:.2f} mm (limit <= -2)"
    p.load_g = 0.0
    _, y_back, _ = hold(plant, u, samples(4.0))
    assert y_back[-1, 2] - y_loaded[-1, 2] >= 2.0, "removing the load did not lift the mesh"


# ----------------------------------------------------------------------------- sensors
def test_sensor_range_and_quantisation():
    p = PlantParams(em_disturbance=0.05)
    plant = SoftActuator(p, batch=8, seed=2)
    lo, hi = np.asarray(p.u_min_rad), np.asarray(p.u_max_rad)
    rng = np.random.default_rng(2)
    readings = np.array([plant.step(lo + (hi - lo) * rng.random((8, 2))).sensors
                         for _ in range(240)])  # (240, 8, 11)
    assert readings.shape[-1] == W_SENSORS
    assert readings.min() >= 0.0 and readings.max() <= 1.0, (
        f"sensors in [{readings.min()}, {readings.max()}], allowed [0, 1]")
    counts = readings * plant.calibration_max  # (240, 8, 11)
    err = np.max(np.abs(counts - np.round(counts)))
    assert err < 1e-6, f"sensors x calibration_max off integers by {err:.3g}"
    assert plant.calibration_max.max() <= ADC_FULL_SCALE, "calibration maximum beyond 12 bits"


def test_sensor_white_noise():
    p = PlantParams(sensor_drift=0.0, mocap_noise_mm=0.0)
    plant = SoftActuator(p, seed=4)
    readings, _, _ = hold(plant, np.asarray(p.u_start_rad), samples(5.0))
    counts = readings * plant.calibration_max  # (600, 11)
    # Differences cancel the slow creep of the pose; white noise of std s gives std s*sqrt(2).
    std = np.diff(counts, axis=0).std(axis=0) / np.sqrt(2.0) / ADC_FULL_SCALE  # (11,)
    assert np.all((std > 0.005) & (std < 0.02)), f"white-noise std {std.round(4)} not in 0.5-2 %"


def test_sensor_drift():
    """Drift alone: std across plants ~ sensor_drift, and nearly unchanged after 5 s."""
    b = 200
    p = PlantParams(sensor_noise=0.0, mocap_noise_mm=0.0)  # drift 0.01 by default
    plant = SoftActuator(p, batch=b, seed=6)
    reference = SoftActuator(quiet(), batch=1)  # same mechanics, no drift
    u = np.asarray(p.u_start_rad)
    first = plant.reset().sensors * plant.calibration_max  # (b, 11) counts
    ref_first = reference.reset().sensors * reference.calibration_max
    for _ in range(samples(5.0) - 1):
        plant.step(np.tile(u, (b, 1)))
        reference.step(u[None])
    later = plant.step(np.tile(u, (b, 1))).sensors * plant.calibration_max
    ref_later = reference.step(u[None]).sensors * reference.calibration_max
    keep = (first < plant.calibration_max).all(axis=0) & (later < plant.calibration_max).all(0)
    d0 = ((first - ref_first) / ADC_FULL_SCALE)[:, keep]  # (b, kept channels)
    d5 = ((later - ref_later) / ADC_FULL_SCALE)[:, keep]
    std = d0.std(axis=0)
    assert keep.sum() >= 8, f"only {keep.sum()} channels unsaturated"
    assert np.all((std > 0.7 * p.sensor_drift) & (std < 1.3 * p.sensor_drift)), (
        f"drift std {std.round(4)}, expected {p.sensor_drift} +/-30 %")
    corr = np.array([np.corrcoef(d0[:, j], d5[:, j])[0, 1] for j in range(d0.shape[1])])
    assert corr.min() > 0.9, f"drift correlation over 5 s {corr.round(3)} (limit > 0.9)"


def test_sensors_are_not_a_linear_copy_of_position():
    """A linear fit sensors -> position leaves R^2 <= 0.98 on some axis, even noise-free.

    Noise-free: the nonlinearity (tension channels, hysteretic strain, saturation) alone
    keeps the fit off, under a rich excitation and over a static grid of settled poses.
    """
    grid = np.deg2rad(np.linspace(-100.0, 50.0, 12))
    poses = np.array([[a, b] for a in grid for b in grid])  # (144, 2)
    plant = SoftActuator(quiet(), batch=len(poses))
    for _ in range(samples(2.5)):
        obs = plant.step(poses)
    r2_static = linear_r2(obs.sensors, obs.position_mm)
    assert r2_static.min() <= 0.98, f"static noise-free R^2 {r2_static.round(4)}: all > 0.98"
    r2_quiet = linear_r2(*rich_excitation(quiet()))
    assert r2_quiet.min() <= 0.98, f"noise-free R^2 {r2_quiet.round(4)}: all > 0.98"
    r2 = linear_r2(*rich_excitation(PlantParams()))
    assert r2.min() <= 0.98, f"default-noise R^2 {r2.round(4)}: all > 0.98"


def test_em_disturbance_hits_em_channels_only():
    runs = {}
    for em in (0.0, 0.05):
        p = PlantParams()
        plant = SoftActuator(p, seed=3)
        p.em_disturbance = em  # the magnets arrive after calibration
        plant.reset()
        runs[em], _, _ = hold(plant, np.asarray(p.u_start_rad), samples(2.0))
    diff = np.abs(runs[0.05] - runs[0.0])  # (240, 11)
    others = [j for j in range(W_SENSORS) if j not in EM_CHANNEL_IDS]
    assert np.max(diff[:, others]) == 0.0, f"non-EM channels changed by {diff[:, others].max()}"
    em_change = diff[:, EM_CHANNEL_IDS].mean(axis=0)
    assert np.all(em_change > 0.02), f"EM channels changed by only {em_change.round(3)} (> 0.02)"


# ----------------------------------------------------------------------------- motion capture
def test_mocap_noise():
    noisy, clean = SoftActuator(PlantParams(), seed=8), SoftActuator(quiet(), seed=8)
    u = np.deg2rad([-20.0, 0.0])
    _, y_noisy, _ = hold(noisy, u, samples(10.0))
    _, y_clean, _ = hold(clean, u, samples(10.0))
    std = (y_noisy - y_clean).std(axis=0)
    assert np.all((std > 0.09) & (std < 0.11)), f"mocap noise std {std.round(4)} mm, want 0.1"


# ----------------------------------------------------------------------------- determinism, batch
def test_same_seed_same_observations_different_seed_differs():
    rng = np.random.default_rng(0)
    u = np.deg2rad(-100.0 + 150.0 * rng.random((120, 2)))
    runs = []
    for seed in (11, 11, 12):
        plant = SoftActuator(seed=seed)
        obs = [plant.step(uk) for uk in u]
        runs.append(np.array([np.r_[o.sensors, o.position_mm, o.servo_rad] for o in obs]))
    assert np.array_equal(runs[0], runs[1]), "same seed, different observations"
    n_sensor_diff = np.sum(runs[0][:, :W_SENSORS] != runs[2][:, :W_SENSORS])
    assert n_sensor_diff > 0.9 * 120 * W_SENSORS, f"seeds 11, 12: only {n_sensor_diff} differ"
    assert np.array_equal(runs[0][:, -2:], runs[2][:, -2:]), "servos depend on the seed"


def test_batch_is_independent_plants_with_same_mechanics():
    b = 3
    rng = np.random.default_rng(1)
    u = np.deg2rad(-100.0 + 150.0 * rng.random((120, b, 2)))  # a different path per plant
    batch = SoftActuator(quiet(sensor_noise=0.01), batch=b, seed=9)
    obs = [batch.step(uk) for uk in u]
    x_batch = np.array([o.position_mm for o in obs])  # (120, b, 3)
    s_batch = np.array([o.sensors for o in obs])  # (120, b, 11)
    for i in range(b):
        single = SoftActuator(quiet(), seed=9)
        x_single = np.array([single.step(uk[i]).position_mm for uk in u])
        max_diff = np.max(np.abs(x_batch[:, i] - x_single))
        assert max_diff < 1e-9, f"plant {i} of the batch differs from a single plant: {max_diff}"
    same = SoftActuator(quiet(sensor_noise=0.01), batch=b, seed=9)
    s_same = np.array([same.step(np.tile(uk[0], (b, 1))).sensors for uk in u])
    for i in range(1, b):
        assert np.mean(s_same[:, i] != s_same[:, 0]) > 0.9, f"plant {i} shares plant 0's noise"
    assert s_batch.shape == (120, b, W_SENSORS)


def test_step_rejects_wrong_shape():
    with pytest.raises(ValueError):
        SoftActuator().step(np.zeros((1, 2)))
    with pytest.raises(ValueError):
        SoftActuator(batch=4).step(np.zeros(2))


# ----------------------------------------------------------------------------- speed
def test_speed_1e5_samples():
    """B = 100 plants x 1000 steps in < 12 s (the 1 M samples in < 2 min target, scaled 10x).

    The full 1 M-sample measurement is benchmarks/plant_speed.py.
    """
    b = 100
    plant = SoftActuator(batch=b)
    u = np.tile(np.asarray(plant.params.u_start_rad), (b, 1)) + 0.1
    t0 = time.perf_counter()
    for _ in range(1000):
        plant.step(u)
    elapsed = time.perf_counter() - t0
    assert elapsed < 12.0, f"1e5 samples took {elapsed:.2f} s (limit 12 s)"


def test_one_load_per_plant_of_a_batch():
    """load_g (B,) loads each plant of a batch with its own mass, as B separate plants."""
    loads_g = np.array([0.0, 60.0, 137.0])
    batch = SoftActuator(quiet(load_g=loads_g), batch=3)
    batch.reset()
    u = np.tile(np.deg2rad([-40.0, -20.0]), (3, 1))
    for _ in range(samples(1.5)):
        y_batch = batch.step(u).position_mm
    for i, load_g in enumerate(loads_g):
        one = SoftActuator(quiet(load_g=float(load_g)))
        one.reset()
        for _ in range(samples(1.5)):
            y = one.step(u[0]).position_mm
        np.testing.assert_allclose(y_batch[i], y, rtol=0, atol=1e-9)
    assert y_batch[2, 2] < y_batch[1, 2] < y_batch[0, 2] - 1.0


# ----------------------------------------------------------------------------- parameter ranges
# The largest allowed value of each scalar PlantParams field.
LIMITS = {"load_g": MAX_LOAD_G,
          **{key: top for key, (top, _) in {**POSITIVE_PARAMS, **NON_NEGATIVE_PARAMS}.items()}}


def just_above(key):
    return LIMITS[key] + 1 if key == "substeps" else float(np.nextafter(LIMITS[key], np.inf))


def test_every_scalar_parameter_has_a_range_that_holds_its_default():
    default = PlantParams()
    scalars = {f.name for f in fields(PlantParams)
               if not isinstance(getattr(default, f.name), np.ndarray)}
    assert scalars == set(LIMITS), scalars ^ set(LIMITS)
    for key in scalars:
        check_param("PlantParams()", key, getattr(default, key))


@pytest.mark.parametrize("key", sorted(LIMITS))
def test_upper_limits_are_refused_in_one_line_naming_key_value_and_range(key):
    top, above = LIMITS[key], just_above(key)
    check_param("--plant", key, top)  # the limit itself is allowed
    with pytest.raises(InputError) as err:
        check_param(f"--plant '{key}={above!r}'", key, above)
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"--plant '{key}={above!r}'"), message
    assert f" {above!r}" in message and f"<= {top:g}" in message, message
    assert ("mass >= 0" if key == "load_g" else f"{key} {above!r} must be >") in message, message


def test_mass_limits_name_the_option():
    check_mass("--max-load-g", MAX_LOAD_G)
    for bad in (-1.0, just_above("load_g"), 1e308, float("nan"), float("inf")):
        with pytest.raises(InputError, match=r"^--max-load-g .*: must be a finite mass >= 0 "
                                             r"and <= 50000 g \(the most"):
            check_mass("--max-load-g", bad)


@pytest.mark.parametrize("key", ["load_g", "sensor_noise", "sensor_drift", "em_disturbance",
                                 "mocap_noise_mm", "servo_speed_rad_s", "servo_lag_s",
                                 "substeps"])
def test_the_twin_runs_cleanly_at_the_limits(key):
    """At each limit (set after the reset, which step() reads afresh) the twin steps 1.5 s at
    the top corner and 0.5 s at the bottom one, the largest load taken off in between,
    finite and without a RuntimeWarning."""
    plant = SoftActuator(quiet())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        setattr(plant.params, key, LIMITS[key])
        s_top, y_top, _ = hold(plant, np.deg2rad([50.0, 50.0]), samples(1.5))
        plant.params.load_g = 0.0
        s_low, y_low, _ = hold(plant, np.deg2rad([-100.0, -100.0]), samples(0.5))
    for a in (s_top, y_top, s_low, y_low):
        assert np.all(np.isfinite(a)), key
    if key == "load_g":  # 50 kg pulls the mesh far down; it comes back up once taken off
        assert y_top[-1, 2] < -100.0 < y_low[-1, 2], (y_top[-1], y_low[-1])


@pytest.mark.parametrize("key", ["stiffness_scale", "hysteresis_scale", "creep_scale"])
def test_material_scales_at_the_limit_report_a_divergence_without_warnings(key):
    """Steel-like stiffness is allowed but beyond what 10 sub-steps integrate: one clean
    InputError naming the parameter, no RuntimeWarning before it."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InputError, match=f"diverged.*{key}={MAX_MATERIAL_SCALE}"):
            SoftActuator(PlantParams(**{key: MAX_MATERIAL_SCALE}))
