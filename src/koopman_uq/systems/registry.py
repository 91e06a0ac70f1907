"""The built-in systems by name, and provenance: a system as a JSON record and back."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from koopman_uq.exceptions import ConfigError
from koopman_uq.systems.base import ControlSystem
from koopman_uq.systems.cartpole import CartPole
from koopman_uq.systems.lorenz import Lorenz
from koopman_uq.systems.quadrotor import PlanarQuadrotor
from koopman_uq.systems.user import is_function_spec, load_function_system
from koopman_uq.systems.vanderpol import VanDerPol

# name (as accepted by `koopman-uq simulate --system`) -> class
SYSTEMS = {"vanderpol": VanDerPol, "lorenz": Lorenz, "cartpole": CartPole, "quadrotor": PlanarQuadrotor}


def make_system(name: str, params: Mapping[str, Any] | None = None, x0_box=None,
                input_box=None) -> ControlSystem:
    """The system ``name`` (a key of `SYSTEMS` or ``package.module:function``) with ``params``; the
    boxes override a built-in's default domain (and are required for a function)."""
    params = dict(params or {})
    if is_function_spec(name):
        return load_function_system(name, x0_box, input_box, params)
    try:
        cls = SYSTEMS[name]
    except KeyError:
        raise ConfigError(f"unknown system {name!r}; choose one of {sorted(SYSTEMS)} or give "
                          "package.module:function") from None
    try:
        system = cls(**params)
    except TypeError:
        raise ConfigError(f"{name} does not take the parameter(s) {sorted(params)}; see its "
                          "docstring for its parameters") from None
    _ = system.params  # validates the values now rather than at the first step
    return system.with_domain(x0_box, input_box)


def system_record(system: ControlSystem, dt: float, **simulation: Any) -> dict:
    """The JSON-able provenance record of data simulated from ``system`` at ``dt``: name, params, boxes,
    names, and ``simulation`` (how the data were drawn: signal, seed, ...)."""
    x0_low, x0_high = system.x0_box
    u_low, u_high = system.input_box
    return {"name": system.name, "params": dict(system.params),
            "x0_box": [x0_low.tolist(), x0_high.tolist()], "input_box": [u_low.tolist(), u_high.tolist()],
            "dt": float(dt), "state_names": list(system.state_names), "input_names": list(system.input_names),
            "simulation": dict(simulation)}


def system_from_record(record: Mapping[str, Any] | None) -> ControlSystem:
    """Rebuild the simulator a data file (or a model's data) came from; ConfigError saying why when it
    cannot (no record, a function object, a module that no longer imports)."""
    if not record:
        raise ConfigError("the data record no system (measured data, or a file written before provenance "
                          "was recorded); there is no simulator to rebuild")
    name = record.get("name")
    if name is None:
        raise ConfigError("the data came from a system given as a Python object, not by name; it cannot "
                          "be rebuilt (simulate it with --system package.module:function)")
    try:
        system = make_system(name, record.get("params"), record.get("x0_box"), record.get("input_box"))
    except ConfigError as exc:
        raise ConfigError(f"cannot rebuild the data's system {name!r}: {exc}") from None
    names = record.get("state_names")
    if names is not None and len(names) != system.n_states:
        raise ConfigError(f"cannot rebuild the data's system {name!r}: it now has {system.n_states} states, "
                          f"the record {len(names)}")
    if names is not None and is_function_spec(name):
        system.state_names = tuple(names)
        system.input_names = tuple(record.get("input_names", system.input_names))
    return system
