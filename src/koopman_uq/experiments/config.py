"""The reproduction's configuration: a TOML file shipped in the package, validated against a schema.

``load_config(path=None, quick=False)`` returns the resolved configuration as a plain nested dict:
the packaged ``paper.toml``, then the user's file merged over it key by key, then (with ``quick``)
the ``[quick]`` sections of both merged over the result. Unknown keys and wrong types raise
:class:`~koopman_uq.exceptions.ConfigError` naming the key and its section.
"""

from __future__ import annotations

import copy
import importlib.resources
import math
import os
import tomllib
from pathlib import Path
from typing import Any

from koopman_uq.exceptions import ConfigError

DEFAULT_CONFIG = "paper.toml"
EDMD_KERNELS = ("r2logr", "rlogr")
TRAININGS = ("reconstruction", "koopman")
TEST_SIGNALS = ("korda", "period")
LIPSCHITZ_SOLVERS = ("auto", "clarabel", "scs")
CALIBRATION_SPLITS = ("heldout", "test", "validation")


# --- schema: section -> key -> (type, check); a dict value is a nested section ---------------------

def _positive(v):
    return v > 0


def _nonneg(v):
    return v >= 0


def _nonempty(v):
    return len(v) > 0


def _choices(options):
    def check(v):
        items = v if isinstance(v, list) else [v]
        return all(item in options for item in items)

    check.__doc__ = f"one of {list(options)}"
    return check


def _all(pred, doc):
    def check(v):
        return all(pred(x) for x in v)

    check.__doc__ = doc
    return check


_positive.__doc__ = "> 0"
_nonneg.__doc__ = ">= 0"
_nonempty.__doc__ = "non-empty"

_TRAINING = {
    "enabled": (bool, None),
    "seeds": ("list[int]", _all(_nonneg, "seeds >= 0")),
    "options": (dict, None),
}

SCHEMA: dict[str, Any] = {
    "run": {
        "name": (str, _nonempty),
        "split_fractions": ("list[float]", _all(_positive, "every fraction > 0")),
        "split_seed": (int, _nonneg),
    },
    "data": {
        "seed": (int, _nonneg),
        "n_trajectories": (int, _positive),
        "n_steps": (int, _positive),
        "input_sign": (float, lambda v: v in (-1.0, 1.0)),
    },
    "test": {
        "signal": (str, _choices(TEST_SIGNALS)),
        "n_steps": (int, _positive),
        "horizons_s": ("list[float]", _all(_positive, "every horizon > 0")),
        "set_times_s": ("list[float]", _all(_nonneg, "every time >= 0")),
        "report_times_s": ("list[float]", _all(_nonneg, "every time >= 0")),
    },
    "edmd": {
        "enabled": (bool, None),
        "kernels": ("list[str]", _choices(EDMD_KERNELS)),
        "n_centers": (int, _positive),
        "ridge": (float, _nonneg),
        "seeds": ("list[int]", _all(_nonneg, "seeds >= 0")),
    },
    "autoencoder": {
        "enabled": (bool, None),
        "hidden": ("list[int]", _all(_positive, "every size > 0")),
        "lifted": (int, _nonneg),
        "device": (str, _nonempty),
        "reconstruction": _TRAINING,
        "koopman": _TRAINING,
    },
    "certify": {
        "seeds": ("list[int]", _all(_nonneg, "seeds >= 0")),
        "methods": ("list[str]", None),
        "lipschitz_solver": (str, _choices(LIPSCHITZ_SOLVERS)),
        "max_steps": (int, _positive),
        "calibration": (str, _choices(CALIBRATION_SPLITS)),
        "calibration_trajectories": (int, _positive),
        "calibration_seed": (int, _nonneg),
        "level": (float, lambda v: 0 < v < 1),
    },
    "evaluation": {
        "enabled": (bool, None),
        "n_trajectories": (int, _positive),
        "seed": (int, _nonneg),
        "options": (dict, None),
    },
    "control": {  # the closed-loop page (experiments/control.py)
        "enabled": (bool, None),
        "track": (str, _nonempty),
        "reference": (str, _nonempty),
        "constraints": ("list[str]", None),
        "horizon": (int, _positive),
        "tube": (str, _nonempty),
        "level": (float, lambda v: 0 < v < 1),
        "tighten_steps": (int, _positive),
        "calibrate_episodes": (int, _nonneg),
        "episodes": (int, _positive),
        "seconds": (float, _positive),
        "process_noise": (float, _nonneg),
        "noise_states": ("list[str]", None),
        "seed": (int, _nonneg),
    },
    "noise": {  # issue 11: `koopman_uq.experiments.noise`
        "enabled": (bool, None),
        "sigma": (float, _nonneg),
        "n_trajectories": (int, _positive),
        "n_steps": (int, _positive),
        "n_evaluation": (int, _positive),
        "n_centers": (int, _positive),
        "level": (float, lambda v: 0 < v < 1),
        "seed": (int, _nonneg),
    },
}
for _key in ("input_sign",):
    SCHEMA["data"][_key][1].__doc__ = "-1.0 or 1.0"
SCHEMA["certify"]["level"][1].__doc__ = "strictly between 0 and 1"
SCHEMA["noise"]["level"][1].__doc__ = "strictly between 0 and 1"


# --- loading and merging ---------------------------------------------------------------------------

def default_config_text() -> str:
    """The packaged default configuration (TOML text)."""
    return importlib.resources.files("koopman_uq.experiments").joinpath(DEFAULT_CONFIG).read_text("utf-8")


def _parse(text: str, origin: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{origin} is not valid TOML: {exc}") from exc


def merge(base: dict, override: dict, where: str = "") -> dict:
    """``override`` merged into a copy of ``base``: nested sections merge key by key, other values
    (lists and the free-form ``options`` tables included) replace."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict) and key != "options":
            out[key] = merge(out[key], value, f"{where}{key}.")
        else:
            out[key] = copy.deepcopy(value)
    return out


def load_config(path: str | os.PathLike | None = None, quick: bool = False) -> dict:
    """The resolved, validated configuration.

    Parameters
    ----------
    path : the user's TOML file, merged over the packaged defaults (a key it does not set keeps
        its default; every key it sets must be known). None: the defaults alone.
    quick : also merge the ``[quick]`` sections (packaged, then the user's) over the result.
    """
    default = _parse(default_config_text(), f"the packaged {DEFAULT_CONFIG}")
    quick_parts = [default.pop("quick", {})]
    config = default
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist; pass an existing TOML file to --config")
        user = _parse(p.read_text(encoding="utf-8"), f"config file {p}")
        quick_parts.append(user.pop("quick", {}))
        validate(user, partial=True, origin=str(p))
        config = merge(config, user)
    if quick:
        for part in quick_parts:
            validate(part, partial=True, origin="[quick]")
            config = merge(config, part)
    return validate(config)


def validate(config: dict, partial: bool = False, origin: str = "config") -> dict:
    """Check every key and type against SCHEMA; returns ``config`` with floats normalised.

    ``partial``: missing keys are allowed (an override file); otherwise every key is required.
    """
    if not isinstance(config, dict):
        raise ConfigError(f"{origin}: the configuration must be a table, got {type(config).__name__}")
    _validate_section(config, SCHEMA, "", partial, origin)
    if not partial:
        _cross_checks(config)
    return config


def _validate_section(section: dict, schema: dict, where: str, partial: bool, origin: str) -> None:
    for key in section:
        if key not in schema:
            place = f"section [{where.rstrip('.')}]" if where else "the top level"
            raise ConfigError(f"{origin}: unknown key {key!r} in {place}; known keys there: "
                              f"{sorted(schema)}")
    for key, spec in schema.items():
        name = f"{where}{key}"
        if key not in section:
            if not partial:
                raise ConfigError(f"{origin}: missing key {name!r}")
            continue
        value = section[key]
        if isinstance(spec, dict):
            if not isinstance(value, dict):
                raise ConfigError(f"{origin}: [{name}] must be a table (section), got {value!r}")
            _validate_section(value, spec, f"{name}.", partial, origin)
            continue
        typ, check = spec
        section[key] = value = _coerce(value, typ, name, origin)
        if check is not None and not check(value):
            raise ConfigError(f"{origin}: {name} = {value!r} is invalid: must be {check.__doc__}")


def _coerce(value, typ, name: str, origin: str):
    def bad(expected: str):
        return ConfigError(f"{origin}: {name} must be {expected}, got {value!r} "
                           f"({type(value).__name__})")

    if typ is bool:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("an integer")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise bad("a finite number")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise bad("a string")
        return value
    if typ is dict:
        if not isinstance(value, dict):
            raise bad("a table, e.g. {}")
        return value
    if isinstance(typ, str) and typ.startswith("list["):
        inner = {"list[int]": int, "list[float]": float, "list[str]": str}[typ]
        if not isinstance(value, list):
            raise bad(f"a list of {inner.__name__}")
        return [_coerce(v, inner, f"{name}[{i}]", origin) for i, v in enumerate(value)]
    raise AssertionError(f"unknown schema type {typ!r}")


def _cross_checks(config: dict) -> None:
    fr = config["run"]["split_fractions"]
    if len(fr) != 3 or not math.isclose(sum(fr), 1.0, abs_tol=1e-9):
        raise ConfigError(f"run.split_fractions = {fr} must be three fractions (train, validation, "
                          "test) that sum to 1")
    test = config["test"]
    horizon = test["n_steps"] * 0.01
    for key in ("horizons_s", "set_times_s", "report_times_s"):
        late = [t for t in test[key] if t > horizon + 1e-9]
        if late:
            raise ConfigError(f"test.{key} = {test[key]} has times {late} beyond the test horizon "
                              f"{horizon:g} s (test.n_steps = {test['n_steps']} at dt = 0.01 s); "
                              "shorten them or raise test.n_steps")
    if not test["horizons_s"]:
        raise ConfigError("test.horizons_s must list at least one horizon (the table's comes first)")
    if config["evaluation"]["enabled"] and config["certify"]["calibration"] == "heldout" \
            and config["certify"]["calibration_seed"] == config["evaluation"]["seed"]:
        raise ConfigError(f"certify.calibration_seed = evaluation.seed = {config['evaluation']['seed']}: the "
                          "calibration and evaluation trajectories would be the same; choose another seed")
    for section in ("edmd",):
        if config[section]["enabled"] and not config[section]["seeds"]:
            raise ConfigError(f"{section}.seeds is empty while {section}.enabled = true")
    if config["edmd"]["enabled"] and not config["edmd"]["kernels"]:
        raise ConfigError("edmd.kernels is empty while edmd.enabled = true; list 'r2logr' and/or 'rlogr'")
    for training in TRAININGS:
        t = config["autoencoder"][training]
        if config["autoencoder"]["enabled"] and t["enabled"] and not t["seeds"]:
            raise ConfigError(f"autoencoder.{training}.seeds is empty while it is enabled")
        if len(set(t["seeds"])) != len(t["seeds"]):
            raise ConfigError(f"autoencoder.{training}.seeds = {t['seeds']} repeats a seed")
    if len(set(config["edmd"]["seeds"])) != len(config["edmd"]["seeds"]):
        raise ConfigError(f"edmd.seeds = {config['edmd']['seeds']} repeats a seed")


def dumps_toml(config: dict) -> str:
    """A TOML rendering of a resolved configuration (for the record; round-trips through tomllib)."""
    lines: list[str] = []

    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        raise TypeError(f"cannot write {type(v).__name__} as TOML")

    def section(d: dict, prefix: str) -> None:
        plain = {k: v for k, v in d.items() if not (isinstance(v, dict) and k != "options")}
        if prefix:
            lines.append(f"[{prefix}]")
        for k, v in plain.items():
            lines.append(f"{k} = {value(v)}")
        lines.append("")
        for k, v in d.items():
            if isinstance(v, dict) and k != "options":
                section(v, f"{prefix}.{k}" if prefix else k)

    section(config, "")
    return "\n".join(lines).lstrip("\n")
