"""Finite-horizon tubes ``R_k = (+)_{i<k} Phi^i W`` of the lifted error (SPEC §2.3).

With ``e_0 = 0`` and ``e_{k+1} = Phi e_k + w_k``, ``w_k in W``, the reachable errors at step k are
exactly ``R_k`` (``R_0 = {0}``); no stability is needed. Everything is streamed over the powers of
Phi in one pass: box-hull half-widths, a sound upper bound and an attained lower bound on
``max_{e in R_k} ||e||_2`` for every k.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from koopman_uq.certify.invariant import check_half_widths, check_square
from koopman_uq.exceptions import ConfigError
from koopman_uq.linalg import spectral_radius
from koopman_uq.sets import Box, PowerSumZonotope


@dataclass(frozen=True)
class FiniteHorizonTube:
    """R_k for k = 0..n_steps of the box W with half-widths ``W_half_widths (N,)``.

    half_widths : (n_steps+1, N) box hull of R_k (exact).
    norm2_upper : (n_steps+1,) sound upper bound on max ||e||_2 over R_k: the least of the box-hull
        corner norm, the sum over blocks i < k of min(column-norm sum, sqrt(N) ||Phi^i D||_2), and
        ``sqrt(k N) ||[D, Phi D, ..]||_2`` (the Gram bound); spectral norms are themselves bounded
        above by the Frobenius and Holder norms (no SVD per step).
    norm2_lower : (n_steps+1,) lower bound: the largest norm of vertices of R_k reached from fixed
        directions (axes, random, then the previous pass's vertex directions): points of R_k.
    """

    n_steps: int
    half_widths: np.ndarray
    norm2_upper: np.ndarray
    norm2_lower: np.ndarray
    spectral_radius: float
    W_half_widths: np.ndarray
    time_s: float

    def zonotope(self, k: int, Phi: np.ndarray) -> PowerSumZonotope:
        """R_k as a streamed zonotope."""
        return PowerSumZonotope(Phi, Box(np.zeros_like(self.W_half_widths), self.W_half_widths), k)

    def first_above(self, threshold: float) -> int | None:
        """The first step whose upper bound exceeds ``threshold`` (None if none)."""
        idx = np.flatnonzero(self.norm2_upper > threshold)
        return int(idx[0]) if idx.size else None


def finite_horizon_box(A, half_widths, n_steps: int, n_random: int = 32, n_passes: int = 2,
                       random_state: int = 0, exact_spectral: bool = False) -> FiniteHorizonTube:
    """The tube R_0..R_{n_steps} for ``e+ = A e + w``, ``|w| <= half_widths`` (see FiniteHorizonTube).

    ``n_random`` random directions (seeded by ``random_state``) and ``n_passes`` passes drive the
    lower bound only; the box hull and the upper bound do not depend on them. ``exact_spectral``
    uses an SVD per step for the block bound (tighter, about 3 ms per step at N = 100).
    """
    t0 = time.perf_counter()
    A = check_square(A, "Phi")
    N = A.shape[0]
    d = check_half_widths(half_widths, N)
    if int(n_steps) != n_steps or n_steps < 0:
        raise ConfigError(f"n_steps must be a non-negative integer, got {n_steps!r}")
    T = int(n_steps)
    rng = np.random.default_rng(random_state)
    hull = np.zeros((T + 1, N))
    upper = np.zeros(T + 1)
    blocks = 0.0
    gram = np.zeros((N, N))
    P = np.eye(N)
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(T):
            G = P * d  # Phi^k D
            hull[k + 1] = hull[k] + np.abs(G).sum(axis=1)
            # cheap sound bounds on ||G||_2 and lambda_max(gram) (no SVD per step): Frobenius and
            # Holder's sqrt(||.||_1 ||.||_inf); for the symmetric gram ||.||_inf >= lambda_max
            if exact_spectral and np.all(np.isfinite(G)):
                spec = float(np.linalg.norm(G, 2))
            else:
                spec = min(float(np.linalg.norm(G)),
                           float(np.sqrt(np.abs(G).sum(axis=0).max() * np.abs(G).sum(axis=1).max())))
            blocks += min(float(np.linalg.norm(G, axis=0).sum()), np.sqrt(N) * spec)
            gram += G @ G.T
            lam = min(float(np.linalg.norm(gram)), float(np.abs(gram).sum(axis=1).max()))
            gram_bound = np.sqrt((k + 1) * N * lam)
            upper[k + 1] = min(float(np.linalg.norm(hull[k + 1])), blocks, gram_bound)
            P = A @ P
        upper = np.where(np.isfinite(upper), upper, np.inf)
        lower = _streamed_lower(A, d, T, rng, n_random, n_passes)
    lower = np.minimum(lower, upper)  # rounding only; the lower bound is a norm of a point in R_k
    rho = spectral_radius(A)
    return FiniteHorizonTube(n_steps=T, half_widths=hull, norm2_upper=upper, norm2_lower=lower,
                             spectral_radius=rho, W_half_widths=d, time_s=time.perf_counter() - t0)


def _streamed_lower(A, d, T, rng, n_random, n_passes, n_keep: int = 16) -> np.ndarray:
    """Per-step max of ``||v_k(u)||`` over directions u, ``v_k(u) = sum_{i<k} Phi^i D sign(D Phi^iT u)``,
    the maximiser of ``u . e`` over R_k (a vertex, hence a point of R_k)."""
    N = A.shape[0]
    dirs = np.hstack([np.eye(N), rng.normal(size=(N, n_random))])  # columns are directions
    lower = np.zeros(T + 1)
    checkpoints = sorted({T, max(T // 2, 1), max(T // 8, 1), max(T // 32, 1)}) if T > 0 else []
    for _ in range(max(1, n_passes)):
        V = np.zeros((N, dirs.shape[1]))
        Q = dirs.copy()  # Phi^iT u
        P = np.eye(N)
        saved = []
        for k in range(T):
            V += P @ (d[:, None] * np.sign(d[:, None] * Q))
            nv = np.linalg.norm(V, axis=0)
            lower[k + 1] = max(lower[k + 1], float(np.nanmax(nv)) if np.any(np.isfinite(nv)) else 0.0)
            if k + 1 in checkpoints:
                saved.append(V.copy())
            Q = A.T @ Q
            P = A @ P
        if not saved:
            break
        S = np.hstack(saved)
        norms = np.linalg.norm(S, axis=0)
        norms = np.where(np.isfinite(norms), norms, 0.0)
        best = np.argsort(norms)[::-1][:n_keep]  # the few largest vertices per pass keep it cheap
        best = best[norms[best] > 0]
        if best.size == 0:
            break
        dirs = S[:, best] / norms[best]
    return lower
