"""``sitl-plant``: run the bundled quadrotor as a MAVLink autopilot (like PX4/ArduPilot SITL).

    sitl-plant --flavor px4 --vehicle x390 --speed 1 --seed 0 \
        [--mavlink udpin://127.0.0.1:14580] [--mavlink udpout://127.0.0.1:14540 ...] \
        [--mavlink tcpin://127.0.0.1:5760] [--ekf-delay-s S] [--clock-skew 0.015]
    sitl-plant --bench [--bench-seconds 10] [--json OUT]

Prints where it listens and sends, then one status line every ``--status-period``
simulated seconds; Ctrl-C (SIGINT) or SIGTERM stops it cleanly.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import signal
import sys

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.config.controller import load_controller_config
from offboard.config.faults import FAULT_SPEC_FORMS, parse_fault
from offboard.mavlink import SigningConfig, TcpServerLink, UdpLink, load_signing_key
from sitl_plant.autopilot import Flavor, Mode, Px4Startup, make_autopilot
from sitl_plant.autopilot.ardupilot import Startup
from sitl_plant.mavlink_link import MavlinkServer, parse_endpoints
from sitl_plant.physics import VehicleConfigError, load_vehicle
from sitl_plant.physics.vehicle import with_max_thrust_scale


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sitl-plant", description=__doc__.splitlines()[0])
    p.add_argument("--flavor", choices=[f.value for f in Flavor], default="px4")
    p.add_argument("--vehicle", default="x390", help="preset name or TOML path")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated seconds per wall second (default 1: real time)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lockstep", type=float, default=0.0, metavar="S",
                   help="while a companion streams setpoints, simulated time runs at most S "
                        "s past the last one and waits (up to 40 ms of wall time) for the "
                        "next, so a delayed companion gets the physics of an idle one "
                        "(0.001 .. 1; default 0: real time)")
    p.add_argument("--mavlink", action="append", default=[], metavar="URL",
                   help="udpin://HOST:PORT to bind the UDP socket, udpout://HOST:PORT to "
                        "add a peer to it, tcpin://HOST:PORT a TCP server (ArduPilot SITL: "
                        "5760), tcp://HOST:PORT, serial:///dev/ttyX:BAUD; repeatable "
                        "(default: bind 127.0.0.1:14580, send to :14540 and :14550)")
    p.add_argument("--ekf-delay-s", type=float, default=None, metavar="S",
                   help="simulated seconds from start until the EKF has a position; the rest "
                        "of the measured boot scales with it. ArduPilot: LOCAL_POSITION_NED "
                        "and arming (default 41.7, as measured on ArduCopter SITL); PX4: "
                        "ESTIMATOR_STATUS 0x3ff, HEARTBEAT STANDBY at 1.5 x S (2.8 and 4.2 "
                        "s measured on PX4 SITL; default 0.33, STANDBY at 0.5 s)")
    p.add_argument("--clock-skew", type=float, default=0.0, metavar="S",
                   help="the autopilot's clock, which stamps every message (time_boot_ms, "
                        "time_usec, TIMESYNC), runs (1 - S) times as fast as the simulation "
                        "(-0.5 .. 0.5; PX4 SITL's ran 1.0-1.5 %% slow against the host's "
                        "monotonic clock: 0.015); physics, rates and time-outs stay in "
                        "simulated time (--speed 0.985 slows the whole simulation instead, "
                        "as PX4 SITL's lockstep does)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set an autopilot parameter at start (as a ground station would), "
                        "e.g. MOT_THST_HOVER=0.39; repeatable")
    p.add_argument("--system-id", type=int, default=1)
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing: a 32-byte key (raw or 64 hex digits); "
                        "outgoing frames are signed, unsigned incoming ones refused")
    p.add_argument("--allow-unsigned", action="store_true",
                   help="with --signing-key: accept unsigned incoming frames too")
    p.add_argument("--profile", metavar="TOML",
                   help="a mission profile: its [wind], [sensors], [[faults]] and [vehicle] "
                   "max_thrust_scale apply")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault (repeatable): " + FAULT_SPEC_FORMS)
    p.add_argument("--status-period", type=float, default=5.0,
                   help="simulated seconds between status lines (0: none)")
    p.add_argument("--bench", action="store_true",
                   help="benchmark: CPU use at --speed 1 and whether --speed 5 keeps up, "
                        "with a client taking 250 Hz telemetry")
    p.add_argument("--bench-seconds", type=float, default=10.0,
                   help="wall seconds measured per bench run (default 10)")
    p.add_argument("--json", metavar="OUT", help="--bench: write the report here")
    return p


def _endpoints_text(server: MavlinkServer) -> str:
    parts = []
    for transport in server.transports:
        host, port = transport.local_address or ("", 0)
        if isinstance(transport, UdpLink):
            peers = ", ".join(f"{p.address[0]}:{p.address[1]}" for p in transport.peers
                              if p.fixed)
            parts.append(f"listening on udp {host}:{port}"
                         + (f", sending to {peers}" if peers else ""))
        elif isinstance(transport, TcpServerLink):
            parts.append(f"tcp server on {host}:{port}")
        else:
            parts.append(f"link {transport.url}")
    return "; ".join(parts)


def _status_line(server: MavlinkServer) -> str:
    ap, st = server.ap, server.stats
    x, y, z = ap.plant.position_m
    return (f"t={ap.t_s:7.1f}s {ap.flavor.value} mode={ap.mode.value} "
            f"{'ARMED' if ap.armed else 'disarmed'} pos=({x:.1f},{y:.1f},{z:.1f})m "
            f"links={len(server.links)} rx={st.received} tx={st.sent} bad={st.bad_data} "
            f"overruns={st.overruns}"
            + (f" lockstep waits={st.lockstep_waits} ({st.lockstep_wait_s:.2f} s wall, "
               f"{st.lockstep_timeouts} ran out)" if server.lockstep_s is not None else ""))


def _startup(ekf_delay_s: float | None, flavor: str) -> Startup | Px4Startup | None:
    """The flavour's start-up scaled to ``ekf_delay_s``; without it ArduPilot's as measured
    on ArduCopter SITL, PX4's default (None: a 0.5 s boot of the measured shape)."""
    if ekf_delay_s is not None and not 0.1 <= ekf_delay_s <= 600.0:
        raise ValueError(f"--ekf-delay-s {ekf_delay_s} is out of range (0.1 .. 600)")
    if Flavor(flavor) is Flavor.PX4:
        return None if ekf_delay_s is None else Px4Startup.scaled(ekf_delay_s)
    return Startup() if ekf_delay_s is None else Startup.scaled(ekf_delay_s)


async def _run(args: argparse.Namespace) -> int:
    try:
        vehicle = load_vehicle(args.vehicle)
        endpoints = parse_endpoints(args.mavlink)
        signing = None
        if args.signing_key:
            allow = (lambda _msg_id: True) if args.allow_unsigned else None
            signing = SigningConfig(load_signing_key(args.signing_key), allow_unsigned=allow)
        faults = [parse_fault(spec) for spec in args.fault]
        startup = _startup(args.ekf_delay_s, args.flavor)
        if not -0.5 <= args.clock_skew <= 0.5:
            raise ValueError(f"--clock-skew {args.clock_skew} is out of range (-0.5 .. 0.5)")
        profile = None
        if args.profile:
            from offboard.config.profile import load_profile

            profile = load_profile(args.profile)
            vehicle = with_max_thrust_scale(vehicle, profile.vehicle_max_thrust_scale)
            faults = [*profile.faults, *faults]
    except (VehicleConfigError, ValueError) as error:  # ConfigError, SigningKeyError too
        print(f"sitl-plant: {error}", file=sys.stderr)
        return 2
    config = dataclasses.replace(endpoints, system_id=args.system_id, signing=signing)
    ap = make_autopilot(args.flavor, vehicle, load_controller_config(), args.seed,
                        sensors=profile.sensors if profile else None,
                        wind=profile.wind if profile else None,
                        startup=startup)
    for spec in args.param:
        name, _, value = spec.partition("=")
        try:
            ok = ap.param_spec(name) is not None and ap.set_param(name, float(value))
        except ValueError:
            ok = False
        if not ok:
            print(f"sitl-plant: --param {spec!r}: not NAME=VALUE with a {args.flavor} "
                  f"parameter (known: {', '.join(sorted(ap.params))})", file=sys.stderr)
            return 2
    for fault in faults:
        ap.schedule_fault(fault)
        print(f"sitl-plant: fault scheduled: {fault.describe()}", flush=True)
    server = MavlinkServer(ap, config, args.speed, clock_skew=args.clock_skew,
                           lockstep_s=args.lockstep or None)
    try:
        await server.start()
    except (OSError, ValueError) as error:  # ConnectionError is an OSError
        print(f"sitl-plant: {error}", file=sys.stderr)
        return 2
    skew = f" clock skew {args.clock_skew:g}" if args.clock_skew else ""
    print(f"sitl-plant {args.flavor} {vehicle.source} seed {args.seed} speed x{args.speed:g}"
          f"{skew}: "
          f"{_endpoints_text(server)}, system id {args.system_id}"
          f"{', signed' if signing else ''}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    period = args.status_period
    next_status = [period]

    logged_faults = [0]

    def on_second(s: MavlinkServer) -> None:
        for entry in s.ap.fault_log[logged_faults[0]:]:
            print(f"sitl-plant: t={entry.time_s:7.2f}s {entry.text}", flush=True)
        logged_faults[0] = len(s.ap.fault_log)
        if period > 0 and s.ap.t_s >= next_status[0]:
            next_status[0] += period
            print(_status_line(s), flush=True)

    try:
        await server.run(stop, on_second)
    finally:
        server.close()
    print("sitl-plant: stopped", flush=True)
    return 0


# -- benchmark --------------------------------------------------------------------------------

BENCH_RATE_HZ = 250.0
BENCH_MESSAGES = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in (
    "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "HIGHRES_IMU", "ODOMETRY")}
BENCH_SPEEDS = (1.0, 5.0)


def bench_client(port: int, seconds: float) -> None:
    """The bench's ground station, a separate process so that the plant's CPU time is
    the plant's alone: asks for the streams at 250 Hz (simulated time), counts what
    arrives for ``seconds`` of wall time after the first 0.5 s, prints JSON."""
    import json
    import socket
    import time

    from offboard.mavlink import FrameCodec

    codec = FrameCodec(255, mavlink.MAV_COMP_ID_MISSIONPLANNER)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.1)
    target = ("127.0.0.1", port)
    sock.sendto(codec.pack(mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_UNINIT,
        3)), target)  # mavlink_version 3: a fixed value, no generated constant
    for msg_id in BENCH_MESSAGES.values():
        sock.sendto(codec.pack(mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / BENCH_RATE_HZ,
            0, 0, 0, 0, 0)), target)
    counts = dict.fromkeys(BENCH_MESSAGES, 0)
    start = time.monotonic() + 0.5
    end = start + seconds
    hard_end = time.monotonic() + seconds + 10.0
    now = time.monotonic()
    while now < end and now < hard_end:
        try:
            data = sock.recv(65535)
        except TimeoutError:
            data = b""
        now = time.monotonic()
        if now >= start:
            for m in codec.feed(data, datagram=True):
                kind = m.get_type()
                if kind in counts:
                    counts[kind] += 1
    print(json.dumps({"seconds": seconds, "counts": counts,
                      "errors": codec.counters.errors}), flush=True)


async def _bench_run(args: argparse.Namespace, speed: float, seconds: float) -> dict:
    import json
    import time

    from sitl_plant.mavlink_link import LinkConfig

    vehicle = load_vehicle(args.vehicle)
    ap = make_autopilot(args.flavor, vehicle, load_controller_config(), args.seed)
    # measured flying, not parked: every loop runs (lockstep take-off to a 5 m hover first)
    ap.run_for(1.0)
    if ap.flavor is Flavor.ARDUPILOT:
        ap.set_mode(Mode.OFFBOARD)  # GUIDED: ArduPilot takes off only there
    ap.arm()
    ap.command(mavlink.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 5.0))
    ap.run_for(6.0)
    server = MavlinkServer(ap, LinkConfig(("127.0.0.1", 0), ()), speed)
    _, port = await server.start()
    stop = asyncio.Event()
    runner = asyncio.create_task(server.run(stop))
    client = await asyncio.create_subprocess_exec(
        sys.executable, "-c", f"from sitl_plant.cli import bench_client; "
        f"bench_client({port}, {seconds!r})", stdout=asyncio.subprocess.PIPE)
    try:
        for _ in range(1500):  # <= 15 s: the client imports pymavlink, then subscribes
            if any(all(link.interval_s.get(i) == 1.0 / BENCH_RATE_HZ
                       for i in BENCH_MESSAGES.values()) for link in server.links.values()):
                break
            await asyncio.sleep(0.01)
        else:
            raise TimeoutError("bench client did not subscribe within 15 s")
        await asyncio.sleep(0.5)
        wall0, cpu0, sim0, over0 = time.monotonic(), time.process_time(), ap.t_s, \
            server.overruns
        await asyncio.sleep(seconds)
        wall, cpu = time.monotonic() - wall0, time.process_time() - cpu0
        sim, overruns = ap.t_s - sim0, server.overruns - over0
        async with asyncio.timeout(seconds + 15.0):
            out, _ = await client.communicate()
    finally:
        if client.returncode is None:
            client.kill()
            await client.wait()
        stop.set()
        await runner
        server.close()
    got = json.loads(out.decode().strip().splitlines()[-1])
    ratio = sim / wall
    return {
        "speed": speed, "wall_s": round(wall, 3), "sim_s": round(sim, 3),
        "sim_per_real": round(ratio, 4),
        "keeps_up": bool(ratio >= 0.98 * speed and overruns == 0),
        "overruns": overruns, "cpu_s": round(cpu, 3),
        "cpu_fraction_of_one_core": round(cpu / wall, 4),
        # wall-clock receive rates: the streams run at 250 Hz of simulated time
        "received_hz": {k: round(v / got["seconds"], 1) for k, v in got["counts"].items()},
        "expected_hz": round(BENCH_RATE_HZ * ratio, 1),
        "client_errors": got["errors"],
        "vehicle_state": f"{ap.mode.value}, {'airborne' if ap.airborne else 'landed'}",
    }


async def _bench(args: argparse.Namespace) -> dict:
    runs = []
    for speed in BENCH_SPEEDS:
        run = await _bench_run(args, speed, args.bench_seconds)
        runs.append(run)
        hz = ", ".join(f"{k} {v:g}" for k, v in run["received_hz"].items())
        print(f"bench speed x{speed:g}: cpu {100 * run['cpu_fraction_of_one_core']:.1f}% "
              f"of one core, sim/real {run['sim_per_real']:.3f} "
              f"({'keeps up' if run['keeps_up'] else 'FALLS BEHIND'}), overruns "
              f"{run['overruns']}; received Hz (wall): {hz}", flush=True)
    return {"flavor": args.flavor, "vehicle": args.vehicle,
            "telemetry_hz": BENCH_RATE_HZ, "messages": list(BENCH_MESSAGES),
            "bench_seconds": args.bench_seconds, "runs": runs}


def _bench_main(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    if not 0.5 <= args.bench_seconds <= 600.0:
        print("sitl-plant: --bench-seconds must be in [0.5, 600]", file=sys.stderr)
        return 2
    try:
        load_vehicle(args.vehicle)
        report = asyncio.run(_bench(args))
    except (VehicleConfigError, OSError, TimeoutError) as error:
        print(f"sitl-plant --bench: {error}", file=sys.stderr)
        return 1
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=2) + "\n")
        print(f"bench: wrote {path}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 0.0 < args.speed <= 1000.0:
        print("sitl-plant: --speed must be in (0, 1000]", file=sys.stderr)
        return 2
    if args.lockstep and not 0.001 <= args.lockstep <= 1.0:
        print("sitl-plant: --lockstep must be 0 (off) or in [0.001, 1] s", file=sys.stderr)
        return 2
    try:
        if args.bench:
            return _bench_main(args)
        return asyncio.run(_run(args))
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
