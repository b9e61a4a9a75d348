"""What every wheelset estimator takes, gives and implements.

A sample goes in (:class:`WheelsetSample`), an estimate comes out (:class:`ContactEstimate`),
and the estimator satisfies :class:`Estimator`: settings given at construction and never
changed, learned state kept apart (``get_state``/``set_state`` for checkpoints), no history.
An estimator that reads only (ψ̇, u) may also take a block of samples in one call
(:class:`BlockEstimator`, ``update_many``). One that reads more channels may take a block of
all of them in one call (:class:`SampleBlockEstimator`: :class:`WheelsetBlock` in,
:class:`BlockOutput` out). Both are protocols, checked with ``isinstance``; a variant with
only :class:`Estimator` runs everywhere, sample by sample.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np


class WheelsetSample(NamedTuple):
    """One sample of one wheelset, taken at ``t_s``.

    Attributes
    ----------
    t_s : sample time in s.
    yaw_rate_rad_s : measured yaw rate ψ̇.
    torque_N_m : yaw torque u computed at this sample and held until the next one.
    lateral_displacement_m : y − y_t, if measured (NaN otherwise; unused by the LIF estimators).
    lateral_velocity_m_s : ẏ, if measured (NaN otherwise).
    yaw_angle_rad : ψ, if measured (NaN otherwise).
    body_lateral_velocity_m_s : ẏ_B of the vehicle body (Model 2), if measured (NaN otherwise).
    body_lateral_displacement_m : y_B − (y_tF + y_tR)/2 of the body, if measured (NaN otherwise).
    body_yaw_rate_rad_s : ψ̇_B of the body, if measured (NaN otherwise).
    body_yaw_angle_rad : ψ_B of the body, if measured (NaN otherwise).
    curvature_1_m : 1/R of the track at this wheelset, if known (from the track's geometry;
        NaN otherwise: an estimator that uses it then takes straight track).
    cant_rad : θc of the track at this wheelset, if known (NaN otherwise).
    axle_position_m : x_a, how far this wheelset's axle is ahead of the body centre: +l_B for
        the front and −l_B for the rear wheelset of Model 2; NaN for a wheelset on springs to
        ground (Model 1). The body's lateral velocity at the axle is ``ẏ_B + x_a ψ̇_B``.
    """

    t_s: float
    yaw_rate_rad_s: float
    torque_N_m: float
    lateral_displacement_m: float = math.nan
    lateral_velocity_m_s: float = math.nan
    yaw_angle_rad: float = math.nan
    body_lateral_velocity_m_s: float = math.nan
    body_lateral_displacement_m: float = math.nan
    body_yaw_rate_rad_s: float = math.nan
    body_yaw_angle_rad: float = math.nan
    curvature_1_m: float = math.nan
    cant_rad: float = math.nan
    axle_position_m: float = math.nan


class ContactEstimate(NamedTuple):
    """Estimated contact parameters of one wheelset.

    Attributes
    ----------
    f11_hat_N, f22_hat_N : longitudinal and lateral creep coefficients.
    f_wheel_hat_N : the paper's single creep coefficient (f11 = f22 = f_wheel).
    conicity_hat : λ.
    valid : False while the estimator has not warmed up or when the numbers are not
        physical (non-finite or non-positive); the numbers are then for diagnosis only.
    """

    f11_hat_N: float
    f22_hat_N: float
    f_wheel_hat_N: float
    conicity_hat: float
    valid: bool


#: The standard errors an estimator may give (:attr:`BlockOutput.standard_errors`), in order:
#: of f̂11 (N), f̂22 (N) and λ̂; also the replay table's column names.
STANDARD_ERROR_FIELDS = ("f11_se_N", "f22_se_N", "conicity_se")
#: The z of a 95 % interval of a Gaussian error, ``θ̂ ± Z95 se``.
Z95 = 1.959963984540054


class KernelBackedState:
    """The learned state of an estimator with a compiled block path, kept in the reference's
    form, the kernel's arrays, or both, each made from the other when asked for.

    Subclasses give :meth:`_to_python` and :meth:`_to_kernel`; ``self._state`` is the
    reference's form (setting it drops the kernel's), :meth:`_kernel_state` the kernel's
    (which the next kernel call changes in place, so the reference's form is dropped).
    """

    _python: Any = None
    _kernel: Any = None

    def _to_python(self, kernel: Any) -> Any:
        raise NotImplementedError

    def _to_kernel(self, python: Any) -> Any:
        raise NotImplementedError

    @property
    def _state(self) -> Any:
        if self._python is None:
            self._python = self._to_python(self._kernel)
        return self._python

    @_state.setter
    def _state(self, state: Any) -> None:
        self._python, self._kernel = state, None

    def _kernel_state(self) -> Any:
        if self._kernel is None:
            self._kernel = self._to_kernel(self._python)
        self._python = None
        return self._kernel


class ContactEstimates(NamedTuple):
    """Estimates for a block of samples (:meth:`BlockEstimator.update_many`), arrays of (N,):
    the fields of :class:`ContactEstimate` after each sample."""

    f11_hat_N: np.ndarray
    f22_hat_N: np.ndarray
    f_wheel_hat_N: np.ndarray
    conicity_hat: np.ndarray
    valid: np.ndarray


@runtime_checkable
class Estimator(Protocol):
    """The protocol every wheelset estimator (built-in or user variant) satisfies."""

    def update(self, sample: WheelsetSample) -> ContactEstimate:
        """Take one sample and return the current estimate."""
        ...

    @property
    def estimate(self) -> ContactEstimate:
        """The current estimate (before any sample: the initial guess, ``valid=False``)."""
        ...

    def reset(self) -> None:
        """Forget everything learned: back to the state right after construction."""
        ...

    def get_state(self) -> dict[str, Any]:
        """A copy of the learned state (numpy arrays and ints), for checkpoints."""
        ...

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a state returned by :meth:`get_state` (of an estimator with equal settings)."""
        ...


@runtime_checkable
class BlockEstimator(Estimator, Protocol):
    """An :class:`Estimator` that reads only (ψ̇, u) and also takes a block of them at once.

    ``update_many(ψ̇, u)`` gives the estimate after each sample: the same numbers as
    :meth:`~Estimator.update` called sample by sample, and the estimator's state afterwards is
    the same too, so blocks can follow one another and single samples.
    """

    def update_many(self, yaw_rate_rad_s: np.ndarray, torque_N_m: np.ndarray) -> ContactEstimates:
        """Take (N,) evenly spaced samples of ψ̇ (rad/s) and u (N m); the estimate after each."""
        ...


@runtime_checkable
class SnapshotBlockEstimator(BlockEstimator, Protocol):
    """A :class:`BlockEstimator` that also hands out its covariance at given samples of a
    block (the identifiability at each re-design, without a call per re-design)."""

    def update_block(
        self, yaw_rate_rad_s: np.ndarray, torque_N_m: np.ndarray, snapshot_every: int = 0
    ) -> tuple[ContactEstimates, np.ndarray]:
        """:meth:`~BlockEstimator.update_many`, and P (M, n, n) after every sample whose
        1-based index since :meth:`~Estimator.reset` is a multiple of ``snapshot_every``
        (M = 0 when it is 0); the identifiability is that of
        :func:`estimators.paper_lif.information_diagnostics` of each P."""
        ...


class WheelsetBlock(NamedTuple):
    """A block of evenly spaced samples of one wheelset: the fields of :class:`WheelsetSample`
    as (N,) arrays (None: not measured, read as NaN), the axle position as one number.

    Build it with :meth:`of`, which checks the lengths and fills the missing columns.
    """

    t_s: np.ndarray
    yaw_rate_rad_s: np.ndarray
    torque_N_m: np.ndarray
    lateral_displacement_m: np.ndarray | None = None
    lateral_velocity_m_s: np.ndarray | None = None
    yaw_angle_rad: np.ndarray | None = None
    body_lateral_velocity_m_s: np.ndarray | None = None
    body_lateral_displacement_m: np.ndarray | None = None
    body_yaw_rate_rad_s: np.ndarray | None = None
    body_yaw_angle_rad: np.ndarray | None = None
    curvature_1_m: np.ndarray | None = None
    cant_rad: np.ndarray | None = None
    axle_position_m: float = math.nan

    @classmethod
    def of(cls, **columns: Any) -> WheelsetBlock:
        """A block from (N,) columns named as the fields (``t_s`` optional: 0, 1, … samples);
        every column a float64 array of the length of ``yaw_rate_rad_s``.

        Raises
        ------
        ValueError : an unknown field name or a column of another length.
        """
        unknown = set(columns) - set(cls._fields)
        if unknown:
            raise ValueError(f"WheelsetBlock has no field(s) {sorted(unknown)}")
        n = np.asarray(columns["yaw_rate_rad_s"]).reshape(-1).size
        values: dict[str, Any] = {}
        for name in cls._fields[:-1]:
            value = columns.get(name)
            if value is None:
                value = np.arange(n, dtype=float) if name == "t_s" else np.full(n, np.nan)
            value = np.ascontiguousarray(value, dtype=float).reshape(-1)
            if value.size != n:
                raise ValueError(f"WheelsetBlock.{name} has {value.size} samples, not {n}")
            values[name] = value
        return cls(**values, axle_position_m=float(columns.get("axle_position_m", math.nan)))

    @classmethod
    def of_sample(cls, sample: WheelsetSample) -> WheelsetBlock:
        """The block of one sample."""
        columns = {
            name: np.array([getattr(sample, name)], dtype=float) for name in cls._fields[:-1]
        }
        return cls(**columns, axle_position_m=float(sample.axle_position_m))

    @property
    def size(self) -> int:
        """Samples in the block, N."""
        return int(np.asarray(self.yaw_rate_rad_s).size)

    def column(self, name: str) -> np.ndarray:
        """The (N,) column ``name`` (NaN when not measured)."""
        value = getattr(self, name)
        if value is None:
            return np.full(self.size, np.nan)
        return np.asarray(value, dtype=float)

    def sample(self, k: int) -> WheelsetSample:
        """The :class:`WheelsetSample` at index ``k``."""
        return WheelsetSample(
            *(float(self.column(name)[k]) for name in WheelsetSample._fields[:-1]),
            axle_position_m=float(self.axle_position_m),
        )


class BlockOutput(NamedTuple):
    """What :meth:`SampleBlockEstimator.update_samples` returns.

    Attributes
    ----------
    estimates : the estimate after each sample.
    identifiability : (M, 2) ``(condition_number, min_information)`` of the estimator (as
        its ``diagnostics()``) after every sample whose 1-based index,
        counted from the first sample since :meth:`Estimator.reset`, is a multiple of
        ``snapshot_every``; M = 0 when ``snapshot_every`` is 0. NaN for an estimator without
        diagnostics.
    standard_errors : (N, 3) standard errors of (f̂11 in N, f̂22 in N, λ̂) after each sample,
        NaN where unknown; None for an estimator that gives none.
    """

    estimates: ContactEstimates
    identifiability: np.ndarray
    standard_errors: np.ndarray | None = None


@runtime_checkable
class DiagnosableEstimator(Protocol):
    """An estimator that says how identifiable its parameters are now."""

    def diagnostics(self) -> dict[str, float]:
        """At least ``condition_number`` and ``min_information`` of its information matrix."""
        ...


@runtime_checkable
class CovarianceEstimator(Protocol):
    """An estimator whose identifiability comes from one covariance, decomposed later (in
    batches) rather than at every re-design."""

    def information_covariance(self) -> np.ndarray:
        """A copy of the covariance P whose inverse is the information matrix."""
        ...


@runtime_checkable
class DeferredDiagnosticsEstimator(Protocol):
    """An estimator whose identifiability is taken as a cheap record now and decomposed later,
    many records in one batch (:meth:`estimators.lanes.EstimatorBank.decompose`)."""

    def diagnostics_record(self) -> Any:
        """A copy of what :meth:`DiagnosableEstimator.diagnostics` needs now."""
        ...

    def diagnostics_many(self, records: Sequence[Any]) -> np.ndarray:
        """(M, 2) ``(condition_number, min_information)`` of each record: the numbers
        ``diagnostics()`` gave when it was taken."""
        ...


@runtime_checkable
class ChannelCheckedEstimator(Protocol):
    """An estimator that needs more than ψ̇ and the torque, and names what it lacks."""

    def missing_channels(self) -> tuple[str, ...]:
        """The channels it needs that have been non-finite for longer than it can bridge
        (empty when it has what it needs)."""
        ...


@runtime_checkable
class SampleBlockEstimator(Estimator, Protocol):
    """An estimator that also takes a block of whole samples (every channel of
    :class:`WheelsetSample`) in one call, a compiled loop.

    The numbers are those of :meth:`Estimator.update` sample by sample, and the state
    afterwards is the same too; a block may be cut anywhere (the state carries over).
    """

    def update_samples(self, block: WheelsetBlock, snapshot_every: int = 0) -> BlockOutput:
        """Take ``block``; return the estimate after each sample, and the identifiability
        after every ``snapshot_every``-th sample (what a re-design every that many samples
        needs, without a call per re-design)."""
        ...
