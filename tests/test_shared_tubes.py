"""Model-free tubes fitted and propagated once for every model (issue 13): the same numbers as when
every model's evaluation and certificate computes them itself."""

import numpy as np
import pytest

from koopman_uq.certify.certificate import certify
from koopman_uq.evaluation import evaluate_tubes, heldout_trajectories, propagate_model_free
from koopman_uq.exceptions import DimensionError
from koopman_uq.models import model_class
from koopman_uq.sets import Box
from koopman_uq.systems.datasets import paper_dataset
from koopman_uq.tubes import _common, conformal, reach, reach_kd
from koopman_uq.tubes.reach import ReachTube
from koopman_uq.tubes.reach_kd import KDReachTube


@pytest.fixture(scope="module")
def setup():
    data = paper_dataset(seed=0, n_trajectories=60, n_steps=100)
    train, val, _ = data.split((0.7, 0.2, 0.1), seed=0)
    models = [model_class("edmd")(n_centers=10, random_state=s).fit(train, val) for s in (0, 1)]
    cal = heldout_trajectories(n_trajectories=40, n_steps=100, seed=1)
    held = heldout_trajectories(n_trajectories=4, n_steps=80, seed=2)
    return train, val, cal, held, models


def _clear():
    reach._CACHE.clear()
    reach_kd._CACHE.clear()
    _common.FITTED_STATES.clear()


@pytest.mark.parametrize("x0_bound", [None, 0.01])
def test_shared_propagations_give_the_same_evaluation(setup, x0_bound):
    train, _, cal, held, models = setup
    _clear()
    methods = {"reach-kd": KDReachTube().fit(None, train, cal),
               "reach": ReachTube(cell_size=0.5, validate_points=0).fit(None, train, cal)}
    own = [evaluate_tubes(m, methods, held, times=(0.2,), x0_bound=x0_bound).to_dict() for m in models]
    # computed elsewhere (here: in two parts), then handed to a process with empty caches
    parts = [propagate_model_free(methods, held, idx, x0_bound=x0_bound) for idx in (range(3), range(3, 4))]
    shared = {name: parts[0][name] + parts[1][name] for name in methods}
    _clear()
    restored = {n: type(m).from_state(*m.state()) for n, m in methods.items()}
    for model, ref in zip(models, own, strict=True):
        table = evaluate_tubes(model, restored, held, times=(0.2,), x0_bound=x0_bound, propagations=shared)
        got = table.to_dict()
        for row_a, row_b in zip(ref["rows"], got["rows"], strict=True):
            row_a.pop("time_s"), row_b.pop("time_s")
            assert row_a == row_b
    # the evaluation used the shared sets: the caches hold exactly those, nothing propagated again
    assert len(reach_kd._CACHE) == held.n_trajectories and len(reach._CACHE) == held.n_trajectories


def test_propagations_must_match_the_trajectories(setup):
    train, _, cal, held, models = setup
    m = {"reach-kd": KDReachTube().fit(None, train, cal)}
    props = propagate_model_free(m, held, range(2))
    with pytest.raises(DimensionError, match="propagations"):
        evaluate_tubes(models[0], m, held, propagations=props)
    # a method the model's certificate lacks is skipped, and so is a method that is not model-free
    assert set(propagate_model_free({**m, "hull": object()}, held, range(1))) == {"reach-kd"}


def test_a_fit_made_elsewhere_is_restored_by_certify(setup):
    train, val, cal, _, models = setup
    _clear()
    ref = certify(models[0], train, validation=val, calibration=cal, methods=["reach-kd"], max_steps=50)
    _clear()
    elsewhere = KDReachTube().fit(None, train, cal)
    _clear()
    _common.remember_fit(elsewhere, train, cal)
    got = certify(models[0], train, validation=val, calibration=cal, methods=["reach-kd"], max_steps=50)
    a, b = ref.methods["reach-kd"].state(), got.methods["reach-kd"].state()
    assert {k: v for k, v in a[0].items() if k != "fit_time_s"} == {k: v for k, v in b[0].items()
                                                                     if k != "fit_time_s"}
    for k in a[1]:
        np.testing.assert_array_equal(a[1][k], b[1][k])
    x0, u = cal.x[0, 0], cal.u[0]
    roll = models[0].predict(x0, u)
    np.testing.assert_array_equal(ref.methods["reach-kd"].radius(models[0], x0, u, roll).radius,
                                  got.methods["reach-kd"].radius(models[0], x0, u, roll).radius)
    box = Box(x0, np.full(2, 0.01))
    np.testing.assert_array_equal(ref.methods["reach-kd"].radius(models[0], x0, u, roll, x0_set=box).radius,
                                  got.methods["reach-kd"].radius(models[0], x0, u, roll, x0_set=box).radius)


class _Counting:
    """A model that counts its batch predictions."""

    def __init__(self, model):
        self.model, self.calls = model, 0

    def __getattr__(self, name):
        return getattr(self.model, name)

    def predict(self, x0, u):
        self.calls += np.asarray(x0).ndim == 2
        return self.model.predict(x0, u)


def test_conformal_tubes_share_the_calibration_predictions_within_a_scope(setup):
    train, _, cal, _, models = setup
    m = _Counting(models[0])
    step = conformal.ConformalStepTube().fit(m, train, cal)
    path = conformal.ConformalPathTube().fit(m, train, cal)
    alone = m.calls
    m.calls = 0
    with conformal.shared_predictions():
        step2 = conformal.ConformalStepTube().fit(m, train, cal)
        path2 = conformal.ConformalPathTube().fit(m, train, cal)
    assert m.calls * 2 == alone
    np.testing.assert_array_equal(step.sorted_errors_, step2.sorted_errors_)
    np.testing.assert_array_equal(path.sorted_scores_, path2.sorted_scores_)
    before = m.calls
    with conformal.shared_predictions():  # another calibration object each: predicted again
        conformal.ConformalStepTube().fit(m, train, cal._replace())
        conformal.ConformalStepTube().fit(m, train, cal._replace())
    assert m.calls - before == alone
