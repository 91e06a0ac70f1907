"""Certification: the residual set W, the invariant set, the finite-horizon lifted tube, coverage
checks and the certificate that fits and stores every tube method of `koopman_uq.tubes`.
"""

from koopman_uq.certify.certificate import Certificate, certify, load_certificate, prediction_radii
from koopman_uq.certify.coverage import CoverageReport, check_coverage
from koopman_uq.certify.finite_horizon import FiniteHorizonTube, finite_horizon_box
from koopman_uq.certify.invariant import InvariantSet, outer_mrpi
from koopman_uq.certify.residuals import ResidualSet, residual_set

__all__ = ["Certificate", "CoverageReport", "FiniteHorizonTube", "InvariantSet", "ResidualSet",
           "check_coverage", "certify", "finite_horizon_box", "load_certificate", "outer_mrpi",
           "prediction_radii", "residual_set"]
