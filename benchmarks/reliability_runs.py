"""Sensor faults and controller safety, measured (``docs/reliability.md``).

``python -m benchmarks.reliability_runs survival``: every fault scenario of :data:`SCENARIOS`
in closed loop with the oracle and the self-tuning LQR (``structured-vff-fast``,
``lae-vff``), Model 1 and Model 2, and whether the true plant stays bounded.

``python -m benchmarks.reliability_runs estimators``: the signals of each scenario (oracle
loop) through every estimator, and what the estimators did with them.

``python -m benchmarks.reliability_runs thresholds``: the longest dropout of each front channel
and the lowest torque limit each controller survives (bisection).

``python -m benchmarks.reliability_runs commanded-torque``: ``structured-vff-fast`` fed the
applied or the commanded torque of a saturated oracle run (the self-tuning LQR feeds its
estimators the command).

``python -m benchmarks.reliability_runs margins``: the open-loop hunting mode, the sampled
spectral radius of the LQR designs over the plausible range, and the memory of a re-design
record.

``python -m benchmarks.reliability_runs long``: a one-hour self-tuning run with the resident
memory (``VmRSS`` of ``/proc/self/status``) read every simulated minute.

``python -m benchmarks.reliability_runs user-data``: every slip of the hand, interrupt and bad
input of :mod:`benchmarks.user_data`, run as a fresh ``railsim`` process, and what each left.

Each prints a markdown table. Not part of ``make bench``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from railsim import faults as F  # noqa: E402
from railsim.controllers import make_controller  # noqa: E402
from railsim.params import RunSettings  # noqa: E402
from railsim.simulate import RunResult, simulate  # noqa: E402

#: A run is bounded when every sample is finite and, at every wheelset,
#: max |y − y_t| <= BOUND_Y_M and max |ψ| <= BOUND_PSI_RAD.
BOUND_Y_M = 0.010
BOUND_PSI_RAD = 0.010
CONTROLLERS = ("oracle", "structured-vff-fast", "lae-vff")
ESTIMATORS = ("lse", "lae", "lae-vff", "structured-vff-fast", "ekf")
DROPOUT_CHANNELS = (
    "front.yaw_rate",
    "front.lateral_displacement",
    "front.yaw_angle",
    "front.lateral_velocity",
)


def scenarios(model: int) -> dict[str, tuple[F.Fault, ...]]:
    """The fault scenarios, by name (spec strings as for ``railsim simulate --fault``)."""
    second = "rear" if model == 2 else "front"
    specs = {
        "none": [],
        "dropout ψ̇ 0.1 s": ["dropout:front.yaw_rate:start=10,end=10.1"],
        "dropout ψ̇ 0.5 s": ["dropout:front.yaw_rate:start=10,end=10.5"],
        "dropout ψ̇ 2 s": ["dropout:front.yaw_rate:start=10,end=12"],
        "dropout ψ̇ 20 s": ["dropout:front.yaw_rate:start=10,end=30"],
        "dropout all front channels 0.1 s": [
            f"dropout:{c}:start=10,end=10.1" for c in DROPOUT_CHANNELS
        ],
        "dropout all front channels 0.5 s": [
            f"dropout:{c}:start=10,end=10.5" for c in DROPOUT_CHANNELS
        ],
        "dropout y 0.1 s": ["dropout:front.lateral_displacement:start=10,end=10.1"],
        "spikes ψ̇ 5/s ±0.5 rad/s": ["spike:front.yaw_rate:rate=5,size=0.5"],
        "spikes y 5/s ±1 mm": ["spike:front.lateral_displacement:rate=5,size=1e-3"],
        "stuck y 20–25 s": ["stuck:front.lateral_displacement:start=20,end=25"],
        "stuck ψ̇ 20–25 s": ["stuck:front.yaw_rate:start=20,end=25"],
        "bias ψ +1 mrad from 30 s": [f"bias:{second}.yaw_angle:start=30,value=1e-3"],
        "bias y +2 mm from 30 s": ["bias:front.lateral_displacement:start=30,value=2e-3"],
        "saturation 3 kN m": ["saturation:torque:limit=3000"],
        "saturation 20 kN m": ["saturation:torque:limit=20000"],
    }
    if model == 2:
        specs["dropout body ψ̇ 0.1 s"] = ["dropout:body.yaw_rate:start=10,end=10.1"]
    return {name: tuple(F.parse_spec(s) for s in spec) for name, spec in specs.items()}


def spec_text(faults: Sequence[F.Fault]) -> str:
    return " ".join(f"`--fault {F.to_spec(f)}`" for f in faults) or "–"


def peaks(result: RunResult) -> tuple[float, float, float | None]:
    """max |y − y_t| (m) and max |ψ| (rad) over the wheelsets (inf if not finite), and the
    first time the bounds were exceeded (None if never)."""
    ys = np.column_stack([result.state(ws)[:, 1] for ws in result.settings.wheelsets])
    psis = np.column_stack([result.state(ws)[:, 3] for ws in result.settings.wheelsets])
    finite = np.isfinite(ys).all() and np.isfinite(psis).all()
    y = float(np.abs(ys).max()) if finite else math.inf
    psi = float(np.abs(psis).max()) if finite else math.inf
    with np.errstate(invalid="ignore"):
        out = ~((np.abs(ys) <= BOUND_Y_M).all(axis=1) & (np.abs(psis) <= BOUND_PSI_RAD).all(axis=1))
    first = float(result.t_s[np.argmax(out)]) if out.any() else None
    return y, psi, first


def estimator_state(est: Any) -> dict[str, Any]:
    """Finiteness of θ and P and the counters of an estimator of any built-in kind."""
    if hasattr(est, "theta_yaw"):  # structured
        arrays = (est.theta_yaw, est.theta_lateral, est.yaw_state.P, est.lateral_state.P)
        algs = (est.yaw_state, est.lateral_state)
        return {
            "finite": all(np.isfinite(a).all() for a in arrays),
            "skipped": sum(a.skipped for a in algs),
            "resets": sum(a.covariance_resets for a in algs),
            "clamps": sum(a.covariance_clamps for a in algs),
            "updates": sum(a.updates for a in algs),
        }
    if hasattr(est, "x"):  # ekf
        state = est.get_state()
        return {
            "finite": bool(np.isfinite(state["x"]).all() and np.isfinite(state["P"]).all()),
            "skipped": state["skipped"],
            "resets": None,
            "clamps": None,
            "updates": state["updates"],
            "gated": state["rejected"],
            "recovered": state["recoveries"],
        }
    return {
        "finite": bool(np.isfinite(est.theta).all() and np.isfinite(est.P).all()),
        "skipped": est.skipped,
        "resets": est.covariance_resets,
        "clamps": est.covariance_clamps,
        "updates": est.updates,
    }


def _mm(v: float) -> str:
    return "∞" if not math.isfinite(v) else (f"{v * 1e3:.3g}" if v < 1.0 else f"{v:.2g} m")


def survival(duration_s: float, seed: int, models: Sequence[int]) -> str:
    """Two tables: bounded or not per scenario and controller, and the counts of each run."""
    outcome: dict[tuple[str, int, str], str] = {}
    detail = [
        "| model | scenario | controller | samples changed by the fault | readings predicted | "
        "commands not applied | gains accepted | refused by the guard | estimate not valid | "
        "estimator end: θ, P finite / skipped / P resets |",
        "|---|---|---|---:|---:|---:|---:|---|---:|---|",
    ]
    specs: dict[str, list[str]] = {}
    for model in models:
        for name, fault_list in scenarios(model).items():
            text = spec_text(fault_list)
            if text not in specs.setdefault(name, []):
                specs[name].append(text)
            for controller_name in CONTROLLERS:
                settings = RunSettings(
                    model=model, duration_s=duration_s, seed=seed, faults=fault_list
                )
                controller = _controller(controller_name)
                result = simulate(settings, controller)
                y, psi, first = peaks(result)
                key = (name, model, controller_name)
                outcome[key] = (
                    f"yes {_mm(y)} / {_mm(psi)}"
                    if first is None
                    else f"**no** at {first:.2f} s, {_mm(y)} / {_mm(psi)}"
                )
                guard = controller.guard
                refused = ", ".join(f"{k} {v}" for k, v in sorted(guard.refusals.items())) or "0"
                if controller_name == "oracle":
                    accepted, not_ready, est_text = str(guard.accepted), "–", "–"
                else:
                    accepted = str(guard.accepted - 1)  # less the initial design
                    not_ready = str(controller.scheduler.not_ready)
                    states = [estimator_state(e) for e in controller.bank.estimators.values()]
                    est_text = " / ".join(
                        [
                            "yes" if all(s["finite"] for s in states) else "**no**",
                            "+".join(str(s["skipped"]) for s in states),
                            "+".join(str(s["resets"]) for s in states),
                        ]
                    )
                changed = "+".join(str(int(n)) for n in result.fault_samples) or "0"
                detail.append(
                    f"| {model} | {name} | {controller_name} | {changed} | "
                    f"{controller.predicted} | "
                    f"{int(result.held_commands.sum())} | {accepted} | {refused} | "
                    f"{not_ready} | {est_text} |"
                )
                print(detail[-1], outcome[key], file=sys.stderr, flush=True)
    columns = [(m, c) for m in models for c in CONTROLLERS]
    names = list(dict.fromkeys(k[0] for k in outcome))
    compact = [
        "| scenario | faults | "
        + " | ".join(f"Model {m}, {'S-T ' if c != 'oracle' else ''}{c}" for m, c in columns)
        + " |",
        "|---|---|" + "---|" * len(columns),
    ]
    for name in names:
        cells = [outcome.get((name, m, c), "–") for m, c in columns]
        faults_text = " (Model 1), ".join(specs[name]) + (
            " (Model 2)" if len(specs[name]) > 1 else ""
        )
        compact.append(f"| {name} | {faults_text} | " + " | ".join(cells) + " |")
    return "\n".join(compact) + "\n\n" + "\n".join(detail)


def estimators_table(duration_s: float, seed: int, models: Sequence[int]) -> str:
    from estimators import create
    from estimators.lanes import axle_positions, wheelset_sample
    from railsim.models import WHEELSET_OFFSET

    rows = [
        "| model | scenario | estimator | θ, P finite at every check | skipped | P resets | "
        "P clamps | EKF gated / recovered | updates | valid at the end | "
        "f error at the end % | λ error at the end % |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---|---:|---:|",
    ]
    for model in models:
        for name, fault_list in scenarios(model).items():
            settings = RunSettings(model=model, duration_s=duration_s, seed=seed, faults=fault_list)
            result = simulate(settings, make_controller("oracle"))
            axles = axle_positions(settings.wheelsets, settings.vehicle)
            for est_name in ESTIMATORS:
                t0 = time.perf_counter()
                ests = {
                    ws: create(est_name, vehicle=settings.vehicle, sample_rate_hz=300.0)
                    for ws in settings.wheelsets
                }
                finite_always, raised = True, ""
                try:
                    for k in range(settings.n_samples):
                        for i, ws in enumerate(settings.wheelsets):
                            sample = wheelset_sample(
                                float(result.t_s[k]),
                                result.z[k],
                                WHEELSET_OFFSET[ws],
                                float(result.u[k, i]),
                                axles[i],
                            )
                            ests[ws].update(sample)
                        if k % 30 == 29:
                            finite_always &= all(
                                estimator_state(e)["finite"] for e in ests.values()
                            )
                except Exception as exc:  # noqa: BLE001 - what the estimator raised is the finding
                    raised = f" (**raised {type(exc).__name__}: {exc}** at t = {k / 300:.2f} s)"
                states = [estimator_state(e) for e in ests.values()]
                finite_always &= all(s["finite"] for s in states)

                def col(key: str, states=states) -> str:
                    return "+".join("–" if s[key] is None else str(s[key]) for s in states)

                ekf_col = (
                    "+".join(f"{s['gated']} / {s['recovered']}" for s in states)
                    if "gated" in states[0]
                    else "–"
                )
                valid = "+".join("yes" if e.estimate.valid else "no" for e in ests.values())
                f_err, lam_err = [], []
                for i, e in enumerate(ests.values()):
                    f_true, _, lam_true = result.truth[-1, i]
                    f_err.append(f"{100 * (e.estimate.f_wheel_hat_N / f_true - 1):.3g}")
                    lam_err.append(f"{100 * (e.estimate.conicity_hat / lam_true - 1):.3g}")
                rows.append(
                    f"| {model} | {name} | {est_name} | "
                    f"{'yes' if finite_always else '**no**'}{raised} | {col('skipped')} | "
                    f"{col('resets')} | {col('clamps')} | {ekf_col} | {col('updates')} | {valid} | "
                    f"{' / '.join(f_err)} | {' / '.join(lam_err)} |"
                )
                print(f"{rows[-1]} {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    return "\n".join(rows)


def _controller(name: str):
    if name == "oracle":
        return make_controller("oracle")
    return make_controller("self-tuning", estimator=name)


def _bounded(model: int, fault_list: tuple[F.Fault, ...], name: str, duration_s: float, seed: int):
    settings = RunSettings(model=model, duration_s=duration_s, seed=seed, faults=fault_list)
    return peaks(simulate(settings, _controller(name)))[2] is None


def thresholds(duration_s: float, seed: int, models: Sequence[int]) -> str:
    """The longest dropout from 10 s and the lowest torque limit each controller survives."""
    rows = [
        "| model | controller | longest dropout survived (from 10 s), s: "
        + " / ".join(f"{c}" for c in DROPOUT_CHANNELS)
        + " | lowest saturation survived, kN m |",
        "|---|---|---|---:|",
    ]
    for model in models:
        for name in CONTROLLERS:
            longest = []
            for channel in DROPOUT_CHANNELS:
                lo, hi = 0.0, 30.0  # survived, not survived (s): bisection to 10 ms
                if _bounded(model, (F.Dropout(channel, 10.0, 40.0),), name, duration_s, seed):
                    lo = hi = math.inf
                while hi - lo > 0.01:
                    mid = round(0.5 * (lo + hi), 4)
                    fault = F.Dropout(channel, 10.0, 10.0 + mid)
                    if _bounded(model, (fault,), name, duration_s, seed):
                        lo = mid
                    else:
                        hi = mid
                longest.append("≥ 30" if math.isinf(lo) else f"{lo:.2f}")
            lo_kn, hi_kn = 0.0, 40.0  # not survived, survived (kN m): to 0.5 kN m
            if not _bounded(model, (F.TorqueSaturation("torque", 4e4),), name, duration_s, seed):
                lo_kn = hi_kn = math.inf
            while hi_kn - lo_kn > 0.5:
                mid = 0.5 * (lo_kn + hi_kn)
                if _bounded(
                    model, (F.TorqueSaturation("torque", mid * 1e3),), name, duration_s, seed
                ):
                    hi_kn = mid
                else:
                    lo_kn = mid
            limit = "> 40" if math.isinf(hi_kn) else f"{hi_kn:.1f}"
            rows.append(f"| {model} | {name} | {' / '.join(longest)} | {limit} |")
            print(rows[-1], file=sys.stderr, flush=True)
    return "\n".join(rows)


def commanded_torque(seed: int) -> str:
    """structured-vff-fast fed the applied or the commanded torque of saturated oracle runs."""
    from estimators import create
    from estimators.lanes import wheelset_sample

    rows = [
        "| saturation | samples clipped | plant max \\|y − y_t\\| mm | torque fed | "
        "P resets (yaw) | mean / max \\|f11 error\\| % | mean / max \\|λ error\\| % |",
        "|---|---:|---:|---|---:|---:|---:|",
    ]
    # windows between the parameter steps of a 60 s Variation A run (15, 30, 45 s)
    specs = (
        "saturation:torque:limit=8000,start=20,end=22",
        "saturation:torque:limit=10000,start=20,end=28",
    )
    for spec in specs:
        fault = F.parse_spec(spec)
        settings = RunSettings(model=1, duration_s=60.0, seed=seed, faults=(fault,))
        r = simulate(settings, make_controller("oracle"))
        k0, k1 = fault.samples(settings.sample_rate_hz, settings.n_samples)
        k1 += round(settings.sample_rate_hz)  # and one second after
        for label, torque in (("applied", r.u[:, 0]), ("commanded", r.u_command[:, 0])):
            est = create("structured-vff-fast", vehicle=settings.vehicle, sample_rate_hz=300.0)
            err = []
            for k in range(settings.n_samples):
                e = est.update(wheelset_sample(float(r.t_s[k]), r.z[k], 0, float(torque[k])))
                if k0 <= k < k1:
                    f_true, _, lam_true = r.truth[k, 0]
                    err.append((e.f11_hat_N / f_true - 1, e.conicity_hat / lam_true - 1))
            worst = 100 * np.abs(np.array(err)).max(axis=0)
            mean = 100 * np.abs(np.array(err)).mean(axis=0)
            rows.append(
                f"| `{spec}` | {int(r.fault_samples[0])} | {_mm(peaks(r)[0])} | {label} | "
                f"{est.yaw_state.covariance_resets} | {mean[0]:.3g} / {worst[0]:.3g} | "
                f"{mean[1]:.3g} / {worst[1]:.3g} |"
            )
    return "\n".join(rows)


def _deep_size(obj: object, seen: set[int] | None = None) -> int:
    """Bytes of an object and everything it holds (tuples, lists, dicts, instances)."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    n = sys.getsizeof(obj)
    if isinstance(obj, tuple | list):
        n += sum(_deep_size(x, seen) for x in obj)
    elif isinstance(obj, dict):
        n += sum(_deep_size(k, seen) + _deep_size(v, seen) for k, v in obj.items())
    elif hasattr(obj, "__dict__"):
        n += _deep_size(obj.__dict__, seen)
    return n


def margins() -> str:
    """The numbers behind the dropout threshold and the guard's stability test."""
    from railsim.control import LqrWeights, design_lqr
    from railsim.models import build_model
    from railsim.params import NOMINAL_CONTACT, ContactParams, VehicleParams

    vehicle = VehicleParams()
    lines = []
    A, _ = build_model(1, vehicle, (NOMINAL_CONTACT,)).reduced()
    poles = np.linalg.eigvals(A)
    hunting = poles[np.argmax(poles.real)]
    lines.append(
        f"Model 1 open loop at nominal contact: poles {np.round(poles, 2).tolist()}; hunting "
        f"{hunting.real:.2f} ± {abs(hunting.imag):.2f}j 1/s ({abs(hunting.imag) / 2 / np.pi:.2f} "
        f"Hz, ×e every {1e3 / hunting.real:.1f} ms)"
    )

    def design(model: int, f: float, lam: float, fs: float):
        contacts = (ContactParams(f, f, lam),) * (1 if model == 1 else 2)
        plant = build_model(model, vehicle, contacts)
        return design_lqr(plant, model, LqrWeights.paper(model), 1.0 / fs)

    grid = [(f, lam) for f in np.linspace(2.5e6, 20e6, 8) for lam in np.geomspace(0.01, 1.0, 8)]
    for model in (1, 2):
        designs = [design(model, f, lam, 300.0) for f, lam in grid]
        radii = [d.sampled_spectral_radius for d in designs]
        slowest = [float(np.max(d.continuous_poles.real)) for d in designs]
        lines.append(
            f"Model {model}, 300 Hz, f11 = f22 in [2.5, 20] MN × λ in [0.01, 1] (8 × 8): sampled "
            f"radius {min(radii):.5f}–{max(radii):.5f}; slowest continuous pole "
            f"{min(slowest):.3f} to {max(slowest):.3f} 1/s"
        )
    lines.append(f"radius 0.999 at 300 Hz = continuous decay {-np.log(0.999) * 300:.3f} 1/s")
    for model in (1, 2):
        r = simulate(RunSettings(model=model, duration_s=60.0, seed=0), _controller("oracle"))
        lines.append(
            f"Model {model} oracle, 60 s fault-free: peak |u| {np.abs(r.u).max() / 1e3:.1f} kN m"
        )
    for f, lam in ((7.5e6, 0.275), (6.0e6, 0.2), (8.0e6, 0.25), (7.5e6, 1.0), (2.5e6, 0.275)):
        radius = [design(m, f, lam, 50.0).sampled_spectral_radius for m in (1, 2)]
        lines.append(
            f"50 Hz, f = {f / 1e6:g} MN, λ = {lam:g}: sampled radius Model 1 {radius[0]:.3f}, "
            f"Model 2 {radius[1]:.3f}"
        )
    settings = RunSettings(model=2, duration_s=60.0, seed=0)
    controller = _controller("structured-vff-fast")
    result = simulate(settings, controller)
    records, events = controller.identifiability, result.events
    lines.append(
        f"60 s Model 2 structured-vff-fast: {len(records)} identifiability records, "
        f"{_deep_size(records) / len(records):.0f} B each; {len(events)} events, "
        f"{_deep_size(events) / len(events):.0f} B each"
    )
    return "\n".join(f"- {line}" for line in lines)


def rss_mb() -> float:
    """Resident set size of this process, MB, from ``/proc/self/status``."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def long_run(duration_s: float, model: int, estimator: str, seed: int, every_s: float) -> str:
    settings = RunSettings(model=model, duration_s=duration_s, seed=seed)
    controller = make_controller("self-tuning", estimator=estimator)
    marks: list[tuple[float, float, float, int, int]] = []
    every = round(every_s * settings.sample_rate_hz)
    t0 = time.perf_counter()
    rss0 = rss_mb()

    def progress(done: int, total: int) -> None:
        if done % every == 0 or done == total:
            events = len(getattr(controller, "identifiability", ()))
            marks.append(
                (done / settings.sample_rate_hz, time.perf_counter() - t0, rss_mb(), done, events)
            )

    result = simulate(settings, controller, progress=progress)
    wall = time.perf_counter() - t0
    # bytes of the result arrays filled per sample (X, Z, U, u_command, truth, records)
    per_sample = 8 * (
        result.x.shape[1]
        + result.z.shape[1]
        + 2 * result.u.shape[1]
        + result.truth[0].size
        + sum(a.shape[1] for a in result.records.values())
    )
    states = [estimator_state(e) for e in controller.bank.estimators.values()]
    lines = [
        f"Model {model}, `self-tuning --estimator {estimator}`, {duration_s:g} s simulated, "
        f"seed {seed}: wall time {wall:.1f} s ({duration_s / wall:.1f}× real time); "
        f"RSS before the run {rss0:.0f} MB; result arrays filled at {per_sample} B/sample.",
        "",
        "| simulated s | wall s | RSS MB | result arrays filled MB | RSS − arrays MB | "
        "re-designs kept in `identifiability` |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for t_sim, t_wall, rss, done, n_ident in marks:
        filled = done * per_sample / 2**20
        lines.append(
            f"| {t_sim:.0f} | {t_wall:.1f} | {rss:.0f} | {filled:.0f} | {rss - filled:.0f} | "
            f"{n_ident} |"
        )
    finite = {
        "x": bool(np.isfinite(result.x).all()),
        "u": bool(np.isfinite(result.u).all()),
        "estimates": all(bool(np.isfinite(a).all()) for a in result.records.values()),
    }
    y, psi, first = peaks(result)
    lines += [
        "",
        f"Finite: {finite}; estimator θ, P finite at the end: "
        f"{[s['finite'] for s in states]}; skipped {[s['skipped'] for s in states]}, "
        f"P resets {[s['resets'] for s in states]}, clamps {[s['clamps'] for s in states]}, "
        f"updates {[s['updates'] for s in states]}; gains accepted {controller.guard.accepted}, "
        f"refused {controller.guard.refusals}, estimate not valid "
        f"{controller.scheduler.not_ready}; max |y − y_t| {y * 1e3:.3g} mm, "
        f"max |ψ| {psi * 1e3:.3g} mrad, bound exceeded: {first}.",
    ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.reliability_runs")
    sub = parser.add_subparsers(dest="what", required=True)
    for name in ("survival", "estimators", "thresholds"):
        p = sub.add_parser(name)
        p.add_argument("--duration", type=float, default=60.0)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--model", type=int, nargs="+", default=[1, 2])
    sub.add_parser("margins")
    p = sub.add_parser("commanded-torque")
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("long")
    p.add_argument("--duration", type=float, default=3600.0)
    p.add_argument("--model", type=int, default=2)
    p.add_argument("--estimator", default="lae-vff")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--every", type=float, default=300.0, help="RSS every this many simulated s")
    p = sub.add_parser("user-data")
    p.add_argument("--only", default=None, help="only the cases whose text holds this")
    args = parser.parse_args(argv)
    if args.what == "survival":
        print(survival(args.duration, args.seed, args.model))
    elif args.what == "estimators":
        print(estimators_table(args.duration, args.seed, args.model))
    elif args.what == "margins":
        print(margins())
    elif args.what == "commanded-torque":
        print(commanded_torque(args.seed))
    elif args.what == "user-data":
        from benchmarks.user_data import user_data

        print(user_data(only=args.only))
    elif args.what == "thresholds":
        print(thresholds(args.duration, args.seed, args.model))
    else:
        print(long_run(args.duration, args.model, args.estimator, args.seed, args.every))
    return 0


if __name__ == "__main__":
    sys.exit(main())
