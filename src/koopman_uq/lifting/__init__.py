"""Lifting functions (EDMD's dictionary)."""

from koopman_uq.lifting.rbf import KERNELS, RBFLift, thin_plate

__all__ = ["KERNELS", "RBFLift", "thin_plate"]
