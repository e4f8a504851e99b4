"""Registration of two scans: ICP, GICP, NDT, RANSAC/FPFH, FGR, FilterReg and "auto".

See :func:`processing.registration.api.register`, the one entry point.
"""

from processing.registration.accuracy import (
    AccuracyReport,
    alignment_rmse,
    registration_accuracy,
    rotation_error_deg,
    translation_error,
)
from processing.registration.api import (
    FILTERREG_VARIANTS,
    FINE_METHODS,
    GLOBAL_METHODS,
    METHODS,
    RegistrationFailed,
    RegistrationParams,
    RegistrationResult,
    apply_transform,
    check_transform,
    evaluate_registration,
    read_transform,
    register,
    suggest_scale,
    transform_from_euler,
    transform_points,
    write_transform,
)

__all__ = [
    "FILTERREG_VARIANTS",
    "FINE_METHODS",
    "GLOBAL_METHODS",
    "METHODS",
    "AccuracyReport",
    "RegistrationFailed",
    "RegistrationParams",
    "RegistrationResult",
    "alignment_rmse",
    "apply_transform",
    "check_transform",
    "evaluate_registration",
    "read_transform",
    "register",
    "registration_accuracy",
    "rotation_error_deg",
    "suggest_scale",
    "transform_from_euler",
    "transform_points",
    "translation_error",
    "write_transform",
]
