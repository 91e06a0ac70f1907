"""`koopman-uq simulate`: built-in and user systems, boxes, noise, provenance; bad input in one line."""

import json
import textwrap

import numpy as np
import pytest
from test_cli import fails, run

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import ConfigError
from koopman_uq.systems import make_system, random_dataset, system_from_record

USER_MODULE = '''
import numpy as np

def duffing(t, x, u, params):
    """vectorised: x (..., 3), u (..., 1)"""
    a = params.get("a", 1.0)
    return np.stack([x[..., 1], -a * x[..., 0] - x[..., 0] ** 3 - 0.5 * x[..., 1] + u[..., 0],
                     -x[..., 2] + x[..., 0] * x[..., 1]], axis=-1)

def duffing_loop(t, x, u, params):
    """one state at a time (not vectorised): x (3,), u (1,)"""
    a = params.get("a", 1.0)
    return np.array([x[1], -a * x[0] - x[0] ** 3 - 0.5 * x[1] + u[0], -x[2] + x[0] * x[1]])

def duffing_floats(t, x, u, params):
    """one state at a time, in Python floats (cannot take a batch in any form: looped)"""
    a = params.get("a", 1.0)
    x1, x2, x3 = (float(v) for v in x)
    return [x2, -a * x1 - x1 ** 3 - 0.5 * x2 + float(u[0]), -x3 + x1 * x2]

def constant_entry(t, x, u, params):
    """one state at a time, a list with a constant derivative (broadcast over a batch)"""
    return [x[1], -np.sin(x[0]) + u[0], 0.0]

def rows_out(t, x, u, params):
    """vectorised, but its coordinates as rows: (3, B) for x (B, 3)"""
    return np.array([x[..., 1], -x[..., 0] + u[..., 0], -x[..., 2]])

def batch_only(t, x, u, params):
    """for batches only: x (B, 3), u (B, 1) (x[:, 0] fails on a single state)"""
    a = params.get("a", 1.0)
    x1, x2, x3 = x[:, 0], x[:, 1], x[:, 2]
    return np.stack([x2, -a * x1 - x1 ** 3 - 0.5 * x2 + u[:, 0], -x3 + x1 * x2], axis=1)

def batch_only_rows(t, x, u, params):
    """for batches only, its coordinates as rows: (3, B)"""
    return np.array([x[:, 1], -x[:, 0] + u[:, 0], -x[:, 2]])

def batch_only_of_one(t, x, u, params):
    """for batches of one state only (x.item-style code): looped, each state as a batch of one"""
    if x.shape[0] != 1:
        raise ValueError("one state at a time")
    return np.stack([x[:, 1], -np.sin(x[:, 0]) + u[:, 0], -x[:, 2]], axis=1)

def three_args(t, x, u):
    return x

def wrong_shape(t, x, u, params):
    return np.zeros(2)

def blows_up(t, x, u, params):
    return x / 0.0

def raises(t, x, u, params):
    raise RuntimeError("boom")

NOT_CALLABLE = 3.0
'''
BOXES = ("--x0-box", "-1:1,-1:1,-0.5:0.5", "--input-box", "-1:1")


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    (tmp_path / "kuq_user_systems.py").write_text(textwrap.dedent(USER_MODULE))
    monkeypatch.syspath_prepend(str(tmp_path))
    return "kuq_user_systems"


def test_user_system_vectorised_or_not_gives_the_same_data(user_module, tmp_path):
    outs = []
    for fn in ("duffing", "duffing_loop", "duffing_floats", "batch_only"):
        out = tmp_path / f"{fn}.npz"
        rc, stdout, err = run("simulate", "--system", f"{user_module}:{fn}", *BOXES, "--param", "a=2",
                              "--trajectories", 20, "--steps", 30, "--seed", 5, "--out", out)
        assert rc == 0, err
        assert "3 states, 1 inputs" in stdout
        # only a function that takes no batch in any form is looped, and the user is told
        assert ("called once per state" in err) == (fn == "duffing_floats"), err
        if fn == "duffing_floats":  # with why (the error of the coordinates' form, at its line) and the cost
            assert "TypeError" in err and "at line " in err and " us a call" in err and " min at this" in err
        outs.append(TrajectorySet.load(out))
    for other in outs[1:]:
        np.testing.assert_allclose(outs[0].x, other.x, rtol=1e-12, atol=1e-14)
    d = outs[0]
    assert d.x.shape == (20, 31, 3) and np.all(np.abs(d.x[:, 0, 2]) <= 0.5)
    assert d.system["name"] == f"{user_module}:duffing" and d.system["params"] == {"a": 2.0}
    assert d.system["x0_box"] == [[-1, -1, -0.5], [1, 1, 0.5]]
    # the record rebuilds the simulator: the same seed gives the same data
    again = random_dataset(system_from_record(d.system), seed=5, n_trajectories=20, n_steps=30)
    np.testing.assert_array_equal(again.x, d.x)


@pytest.mark.parametrize(("fn", "batching"), [("duffing", "vectorised"), ("duffing_loop", "by coordinates"),
                                              ("constant_entry", "by coordinates"),
                                              ("rows_out", "vectorised, its result transposed"),
                                              ("duffing_floats", "looped"),
                                              ("batch_only", "vectorised (batches only: one state as a "
                                                             "batch of one)"),
                                              ("batch_only_rows", "vectorised (batches only: one state as "
                                                                  "a batch of one), its result transposed"),
                                              ("batch_only_of_one", "looped")])
def test_a_function_of_one_state_is_called_on_the_batch_at_once_where_it_can(user_module, fn, batching):
    import importlib

    from koopman_uq.systems import load_function_system

    f = getattr(importlib.import_module(user_module), fn)
    box = (np.array([-1.0, -1.0, -0.5]), np.array([1.0, 1.0, 0.5]))
    system = load_function_system(f"{user_module}:{fn}", box, (np.array([-1.0]), np.array([1.0])))
    assert system.batching == batching
    # why a looped one is looped: its own batch call's error, at its line
    why = "on a batch (B, n) it raised ValueError(one state at a time) at line"
    assert (why in system.unbatched_because) == (fn == "batch_only_of_one")
    rng = np.random.default_rng(3)
    for B in (1, 3, 50):  # B = n too: the coordinates' form must not mistake the batch for the state
        x, u = rng.uniform(-1, 1, (B, 3)), rng.uniform(-1, 1, (B, 1))
        one = ((lambda xi, ui: f(0.0, xi[None], ui[None], {})) if fn.startswith("batch_only")
               else (lambda xi, ui: f(0.0, xi, ui, {})))
        rows = np.array([np.asarray(one(xi, ui), dtype=float).reshape(-1)
                         for xi, ui in zip(x, u, strict=True)])
        np.testing.assert_allclose(system.f(0.0, x, u), rows, rtol=1e-13, atol=1e-15)
        # and a single state (the closed loop steps one): the same row
        np.testing.assert_allclose(system.f(0.0, x[0], u[0]), rows[0], rtol=1e-13, atol=1e-15)


def test_boxes_override_a_builtin_and_square_waves_use_the_input_box(tmp_path):
    out = tmp_path / "d.npz"
    assert run("simulate", "--system", "lorenz", "--x0-box", "-0.2:0.2", "--input-box", "0:0.5",
               "--trajectories", 10, "--steps", 5, "--out", out)[0] == 0
    d = TrajectorySet.load(out)
    assert np.all(np.abs(d.x[:, 0]) <= 0.2) and np.all((d.u >= 0) & (d.u <= 0.5))
    assert run("simulate", "--system", "quadrotor", "--x0", "0,0,0,0,0,0", "--steps", 40,
               "--out", out)[0] == 0
    d = TrajectorySet.load(out)
    assert d.u.shape == (1, 40, 2) and set(np.unique(d.u)) == {-1.0, 1.0}
    np.testing.assert_array_equal(d.u[0, :, 0], d.u[0, :, 1])
    assert d.system["simulation"]["x0"] == [0.0] * 6 and d.system["simulation"]["signal"] == "square"


def test_noise_options_write_the_records_and_keep_x0_and_u(tmp_path):
    base = ("simulate", "--system", "cartpole", "--trajectories", 15, "--steps", 20, "--seed", 2)
    assert run(*base, "--out", tmp_path / "clean.npz")[0] == 0
    rc, out, err = run(*base, "--noise-std", "0.01,0.02,0.03,0.04", "--process-noise", "0.001",
                       "--out", tmp_path / "noisy.npz")
    assert rc == 0, err
    assert "noise_std" in out and "process_noise" in out
    clean, noisy = (TrajectorySet.load(tmp_path / f) for f in ("clean.npz", "noisy.npz"))
    np.testing.assert_array_equal(noisy.u, clean.u)
    np.testing.assert_array_equal(noisy.x_true[:, 0], clean.x[:, 0])
    assert noisy.noise["noise_std"].tolist() == [0.01, 0.02, 0.03, 0.04]
    assert noisy.noise["process_noise"].tolist() == [0.001] * 4
    assert run(*base, "--noise-bound", "0.05", "--out", tmp_path / "uni.npz")[0] == 0
    uni = TrajectorySet.load(tmp_path / "uni.npz")
    np.testing.assert_array_equal(uni.x_true, clean.x)
    assert np.abs(uni.x - clean.x).max() <= 0.05


def test_fit_copies_the_provenance_into_model_json(tmp_path):
    assert run("simulate", "--system", "lorenz", "--trajectories", 20, "--steps", 20, "--noise-std", "0.01",
               "--out", tmp_path / "d.npz")[0] == 0
    rc, _, err = run("fit", "--data", tmp_path / "d.npz", "--model", "edmd", "--centers", 5,
                     "--out", tmp_path / "m")
    assert rc == 0, err
    info = json.loads((tmp_path / "m" / "model.json").read_text())["fit_info"]["data"]
    assert info["system"]["name"] == "lorenz" and info["system"]["dt"] == 0.01
    assert info["noise"] == {"noise_std": [0.01] * 3} and info["n_steps"] == 20
    assert system_from_record(info["system"]).params == make_system("lorenz").params


def test_system_from_record_says_why_it_cannot():
    with pytest.raises(ConfigError, match="no simulator"):
        system_from_record(None)
    with pytest.raises(ConfigError, match="cannot import module 'kuq_no_such_module'"):
        system_from_record({"name": "kuq_no_such_module:f", "x0_box": [[-1], [1]], "input_box": [[-1], [1]]})
    with pytest.raises(ConfigError, match="Python object"):
        system_from_record({"name": None})


@pytest.mark.parametrize(("args", "match"), [
    (("--system", "kuq_no_such_module:f", *BOXES), "cannot import module"),
    (("--system", "{mod}:nope", *BOXES), "no attribute 'nope'"),
    (("--system", "{mod}:NOT_CALLABLE", *BOXES), "not a function"),
    (("--system", "{mod}:three_args", *BOXES), "four arguments"),
    (("--system", "{mod}:wrong_shape", *BOXES), "returned shape (2,)"),
    (("--system", "{mod}:blows_up", *BOXES), "non-finite"),
    (("--system", "{mod}:raises", *BOXES), "RuntimeError: boom"),
    (("--system", "{mod}:duffing", "--input-box", "-1:1"), "needs --x0-box"),
    (("--system", "{mod}:duffing", "--x0-box", "-1:1,-1:1", "--input-box", "-1:1"),
     "x of shape (2,) (from --x0-box)"),
    (("--system", "{mod}:duffing", "--x0-box", "-1:1,1:-1,0:1", "--input-box", "-1:1"), "low < high"),
    (("--system", "{mod}", *BOXES), "unknown system"),
    (("--system", "lorenz", "--x0-box", "-1:1,-1:1"), "dimension 3"),
    (("--system", "lorenz", "--x0-box", "-1,1"), "not a box"),
    (("--system", "lorenz", "--input-box", "1:0"), "low < high"),
    (("--system", "lorenz", "--param", "rho"), "NAME=NUMBER"),
    (("--system", "lorenz", "--param", "mass=1"), "no parameter"),
    (("--system", "lorenz", "--input-sign", "1"), "--param"),
    (("--noise-std", "-0.1",), "noise_std"),
    (("--noise-bound", "0.1,0.1,0.1"), "3 entries for 2 states"),
    (("--noise-std", "0.1", "--noise-bound", "0.1"), "not both"),
    (("--process-noise", "-1",), "process_noise"),
])
def test_bad_input_is_one_line(user_module, tmp_path, args, match):
    args = [a.format(mod=user_module) for a in args]
    fails("simulate", *args, "--trajectories", 2, "--steps", 2, "--out", tmp_path / "x.npz", match=match)
    assert not (tmp_path / "x.npz").exists()
