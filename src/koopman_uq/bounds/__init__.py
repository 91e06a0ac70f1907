"""What a network does to a set: certified Lipschitz constants, bounds of the decoder's deviation,
the set D of state errors (the decoder applied to the lifted error set), and the lifting's image of
a box of initial states (`encoder`: tanh encoders; `rbf`: thin-plate RBFs; `lifting`: E_0).

Used by the tubes and the certificate, never the other way round.
"""

from koopman_uq.bounds.lipschitz import lipschitz_certificate
from koopman_uq.bounds.setd import decoder_lipschitz, reconstruction_error, set_d_radius

__all__ = ["decoder_lipschitz", "lipschitz_certificate", "reconstruction_error", "set_d_radius"]
