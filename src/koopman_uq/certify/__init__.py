"""Certification: residual sets, invariant sets, finite-horizon tubes, set D, coverage, certificates.

The tube methods (uncertainty-set constructions) are registered in `koopman_uq.certify.base.TUBE_METHODS`.
"""

from koopman_uq.certify.certificate import Certificate, certify, load_certificate, prediction_radii
from koopman_uq.certify.coverage import CoverageReport, check_coverage
from koopman_uq.certify.invariant import InvariantSet, outer_mrpi
from koopman_uq.certify.residuals import ResidualSet, residual_set
from koopman_uq.certify.setd import reconstruction_error
from koopman_uq.certify.tubes import FiniteHorizonTube, finite_horizon_box

__all__ = ["Certificate", "CoverageReport", "FiniteHorizonTube", "InvariantSet", "ResidualSet",
           "check_coverage", "certify", "finite_horizon_box", "load_certificate", "outer_mrpi",
           "prediction_radii", "reconstruction_error", "residual_set"]
