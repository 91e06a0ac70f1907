"""The residual set W of the one-step lifted residuals ``w = lift(x+) - A lift(x) - B u`` (SPEC §2.1).

``kind="inf"`` is the paper's box ``{w : ||w||_inf <= w_max}``; ``kind="box"`` is the per-coordinate
box ``|w_j| <= max |w_j|`` (never larger, often much smaller). Both are symmetric about 0 so that
the invariant-set construction (Rakovic et al. 2005) applies. The result records which split W was
computed on; ``check`` measures it on held-out data.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from koopman_uq.exceptions import ConfigError, DataError, DimensionError
from koopman_uq.sets import Box

RESIDUAL_KINDS = ("inf", "box")


@dataclass(frozen=True)
class ResidualCheck:
    """How a residual set fares on residuals it was not computed on.

    ``fraction_outside``: share of residual vectors with some ``|w_j| > d_j``; ``max_excess``:
    ``max_p max_j (|w_pj| - d_j)`` (<= 0 when all lie inside); ``max_ratio``: ``max |w_pj| / d_j``.
    """

    split: str
    n_residuals: int
    n_outside: int
    fraction_outside: float
    max_excess: float
    max_ratio: float

    @property
    def all_inside(self) -> bool:
        return self.n_outside == 0

    def to_dict(self) -> dict:
        return {"split": self.split, "n_residuals": self.n_residuals, "n_outside": self.n_outside,
                "fraction_outside": self.fraction_outside, "max_excess": self.max_excess,
                "max_ratio": self.max_ratio, "all_inside": self.all_inside}


@dataclass(frozen=True)
class ResidualSet:
    """A symmetric box W of lifted residuals.

    half_widths : (N,) the box's half-widths d (all equal to ``w_max`` for ``kind="inf"``).
    abs_max, lower, upper : (N,) per-coordinate ``max |w_j|``, ``min w_j``, ``max w_j`` on the split.
    w_max : float, ``max_p ||w_p||_inf`` on the split (the paper's number).
    check : ResidualCheck or None, the held-out check.
    """

    kind: str
    half_widths: np.ndarray
    w_max: float
    abs_max: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    n_residuals: int
    split: str
    check: ResidualCheck | None = None
    time_s: float = 0.0

    @property
    def box(self) -> Box:
        return Box(np.zeros_like(self.half_widths), self.half_widths)

    @property
    def dim(self) -> int:
        return self.half_widths.shape[0]

    @property
    def assumption(self) -> str:
        what = (f"||w_k||_inf <= w_max = {self.w_max:.6g}" if self.kind == "inf"
                else "|w_k,j| <= d_j for every lifted coordinate j (per-coordinate box)")
        return (f"every one-step lifted residual w_k along the predicted trajectory satisfies {what}, "
                f"W taken on the {self.split!r} split ({self.n_residuals} residuals)")

    def check_residuals(self, residuals: np.ndarray, split: str) -> ResidualCheck:
        """Measure the box on residuals ``(P, N)`` of another split."""
        w = _validated(residuals, self.dim)
        excess = np.abs(w) - self.half_widths
        outside = np.any(excess > 0, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(self.half_widths > 0, np.abs(w) / self.half_widths,
                             np.where(np.abs(w) > 0, np.inf, 0.0))
        return ResidualCheck(split=split, n_residuals=int(w.shape[0]), n_outside=int(outside.sum()),
                             fraction_outside=float(outside.mean()), max_excess=float(excess.max()),
                             max_ratio=float(ratio.max()))

    def to_dict(self) -> dict:
        """JSON-able summary (the arrays go into certificate.npz)."""
        return {"kind": self.kind, "w_max": self.w_max, "n_residuals": self.n_residuals,
                "split": self.split, "dim": self.dim, "time_s": self.time_s,
                "half_width_min": float(self.half_widths.min()),
                "half_width_max": float(self.half_widths.max()),
                "assumption": self.assumption,
                "check": None if self.check is None else self.check.to_dict()}

    def arrays(self) -> dict[str, np.ndarray]:
        return {"half_widths": self.half_widths, "abs_max": self.abs_max, "lower": self.lower,
                "upper": self.upper}

    @classmethod
    def from_state(cls, meta: dict, arrays: dict[str, np.ndarray]) -> ResidualSet:
        chk = meta.get("check")
        check = None
        if chk is not None:
            check = ResidualCheck(**{k: chk[k] for k in ("split", "n_residuals", "n_outside",
                                                         "fraction_outside", "max_excess", "max_ratio")})
        return cls(kind=meta["kind"], half_widths=np.asarray(arrays["half_widths"], dtype=float),
                   w_max=float(meta["w_max"]), abs_max=np.asarray(arrays["abs_max"], dtype=float),
                   lower=np.asarray(arrays["lower"], dtype=float),
                   upper=np.asarray(arrays["upper"], dtype=float), n_residuals=int(meta["n_residuals"]),
                   split=meta["split"], check=check, time_s=float(meta.get("time_s", 0.0)))


def _validated(residuals, dim: int | None = None) -> np.ndarray:
    w = np.asarray(residuals, dtype=float)
    if w.ndim != 2 or (dim is not None and w.shape[1] != dim):
        want = f"(P, {dim})" if dim is not None else "(P, N)"
        raise DimensionError(f"residuals must have shape {want}, got {w.shape}")
    if w.shape[0] == 0:
        raise DataError("no residuals: the data hold no one-step pair; pass trajectories with >= 2 samples")
    if not np.all(np.isfinite(w)):
        raise DataError("the residuals contain NaN or Inf: the model's lift or matrices are not finite "
                        "on these data (check the model fit)")
    return w


def residual_box(residuals: np.ndarray, kind: str = "inf", split_name: str = "train") -> ResidualSet:
    """W from an explicit residual array ``(P, N)``."""
    if kind not in RESIDUAL_KINDS:
        raise ConfigError(f"kind must be one of {RESIDUAL_KINDS}, got {kind!r}")
    t0 = time.perf_counter()
    w = _validated(residuals)
    abs_max = np.abs(w).max(axis=0)
    w_max = float(abs_max.max())
    half = np.full_like(abs_max, w_max) if kind == "inf" else abs_max.copy()
    return ResidualSet(kind=kind, half_widths=half, w_max=w_max, abs_max=abs_max, lower=w.min(axis=0),
                       upper=w.max(axis=0), n_residuals=int(w.shape[0]), split=split_name,
                       time_s=time.perf_counter() - t0)


def residual_set(model, data, kind: str = "inf", split_name: str = "train", holdout=None,
                 holdout_name: str = "validation") -> ResidualSet:
    """W from ``model.residuals(data)`` (``data`` a TrajectorySet), checked on ``holdout`` if given.

    Returns a ResidualSet whose ``split`` is ``split_name`` and whose ``check`` (if ``holdout``)
    reports the share of held-out residuals outside W and the largest excess.
    """
    t0 = time.perf_counter()
    W = residual_box(model.residuals(data), kind=kind, split_name=split_name)
    check = None
    if holdout is not None:
        check = W.check_residuals(model.residuals(holdout), holdout_name)
    return ResidualSet(kind=W.kind, half_widths=W.half_widths, w_max=W.w_max, abs_max=W.abs_max,
                       lower=W.lower, upper=W.upper, n_residuals=W.n_residuals, split=W.split, check=check,
                       time_s=time.perf_counter() - t0)
