"""The reproduction's noise section (issue 11): EDMD on Van der Pol data with Gaussian measurement noise.

`noise_study(section)` is a pure function of the ``[noise]`` configuration section returning a
JSON-able record (rendered by `koopman_uq.report.noise.noise_markdown`); `benchmarks/noise.py` runs
the same study over several noise levels and bigger sizes. What it measures, at one ``sigma``:

- fitting: the test error (RMSE over fresh trajectories, predicted from their clean x0 against their
  clean states) and the spectral radius of least squares and total least squares (``regression``);
- calibrated tubes from a noisy x0 (the least-squares model): the path-wise conformal tube calibrated
  the old way (on exact states: clean x0 and targets) and with the declared noise (clean calibration
  states, x0 perturbed by that noise): the fraction of fresh noisy trajectories whose true state stays
  inside at every step, and the median tightness ratio.
"""

from __future__ import annotations

import numpy as np

SECTION_DEFAULTS = {"enabled": True, "sigma": 0.02, "n_trajectories": 200, "n_steps": 200,
                    "n_evaluation": 200, "n_centers": 100, "level": 0.95, "seed": 11}


def noisy_vanderpol(n_trajectories: int, n_steps: int, sigma: float, seed: int, dt: float = 0.01):
    """Van der Pol data (`random_dataset`: x0 uniform in its domain, i.i.d. inputs) with Gaussian
    measurement noise ``sigma`` on every recorded state; clean states in ``x_true`` (sigma = 0: no
    noise, no x_true)."""
    from koopman_uq.systems import VanDerPol
    from koopman_uq.systems.datasets import random_dataset
    from koopman_uq.systems.noise import add_measurement_noise, noise_rng

    data = random_dataset(VanDerPol(), int(seed), int(n_trajectories), int(n_steps), dt)
    if sigma == 0:
        return data
    return add_measurement_noise(data, noise_rng(int(seed), "measurement"), std=float(sigma))


def fit_errors(model, fresh) -> dict:
    """Test error of a fitted model on ``fresh`` (clean states from ``x_true`` where present)."""
    clean = fresh.x if fresh.x_true is None else fresh.x_true
    with np.errstate(all="ignore"):
        pred = model.predict(clean[:, 0], fresh.u).x
        rmse = float(np.sqrt(np.mean((pred - clean) ** 2)))
    return {"rmse_from_clean_x0": rmse if np.isfinite(rmse) else None,
            "spectral_radius": float(model.spectral_radius)}


def noise_section(config: dict) -> dict:
    """The reproduction's hook: `noise_study` of the resolved configuration's ``[noise]`` section."""
    return noise_study(config["noise"])


def noise_study(section: dict | None = None) -> dict:
    """Run the study for the ``[noise]`` section (missing keys: `SECTION_DEFAULTS`); see the module
    docstring. Returns a JSON-able record (floats may be non-finite: the run's JSON writer turns them
    into null); no timings, so the same section gives the same record."""
    from koopman_uq.evaluation import evaluate_tubes
    from koopman_uq.linalg import REGRESSIONS
    from koopman_uq.models.edmd import EDMD
    from koopman_uq.noise import measurement_noise
    from koopman_uq.tubes.conformal import ConformalPathTube

    s = {**SECTION_DEFAULTS, **(section or {})}
    sigma, level = float(s["sigma"]), float(s["level"])
    data = noisy_vanderpol(s["n_trajectories"], s["n_steps"], sigma, s["seed"])
    fresh = noisy_vanderpol(s["n_evaluation"], s["n_steps"], sigma, int(s["seed"]) + 1)
    train, calibration = data.split((0.6, 0.4), seed=int(s["seed"]))
    fits, models = {}, {}
    for regression in REGRESSIONS:  # every fitting option
        try:
            models[regression] = EDMD(n_centers=int(s["n_centers"]), regression=regression,
                                      n_threads=1).fit(train)
            fits[regression] = fit_errors(models[regression], fresh)
        except Exception as exc:  # noqa: BLE001 - a failing fit is a row of the record
            fits[regression] = {"error": f"{type(exc).__name__}: {exc}"}
    tubes = {}
    model = models.get("lstsq")
    if model is not None:
        noise = measurement_noise(std=sigma, n_states=data.n_states) if sigma > 0 else None
        # the old way: calibrated on exact states (clean x0 and targets), used from a noisy x0
        exact = calibration._replace(x=calibration.x if calibration.x_true is None else calibration.x_true,
                                     x_true=None, noise={}, system=None)
        variants = {"calibrated on exact states": (None, exact),
                    "calibrated with the declared noise": (noise, calibration)}
        for label, (declared, cal) in variants.items():
            tube = ConformalPathTube(level=level, noise=declared).fit(model, train, cal)
            row = evaluate_tubes(model, {"conformal-path": tube}, fresh, level=level).row("conformal-path")
            tubes[label] = {"path_coverage": row.path_coverage, "step_coverage_min": row.coverage_min,
                            "median_ratio": row.tightness_median, "assumption": row.assumption,
                            "error": row.error}
    return {
        "sigma": sigma, "level": level, "system": "vanderpol", "noise": "Gaussian, every recorded state",
        "n_train": train.n_trajectories, "n_calibration": calibration.n_trajectories,
        "n_evaluation": fresh.n_trajectories, "n_steps": int(s["n_steps"]),
        "n_centers": int(s["n_centers"]), "seed": int(s["seed"]), "fits": fits, "tubes": tubes,
        "truth": "clean states (x_true) of the fresh trajectories"}
