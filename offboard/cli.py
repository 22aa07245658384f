"""``offboard`` command line: fly, check and demo (the companion), upload (a ground
station's mission), evaluate, campaign, tune, plot and bench (the lab), profile --schema
(every profile key).

Exit codes: 0 success, 2 bad input (a message names the file, key or option), 1 other
failures.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from offboard.config.schema import ConfigError
from offboard.control.cascade import CONTROLLERS
from offboard.control.velocity_blend import DEFAULT_VELOCITY_CROSSOVER_RAD_S


def _connection(text: str) -> str:
    """A connection in any form MAVSDK, pymavlink or MAVProxy takes, as our canonical URL
    (``offboard.mavlink.url``); a bad one is a one-line error naming it."""
    from offboard.mavlink.url import LinkUrlError, parse_url

    try:
        return str(parse_url(text))
    except LinkUrlError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


EXIT_CODES = ("exit codes: 0 success (fly: the flight done, landed and disarmed; check: it "
              "would start), 1 the flight ended otherwise (failsafe, aborted, yielded, "
              "failed: the reason on stderr) or another failure, 2 bad input (a message "
              "names the file, key or option)")


def _seeds(text: str) -> list[int]:
    """``3`` -> seeds 0, 1, 2; ``4,7`` -> seeds 4 and 7."""
    try:
        if "," in text:
            return [int(s) for s in text.split(",") if s]
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--seeds takes a count or a comma list, got {text!r}") from None
    if not 1 <= n <= 1000:
        raise argparse.ArgumentTypeError(f"--seeds {n} is out of range (1 .. 1000)")
    return list(range(n))


TELEMETRY_TIMEOUT_RANGE_S = (0.02, 1.0)


def _telemetry_timeout(text: str) -> float:
    """``--telemetry-timeout-s``: seconds, within TELEMETRY_TIMEOUT_RANGE_S."""
    lo, hi = TELEMETRY_TIMEOUT_RANGE_S
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"takes seconds, got {text!r}") from None
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"{value:g} s is out of range ({lo:g} .. {hi:g} s)")
    return value


def _controllers(text: str) -> list[str]:
    names = [c.strip() for c in text.split(",") if c.strip()]
    bad = [c for c in names if c not in CONTROLLERS]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"--controllers: unknown {', '.join(bad) or '(empty)'} (allowed: "
            f"{', '.join(CONTROLLERS)})")
    return names


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"offboard (aneso-offboard) {version('aneso-offboard')}"
    except PackageNotFoundError:  # (run from a checkout that was never installed)
        return "offboard (aneso-offboard, not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="offboard", description=__doc__.splitlines()[0],
                                     epilog=EXIT_CODES)
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True)

    ev = sub.add_parser("evaluate", help="reproduce Table I / Figs. 4-7 in closed-loop simulation")
    ev.add_argument("--profile", default="mission_profiles/aggressive_circle.toml",
                    help="the mission profile simulated (default: %(default)s, the paper's "
                    "2 g circle)")
    ev.add_argument("--seeds", type=_seeds, default=[0, 1, 2],
                    help="number of seeds (0..N-1) or a comma list (default 3)")
    ev.add_argument("--controllers", type=_controllers, default=list(CONTROLLERS),
                    help=f"comma list of {', '.join(CONTROLLERS)}")
    ev.add_argument("--gains", metavar="FILE", help="controller TOML over the default gains "
                    "(e.g. offboard tune's output)")
    ev.add_argument("--json", metavar="OUT", help="write the summary JSON here")
    ev.add_argument("--plots", metavar="DIR", help="write the figures (PNG) here (first seed)")

    common = argparse.ArgumentParser(add_help=False)  # fly and check: the vehicle, the plan
    common.add_argument("--connect", default="udpin://0.0.0.0:14540", type=_connection,
                        help="udpin://HOST:PORT, udpout://HOST:PORT, tcp://HOST:PORT, "
                        "serial:///dev/ttyAMA0:921600, or as MAVSDK, pymavlink and MAVProxy "
                        "write them (udpin://:14540, udpin:0.0.0.0:14540, /dev/ttyAMA0,921600)"
                        " (default: %(default)s, PX4's offboard port)")
    common.add_argument("--profile", default="hover",
                        help="a mission profile: a TOML file or a shipped profile's name "
                        "(hover, px4_sitl/circle_05g, aggressive_circle: the paper's 2 g "
                        "circle at 14.3 m/s, ...) (default: %(default)s, 10 s at 10 m)")
    common.add_argument("--controller", choices=CONTROLLERS, default="proposed",
                        help="the position controller (default: %(default)s, ANESO)")
    common.add_argument("--gains", metavar="FILE", help="controller TOML over the default "
                        "gains (e.g. offboard tune's output)")
    common.add_argument("--mass-kg", type=float, help="vehicle mass in kg (overrides "
                        "--airframe and the profile's [airframe])")
    common.add_argument("--startup-timeout-s", type=float, default=180.0, metavar="S",
                        help="how long to wait for the autopilot to boot and its estimator "
                        "to have a position (default 180)")
    common.add_argument("--telemetry-timeout-s", type=_telemetry_timeout, default=0.1,
                        metavar="S", help="the watchdog: telemetry (position, attitude) "
                        "older than this in flight is a failsafe, hold and land; the IMU's "
                        "limit is twice it (default: %(default)g; a simulator on a shared "
                        "computer may need more: its clock stalls)")
    common.add_argument("--airframe", metavar="FILE",
                        help="TOML file with an [airframe] table (mass_kg, "
                        "drag_coefficient_n_s2_m2); default: the profile's [airframe]")
    common.add_argument("--rate-hz", type=float, default=250.0,
                        help="setpoint rate cap, Hz (default: %(default)g)")
    common.add_argument("--velocity-crossover-rad-s", type=float, metavar="K",
                        help="the velocity flown is the autopilot's above K rad/s and its "
                        "position's rate of change below (its estimator's velocity and "
                        "position disagree); 0 = its velocity as sent (default: the "
                        "profile's [estimator], else "
                        f"{DEFAULT_VELOCITY_CROSSOVER_RAD_S:g})")
    common.add_argument("--log-dir", default="logs",
                        help="where the .tlog and the trace go (default: %(default)s)")
    common.add_argument("--configure", action="store_true",
                        help="set the autopilot parameters offboard flight needs (ArduPilot: "
                        "GUID_OPTIONS bit 3, ATC_ANGLE_BOOST 0, ATC_ACCEL_R/P_MAX 0; both: "
                        "the setpoint timeout to 0.3 s); check: only report them")
    common.add_argument("--system-id", type=int, default=1,
                        help="the vehicle's MAVLink system id; ours is the same, component "
                        "191 (default: %(default)s)")
    common.add_argument("--signing-key", help="MAVLink 2 signing key file (32 bytes or 64 hex)")
    common.add_argument("--json", metavar="OUT", help="write the summary here")
    common.add_argument("--backend", choices=("pymavlink", "mavsdk"), default="pymavlink",
                        help="MAVLink stack: this project's (default) or MAVSDK's offboard "
                        "plugin (MAVSDK: no .tlog, as MAVSDK does not hand over the raw "
                        "traffic, and no MAVLink signing: --signing-key is refused with it)")

    ch = sub.add_parser("check", parents=[common], epilog=EXIT_CODES,
                        help="everything fly checks before arming, against the live "
                        "autopilot, without arming (exit 0: the flight would start)")
    ch.set_defaults(dry_run=True)

    fl = sub.add_parser("fly", parents=[common], epilog=EXIT_CODES,
                        help="fly a profile on a PX4/ArduPilot vehicle over MAVLink")
    fl.set_defaults(dry_run=False)
    fl.add_argument("--dry-run", action="store_true",
                    help="as `offboard check`: run every pre-arm check, do not arm")
    fl.add_argument("--restore-params", action="store_true",
                    help="at exit, write back every parameter --configure changed")
    fl.add_argument("--no-land-on-failsafe", action="store_true",
                    help="after a failsafe hold, stay in hold instead of landing")
    fl.add_argument("--await-upload", action="store_true",
                    help="wait for a ground station to upload a mission (MAVLink mission "
                    "protocol, component 191) and fly it on MAV_CMD_MISSION_START")
    fl.add_argument("--mission-from-autopilot", action="store_true",
                    help="fly the mission stored on the autopilot (uploaded to it by "
                    "QGroundControl or Mission Planner as usual), read over the vehicle "
                    "link and flown as one smooth trajectory; the autopilot's mission is "
                    "not changed")
    fl.add_argument("--pilot-engaged", action="store_true",
                    help="the pilot takes off in any mode and starts the flight by switching "
                    "to OFFBOARD (PX4) / GUIDED (ArduPilot) in the air: the companion streams "
                    "a hold until then, flies from where the vehicle is, goes back to waiting "
                    "when the pilot switches away (a switch back resumes the track), and "
                    "ends in the autopilot's hold; it never arms, takes off or lands")
    fl.add_argument("--start-on-upload", action="store_true",
                    help="with --await-upload: fly the mission as soon as it is accepted")
    fl.add_argument("--gcs-connect", metavar="URL", type=_connection,
                    help="serve ground stations on this link (e.g. udpin://0.0.0.0:14551) "
                    "instead of the vehicle link: uploads, and pause/continue, land and "
                    "return-to-launch commands addressed to the companion (component 191)")
    fl.add_argument("--gcs-system-id", type=int, action="append", metavar="N",
                    help="ground-station system id allowed to upload and command (repeat; "
                    "default 255)")
    fl.add_argument("--allow-upload-in-flight", action="store_true",
                    help="accept a new upload (or a clear) while the vehicle flies the "
                    "last one (default: refused with MAV_MISSION_DENIED until it is down)")
    fl.add_argument("--upload-timeout-s", type=float, help="give up waiting (default never)")

    pr = sub.add_parser("profile", help="mission profiles: --schema prints every key "
                        "(type, unit, allowed range, default, meaning) as Markdown")
    pr.add_argument("--schema", action="store_true", required=True,
                    help="print the profile schema, rendered from its Field tables")

    up = sub.add_parser("upload", help="upload a .plan or .waypoints mission to the companion")
    up.add_argument("--connect", required=True, type=_connection,
                    help="how to reach the companion, e.g. udpout://10.0.0.2:14551")
    up.add_argument("file", help="QGroundControl .plan or QGC WPL 110 .waypoints")
    up.add_argument("--target-system", type=int, default=1,
                    help="the companion's system id, the vehicle's (default: %(default)s)")
    # 191 MAV_COMP_ID_ONBOARD_COMPUTER, typed in: parsing arguments imports no pymavlink
    up.add_argument("--target-component", type=int, default=191,
                    help="the companion's component id (default: %(default)s, "
                    "MAV_COMP_ID_ONBOARD_COMPUTER)")
    up.add_argument("--system-id", type=int, default=255, help="our (ground station) id")
    up.add_argument("--signing-key", help="MAVLink 2 signing key file (32 bytes or 64 hex)")
    up.add_argument("--timeout-s", type=float, default=1.5,
                    help="re-send after this many seconds without an answer (default: "
                    "%(default)g)")
    up.add_argument("--retries", type=int, default=5,
                    help="sends of one message before giving up (default: %(default)s)")

    de = sub.add_parser("demo", help="fly a profile on the bundled plant over real MAVLink")
    de.add_argument("--profile", default="mission_profiles/aggressive_circle.toml",
                    help="the profile flown on the plant (default: %(default)s)")
    de.add_argument("--flavor", choices=("px4", "ardupilot"), default="px4",
                    help="which autopilot the plant speaks as (default: %(default)s)")
    de.add_argument("--controller", choices=CONTROLLERS, default="proposed",
                    help="the position controller (default: %(default)s, ANESO)")
    de.add_argument("--log-dir", default="logs",
                    help="where the .tlog and the trace go (default: %(default)s)")
    de.add_argument("--seed", type=int, default=0,
                    help="the plant's noise and wind seed (default: %(default)s)")
    de.add_argument("--json", metavar="OUT", help="write the flight summary here")
    de.add_argument("--backend", choices=("pymavlink", "mavsdk"), default="pymavlink",
                    help="the companion's MAVLink stack (default: %(default)s)")

    tu = sub.add_parser("tune", help="tune controller gains with Optuna on Dask: every "
                        "controller the same trials, seeds and constraints")
    tu.add_argument("spec", help="tuning TOML (see offboard/lab/tune.py)")
    tu.add_argument("--scheduler", metavar="ADDR", help="a Dask scheduler (default: local)")
    tu.add_argument("--workers", type=int, help="local worker processes (default: all cores)")

    ca = sub.add_parser("campaign", help="Monte Carlo study over profiles x regimes x "
                        "controllers x seeds on Dask (local worker processes or a cluster)")
    ca.add_argument("spec", help="campaign TOML (see offboard/lab/campaign.py)")
    ca.add_argument("--scheduler", metavar="ADDR",
                    help="a Dask scheduler, e.g. tcp://10.0.0.5:8786 (default: a local "
                    "cluster of worker processes)")
    ca.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    ca.add_argument("--report", metavar="DIR",
                    help="write report.md (paired ratios, bootstrap CIs) and the regime map")
    ca.add_argument("--report-only", action="store_true",
                    help="do not run: report what the store holds")

    pl = sub.add_parser("plot", help="draw the evaluate figures from a flight's trace")
    pl.add_argument("log", help="a flight trace, logs/flight-*.csv")
    pl.add_argument("--out", default=None, help="output folder (default: next to the log)")
    pl.add_argument("--label", default="proposed", help="controller name for the legend")

    be = sub.add_parser("bench", help="benchmark the per-tick paths (JSON out)")
    be.add_argument("--json", metavar="OUT", help="write the results JSON here")
    be.add_argument("--repeat", type=int, default=2000, help="samples per micro-benchmark")
    be.add_argument("--sim-seconds", type=float, default=5.0,
                    help="simulated seconds for the real-time-factor measurement")
    be.add_argument("--campaign", action="store_true",
                    help="also measure campaign throughput on Dask (campaign_runs_per_s_1, "
                    "campaign_runs_per_s_all)")
    be.add_argument("--mavlink", action="store_true",
                    help="also fly the hover profile over MAVLink once per backend "
                    "(pymavlink, mavsdk) and report setpoint rate and e2e latency")
    return parser


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from offboard.lab.evaluate import evaluate, format_table, write_json
    from offboard.lab.plots import write_plots

    first_seed = args.seeds[0]
    traces = {}

    def keep(run) -> None:
        if run.seed == first_seed:
            traces[run.controller] = run.trace

    summary, _ = evaluate(args.profile, args.seeds, args.controllers, on_run=keep,
                          gains=args.gains)
    print(format_table(summary))
    if args.json:
        write_json(summary, args.json)
        print(f"\nwrote {args.json}")
    if args.plots:
        paths = write_plots(traces, args.plots, f"({summary['profile']}, seed {first_seed})")
        print(f"wrote {len(paths)} figures to {args.plots}")
    return 0


def _cmd_campaign(args: argparse.Namespace) -> int:
    from offboard.lab.campaign import load_campaign, run_campaign, terminal_progress

    campaign = load_campaign(args.spec)
    if not args.report_only:
        runs = campaign.runs()
        print(f"campaign {campaign.name}: {len(runs)} runs ({len(campaign.profiles)} "
              f"profiles x {len(campaign.regimes)} regimes x {len(campaign.seeds)} seeds x "
              f"{len(campaign.controllers)} controllers) -> {campaign.store}")
        result = run_campaign(campaign, scheduler=args.scheduler, workers=args.workers,
                              progress=terminal_progress())
        print(f"{result.done} runs done, {result.skipped} already stored, {result.failed} "
              f"failed, {result.wall_s:.1f} s on {result.workers} workers "
              f"({result.runs_per_s:.2f} runs/s)")
        if result.failed:
            print(f"offboard campaign: {result.failed} runs failed (table failures in "
                  f"{campaign.store}); run again to retry them", file=sys.stderr)
    if args.report:
        from offboard.lab.report import write_report

        paths = write_report(campaign.store, args.report, campaign.name)
        print("wrote " + ", ".join(str(p) for p in paths))
    return 0 if args.report_only or not result.failed else 1


def _cmd_tune(args: argparse.Namespace) -> int:
    from offboard.lab.tune import format_results, load_tune, run_tune

    spec = load_tune(args.spec)
    print(f"tune {spec.name}: {', '.join(spec.controllers)}, {spec.trials} trials each on "
          f"{len(spec.profiles)} profiles x seeds {list(spec.seeds)} -> {spec.storage}")
    results = run_tune(spec, scheduler=args.scheduler, workers=args.workers)
    print(format_results(results))
    return 0 if all(r.output is not None for r in results) else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from offboard.lab.bench import format_bench, run_bench
    from offboard.lab.evaluate import write_json

    if args.repeat < 10:
        print("offboard bench: --repeat must be >= 10", file=sys.stderr)
        return 2
    result = run_bench(repeat=args.repeat, sim_seconds=args.sim_seconds)
    print(format_bench(result))
    if args.mavlink:
        from offboard.lab.bench import format_mavlink_bench, run_mavlink_bench

        result["mavlink"] = run_mavlink_bench()
        print(format_mavlink_bench(result["mavlink"]))
    if args.campaign:
        from offboard.lab.bench import format_campaign_bench, run_campaign_bench

        result.update(run_campaign_bench())
        print(format_campaign_bench(result))
    if args.json:
        write_json(result, args.json)
        print(f"wrote {args.json}")
    return 0


def _finish_flight(summary: dict, json_out: str | None, success: str = "done") -> int:
    from offboard.companion.app import format_summary, write_summary

    print(format_summary(summary))
    if json_out:
        write_summary(summary, json_out)
        print(f"wrote {json_out}")
    if summary.get("result") != success:
        why = summary.get("error")
        if why is None:  # (the last step's reason; a flight may end before its first step)
            steps = summary.get("transitions") or [(0.0, "", "no step taken")]
            why = steps[-1][2]
        print(f"offboard: flight ended in {summary.get('result')}: {why}", file=sys.stderr)
        return 1
    return 0


def _cmd_fly(args: argparse.Namespace) -> int:
    """``fly`` and ``check`` (``fly --dry-run``): check exits 0 when the flight would start."""
    import asyncio

    from offboard.companion.app import FlyArgs, fly

    dry_run = args.command == "check" or args.dry_run
    if args.command == "fly" and args.mission_from_autopilot and (
            args.await_upload or args.start_on_upload):
        print("offboard fly: --mission-from-autopilot and --await-upload/--start-on-upload "
              "are two sources of the mission: give one", file=sys.stderr)
        return 2
    flying = {} if args.command == "check" else dict(
        land_on_failsafe=not args.no_land_on_failsafe,
        await_upload=args.await_upload or args.start_on_upload,
        start_on_upload=args.start_on_upload, gcs_connect=args.gcs_connect,
        mission_from_autopilot=args.mission_from_autopilot, pilot_engaged=args.pilot_engaged,
        gcs_systems=tuple(args.gcs_system_id or (255,)),
        allow_upload_in_flight=args.allow_upload_in_flight,
        upload_timeout_s=args.upload_timeout_s, restore_params=args.restore_params)
    summary = asyncio.run(fly(FlyArgs(
        args.connect, args.profile, args.controller, args.mass_kg, args.rate_hz, args.log_dir,
        args.configure, system_id=args.system_id, signing_key=args.signing_key,
        backend=args.backend, airframe=args.airframe, startup_timeout_s=args.startup_timeout_s,
        dry_run=dry_run, gains=args.gains,
        velocity_crossover_rad_s=args.velocity_crossover_rad_s,
        telemetry_timeout_s=args.telemetry_timeout_s, **flying)))
    return _finish_flight(summary, args.json, "checked" if dry_run else "done")


def _cmd_upload(args: argparse.Namespace) -> int:
    import asyncio

    from offboard.mavlink import LinkUrlError, SigningConfig, SigningKeyError, load_signing_key
    from offboard.mission.upload import MissionError, format_result, upload_file

    try:
        signing = (SigningConfig(load_signing_key(args.signing_key)) if args.signing_key
                   else None)
    except SigningKeyError as exc:
        print(f"offboard upload: {exc}", file=sys.stderr)
        return 2

    def progress(sent: int, total: int) -> None:
        print(f"\ritem {sent}/{total}", end="\n" if sent == total else "", flush=True)

    try:
        result = asyncio.run(upload_file(
            args.connect, args.file, progress, target_system=args.target_system,
            target_component=args.target_component, system_id=args.system_id,
            signing=signing, timeout_s=args.timeout_s, retries=args.retries))
    except LinkUrlError as exc:
        print(f"offboard upload: {exc}", file=sys.stderr)
        return 2
    except (MissionError, OSError) as exc:
        print(f"offboard upload: {exc}", file=sys.stderr)
        return 1
    print(format_result(result))
    return 0 if result.ok else 1


def _cmd_demo(args: argparse.Namespace) -> int:
    import asyncio

    from offboard.companion.app import demo

    summary = asyncio.run(demo(args.profile, args.flavor, args.controller, args.log_dir,
                               args.seed, args.backend))
    return _finish_flight(summary, args.json)


def _cmd_profile(args: argparse.Namespace) -> int:
    from offboard.config.profile import schema_markdown

    print(schema_markdown(), end="")
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from pathlib import Path

    from offboard.lab.plots import FlightTrace, write_plots

    try:
        trace = FlightTrace(args.log)
    except (OSError, KeyError, ValueError) as exc:
        print(f"offboard plot: {args.log}: {exc}", file=sys.stderr)
        return 2
    out = args.out or str(Path(args.log).with_suffix("")) + "-plots"
    paths = write_plots({args.label: trace}, out, f"({Path(args.log).name})")
    print(f"wrote {len(paths)} figures to {out}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "plot":
            return _cmd_plot(args)
        if args.command in ("fly", "check"):
            return _cmd_fly(args)
        if args.command == "demo":
            return _cmd_demo(args)
        if args.command == "evaluate":
            return _cmd_evaluate(args)
        if args.command == "bench":
            return _cmd_bench(args)
        if args.command in ("campaign", "tune"):
            try:
                import distributed  # noqa: F401
                import optuna  # noqa: F401
                import scipy  # noqa: F401
            except ImportError as exc:
                print(f"offboard {args.command} needs Dask distributed, SciPy and Optuna "
                      f"({exc}): pip install 'aneso-offboard[campaign]'", file=sys.stderr)
                return 2
            return _cmd_campaign(args) if args.command == "campaign" else _cmd_tune(args)
        if args.command == "upload":
            return _cmd_upload(args)
        if args.command == "profile":
            return _cmd_profile(args)
    except ConfigError as exc:
        print(f"offboard {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"offboard {args.command}: interrupted", file=sys.stderr)
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())
