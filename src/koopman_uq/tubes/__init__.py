"""Uncertainty sets around a multi-step prediction ("tubes"), one module per method.

`base` holds the interface (`AbstractTubeMethod`, `TubeRadius`) and the registry `TUBE_METHODS`;
`paper` the paper's box tube and mRPI set, `hull` the convex hull of the residuals, `reach` the
data-driven reachability tube of the true state, `conformal` the calibrated split-conformal tubes.
"""

from koopman_uq.tubes.base import (
    CALIBRATED,
    ESTIMATE,
    SOUND,
    TUBE_METHODS,
    AbstractTubeMethod,
    TubeRadius,
    tube_method_class,
)

__all__ = ["CALIBRATED", "ESTIMATE", "SOUND", "TUBE_METHODS", "AbstractTubeMethod", "TubeRadius",
           "tube_method_class"]
