"""`hrftc-gen`: the command line. Each sub-command is a thin layer over one pipeline stage."""

from __future__ import annotations

import argparse
import json
import sys

from . import __version__
from .errors import HrftcError, InputError


def _config(args: argparse.Namespace):
    """The generator config of ``--config`` with ``--robot``/``--joints`` (they replace the
    file's [robot])."""
    from .symbolic.config import load_config, robot_from_file

    joints = getattr(args, "joints", None)
    if joints is not None and getattr(args, "robot", None) is None:
        raise InputError("--joints names the actuated chain of --robot: expected --robot FILE"
                         " with it")
    robot = None
    if getattr(args, "robot", None) is not None:
        names = tuple(j.strip() for j in joints.split(",")) if joints is not None else None
        if names is not None and not all(names):
            raise InputError(f"--joints {joints}: expected joint names separated by commas")
        robot = robot_from_file(args.robot, names)
    return load_config(args.config, robot)


def _a465_config(args: argparse.Namespace, command: str):
    """The generator config of ``--config`` for a command that runs the A465 alone so far."""
    config = _config(args)
    if config.robot is not None:
        raise InputError(f"{args.config}: [robot]: `{command}` runs the A465 only so far;"
                         " another arm is taken by every other command")
    return config


def _generate(args: argparse.Namespace) -> int:
    from .emit.codegen import generate

    config = _config(args)
    out = generate(config, args.out, args.precision)
    arm = "" if config.robot is None else f", {config.plant().name}: {config.n_joints} joints"
    print(f"wrote {out}/ (config {config.sha256()[:12]}, {args.precision} precision{arm})")
    return 0


def _robot_arguments(command: argparse.ArgumentParser) -> None:
    command.add_argument("--robot", metavar="FILE.urdf",
                         help="another arm than the A465: its URDF (docs/model.md)")
    command.add_argument("--joints", metavar="A,B,...",
                         help="the URDF's actuated joints, root first (default: every movable)")


def _fmu(args: argparse.Namespace) -> int:
    from .studies.calibrate import load_threshold
    from .emit.fmu import build_fmus
    from .run.scenario import Detector, FilterStart, Scenario, load_scenario

    config = _a465_config(args, "fmu")
    start, detector = FilterStart(), Detector()
    starts = {"x_hat0": start.x0, "P0": start.P0, "Q0": start.Q0, "R0": start.R0,
              "threshold": load_threshold(args.detector), "warmup": detector.warmup,
              "x0": Scenario.x0}
    if args.check and args.precision != "double":
        raise InputError("--check compares with `simulate`, which runs the double-precision C:"
                         " expected --precision double with --check")
    scenario = load_scenario(args.check) if args.check else None
    for path in build_fmus(config, args.out, starts, args.precision):
        print(f"wrote {path} ({path.stat().st_size // 1024} KB)")
    if scenario is None:
        return 0
    from .run.cosim import TORQUE_TOLERANCE, compare_with_simulate

    report = compare_with_simulate(args.out, config, scenario, starts["threshold"])
    for name, problems in report["validation"].items():
        print(f"fmpy validate_fmu {name}: " + ("; ".join(problems) if problems else "no problem"))
    span = ("the whole run" if not report["recoveries"] else
            f"the run up to {report['compared_until']:.3f} s (hrftc_step first recovered its"
            f" state at {report['first_recovery']:.3f} s, {report['recoveries']} recoveries in"
            " all; `simulate` runs the controller's step, which has no recovery, so the runs"
            " part there)")
    print(f"{scenario.name}: the two FMUs in an fmpy master loop against `simulate` over {span}:"
          f" largest torque difference {report['max_torque_difference']:.3g} (tolerance"
          f" {TORQUE_TOLERANCE:g}), largest state difference"
          f" {report['max_state_difference']:.3g}, alarms"
          f" {'identical' if report['alarms_identical'] else 'DIFFERENT'}")

    def when(t):
        return "none" if t is None else f"{t:.3f} s"

    for j, (a, b) in enumerate(zip(report["first_alarm_fmu"], report["first_alarm_simulate"])):
        print(f"  actuator {j + 1}: first alarm {when(a)} (FMUs), {when(b)} (simulate)")
    print("check passed: the FMUs compute what simulate computes" if report["passed"] else
          "check FAILED: " + "; ".join(report["failures"]))
    return 0 if report["passed"] else 1


def _verify(args: argparse.Namespace) -> int:
    from .emit.verify import format_report, verify_folder

    report = verify_folder(args.folder, samples=args.samples, seed=args.seed)
    if args.json:
        print(json.dumps(report.as_dict(), indent=2))
    else:
        print(format_report(report))
    return 0 if report.passed else 1


def _report_file(args: argparse.Namespace):
    """``--out FILE`` of a command that reports, checked before the command does its work."""
    from pathlib import Path

    from .files import check_writable_file

    out = Path(args.out) if args.out else None
    if out is not None:
        check_writable_file(out)
    return out


def _report(report: dict, out, as_json: bool, formatted) -> None:
    """Write ``report`` as JSON to ``out`` (if any); print it as JSON or as ``formatted`` text."""
    from .files import write_file

    text = json.dumps(report, indent=2) + "\n"
    if out is not None:
        write_file(out, text.encode())
    if as_json:
        print(text, end="")
    else:
        print(formatted(report))


def _bench(args: argparse.Namespace) -> int:
    from .studies.bench import bench, format_bench

    out = _report_file(args)
    _report(bench(_config(args), quick=args.quick), out, args.json, format_bench)
    return 0


def _simulate(args: argparse.Namespace) -> int:
    from .run.batch import simulation_engine
    from .studies.calibrate import load_threshold
    from .run.scenario import load_scenario
    from .run.sim import CLOSED_LOOP_ESTIMATORS, check_run_folder, simulate_to_folder

    config = _config(args)
    scenario = load_scenario(args.scenario, config.n_joints)
    if args.seed is not None:
        from dataclasses import replace
        scenario = replace(scenario, seed=args.seed)
    threshold = (scenario.detector.threshold if scenario.detector.threshold is not None
                 else load_threshold(args.detector))
    out = args.out or default_run_folder(scenario.name, args)
    closed_loop = args.controller != "feedforward"
    if closed_loop and args.estimator not in CLOSED_LOOP_ESTIMATORS:
        raise InputError(f"--estimator {args.estimator}: expected one of"
                         f" {', '.join(CLOSED_LOOP_ESTIMATORS)} with --controller"
                         f" {args.controller} (the controller needs the estimated losses)")
    check_run_folder(out)
    engine = simulation_engine(args.backend, config)
    summary = simulate_to_folder(engine, config, scenario, args.controller, args.estimator,
                                 threshold, backend=args.backend, out_dir=out,
                                 plots=not args.no_plots)
    print(format_run(summary))
    print(f"wrote {out}/")
    # A run the C stopped wrote what it simulated, but not the run asked for: a finding (1),
    # as verify's mismatch is, not a usage error (2).
    return 1 if "stopped" in summary else 0


def default_run_folder(scenario: str, args: argparse.Namespace) -> str:
    """``results/<scenario>/`` for the default run (feed-forward, AJUKF, C, the scenario's
    seed), else named after what differs (``results/paper-table2-hrftc/``,
    ``...-hinf-jukf-symbolic-seed5/``): a run never replaces another setup's."""
    differs = [args.controller if args.controller != "feedforward" else "",
               args.estimator if args.estimator != "ajukf" else "",
               args.backend if args.backend != "c" else "",
               f"seed{args.seed}" if args.seed is not None else ""]
    return "results/" + "-".join([scenario] + [part for part in differs if part])


def _shown(value, fmt: str) -> str:
    """``value`` formatted, or "-" when the run had nothing to measure it on (null)."""
    return "-" if value is None else format(value, fmt)


def format_run(summary: dict) -> str:
    lines = [f"{summary['scenario']}: {summary['controller']} with {summary['estimator']} on the"
             f" {summary['backend']} backend, threshold {summary['threshold']:.4g}",
             f"{'actuator':>8} {'fault at':>9} {'loss':>6} {'detected':>9} {'delay ms':>9}"
             f" {'estimate':>9} {'false alarm':>12}"]
    stopped = summary.get("stopped")
    if stopped:
        lines.insert(1, f"STOPPED at {stopped['time']:g} s of {stopped['duration']:g} s (sample"
                        f" {stopped['sample']}): {stopped['reason']}; what follows is of the"
                        " samples before")
    for a in summary["actuators"]:
        delay = a["detection_delay"] * 1000 if a["detection_delay"] is not None else None
        lines.append(f"{a['index']:>8} {_shown(a['fault_time'], '9.3f')}"
                     f" {_shown(a['fault_loss'], '6.3f')} {_shown(a['detected_time'], '9.3f')}"
                     f" {_shown(delay, '9.0f')} {_shown(a['estimated_loss'], '9.4f')}"
                     f" {'YES' if a['false_alarm'] else 'no':>12}")
    e, h = summary["estimation"], summary["health"]
    if e["position_rms_after_2s"] is not None:
        lines.append("position error RMS after 2 s: "
                     + ", ".join(f"{v:.2e}" for v in e["position_rms_after_2s"])
                     + f" rad; {100 * e['fraction_within_3sigma_after_2s']:.2f} % of samples"
                       " within 3 sigma of the measurement noise")
    lines.append(f"health: finite {h['finite']}, P positive definite {h['P_positive_definite']},"
                 f" Cholesky guards fired {h['guards']['cholesky_P'] + h['guards']['cholesky_Pyy']}")
    if any(h["gated"]) or any(h["not_delivered"]):
        lines.append(f"measurement channels theta1..omega3: samples gated {h['gated']},"
                     f" not delivered {h['not_delivered']}")
    control = summary.get("control")
    if control and control["tracking_rms_after_warmup"] is not None:
        lines.append(f"tracking RMS after the warm-up {control['tracking_rms_after_warmup']:.4f}"
                     f" rad, effort {control['effort_after_warmup']:.4g}, phi1 min"
                     f" {control['phi1_min_after_warmup']:.3f}")
        for f in control["faults"]:
            recovery = (f"{1000 * f['recovery_time']:.0f} ms" if f["recovery_time"] is not None
                        else "not within the run")
            lines.append(f"  fault {f['actuator']} at {f['time']:g} s: tracking RMS next second"
                         f" {_shown(f['tracking_rms_next_second'], '.4f')} rad, recovered in"
                         f" {recovery}")
    return "\n".join(lines)


def _calibrate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .studies.calibrate import calibrate, validate
    from .studies.campaign import load_spec
    from .files import check_writable_file, write_file

    config = _config(args)
    if config.robot is not None and args.validate:
        raise InputError("--validate runs the A465's paper scenarios: expected no --validate"
                         " with another arm (its faults are in a family campaign's runs)")
    out = Path(args.out)
    check_writable_file(out)
    spec = load_spec(args.campaign, config.n_joints)
    folder = Path(args.campaign_out or Path("results") / "campaigns" / f"{spec.name}-calibration")
    result = calibrate(spec, args.false_alarm_rate, folder, hours=args.hours,
                       confidence=args.confidence, config=config, workers=args.workers,
                       scheduler=args.scheduler, progress=not args.no_progress)
    if args.validate:
        result["validation"] = validate(args.validate, result["threshold"], config=config,
                                        workers=args.workers)
    write_file(out, (json.dumps(result, indent=2) + "\n").encode())
    print(f"{result['runs']} healthy runs of {spec.name} ({result['hours']:.3g} hours armed):"
          f" threshold {result['threshold']:g}: {result['runs_alarmed']} runs alarmed,"
          f" {result['rate']:.3g} false alarms an hour, at most {result['rate_upper']:.3g} at"
          f" {100 * result['confidence']:g} % confidence (asked: {args.false_alarm_rate:g});"
          f" wrote {out}")
    for name, row in result.get("validation", {}).get("scenarios", {}).items():
        delay = "-" if row["max_delay"] is None else f"{1000 * row['max_delay']:.0f} ms"
        print(f"  {name}: {row['runs']} runs, false alarms in {row['runs_with_false_alarm']},"
              f" {row['within_50ms']} of {row['faults']} faults within 50 ms, missed"
              f" {row['missed']}, max delay {delay}, max loss error {row['max_loss_error']:.4f}")
    return 0


def _soak(args: argparse.Namespace) -> int:
    from .run.backends import engine_for
    from .studies.calibrate import load_threshold
    from .studies.soak import SoakPlan, soak

    config = _config(args)
    threshold = load_threshold(args.detector)
    out = _report_file(args)
    engine = engine_for(args.backend, config)

    def progress(done: int, total: int) -> None:
        if sys.stderr.isatty():
            print(f"\r{100 * done / total:5.1f} % of {total} steps", end="", file=sys.stderr)

    report = soak(engine, config, args.duration, args.seed, threshold=threshold,
                  law=args.controller, estimator=args.estimator,
                  plan=SoakPlan(noise_levels=(SoakPlan.noise_levels[0], args.noise_max),
                                velocity_spikes=not args.no_velocity_spikes),
                  progress=progress)
    if sys.stderr.isatty():
        print(file=sys.stderr)
    _report(report, out, args.json, format_soak)
    healthy = report["nonfinite_samples"] == 0 and report["P"]["positive_definite"]
    return 0 if healthy else 1


def _campaign(args: argparse.Namespace) -> int:
    from pathlib import Path

    if args.action:
        if args.action[0] != "report" or len(args.action) != 2 or args.spec:
            raise InputError("expected `campaign --spec FILE [options]` or"
                             " `campaign report DIR`")
        from .studies.campaign_report import write_report

        written = write_report(Path(args.action[1]))
        print(f"wrote {written}")
        return 0
    if not args.spec:
        from .studies.campaign import PACKAGED_CAMPAIGNS
        raise InputError(f"--spec: expected a campaign spec ({', '.join(PACKAGED_CAMPAIGNS)}"
                         " or a .toml file)")
    from .studies.calibrate import load_threshold
    from .studies.campaign import load_spec, run_campaign

    config = _config(args)
    spec = load_spec(args.spec, config.n_joints)
    if spec.threshold is None:
        from dataclasses import replace
        spec = replace(spec, threshold=load_threshold(args.detector))
    out = Path(args.out or Path("results") / "campaigns" / spec.name)
    print(f"campaign {spec.name}: {spec.runs} runs in {spec.chunks} chunks of {spec.chunk},"
          f" into {out}/", file=sys.stderr)
    table = run_campaign(spec, out, config, workers=args.workers, scheduler=args.scheduler,
                         progress=not args.no_progress)
    print(f"wrote {table} ({spec.runs} runs)")
    return 0


def format_soak(r: dict) -> str:
    g, e = r["guards"], r["events"]
    return "\n".join([
        f"soak {r['duration']:g} s (seed {r['seed']}, {r['law']} with {r['estimator']}"
        f"{'' if r['velocity_spikes'] else ', no velocity spikes'}, noise up to"
        f" {r['noise_levels'][1]:g}):"
        f" {r['steps']} steps in {r['wall_time_s']:g} s; {e['faults']} loss changes,"
        f" {e['noise_changes']} noise changes, {e['sensor_glitches']} sensor glitches",
        f"non-finite samples {r['nonfinite_samples']}; P positive definite"
        f" {r['P']['positive_definite']} (least eigenvalue"
        f" {_shown(r['P']['min_eigenvalue'], '.3g')})",
        f"guards: Cholesky pivots raised P {g['cholesky_P']}, Pyy {g['cholesky_Pyy']};"
        f" samples gated per channel {g['gated']}, not delivered {g['not_delivered']}",
        f"max |rho_hat - rho| {_shown(r['loss_error_after_settling']['max'], '.4f')} once"
        " settled"
        f" ({r['loss_error_after_settling']['settle']:g} s after a change); tracking error max"
        f" {_shown(r['tracking_error']['max'], '.4f')} rad,"
        f" RMS {_shown(r['tracking_error']['rms'], '.4f')} rad;"
        f" alarm samples on healthy actuators {r['alarm_samples_on_healthy_actuators']}",
        f"largest loss jump on a healthy actuator"
        f" {_shown(r['largest_jump_on_healthy_actuator']['size'], '.4f')}"
        + (f" at {r['largest_jump_on_healthy_actuator']['at']:g} s"
           if r['largest_jump_on_healthy_actuator']['at'] is not None else ""),
    ])


def _number(convert, inside, expected: str):
    """An argparse type: ``convert(text)`` when ``inside`` holds for it, else "expected ...";
    text that does not convert at all is refused the same way."""
    def parse(text: str):
        try:
            value = convert(text)
        except ValueError:
            value = None
        if value is None or not inside(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value
    return parse


_probability = _number(float, lambda v: 0 < v < 1, "a number in (0, 1)")
_noise_level = _number(float, lambda v: 1e-6 <= v <= 1e-2, "a variance in [1e-6, 1e-2]")
_rate = _number(float, lambda v: 0 < v <= 1e6, "a rate per hour in (0, 1e6]")
_hours = _number(float, lambda v: 0 < v <= 1e4, "a number of hours in (0, 1e4]")
_positive_int = _number(int, lambda v: v >= 1, "a positive integer")
_seed = _number(int, lambda v: 0 <= v < 2 ** 32, "an integer in 0..4294967295")
# at most 100,000 random points per function (about 1 GB for the filters' inputs)
_verify_samples = _number(int, lambda v: 1 <= v <= 100_000, "an integer in 1..100000")
_soak_seconds = _number(float, lambda v: 1 <= v <= 86_400,
                        "a number of seconds in [1, 86400] (one second to a day)")


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors on one line like every other error of the tool (the usage it
    would print first is one --help away)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def parser() -> argparse.ArgumentParser:
    top = _Parser(
        prog="hrftc-gen",
        description="Hybrid robust fault-tolerant control of the A465 arm: CasADi model to"
                    " verified C99.")
    top.add_argument("--version", action="version", version=f"hrftc-gen {__version__}")
    commands = top.add_subparsers(dest="command", required=True, metavar="COMMAND")

    gen = commands.add_parser("generate", help="emit the C sources (default into generated/)")
    gen.add_argument("--config", metavar="FILE", help="TOML file overriding the defaults")
    gen.add_argument("--out", metavar="DIR", default="generated", help="output folder")
    gen.add_argument("--precision", choices=("double", "single"), default="double",
                     help="hrftc_real of the emitted C (default double)")
    _robot_arguments(gen)
    gen.set_defaults(run=_generate)

    fmu = commands.add_parser("fmu", help="FMI 2.0 co-simulation FMUs of the controller and the"
                                          " arm (needs fmpy for the FMI headers)")
    fmu.add_argument("--config", metavar="FILE", help="TOML file overriding the defaults")
    fmu.add_argument("--out", metavar="DIR", default="fmu", help="output folder (default fmu/)")
    fmu.add_argument("--precision", choices=("double", "single"), default="double",
                     help="hrftc_real of the compiled C (default double)")
    fmu.add_argument("--detector", metavar="FILE",
                     help="a calibrate output for the threshold's start value (default: the"
                          " packaged calibration)")
    fmu.add_argument("--check", metavar="SCENARIO",
                     help="then validate both FMUs with fmpy and run them in closed loop on"
                          " SCENARIO (a name or a file) against `simulate`; exit 1 on a"
                          " mismatch")
    fmu.set_defaults(run=_fmu)

    ver = commands.add_parser("verify", help="compile the C and compare it with the symbolic"
                                             " model; exit 1 on any mismatch")
    ver.add_argument("--folder", "--out", metavar="DIR", dest="folder", default="generated",
                     help="the generated folder to verify (default generated/; --out is the"
                          " older spelling)")
    ver.add_argument("--samples", metavar="N", type=_verify_samples, default=1000,
                     help="random points per function, 1 to 100000 (plus a 10 s trajectory);"
                          " default 1000")
    ver.add_argument("--seed", type=_seed, default=0, help="seed of the random points")
    ver.add_argument("--json", action="store_true", help="print the report as JSON")
    ver.set_defaults(run=_verify)

    from .studies.campaign import PACKAGED_CAMPAIGNS
    from .run.scenario import PACKAGED as PACKAGED_SCENARIOS
    from .run.sim import CONTROLLERS, ESTIMATORS
    sim = commands.add_parser("simulate", help="run a scenario: the arm, its faults and noise,"
                                               " the filter and the detector")
    sim.add_argument("--scenario", required=True, metavar="NAME|FILE",
                     help=f"a packaged scenario ({', '.join(PACKAGED_SCENARIOS)}) or a TOML"
                          " file")
    sim.add_argument("--backend", choices=("c", "symbolic"), default="c")
    sim.add_argument("--controller", choices=CONTROLLERS, default="feedforward",
                     help="hrftc: H-infinity, switched to NTSM-FTC on a fault; hinf, ntsm-ftc,"
                          " smc-ftc: one law throughout; feedforward (default): open loop on"
                          " the reference's inverse dynamics")
    sim.add_argument("--estimator", choices=ESTIMATORS, default="ajukf")
    sim.add_argument("--out", metavar="DIR",
                     help="output folder (default results/<scenario>/, with -<controller>,"
                          " -<estimator>, -<backend>, -seed<N> added for what is not the"
                          " default)")
    sim.add_argument("--no-plots", action="store_true", help="skip figures/*.png")
    sim.add_argument("--seed", type=_seed, help="override the scenario's seed")
    sim.add_argument("--config", metavar="FILE", help="generator config (as for generate)")
    _robot_arguments(sim)
    sim.add_argument("--detector", metavar="FILE",
                     help="threshold file from `calibrate` (default: the packaged calibration)")
    sim.set_defaults(run=_simulate)

    cal = commands.add_parser("calibrate", help="detection threshold for a false-alarm rate"
                                                " per hour, from healthy Monte-Carlo runs")
    cal.add_argument("--campaign", metavar="NAME|FILE", default="generalisation-healthy-tuning",
                     help="the healthy runs: a family spec without faults (default"
                          " generalisation-healthy-tuning, the tuning seeds)")
    cal.add_argument("--false-alarm-rate", metavar="P", type=_rate, default=10.0,
                     help="false alarms an hour of healthy operation the threshold allows at"
                          " the confidence (default 10: what the packaged filter can reach)")
    cal.add_argument("--confidence", metavar="C", type=_probability, default=0.95,
                     help="confidence of the rate's upper bound (default 0.95)")
    cal.add_argument("--hours", metavar="H", type=_hours,
                     help="hours of healthy runs armed (default: 5, or what the rate needs"
                          " without an alarm, -ln(1 - C) / P, if more)")
    cal.add_argument("--validate", metavar="N", type=_positive_int,
                     help="then run N fresh seeds of the paper's fault scenarios at the"
                          " threshold")
    cal.add_argument("--workers", type=_positive_int,
                     help="processes for the runs (threads for the validation; default: all"
                          " cores)")
    cal.add_argument("--config", metavar="FILE", help="generator config (as for generate)")
    _robot_arguments(cal)
    cal.add_argument("--out", metavar="FILE", default="detector.json",
                     help="where to write the threshold and its statistics")
    cal.add_argument("--campaign-out", metavar="DIR",
                     help="the runs' folder (default results/campaigns/<name>-calibration/)")
    cal.add_argument("--scheduler", metavar="ADDRESS",
                     help="run on this dask.distributed scheduler")
    cal.add_argument("--no-progress", action="store_true", help="no progress bar")
    cal.set_defaults(run=_calibrate)

    ben = commands.add_parser("bench", help="per-step timings of the generated C, CasADi,"
                                            " filterpy and numpy side by side; footprint")
    ben.add_argument("--json", action="store_true", help="print the report as JSON")
    ben.add_argument("--quick", action="store_true",
                     help="fewer calls and trials, the -O2 build alone; the same instruction"
                          " counts")
    ben.add_argument("--config", metavar="FILE", help="generator config (as for generate)")
    _robot_arguments(ben)
    ben.add_argument("--out", metavar="FILE", help="also write the JSON report there")
    ben.set_defaults(run=_bench)

    soak_ = commands.add_parser("soak", help="a long closed-loop run under random faults, noise"
                                             " changes and sensor glitches, checked for health")
    soak_.add_argument("--duration", metavar="S", type=_soak_seconds, default=3600.0,
                       help="simulated seconds, 1 to 86400 (default 3600: 3.6 million steps)")
    soak_.add_argument("--seed", type=_seed, default=1, help="draws the events and the noise")
    soak_.add_argument("--controller", choices=CONTROLLERS[1:], default="hrftc")
    soak_.add_argument("--estimator", choices=("ajukf", "jukf"), default="ajukf")
    soak_.add_argument("--backend", choices=("c", "symbolic"), default="c")
    soak_.add_argument("--config", metavar="FILE", help="generator config (as for generate)")
    _robot_arguments(soak_)
    soak_.add_argument("--detector", metavar="FILE", help="threshold file from `calibrate`")
    soak_.add_argument("--noise-max", metavar="V", type=_noise_level, default=1e-5,
                       help="largest process and measurement noise variance drawn (default"
                            " 1e-5, the paper's, for which the threshold is calibrated)")
    soak_.add_argument("--no-velocity-spikes", action="store_true",
                       help="spikes on the angle sensors only (a velocity spike within a"
                            " loss's reach reads as a loss jump)")
    soak_.add_argument("--json", action="store_true", help="print the report as JSON")
    soak_.add_argument("--out", metavar="FILE", help="also write the JSON report there")
    soak_.set_defaults(run=_soak)

    camp = commands.add_parser(
        "campaign", help="Monte-Carlo study over fault size, fault time and noise (one row per"
                         " run); `campaign report DIR` draws its maps")
    camp.add_argument("action", nargs="*", metavar="report DIR",
                      help="draw the maps and the summary of a finished campaign folder")
    camp.add_argument("--spec", metavar="NAME|FILE",
                      help=f"a packaged spec ({', '.join(PACKAGED_CAMPAIGNS)}) or a TOML file")
    camp.add_argument("--out", metavar="DIR",
                      help="campaign folder (default results/campaigns/<name>/); a folder of"
                           " the same campaign is resumed")
    camp.add_argument("--workers", type=_positive_int,
                      help="local processes (default: all cores)")
    camp.add_argument("--scheduler", metavar="ADDRESS",
                      help="run the chunks on this dask.distributed scheduler instead")
    camp.add_argument("--config", metavar="FILE", help="generator config (as for generate)")
    _robot_arguments(camp)
    camp.add_argument("--detector", metavar="FILE",
                      help="threshold file from `calibrate` when the spec has no threshold")
    camp.add_argument("--no-progress", action="store_true", help="no progress bar")
    camp.set_defaults(run=_campaign)
    return top


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return args.run(args)
    except HrftcError as exc:
        print(f"hrftc-gen {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
