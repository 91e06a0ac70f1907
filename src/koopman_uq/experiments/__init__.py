"""The paper reproduction: a validated TOML configuration shipped in the package, and the pipeline
that runs it into a self-describing run folder (``koopman-uq reproduce``)."""

from koopman_uq.experiments.config import load_config, validate
from koopman_uq.experiments.pipeline import ModelSpec, RunResult, model_specs, run_reproduction

__all__ = ["ModelSpec", "RunResult", "load_config", "model_specs", "run_reproduction", "validate"]
