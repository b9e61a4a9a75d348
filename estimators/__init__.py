"""The paper's continuous-time estimators of the wheel-rail contact parameters.

* :mod:`estimators.lif` — the linear integral filter operators (Eq. 7) and their streaming form.
* :mod:`estimators.paper_lif` — the regression of one wheelset (Eq. 9, 10), its scaling, the
  mapping θ → (f11, f22, λ) and :class:`LifEstimator`.
* :mod:`estimators.algorithms` — LSE, LAE and LAE+VFF (Table 1) as pure update functions.
* :mod:`estimators.base` — the :class:`Estimator` and :class:`BlockEstimator` protocols,
  :class:`WheelsetSample`, :class:`ContactEstimate`, :class:`ContactEstimates`.
* :mod:`estimators.structured` — the equations of motion of the wheelset with its measured
  states, LIF-filtered, linear in f11, f11·λ, f22 (``structured-*``; ``docs/structured.md``).
* :mod:`estimators.ekf` — a joint state–parameter extended Kalman filter (``ekf``).
* :mod:`estimators.registry` — estimators by name (``lse``, ``lae``, ``lae-vff``,
  ``structured-lse``, ``structured-lae``, ``structured-vff``, ``structured-vff-fast``,
  ``ekf``, variants).
* :mod:`estimators.calibration` — ε_min from a run with known parameters.

See ``docs/estimators.md``.
"""

from estimators.base import (
    BlockEstimator,
    ContactEstimate,
    ContactEstimates,
    Estimator,
    WheelsetSample,
)
from estimators.paper_lif import LifEstimator, LifEstimatorSettings, RegressionSettings
from estimators.registry import available, create, register

__all__ = [
    "BlockEstimator",
    "ContactEstimate",
    "ContactEstimates",
    "Estimator",
    "LifEstimator",
    "LifEstimatorSettings",
    "RegressionSettings",
    "WheelsetSample",
    "available",
    "create",
    "register",
]
