"""Linear integral filter (LIF): discrete operators for multiple window integrals (Eq. 7).

The continuous-time model ``A(p) y = B(p) u`` (Eq. 4, ``p = d/dt``) is turned into an algebraic
regression by applying the n-fold *window* integral ``Γⁿ`` over ``[t − l_f T, t)`` to both sides
(Eq. 6). Because ``Γ x⁽ⁱ⁾`` needs no derivative once ``i`` windows are used up,

``Γⁿ x⁽ⁱ⁾(t) = (1 − q^(−l_f))ⁱ Γ^(n−i) x(t)``,

and the remaining ``k = n − i`` window integrals of the *sampled* signal are evaluated with the
normal (spline) integration of Kowalczuk & Kozłowski. Two signal classes are covered:

* a smooth signal, interpolated between samples by a spline of order ``a`` (``a = 1``:
  piecewise linear, the trapezoidal rule) — :func:`lif_taps`, Eq. 7 with the corrected
  normalisation (docs/assumptions.md correction 7)::

      J_i^n(q⁻¹) = a! T^k / (a + k)! · D_lf(q⁻¹)^k · N_(a+k)(q⁻¹) · N_b(q⁻¹) · (1 − q^(−l_f))^i

* a zero-order-hold signal, held at ``x_j`` over ``[jT, (j + 1)T)`` (the torque the controller
  computes at sample j) — :func:`lif_taps_zoh`, exact for every piecewise-constant sequence::

      J_i^n(q⁻¹) = T^k / k! · q⁻¹ N_k(q⁻¹) · D_lf(q⁻¹)^k · N_b(q⁻¹) · (1 − q^(−l_f))^i,  k ≥ 1
      J_n^n(q⁻¹) = N_b(q⁻¹) · (1 − q^(−l_f))^n

with ``D_lf(q⁻¹) = 1 + q⁻¹ + … + q^(−(l_f − 1))`` and ``N_m`` the Euler–Frobenius ("normal")
polynomials, whose coefficients are the Eulerian numbers (:func:`euler_frobenius`).

``N_b`` is the normaliser of the *other* signal of the regression: the exact spline operator
of a signal of order ``a`` is ``a! T^k/(a+k)! D^k N_(a+k) / N_a``; multiplying the operators of
both signals by ``N_a N_b`` makes them FIR. For ``a = b = 1`` (the paper's choice) and for a
ZOH signal next to an ``a = 1`` signal every normaliser is 1.

Taps are coefficients in ascending powers of ``q⁻¹``: ``out(k) = Σ_j taps[j] x(k − j)``.

Tap counts
----------
Smooth, ``a = b = 1``: ``p = n l_f + 1`` (6, 16, 31 for ``n = 5``, ``l_f = 1, 3, 6``, as in
the paper); in general ``n l_f + a + b − 1`` (for ``a ≥ 1``).
ZOH: also ``n l_f + 1`` array entries for ``b ≤ 1``, but the first one is zero for ``i < n``
(the one-sample delay): the operator reads ``x(k − 1) … x(k − n l_f)``, ``n l_f`` samples.

Streaming
---------
A :class:`LifBank` holds the taps of all ``n + 1`` operators ``[J_n … J_0]`` of one signal.
:func:`lif_step` maps one sample and a delay-line state to the ``n + 1`` outputs and the new
state, like ``scipy.signal.lfilter`` with ``zi``/``zf``; :func:`lif_filter` does a whole block
at once and gives the same outputs whatever the chunking.

References
----------
Z. Kowalczuk, J. Kozłowski, "Integrated squared error and integrated absolute error in
recursive identification of continuous-time plants", UKACC Control 1998, pp. 693–698.
Selamat, Yusof & Goodall, Jurnal Teknologi, Eq. 6–8 (``paper/``, docs/assumptions.md correction 7).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def _check_int(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_period(T: float) -> float:
    if not (isinstance(T, int | float | np.floating) and math.isfinite(T) and T > 0):
        raise ValueError(f"sample period T must be a positive finite number, got {T!r}")
    return float(T)


def euler_frobenius(m: int) -> np.ndarray:
    """Coefficients of the Euler–Frobenius polynomial ``N_m(q⁻¹)`` (ascending powers of q⁻¹).

    Parameters
    ----------
    m : order, ``m >= 0``.

    Returns
    -------
    (max(m, 1),) float array of Eulerian numbers: N0 = N1 = [1], N2 = [1, 1], N3 = [1, 4, 1],
    N4 = [1, 11, 11, 1], N5 = [1, 26, 66, 26, 1], N6 = [1, 57, 302, 302, 57, 1].

    Notes
    -----
    The paper's recurrence: ``w_(m,1) = w_(m,m) = 1``,
    ``w_(m,j) = (m + 1 − j) w_(m−1,j−1) + j w_(m−1,j)``. Generating function:
    ``Σ_(j≥0) j^m z^(−j) = z⁻¹ N_m(z⁻¹) / (1 − z⁻¹)^(m+1)`` for ``m >= 1``, and the
    coefficients of ``N_m`` add up to ``m!``.
    """
    m = _check_int("m", m, 0)
    w = [1]
    for order in range(2, m + 1):
        prev = w
        w = [1] * order
        for j in range(2, order):  # 1-based j as in the paper
            w[j - 1] = (order + 1 - j) * prev[j - 2] + j * prev[j - 1]
    return np.asarray(w, dtype=float)


def _window_sum(lf: int) -> np.ndarray:
    """``D_lf(q⁻¹) = 1 + q⁻¹ + … + q^(−(l_f − 1))``."""
    return np.ones(lf)


def _window_difference(lf: int) -> np.ndarray:
    """``1 − q^(−l_f)``."""
    d = np.zeros(lf + 1)
    d[0], d[lf] = 1.0, -1.0
    return d


def _power(poly: np.ndarray, k: int) -> np.ndarray:
    out = np.ones(1)
    for _ in range(k):
        out = np.convolve(out, poly)
    return out


def _check_orders(i: int, n: int, lf: int) -> tuple[int, int, int]:
    n = _check_int("n", n, 0)
    i = _check_int("i", i, 0)
    if i > n:
        raise ValueError(f"i must be in 0..n={n}, got {i!r}")
    return i, n, _check_int("lf", lf, 1)


def lif_taps(i: int, n: int, lf: int, T: float, a: int = 1, b: int = 1) -> np.ndarray:
    """FIR taps of ``J_i^n(q⁻¹)`` for a smooth signal (Eq. 7, corrected).

    Parameters
    ----------
    i : derivative order of the regressor, ``0 <= i <= n``.
    n : number of window integrations (the model order).
    lf : window length factor l_f: each window is ``l_f T`` long.
    T : sample period in s.
    a : spline interpolation order of this signal (1: piecewise linear).
    b : interpolation order of the other signal of the regression; enters as the common
        factor ``N_b`` (1 for ``b <= 1``).

    Returns
    -------
    taps : (L,) coefficients of ascending powers of q⁻¹, ``L = n l_f + a + b − 1`` for
        ``a, b >= 1``; ``L = n l_f + 1`` for the paper's ``a = b = 1``.

    Notes
    -----
    Eq. 7 (docs/assumptions.md correction 7), with ``k = n − i``::

        J_i^n = a! T^k / (a + k)! · D_lf^k · N_(a+k) · N_b · (1 − q^(−l_f))^i

    For a polynomial of degree ``<= a`` sampled at ``t = jT``,
    ``J_i^n x(jT) = N_a N_b [Γⁿ x⁽ⁱ⁾](jT)`` exactly (with ``a = b = 1``: ``Γⁿ x⁽ⁱ⁾`` itself);
    for a smooth signal the relative error is ``O(T^(a+1))``-ish (measured in the tests).
    """
    i, n, lf = _check_orders(i, n, lf)
    T = _check_period(T)
    a = _check_int("a", a, 0)
    b = _check_int("b", b, 0)
    k = n - i
    # Eq. 7: a! T^(n−i) / (a+n−i)!
    gain = math.factorial(a) * T**k / math.factorial(a + k)
    # Eq. 7: D_lf^(n−i) · N_(a+n−i) · N_b · (1 − q^(−lf))^i
    taps = _power(_window_sum(lf), k)
    taps = np.convolve(taps, euler_frobenius(a + k))
    taps = np.convolve(taps, euler_frobenius(b))
    taps = np.convolve(taps, _power(_window_difference(lf), i))
    return gain * taps


def lif_taps_zoh(i: int, n: int, lf: int, T: float, b: int = 1) -> np.ndarray:
    """FIR taps of ``J_i^n(q⁻¹)`` for a zero-order-hold signal (exact window integrals).

    Parameters
    ----------
    i, n, lf, T : as in :func:`lif_taps`.
    b : interpolation order of the other signal of the regression (common factor ``N_b``).

    Returns
    -------
    taps : (n l_f + 1 + max(b − 1, 0),) coefficients of ascending powers of q⁻¹; for
        ``i < n`` the first tap is 0 (the signal at sample k is held over ``[kT, (k+1)T)``
        and does not enter a window that ends at ``kT``).

    Notes
    -----
    A held signal is ``x(t) = Σ_j x_j h(t/T − j)`` with ``h`` the indicator of ``[0, 1)``,
    ``L{h} = (1 − e^(−sT))/s``. Its k-fold integral ``p^(−k) x`` sampled at ``t = jT`` has the
    z-transform ``(1 − z⁻¹) T^k Σ_j (j^k / k!) z^(−j) X(z)``
    ``= T^k z⁻¹ N_k(z⁻¹) / (k! (1 − z⁻¹)^k) X(z)``
    (generating function of the Eulerian numbers). With ``Γ = (1 − q^(−l_f)) p⁻¹`` and
    ``(1 − q^(−l_f)) / (1 − q⁻¹) = D_lf``, for ``k = n − i >= 1``::

        J_i^n = T^k q⁻¹ N_k(q⁻¹) / k! · D_lf^k · N_b · (1 − q^(−l_f))^i

    and for ``i = n`` the point values ``(1 − q^(−l_f))^n x`` (right-continuous ``x(jT) = x_j``).
    """
    i, n, lf = _check_orders(i, n, lf)
    T = _check_period(T)
    b = _check_int("b", b, 0)
    k = n - i
    taps = np.ones(1)
    if k >= 1:
        # T^k q⁻¹ N_k(q⁻¹) / k! · D_lf^k
        taps = np.concatenate(([0.0], euler_frobenius(k))) * (T**k / math.factorial(k))
        taps = np.convolve(taps, _power(_window_sum(lf), k))
    taps = np.convolve(taps, euler_frobenius(b))
    # · (1 − q^(−lf))^i
    return np.convolve(taps, _power(_window_difference(lf), i))


def lif_bank_taps(
    n: int, lf: int, T: float, a: int = 1, b: int = 1, hold: bool = False
) -> np.ndarray:
    """Taps of ``[J_n^n … J_0^n]`` stacked, zero-padded to a common length.

    Parameters
    ----------
    n, lf, T, a, b : as in :func:`lif_taps`.
    hold : True for a zero-order-hold signal (:func:`lif_taps_zoh`; ``a`` is not used).

    Returns
    -------
    (n + 1, L) array; row r holds ``J_(n−r)^n``.
    """
    if hold:
        rows = [lif_taps_zoh(i, n, lf, T, b=b) for i in range(n, -1, -1)]
    else:
        rows = [lif_taps(i, n, lf, T, a=a, b=b) for i in range(n, -1, -1)]
    length = max(len(r) for r in rows)
    out = np.zeros((n + 1, length))
    for r, row in enumerate(rows):
        out[r, : len(row)] = row
    return out


def _check_taps(taps: np.ndarray) -> np.ndarray:
    taps = np.asarray(taps, dtype=float)
    if taps.ndim != 2 or taps.shape[1] < 1:
        raise ValueError(f"taps must be a 2-D (outputs, length) array, got shape {taps.shape}")
    return taps


def _check_state(state: np.ndarray, taps: np.ndarray) -> np.ndarray:
    state = np.asarray(state, dtype=float)
    if state.shape != (taps.shape[1] - 1,):
        raise ValueError(
            f"state must have shape ({taps.shape[1] - 1},) for taps of length {taps.shape[1]}, "
            f"got {state.shape}"
        )
    return state


def lif_step(state: np.ndarray, x: float, taps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One sample through a bank of FIR operators.

    Parameters
    ----------
    state : (L − 1,) delay line, most recent past sample first: ``[x(k−1), …, x(k−L+1)]``.
    x : the sample x(k).
    taps : (n_out, L) operator taps (e.g. :func:`lif_bank_taps`).

    Returns
    -------
    state : (L − 1,) new delay line (a new array; the input is not modified).
    outputs : (n_out,) ``Σ_j taps[:, j] x(k − j)``.
    """
    taps = _check_taps(taps)
    state = _check_state(state, taps)
    window = np.concatenate(([float(x)], state))
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite samples propagate as NaN
        outputs = taps @ window
    return window[:-1].copy(), outputs


def lif_filter(
    x: np.ndarray, taps: np.ndarray, state: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """A block of samples through a bank of FIR operators (batch form of :func:`lif_step`).

    Parameters
    ----------
    x : (N,) samples.
    taps : (n_out, L) operator taps.
    state : (L − 1,) delay line before ``x[0]`` (most recent first); zeros if None, like
        ``scipy.signal.lfilter`` without ``zi``.

    Returns
    -------
    outputs : (N, n_out).
    state : (L − 1,) delay line after ``x[-1]``: pass it to the next call to continue.
    """
    taps = _check_taps(taps)
    length = taps.shape[1]
    state = np.zeros(length - 1) if state is None else _check_state(state, taps)
    x = np.asarray(x, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"x must be 1-D, got shape {x.shape}")
    # oldest first: [x(−L+1) … x(−1), x(0) … x(N−1)]
    extended = np.concatenate((state[::-1], x))
    # row k of the window view is [x(k−L+1) … x(k)]; reversed: [x(k) … x(k−L+1)]
    windows = np.lib.stride_tricks.sliding_window_view(extended, length)[:, ::-1]
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite samples propagate as NaN
        outputs = windows @ taps.T
    new_state = extended[::-1][: length - 1].copy()
    return outputs, new_state


@dataclass(frozen=True)
class LifBank:
    """All n + 1 operators ``[J_n^n … J_0^n]`` of one signal, with streaming and batch forms.

    Attributes
    ----------
    taps : (n + 1, L) array from :func:`lif_bank_taps`.
    """

    taps: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "taps", _check_taps(self.taps).copy())
        self.taps.setflags(write=False)

    @classmethod
    def smooth(cls, n: int, lf: int, T: float, a: int = 1, b: int = 1) -> LifBank:
        """Operators of Eq. 7 for a smooth signal of interpolation order ``a``."""
        return cls(lif_bank_taps(n, lf, T, a=a, b=b))

    @classmethod
    def held(cls, n: int, lf: int, T: float, b: int = 1) -> LifBank:
        """Exact operators for a zero-order-hold signal."""
        return cls(lif_bank_taps(n, lf, T, b=b, hold=True))

    @property
    def length(self) -> int:
        """Number of taps L (the delay line holds L − 1 past samples)."""
        return self.taps.shape[1]

    def initial_state(self) -> np.ndarray:
        """An empty (all-zero) delay line."""
        return np.zeros(self.length - 1)

    def step(self, state: np.ndarray, x: float) -> tuple[np.ndarray, np.ndarray]:
        """:func:`lif_step` with these taps."""
        return lif_step(state, x, self.taps)

    def filter(
        self, x: np.ndarray, state: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """:func:`lif_filter` with these taps."""
        return lif_filter(x, self.taps, state)
