"""Particle-filter pieces: motion composition, noise, softmax, N_eff, resampling, params."""

from __future__ import annotations

from typing import get_args

import numpy as np
import pytest

from slam_core.config import RunParams
from slam_core.errors import ParameterError
from slam_core.particle_filter import (
    RESAMPLING,
    ResamplingMethod,
    effective_sample_size,
    log_softmax_update,
    motion_noise_sigma,
    predict,
    resample_indices,
    softmax,
)


def test_noise_in_proportion_to_motion_and_none_standing_still() -> None:
    sigma = motion_noise_sigma(np.array([0.3, 0.4, 0.02]), 0.1, 0.1)
    assert np.allclose(sigma, [0.05, 0.05, 0.002])
    rng = np.random.default_rng(1)
    particles = rng.normal(size=(50, 3))
    still = predict(particles, np.zeros(3), motion_noise_sigma(np.zeros(3), 0.1, 0.1), rng)
    assert np.array_equal(still, particles)


def test_square_root_noise_spreads_the_same_per_metre_at_any_scan_rate() -> None:
    # 1 m in one step or in ten: the summed variance of the sqrt term is the same, while
    # the proportional term's shrinks ten-fold.
    one = motion_noise_sigma(np.array([1.0, 0.0, 0.0]), 0.0, 0.0, xy_sqrt=0.02)[0] ** 2
    ten = 10 * motion_noise_sigma(np.array([0.1, 0.0, 0.0]), 0.0, 0.0, xy_sqrt=0.02)[0] ** 2
    assert one == pytest.approx(ten) == pytest.approx(0.02**2)
    frac_one = motion_noise_sigma(np.array([1.0, 0.0, 0.0]), 0.1, 0.0)[0] ** 2
    frac_ten = 10 * motion_noise_sigma(np.array([0.1, 0.0, 0.0]), 0.1, 0.0)[0] ** 2
    assert frac_ten == pytest.approx(frac_one / 10)
    assert motion_noise_sigma(np.zeros(3), 0.0, 0.0, xy_sqrt=0.02)[0] == 0.0


def test_predict_noise_statistics_and_reproducibility() -> None:
    n = 20000
    particles = np.zeros((n, 3))
    sigma = np.array([0.2, 0.1, 0.05])
    inc = np.array([1.0, 0.0, 0.0])
    out = predict(particles, inc, sigma, np.random.default_rng(2))
    assert np.allclose(out.mean(axis=0), inc, atol=0.01)
    assert np.allclose(out.std(axis=0), sigma, rtol=0.03)
    again = predict(particles, inc, sigma, np.random.default_rng(2))
    assert np.array_equal(out, again)


def test_softmax_update_normalises_and_follows_scores() -> None:
    rng = np.random.default_rng(3)
    log_w = np.log(np.full(40, 1 / 40))
    scores = rng.normal(0, 50, 40)  # large: exp would overflow without the max shift
    log_softmax_update(log_w, scores, temperature=1.0)
    w = np.exp(log_w)
    assert np.isclose(w.sum(), 1.0)
    assert np.allclose(w, softmax(scores))
    assert np.argmax(w) == np.argmax(scores)
    # A hotter softmax flattens the weights.
    log_hot = np.log(np.full(40, 1 / 40))
    log_softmax_update(log_hot, scores, temperature=100.0)
    assert effective_sample_size(np.exp(log_hot)) > effective_sample_size(w)
    with pytest.raises(ParameterError):
        log_softmax_update(log_hot, scores, temperature=0.0)


def test_effective_sample_size_bounds() -> None:
    assert np.isclose(effective_sample_size(np.full(10, 0.1)), 10.0)
    one = np.zeros(10)
    one[3] = 1.0
    assert np.isclose(effective_sample_size(one), 1.0)
    w = np.random.default_rng(4).dirichlet(np.ones(30))
    assert 1.0 <= effective_sample_size(w) <= 30.0


@pytest.mark.parametrize("method", ["stratified", "systematic"])
def test_resampling_keeps_expected_counts(method: str) -> None:
    rng = np.random.default_rng(5)
    n = 50
    w = rng.dirichlet(np.full(n, 0.3))
    trials = 2000
    counts = np.zeros(n)
    for _ in range(trials):
        idx = resample_indices(w, method, rng)  # type: ignore[arg-type]
        assert idx.shape == (n,) and idx.min() >= 0 and idx.max() < n
        c = np.bincount(idx, minlength=n)
        counts += c
        if method == "systematic":
            # Each particle is drawn floor(N w) or ceil(N w) times.
            assert np.all(c >= np.floor(n * w) - 1e-9) and np.all(c <= np.ceil(n * w) + 1e-9)
        # A particle of weight >= 2/N contains a whole stratum: drawn at least once.
        assert np.all(c[w >= 2.0 / n] >= 1)
    # Unbiased: the mean count is N w.
    assert np.allclose(counts / trials, n * w, atol=0.1)


def test_resampling_methods_differ_and_unknown_method_fails() -> None:
    w = np.full(8, 1 / 8)
    # Equal weights: systematic keeps every particle exactly once; stratified need not.
    idx = resample_indices(w, "systematic", np.random.default_rng(6))
    assert np.array_equal(np.sort(idx), np.arange(8))
    with pytest.raises(ParameterError):
        resample_indices(w, "multinomial", np.random.default_rng(6))  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("field", "value", "words"),
    [
        ("particles", 0, "particles"),
        ("resolution", 0.0, "resolution"),
        ("resolution", -1.0, "resolution"),
        ("resampling", "multinomial", "resampling"),
        ("map_update_from", "median", "map_update_from"),
        ("neff_threshold", 1.5, "neff_threshold"),
        ("temperature", 0.0, "temperature"),
        ("tile_size", 48, "power of 2"),
        ("no_such_option", 1, "no_such_option"),
    ],
)
def test_run_params_refuse_bad_values_with_clear_messages(
    field: str, value: object, words: str
) -> None:
    with pytest.raises(ParameterError, match=words):
        RunParams.parse({field: value})


def test_run_params_consistency_and_defaults() -> None:
    with pytest.raises(ParameterError, match="max_range"):
        RunParams.parse({"min_range": 10.0, "max_range": 5.0})
    with pytest.raises(ParameterError, match="z_max"):
        RunParams.parse({"z_min": 1.0, "z_max": 0.5})
    p = RunParams()
    assert p.min_range == 2.0 and p.max_range == 75.0  # the paper's range filter
    assert p.neff_threshold == 0.2 and p.offsets_k == 4  # paper: 20 % of N, 9 x 9
    assert RunParams.model_validate_json(p.model_dump_json()) == p


def test_every_resampling_method_is_offered_and_implemented() -> None:
    """RunParams.resampling takes exactly the methods particle_filter.RESAMPLING holds."""
    assert set(get_args(ResamplingMethod)) == set(RESAMPLING)
    assert set(get_args(RunParams.model_fields["resampling"].annotation)) == set(RESAMPLING)
    rng = np.random.default_rng(4)
    weights = rng.dirichlet(np.ones(50))
    for method in RESAMPLING:
        idx = resample_indices(weights, method, rng)  # type: ignore[arg-type]
        counts = np.bincount(idx, minlength=50)
        assert counts.sum() == 50 and np.all(np.abs(counts - 50 * weights) < 2.0), method
