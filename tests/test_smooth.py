"""Temporal smoothing: exact on polynomials, chosen by risk, gaps respected."""

import numpy as np
import pytest

from autolabel import smooth
from autolabel.rasterizer import so3_exp


def _track(n=64, noise=0.0, seed=0):
    t = np.arange(n, dtype=np.float64)
    truth = np.stack([10 * np.sin(t / 6.0), 5 * np.cos(t / 9.0), 0.02 * t**2], axis=1)
    rng = np.random.default_rng(seed)
    return truth, truth + rng.normal(0.0, noise, truth.shape)


@pytest.mark.parametrize("h", [2, 4, 6])
def test_quadratic_tracks_pass_unchanged(h):
    t = np.arange(30, dtype=np.float64)
    y = np.stack([3 + 0.5 * t - 0.1 * t**2, -2 * t, np.full_like(t, 7.0)], axis=1)
    ok = np.ones(30, bool)
    ok[[5, 6, 17]] = False  # gaps: the fit uses the true frame offsets
    out = smooth.smooth_track(y, ok, h)
    np.testing.assert_allclose(out, y, atol=1e-9)


def test_weights_match_closed_form_savitzky_golay():
    # The classic 5-point quadratic smoothing weights: (−3, 12, 17, 12, −3) / 35.
    idx, w = smooth.smoother_rows(np.ones(9, bool), 2, 2)[4]
    np.testing.assert_array_equal(idx, [2, 3, 4, 5, 6])
    np.testing.assert_allclose(w, np.array([-3, 12, 17, 12, -3]) / 35.0, atol=1e-12)


def test_noise_sigma_recovers_white_noise():
    _, y = _track(400, noise=0.8, seed=1)
    assert abs(smooth.noise_sigma(y, np.ones(400, bool)) - 0.8) < 0.08


def test_noisy_track_is_smoothed_and_clean_one_kept():
    truth, noisy = _track(96, noise=1.5, seed=2)
    ok = np.ones(96, bool)
    h = smooth.choose_half_window(noisy, ok)
    assert h >= 3
    raw = np.mean((noisy - truth) ** 2)
    assert np.mean((smooth.smooth_track(noisy, ok, h) - truth) ** 2) < 0.4 * raw
    # A clean, fast track (a 2 mm-amplitude wiggle every ~12 frames): a wide window would
    # round the motion off, so (almost) none is chosen and the track stays as it was.
    t = np.arange(96.0)
    fast = np.stack([2 * np.sin(t / 2), np.cos(t / 3), 0.1 * t], axis=1)
    clean = fast + np.random.default_rng(3).normal(0, 0.005, fast.shape)
    hc = smooth.choose_half_window(clean, ok)
    assert hc <= 2
    assert np.max(np.abs(smooth.smooth_track(clean, ok, hc) - fast)) < 0.05
    assert np.max(np.abs(smooth.smooth_track(clean, ok, 6) - fast)) > 0.3  # what a fixed window would do


def test_frames_not_ok_are_left_alone_and_not_used():
    truth, y = _track(40, noise=0.0)
    ok = np.ones(40, bool)
    ok[20] = False
    y = y.copy()
    y[20] += 100.0  # an outlier that must neither move nor pull its neighbours
    out = smooth.smooth_track(y, ok, 4)
    assert np.array_equal(out[20], y[20])
    np.testing.assert_allclose(out[ok], truth[ok], atol=0.05)


def test_rotations_constant_rate_kept_and_noise_reduced():
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    n = 50
    R = np.stack([np.asarray(so3_exp(np.asarray(0.03 * i * axis, np.float32)), np.float64) for i in range(n)])
    ok = np.ones(n, bool)
    np.testing.assert_allclose(smooth.smooth_rotations(R, ok, 4), R, atol=1e-5)
    rng = np.random.default_rng(4)
    Rn = np.stack([R[i] @ np.asarray(so3_exp(np.asarray(rng.normal(0, 0.05, 3), np.float32)), np.float64)
                   for i in range(n)])
    Rs = smooth.smooth_rotations(Rn, ok, 4)

    def angle(A, B):
        c = (np.trace(np.einsum("nji,njk->nik", A, B), axis1=1, axis2=2) - 1) / 2
        return np.arccos(np.clip(c, -1, 1))

    assert np.median(angle(Rs, R)) < 0.6 * np.median(angle(Rn, R))
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", Rs, Rs), np.broadcast_to(np.eye(3), (n, 3, 3)), atol=1e-6)


def test_disabled_and_too_short_tracks_pass_through():
    _, y = _track(10, noise=1.0)
    R = np.broadcast_to(np.eye(3), (10, 3, 3)).copy()
    ok = np.ones(10, bool)
    h = smooth.choose_half_window(y, ok, smooth.SmoothSettings(half_windows=(0,)))
    assert h == 0
    assert np.array_equal(smooth.smooth_track(y, ok, h), y) and np.array_equal(smooth.smooth_rotations(R, ok, h), R)
    assert smooth.choose_half_window(y[:3], ok[:3]) == 0  # no 4th difference: no σ


def test_noise_gain_is_the_closed_form_and_predicts_the_smoothed_error():
    # The 5-point quadratic weights (−3, 12, 17, 12, −3)/35 have Σw² = 595/1225 = 17/35.
    gain = smooth.noise_gain(np.ones(9, bool), 2, 2)
    assert gain[4] == pytest.approx(17 / 35, abs=1e-12)
    np.testing.assert_array_equal(smooth.noise_gain(np.ones(9, bool), 0), np.ones(9))
    # Monte Carlo: white noise through the smoother has variance σ² · Σw², at the track's
    # ends (one-sided fits: larger) as in its middle.
    truth, _ = _track(30)
    ok = np.ones(30, bool)
    errs = np.stack([smooth.smooth_track(_track(30, 1.0, seed)[1], ok, 5) - truth for seed in range(400)])
    np.testing.assert_allclose(np.mean(errs**2, axis=(0, 2)), smooth.noise_gain(ok, 5), rtol=0.12)


def test_trend_deviations_are_exact_on_quadratics_and_scaled_for_noise():
    t = np.arange(30, dtype=np.float64)
    y = np.stack([3 + 0.5 * t - 0.1 * t**2, -2 * t, np.full_like(t, 7.0)], axis=1)
    ok = np.ones(30, bool)
    r, _ = smooth.trend_deviations(y, ok, 5)
    np.testing.assert_allclose(r, 0.0, atol=1e-8)  # a quadratic is its own trend
    y[12, 1] += 4.0
    r, _ = smooth.trend_deviations(y, ok, 5)
    assert r[12] == pytest.approx(4.0, abs=1e-8)  # leave-one-out: the spike in full
    # White noise of unit variance: residual / scale has unit variance per coordinate, at the
    # one-sided ends (larger scale) as between neighbours.
    truth, _ = _track(30)
    z2 = []
    for seed in range(300):
        r, scale = smooth.trend_deviations(_track(30, 1.0, seed)[1], ok, 5)
        z2.append((r / scale) ** 2)
    np.testing.assert_allclose(np.mean(z2, axis=0), 3.0, rtol=0.2)
    assert scale[0] > 1.5 * scale[15]
