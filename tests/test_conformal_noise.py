"""Calibrated tubes under measurement noise: true-state coverage from a noisy x0, labels, initial sets."""

import numpy as np
import pytest
from _tube_fixtures import linear_state_model

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import ConfigError, DimensionError
from koopman_uq.noise import MeasurementNoise, measurement_noise, noise_from_data
from koopman_uq.sets import Box
from koopman_uq.tubes.conformal import ConformalPathTube, ConformalStepTube

T, LEVEL, SIGMA = 20, 0.9, 0.03


def _walks(rng, nt):
    """Clean exchangeable trajectories (random walks with a random drift); the model predicts x_k = x_0."""
    steps = rng.normal(size=(nt, T, 2)) * 0.01 + rng.uniform(-1, 1, (nt, 1, 2)) * 0.01
    return np.concatenate([np.zeros((nt, 1, 2)), np.cumsum(steps, axis=1)], axis=1)


def _measure(clean, noise, rng, keep_truth):
    v = noise.sample(rng, clean.shape[:2])
    return TrajectorySet(clean + v, np.zeros((clean.shape[0], T, 1)), 0.01,
                         x_true=clean if keep_truth else None)


def _true_coverage(tube, model, noise, rng, cls):
    """Coverage of the TRUE states of fresh trajectories predicted from noisy measured x0."""
    clean = _walks(rng, 400)
    x0 = clean[:, 0] + noise.sample(rng, (400,))
    u = np.zeros((400, T, 1))
    err = np.linalg.norm(clean - model.predict(x0, u).x, axis=-1)
    r = tube.radius(model, x0[0], u[0], None).radius
    inside = err <= r
    return inside.mean(axis=0)[1:] if cls is ConformalStepTube else inside.all(axis=1).mean()


@pytest.mark.parametrize("cls", [ConformalStepTube, ConformalPathTube])
@pytest.mark.parametrize("kind,keep_truth", [("gaussian", True), ("uniform", True), ("gaussian", False),
                                             ("uniform", False)])
def test_true_state_coverage_from_a_noisy_x0(cls, kind, keep_truth):
    # calibrated with x_true (x0 perturbed by the declared noise) or on measured states only (radius
    # inflated): the true state is covered at the level on average over calibration draws
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    noise = MeasurementNoise(kind, [SIGMA, SIGMA])
    rng = np.random.default_rng(0)
    covs = []
    for _ in range(12):
        cal = _measure(_walks(rng, 80), noise, rng, keep_truth)
        tube = cls(level=LEVEL, noise=noise, random_state=int(rng.integers(1 << 30))).fit(model, None, cal)
        covs.append(_true_coverage(tube, model, noise, rng, cls))
    cov = np.min(np.mean(covs, axis=0))
    # the step tube: the lowest step's mean coverage (marginal per step); sampling error ~0.01
    assert cov >= LEVEL - 0.025
    if keep_truth:  # exact calibration: not far above the level either
        assert cov <= LEVEL + 0.06


def test_calibration_on_exact_states_under_covers_a_noisy_x0():
    # the failure: scores on exact initial states say nothing about a noisy x0
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    noise = MeasurementNoise("gaussian", [0.08, 0.08])
    rng = np.random.default_rng(1)
    clean = TrajectorySet(_walks(rng, 200), np.zeros((200, T, 1)), 0.01)
    naive = ConformalPathTube(level=LEVEL).fit(model, None, clean)
    aware = ConformalPathTube(level=LEVEL, noise=noise).fit(model, None, _measure(clean.x, noise, rng, True))
    c_naive = _true_coverage(naive, model, noise, rng, ConformalPathTube)
    c_aware = _true_coverage(aware, model, noise, rng, ConformalPathTube)
    assert c_naive < LEVEL - 0.15, c_naive
    assert c_aware >= LEVEL - 0.05, c_aware


def test_simulated_clean_calibration_is_the_truth():
    # simulated data without a measurement-noise record are clean: x0 is perturbed, x is the target
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    rng = np.random.default_rng(5)
    clean = _walks(rng, 100)
    u = np.zeros((100, T, 1))
    noise = MeasurementNoise("gaussian", [SIGMA, SIGMA])
    sim = TrajectorySet(clean, u, 0.01, system={"name": "walk"})
    with_truth = TrajectorySet(clean, u, 0.01, x_true=clean)
    for cls in (ConformalStepTube, ConformalPathTube):
        a = cls(noise=noise).fit(model, None, sim)
        b = cls(noise=noise).fit(model, None, with_truth)
        assert a.calibration_mode_ == "true-declared"
        ra, rb = (t.radius(model, np.zeros(2), u[0], None) for t in (a, b))
        np.testing.assert_array_equal(ra.radius, rb.radius)
        assert "simulated (noise-free) states" in ra.assumption
        # measured data (no system record) are not taken for clean ones
        assert cls(noise=noise).fit(model, None, TrajectorySet(clean, u, 0.01)).calibration_mode_ == \
            "measured-inflated"


def test_labels_say_what_is_covered_and_round_trip():
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    rng = np.random.default_rng(2)
    clean = _walks(rng, 100)
    u = np.zeros((T, 1))
    gauss, unif = MeasurementNoise("gaussian", [0.01, 0.02]), MeasurementNoise("uniform", [0.02, 0.02])
    cases = [(None, TrajectorySet(clean, u[None].repeat(100, 0), 0.01), "recorded state", "noise-free"),
             (None, _measure(clean, gauss, rng, True), "TRUE state", "same noise as the calibration"),
             (gauss, _measure(clean, gauss, rng, True), "TRUE state", "Gaussian measurement noise"),
             (unif, _measure(clean, unif, rng, False), "||B||_2 = 0.02828", "uniform measurement noise"),
             (gauss, _measure(clean, gauss, rng, False), "chi-square tail", "std = [0.01,0.02]")]
    for cls in (ConformalStepTube, ConformalPathTube):
        for noise, cal, covered, model_text in cases:
            tube = cls(level=0.9, noise=noise).fit(model, None, cal)
            r = tube.radius(model, np.zeros(2), u, None)
            assert covered in r.assumption and model_text in r.assumption, r.assumption
            assert "calibrated, not sound" in r.assumption and "0.9" in r.assumption
            assert "exchangeable" in r.assumption and r.level == 0.9
            meta, arrays = tube.state()
            back = cls.from_state(meta, arrays)
            np.testing.assert_array_equal(back.radius(model, np.zeros(2), u, None).radius, r.radius)
            assert back.radius(model, np.zeros(2), u, None).assumption == r.assumption
    # the inflation for uniform noise is exactly ||B||_2 on top of the measured-target quantile
    cal = _measure(clean, unif, rng, False)
    plain = ConformalStepTube(level=0.9).fit(model, None, cal).radius(model, np.zeros(2), u, None).radius
    infl = ConformalStepTube(level=0.9, noise=unif).fit(model, None, cal).radius(model, np.zeros(2), u,
                                                                                 None).radius
    np.testing.assert_allclose(infl - plain, np.sqrt(2) * 0.02)


def test_initial_sets_only_as_the_declared_noise_box():
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    rng = np.random.default_rng(3)
    clean = _walks(rng, 60)
    unif = MeasurementNoise("uniform", [0.02, 0.02])
    u = np.zeros((T, 1))
    x0 = np.array([0.1, -0.2])
    for cls in (ConformalStepTube, ConformalPathTube):
        tube = cls(noise=unif).fit(model, None, _measure(clean, unif, rng, True))
        r = tube.radius(model, x0, u, None, x0_set=Box(x0, [0.02, 0.02]))
        np.testing.assert_array_equal(r.radius, tube.radius(model, x0, u, None).radius)
        assert "declared noise box" in r.assumption
        with pytest.raises(ConfigError, match="half-widths"):
            tube.radius(model, x0, u, None, x0_set=Box(x0, [0.05, 0.05]))
        with pytest.raises(ConfigError, match="half-widths"):
            tube.radius(model, x0, u, None, x0_set=Box(x0 + 0.01, [0.02, 0.02]))
        exact = cls().fit(model, None, TrajectorySet(clean, np.zeros((60, T, 1)), 0.01))
        with pytest.raises(ConfigError, match="sound method"):
            exact.radius(model, x0, u, None, x0_set=Box(x0, [0.02, 0.02]))


def test_noise_declaration_bad_input():
    with pytest.raises(ConfigError, match="noise_std"):
        measurement_noise(std=-0.1, n_states=2)
    with pytest.raises(ConfigError, match="noise_bound"):
        measurement_noise(bound=[0.1, np.nan], n_states=2)
    with pytest.raises(DimensionError, match="3 entries for 2 states"):
        measurement_noise(bound=[0.1, 0.1, 0.1], n_states=2)
    with pytest.raises(ConfigError, match="not both"):
        measurement_noise(std=0.1, bound=0.1)
    with pytest.raises(DimensionError):
        ConformalPathTube(noise=MeasurementNoise("gaussian", [0.1, 0.1, 0.1])).fit(
            linear_state_model(np.eye(2), np.zeros((2, 1))), None,
            TrajectorySet(np.zeros((10, T + 1, 2)), np.zeros((10, T, 1)), 0.01))
    assert measurement_noise() is None
    n = measurement_noise(std=0.05, n_states=3)
    np.testing.assert_array_equal(n.scale, [0.05] * 3)
    back = MeasurementNoise.from_dict(n.to_dict())
    assert back.kind == n.kind and np.array_equal(back.scale, n.scale)


def test_noise_quantiles_are_sound():
    rng = np.random.default_rng(4)
    for scale in ([0.02, 0.02], [0.01, 0.05, 0.03]):
        g = MeasurementNoise("gaussian", scale)
        v = np.linalg.norm(g.sample(rng, (200_000,)), axis=-1)
        assert np.mean(v <= g.norm_quantile(0.99)) >= 0.99 - 0.001
        u = MeasurementNoise("uniform", scale)
        assert np.all(np.linalg.norm(u.sample(rng, (10_000,)), axis=-1) <= u.norm_bound())
    data = TrajectorySet(np.zeros((2, 3, 2)), np.zeros((2, 2, 1)), 0.1, noise={"noise_bound": [0.1, 0.2]})
    assert noise_from_data(data).kind == "uniform"
