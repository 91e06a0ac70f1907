"""Constraint tightening from a certificate's tubes, the closed-loop simulator and its summary."""

import numpy as np
import pytest

from koopman_uq.certify.certificate import certify
from koopman_uq.control.constraints import (
    check_constraint_set,
    parse_constraint,
    parse_reference,
)
from koopman_uq.control.mpc import KoopmanMPC
from koopman_uq.control.simulate import Disturbance, run_episodes
from koopman_uq.control.summary import summarise
from koopman_uq.control.tightening import TubeTightening, closed_loop_scale, closed_loop_scores
from koopman_uq.exceptions import ConfigError, DataError, DimensionError
from koopman_uq.metrics import clopper_pearson
from koopman_uq.models.edmd import EDMD
from koopman_uq.systems import VanDerPol, paper_dataset, rk4_step


@pytest.fixture(scope="module")
def fitted():
    data = paper_dataset(seed=7, n_trajectories=80, n_steps=60)
    train, val = data.subset(slice(0, 50)), data.subset(slice(50, 80))
    model = EDMD(n_centers=12, random_state=2).fit(train)
    cert = certify(model, train, validation=val, methods=["hull", "conformal-step", "conformal-path"],
                   max_steps=60)
    return model, cert


def test_margins_are_the_support_of_the_tube_in_each_direction(fitted):
    model, cert = fitted
    cons = [parse_constraint("x2>=-0.4", ("x1", "x2")), parse_constraint("x1 + 2*x2 <= 1", ("x1", "x2"))]
    for method in ("hull", "conformal-step", "conformal-path"):
        tt = TubeTightening(method, level=0.8, steps=6).fit(model, cert, cons, horizon=15)
        x, plan = np.array([0.2, -0.1]), np.full((15, 1), 0.3)
        m = tt.margins(x, plan)
        tube = cert.methods[method]
        kw = {"level": 0.8} if "conformal" in method else {}
        r = tube.radius(model, x, plan[:6], model.predict(x, plan[:6]), **kw).radius
        expect = np.concatenate([r[1:7], np.full(9, r[6])])  # steps 1..6 then step 6 held
        np.testing.assert_allclose(m.margins[:, 0], expect)  # ||a|| = 1
        np.testing.assert_allclose(m.margins[:, 1], np.sqrt(5.0) * expect)
        np.testing.assert_allclose(m.radius, r)
        scaled = TubeTightening(method, level=0.8, steps=6, scale=0.5).fit(model, cert, cons, horizon=15)
        np.testing.assert_allclose(scaled.margins(x, plan).margins, 0.5 * m.margins)
        assert method in tt.label() and "steps 1..6" in tt.label()


def test_tightening_needs_a_certificate_and_a_fitted_method(fitted):
    model, cert = fitted
    cons = [parse_constraint("x2>=-0.4", model.state_names_)]
    with pytest.raises(ConfigError, match="certify"):
        TubeTightening("hull").fit(model, None, cons, 10)
    with pytest.raises(ConfigError, match="not in the certificate"):
        TubeTightening("reach").fit(model, cert, cons, 10)


def test_closed_loop_scale_is_the_conformal_quantile():
    scores = np.arange(1.0, 20.0)  # n = 19: rank ceil(20 * 0.95) = 19
    assert closed_loop_scale(scores, 0.95) == 19.0
    assert closed_loop_scale(scores, 0.5) == 10.0
    with pytest.raises(DataError, match="too few"):
        closed_loop_scale(scores[:10], 0.95)


def test_parse_constraints_and_references(tmp_path):
    c = parse_constraint("x2>=-0.4", ("x1", "x2"))
    np.testing.assert_array_equal(c.a, [0.0, -1.0])
    assert c.b == pytest.approx(0.4)
    c = parse_constraint(" -x1 + 0.5*x2 <= 2e-1", ("x1", "x2"))
    np.testing.assert_array_equal(c.a, [-1.0, 0.5])
    assert c.b == pytest.approx(0.2)
    for bad, match in (("x3>=0", "unknown state"), ("x2 = 1", "form"), ("x1 x2 <= 1", "left-hand"),
                       ("x1 - x1 <= 1", "zero")):
        with pytest.raises(ConfigError, match=match):
            parse_constraint(bad, ("x1", "x2"))
    with pytest.raises(ConfigError, match="infeasible"):
        check_constraint_set([parse_constraint(t, ("x1", "x2")) for t in ("x2>=1", "x2<=0")], 2)
    check_constraint_set([parse_constraint(t, ("x1", "x2")) for t in ("x2>=-1", "x2<=0")], 2)
    ref = parse_reference("square:0.5,6", 1201, 0.01, 1)
    assert ref.shape == (1201, 1) and ref[0, 0] == 0.5 and ref[300, 0] == -0.5 and ref[600, 0] == 0.5
    f = tmp_path / "ref.csv"
    f.write_text("x1\n" + "\n".join(str(v) for v in np.linspace(0, 1, 50)) + "\n")
    np.testing.assert_allclose(parse_reference(str(f), 40, 0.01, 1)[:, 0], np.linspace(0, 1, 50)[:40])
    with pytest.raises(DimensionError, match="rows"):
        parse_reference(str(f), 51, 0.01, 1)
    with pytest.raises(DimensionError, match="columns"):
        parse_reference(str(f), 40, 0.01, 2)
    with pytest.raises(ConfigError, match="square"):
        parse_reference("square:1", 40, 0.01, 1)


def test_clopper_pearson():
    lo, hi = clopper_pearson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 10))
    lo, hi = clopper_pearson(10, 10)
    assert hi == 1.0 and lo == pytest.approx(0.025 ** (1 / 10))
    lo, hi = clopper_pearson(5, 20)
    assert lo < 0.25 < hi


def test_episodes_are_seeded_and_the_noise_is_what_was_asked(fitted):
    model, cert = fitted
    cons = [parse_constraint("x2>=-0.3", model.state_names_)]
    mpc = KoopmanMPC(horizon=10, constraints=cons).fit(model)
    ref = parse_reference("square:0.5,1", 101, 0.01, 1)
    box = (np.full(2, -0.1), np.full(2, 0.1))
    d = Disturbance.build(2, process=[0.0, 0.01], noise_std=0.0)
    tt = TubeTightening("conformal-path", level=0.8, steps=5).fit(model, cert, cons, 10)
    a = run_episodes(VanDerPol(), mpc, ref, 100, 0.01, box, d, 3, seed=4, tightening=tt)
    b = run_episodes(VanDerPol(), mpc, ref, 100, 0.01, box, d, 3, seed=4, tightening=tt)
    plain = run_episodes(VanDerPol(), mpc, ref, 100, 0.01, box, d, 3, seed=4)
    for ea, eb, ep in zip(a, b, plain, strict=True):
        np.testing.assert_array_equal(ea.x, eb.x)
        np.testing.assert_array_equal(ea.x[0], ep.x[0])  # paired: same initial states
        assert np.all((ea.x[0] >= -0.1) & (ea.x[0] <= 0.1))
        step = ea.x[1:] - np.array([rk4_step(VanDerPol(), 0.0, ea.x[k], ea.u[k], 0.01) for k in range(100)])
        assert np.all(step[:, 0] == 0.0) and np.all(np.abs(step[:, 1]) <= 0.01) and np.any(step[:, 1] != 0)
        np.testing.assert_array_equal(ea.y, ea.x)  # no measurement noise
        np.testing.assert_allclose(ea.margin[:, 0], ea.radius1)
        assert np.all(np.abs(ea.u) <= 1.0)
    s = summarise(a, [0])
    for key in ("episodes", "episodes_violating", "steps_violating_fraction", "worst_violation", "rmse",
                "solve_time_median_ms", "solve_time_p99_ms", "infeasible_steps", "fallback_steps"):
        assert key in s
    assert s["episodes"] == 3 and s["steps"] == 300
    viol = np.stack([e.violation[1:, 0] for e in a])
    assert s["episodes_violating"] == int(np.sum(viol.max(axis=1) > 1e-9))
    assert s["worst_violation"] == pytest.approx(max(viol.max(), 0.0))
    scores = closed_loop_scores(tt, a[0].y, a[0].x, a[0].u, stride=7)
    assert scores.shape == (len(range(0, 96, 7)),) and np.all(scores >= 0)


def test_measurement_noise_reaches_the_controller_only(fitted):
    model, _ = fitted
    mpc = KoopmanMPC(horizon=5).fit(model)
    ref = np.zeros((51, 1))
    d = Disturbance.build(2, noise_bound=[0.02, 0.0])
    (e,) = run_episodes(VanDerPol(), mpc, ref, 50, 0.01, (np.zeros(2), np.zeros(2)), d, 1, seed=0)
    dev = e.y - e.x
    assert np.all(np.abs(dev[:, 0]) <= 0.02) and np.any(dev[:, 0] != 0) and np.all(dev[:, 1] == 0)
    with pytest.raises(DimensionError, match="process_noise"):
        Disturbance.build(2, process=[0.1, 0.1, 0.1])
    with pytest.raises(ConfigError, match="noise_std"):
        Disturbance.build(2, noise_std=-1.0)


def test_the_margin_is_the_support_of_the_ball_10000_samples():
    # a^T x <= a^T x_hat + ||a|| r for every x in the ball of radius r around x_hat: the tightened
    # constraint on the prediction keeps every state the tube allows inside the constraint
    rng = np.random.default_rng(3)
    a, x_hat, r = rng.normal(size=3), rng.normal(size=3), 0.37
    d = rng.normal(size=(10_000, 3))
    x = x_hat + r * rng.uniform(0, 1, (10_000, 1)) ** (1 / 3) * d / np.linalg.norm(d, axis=1, keepdims=True)
    assert np.all(x @ a <= x_hat @ a + np.linalg.norm(a) * r + 1e-12)
    assert np.max(x @ a) > x_hat @ a + 0.9 * np.linalg.norm(a) * r  # and the support is nearly reached


def test_bounded_measurement_noise_gives_sound_tubes_the_initial_box(fitted):
    model, cert = fitted
    cons = [parse_constraint("x2>=-0.4", ("x1", "x2"))]
    x, plan = np.array([0.2, -0.1]), np.full((10, 1), 0.3)
    exact = TubeTightening("hull", steps=5).fit(model, cert, cons, 10)
    boxed = TubeTightening("hull", steps=5, x0_bound=[0.01, 0.01]).fit(model, cert, cons, 10)
    assert np.all(boxed.margins(x, plan).margins >= exact.margins(x, plan).margins - 1e-12)
    assert boxed.margins(x, plan).margins[0, 0] > exact.margins(x, plan).margins[0, 0]
    assert "bounded measurement noise" in boxed.label()
    cal = TubeTightening("conformal-path", level=0.8, steps=5, x0_bound=0.01).fit(model, cert, cons, 10)
    np.testing.assert_allclose(cal.margins(x, plan).margins, TubeTightening(
        "conformal-path", level=0.8, steps=5).fit(model, cert, cons, 10).margins(x, plan).margins)
    assert "certify --noise-bound" in cal.label()


def test_model_check_flags_a_model_of_another_system(fitted):
    from koopman_uq.control.run import model_check

    model, _ = fitted
    box, ubox = (np.full(2, -0.5), np.full(2, 0.5)), (np.full(1, -1.0), np.full(1, 1.0))
    right = model_check(model, VanDerPol(input_sign=-1.0), box, ubox)
    wrong = model_check(model, VanDerPol(input_sign=1.0), box, ubox)
    assert wrong["one_step_error_median"] > 2 * right["one_step_error_median"]
    assert wrong["one_step_relative_error_median"] > 0.5 > right["one_step_relative_error_median"]
