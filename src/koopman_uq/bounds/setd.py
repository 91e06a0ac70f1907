"""The set D of state errors (SPEC §2.5): ``||x_k - x_hat_k||_2 <= r_max + L * max_{e in R_k} ||e||_2``.

Why: ``x_k - x_hat_k = (x_k - dec(z_k)) + (dec(z_k) - dec(z_hat_k))`` with ``z_k = enc(x_k)``;
the first term is the model's own reconstruction error (at most ``r_max`` on the data; the paper
drops it, and then its bound already fails at k = 0), the second is at most ``L ||e_k||_2`` with
``e_k = z_k - z_hat_k in R_k`` and L the decoder's certified Lipschitz constant (for EDMD's linear
decoder ``C``, ``L = ||C||_2`` and ``r_max = max ||C lift(x) - x||``).
"""

from __future__ import annotations

import numpy as np

from koopman_uq.exceptions import DataError


def reconstruction_errors(model, data) -> np.ndarray:
    """``||x - decode(lift(x))||_2`` for every state sample of ``data`` (a TrajectorySet), ``(S,)``."""
    x = data.states
    err = np.linalg.norm(x - model.decode(model.lift(x)), axis=1)
    if not np.all(np.isfinite(err)):
        raise DataError("the reconstruction decode(lift(x)) is not finite on these data; check the model")
    return err


def reconstruction_error(model, data) -> float:
    """``r_max = max ||x - decode(lift(x))||_2`` over every state of ``data`` (EDMD: ``C lift(x) - x``)."""
    return float(reconstruction_errors(model, data).max())


def decoder_lipschitz(model, solver: str = "auto", random_state: int = 0):
    """The decoder's certified Lipschitz constant (H4's `lipschitz_certificate`) as its record.

    Raises CertificationError (from H4) when no certified value can be produced.
    """
    from koopman_uq.bounds.lipschitz import lipschitz_certificate

    return lipschitz_certificate(model.decoder_network(), solver=solver, random_state=random_state)


def set_d_radius(lipschitz: float, r_max: float, latent_norm_upper: np.ndarray) -> np.ndarray:
    """``r_max + L * latent_norm_upper`` elementwise (``inf`` stays ``inf``), ``(T+1,)``."""
    u = np.asarray(latent_norm_upper, dtype=float)
    with np.errstate(invalid="ignore", over="ignore"):
        r = float(r_max) + float(lipschitz) * u
    return np.where(np.isnan(r), np.inf, r)
