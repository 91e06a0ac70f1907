"""The built-in 3-, 4- and 6-state systems: their physics, their domains, the registry."""

import numpy as np
import pytest

from koopman_uq.exceptions import ConfigError, DimensionError
from koopman_uq.systems import (
    SYSTEMS,
    CartPole,
    Lorenz,
    PlanarQuadrotor,
    make_system,
    random_dataset,
    simulate,
)

# measured state ranges written in each docstring (1000 x 200 steps, seed 0), with a small margin
DOCUMENTED_RANGE = {
    "vanderpol": [1.13, 1.65], "lorenz": [1.41, 1.43, 1.0], "cartpole": [1.98, 1.02, 1.22, 4.75],
    "quadrotor": [3.59, 1.62, 0.41, 1.80, 1.0, 0.5],
}


def test_registry_holds_three_four_and_six_state_systems():
    dims = {name: (cls().n_states, cls().n_inputs) for name, cls in SYSTEMS.items()}
    assert dims == {"vanderpol": (2, 1), "lorenz": (3, 1), "cartpole": (4, 1), "quadrotor": (6, 2)}
    for name, cls in SYSTEMS.items():
        sys_ = cls()
        assert sys_.name == name
        low, high = sys_.x0_box
        assert low.shape == high.shape == (sys_.n_states,) and np.all(low < high)
        assert sys_.input_box[0].shape == (sys_.n_inputs,)


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_data_stay_in_the_documented_range(name):
    sys_ = make_system(name)
    data = random_dataset(sys_, seed=0, n_trajectories=1000, n_steps=200)
    assert data.x.shape == (1000, 201, sys_.n_states)
    bound = np.abs(data.x).max(axis=(0, 1))
    assert np.all(bound <= np.array(DOCUMENTED_RANGE[name]) + 0.01), bound
    # the initial states and inputs are drawn from the system's own boxes
    assert np.all(data.x[:, 0] >= sys_.x0_box[0]) and np.all(data.x[:, 0] <= sys_.x0_box[1])
    assert np.all(data.u >= sys_.input_box[0]) and np.all(data.u <= sys_.input_box[1])
    assert data.system["name"] == name and data.system["simulation"] == {"signal": "random", "seed": 0}


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_vector_fields_are_vectorised(name):
    sys_ = make_system(name)
    rng = np.random.default_rng(1)
    x = rng.uniform(*sys_.x0_box, size=(7, sys_.n_states))
    u = rng.uniform(*sys_.input_box, size=(7, sys_.n_inputs))
    batch = sys_.f(0.0, x, u)
    assert batch.shape == (7, sys_.n_states)
    np.testing.assert_allclose(batch[3], sys_.f(0.0, x[3], u[3]), rtol=1e-14)


def test_lorenz_equilibria_are_where_the_docstring_says():
    sys_ = Lorenz()
    p = sys_.params
    c = np.sqrt(p["beta"] * (p["rho"] - 1))
    for eq in ([0, 0, 0], [c, c, p["rho"] - 1], [-c, -c, p["rho"] - 1]):
        np.testing.assert_allclose(sys_.f(0.0, np.array(eq, float), np.zeros(1)), 0.0, atol=1e-12)
    # the foci are stable: a state near one converges to it
    x = simulate(sys_, np.array([c + 0.1, c, 0.6]), np.zeros((500, 1)), 0.01).x[0, -1]
    np.testing.assert_allclose(x, [c, c, p["rho"] - 1], atol=1e-3)


def test_cartpole_conserves_energy_without_friction_or_force():
    sys_ = CartPole(b=0.0, c=0.0)
    p = sys_.params

    def energy(x):
        _, th, v, om = x.T
        M, m, length, g = p["M"], p["m"], p["l"], p["g"]
        return (0.5 * (M + m) * v**2 + m * length * v * om * np.cos(th) + 0.5 * m * length**2 * om**2
                - m * g * length * np.cos(th))

    x = simulate(sys_, np.array([[0.2, 1.0, 0.5, -1.0]]), np.zeros((300, 1)), 0.001).x[0]
    e = energy(x)
    assert np.ptp(e) < 1e-9 * max(1.0, abs(e[0])), np.ptp(e)
    # momentum along the rail is conserved too (no external horizontal force)
    mom = (p["M"] + p["m"]) * x[:, 2] + p["m"] * p["l"] * x[:, 3] * np.cos(x[:, 1])
    assert np.ptp(mom) < 1e-9


def test_quadrotor_hovers_at_zero_input_and_tilts_with_differential_thrust():
    sys_ = PlanarQuadrotor()
    np.testing.assert_allclose(sys_.f(0.0, np.zeros(6), np.zeros(2)), 0.0, atol=1e-12)
    d = sys_.f(0.0, np.zeros(6), np.array([1.0, -1.0]))
    p = sys_.params
    expected = p["arm"] * p["mass"] * p["g"] * p["thrust"] / p["inertia"]
    np.testing.assert_allclose(d, [0, 0, 0, 0, 0, expected], atol=1e-12)


def test_parameters_are_named_and_checked():
    assert make_system("lorenz", {"rho": 2.0}).params["rho"] == 2.0
    with pytest.raises(ConfigError, match="no parameter"):
        make_system("cartpole", {"mass": 1.0})
    with pytest.raises(ConfigError, match="positive"):
        make_system("cartpole", {"l": -1.0})
    with pytest.raises(ConfigError, match="unknown system"):
        make_system("rossler")


def test_boxes_override_the_domain_and_are_validated():
    sys_ = make_system("lorenz", x0_box=(-0.5, 0.5), input_box=([0.0], [0.5]))
    data = random_dataset(sys_, seed=2, n_trajectories=50, n_steps=3)
    assert np.all(np.abs(data.x[:, 0]) <= 0.5) and np.all((data.u >= 0) & (data.u <= 0.5))
    assert data.system["x0_box"] == [[-0.5] * 3, [0.5] * 3]
    assert Lorenz().x0_box[0].tolist() == [-1.0] * 3  # the class default is untouched
    with pytest.raises(DimensionError, match="dimension 3"):
        make_system("lorenz", x0_box=([-1, -1], [1, 1]))
    with pytest.raises(ConfigError, match="low < high"):
        make_system("lorenz", input_box=([1.0], [1.0]))
    # random_dataset's own override
    d2 = random_dataset(make_system("cartpole"), seed=0, n_trajectories=20, n_steps=2, x0_box=(0.0, 0.1))
    assert np.all((d2.x[:, 0] >= 0) & (d2.x[:, 0] <= 0.1))
