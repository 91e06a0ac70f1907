"""Measurement and process noise in data: seeded streams, the records, x_true."""

import numpy as np
import pytest

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import ConfigError, DimensionError
from koopman_uq.models import model_class
from koopman_uq.systems import make_system, random_dataset
from koopman_uq.systems.noise import add_measurement_noise, noise_rng


def test_measurement_noise_keeps_the_clean_states_and_the_draws():
    clean = random_dataset(make_system("lorenz"), seed=4, n_trajectories=400, n_steps=50)
    noisy = add_measurement_noise(clean, noise_rng(4, "measurement"), std=[0.01, 0.02, 0.05])
    np.testing.assert_array_equal(noisy.x_true, clean.x)
    np.testing.assert_array_equal(noisy.u, clean.u)
    err = (noisy.x - clean.x).reshape(-1, 3)
    np.testing.assert_allclose(err.std(axis=0), [0.01, 0.02, 0.05], rtol=0.02)
    assert np.all(np.abs(err.mean(axis=0)) < 4 * np.array([0.01, 0.02, 0.05]) / np.sqrt(len(err)))
    assert noisy.noise["noise_std"].tolist() == [0.01, 0.02, 0.05]
    uni = add_measurement_noise(clean, noise_rng(4, "measurement"), bound=0.03)
    e = np.abs(uni.x - clean.x)
    assert e.max() <= 0.03 and e.max() > 0.0299
    assert uni.noise["noise_bound"].tolist() == [0.03] * 3


def test_process_noise_does_not_change_x0_or_u_and_stays_in_its_bound():
    sys_ = make_system("vanderpol")
    clean = random_dataset(sys_, seed=1, n_trajectories=30, n_steps=40)
    noisy = random_dataset(sys_, seed=1, n_trajectories=30, n_steps=40, process_noise=[0.001, 0.002])
    np.testing.assert_array_equal(noisy.x[:, 0], clean.x[:, 0])
    np.testing.assert_array_equal(noisy.u, clean.u)
    assert not np.allclose(noisy.x, clean.x)
    assert noisy.noise["process_noise"].tolist() == [0.001, 0.002] and noisy.x_true is None
    # each step's disturbance: the state minus one clean RK4 step from the previous state
    from koopman_uq.systems import rk4_step

    w = noisy.x[:, 1:] - np.stack([rk4_step(sys_, 0.0, noisy.x[:, k], noisy.u[:, k], 0.01)
                                   for k in range(40)], axis=1)
    assert np.all(np.abs(w) <= np.array([0.001, 0.002]) + 1e-12)
    assert np.all(np.abs(w).max(axis=(0, 1)) > 0.95 * np.array([0.001, 0.002]))


def test_bad_noise_levels_are_one_line_errors():
    data = random_dataset(make_system("vanderpol"), seed=0, n_trajectories=3, n_steps=4)
    rng = noise_rng(0, "measurement")
    with pytest.raises(ConfigError, match="noise_std"):
        add_measurement_noise(data, rng, std=-0.1)
    with pytest.raises(DimensionError, match="noise_bound has 3 entries for 2 states"):
        add_measurement_noise(data, rng, bound=[0.1, 0.1, 0.1])
    with pytest.raises(ConfigError, match="exactly one"):
        add_measurement_noise(data, rng, std=0.1, bound=0.1)
    with pytest.raises(ConfigError, match="process_noise"):
        random_dataset(make_system("vanderpol"), n_trajectories=2, n_steps=2, process_noise=[-1.0, 0.0])


def test_x_true_is_validated_carried_and_saved(tmp_path):
    data = add_measurement_noise(random_dataset(make_system("cartpole"), seed=0, n_trajectories=20,
                                                n_steps=10), noise_rng(0, "measurement"), std=0.02)
    with pytest.raises(DimensionError, match=r"x_true has shape \(20, 10, 4\) but x has shape \(20, 11, 4\)"):
        TrajectorySet(data.x, data.u, data.dt, x_true=data.x_true[:, :-1])
    train, val = data.split((0.5, 0.5), seed=1)
    for part in (train, val, data.subset([3, 5])):
        assert part.x_true is not None and part.noise["noise_std"].tolist() == [0.02] * 4
        assert part.system == data.system
    np.testing.assert_array_equal(data.subset([3, 5]).x_true, data.x_true[[3, 5]])
    back = TrajectorySet.load(data.save(tmp_path / "d.npz"))
    np.testing.assert_array_equal(back.x_true, data.x_true)
    assert back.noise.keys() == {"noise_std"} and back.system == data.system
    # a file without the optional keys still loads, with none of them
    np.savez(tmp_path / "old.npz", x=data.x, u=data.u, dt=0.01)
    old = TrajectorySet.load(tmp_path / "old.npz")
    assert old.x_true is None and old.noise == {} and old.system is None


def test_fitting_uses_the_measurements_never_x_true():
    data = add_measurement_noise(random_dataset(make_system("vanderpol"), seed=0, n_trajectories=40,
                                                n_steps=30), noise_rng(0, "measurement"), std=0.05)
    plain = TrajectorySet(data.x, data.u, data.dt)
    clean = TrajectorySet(data.x_true, data.u, data.dt)
    fit = lambda d: model_class("edmd")(n_centers=8, random_state=0).fit(d)  # noqa: E731
    a_noisy, a_plain, a_clean = (fit(d).A_ for d in (data, plain, clean))
    np.testing.assert_array_equal(a_noisy, a_plain)
    assert not np.allclose(a_noisy, a_clean)
