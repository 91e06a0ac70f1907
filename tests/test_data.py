import numpy as np
import pytest

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import DataError, DimensionError, ModelFileError


def _data(nt=10, T=5, n=2, m=1, seed=0):
    rng = np.random.default_rng(seed)
    return TrajectorySet(rng.normal(size=(nt, T + 1, n)), rng.normal(size=(nt, T, m)), 0.01)


def test_pairs_stay_within_trajectories():
    d = _data()
    p = d.pairs()
    assert len(p) == 50
    np.testing.assert_array_equal(p.x_next, d.x[p.trajectory, p.step + 1])
    np.testing.assert_array_equal(p.x, d.x[p.trajectory, p.step])
    np.testing.assert_array_equal(p.u, d.u[p.trajectory, p.step])


def test_split_by_trajectory_is_a_seeded_partition():
    d = _data(nt=100)
    parts = d.split((0.7, 0.2, 0.1), seed=3)
    assert [q.n_trajectories for q in parts] == [70, 20, 10]
    rows = np.concatenate([q.x[:, 0, 0] for q in parts])
    np.testing.assert_array_equal(np.sort(rows), np.sort(d.x[:, 0, 0]))
    again = d.split((0.7, 0.2, 0.1), seed=3)
    np.testing.assert_array_equal(parts[1].x, again[1].x)


def test_joined_sets_follow_one_another_and_keep_x_true_only_where_both_have_it():
    a, b = _data(nt=4, seed=1), _data(nt=3, seed=2)
    ab = a.joined(b)
    np.testing.assert_array_equal(ab.x, np.concatenate([a.x, b.x]))
    np.testing.assert_array_equal(ab.u, np.concatenate([a.u, b.u]))
    assert ab.x_true is None and ab.dt == a.dt and ab.state_names == a.state_names
    clean_a, clean_b = a._replace(x_true=a.x + 1), b._replace(x_true=b.x + 1)
    np.testing.assert_array_equal(clean_a.joined(clean_b).x_true, np.concatenate([a.x, b.x]) + 1)
    assert clean_a.joined(b).x_true is None
    for other in (_data(nt=3, T=4), _data(nt=3, n=3), b._replace(dt=0.02)):
        with pytest.raises(DimensionError, match="cannot join"):
            a.joined(other)


def test_npz_round_trip(tmp_path):
    d = _data()
    d.save(tmp_path / "d.npz")
    e = TrajectorySet.load(tmp_path / "d.npz")
    np.testing.assert_array_equal(d.x, e.x)
    assert e.dt == d.dt and e.state_names == ("x1", "x2")


@pytest.mark.parametrize(
    "x, u, dt, err",
    [
        (np.zeros((3, 4)), np.zeros((3, 3, 1)), 0.1, DimensionError),
        (np.zeros((3, 4, 2)), np.zeros((3, 4, 1)), 0.1, DimensionError),
        (np.zeros((3, 4, 2)), np.zeros((2, 3, 1)), 0.1, DimensionError),
        (np.full((3, 4, 2), np.nan), np.zeros((3, 3, 1)), 0.1, DataError),
        (np.zeros((3, 4, 2)), np.zeros((3, 3, 1)), 0.0, DataError),
        (np.zeros((3, 4, 2)), np.full((3, 3, 1), np.inf), 0.1, DataError),
    ],
)
def test_bad_input_raises_named_errors(x, u, dt, err):
    with pytest.raises(err):
        TrajectorySet(x, u, dt)


def test_corrupt_or_missing_file(tmp_path):
    with pytest.raises(ModelFileError):
        TrajectorySet.load(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ModelFileError):
        TrajectorySet.load(tmp_path / "bad.npz")
    np.savez(tmp_path / "partial.npz", x=np.zeros((2, 3, 2)))
    with pytest.raises(DataError, match="lacks"):
        TrajectorySet.load(tmp_path / "partial.npz")


def test_joined_pairs_keep_both_in_order_and_number_the_second_trajectories_after_the_first():
    rng = np.random.default_rng(0)
    a = TrajectorySet(rng.normal(size=(3, 5, 2)), rng.normal(size=(3, 4, 1)), 0.1).pairs()
    b = TrajectorySet(rng.normal(size=(2, 3, 2)), rng.normal(size=(2, 2, 1)), 0.1).pairs()
    j = a.joined(b)
    assert len(j) == len(a) + len(b) == 16
    for k in ("x", "u", "x_next", "step"):
        np.testing.assert_array_equal(getattr(j, k), np.concatenate([getattr(a, k), getattr(b, k)]))
    np.testing.assert_array_equal(j.trajectory, np.concatenate([a.trajectory, b.trajectory + 3]))
