"""The three-stage excitation (excitation.py): limits, start pose, stages, determinism."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nlsoft_min import excitation as ex
from nlsoft_min.errors import InputError
from nlsoft_min.plant import DT_S, PlantParams

P = PlantParams()
LIMITS = (P.u_min_rad, P.u_max_rad, P.u_start_rad)
N1 = 2 * round(ex.STAGE1_SWEEP_S / DT_S)  # samples in stage 1
N2 = round(ex.STAGE2_S / DT_S)  # samples in stage 2
RETURN = round(ex.STAGE3_RETURN_S / DT_S)  # samples of the final ramp back to start


@pytest.fixture(scope="module")
def U():
    return ex.sequence(20, 0, *LIMITS)  # (20, T, 2)


def test_sample_period_matches_plant():
    assert ex.DT_S == DT_S


def test_shape_about_sixty_seconds(U):
    assert U.shape == (20, 7200, 2)
    assert U.shape[1] * DT_S == pytest.approx(60.0)
    assert N1 + N2 + round((ex.STAGE3_S + ex.STAGE3_RETURN_S) / DT_S) == U.shape[1]


def test_within_limits(U):
    below = (P.u_min_rad - U).max()
    above = (U - P.u_max_rad).max()
    assert below <= 0 and above <= 0, f"outside limits by {max(below, above):.3g} rad"


def test_starts_and_ends_at_start_pose_smoothly(U):
    np.testing.assert_array_equal(U[:, 0], np.broadcast_to(P.u_start_rad, (20, 2)))
    np.testing.assert_array_equal(U[:, -1], np.broadcast_to(P.u_start_rad, (20, 2)))
    first_step = np.abs(U[:, 1] - U[:, 0]).max()
    last_step = np.abs(U[:, -1] - U[:, -2]).max()
    assert first_step < 0.01 and last_step < 0.05, (first_step, last_step)  # [rad/sample]


def test_stages_join_at_start_pose():
    u12 = np.concatenate([ex.stage1_sweeps(*LIMITS), ex.stage2_sines(*LIMITS)])
    for k in (N1 // 2 - 1, N1 // 2, N1 - 1, N1, N1 + N2 - 1):
        np.testing.assert_allclose(u12[k], P.u_start_rad, atol=1e-12, err_msg=f"sample {k}")


def test_deterministic_per_seed():
    np.testing.assert_array_equal(ex.sequence(3, 7, *LIMITS), ex.sequence(3, 7, *LIMITS))


def test_seeds_and_repeats_differ_only_in_stage3():
    a, b = ex.sequence(2, 1, *LIMITS), ex.sequence(2, 2, *LIMITS)
    np.testing.assert_array_equal(a[:, : N1 + N2], b[:, : N1 + N2])
    np.testing.assert_array_equal(a[0, : N1 + N2], a[1, : N1 + N2])
    assert np.abs(a[:, N1 + N2 :] - b[:, N1 + N2 :]).max() > 0.5
    assert np.abs(a[0, N1 + N2 :] - a[1, N1 + N2 :]).max() > 0.5


def test_sweeps_cover_the_range(U):
    span = P.u_max_rad - P.u_min_rad  # (2,)
    stage1, stage2 = U[0, :N1], U[0, N1 : N1 + N2]
    cover1 = (stage1.max(0) - stage1.min(0)) / span
    cover2 = (stage2.max(0) - stage2.min(0)) / span
    assert np.all(cover1 >= 0.95), cover1
    assert np.all(cover2 >= 0.90), cover2
    # Stage 1 sweeps one servo at a time: the other sits at its start angle.
    half = N1 // 2
    np.testing.assert_array_equal(stage1[:half, 1], P.u_start_rad[1])
    np.testing.assert_array_equal(stage1[half:, 0], P.u_start_rad[0])


def test_speeds_slow_sweeps_and_servo_feasible_sines(U):
    speed = np.abs(np.diff(U[0], axis=0)) / DT_S  # (T-1, 2) [rad/s]
    assert speed[: N1 - 1].max() < 1.0  # stage 1 is quasi-static
    assert speed[N1 : N1 + N2 - 1].max() < P.servo_speed_rad_s  # stage 2 can be followed


def test_stage2_spans_the_frequency_band():
    f = np.concatenate(ex.STAGE2_FREQS_HZ)
    assert f.min() == pytest.approx(0.05) and f.max() == pytest.approx(2.0)


def test_stage3_dwells_near_the_start_pose(U):
    stage3 = U[:, N1 + N2 : -RETURN]  # (20, n3, 2), without the final ramp
    near = np.all(np.abs(stage3 - P.u_start_rad) <= ex.STAGE3_NEAR_START_RAD, axis=-1)
    share = near.mean()
    # docs/facts.md: a full-range random excitation put ~3 % of samples there.
    assert 0.3 <= share <= 0.8, f"share of stage-3 samples near start = {share:.3f}"
    assert near.mean(axis=1).min() > 0.05  # every repeat dwells there


def test_stage3_holds_last_at_most_2_s(U):
    stage3 = U[0, N1 + N2 : -RETURN]  # (n3, 2)
    same = np.all(np.diff(stage3, axis=0) == 0, axis=1)  # (n3-1,) sample equals the previous
    edges = np.flatnonzero(np.diff(np.concatenate([[0], same.astype(int), [0]])))
    held_s = (edges[1::2] - edges[0::2] + 1) * DT_S  # (runs,) duration of each held level
    assert held_s.size >= 5
    assert held_s.max() <= ex.STAGE3_HOLD_S[1] + 1e-9, held_s.max()
    assert np.median(held_s) >= ex.STAGE3_HOLD_S[0]


@settings(max_examples=25, deadline=None)
@given(
    lo=st.floats(-3.0, -0.5),
    width=st.floats(0.5, 4.0),
    frac=st.tuples(st.floats(0.0, 1.0), st.floats(0.0, 1.0)),
    seed=st.integers(0, 2**31),
)
def test_any_limits_respected(lo, width, frac, seed):
    u_min = np.array([lo, lo + 0.1])
    u_max = u_min + width
    u_start = u_min + np.array(frac) * width
    u = ex.one_repeat(np.random.default_rng(seed), u_min, u_max, u_start)
    outside = max((u_min - u).max(), (u - u_max).max())
    assert outside <= 0, f"outside limits by {outside:.3g} rad"
    np.testing.assert_allclose(u[[0, -1]], [u_start, u_start], atol=1e-12)


def test_bad_limits_raise_input_error():
    with pytest.raises(InputError, match="u_start_rad"):
        ex.sequence(1, 0, P.u_min_rad, P.u_max_rad, np.array([1.0, 0.0]))
    with pytest.raises(InputError, match="repeats"):
        ex.sequence(0, 0, *LIMITS)


# ----------------------------------------------------------------------- loads
def test_load_schedule_segments_levels_and_share():
    T = 7200
    L = ex.load_schedule(40, T, (5, 2), 150.0)  # (40, T) [g]
    assert L.shape == (40, T) and L.min() >= 0.0 and L.max() <= 150.0
    np.testing.assert_array_equal(L, ex.load_schedule(40, T, (5, 2), 150.0))
    assert not np.array_equal(L, ex.load_schedule(40, T, (6, 2), 150.0))
    lo, hi = (round(s / DT_S) for s in ex.LOAD_HOLD_S)
    loaded = 0
    for row in L:
        change = np.flatnonzero(np.diff(row)) + 1  # first sample of each new level
        bounds = np.concatenate(([0], change, [T]))
        held = np.diff(bounds)  # every level but the last, cut at T, is held its full time
        assert np.all(held[:-1] >= lo - 1), held
        # two neighbours can share a level (both unloaded): spans may add up, never fall short
        assert held[-1] >= 1 and np.all(held <= T)
        loaded += np.count_nonzero(row)
    share = loaded / L.size
    assert abs(share - (1 - ex.LOAD_OFF_SHARE)) < 0.08, share
    levels = np.unique(L[L > 0])
    assert levels.size > 30 and levels.min() < 30.0 and levels.max() > 120.0
    assert hi * DT_S == ex.LOAD_HOLD_S[1]


def test_load_schedule_zero_and_bad_masses():
    np.testing.assert_array_equal(ex.load_schedule(3, 100, 0, 0.0), np.zeros((3, 100)))
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(InputError, match="max_load_g"):
            ex.load_schedule(1, 10, 0, bad)
