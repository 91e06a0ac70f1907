import numpy as np
import pytest
from _tube_fixtures import linear_state_model

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import ConfigError, DataError
from koopman_uq.tubes.conformal import ConformalPathTube, ConformalStepTube, _leaky_sum, conformal_rank


def _walks(rng, nt, T, drift):
    """Exchangeable trajectories: random walks with a random drift; the model predicts x_k = x_0."""
    steps = rng.normal(size=(nt, T, 2)) * 0.01 + drift * rng.uniform(-1, 1, (nt, 1, 2)) * 0.01
    x = np.concatenate([np.zeros((nt, 1, 2)), np.cumsum(steps, axis=1)], axis=1)
    return TrajectorySet(x, np.zeros((nt, T, 1)), 0.01)


def test_conformal_rank():
    assert conformal_rank(19, 0.95) == 19 and conformal_rank(18, 0.95) == 19
    assert conformal_rank(200, 0.95) == 191


@pytest.mark.parametrize("cls", [ConformalStepTube, ConformalPathTube])
def test_coverage_at_nominal_level_on_exchangeable_data(cls):
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    rng = np.random.default_rng(0)
    T, level = 25, 0.9
    covs = []
    for _ in range(40):  # average over calibration draws: E[coverage] is in [level, level + 1/(n+1)]
        cal = _walks(rng, 60, T, drift=1.0)
        tube = cls(level=level).fit(model, None, cal)
        test = _walks(rng, 400, T, drift=1.0)
        roll = model.predict(test.x[:, 0], test.u)
        err = np.linalg.norm(test.x - roll.x, axis=-1)
        r = tube.radius(model, test.x[0, 0], test.u[0], None).radius
        assert r.shape == (T + 1,)
        inside = err <= r
        covs.append(inside.mean(axis=0)[1:] if cls is ConformalStepTube else inside.all(axis=1).mean())
    cov = np.mean(covs, axis=0)
    n = 60 if cls is ConformalStepTube else 30
    # the sampling error of the mean over 40 x 400 draws is ~0.01 at most
    assert np.all(cov >= level - 0.02) and np.all(cov <= level + 1 / (n + 1) + 0.03)


def test_labels_levels_horizon_and_round_trip():
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    rng = np.random.default_rng(1)
    cal = _walks(rng, 100, 20, 1.0)
    for cls in (ConformalStepTube, ConformalPathTube):
        tube = cls().fit(model, None, cal)
        u = np.zeros((30, 1))
        r = tube.radius(model, np.zeros(2), u, None)
        assert r.guarantee == "calibrated" and r.level == 0.95 and "exchangeable" in r.assumption
        assert np.all(np.isfinite(r.radius[:21])) and np.all(np.isinf(r.radius[21:]))
        assert any("calibrated only up to step 20" in w for w in r.warnings)
        r99 = tube.radius(model, np.zeros(2), u, None, level=0.99).radius
        assert np.all(r99[:21] >= r.radius[:21])
        meta, arrays = tube.state()
        back = cls.from_state(meta, arrays)
        np.testing.assert_array_equal(back.radius(model, np.zeros(2), u, None).radius, r.radius)
    small = ConformalStepTube(level=0.99).fit(model, None, _walks(rng, 10, 5, 1.0))
    assert np.all(np.isinf(small.radius(model, np.zeros(2), np.zeros((5, 1)), None).radius))
    with pytest.raises(DataError, match="calibration"):
        ConformalStepTube().fit(model, cal, None)


# --- path-wise tube with the distance-weighted scale ------------------------------------------------


def _hetero(rng, nt, T, lo=0.0, hi=2.0):
    """Exchangeable trajectories whose error scale grows with a constant input a_i ~ U(lo, hi):
    random walks with step noise 0.01 (0.2 + a_i); the model predicts x_k = x_0 and ignores u."""
    a = rng.uniform(lo, hi, (nt, 1, 1))
    steps = rng.normal(size=(nt, T, 2)) * 0.01 * (0.2 + a)
    x = np.concatenate([np.zeros((nt, 1, 2)), np.cumsum(steps, axis=1)], axis=1)
    return TrajectorySet(x, np.broadcast_to(a, (nt, T, 1)).copy(), 0.01)


def _train_near_zero_input(rng):
    """Training pairs with small inputs: large |u| lies far from the data."""
    x = rng.normal(size=(40, 11, 2)) * 0.05
    return TrajectorySet(x, rng.uniform(-0.1, 0.1, (40, 10, 1)), 0.01)


def test_conformal_rank_edge_cases():
    assert conformal_rank(1, 0.5) == 1 and conformal_rank(9, 0.9) == 9 and conformal_rank(8, 0.9) == 9
    assert conformal_rank(99, 0.9) == 90  # (n+1) level = 90 up to rounding: not 91
    with pytest.raises(ConfigError):
        conformal_rank(10, 1.0)
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    rng = np.random.default_rng(5)
    tube = ConformalPathTube(level=0.95).fit(model, None, _walks(rng, 30, 5, 1.0))  # 15 scores < 19
    r = tube.radius(model, np.zeros(2), np.zeros((5, 1)), None)
    assert np.all(np.isinf(r.radius)) and any("too few" in w for w in r.warnings)
    assert np.isfinite(tube.quantile(0.9))  # rank 15 of 15


def test_distance_scale_coverage_and_adaptivity():
    """Mean coverage over calibration draws sits at the level (E in [level, level + 1/(n+1)]), and
    the scale that sees the input is tighter than the constant one on these heteroscedastic errors."""
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    rng = np.random.default_rng(3)
    train = _train_near_zero_input(rng)
    T, level, n_cal = 20, 0.9, 60
    cov, med = {"distance": [], "constant": []}, {"distance": [], "constant": []}
    for _ in range(60):
        cal, test = _hetero(rng, n_cal, T), _hetero(rng, 150, T)
        err = np.linalg.norm(test.x - test.x[:, :1], axis=-1)
        for scale in cov:
            tube = ConformalPathTube(level=level, scale=scale, smooth=2).fit(model, train, cal)
            r = np.stack([tube.radius(model, test.x[i, 0], test.u[i], None).radius for i in range(150)])
            cov[scale].append(np.all(err <= r, axis=1).mean())
            med[scale].append(np.median(r[:, 1:] / err[:, 1:]))
    n_score = n_cal // 2
    for scale in cov:  # sampling error of the mean over 60 draws: about 0.007
        assert level - 0.025 <= np.mean(cov[scale]) <= level + 1 / (n_score + 1) + 0.025, scale
    assert np.mean(med["distance"]) < 0.85 * np.mean(med["constant"])


def test_scale_reads_only_the_prediction_inputs_and_scale_part():
    """Scores are max_k e_k / s_k with the same a-priori scale that radius() applies to a new
    trajectory, and changing the true future of the scored trajectories changes no scale."""
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    rng = np.random.default_rng(4)
    train, cal = _train_near_zero_input(rng), _hetero(rng, 80, 15)
    tube = ConformalPathTube(level=0.9, random_state=7).fit(model, train, cal)
    assert tube.reference_source_ == "training pairs" and tube.beta_ > 0
    order = np.random.default_rng(7).permutation(80)
    score_idx = order[tube.n_scale_:]
    err = np.linalg.norm(cal.x - cal.x[:, :1], axis=-1)
    s = np.stack([tube.scale_along(model, cal.x[i, 0], cal.u[i]) for i in score_idx])
    np.testing.assert_allclose(np.sort(np.max(err[score_idx] / s, axis=1)), tube.sorted_scores_, rtol=1e-12)
    x2 = cal.x.copy()
    x2[score_idx, 1:] += rng.normal(size=x2[score_idx, 1:].shape)  # other true futures, same x0 and u
    tube2 = ConformalPathTube(level=0.9, random_state=7).fit(model, train, TrajectorySet(x2, cal.u, cal.dt))
    new = _hetero(rng, 3, 15)
    for i in range(3):
        np.testing.assert_array_equal(tube2.scale_along(model, new.x[i, 0], new.u[i]),
                                      tube.scale_along(model, new.x[i, 0], new.u[i]))
    assert not np.array_equal(tube2.sorted_scores_, tube.sorted_scores_)


def test_distance_state_round_trip_and_old_state():
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    rng = np.random.default_rng(6)
    train, cal, new = _train_near_zero_input(rng), _hetero(rng, 60, 12), _hetero(rng, 2, 12)
    tube = ConformalPathTube(level=0.9).fit(model, train, cal)
    meta, arrays = tube.state()
    assert meta["scale"] == "distance" and arrays["reference"].shape == (400, 3)
    back = ConformalPathTube.from_state(meta, arrays)
    for i in range(2):
        r = tube.radius(model, new.x[i, 0], new.u[i], None, level=0.8)
        np.testing.assert_array_equal(back.radius(model, new.x[i, 0], new.u[i], None, level=0.8).radius,
                                      r.radius)
        assert "disjoint" in r.assumption and "all steps <= 12" in r.assumption
    # approximate neighbours: within (1 + query_eps) of the exact distances; a state without the key
    # (written before it) restores with exact neighbours
    assert meta["query_eps"] == 0.5
    exact = ConformalPathTube(level=0.9, query_eps=0.0).fit(model, train, cal)
    u = cal.u
    d_exact, d_approx = exact._distances(cal.x, u), tube._distances(cal.x, u)
    assert np.all(d_approx >= d_exact - 1e-12) and np.all(d_approx <= 1.5 * d_exact + 1e-12)
    before = {k: v for k, v in meta.items() if k != "query_eps"}
    assert ConformalPathTube.from_state(before, arrays).query_eps == 0.0
    # a certificate written before the distance scale (no "scale" key, floor folded into "scale")
    const = ConformalPathTube(level=0.9, scale="constant").fit(model, train, cal)
    m0, a0 = const.state()
    old_meta = {k: m0[k] for k in ("name", "level", "scale_fraction", "scale_quantile", "smooth", "floor",
                                   "random_state", "n_calibration", "n_scale")}
    old = ConformalPathTube.from_state(old_meta, {"scale": np.maximum(a0["scale"], a0["floor"]),
                                                  "sorted_scores": a0["sorted_scores"]})
    np.testing.assert_array_equal(old.radius(model, new.x[0, 0], new.u[0], None).radius,
                                  const.radius(model, new.x[0, 0], new.u[0], None).radius)


def test_constant_scale_is_the_earlier_tube():
    """scale="constant": sigma = running max of the per-step 0.9-quantile, floored at 0.2 x its largest
    value up to the step."""
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    cal = _walks(np.random.default_rng(8), 40, 30, 1.0)
    tube = ConformalPathTube(level=0.9, scale="constant", smooth=3).fit(model, None, cal)
    e = np.linalg.norm(cal.x - cal.x[:, :1], axis=-1)
    order = np.random.default_rng(0).permutation(40)
    q90 = np.quantile(e[order[:20]], 0.9, axis=0)
    sig = np.array([q90[max(0, k - 3):k + 4].max() for k in range(31)])
    sig = np.maximum(sig, 0.2 * np.maximum.accumulate(sig))
    scores = np.sort(np.max(e[order[20:]] / sig, axis=1))
    r = tube.radius(model, np.zeros(2), np.zeros((30, 1)), None).radius
    np.testing.assert_allclose(r, scores[conformal_rank(20, 0.9) - 1] * sig, rtol=1e-12)



@pytest.mark.parametrize("scale", ["constant", "distance"])
def test_the_floor_at_a_step_comes_from_the_steps_up_to_it(scale):
    """Errors that explode late in the calibration horizon (a model diverging after the data's length)
    do not set the radius early: the floor at step k is 0.2 x the largest median scale up to k."""
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    cal = _walks(np.random.default_rng(4), 60, 40, 1.0)
    x = cal.x.copy()
    x[:, 30:] *= 1e4  # the prediction (x_k = x_0 = 0) a thousand times worse from step 30 on
    late = TrajectorySet(x, cal.u, cal.dt)
    tube = ConformalPathTube(level=0.9, scale=scale, smooth=2).fit(model, cal, late)
    r = tube.radius(model, np.zeros(2), np.zeros((40, 1)), None).radius
    early = np.linalg.norm(x[:, :20], axis=-1).max()
    assert r[10] < early < 1e-2 * r[35]
    assert np.all(np.diff(tube.floor_) >= 0) and tube.floor_[10] < 1e-2 * tube.floor_[-1]
    meta, arrays = tube.state()
    np.testing.assert_array_equal(ConformalPathTube.from_state(meta, arrays).floor_, tube.floor_)

def test_path_options_are_checked():
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    cal = _walks(np.random.default_rng(9), 20, 5, 1.0)
    for bad in ({"scale": "speed"}, {"memory": 1.0}, {"n_neighbors": 0}, {"scale_fraction": 1.0},
                {"max_reference": 2, "n_neighbors": 5}, {"query_eps": -0.1}, {"query_eps": float("inf")}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            ConformalPathTube(**bad).fit(model, None, cal)


# --- calibration-conditional rank and shorter paths -------------------------------------------------


def test_confidence_rank_is_the_binomial_tail_and_holds_over_calibration_draws():
    from scipy.stats import binom

    assert conformal_rank(1000, 0.95, 0.9) == 960 and conformal_rank(1000, 0.95, 0.0) == 951
    assert conformal_rank(1000, 0.95, None) == 951 and conformal_rank(44, 0.95, 0.9) == 45
    for n, level, c in ((45, 0.95, 0.9), (200, 0.9, 0.8), (1000, 0.95, 0.9), (500, 0.99, 0.95)):
        k = conformal_rank(n, level, c)
        assert binom.sf(k - 1, n, level) <= 1 - c < binom.sf(k - 2, n, level)  # the smallest such k
    # coverage given the calibration set is the k-th smallest of n uniform scores' value
    rng = np.random.default_rng(0)
    n, level, c = 200, 0.9, 0.9
    k, k0 = conformal_rank(n, level, c), conformal_rank(n, level)
    cov = np.sort(rng.uniform(size=(20000, n)), axis=1)
    below = np.mean(cov[:, k - 1] < level)  # draws whose calibration set under-covers
    assert below <= 1 - c + 0.01 and np.mean(cov[:, k0 - 1] < level) > 0.3
    assert np.mean(cov[:, k - 1]) >= level and np.mean(cov[:, k0 - 1]) >= level  # marginal: both
    for bad in (1.0, -0.1, "x"):
        with pytest.raises(ConfigError, match="confidence must be in"):
            conformal_rank(100, 0.9, bad)


@pytest.mark.parametrize("cls", [ConformalStepTube, ConformalPathTube])
def test_confidence_option_label_and_round_trip(cls):
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    cal = _walks(np.random.default_rng(2), 200, 10, 1.0)
    u = np.zeros((10, 1))
    marginal = cls().fit(model, None, cal).radius(model, np.zeros(2), u, None)
    tube = cls(confidence=0.9).fit(model, None, cal)
    r = tube.radius(model, np.zeros(2), u, None)
    assert np.all(r.radius >= marginal.radius) and np.any(r.radius > marginal.radius)
    assert "with confidence 0.9 over the calibration draw" in r.assumption
    assert "holds marginally (over" in marginal.assumption
    meta, arrays = tube.state()
    np.testing.assert_array_equal(cls.from_state(meta, arrays).radius(model, np.zeros(2), u, None).radius,
                                  r.radius)
    meta.pop("confidence")  # a certificate written before the option: the marginal rank
    np.testing.assert_array_equal(cls.from_state(meta, arrays).radius(model, np.zeros(2), u, None).radius,
                                  marginal.radius)
    with pytest.raises(ConfigError, match="confidence"):
        cls(confidence=1.5).fit(model, None, cal)


def test_a_path_tube_covers_every_shorter_path():
    # the scale is causal (it reads steps before k only), so the radius along a prefix of the inputs
    # is the prefix of the radius: a path covered to T is covered to any T' < T
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    rng = np.random.default_rng(4)
    tube = ConformalPathTube(level=0.9, confidence=0.9).fit(model, _train_near_zero_input(rng),
                                                           _hetero(rng, 120, 30))
    test = _hetero(rng, 5, 30)
    for i in range(5):
        full = tube.radius(model, test.x[i, 0], test.u[i], None).radius
        for t in (1, 7, 18, 29):
            np.testing.assert_allclose(tube.radius(model, test.x[i, 0], test.u[i, :t], None).radius,
                                       full[:t + 1], rtol=1e-12, atol=0)


@pytest.mark.parametrize("cls", [ConformalStepTube, ConformalPathTube])
def test_calibration_families_cover_each_family_at_the_level(cls):
    """Calibrated on two families (small and large drifts), the tube covers fresh trajectories of
    either at the level; calibrated on the first alone it under-covers the second."""
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    rng = np.random.default_rng(5)
    T, level = 20, 0.9
    both, first = [], []
    for _ in range(20):
        a, b = _walks(rng, 200, T, drift=0.2), _walks(rng, 200, T, drift=3.0)
        tube = cls(level=level).fit(model, None, (a, b))
        alone = cls(level=level).fit(model, None, a)
        test = _walks(rng, 400, T, drift=3.0)
        err = np.linalg.norm(test.x - test.x[:, :1], axis=-1)
        for t, out in ((tube, both), (alone, first)):
            r = t.radius(model, test.x[0, 0], test.u[0], None).radius
            inside = err <= r
            out.append(inside.mean(axis=0)[1:] if cls is ConformalStepTube else inside.all(axis=1).mean())
    # every step (step tube) or the path: the mean over 20 x 400 draws is within ~0.01 of its expectation
    assert np.min(np.mean(both, axis=0)) >= level - 0.025
    assert np.max(np.mean(first, axis=0)) < level - 0.05
    # the larger family's radius dominates; the record says how many of each, and survives a round trip
    meta, arrays = tube.state()
    assert meta["family_sizes"] == ([200, 200] if cls is ConformalStepTube else [100, 100])
    u = np.zeros((T, 1))
    back = cls.from_state(meta, arrays)
    np.testing.assert_array_equal(back.radius(model, np.zeros(2), u, None).radius,
                                  tube.radius(model, np.zeros(2), u, None).radius)
    assert "one of the calibration families" in tube.radius(model, np.zeros(2), u, None).assumption


def test_calibration_families_must_agree_in_dimension():
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    rng = np.random.default_rng(6)
    a = _walks(rng, 50, 10, 1.0)
    b = TrajectorySet(np.zeros((50, 11, 3)), np.zeros((50, 10, 1)), 0.01)
    with pytest.raises(Exception, match="different state or input dimensions"):
        ConformalStepTube().fit(model, None, (a, b))
    with pytest.raises(DataError, match="non-empty tuple"):
        ConformalPathTube().fit(model, None, ())


@pytest.mark.parametrize("memory", [0.0, 0.5, 0.95])
def test_the_distance_features_leaky_sum_is_the_one_pole_filter_to_the_bit(memory):
    from scipy.signal import lfilter

    d = np.random.default_rng(3).exponential(size=(40, 300))
    want = np.concatenate([np.zeros((40, 1)), lfilter([1.0], [1.0, -memory], d, axis=-1)], axis=-1)
    assert np.array_equal(_leaky_sum(d, memory), want)
    assert np.array_equal(_leaky_sum(d[0], memory), want[0])  # one trajectory: (T,) -> (T+1,)
