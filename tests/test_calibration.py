"""Where certify's held-out trajectories come from (certify/calibration.py): library and CLI."""

import csv
import json

import numpy as np
import pytest
from test_cli import run

from koopman_uq.certify.calibration import (
    CALIBRATION_SEED,
    CERTIFY_CALIBRATION_TRAJECTORIES,
    SLOW_PERIODS,
    TUBE_SLOW_SHARE,
    TUBE_TRAJECTORIES,
    calibration_for,
    default_steps,
    heldout_calibration,
    simulated_calibration,
    simulated_tube_data,
)
from koopman_uq.data import TrajectorySet
from koopman_uq.evaluation import heldout_trajectories
from koopman_uq.exceptions import ConfigError
from koopman_uq.systems import make_system, random_dataset


def test_simulated_calibration_is_seeded_and_in_the_systems_domain():
    sys_ = make_system("cartpole", input_box=([-0.5], [0.5]))
    a = simulated_calibration(sys_, 80, seed=7, n_trajectories=30)
    b = simulated_calibration(sys_, 80, seed=7, n_trajectories=30)
    np.testing.assert_array_equal(a.data.x, b.data.x)
    assert a.data.x.shape == (30, 81, 4) and a.record["n_steps"] == 80 and a.record["seed"] == 7
    assert a.record["source"] == "simulated" and a.record["system"] == "cartpole"
    lo, hi = sys_.x0_box
    assert np.all((a.data.x[:, 0] >= lo) & (a.data.x[:, 0] <= hi))
    # half square waves between the corners of the input box, half i.i.d. in it
    assert set(np.unique(a.data.u[:15])) == {-0.5, 0.5}
    assert np.all(np.abs(a.data.u[15:]) <= 0.5) and np.unique(a.data.u[15:]).size > 100
    assert not np.array_equal(simulated_calibration(sys_, 80, seed=8, n_trajectories=30).data.x, a.data.x)


def test_multi_input_square_waves_are_independent_per_input():
    cal = simulated_calibration(make_system("quadrotor"), 200, seed=0, n_trajectories=10)
    u = cal.data.u[:5]
    assert set(np.unique(u)) == {-1.0, 1.0}
    assert not np.array_equal(u[..., 0], u[..., 1])


def test_heldout_calibration_is_the_data_outside_the_training_split():
    data = random_dataset(make_system("lorenz"), seed=0, n_trajectories=50, n_steps=10)
    cal = heldout_calibration(data, (0.7, 0.2, 0.1), 3, name="d.npz")
    train_idx, val_idx, test_idx = data.split_indices((0.7, 0.2, 0.1), seed=3)
    held = cal.record["trajectory_indices"]
    assert held == sorted(np.concatenate([val_idx, test_idx]).tolist())
    assert not set(held) & set(train_idx.tolist()) and cal.data.n_trajectories == 15
    np.testing.assert_array_equal(cal.data.x, data.x[held])
    np.testing.assert_array_equal(data.split((0.7, 0.2, 0.1), seed=3)[0].x, data.x[train_idx])
    assert cal.record["source"] == "held out from d.npz" and cal.record["split"]["parts"] == [1, 2]


def test_calibration_for_simulates_where_it_can_and_says_why_not():
    data = random_dataset(make_system("lorenz"), seed=0, n_trajectories=40, n_steps=10)
    sim = calibration_for(data.system, data, (0.7, 0.2, 0.1), 0, 25, n_trajectories=12)
    assert sim.record["source"] == "simulated" and sim.data.x.shape == (12, 26, 3)
    held = calibration_for(None, data, (0.7, 0.2, 0.1), 0, 25)
    assert held.record["source"].startswith("held out")
    assert "no simulator" in held.record["why_not_simulated"]
    gone = {**data.system, "name": "kuq_module_that_is_gone:f"}
    held = calibration_for(gone, data, (0.7, 0.2, 0.1), 0, 25)
    assert "cannot import module" in held.record["why_not_simulated"]
    with pytest.raises(ConfigError, match="no simulator"):
        calibration_for(None, data, (0.7, 0.2, 0.1), 0, 25, source="simulated")
    assert calibration_for(data.system, data, (0.7, 0.2, 0.1), 0, 25, source="heldout").record[
        "source"].startswith("held out")
    assert default_steps(200) == 700 and default_steps(900) == 900


def test_simulated_calibration_draws_tube_data_of_the_data_length_and_measured_data_none():
    """Where it simulates, `calibration_for` adds ``n_tube_trajectories`` trajectories of the data's
    length under the mix (seed + 3), recorded; 0 draws none, and held-out calibration has none."""
    data = random_dataset(make_system("lorenz"), seed=0, n_trajectories=40, n_steps=10)
    sim = calibration_for(data.system, data, (0.7, 0.2, 0.1), 0, 25, n_trajectories=12,
                          n_tube_trajectories=30)
    n_slow = round(TUBE_SLOW_SHARE * 30)
    assert n_slow > 0 and sim.tube_data.x.shape == (30 + n_slow, 11, 3)
    tube = sim.record["tube_data"]
    assert tube["seed"] == CALIBRATION_SEED + 3 and tube["slow_seed"] == CALIBRATION_SEED + 5
    assert tube["n_trajectories"] == 30 + n_slow and tube["n_slow"] == n_slow and tube["n_steps"] == 10
    # the mix, then the slow square waves: reproducible from the record
    again = heldout_trajectories(30, 10, CALIBRATION_SEED + 3, make_system("lorenz"), data.dt)
    np.testing.assert_array_equal(sim.tube_data.x[:30], again.x)
    slow = heldout_trajectories(n_slow, 10, CALIBRATION_SEED + 5, make_system("lorenz"), data.dt,
                                period_range=SLOW_PERIODS, square_share=1.0)
    np.testing.assert_array_equal(sim.tube_data.x[30:], slow.x)
    np.testing.assert_array_equal(sim.tube_data.u[30:], slow.u)
    # the one place the benchmarks draw it from too
    np.testing.assert_array_equal(simulated_tube_data(make_system("lorenz"), 10, n_trajectories=30,
                                                      dt=data.dt).data.x, sim.tube_data.x)
    none = calibration_for(data.system, data, (0.7, 0.2, 0.1), 0, 25, n_trajectories=12,
                           n_tube_trajectories=0)
    assert none.tube_data is None and "tube_data" not in none.record
    assert calibration_for(None, data, (0.7, 0.2, 0.1), 0, 25).tube_data is None
    # with the tube data, the system's own step (reach-kd's leaf samples); none without
    x, u = data.x[:, 0], data.u[:, 0]
    np.testing.assert_array_equal(sim.true_step(x, u, np.random.default_rng(0)), data.x[:, 1])
    assert none.true_step is None and calibration_for(None, data, (0.7, 0.2, 0.1), 0, 25).true_step is None
    with pytest.raises(ConfigError, match="tube trajectories"):
        calibration_for(data.system, data, (0.7, 0.2, 0.1), 0, 25, n_tube_trajectories=-1)


def test_certify_cli_defaults_are_the_library_constants():
    """`koopman-uq certify` spells its defaults out (the CLI imports the library lazily, so --help
    stays fast): they must be the constants `calibration_for` and the benchmarks use."""
    from koopman_uq.cli.certify import command

    defaults = {p.name: p.default for p in command.params}
    assert defaults["calibration_trajectories"] == CERTIFY_CALIBRATION_TRAJECTORIES
    assert defaults["calibration_seed"] == CALIBRATION_SEED
    assert defaults["tube_trajectories"] == TUBE_TRAJECTORIES


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def _cert(model_dir):
    return json.loads((model_dir / "certificate.json").read_text())


def path_state_families(cert):
    return cert["methods"]["conformal-path"]["state"]["family_sizes"]


def test_certify_cli_simulates_calibration_as_long_as_the_horizon(tmp_path):
    d = tmp_path
    assert run("simulate", "--system", "lorenz", "--trajectories", 60, "--steps", 50,
               "--out", d / "d.npz")[0] == 0
    assert run("fit", "--data", d / "d.npz", "--model", "edmd", "--centers", 10, "--out", d / "m")[0] == 0
    rc, out, err = run("certify", "--model", d / "m", "--data", d / "d.npz", "--method", "hull", "--method",
                       "conformal-path", "--method", "conformal-step", "--calibration-trajectories", 100,
                       "--calibration-seed", 5, "--max-steps", 80, "--no-progress")
    assert rc == 0, err
    assert "simulated (lorenz, seed 5): 100 x 80 steps" in out
    assert "50 x 80 steps of the slow square waves (family 4) raise the margins" in out  # one input
    cert = _cert(d / "m")
    cal = cert["splits"]["calibration_data"]
    assert (cal["source"], cal["seed"], cal["n_trajectories"], cal["n_steps"]) == ("simulated", 5, 100, 80)
    held = cert["methods"]["conformal-path"]["info"]["held_out"]
    # four calibration families: 100 drawn like the data, 100 of the square-wave / i.i.d. mix (seed 6),
    # 100 under simulate's square-wave test signal (seed 7) and 100 slow square waves (seed 9)
    assert held["role"] == "calibrated" and held["n_steps"] == 80
    assert held["families"] == [100, 100, 100, 100]
    assert held["n_scored_trajectories"] == 200 and path_state_families(cert) == [50, 50, 50, 50]
    assert cal["families"][1]["n_trajectories"] == 100 and cal["margins"]["mix"]["seed"] == 6
    assert cal["families"][2]["seed"] == 7 and "square wave" in cal["families"][2]["inputs"]
    assert cal["families"][3]["seed"] == 9 and "0.8-2.4 s" in cal["families"][3]["inputs"]
    assert cal["margins"]["n_trajectories"] == 100  # the slow family is not among the margins' pairs
    # half the slow waves raise reach-kd's margins where they go (excursion_data)
    assert cal["margins"]["excursions"] == {"n_trajectories": 50, "n_steps": 80, "of_families": [4]}
    assert "tube_data" not in cal  # only reach-kd fits on tube data, and it is not among the methods
    # the default calibration-conditional rank (confidence 0.9), named in the label
    path = cert["methods"]["conformal-path"]
    assert path["state"]["confidence"] == 0.9 and "with confidence 0.9" in path["info"]["assumption"]
    assert "held_out" not in cert["methods"]["hull"]["info"]
    # a prediction over the whole calibrated horizon has radius_calibrated at every step 0..80
    assert run("simulate", "--system", "lorenz", "--x0", "0.2,0.3,-0.1", "--steps", 80,
               "--out", d / "t.npz")[0] == 0
    rc, out, err = run("predict", "--model", d / "m", "--truth", d / "t.npz", "--out", d / "p.csv")
    assert rc == 0 and "warning" not in err, err
    rows = _rows(d / "p.csv")
    assert len(rows) == 81 and all(r["radius_calibrated"] for r in rows)


def test_certify_cli_holds_out_measured_data_and_predict_says_where_calibration_ends(tmp_path):
    d = tmp_path
    sim = random_dataset(make_system("vanderpol"), seed=1, n_trajectories=200, n_steps=40)
    TrajectorySet(sim.x, sim.u, sim.dt).save(d / "measured.npz")  # no provenance: measured data
    assert run("fit", "--data", d / "measured.npz", "--model", "edmd", "--centers", 10,
               "--out", d / "m")[0] == 0
    rc, out, err = run("certify", "--model", d / "m", "--data", d / "measured.npz",
                       "--method", "conformal-path", "--confidence", 0, "--no-progress")
    assert rc == 0, err  # 30 scored: the marginal rank (confidence 0.9 at 95% needs >= 45)
    assert f"held out from {d / 'measured.npz'}: 60 x 40 steps" in out and "not simulated" in out
    cal = _cert(d / "m")["splits"]["calibration_data"]
    assert len(cal["trajectory_indices"]) == 60
    assert cal["split"] == {"fractions": [0.7, 0.2, 0.1], "seed": 0, "parts": [1, 2]}
    rc, out, err = run("predict", "--model", d / "m", "--x0", ",".join(map(str, sim.x[0, 0])),
                       "--signal", "square", "--steps", 60, "--out", d / "p.csv")
    assert rc == 0, err
    assert "calibrated only up to step 40" in err and "--max-steps 60" in err
    rows = _rows(d / "p.csv")
    assert all(r["radius_calibrated"] for r in rows[:41])
    assert not any(r["radius_calibrated"] for r in rows[41:])
    # asking for a simulation that cannot be had is a one-line error
    rc, _, err = run("certify", "--model", d / "m", "--data", d / "measured.npz", "--calibration-source",
                     "simulated", "--no-progress")
    assert rc != 0 and len(err.strip().splitlines()) == 1 and "no simulator" in err


def test_simulated_calibration_carries_the_datas_process_noise():
    sys_ = make_system("vanderpol")
    data = random_dataset(sys_, seed=0, n_trajectories=30, n_steps=10, process_noise=0.002)
    cal = calibration_for(data.system, data, (0.7, 0.2, 0.1), 0, 50, n_trajectories=20)
    clean = simulated_calibration(sys_, 50, n_trajectories=20, signal="random")
    assert cal.record["process_noise"] == [0.002, 0.002] and "process_noise" not in clean.record
    np.testing.assert_array_equal(cal.data.x[:, 0], clean.data.x[:, 0])
    np.testing.assert_array_equal(cal.data.u, clean.data.u)
    w = np.abs(cal.data.x - clean.data.x)
    assert 0 < w.max() < 0.002 * 50


def test_a_users_module_function_is_simulated_for_calibration(tmp_path, monkeypatch):
    (tmp_path / "kuq_cal_user.py").write_text(
        "import numpy as np\n\ndef f(t, x, u, p):\n"
        "    return np.stack([x[..., 1], -x[..., 0] + u[..., 0]], axis=-1)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert run("simulate", "--system", "kuq_cal_user:f", "--x0-box", "-1:1,-0.5:0.5", "--input-box", "-1:1",
               "--trajectories", 30, "--steps", 20, "--out", tmp_path / "d.npz")[0] == 0
    data = TrajectorySet.load(tmp_path / "d.npz")
    cal = calibration_for(data.system, data, (0.7, 0.2, 0.1), 0, 60, n_trajectories=10)
    assert cal.record["source"] == "simulated" and cal.record["system"] == "kuq_cal_user:f"
    assert cal.data.x.shape == (10, 61, 2) and np.all(np.abs(cal.data.x[:, 0, 1]) <= 0.5)
    from koopman_uq.systems import system_from_record

    np.testing.assert_array_equal(
        cal.data.x, simulated_calibration(system_from_record(data.system), 60, n_trajectories=10,
                                          signal="random").data.x)


@pytest.mark.parametrize("signal", ["random", "square", "square-period"])
def test_calibration_is_drawn_like_the_data(tmp_path, signal):
    # exchangeable with fresh data of the same kind: the data's x0 box and input signal, another seed
    assert run("simulate", "--trajectories", 30, "--steps", 20, "--seed", 3, "--signal", signal,
               "--x0-box", "-0.5:0.5", "--out", tmp_path / "d.npz")[0] == 0
    data = TrajectorySet.load(tmp_path / "d.npz")
    cal = calibration_for(data.system, data, (0.7, 0.2, 0.1), 0, 60, n_trajectories=40)
    assert cal.record["signal"] == signal and cal.record["function"].endswith("signal_dataset")
    assert np.all(np.abs(cal.data.x[:, 0]) <= 0.5) and not np.allclose(cal.data.x[:30, 0], data.x[:, 0])
    if signal == "random":
        assert np.unique(cal.data.u).size > 1000 and np.all(np.abs(cal.data.u) <= 1)
    else:  # the data's square wave, continued over the calibration horizon
        np.testing.assert_array_equal(cal.data.u[:, :20], np.broadcast_to(data.u[0], (40, 20, 1)))
        assert set(np.unique(cal.data.u)) == {-1.0, 1.0}
    # the draw is named in the conformal tube's label
    from koopman_uq.tubes.conformal import calibration_draw

    assert f"inputs {signal}, seed 2024" in calibration_draw(cal.data)


def test_calibration_without_a_data_signal_is_the_mix_and_a_repeated_seed_is_refused():
    sys_ = make_system("vanderpol")
    data = simulated_calibration(sys_, 10, seed=5, n_trajectories=20).data  # "heldout (square waves ...)"
    cal = calibration_for(data.system, data, (0.7, 0.2, 0.1), 0, 30, n_trajectories=20)
    assert "signal" not in cal.record and cal.record["function"].endswith("heldout_trajectories")
    assert set(np.unique(cal.data.u[:10])) == {-1.0, 1.0}
    with pytest.raises(ConfigError, match="--calibration-seed"):
        calibration_for(data.system, data, (0.7, 0.2, 0.1), 0, 30, seed=5)


def test_sound_margins_are_validated_on_the_data_like_draw_and_the_mix(tmp_path):
    # the calibrated tubes calibrate on the draw like the data; the sound tubes' margins are validated
    # on half of it plus as many trajectories under the square-wave / i.i.d. mix (any input a user applies)
    from koopman_uq.certify.certificate import certify
    from koopman_uq.models.edmd import EDMD

    out = tmp_path / "d.npz"
    assert run("simulate", "--trajectories", 60, "--steps", 40, "--seed", 3, "--out", out)[0] == 0
    data = TrajectorySet.load(out)
    cal = calibration_for(data.system, data, (0.7, 0.2, 0.1), 0, 60, n_trajectories=41)
    assert cal.margins.n_trajectories == 40 and cal.record["margins"]["of_calibration"] == 20
    np.testing.assert_array_equal(cal.margins.x[:20], cal.data.x[:20])
    assert set(np.unique(cal.margins.u[20:30])) == {-1.0, 1.0}  # the mix's square waves
    assert np.unique(cal.data.u).size > 1000  # the calibration itself stays i.i.d. like the data
    train, val, _ = data.split((0.7, 0.2, 0.1), seed=0)
    # the excursions: every other trajectory of the slow family (one input: one kind of wave)
    slow = cal.families[-1]
    np.testing.assert_array_equal(cal.excursions.x, slow.x[::2])
    cert = certify(EDMD(n_centers=10).fit(train), train, validation=val, calibration=cal.data,
                   methods=["reach-kd", "conformal-step"], max_steps=60, margin_calibration=cal.margins,
                   confidence=None, excursion_data=cal.excursions)
    held = {name: info.get("held_out") for name, info in cert.method_info.items()}
    assert held["conformal-step"]["n_trajectories"] == 41 and held["conformal-step"]["role"] == "calibrated"
    assert held["reach-kd"]["role"] == "margins validated" and held["reach-kd"]["n_trajectories"] == 40
    tube = cert.methods["reach-kd"]
    assert "excursion pairs" in tube.margin_source_ and tube.root_extension_ == 1.0
    checks = [tube.check_assumption(None, slow.x[i], slow.u[i]) for i in range(0, slow.n_trajectories, 2)]
    assert sum(c.n_violations for c in checks) == 0  # every excursion pair inside the root is held


def test_the_slow_family_is_square_waves_only_and_the_square_half_of_a_mix_alike():
    """``square_share=1`` gives only square waves (every input at a corner of its box), and the same
    trajectories as the square-wave half of a mix of twice as many: the streams are drawn in order."""
    from koopman_uq.evaluation import heldout_trajectories

    only = heldout_trajectories(n_trajectories=6, n_steps=30, seed=3, square_share=1.0,
                                period_range=(0.8, 2.4))
    half = heldout_trajectories(n_trajectories=12, n_steps=30, seed=3, period_range=(0.8, 2.4))
    assert set(np.unique(only.u)) == {-1.0, 1.0}
    np.testing.assert_array_equal(only.u, half.u[:6])
    np.testing.assert_array_equal(only.x, half.x[:6])
    with pytest.raises(ConfigError, match="square_share"):
        heldout_trajectories(n_trajectories=4, n_steps=5, square_share=1.5)


def test_several_inputs_calibrate_on_two_slow_families_and_one_input_on_one():
    """With several inputs the slow waves are two calibration families, each input its own wave and one
    wave on all of them alike (the calibrated radius covers each at its level); the excursions come
    from both kinds. With one input, one slow family."""
    data = random_dataset(make_system("quadrotor"), seed=0, n_trajectories=20, n_steps=30)
    cal = calibration_for(data.system, data, (0.7, 0.2, 0.1), 0, 300, n_trajectories=12,
                          n_tube_trajectories=0)
    own, alike = cal.families[-2:]
    assert own.n_trajectories == alike.n_trajectories == 6
    assert np.array_equal(alike.u[..., 0], alike.u[..., 1])
    assert not any(np.array_equal(u[:, 0], u[:, 1]) for u in own.u)
    draws = [f["draw"] for f in cal.record["families"]]
    assert draws[-2:] == ["slow square waves, each input its own", "slow square waves, all inputs together"]
    assert cal.record["margins"]["excursions"]["of_families"] == [len(draws) - 1, len(draws)]
    together = [np.array_equal(u[:, 0], u[:, 1]) for u in cal.excursions.u]
    assert any(together) and not all(together)
    one = random_dataset(make_system("vanderpol"), seed=0, n_trajectories=20, n_steps=30)
    cal1 = calibration_for(one.system, one, (0.7, 0.2, 0.1), 0, 30, n_trajectories=12, n_tube_trajectories=0)
    assert cal1.families[-1].n_trajectories == 12
    assert cal1.record["families"][-1]["draw"] == "slow square waves"
