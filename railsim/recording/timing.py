"""Order and spacing of each topic's sample times, gathered while a log is read."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GAP_FACTOR = 2.0
"""A step longer than this times a topic's typical step is reported as a gap."""


@dataclass
class TopicTiming:
    """What :class:`Timing` keeps of one topic (times in integer ns)."""

    samples: int
    prev_ns: int  # the last sample read
    min_ns: int
    max_ns: int
    duplicated: int = 0
    decreasing: int = 0
    first_bad_ns: int | None = None
    max_step_ns: int = 0
    max_step_at_ns: int = 0


class Timing:
    """Order and spacing of each topic's sample times, fed batch by batch in read order."""

    def __init__(self) -> None:
        self.topics: dict[str, TopicTiming] = {}

    def add(self, topic: str, t: np.ndarray) -> None:
        if t.size == 0:
            return
        state = self.topics.get(topic)
        if state is None:
            first = int(t[0])
            state = self.topics[topic] = TopicTiming(0, first, first, first)
            times = t
        else:  # with the step from the previous batch
            times = np.concatenate((np.array([state.prev_ns], dtype=np.int64), t))
        state.samples += t.size
        if times.size > 1:
            d = np.diff(times)
            bad = d <= 0
            if bad.any():
                state.duplicated += int(np.count_nonzero(d == 0))
                state.decreasing += int(np.count_nonzero(d < 0))
                if state.first_bad_ns is None:
                    state.first_bad_ns = int(times[int(np.argmax(bad)) + 1])
            k = int(np.argmax(d))
            if d[k] > state.max_step_ns:
                state.max_step_ns, state.max_step_at_ns = int(d[k]), int(times[k])
        state.prev_ns = int(t[-1])
        state.min_ns = min(state.min_ns, int(t.min()))
        state.max_ns = max(state.max_ns, int(t.max()))

    def problems(self, path: str, t0_ns: int, *, gaps: bool) -> list[str]:
        """One line per topic whose times are not strictly increasing.

        With ``gaps``, also one line per (well-ordered) topic whose largest step is more than
        twice its typical step, ``(span - largest step) / (samples - 2)``: a sample is missing.
        """
        out = []
        for topic, s in self.topics.items():
            if s.duplicated or s.decreasing:
                kinds = [
                    f"{count} {what}"
                    for count, what in ((s.duplicated, "duplicated"), (s.decreasing, "decreasing"))
                    if count
                ]
                out.append(
                    f"{path}: {topic}: {' and '.join(kinds)} sample times, the first at t = "
                    f"{(s.first_bad_ns - t0_ns) / 1e9:.6f} s (times must be strictly increasing)"
                )
            elif gaps and s.samples >= 3:  # in disordered times, steps say little
                typical = (s.max_ns - s.min_ns - s.max_step_ns) / (s.samples - 2)
                if typical > 0 and s.max_step_ns > GAP_FACTOR * typical:
                    out.append(
                        f"{path}: {topic}: gap of {s.max_step_ns / 1e9:.6f} s after t = "
                        f"{(s.max_step_at_ns - t0_ns) / 1e9:.6f} s ({s.max_step_ns / typical:.1f} "
                        f"times the typical step of {typical / 1e6:.3f} ms)"
                    )
        return out


def clock_step_ns(t_ns: np.ndarray) -> float:
    """The step of a clock, ns: the slope of the least-squares line through its times against
    the sample index, ``t_k ≈ t_0 + k·step``.

    Unlike the median step, it is the mean rate over the whole record, whatever the spread
    of the single steps (jitter, quantised stamps) — and what "n samples in this time" means.
    For n ≥ 2 samples, with ``k̄ = (n − 1)/2``: ``step = Σ (k − k̄)(t_k − t_0) / Σ (k − k̄)²``.
    """
    n = t_ns.size
    if n < 2:
        raise ValueError(f"a clock needs at least 2 samples, got {n}")
    k = np.arange(n, dtype=np.float64) - (n - 1) / 2.0
    rel = (t_ns - t_ns[0]).astype(np.float64)  # exact below 2**53 ns (104 days)
    return float(k @ rel / (k @ k))


def sample_rate_hz(t_ns: np.ndarray) -> float:
    """The rate of a clock (:func:`clock_step_ns`), rounded to 1 mHz: integer-nanosecond times
    make it inexact in the last digits (a 300 Hz clock's step is 3,333,333.33 ns)."""
    return round(1e9 / clock_step_ns(t_ns), 3)


def step_deviation(t_ns: np.ndarray) -> float:
    """The largest distance of a step from the clock's step (:func:`clock_step_ns`), as a
    fraction of it (0 for an even clock; 0.2 for 300 Hz stamped to whole milliseconds)."""
    step = clock_step_ns(t_ns)
    return float(np.max(np.abs(np.diff(t_ns) - step)) / step) if step > 0 else float("inf")
