"""The ``railsim`` console script.

Each sub-command imports what it needs inside its function, so ``railsim --help`` stays fast
and the library layers stay one-directional. Errors are one line naming the bad value: exit
status 2 for usage errors (bad options, non-physical parameters, unwritable paths), 1 for
failures; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from collections.abc import Callable, Sequence

from railsim.validate import is_positive


class UsageError(Exception):
    """A bad value given by the user: exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        raise UsageError(f"{self.prog}: {message}")


def _progress(
    label: str, enabled: bool, unit: str = "sample"
) -> tuple[Callable[[int, int], None] | None, Callable[[], None]]:
    """A tqdm bar on stderr driven by ``(done, total)`` calls, created at the first call."""
    if not enabled:
        return None, lambda: None
    bars: list = []

    def update(done: int, total: int) -> None:
        if not bars:
            from tqdm import tqdm

            bars.append(
                tqdm(
                    total=total,
                    unit=unit,
                    unit_scale=unit == "sample",
                    desc=label,
                    file=sys.stderr,
                    leave=False,
                )
            )
        bar = bars[0]
        if bar.total != total:
            bar.total = total
        bar.update(done - bar.n)

    def close() -> None:
        for bar in bars:
            bar.close()

    return update, close


#: The longest time an option takes, s: ten times this in ns still fits in an int64.
MAX_SECONDS = 9.0e8


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def _positive(text: str) -> float:
    """``type=`` of an option that takes a positive finite number."""
    value = _number(text)
    if not is_positive(value):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}")
    return value


def _seconds(text: str) -> float:
    """``type=`` of a time from the log start: finite, 0 or more, at most :data:`MAX_SECONDS`."""
    value = _number(text)
    if not (math.isfinite(value) and 0 <= value <= MAX_SECONDS):
        raise argparse.ArgumentTypeError(
            f"must be a number of seconds from 0 to {MAX_SECONDS:g}, got {text!r}"
        )
    return value


def _duration(text: str) -> float:
    """``type=`` of a run length, s: positive, finite (whether it fits in memory is checked
    with the rest of the run's settings)."""
    return _positive(text)


def _window(text: str) -> float:
    """``type=`` of ``--window``: 0 (the whole log) or a positive time up to MAX_SECONDS."""
    value = _number(text)
    if not (math.isfinite(value) and 0 <= value <= MAX_SECONDS):
        raise argparse.ArgumentTypeError(
            f"must be 0 (read the log whole) or a number of seconds up to {MAX_SECONDS:g}, "
            f"got {text!r}"
        )
    return value


def _count(low: int) -> Callable[[str], int]:
    """``type=`` of an integer option of at least ``low``."""

    def count(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be {low} or more, got {value}")
        return value

    return count


def _parse_param(text: str) -> tuple[str, str]:
    if "=" not in text:
        raise UsageError(f"--param expects KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    return key.strip(), value.strip()


class ParamError(ValueError):
    """A dotted parameter path or value that cannot be set: the message starts with the key."""


def set_param(settings, key: str, value: str | float):
    """``settings`` (a :class:`railsim.params.RunSettings`) with the field at the dotted path
    ``key`` (``"vehicle.wheelset.mass_kg"``, ``"track_settings.psd_form"``) replaced.

    The one parser of parameter paths: ``simulate --param`` and the experiment files
    (:mod:`analysis.experiments`) both set fields through it. ``value`` is text (the command
    line) or a number or string (TOML), converted to the type of the field's current value;
    the dataclasses' own validation runs on the replaced structures (a ``ValueError`` naming
    the field).

    Raises
    ------
    ParamError
        Unknown field, a structure set whole, ``faults``, or a value of the wrong type.
    """
    import dataclasses

    def replace(obj, path):
        names = {f.name: f for f in dataclasses.fields(obj)}
        if path[0] not in names:
            raise ParamError(
                f"{key}: unknown field {path[0]!r} of {type(obj).__name__} "
                f"(fields: {', '.join(names)})"
            )
        current = getattr(obj, path[0])
        if len(path) > 1:
            if not dataclasses.is_dataclass(current):
                raise ParamError(f"{key}: {path[0]!r} has no sub-fields")
            return dataclasses.replace(obj, **{path[0]: replace(current, path[1:])})
        if dataclasses.is_dataclass(current):
            fields = ", ".join(f"{key}.{f.name}" for f in dataclasses.fields(current))
            raise ParamError(
                f"{key}: a structure ({type(current).__name__}) is not set whole; "
                f"set its fields: {fields}"
            )
        if path[0] == "faults":
            raise ParamError(f"{key}: faults are given with --fault SPEC")
        return dataclasses.replace(obj, **{path[0]: _param_value(key, value, current)})

    return replace(settings, key.split("."))


def _apply_params(settings, overrides: Sequence[str]):
    """``--param vehicle.wheelset.mass_kg=1300``: replace one dotted field of RunSettings."""
    seen: set[str] = set()
    for text in overrides:
        key, raw = _parse_param(text)
        if key in seen:
            raise UsageError(f"--param {key}: given twice")
        seen.add(key)
        try:
            settings = set_param(settings, key, raw)
        except ParamError as exc:
            raise UsageError(f"--param {exc}") from None
    return settings


def _param_value(key: str, raw: str | float, current: object) -> object:
    """``raw`` as the type of the field's current value: int, finite float or str."""
    if isinstance(current, bool) or not isinstance(current, int | float | str):
        raise ParamError(f"{key}: cannot be set with --param")
    if isinstance(current, str):
        if not isinstance(raw, str):
            raise ParamError(f"{key}: {raw!r} is not a string")
        return raw
    what = "an integer" if isinstance(current, int) else "a number"
    whole = not isinstance(raw, float) or raw.is_integer()
    if isinstance(raw, bool) or not isinstance(raw, str | int | float):
        raise ParamError(f"{key}: {raw!r} is not {what}")
    if isinstance(current, int) and not whole:
        raise ParamError(f"{key}: {raw!r} is not {what}")
    try:
        value = type(current)(raw)
    except (ValueError, OverflowError):
        raise ParamError(f"{key}: {raw!r} is not {what}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise ParamError(f"{key}: {raw!r} is not a finite number")
    return value


def _parse_faults(specs: Sequence[str]) -> tuple:
    """``--fault KIND:CHANNEL:KEY=VALUE,...`` (repeatable) as :mod:`railsim.faults` faults."""
    from railsim.faults import parse_spec

    try:
        return tuple(parse_spec(text) for text in specs)
    except ValueError as exc:
        raise UsageError(f"--fault: {exc}") from None


PROBE_USAGE = (
    "--probe takes KIND:AMPLITUDE, KIND prbs or multisine, AMPLITUDE in N m (e.g. prbs:2000)"
)


def _parse_probe(text: str | None):
    """``--probe KIND:AMPLITUDE`` as :class:`~railsim.params.ProbeSettings` (None if not given)."""
    from railsim.params import PROBE_KINDS, ProbeSettings

    if text is None:
        return None
    kind, sep, raw = text.partition(":")
    try:
        amplitude = float(raw)
    except ValueError:
        amplitude = math.nan
    if not sep or kind not in PROBE_KINDS or not math.isfinite(amplitude) or amplitude < 0:
        raise UsageError(f"{PROBE_USAGE}, got {text!r}")
    return ProbeSettings(kind=kind, amplitude_N_m=amplitude)


def _range(text: str, flag: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"{flag} takes MIN,MAX (two numbers), got {text!r}") from None
    return lo, hi


def _guard_settings(args: argparse.Namespace):
    """GuardSettings from --plausible-f / --plausible-conicity / --max-radius, or None."""
    from railsim.control import GuardSettings

    changes: dict[str, object] = {}
    if args.plausible_f:
        changes["f_range_N"] = _range(args.plausible_f, "--plausible-f")
    if args.plausible_conicity:
        changes["conicity_range"] = _range(args.plausible_conicity, "--plausible-conicity")
    if args.max_radius is not None:
        changes["max_spectral_radius"] = args.max_radius
    return GuardSettings(**changes) if changes else None


def _check_run_options(args: argparse.Namespace) -> None:
    """``--duration``, ``--fs`` and ``--internal-rate`` of simulate, before any work: the run
    must fit in memory (:mod:`railsim.params`); a ``--param`` that changes the size leaves the
    check to RunSettings."""
    from railsim.params import memory_problem

    given = {text.split("=", 1)[0].strip() for text in args.param}
    internal = args.internal_rate if args.internal_rate is not None else 10.0 * args.fs
    size_params = {"duration_s", "sample_rate_hz", "internal_rate_hz", "model"}
    too_big = memory_problem(args.model, args.duration, args.fs, internal, keep="summary")
    if too_big and not given & size_params:
        raise UsageError(f"--duration {args.duration:g} s at --fs {args.fs:g} Hz {too_big}")


def _check_band(settings, args: argparse.Namespace) -> None:
    """The plant rate must resolve the track band (``railsim.track.irregularity``)."""
    from railsim.params import band_top_hz

    top = band_top_hz(settings.vehicle, settings.track_settings)
    if settings.internal_rate_hz > 2.0 * top:
        return
    if args.internal_rate is not None:
        raise UsageError(
            f"--internal-rate {settings.internal_rate_hz:g}: must exceed twice the top of the "
            f"track band ({top:.4g} Hz = v / min_wavelength_m)"
        )
    raise UsageError(
        f"--fs {settings.sample_rate_hz:g}: the plant runs at 10 fs = "
        f"{settings.internal_rate_hz:g} Hz, which must exceed twice the top of the track band "
        f"({top:.4g} Hz = v / min_wavelength_m); give --fs above {top / 5:.3g} or --internal-rate"
    )


def _check_probe(settings) -> None:
    """The probe's signal must exist at the run's rate (a multisine band needs a line)."""
    from railsim.probe import probe_signal

    try:
        probe_signal(settings)
    except ValueError as exc:
        raise UsageError(f"--probe: {exc}") from None


#: RunSettings fields and the simulate options that set them, to name them in its errors.
_RUN_OPTIONS = {
    "duration_s": "--duration",
    "sample_rate_hz": "--fs",
    "internal_rate_hz": "--internal-rate",
    "seed": "--seed",
}


def _named(message: str) -> str:
    """A RunSettings error with the option that sets the field in front of it."""
    for name, flag in _RUN_OPTIONS.items():
        if message.startswith(f"RunSettings.{name} "):
            return f"{flag}: {message}"
    return message


def cmd_simulate(args: argparse.Namespace) -> int:
    from railsim.controllers import make_controller
    from railsim.params import ContactParams, RunSettings, SensorNoise
    from railsim.run import record_run, summary

    fault_list = _parse_faults(args.fault)
    _check_run_options(args)
    try:
        settings = RunSettings(
            model=args.model,
            variation=args.variation,
            track=args.track,
            duration_s=args.duration,
            seed=args.seed,
            sample_rate_hz=args.fs,
            internal_rate_hz=args.internal_rate if args.internal_rate else args.fs * 10,
            faults=fault_list,
            probe=_parse_probe(args.probe),
        )
        if args.noise_free:
            settings = _dc_replace(settings, noise=SensorNoise.none())
        settings = _apply_params(settings, args.param)
        _check_band(settings, args)
        _check_probe(settings)
        options: dict[str, object] = {}
        if args.controller == "nominal" and (args.nominal_f_wheel or args.nominal_conicity):
            from railsim.params import NOMINAL_CONTACT

            options["nominal"] = ContactParams.wheel(
                args.nominal_f_wheel or NOMINAL_CONTACT.f11_N,
                args.nominal_conicity or NOMINAL_CONTACT.conicity,
            )
        guard = _guard_settings(args)
        if guard is not None:
            options["guard"] = guard
        if args.no_predict:
            options["predict_missing"] = False
        if args.controller == "self-tuning":
            options["estimator"] = args.estimator
            if args.redesign_hz is not None:
                options["redesign_hz"] = args.redesign_hz
        elif args.estimator is not None:
            raise UsageError("--estimator needs --controller self-tuning")
        elif args.redesign_hz is not None:
            raise UsageError("--redesign-hz needs --controller self-tuning")
        controller = make_controller(args.controller, **options)
    except ValueError as exc:
        raise UsageError(_named(str(exc))) from None
    _check_outputs({"--out": args.out}, force=args.force)
    update, close = _progress("simulate", not args.quiet)
    try:
        result = record_run(
            settings,
            controller,
            args.out,
            controller_name=args.controller,
            controller_options={k: str(v) for k, v in options.items()},
            progress=update,
            keep="summary",
        )
    finally:
        close()
    if not args.quiet:
        stats = summary(result)
        print(
            f"wrote {args.out}: model {settings.model}, variation {settings.variation}, "
            f"{settings.track} track, {settings.duration_s:g} s at {settings.sample_rate_hz:g} Hz, "
            f"controller {args.controller}, seed {settings.seed}"
        )
        print("  " + ", ".join(f"{k} {v:.3g}" for k, v in stats.items()))
        if settings.faults:
            from railsim.faults import to_spec

            changed = ", ".join(
                f"{to_spec(f)} {n}"
                for f, n in zip(settings.faults, result.fault_samples, strict=True)
            )
            print(f"  samples changed by faults: {changed}")
            print(f"  torque commands not applied (not finite): {int(result.held_commands.sum())}")
        print(f"  look at it: railsim info {args.out}")
    return 0


def _dc_replace(obj, **changes):
    import dataclasses

    return dataclasses.replace(obj, **changes)


def _check_outputs(
    outputs: dict[str, str | None],
    inputs: Sequence[str | None] = (),
    *,
    force: bool,
    folder: bool = False,
) -> None:
    """The output policy (:mod:`railsim.outputs`), before any work: a refusal is a usage error."""
    from railsim.outputs import OutputError, check_outputs

    try:
        check_outputs(outputs, [p for p in inputs if p], force=force, folder=folder)
    except OutputError as exc:
        raise UsageError(str(exc)) from None


def _add_force(p: argparse.ArgumentParser, what: str = "the output") -> None:
    p.add_argument(
        "--force",
        action="store_true",
        help=f"replace {what} if it exists (it is replaced only once the new one is complete)",
    )


def _time_range(args: argparse.Namespace) -> tuple[float | None, float | None]:
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise UsageError(f"--end ({args.end}) must be after --start ({args.start})")
    return args.start, args.end


def cmd_info(args: argparse.Namespace) -> int:
    from railsim.recording import format_info, log_info

    info = log_info(args.log, time_source=args.time_source)
    if args.json:
        print(json.dumps(info, indent=2, default=str))
    else:
        print(format_info(info))
    if info["truncated"] and info["messages"] == 0:
        print(
            f"error: {args.log}: truncated after {info['complete_bytes']} bytes, before its "
            "first complete chunk: no message to read",
            file=sys.stderr,
        )
        return 1
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from railsim.outputs import AtomicOutput, write_parquet
    from railsim.recording import OpenLog, export_table

    _check_outputs({"--out": args.out}, [args.log], force=args.force)
    fmt = _export_format(args.out, args.format)
    start, end = _time_range(args)
    with OpenLog(args.log) as log:
        start_ns, end_ns = _absolute_range(log, start, end)
        table = export_table(
            log,
            topics=args.topic or None,
            start_ns=start_ns,
            end_ns=end_ns,
            time_source=args.time_source,
        )
        truncated = log.truncated
    if table.height == 0 and truncated:
        print(
            f"error: {args.log}: truncated before its first complete chunk: no sample to export",
            file=sys.stderr,
        )
        return 1
    if table.height == 0:
        print(
            f"error: {args.log}: no sample to export"
            + (" in the range given" if start is not None or end is not None else "")
            + (f" on {', '.join(args.topic)}" if args.topic else ""),
            file=sys.stderr,
        )
        return 1
    with AtomicOutput(args.out) as output:
        if fmt == "csv":
            table.write_csv(output.partial)
        else:
            write_parquet(table, output.partial)
    print(f"wrote {args.out}: {table.height} rows, {table.width} columns ({fmt})")
    return 0


#: Suffixes ``export`` takes its format from (any case).
EXPORT_SUFFIXES = {".parquet": "parquet", ".pq": "parquet", ".csv": "csv"}


def _export_format(out: str, given: str | None) -> str:
    import os

    suffix = os.path.splitext(out)[1].lower()
    if given is not None:
        return given
    if suffix not in EXPORT_SUFFIXES:
        raise UsageError(
            f"--out {out}: the format is taken from the suffix ({', '.join(EXPORT_SUFFIXES)}); "
            "give one of them or --format parquet|csv"
        )
    return EXPORT_SUFFIXES[suffix]


def _absolute_range(log, start: float | None, end: float | None) -> tuple[int | None, int | None]:
    """``--start`` / ``--end`` (s from the log's first sample) as absolute ns."""
    t0 = log.start_ns or 0
    return (
        None if start is None else t0 + int(round(start * 1e9)),
        None if end is None else t0 + int(round(end * 1e9)),
    )


def cmd_recover(args: argparse.Namespace) -> int:
    from railsim.recording import recover_log

    _check_outputs({"--out": args.out}, [args.log], force=args.force)
    try:
        result = recover_log(args.log, args.out, overwrite=args.force)
    except FileExistsError:
        raise UsageError(f"{args.out} exists; pass --force to overwrite it") from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    for note in result.notes:
        print(f"warning: {note}", file=sys.stderr)
    print(
        f"wrote {args.out}: {result.messages} messages ({result.samples} samples) on "
        f"{result.channels} channels from {result.chunks} chunks of {args.log}, metadata "
        f"records {result.metadata}, attachments {result.attachments}; left out: "
        f"{result.skipped_chunks} damaged chunks, {result.lost_bytes} bytes"
    )
    return 0


def _check_estimators(names: Sequence[str]) -> None:
    """Each ``--estimator`` once, and each a factory (a user module is imported here)."""
    from estimators.registry import EstimatorNameError, resolve

    for i, name in enumerate(names):
        if name in names[:i]:
            raise UsageError(f"--estimator {name}: given twice")
        try:
            resolve(name)
        except EstimatorNameError as exc:
            raise UsageError(f"--estimator: {exc}") from None


def cmd_replay(args: argparse.Namespace) -> int:
    from estimators.registry import EstimatorNameError
    from estimators.tolerance import ToleranceError, parse_tolerances
    from railsim.params import VehicleParams
    from replay.reader import MapError, ReplayInputError, parse_map
    from replay.run import Outputs, replay_log
    from replay.vehicle import VehicleInputError, build, load_file, noise_of, parse_params

    if args.out is None and args.rrd is None and not args.spawn and args.connect is None:
        raise UsageError("replay: give --out EST.parquet, --rrd OUT.rrd, --spawn or --connect URL")
    _check_outputs(
        {"--out": args.out, "--rrd": args.rrd}, [args.log, args.vehicle], force=args.force
    )
    start, end = _time_range(args)
    try:
        mapping = parse_map(args.map)
    except ReplayInputError as exc:
        raise UsageError(str(exc)) from None
    _check_estimators(args.estimator)
    try:
        vehicle = load_file(args.vehicle) if args.vehicle else {}
        vehicle |= parse_params(args.param)
        build(VehicleParams(), vehicle)  # each value checked before the log is read
        noise_of(None, vehicle)
        tolerance = parse_tolerances(args.tolerance)
    except (VehicleInputError, ToleranceError) as exc:
        raise UsageError(str(exc)) from None
    realtime = args.realtime
    _check_rate(args.resample, "--resample")
    update, close = _progress("replay", not args.quiet)
    try:
        result = replay_log(
            args.log,
            estimators=args.estimator or None,
            mapping=mapping,
            start_s=start,
            end_s=end,
            redesign_hz=args.redesign_hz,
            window_s=args.window or None,
            outputs=Outputs(
                table=args.out,
                rrd=args.rrd,
                spawn=args.spawn,
                connect=args.connect,
                realtime=realtime,
            ),
            progress=update,
            time_source=args.time_source,
            resample_hz=args.resample,
            vehicle=vehicle,
            tolerance=tolerance,
        )
    except (MapError, EstimatorNameError, VehicleInputError) as exc:
        close()
        raise UsageError(str(exc)) from None
    except ReplayInputError as exc:
        close()
        print(f"error: {exc}", file=sys.stderr)
        return 1
    close()
    for warning in result.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    if not args.quiet:
        estimators = [e["estimator"] for e in result.events if e["kind"] == "summary"]
        print(
            f"replayed {args.log}: {result.samples} samples at {result.sample_rate_hz:g} Hz, "
            f"wheelsets {', '.join(result.wheelsets)}, estimators {', '.join(estimators)}"
            + ("" if result.has_truth else " (no truth in the log)")
        )
        for note in (e["message"] for e in result.events if e["kind"] == "note"):
            print(f"  {note}")
        if args.out:
            print(f"wrote {args.out}: {result.rows} rows")
        if args.rrd:
            print(f"wrote {args.rrd}; open it with: rerun {args.rrd}")
    return 0


def _check_rate(value: float | None, flag: str) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UsageError(f"{flag} must be a positive rate in Hz, got {value:g}")


def cmd_import_csv(args: argparse.Namespace) -> int:
    from replay.fieldlog import import_csv, parse_csv_map, parse_scales
    from replay.reader import MapError, ReplayInputError

    _check_outputs({"--out": args.out}, [args.csv], force=args.force)
    _check_rate(args.resample, "--resample")
    if args.skip_rows < 0:
        raise UsageError(f"--skip-rows must be 0 or more, got {args.skip_rows}")
    try:
        mapping, scales = parse_csv_map(args.map), parse_scales(args.scale)
    except ReplayInputError as exc:
        raise UsageError(str(exc)) from None
    try:
        counts = import_csv(
            args.csv,
            args.out,
            mapping,
            time_column=args.time_column,
            time_unit=args.time_unit,
            skip_rows=args.skip_rows,
            scales=scales,
            resample_hz=args.resample,
        )
    except MapError as exc:  # an option that does not fit the file: a usage error
        raise UsageError(str(exc)) from None
    except ReplayInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}: {len(counts)} topics, {max(counts.values())} samples")
    return 0


def cmd_export_foxglove(args: argparse.Namespace) -> int:
    from railsim.recording import OpenLog, export_foxglove

    _check_outputs({"--out": args.out}, [args.log], force=args.force)
    start, end = _time_range(args)
    with OpenLog(args.log) as log:
        start_ns, end_ns = _absolute_range(log, start, end)
        n = export_foxglove(
            log, args.out, topics=args.topic or None, start_ns=start_ns, end_ns=end_ns
        )
    print(f"wrote {args.out}: {n} JSON messages (one sample each)")
    return 0


def _run_report(experiment, args, compare_paper: bool) -> int:
    from analysis.report import with_runs, write_report

    if args.workers is not None and args.workers < 1:
        raise UsageError("--workers must be 1 or more (default: all cores)")
    if args.wait and args.scheduler is None:
        raise UsageError("--wait waits for the workers of a --scheduler; give --scheduler URL")
    _check_outputs(
        {"--out": args.out}, [getattr(args, "experiment", None)], force=args.force, folder=True
    )
    experiment = with_runs(experiment, args.runs, args.duration)
    _check_sweep_size(experiment, args)
    update, close = _progress("runs", not args.quiet, unit="run")
    try:
        outcome = write_report(
            experiment,
            args.out,
            workers=args.workers,
            scheduler=args.scheduler,
            progress=update,
            compare_paper=compare_paper,
            wait=(lambda line: print(line, file=sys.stderr)) if args.wait else None,
        )
    finally:
        close()
    for key, seed, err in outcome["failures"]:
        print(f"warning: run {key} seed {seed} failed: {err.splitlines()[-1]}", file=sys.stderr)
    if not args.quiet:
        print(f"{len(experiment.cells)} cells, wall time {outcome['elapsed_s']:.1f} s")
        for path in outcome["written"]:
            print(f"wrote {path}")
    return 1 if outcome["failures"] else 0


def _check_sweep_size(experiment, args: argparse.Namespace) -> None:
    """Every run of the sweep fits (``--duration``), and a large one starts only with --yes."""
    import os

    from analysis.experiments import (
        MAX_CPU_S_UNASKED,
        MAX_RUNS_UNASKED,
        run_problem,
        sweep_size,
    )

    if args.duration is not None:
        for cell in experiment.cells:
            problem = run_problem(cell.model, cell.duration_s, cell.fs_hz)
            if problem:
                raise UsageError(f"--duration {args.duration:g}: cell {cell.key}: {problem[1]}")
    runs, cpu_s = sweep_size(experiment)
    if args.yes or (runs <= MAX_RUNS_UNASKED and cpu_s <= MAX_CPU_S_UNASKED):
        return
    workers = args.workers or os.cpu_count() or 1
    raise UsageError(
        f"{len(experiment.cells)} cell{'s' if len(experiment.cells) != 1 else ''}, "
        f"{runs} runs, about {cpu_s / 3600:.1f} h of CPU "
        f"(about {cpu_s / 3600 / workers:.1f} h on {workers} workers, from the measured cost "
        "per sample of each estimator); pass --yes to start it"
    )


def cmd_report(args: argparse.Namespace) -> int:
    from analysis.experiments import paper_experiment

    return _run_report(paper_experiment(), args, compare_paper=True)


def cmd_sweep(args: argparse.Namespace) -> int:
    from analysis.experiments import ExperimentError, load_experiment
    from estimators.registry import available

    try:
        experiment = load_experiment(args.experiment, estimators=available())
    except (ExperimentError, OSError) as exc:
        raise UsageError(str(exc)) from None
    return _run_report(experiment, args, compare_paper=True)


def _add_sweep_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--runs", type=_count(1), default=None, help="seeds per cell (default: as defined)"
    )
    p.add_argument(
        "--duration", type=_duration, default=None, help="run length, s (default: as defined)"
    )
    p.add_argument(
        "--yes",
        action="store_true",
        help="start a large sweep (without it, a sweep of many runs or hours of CPU is "
        "refused with its size and time estimate)",
    )
    p.add_argument("--out", default="report", metavar="DIR")
    _add_force(p, "the folder DIR (with everything in it)")
    p.add_argument("--workers", type=int, default=None, help="local processes (default: all cores)")
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="tcp://HOST:PORT",
        help="run on a Dask distributed cluster (railsim[cluster])",
    )
    p.add_argument(
        "--wait",
        action="store_true",
        help="with --scheduler: wait for workers to connect (default: fail after 60 s)",
    )
    p.add_argument("--quiet", action="store_true")


def cmd_demo(args: argparse.Namespace) -> int:
    """The README's main job."""
    from analysis.demo import run_demo

    _check_outputs({"--out": args.out}, force=args.force, folder=True)
    return run_demo(args.out, quiet=args.quiet)


def _add_time_source(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--time-source",
        choices=("log", "publish", "header"),
        default="log",
        help=f"{what}: the log time (default), the publish time, or the header.stamp / "
        "timestamp the messages carry",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="railsim", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("simulate", help="run one closed loop and record it to MCAP")
    p.add_argument("--model", type=int, choices=(1, 2), default=1)
    p.add_argument("--variation", choices=("A", "B"), default="A")
    p.add_argument("--track", choices=("straight", "curved"), default="straight")
    p.add_argument("--duration", type=_duration, default=120.0, metavar="SECONDS")
    p.add_argument("--seed", type=_count(0), default=0)
    p.add_argument("--controller", default="oracle", help="oracle, nominal, self-tuning, ...")
    p.add_argument(
        "--estimator",
        default=None,
        help="estimator of the self-tuning controller: a registered name or "
        "package.module:factory, which imports that module and runs its code",
    )
    p.add_argument("--redesign-hz", type=_positive, default=None, help="self-tuning re-design rate")
    p.add_argument(
        "--plausible-f",
        metavar="MIN,MAX",
        help="guard: plausible f11 and f22, N (default 2.5e6,2e7)",
    )
    p.add_argument(
        "--plausible-conicity", metavar="MIN,MAX", help="guard: plausible λ (default 0.01,1)"
    )
    p.add_argument(
        "--max-radius",
        type=_positive,
        default=None,
        metavar="R",
        help="guard: largest sampled closed-loop pole radius a gain may have (default 0.999)",
    )
    p.add_argument(
        "--no-predict",
        action="store_true",
        help="pass a missing reading to the control law instead of predicting it",
    )
    p.add_argument("--fs", type=_positive, default=300.0, help="sensor and controller rate, Hz")
    p.add_argument(
        "--internal-rate",
        type=_positive,
        default=None,
        help="plant update rate, Hz (default 10 fs)",
    )
    p.add_argument("--noise-free", action="store_true", help="no sensor noise")
    p.add_argument("--nominal-f-wheel", type=_positive, default=None, metavar="N")
    p.add_argument("--nominal-conicity", type=_positive, default=None)
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a setting, e.g. vehicle.wheelset.mass_kg=1300 (repeatable)",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="inject a fault (repeatable): KIND:CHANNEL:KEY=VALUE,... with KIND dropout "
        "(start, end), spike (rate, size, start, end), stuck (start, end), bias (value, start, "
        "end) or saturation (limit, start, end); CHANNEL front|rear|body.lateral_velocity|"
        "lateral_displacement|yaw_rate|yaw_angle, or torque|front.torque|rear.torque for "
        "saturation; e.g. dropout:front.yaw_rate:start=10,end=12. start defaults to 0; a "
        "dropout or stuck fault needs end, the others default to the end of the run",
    )
    p.add_argument(
        "--probe",
        default=None,
        metavar="KIND:AMPLITUDE",
        help="add a probing torque to the command before the actuator: prbs (±AMPLITUDE "
        "N m, a maximal-length sequence) or multisine (peak AMPLITUDE N m, 0.5-25 Hz), e.g. "
        "prbs:2000; its other settings with --param probe.clock_s=... (docs/scenarios.md)",
    )
    p.add_argument("--out", required=True, metavar="RUN.mcap")
    _add_force(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("info", help="channels, counts, rates, duration and metadata of a log")
    p.add_argument("log", metavar="RUN.mcap")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    _add_time_source(p, "the times the rates and steps of one-sample channels are from")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("export", help="a log as one tidy table (parquet or csv)")
    p.add_argument("log", metavar="RUN.mcap")
    p.add_argument("--out", required=True, metavar="RUN.parquet")
    p.add_argument(
        "--format",
        choices=("parquet", "csv"),
        default=None,
        help="the table's format (default: from the suffix, .parquet, .pq or .csv)",
    )
    _add_force(p)
    p.add_argument("--topic", action="append", default=[], help="only these topics (repeatable)")
    p.add_argument("--start", type=_seconds, default=None, help="seconds from the log start")
    p.add_argument("--end", type=_seconds, default=None, help="seconds from the log start")
    _add_time_source(p, "sample times of one-sample channels")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser(
        "recover",
        help="copy what is intact of a truncated or damaged log into a complete, indexed MCAP",
        description="like `mcap recover in.mcap -o out.mcap`: copies the header, metadata, "
        "attachments and every message of every chunk that passes its CRC check, and writes "
        "new indexes, summary and footer",
    )
    p.add_argument("log", metavar="RUN.mcap")
    p.add_argument("-o", "--out", required=True, metavar="FIXED.mcap")
    _add_force(p)
    p.set_defaults(func=cmd_recover)

    p = sub.add_parser("replay", help="a log through front and rear estimators and the LQR")
    p.add_argument("log", metavar="RUN.mcap")
    p.add_argument(
        "--estimator",
        action="append",
        default=[],
        metavar="NAME",
        help="registered name or package.module:factory (repeatable; default: the paper's "
        "three, and fused and structured-vff-fast when the log has the states they read); an "
        "import path imports that module and runs its code, as any Python import does",
    )
    p.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="KEY=TOPIC[.FIELD]",
        help="read a signal from another topic, e.g. yaw_rate=/imu/data.angular_velocity.z",
    )
    p.add_argument("--start", type=_seconds, default=None, help="seconds from the log start")
    p.add_argument("--end", type=_seconds, default=None, help="seconds from the log start")
    _add_time_source(p, "sample times of one-sample channels (ROS 2, protobuf, JSON)")
    p.add_argument(
        "--resample",
        type=_positive,
        default=None,
        metavar="HZ",
        help="replay on an even clock at HZ: states interpolated, torque and truth held",
    )
    p.add_argument(
        "--vehicle",
        default=None,
        metavar="FILE.toml",
        help="vehicle parameters ([vehicle], [vehicle.wheelset] ...: simulate --param keys)",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a vehicle parameter or the sensors' noise, e.g. vehicle.wheelset.mass_kg=1300, "
        "noise.yaw_rate_rad_s=3e-4 (repeatable)",
    )
    p.add_argument(
        "--tolerance",
        action="append",
        default=[],
        metavar="KEY=FRACTION",
        help="how well a vehicle parameter is known, e.g. wheelset.mass_kg=5%% (repeatable): "
        "the standard errors widen by the bias it allows",
    )
    p.add_argument("--redesign-hz", type=_positive, default=None, help="LQR re-design rate, Hz")
    p.add_argument(
        "--window",
        type=_window,
        default=60.0,
        metavar="SECONDS",
        help="stream the log this many seconds at a time, memory flat in its length "
        "(0: read it whole; default 60)",
    )
    p.add_argument("--out", default=None, metavar="EST.parquet")
    p.add_argument("--rrd", default=None, metavar="OUT.rrd")
    _add_force(p, "the outputs")
    p.add_argument("--spawn", action="store_true", help="open a live Rerun viewer")
    p.add_argument("--connect", default=None, metavar="URL", help="send to a running viewer")
    p.add_argument(
        "--realtime",
        nargs="?",
        type=_positive,
        const=1.0,
        default=None,
        metavar="RATE",
        help="pace the live view at RATE × wall clock (default 1)",
    )
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("report", help="the paper's Tables 2-5 beside ours")
    p.add_argument("which", choices=("paper",))
    _add_sweep_options(p)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("sweep", help="run an experiment file (TOML) and report it")
    p.add_argument("experiment", metavar="EXPERIMENT.toml")
    _add_sweep_options(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("import-csv", help="a CSV table of timestamped signals into a log")
    p.add_argument("csv", metavar="FILE.csv")
    p.add_argument("--map", action="append", default=[], metavar="KEY=COLUMN", required=True)
    p.add_argument("--time-column", default="t_s")
    p.add_argument(
        "--time-unit",
        choices=("s", "ms", "us", "ns"),
        default=None,
        help="unit of a numeric time column (default: from its name or values, with a warning)",
    )
    p.add_argument(
        "--skip-rows", type=_count(0), default=0, metavar="N", help="rows under the header to skip"
    )
    p.add_argument(
        "--scale",
        action="append",
        default=[],
        metavar="KEY=FACTOR",
        help="multiply a signal's column, e.g. yaw_rate=0.0174533 for deg/s (repeatable)",
    )
    p.add_argument(
        "--resample",
        type=_positive,
        default=None,
        metavar="HZ",
        help="write on an even clock at HZ: states interpolated, torque and truth held",
    )
    p.add_argument("--out", required=True, metavar="RUN.mcap")
    _add_force(p)
    p.set_defaults(func=cmd_import_csv)

    p = sub.add_parser("export-foxglove", help="one-sample-per-message JSON copy for Foxglove")
    p.add_argument("log", metavar="RUN.mcap")
    p.add_argument("--out", required=True, metavar="PLOT.mcap")
    _add_force(p)
    p.add_argument("--topic", action="append", default=[])
    p.add_argument("--start", type=_seconds, default=None, help="seconds from the log start")
    p.add_argument("--end", type=_seconds, default=None, help="seconds from the log start")
    p.set_defaults(func=cmd_export_foxglove)

    p = sub.add_parser(
        "demo", help="the main job: a recorded self-tuning run, replayed and reported"
    )
    p.add_argument("--out", default="out", metavar="DIR")
    _add_force(p, "the folder DIR (with everything in it)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_demo)
    return parser


def _show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: object = None,
    line: str | None = None,
) -> None:
    """Warnings as one line on stderr, like the errors."""
    print(f"warning: {message}", file=sys.stderr)


def _interrupted(exc: KeyboardInterrupt, outer: BaseException | None = None) -> int:
    """One line for SIGINT / SIGTERM, with what the writers kept (their notes); 130 / 143."""
    from railsim.outputs import exit_status

    status = exit_status(exc)
    notes = [*getattr(exc, "__notes__", ()), *getattr(outer, "__notes__", ())]
    name = "SIGTERM" if status == 143 else "SIGINT"
    print(f"error: interrupted ({name})" + "".join(f"; {n}" for n in notes), file=sys.stderr)
    return status


def _compile_notice(quiet: bool):
    """One line on stderr before the first compilation numba's cache cannot spare (the first
    long run after an install): the pause is otherwise silent. ``--quiet`` drops it, as it
    drops the progress bars."""
    import contextlib

    if quiet:
        return contextlib.nullcontext()
    from railsim.jit import compile_notice

    return compile_notice(
        lambda: print(
            "railsim: compiling numba kernels once (several seconds; later runs load them from "
            "numba's cache) ...",
            file=sys.stderr,
            flush=True,
        )
    )


def main(argv: Sequence[str] | None = None) -> int:
    import os

    # the matrices here are small: a multi-threaded BLAS only adds contention on few cores
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from railsim.outputs import OutputError, interruption, signals_as_interrupts

    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        with warnings.catch_warnings(), signals_as_interrupts():
            warnings.showwarning = _show_warning
            args = build_parser().parse_args(argv)
            with _compile_notice(quiet=getattr(args, "quiet", False)):
                return args.func(args)
    except (UsageError, OutputError) as exc:
        if debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        return _interrupted(exc)
    except BrokenPipeError:
        # the reader of the standard output has gone (``railsim info log | head``): stop
        # quietly, as a tool killed by SIGPIPE does, and keep the exit's flush from failing
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + 13
    except Exception as exc:  # noqa: BLE001 - the CLI's one-line contract
        interrupt = interruption(exc)
        if interrupt is not None:
            return _interrupted(interrupt, exc)
        if debug:
            raise
        from railsim.errors import describe

        print(f"error: {describe(exc)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
