"""Calibration of the LAE thresholds: the paper's procedure (docs/assumptions.md correction 9).

ε_min (and κ) are absolute thresholds on the equation error, so their meaning depends on the
scaling of the regression. The paper sets ε_min to the mean a-priori error of a run whose
parameters are known and fixed: run the regression with θ held at the true θ and average
``|ε_k| = |ỹ_k − φ̃_kᵀ θ̃_true|``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from estimators.paper_lif import (
    RegressionSettings,
    regression,
    scale_theta,
    theta_from_contact,
    warmup_samples,
)
from railsim.params import ContactParams, VehicleParams


def a_priori_errors(
    yaw_rate: np.ndarray,
    torque: np.ndarray,
    contact: ContactParams,
    vehicle: VehicleParams,
    sample_rate_hz: float,
    lf: int = 3,
    **regression_options: Any,
) -> np.ndarray:
    """Scaled a-priori errors ``ε_k = ỹ_k − φ̃_kᵀ θ̃_true`` after the LIF warm-up.

    Parameters
    ----------
    yaw_rate : (N,) measured yaw rate ψ̇ in rad/s at t = kT.
    torque : (N,) torque in N m, held over [kT, (k+1)T).
    contact : the true (fixed) contact parameters of the run.
    vehicle : known vehicle parameters.
    sample_rate_hz : fs.
    lf : LIF window length factor.
    **regression_options : further :class:`~estimators.paper_lif.RegressionSettings` fields
        (``torque_operator``, ``yaw_rate_scale_rad_s``, …), to match the estimator.

    Returns
    -------
    (N − warm-up,) errors in units of the regression scale s_y; NaN where a window holds a
    non-finite sample.
    """
    settings = RegressionSettings(
        vehicle=vehicle, sample_rate_hz=sample_rate_hz, lf=lf, **regression_options
    )
    y, phi = regression(yaw_rate, torque, settings)
    start = warmup_samples(settings)
    theta = scale_theta(theta_from_contact(contact, vehicle), settings)
    return y[start:] - phi[start:] @ theta


def calibrate_eps_min(
    yaw_rate: np.ndarray,
    torque: np.ndarray,
    contact: ContactParams,
    vehicle: VehicleParams,
    sample_rate_hz: float,
    lf: int = 3,
    **regression_options: Any,
) -> float:
    """ε_min = mean ``|ε_k|`` with θ fixed at the true θ (the paper's procedure).

    Parameters are those of :func:`a_priori_errors`; non-finite errors are left out.

    Raises
    ------
    ValueError : no finite error after the warm-up (record too short or all non-finite).
    """
    errors = a_priori_errors(
        yaw_rate, torque, contact, vehicle, sample_rate_hz, lf, **regression_options
    )
    finite = errors[np.isfinite(errors)]
    if finite.size == 0:
        raise ValueError(
            f"no finite a-priori error: {np.size(yaw_rate)} samples, of which the LIF warm-up "
            "takes the first n l_f"
        )
    return float(np.mean(np.abs(finite)))
