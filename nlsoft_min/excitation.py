"""Step 1 (data collection): the three-stage excitation sequence of the paper.

Paper, Sec. "Nonlinear Online Controller", "Step 1: Data collection" and Fig. model
(first row): the servos are driven through a three-stage input sequence, repeated
200 times, while the sensors l, the motion-capture position y and the commands u are
logged at 120 Hz. The paper shows the stages only as a plot; the stages here follow it:

1. slow triangle sweeps of each servo over its full range, the other servo held at its
   start angle (maps the quasi-static, hysteretic response of each tendon alone);
2. combined sweeps of both servos: a sum of sines at several frequencies from 0.05 to
   2 Hz per servo, detuned between the servos so the path in (u0, u1) is Lissajous-like
   and covers the plane (couples the tendons and excites the dynamics);
3. random steps and ramps: random levels held for random times, a share of the levels
   drawn near the start pose (docs/facts.md, "Coverage matters": dwell near the operating
   region as well as sweeping the range).

Notation (shapes in comments):
    T        samples in one repeat, (STAGE1_SWEEP_S * 2 + STAGE2_S + STAGE3_S
             + STAGE3_RETURN_S) / dt_s = 7200 at 120 Hz
    m = 2    control inputs (servo angles u0, u1) [rad]

Every repeat begins and ends exactly at the start pose, so consecutive repeats and the
plant's reset pose join without a jump; stages 1 and 2 are the same in every repeat,
stage 3 is drawn from the generator.
"""

from __future__ import annotations

import numpy as np

from nlsoft_min.errors import InputError
from nlsoft_min.plant import check_mass

DT_S = 1 / 120  # [s] the paper's sampling period (120 Hz); data.collect passes plant.DT_S

# Stage 1: one triangle start -> u_max -> u_min -> start per servo, at constant speed.
# 8 s for the 300 deg path of the default limits is ~0.65 rad/s, slow next to the
# mesh's dynamics, so the sweep traces the quasi-static (hysteresis) curve of Fig. problem C.
STAGE1_SWEEP_S = 8.0  # [s] per servo

# Stage 2: sum of sines, 24 s, faded in and out of the start pose.
STAGE2_S = 24.0  # [s] long enough for ~1 period of the slowest component (0.05 Hz)
STAGE2_FADE_S = 2.0  # [s] raised-cosine fade from / back to the start pose, no jump
# Component frequencies [Hz]: 0.05-2 Hz spans quasi-static to beyond the ~1 Hz region
# where a tendon-driven mesh starts to lag; servo 1 is detuned (not integer ratios) so
# the (u0, u1) path does not close on itself and fills the plane (Lissajous-like).
STAGE2_FREQS_HZ = (
    (0.05, 0.2, 0.5, 1.0, 2.0),  # servo 0
    (0.07, 0.3, 0.7, 1.3, 1.7),  # servo 1
)
# Component amplitudes fall as 1/sqrt(f): the slow components move the pose across the
# range while the fast ones add small, quick motions whose speed (~2 pi f a) stays
# within what a Dynamixel RX-64 follows (~6 rad/s no-load).
STAGE2_AMPLITUDE_EXPONENT = -0.5

# Stage 3: random levels held for random times, some reached by a ramp.
STAGE3_S = 19.0  # [s] of random steps/ramps, then the return ramp below
STAGE3_RETURN_S = 1.0  # [s] linear ramp back to the start pose, so every repeat ends there
STAGE3_HOLD_S = (0.1, 2.0)  # [s] uniform hold time: 0.1 s is ~a servo's settle time, 2 s
# lets the mesh creep and settle (step response and steady state both in the data)
STAGE3_RAMP_SHARE = 0.3  # share of segments that ramp to their level instead of stepping
STAGE3_NEAR_START_SHARE = 0.5  # share of levels drawn near the start pose (docs/facts.md:
# a full-range random excitation put only 3 % of samples within 0.3 rad of it)
STAGE3_NEAR_START_RAD = 0.3  # [rad] half-width of the box around the start pose
STAGE3_AT_START_SHARE = 0.2  # share of levels exactly at the start pose: every closed-loop
# run starts at rest there, and without such rests the models learned a drift of 1-3 mm
# per 100 ms at rest at the start pose (docs/controller.md)

# Loads hung on during collection (the rig's operator hangs weights on and off; docs/facts.md,
# "Coverage matters"): without them the models never see the sensors of a loaded mesh and
# the controller cannot tell a load from a move (docs/results.md, "Robustness").
LOAD_HOLD_S = (2.0, 8.0)  # [s] uniform time a load stays on or off: long next to the mesh's
# ~0.1 s settling, short enough for ~10 changes per 60 s repeat
LOAD_OFF_SHARE = 0.8  # share of segments with no load, so the unloaded mesh dominates


def _samples(duration_s: float, dt_s: float) -> int:
    """Number of samples in a stage of ``duration_s`` at period ``dt_s``."""
    return int(round(duration_s / dt_s))


def _check_limits(u_min_rad, u_max_rad, u_start_rad):
    """Return the three (m,) arrays, raising InputError if they are inconsistent."""
    u_min = np.asarray(u_min_rad, dtype=float).reshape(-1)  # (m,)
    u_max = np.asarray(u_max_rad, dtype=float).reshape(-1)  # (m,)
    u_start = np.asarray(u_start_rad, dtype=float).reshape(-1)  # (m,)
    if not (u_min.shape == u_max.shape == u_start.shape == (2,)):
        raise InputError(
            f"u_min_rad, u_max_rad, u_start_rad: shapes {u_min.shape}, {u_max.shape}, "
            f"{u_start.shape}; expected (2,) each"
        )
    if not np.all(u_min < u_max):
        raise InputError(f"u_min_rad = {u_min} must be below u_max_rad = {u_max}")
    if not np.all((u_min <= u_start) & (u_start <= u_max)):
        raise InputError(f"u_start_rad = {u_start} is outside [{u_min}, {u_max}]")
    return u_min, u_max, u_start


def stage1_sweeps(u_min_rad, u_max_rad, u_start_rad, dt_s: float = DT_S) -> np.ndarray:
    """Stage 1: triangle start -> max -> min -> start of servo 0, then of servo 1.

    Returns (2 * STAGE1_SWEEP_S / dt_s, 2) commands [rad]; the servo not sweeping is held
    at its start angle. Constant speed within a sweep: knot times are proportional to the
    distance travelled.
    """
    u_min, u_max, u_start = _check_limits(u_min_rad, u_max_rad, u_start_rad)
    n1 = _samples(STAGE1_SWEEP_S, dt_s)
    phase = np.arange(n1) / (n1 - 1)  # (n1,) in [0, 1], last sample back at the start
    sweeps = []
    for i in range(2):
        knots_rad = np.array([u_start[i], u_max[i], u_min[i], u_start[i]])  # (4,)
        distance = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(knots_rad)))])  # (4,)
        u = np.tile(u_start, (n1, 1))  # (n1, 2)
        u[:, i] = np.interp(phase, distance / distance[-1], knots_rad)
        sweeps.append(u)
    return np.concatenate(sweeps)  # (2*n1, 2)


def stage2_sines(u_min_rad, u_max_rad, u_start_rad, dt_s: float = DT_S) -> np.ndarray:
    """Stage 2: sum of sines per servo, faded in from and out to the start pose.

    Equations (i = servo, k = component, e = fade envelope):
        s_i(t) = sum_k a_k sin(2 pi f_ik t + phi_k),  a_k = f_ik ** STAGE2_AMPLITUDE_EXPONENT
        L_i(t) = c_i + h_i s_i(t) / max_t |s_i(t)|     c, h = centre, half-width of range
        u_i(t) = u_start_i + e(t) (L_i(t) - u_start_i)
    phi_k are Schroeder phases (-pi k (k-1) / K), which keep the crest factor low so the
    normalised sum spreads over the range instead of spending its time near the centre;
    servo 1 is shifted by a quarter turn. u is a convex combination of the start pose and
    L, both inside the limits, so u is too; L reaches a limit at its largest peak.
    Returns (STAGE2_S / dt_s, 2) commands [rad].
    """
    u_min, u_max, u_start = _check_limits(u_min_rad, u_max_rad, u_start_rad)
    n2 = _samples(STAGE2_S, dt_s)
    t_s = np.arange(n2) * dt_s  # (n2,)
    centre, half = (u_max + u_min) / 2, (u_max - u_min) / 2  # (2,), (2,)
    u = np.empty((n2, 2))
    for i in range(2):
        f_hz = np.asarray(STAGE2_FREQS_HZ[i])  # (K,)
        k = np.arange(len(f_hz))  # (K,)
        phi = -np.pi * k * (k - 1) / len(f_hz) + i * np.pi / 2  # (K,) Schroeder phases
        a = f_hz**STAGE2_AMPLITUDE_EXPONENT  # (K,)
        s = np.sin(2 * np.pi * t_s[:, None] * f_hz + phi) @ a  # (n2,)
        L = centre[i] + half[i] * s / np.max(np.abs(s))  # (n2,)
        u[:, i] = L
    # Raised-cosine fade: 0 at both ends exactly, 1 in the middle.
    to_edge_s = np.minimum(t_s, t_s[-1] - t_s)  # (n2,) time to the nearer end
    e = 0.5 - 0.5 * np.cos(np.pi * np.clip(to_edge_s / STAGE2_FADE_S, 0.0, 1.0))  # (n2,)
    return u_start + e[:, None] * (u - u_start)  # (n2, 2)


def stage3_steps(
    rng: np.random.Generator, u_min_rad, u_max_rad, u_start_rad, dt_s: float = DT_S
) -> np.ndarray:
    """Stage 3: random levels held for random times, some ramped, then a ramp to start.

    Each segment draws a hold time in STAGE3_HOLD_S, a level (with probability
    STAGE3_AT_START_SHARE the start pose itself, with probability STAGE3_NEAR_START_SHARE
    within STAGE3_NEAR_START_RAD of it, otherwise uniform over the limits) and whether it
    ramps linearly to the level over its hold time (STAGE3_RAMP_SHARE) or steps to it.
    Segments start from the start pose and are cut at STAGE3_S; a STAGE3_RETURN_S ramp
    then brings the servos back to the start pose.
    Returns ((STAGE3_S + STAGE3_RETURN_S) / dt_s, 2) commands [rad].
    """
    u_min, u_max, u_start = _check_limits(u_min_rad, u_max_rad, u_start_rad)
    n3 = _samples(STAGE3_S, dt_s)
    near_lo = np.maximum(u_min, u_start - STAGE3_NEAR_START_RAD)  # (2,)
    near_hi = np.minimum(u_max, u_start + STAGE3_NEAR_START_RAD)  # (2,)
    segments, n_done, level = [], 0, u_start
    while n_done < n3:  # one pass per segment (~20), not per sample
        n_hold = max(1, _samples(rng.uniform(*STAGE3_HOLD_S), dt_s))
        draw = rng.random()
        if draw < STAGE3_AT_START_SHARE:
            target = u_start  # (2,)
        elif draw < STAGE3_AT_START_SHARE + STAGE3_NEAR_START_SHARE:
            target = rng.uniform(near_lo, near_hi)  # (2,)
        else:
            target = rng.uniform(u_min, u_max)  # (2,)
        if rng.random() < STAGE3_RAMP_SHARE:
            segment = np.linspace(level, target, n_hold + 1)[1:]  # (n_hold, 2)
        else:
            segment = np.tile(target, (n_hold, 1))  # (n_hold, 2)
        segments.append(segment)
        n_done += n_hold
        level = target
    u = np.concatenate(segments)[:n3]  # (n3, 2)
    n_ret = _samples(STAGE3_RETURN_S, dt_s)
    back = np.linspace(u[-1], u_start, n_ret + 1)[1:]  # (n_ret, 2), ends at the start pose
    return np.concatenate([u, back])


def one_repeat(
    rng: np.random.Generator, u_min_rad, u_max_rad, u_start_rad, dt_s: float = DT_S
) -> np.ndarray:
    """One repeat of the three-stage sequence: (T, 2) servo commands [rad].

    Args:
        rng: generator for stage 3 (stages 1 and 2 are deterministic).
        u_min_rad, u_max_rad: (2,) servo limits [rad]; the sequence stays inside them.
        u_start_rad: (2,) start pose [rad]; the sequence begins and ends exactly there.
        dt_s: sampling period [s].
    """
    u = np.concatenate(
        [
            stage1_sweeps(u_min_rad, u_max_rad, u_start_rad, dt_s),
            stage2_sines(u_min_rad, u_max_rad, u_start_rad, dt_s),
            stage3_steps(rng, u_min_rad, u_max_rad, u_start_rad, dt_s),
        ]
    )  # (T, 2)
    # Every stage is built inside the limits; the clip only removes 1-ulp rounding excess
    # (e.g. centre + half-width at a stage-2 peak) so "inside" holds exactly.
    return np.clip(u, u_min_rad, u_max_rad)


def sequence(
    repeats: int, seed, u_min_rad, u_max_rad, u_start_rad, dt_s: float = DT_S
) -> np.ndarray:
    """``repeats`` repeats of the sequence: (repeats, T, 2) servo commands [rad].

    Every repeat has the same stages 1 and 2 and its own stage 3, all drawn from
    ``np.random.default_rng(seed)`` (an int or a tuple of ints), so the result is a
    function of ``seed``.
    """
    if int(repeats) != repeats or repeats < 1:
        raise InputError(f"repeats = {repeats}: must be a positive integer")
    rng = np.random.default_rng(seed)
    return np.stack(
        [one_repeat(rng, u_min_rad, u_max_rad, u_start_rad, dt_s) for _ in range(int(repeats))]
    )


def load_schedule(repeats: int, T: int, seed, max_load_g: float, dt_s: float = DT_S) -> np.ndarray:
    """Mass at the end effector [g] per repeat and sample: (repeats, T), piecewise constant.

    Each segment lasts uniform(LOAD_HOLD_S) and carries no load with probability
    LOAD_OFF_SHARE, otherwise uniform(0, max_load_g) grams; ``max_load_g`` = 0 gives all
    zeros. Drawn from ``np.random.default_rng(seed)``, independent of the commands.
    """
    check_mass("max_load_g", max_load_g)
    rng = np.random.default_rng(seed)
    loads_g = np.zeros((int(repeats), int(T)))  # (R, T)
    for r in range(int(repeats)):
        k = 0
        while k < T:  # one pass per segment (~10 per repeat)
            n_hold = max(1, _samples(rng.uniform(*LOAD_HOLD_S), dt_s))
            if rng.random() >= LOAD_OFF_SHARE:
                loads_g[r, k:k + n_hold] = rng.uniform(0.0, max_load_g)
            k += n_hold
    return loads_g
