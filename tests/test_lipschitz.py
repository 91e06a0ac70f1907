import json

import numpy as np
import pytest
from _tube_fixtures import random_decoder

import koopman_uq.bounds.lipschitz as lip
from koopman_uq.bounds.lipschitz import (
    LipschitzCertificate,
    lipschitz_certificate,
    lipsdp_matrix,
    sampled_lower_bound,
    trivial_bound,
)
from koopman_uq.exceptions import CertificationError, ConfigError
from koopman_uq.models.base import DecoderNetwork


def max_sampled_ratio(dec, rng, n=4000):
    """Largest difference quotient over random pairs at several scales (independent of the module)."""
    N = dec.weights[0].shape[1]
    a = rng.normal(size=(n, N)) * rng.choice([0.01, 0.3, 3.0], size=(n, 1))
    b = a + rng.normal(size=(n, N)) * rng.choice([1e-4, 0.05, 1.0], size=(n, 1))
    return float(np.max(np.linalg.norm(dec(a) - dec(b), axis=1) / np.linalg.norm(a - b, axis=1)))


def test_linear_decoder_is_exact_spectral_norm():
    C = np.random.default_rng(1).normal(size=(2, 12))
    cert = lipschitz_certificate(DecoderNetwork((C,), (np.zeros(2),)), n_samples=50)
    s = np.linalg.norm(C, 2)
    assert cert.status == "exact" and cert.certified
    assert s <= cert.value <= s * (1 + 1e-12)
    assert cert.lower <= s <= cert.value


def test_decoupled_network_hand_computed():
    # f_i(z) = c_i tanh(a_i z_i + b_i): the constant is max |a_i c_i| and LipSDP-Neuron is exact here
    a, c = np.array([2.0, -0.5, 1.5]), np.array([0.7, 3.0, -1.0])
    dec = DecoderNetwork((np.diag(a), np.diag(c)), (np.array([0.1, -0.3, 0.0]), np.zeros(3)))
    cert = lipschitz_certificate(dec, solver="barrier", n_samples=500)
    exact = np.max(np.abs(a * c))
    assert exact <= cert.value <= exact * (1 + 1e-6)
    assert cert.lower <= exact * (1 + 1e-12) and cert.lower >= 0.99 * exact
    # the multiplier that attains it is lambda_i = c_i^2 on the binding neuron: check its LMI directly
    M = lipsdp_matrix(dec, cert.value, np.array(cert.multipliers))
    assert np.linalg.eigvalsh(M)[-1] <= 1e-12 * np.linalg.norm(M)


def test_single_neuron():
    dec = DecoderNetwork((np.array([[3.0]]), np.array([[-0.25]])), (np.array([0.4]), np.array([0.0])))
    cert = lipschitz_certificate(dec, n_samples=200)
    assert 0.75 <= cert.value <= 0.75 * (1 + 1e-6)


@pytest.mark.parametrize("hidden", [(12,), (8, 6)])
def test_certified_bound_is_sound_and_lmi_is_nsd(hidden):
    dec = random_decoder(10, hidden, seed=len(hidden))
    cert = lipschitz_certificate(dec, solver="barrier", n_samples=800)
    assert cert.status == "certified" and cert.certified and cert.max_eig + cert.margin <= 0
    rng = np.random.default_rng(7)
    assert max_sampled_ratio(dec, rng) <= cert.value
    assert cert.lower <= cert.value <= cert.trivial
    assert cert.lower > 0.5 * cert.value  # the sampled lower bound is not vacuous
    M = lipsdp_matrix(dec, cert.value, np.array(cert.multipliers))
    assert np.linalg.eigvalsh(M)[-1] <= 1e-12 * np.linalg.norm(M)
    # the analytic feasible point gives a (looser) certificate too: the SDP does better
    lmi = lip._LMI([np.asarray(w) for w in dec.weights], 0.0, 1.0)
    rho_f, _ = lmi.feasible_start()
    assert cert.value <= np.sqrt(rho_f) * lmi.a0 * lmi.aL


def test_solvers_agree():
    dec = random_decoder(6, (8,), seed=3)
    vals = {s: lipschitz_certificate(dec, solver=s, n_samples=100).value
            for s in ("barrier", "clarabel", "scs")}
    assert vals["clarabel"] == pytest.approx(vals["barrier"], rel=1e-6)
    assert vals["scs"] == pytest.approx(vals["barrier"], rel=1e-4)
    # all three are certified upper bounds of the same optimum: none can be far below the others
    assert min(vals.values()) >= vals["barrier"] * (1 - 1e-7)


def test_barrier_reaches_the_optimum_at_moderate_size():
    # long-step path following must end centred: compare with SCS on an LMI of dim 100
    dec = random_decoder(50, (50,), seed=9)
    bar = lipschitz_certificate(dec, solver="barrier", n_samples=100)
    scs = lipschitz_certificate(dec, solver="scs", n_samples=100)
    assert bar.solver_status == "converged"
    assert bar.value <= scs.value * (1 + 1e-7)
    assert bar.value == pytest.approx(scs.sdp_value, rel=2e-5)


def test_bad_multipliers_are_repaired_not_trusted():
    dec = random_decoder(5, (7,), seed=4)
    lmi = lip._LMI([np.asarray(w) for w in dec.weights], 0.0, 1.0)
    best = lipschitz_certificate(dec, solver="barrier", n_samples=100).value
    for lam in (np.zeros(7), -np.ones(7), np.full(7, 1e-3)):
        rho, lam_used, mu, marg, _ = lip._certify(lmi, lam)
        assert mu + marg <= 0
        assert np.linalg.eigvalsh(lmi.matrix(rho, lam_used))[-1] <= 0
        assert np.sqrt(rho) * lmi.a0 * lmi.aL >= best * (1 - 1e-9)


def test_inaccurate_solver_still_certified_or_raises():
    dec = random_decoder(6, (8,), seed=5)
    best = lipschitz_certificate(dec, solver="barrier", n_samples=100).value
    try:
        cert = lipschitz_certificate(dec, solver="scs", n_samples=100, solver_options={"max_iters": 5})
    except CertificationError:
        return
    assert cert.value >= best * (1 - 1e-9)


def test_solver_failure_raises_or_falls_back(monkeypatch):
    dec = random_decoder(4, (5,), seed=6)

    def broken(*args, **kwargs):
        raise CertificationError("simulated solver failure")

    monkeypatch.setattr(lip, "_solve_barrier", broken)
    with pytest.raises(CertificationError, match="on_failure='trivial'"):
        lipschitz_certificate(dec, solver="barrier", n_samples=50)
    cert = lipschitz_certificate(dec, solver="barrier", n_samples=50, on_failure="trivial")
    assert cert.status == "trivial" and cert.value == cert.trivial == trivial_bound(dec)
    # auto falls back to a cvxpy solver
    cert = lipschitz_certificate(dec, solver="auto", n_samples=50)
    assert cert.solver == "clarabel" and cert.status == "certified" and cert.info["failed_attempts"]


def test_bad_decoders_and_options():
    dec = random_decoder(3, (4,))
    with pytest.raises(ConfigError, match="slope"):
        lipschitz_certificate(DecoderNetwork(dec.weights, dec.biases, "softplus"))
    with pytest.raises(ConfigError, match="does not contain"):
        lipschitz_certificate(DecoderNetwork(dec.weights, dec.biases, "tanh", (0.0, 0.5)))
    with pytest.raises(ConfigError, match="solver"):
        lipschitz_certificate(dec, solver="mosek")
    bad = (dec.weights[0].copy(), dec.weights[1])
    bad[0][0, 0] = np.nan
    with pytest.raises(CertificationError, match="NaN"):
        lipschitz_certificate(DecoderNetwork(bad, dec.biases))
    # a wider declared slope is sound (and looser)
    wide = lipschitz_certificate(DecoderNetwork(dec.weights, dec.biases, "tanh", (-0.5, 1.0)), n_samples=100)
    assert wide.value >= lipschitz_certificate(dec, n_samples=100).value * (1 - 1e-9)


def test_lower_bound_and_record_roundtrip():
    dec = random_decoder(4, (6,), seed=8)
    assert sampled_lower_bound(dec, 300, 0) == sampled_lower_bound(dec, 300, 0)
    cert = lipschitz_certificate(dec, n_samples=300)
    d = json.loads(json.dumps(cert.to_dict()))
    back = LipschitzCertificate.from_dict(d)
    assert back.value == cert.value and back.multipliers == cert.multipliers and back.gap >= 1.0
