import json

import numpy as np
import pytest
from _tube_fixtures import linear_state_model

from koopman_uq.data import TrajectorySet
from koopman_uq.evaluation import evaluate_tubes, heldout_trajectories
from koopman_uq.exceptions import ConfigError, DimensionError
from koopman_uq.tubes._common import AssumptionCheck
from koopman_uq.tubes.base import SOUND, AbstractTubeMethod, TubeRadius


class _Constant(AbstractTubeMethod):
    """A fixed radius per step (for hand-computed coverage)."""

    name = "constant"

    def __init__(self, r, fail=False):
        self.r, self.fail = np.asarray(r, float), fail

    def fit(self, model, train, calibration=None):
        return self

    def radius(self, model, x0, u, rollout):
        if self.fail:
            raise RuntimeError("boom")
        return TubeRadius(radius=self.r, method=self.name, guarantee=SOUND, assumption="test")

    def check_assumption(self, model, x, u):
        return AssumptionCheck(self.name, len(u), 1, 0, 0, True, "test")

    def state(self):
        return {}, {}

    @classmethod
    def from_state(cls, meta, arrays):
        return cls(0)


def test_heldout_trajectories_are_seeded_and_mixed():
    a = heldout_trajectories(6, 120, seed=3)
    b = heldout_trajectories(6, 120, seed=3)
    np.testing.assert_array_equal(a.x, b.x)
    assert a.x.shape == (6, 121, 2) and a.u.shape == (6, 120, 1)
    assert np.all(np.abs(a.x[:, 0]) <= 1)
    assert np.all(np.abs(a.u[:3]) == 1.0)  # square waves
    assert np.any(np.abs(np.diff(a.u[:3, :, 0], axis=1)) == 2)  # that switch
    assert np.all(np.abs(a.u[3:]) < 1) and np.std(a.u[3:]) > 0.4  # i.i.d. uniform
    assert not np.array_equal(heldout_trajectories(6, 120, seed=4).x, a.x)


def test_evaluate_tubes_hand_computed():
    # model predicts x_k = x_0; trajectories drift by known amounts
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    T = 4
    drift = np.array([0.0, 0.1, 0.3])  # per-step displacement along x1 of three trajectories
    x = np.zeros((3, T + 1, 2))
    x[:, :, 0] = drift[:, None] * np.arange(T + 1)[None]
    data = TrajectorySet(x, np.zeros((3, T, 1)), 0.01)
    r = np.array([0.0, 0.2, 0.2, 0.35, 0.35])
    table = evaluate_tubes(model, {"constant": _Constant(r), "broken": _Constant(r, fail=True)}, data,
                           times=(0.01, 0.03), threshold=0.3, model_name="fixture")
    row = table.row("constant")
    err = np.abs(x[:, :, 0])
    inside = err <= r
    np.testing.assert_allclose(row.coverage_per_step, inside.mean(axis=0))
    assert row.path_coverage == inside.all(axis=1).mean() == 1 / 3  # 0.1 * 4 > 0.35
    ok = err > 1e-12
    np.testing.assert_allclose(row.tightness_median, np.median((r / np.where(ok, err, 1))[ok]))
    assert row.horizon_median == 0.02  # radius first above 0.3 at step 3
    assert row.radius_at == {"0.01": 0.2, "0.03": 0.35}
    assert row.check_violations == 3 and row.check_trajectories_violated == 3 and row.check_steps == 3 * T
    assert table.row("broken").error.startswith("RuntimeError")
    json.dumps(table.to_dict())
    md = table.to_markdown()
    assert "| fixture | constant | sound |" in md and "failed" in md


class _Boxed(_Constant):
    """Records the initial sets it is given and flags a violation at a chosen transition."""

    name = "boxed"

    def __init__(self, r, first=None):
        super().__init__(r)
        self.first, self.boxes, self.checked = first, [], []

    def radius(self, model, x0, u, rollout, x0_set=None):
        self.boxes.append(x0_set)
        return super().radius(model, x0, u, rollout)

    def check_assumption(self, model, x, u):
        self.checked.append(np.array(x))
        bad = self.first is not None
        return AssumptionCheck(self.name, len(u), int(bad), self.first, 0, True, "test")


def test_evaluation_against_true_states_from_an_initial_box():
    # measured x0 is off by 0.05; the model predicts x_k = measured x0; the truth stands still at 0
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    T = 3
    truth = np.zeros((2, T + 1, 2))
    x = truth.copy()
    x[:, :, 1] = 0.05  # every measurement of x2 is 0.05 too high
    data = TrajectorySet(x, np.zeros((2, T, 1)), 0.01, x_true=truth)
    tight, loose = _Boxed(np.full(T + 1, 0.04), first=1), _Boxed(np.full(T + 1, 0.06))
    table = evaluate_tubes(model, {"tight": tight, "loose": loose}, data, x0_bound=[0.05, 0.05])
    assert table.truth == "x_true" and table.x0_bound == (0.05, 0.05)
    assert table.row("tight").path_coverage == 0.0 and table.row("loose").path_coverage == 1.0
    box = tight.boxes[0]
    np.testing.assert_array_equal(box.center, x[0, 0])
    np.testing.assert_array_equal(box.half_widths, [0.05, 0.05])
    np.testing.assert_array_equal(tight.checked[0], truth[0])  # checks run along the true states
    # steps up to the first violation (transition 1): k = 0, 1 of each trajectory, all outside
    assert table.row("tight").coverage_where_clean == 0.0 and table.row("tight").outside_where_clean == 4
    assert table.row("loose").coverage_where_clean == 1.0
    summary = table.summary()
    assert set(summary["methods"]["tight"]) >= {
        "path_coverage", "step_coverage_min", "median_ratio", "max_ratio", "horizon_median_s",
        "horizon_min_s", "check_violations", "n_trajectories", "n_steps"}
    json.dumps(summary)
    # a truth given separately wins; a truth of another shape is a DimensionError
    same = evaluate_tubes(model, {"loose": _Boxed(np.full(T + 1, 0.06))},
                          TrajectorySet(x, np.zeros((2, T, 1)), 0.01), truth=truth)
    assert same.truth == "truth file" and same.row("loose").path_coverage == 1.0
    with pytest.raises(DimensionError, match="shape"):
        evaluate_tubes(model, {"loose": loose}, data, truth=truth[:1])
    with pytest.raises(ConfigError, match="x0_bound"):
        evaluate_tubes(model, {"loose": loose}, data, x0_bound=[-0.1, 0.1])
