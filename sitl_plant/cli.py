"""``sitl-plant``: run the bundled quadrotor as a MAVLink autopilot on UDP (like PX4 SITL).

    sitl-plant --flavor px4 --vehicle x390 --speed 1 --seed 0 \
        [--mavlink udpin://127.0.0.1:14580] [--mavlink udpout://127.0.0.1:14540 ...]

Prints where it listens and sends, then one status line every ``--status-period``
simulated seconds; Ctrl-C (SIGINT) or SIGTERM stops it cleanly.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys

from offboard.controller_config import load_controller_config
from sitl_plant.autopilot import Autopilot, Flavor
from sitl_plant.mavlink_link import LinkConfig, MavlinkServer, parse_endpoints
from sitl_plant.physics import VehicleConfigError, load_vehicle


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sitl-plant", description=__doc__.splitlines()[0])
    p.add_argument("--flavor", choices=[f.value for f in Flavor], default="px4")
    p.add_argument("--vehicle", default="x390", help="preset name or TOML path")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated seconds per wall second (default 1: real time)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mavlink", action="append", default=[], metavar="URL",
                   help="udpin://HOST:PORT to bind, udpout://HOST:PORT to add a peer "
                        "(default: bind 127.0.0.1:14580, send to :14540 and :14550)")
    p.add_argument("--system-id", type=int, default=1)
    p.add_argument("--status-period", type=float, default=5.0,
                   help="simulated seconds between status lines (0: none)")
    return p


def _status_line(server: MavlinkServer) -> str:
    ap, st = server.ap, server.stats
    x, y, z = ap.plant.position_m
    return (f"t={ap.t_s:7.1f}s {ap.flavor.value} mode={ap.mode.value} "
            f"{'ARMED' if ap.armed else 'disarmed'} pos=({x:.1f},{y:.1f},{z:.1f})m "
            f"links={len(server.links)} rx={st.received} tx={st.sent} bad={st.bad_data} "
            f"overruns={st.overruns}")


async def _run(args: argparse.Namespace) -> int:
    try:
        vehicle = load_vehicle(args.vehicle)
        endpoints = parse_endpoints(args.mavlink)
    except (VehicleConfigError, ValueError) as error:
        print(f"sitl-plant: {error}", file=sys.stderr)
        return 2
    config = LinkConfig(endpoints.bind, endpoints.peers, args.system_id)
    ap = Autopilot(args.flavor, vehicle, load_controller_config(), args.seed)
    server = MavlinkServer(ap, config, args.speed)
    try:
        bound = await server.start()
    except OSError as error:
        print(f"sitl-plant: cannot bind {config.bind[0]}:{config.bind[1]}: {error}",
              file=sys.stderr)
        return 2
    peers = ", ".join(f"{h}:{p}" for h, p in config.peers)
    print(f"sitl-plant {args.flavor} {vehicle.source} seed {args.seed} speed x{args.speed:g}: "
          f"listening on udp {bound[0]}:{bound[1]}, sending to {peers}, "
          f"system id {args.system_id}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    period = args.status_period
    next_status = [period]

    def on_second(s: MavlinkServer) -> None:
        if period > 0 and s.ap.t_s >= next_status[0]:
            next_status[0] += period
            print(_status_line(s), flush=True)

    try:
        await server.run(stop, on_second)
    finally:
        server.close()
    print("sitl-plant: stopped", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 0.0 < args.speed <= 1000.0:
        print("sitl-plant: --speed must be in (0, 1000]", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_run(args))
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
