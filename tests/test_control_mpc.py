"""Koopman MPC: the condensed QP against a direct (uncondensed) cvxpy solve, soft constraints'
exact penalty, fallbacks on infeasible problems, the decoder linearisation."""

import numpy as np
import pytest
from _tube_fixtures import FixtureModel, random_tanh_decoder

from koopman_uq.control.constraints import parse_constraint
from koopman_uq.control.mpc import KoopmanMPC, _decoder_jacobian
from koopman_uq.exceptions import ConfigError, DimensionError
from koopman_uq.models.edmd import EDMD
from koopman_uq.systems import paper_dataset


@pytest.fixture(scope="module")
def model():
    return EDMD(n_centers=10, random_state=1).fit(paper_dataset(seed=5, n_trajectories=30, n_steps=40))


def direct_solve(model, mpc, x, ref, margins, soft):
    """The same MPC problem with the lifted states as variables and the dynamics as equalities."""
    cp = pytest.importorskip("cvxpy")
    Np, m, N = mpc.horizon, model.n_inputs_, model.n_lifted_
    U = cp.Variable((Np, m))
    Z = cp.Variable((Np + 1, N))
    cons = [Z[0] == model.lift(x)]
    cost = 0
    s = cp.Variable((Np, len(mpc.constraints)), nonneg=True) if soft else None
    for j in range(Np):
        cons.append(Z[j + 1] == model.A_ @ Z[j] + model.B_ @ U[j])
        cons += [U[j] >= mpc.u_low_, U[j] <= mpc.u_high_]
        xj = model.C_ @ Z[j + 1]
        for t, q in zip(mpc.track_, mpc.q_, strict=True):
            cost += q * cp.square(xj[t] - ref[j, mpc.track_.tolist().index(t)])
        cost += mpc.r * cp.sum_squares(U[j])
        for i, c in enumerate(mpc.constraints):
            lhs = c.a @ xj - c.b + margins[j, i]
            if soft:
                cons.append(lhs <= s[j, i])
            else:
                cons.append(lhs <= 0)
    if soft:
        cost += mpc.penalty * cp.sum(s) + 0.5 * mpc.slack_weight * cp.sum_squares(s)
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(solver="CLARABEL")
    return prob, U.value


@pytest.mark.parametrize("soft", [False, True])
@pytest.mark.parametrize("case", ["active", "inactive"])
def test_condensed_qp_matches_the_direct_problem(model, soft, case):
    bound = "x2>=-0.15" if case == "active" else "x2>=-5"
    names = model.state_names_
    cons = [parse_constraint(bound, names), parse_constraint("x1 + x2 <= 0.9", names)]
    mpc = KoopmanMPC(horizon=12, constraints=cons, soft=soft, r=0.05).fit(model)
    x = np.array([0.4, 0.05])
    ref = np.full((12, 1), -0.5)
    margins = np.linspace(0.0, 0.02, 12)[:, None] * np.ones((1, 2))
    sol = mpc.session().step(x, ref, margins)
    prob, U = direct_solve(model, mpc, x, ref, margins, soft)
    assert prob.status == "optimal" and sol.status == "optimal" and sol.fallback == ""
    np.testing.assert_allclose(sol.plan, U, atol=2e-4)
    # the same optimum: the condensed cost at the DAQP solution equals cvxpy's optimal value
    qp = mpc.condensed_qp(x, ref, margins)
    v = np.concatenate([sol.plan.ravel(), np.zeros(qp.H.shape[0] - sol.plan.size)])
    y_free = qp.x_free.reshape(12, -1)[:, 0] - ref[:, 0]
    const = float(np.sum(y_free ** 2))  # the cost's constant term, dropped by the QP
    assert 0.5 * v @ qp.H @ v + qp.f @ v + const == pytest.approx(prob.value, rel=1e-5, abs=1e-7)
    # the predicted states satisfy the (tightened) constraints
    for i, c in enumerate(cons):
        assert np.all(sol.x_pred[1:] @ c.a - c.b + margins[:, i] <= 1e-7)


def test_soft_constraints_are_exact_when_the_hard_problem_is_feasible(model):
    cons = [parse_constraint("x2>=-0.15", model.state_names_)]
    x, ref = np.array([0.4, 0.05]), np.full((15, 1), -0.5)
    hard = KoopmanMPC(horizon=15, constraints=cons, soft=False).fit(model).session().step(x, ref)
    soft = KoopmanMPC(horizon=15, constraints=cons, soft=True).fit(model).session().step(x, ref)
    assert hard.status == soft.status == "optimal"
    assert not soft.relaxed and soft.max_slack <= 1e-7
    np.testing.assert_allclose(soft.plan, hard.plan, atol=1e-6)
    assert np.all(soft.x_pred[1:, 1] >= -0.15 - 1e-7)  # no violation of the prediction


def test_soft_constraints_relax_an_infeasible_problem_and_say_so(model):
    cons = [parse_constraint("x2>=3", model.state_names_)]
    sol = KoopmanMPC(horizon=10, constraints=cons, soft=True).fit(model).session().step(
        np.zeros(2), np.zeros((10, 1)))
    assert sol.status == "optimal" and sol.relaxed and sol.infeasible and sol.fallback == ""


def test_infeasible_hard_problem_falls_back_and_records_it(model):
    cons = [parse_constraint("x2>=3", model.state_names_)]
    mpc = KoopmanMPC(horizon=10, constraints=cons, soft=False).fit(model)
    s = mpc.session()
    first = s.step(np.zeros(2), np.zeros((10, 1)))
    assert first.status == "infeasible" and first.infeasible
    assert first.fallback == "min_violation"
    assert np.all(np.abs(first.plan) <= 1.0 + 1e-12)
    # no input sequence has a smaller worst predicted violation
    def worst(plan):
        return float(np.max(3.0 - model.predict(np.zeros(2), plan).x[1:, 1]))

    rng = np.random.default_rng(0)
    others = [np.full((10, 1), v) for v in (-1.0, 0.0, 1.0)]
    others += [rng.uniform(-1, 1, (10, 1)) for _ in range(20)]
    assert worst(first.plan) <= min(worst(p) for p in others) + 1e-6
    second = s.step(np.zeros(2), np.zeros((10, 1)))
    assert second.status == "infeasible" and second.fallback == "shifted"
    np.testing.assert_allclose(second.plan[:-1], first.plan[1:])


def test_warm_start_gives_the_same_solutions_as_cold_solves(model):
    cons = [parse_constraint("x2>=-0.2", model.state_names_)]
    mpc = KoopmanMPC(horizon=20, constraints=cons).fit(model)
    warm = mpc.session()
    x = np.array([0.5, 0.0])
    for k in range(15):
        ref = np.full((20, 1), -0.5 if k > 3 else 0.5)
        a = warm.step(x, ref)
        b = mpc.session().step(x, ref)
        np.testing.assert_allclose(a.plan, b.plan, atol=1e-7)
        x = model.decode(model.A_ @ model.lift(x) + model.B_ @ a.u)


def test_decoder_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    dec = random_tanh_decoder(rng, N=6, n1=8, n=2)
    m = FixtureModel(np.eye(6), np.zeros((6, 1)), lambda x: x, dec)
    z = rng.normal(size=(3, 6))
    J, xbar = _decoder_jacobian(m, z)
    np.testing.assert_allclose(xbar, dec(z))
    h = 1e-6
    for i in range(6):
        dz = np.zeros(6)
        dz[i] = h
        np.testing.assert_allclose(J[:, :, i], (dec(z + dz) - dec(z - dz)) / (2 * h), atol=1e-7)


def test_nonlinear_decoder_is_linearised_along_the_plan():
    rng = np.random.default_rng(1)
    dec = random_tanh_decoder(rng, N=4, n1=6, n=2, scale=0.5)
    A = 0.95 * np.eye(4)
    m = FixtureModel(A, rng.normal(size=(4, 1)) * 0.1, lambda x: np.concatenate([x, x ** 2], axis=-1)
                     if np.ndim(x) == 1 else np.concatenate([x, x ** 2], axis=-1), dec)
    mpc = KoopmanMPC(horizon=5, constraints=[parse_constraint("x1<=10", ("x1", "x2"))]).fit(m)
    assert not mpc.linear_decoder_
    sol = mpc.session().step(np.array([0.1, -0.2]), np.zeros((5, 1)))
    z = m.rollout_lifted(m.lift(np.array([0.1, -0.2])), sol.plan)
    # the prediction is the expansion about the guess (zeros); it matches the decoder to first order
    np.testing.assert_allclose(sol.x_pred[1:], dec(z[1:]), atol=5e-3)


def test_bad_options(model):
    with pytest.raises(ConfigError, match="horizon"):
        KoopmanMPC(horizon=0).fit(model)
    with pytest.raises(ConfigError, match="r must"):
        KoopmanMPC(r=0.0).fit(model)
    with pytest.raises(ConfigError, match="track"):
        KoopmanMPC(track=(5,)).fit(model)
    with pytest.raises(ConfigError, match="input bounds"):
        KoopmanMPC(u_low=1.0, u_high=-1.0).fit(model)
    mpc = KoopmanMPC(horizon=4).fit(model)
    with pytest.raises(DimensionError, match="reference"):
        mpc.session().step(np.zeros(2), np.zeros((3, 1)))
