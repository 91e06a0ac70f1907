"""The reproduction's closed-loop page: a small Koopman MPC run (issue 12) on one certified model.

`control_record` is a pure function of the model, its certificate and the ``[control]`` section of
the configuration; it returns a JSON-able record that `koopman_uq.report.control.render_control_section`
renders. It runs the tube-tightened and the plain controller on the same seeded episodes (the
setting of `koopman-uq control`: Van der Pol, x1 tracking a square reference, a constraint on x2,
uniform process noise on x2).
"""

from __future__ import annotations

from koopman_uq.control.run import ControlSetup, run_control


def control_record(model, certificate, options: dict, input_sign: float = -1.0) -> dict:
    """Run the ``[control]`` experiment; returns ``{"description", "options", "summary"}``."""
    from koopman_uq.systems.vanderpol import VanDerPol

    o = dict(options)
    setup = ControlSetup(
        track=(o["track"],), reference=o["reference"], constraints=tuple(o["constraints"]),
        horizon=int(o["horizon"]), tube=o["tube"], level=float(o["level"]),
        tighten_steps=int(o["tighten_steps"]), calibrate_episodes=int(o["calibrate_episodes"]),
        episodes=int(o["episodes"]), seconds=float(o["seconds"]),
        process_noise=(float(o["process_noise"]),), noise_states=tuple(o["noise_states"]),
        seed=int(o["seed"]), compare_plain=True)
    run = run_control(model, certificate, VanDerPol(input_sign=input_sign), setup)
    description = (f"{setup.episodes} episodes of {setup.seconds:g} s, horizon {setup.horizon}, reference "
                   f"`{setup.reference}` on {setup.track[0]}, constraint(s) {', '.join(setup.constraints)}, "
                   f"process noise uniform in +-{o['process_noise']:g} on "
                   f"{', '.join(setup.noise_states) or 'every state'}, soft constraints, seed {setup.seed}; "
                   "the plain and the tightened controller meet the same initial states and noise. A small "
                   "run: `benchmarks/control.py` has the 200-episode figures.")
    return {"description": description, "options": o, "summary": run.summary}
