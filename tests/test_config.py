"""The reproduction's configuration: packaged defaults, validation, merging, the quick override."""

import tomllib

import pytest

from koopman_uq.exceptions import ConfigError
from koopman_uq.experiments.config import default_config_text, dumps_toml, load_config, merge, validate
from koopman_uq.experiments.pipeline import model_specs


def write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_packaged_default_is_the_paper_experiment():
    c = load_config()
    assert c["data"] == {"seed": 0, "n_trajectories": 1000, "n_steps": 200, "input_sign": -1.0}
    assert c["edmd"]["kernels"] == ["r2logr", "rlogr"] and c["edmd"]["n_centers"] == 100
    assert c["autoencoder"]["hidden"] == [20, 60, 100]
    assert c["test"]["n_steps"] == 700 and c["test"]["horizons_s"][0] == 7.0
    assert c["run"]["split_fractions"] == [0.7, 0.2, 0.1]
    assert "quick" not in c  # the quick section is consumed, never part of a resolved config
    names = [s.name for s in model_specs(c)]
    assert names == ["edmd-r2logr", "edmd-rlogr", "ae20-reconstruction", "ae60-reconstruction",
                     "ae100-reconstruction", "ae20-koopman", "ae60-koopman", "ae100-koopman"]
    specs = {s.name: s for s in model_specs(c)}
    assert specs["ae60-reconstruction"].paper_row == "AE60" and specs["ae60-koopman"].paper_row is None
    assert specs["ae60-reconstruction"].params["lifted"] == 60  # lifted = 0 means N = n1
    assert specs["edmd-rlogr"].certify_seeds == (0,)


def test_quick_merges_reduced_sizes_over_the_defaults():
    q = load_config(quick=True)
    full = load_config()
    assert q["data"]["n_trajectories"] < full["data"]["n_trajectories"]
    assert q["run"]["name"] == "quick"
    # a key the quick section does not set keeps the default
    assert q["edmd"]["kernels"] == full["edmd"]["kernels"]
    assert q["autoencoder"]["reconstruction"]["options"]["max_iter"] > 0


def test_user_file_merges_key_by_key(tmp_path):
    p = write(tmp_path, "[edmd]\nseeds = [5]\n[autoencoder.koopman]\nenabled = false\n")
    c = load_config(p)
    assert c["edmd"]["seeds"] == [5] and c["edmd"]["n_centers"] == 100
    assert c["autoencoder"]["koopman"]["enabled"] is False
    assert c["autoencoder"]["koopman"]["seeds"] == load_config()["autoencoder"]["koopman"]["seeds"]
    assert all(s.group != "koopman" for s in model_specs(c))


def test_user_quick_section_applies_only_with_quick(tmp_path):
    p = write(tmp_path, "[quick.edmd]\nn_centers = 7\n")
    assert load_config(p)["edmd"]["n_centers"] == 100
    assert load_config(p, quick=True)["edmd"]["n_centers"] == 7


@pytest.mark.parametrize("text, words", [
    ("[edmd]\nn_center = 3\n", ["'n_center'", "[edmd]"]),
    ("[autoencoder.koopman]\nseed = [1]\n", ["'seed'", "[autoencoder.koopman]"]),
    ("[edmdd]\n", ["'edmdd'", "top level"]),
    ("[quick.data]\nsteps = 3\n", ["'steps'", "[data]"]),
])
def test_unknown_keys_name_the_key_and_section(tmp_path, text, words):
    with pytest.raises(ConfigError) as exc:
        load_config(write(tmp_path, text), quick=True)
    for w in words:
        assert w in str(exc.value)


@pytest.mark.parametrize("text, key", [
    ("[data]\nn_trajectories = 1.5\n", "data.n_trajectories"),
    ("[data]\nn_trajectories = true\n", "data.n_trajectories"),
    ("[edmd]\nkernels = \"r2logr\"\n", "edmd.kernels"),
    ("[edmd]\nseeds = [0, \"one\"]\n", "edmd.seeds[1]"),
    ("[autoencoder]\nhidden = [0]\n", "autoencoder.hidden"),
    ("[edmd]\nkernels = [\"gauss\"]\n", "edmd.kernels"),
    ("[certify]\nlevel = 1.5\n", "certify.level"),
    ("[data]\ninput_sign = 2\n", "data.input_sign"),
    ("[autoencoder]\nkoopman = 3\n", "autoencoder.koopman"),
    ("[test]\nset_times_s = [9.0]\n", "test.set_times_s"),
    ("[run]\nsplit_fractions = [0.5, 0.2]\n", "run.split_fractions"),
    ("[edmd]\nseeds = [1, 1]\n", "edmd.seeds"),
])
def test_wrong_types_and_values_are_config_errors(tmp_path, text, key):
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        load_config(write(tmp_path, text))


def test_ints_are_accepted_as_floats():
    c = validate(merge(load_config(), {"edmd": {"ridge": 0}}))
    assert isinstance(c["edmd"]["ridge"], float)


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "[edmd\n"))


def test_complete_config_needs_every_key():
    c = load_config()
    del c["data"]["seed"]
    with pytest.raises(ConfigError, match="missing key 'data.seed'"):
        validate(c)


def test_resolved_config_round_trips_through_toml():
    for quick in (False, True):
        c = load_config(quick=quick)
        assert validate(tomllib.loads(dumps_toml(c))) == c
    assert "[quick.data]" in default_config_text()
