"""Small models and decoders for the certification tests (tubes, Lipschitz bounds, decoder bounds)."""

from __future__ import annotations

import numpy as np

from koopman_uq.data import TrajectorySet
from koopman_uq.models.base import AbstractKoopmanModel, DecoderNetwork


class FixtureModel(AbstractKoopmanModel):
    """``z+ = A z + B u`` with a given lifting function and decoder network (already "fitted")."""

    kind = "fixture"

    def __init__(self, A, B, lift_fn, decoder: DecoderNetwork, dt=0.01):
        self.A_ = np.asarray(A, float)
        self.B_ = np.asarray(B, float)
        self.lift_fn = lift_fn
        self.decoder = decoder
        self.n_lifted_ = self.A_.shape[0]
        self.n_inputs_ = self.B_.shape[1]
        self.n_states_ = decoder.weights[-1].shape[0]
        self.dt_ = dt
        self.state_names_ = tuple(f"x{i + 1}" for i in range(self.n_states_))
        self.input_names_ = ("u1",) * self.n_inputs_
        self.fit_info_ = {}

    def fit(self, data, validation=None):
        return self

    def lift(self, x):
        return self.lift_fn(np.asarray(x, float))

    def decode(self, z):
        return self.decoder(z)

    def decoder_network(self):
        return self.decoder

    def save(self, directory):
        raise NotImplementedError

    @classmethod
    def load(cls, directory):
        raise NotImplementedError


def linear_state_model(A, B, dt=0.01):
    """Lifting = identity (N = n), decoder C = I: the Koopman error is the state error."""
    n = A.shape[0]
    dec = DecoderNetwork(weights=(np.eye(n),), biases=(np.zeros(n),), activation="identity")
    return FixtureModel(A, B, lambda x: x, dec, dt)


def data_from_residuals(model, x0, u, w):
    """Trajectories whose lifted residuals are exactly ``w (n_traj, T, N)`` (identity lifting)."""
    x0 = np.asarray(x0, float)
    nt, T, _ = w.shape
    x = np.empty((nt, T + 1, x0.shape[-1]))
    x[:, 0] = x0
    for k in range(T):
        x[:, k + 1] = x[:, k] @ model.A_.T + u[:, k] @ model.B_.T + w[:, k]
    return TrajectorySet(x, u, model.dt_)


def random_tanh_decoder(rng, N, n1, n, scale=1.0):
    W0 = rng.normal(size=(n1, N)) * scale / np.sqrt(N)
    b0 = rng.normal(size=n1) * 0.3
    W1 = rng.normal(size=(n, n1)) / np.sqrt(n1)
    return DecoderNetwork(weights=(W0, W1), biases=(b0, np.zeros(n)), activation="tanh")


def random_decoder(N, hidden, n_out=2, seed=0, out_scale=3.0):
    """A tanh decoder ``N -> hidden... -> n_out`` with seeded weights of realistic scale."""
    rng = np.random.default_rng(seed)
    ws, bs, prev = [], [], N
    for h in hidden:
        ws.append(rng.normal(size=(h, prev)) * 1.5 / np.sqrt(prev))
        bs.append(rng.normal(size=h) * 0.5)
        prev = h
    ws.append(rng.normal(size=(n_out, prev)) * out_scale / np.sqrt(prev))
    bs.append(rng.normal(size=n_out))
    return DecoderNetwork(tuple(ws), tuple(bs))


def blas_threads() -> set[int]:
    """The thread counts of the BLAS libraries loaded (threadpoolctl)."""
    from threadpoolctl import threadpool_info

    return {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
