"""``offboard fly`` and ``offboard demo``: the companion application end to end.

``fly`` opens the link, runs the flight manager on a mission profile and writes the logs
(``<log-dir>/flight-<stamp>.tlog`` with all MAVLink traffic and ``.csv`` with the
controller trace); Ctrl-C once returns to hover and lands, twice hands over to the
autopilot's hold at once. ``demo`` starts the bundled plant (``sitl-plant``) as a
separate process on loopback and flies a profile through the real MAVLink path.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import signal
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.companion.flight import (
    PRE_ARM,
    TRACE_COLUMNS,
    FlightError,
    FlightManager,
    FlightOptions,
    Phase,
)
from offboard.companion.gcwatch import GcWatch
from offboard.companion.ground import GroundCommands, GroundConfig
from offboard.companion.inner_loop import InnerLoop, restore_params
from offboard.companion.trace import TraceWriter
from offboard.companion.vehicle import VehicleSession, vehicle_frame
from offboard.config.airframe import Airframe, load_airframe
from offboard.config.controller import profile_controller_config
from offboard.config.profile import Profile, load_profile
from offboard.config.schema import ConfigError
from offboard.control.cascade import for_inner_loop, make_position_controller
from offboard.control.thrust_model import ThrustModel
from offboard.control.translational import NO_DRAG, Drag
from offboard.mavlink import (
    LinkUrlError,
    Received,
    Scheme,
    load_signing_key,
    open_link,
    parse_url,
)
from offboard.mavlink.codec import SigningConfig
from offboard.mavlink.dialect import Flavor
from offboard.mavlink.tlog import TlogWriter

if TYPE_CHECKING:
    from offboard.trajectory import Trajectory


@dataclass
class FlyArgs:
    connect: str
    profile: str
    controller: str = "proposed"
    mass_kg: float | None = None  # overrides the airframe's
    rate_hz: float = 250.0
    log_dir: str = "logs"
    configure: bool = False
    land_on_failsafe: bool = True
    system_id: int = 1
    signing_key: str | None = None
    prime_s: float = 1.2
    late_limit_s: float | None = None  # FlightOptions.late_limit_s (None: the inner loop's)
    backend: str = "pymavlink"
    await_upload: bool = False  # fly the mission a ground station uploads, not the profile's
    mission_from_autopilot: bool = False  # fly the mission stored on the autopilot (QGC's)
    pilot_engaged: bool = False  # the pilot takes off and switches (companion.engage)
    start_on_upload: bool = False  # fly it at once (else on MAV_CMD_MISSION_START)
    gcs_connect: str | None = None  # a separate link for ground stations (else the vehicle's)
    gcs_systems: tuple[int, ...] = (255,)  # system ids allowed to upload
    allow_upload_in_flight: bool = False
    upload_timeout_s: float | None = None  # None: wait for ever
    default_speed_m_s: float = 5.0  # mission segments without DO_CHANGE_SPEED
    airframe: str | None = None  # TOML file with an [airframe] table (else the profile's)
    restore_params: bool = False  # write back every parameter --configure changed, at exit
    startup_timeout_s: float = 180.0  # for the autopilot's HEARTBEAT, then its estimator
    dry_run: bool = False  # `offboard check`: every pre-arm check, no parameter written, no arming
    gains: str | None = None  # a controller TOML over the default gains (offboard tune's)
    velocity_crossover_rad_s: float | None = None  # None: the profile's [estimator]; 0: off
    telemetry_timeout_s: float = 0.1  # the watchdog's stale limit (IMU: twice it)


def companion_airframe(args: FlyArgs, profile: Profile) -> Airframe:
    """The companion's airframe: ``--airframe FILE``, else the profile's ``[airframe]``,
    with ``--mass-kg`` overriding the mass; ConfigError when nothing gives a mass."""
    frame = load_airframe(args.airframe) if args.airframe is not None else profile.airframe
    if args.mass_kg is not None:
        return dataclasses.replace(frame or Airframe(args.mass_kg), mass_kg=args.mass_kg,
                                   source="--mass-kg")
    if frame is None:
        raise ConfigError(str(profile.path), "the companion needs the vehicle's mass: give "
                          "--mass-kg, --airframe FILE or an [airframe] mass_kg in the "
                          "profile", "airframe.mass_kg")
    return frame


def vehicle_mass_kg(args: FlyArgs, profile: Profile) -> float:
    """The vehicle's mass [kg] (see :func:`companion_airframe`)."""
    return companion_airframe(args, profile).mass_kg


async def fly(args: FlyArgs, log=print) -> dict[str, Any]:
    """Fly ``args.profile`` over ``args.connect``; returns the summary.

    ``summary["result"]`` is the final phase ("done" on success); a flight that could not
    start or had to stop has ``summary["error"]`` saying why. Logs are closed in every case.
    """
    profile = load_profile(args.profile)
    cfg = profile_controller_config(profile, args.gains)
    airframe = companion_airframe(args, profile)
    mass = airframe.mass_kg
    log_dir = Path(args.log_dir)
    tlog, stamp = _new_tlog(log_dir)
    trace = TraceWriter(log_dir / f"flight-{stamp}.csv", TRACE_COLUMNS, utc_of="t_s")
    signing = None
    if args.signing_key:
        signing = SigningConfig(load_signing_key(args.signing_key))
    session: VehicleSession | None = None
    link = None
    gcs_link = None
    server = None
    summary: dict[str, Any] = {"profile": profile.name, "tlog": str(tlog.path),
                               "trace": str(trace.path)}
    manager: FlightManager | None = None
    gc_watch = GcWatch()
    ground = GroundCommands(lambda msg, peer: None, GroundConfig(
        args.system_id, frozenset(args.gcs_systems), require_signed=signing is not None),
        log_line=log)
    trace_task = asyncio.get_running_loop().create_task(trace.run())  # rows off the tick path
    try:
        if args.backend == "mavsdk":
            from offboard.companion.mavsdk_backend import open_mavsdk_session

            if signing is not None:
                raise FlightError(Phase.CONNECT, "--signing-key is not supported with "
                                  "--backend mavsdk")
            session = await open_mavsdk_session(args.connect, system_id=args.system_id)
        else:
            holder: dict[str, Any] = {}

            def on_message(msg, peer) -> None:
                download = holder.get("download")
                if download is not None and msg.get_type().startswith("MISSION_"):
                    download.deliver(msg, peer)  # the autopilot's mission, being read
                # a ground station on the autopilot's radio reaches us through its routing
                if args.gcs_connect is None and not ("m" in holder
                                                     and holder["m"].handle(msg, peer)):
                    ground.handle(msg, peer, link.send)
                session = holder["s"]
                # stamped when the datagram arrived, before decoding (the e2e latency)
                session.handle(msg, peer.last_rx_monotonic_s)
                if link.accepted_peer is None and session.status.flavor is not None:
                    # this message identified the autopilot: from now on only its address,
                    # or the address it talks from after a router between us restarts
                    identity = (msg.get_srcSystem(), msg.get_srcComponent())
                    link.accept_only(peer, identity, on_relock=lambda old, new: log(
                        f"vehicle link: the autopilot {identity[0]}/{identity[1]} now talks "
                        f"from {new.address} (was {old.address}: a router restarted?)"))
                    log(f"vehicle link: accepting only the autopilot at {peer.address} "
                        "(everything else is dropped and counted)")

            link = await _open_vehicle_link(
                args.connect, args.startup_timeout_s, log, system_id=args.system_id,
                component_id=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, signing=signing,
                on_message=on_message)
            session = VehicleSession(link.send, tlog=tlog,
                                     own_ids=(args.system_id, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER))
            holder["s"] = session
            session.drain = link.drain
        session.start_heartbeat()
        if args.gcs_connect is not None:
            def on_gcs(msg, peer) -> None:
                if server is None or not server.handle(msg, peer):
                    ground.handle(msg, peer, gcs_link.send)

            gcs_link = await open_link(args.gcs_connect, system_id=args.system_id,
                                       component_id=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
                                       signing=signing, on_message=on_gcs)
        trajectory = profile.trajectory
        if args.await_upload:
            server, check = _mission_server(args, profile, signing, link, gcs_link, session)
            origin_task = asyncio.get_running_loop().create_task(_request_origin(session, log))
            if link is not None and gcs_link is None:
                holder["m"] = server
            starts = server.start_count
            how = "flying it at once" if args.start_on_upload else "then MAV_CMD_MISSION_START"
            log(f"waiting for a mission upload ({how})")
            try:
                items = await server.wait_accepted(args.upload_timeout_s, since=0)
                log(f"mission of {len(items)} items accepted")
                if not args.start_on_upload:
                    await server.wait_start(args.upload_timeout_s, since=starts)
            except TimeoutError:
                raise FlightError(Phase.CONNECT, "no mission uploaded and started within "
                                  f"{args.upload_timeout_s} s") from None
            finally:
                origin_task.cancel()
            trajectory = check.trajectory
            summary["mission_items"] = len(server.mission)
            server.flying = True
        elif args.mission_from_autopilot:
            if link is None:
                raise FlightError(Phase.CONNECT, "--mission-from-autopilot needs the "
                                  "pymavlink backend")
            trajectory, summary["mission_items"] = await _autopilot_mission(
                args, profile, link, holder, session, log)
        manager = FlightManager(
            session, trajectory,
            controller_factory(args.controller, cfg, mass, airframe_drag(airframe)), mass,
            FlightOptions(rate_hz=args.rate_hz, configure=args.configure,
                          land_on_failsafe=args.land_on_failsafe, prime_s=args.prime_s,
                          geofence=profile.geofence, limits=profile.limits,
                          envelope=profile.envelope,
                          drag_coefficient_n_s2_m2=airframe.drag_coefficient_n_s2_m2,
                          linear_drag_n_s_m=airframe.linear_drag_n_s_m,
                          drag_given=airframe.drag_given,
                          connect_timeout_s=args.startup_timeout_s,
                          startup_timeout_s=args.startup_timeout_s, dry_run=args.dry_run,
                          pilot_engaged=args.pilot_engaged, late_limit_s=args.late_limit_s,
                          stale_s=args.telemetry_timeout_s,
                          link_baud=_serial_baud(args.connect), link_signed=signing is not None,
                          imu_stale_s=2.0 * args.telemetry_timeout_s,
                          velocity_crossover_rad_s=(
                              profile.estimator.velocity_crossover_rad_s
                              if args.velocity_crossover_rad_s is None
                              else args.velocity_crossover_rad_s)),
            trace=trace, log=log)
        ground.pilot = manager
        loop = asyncio.get_running_loop()
        interrupts = 0

        def on_sigint() -> None:
            nonlocal interrupts
            interrupts += 1
            if interrupts == 1 and manager.phase in PRE_ARM:
                log(f"Ctrl-C: stopping: nothing armed yet (in {manager.phase.value})")
                manager.request_land()
            elif interrupts == 1 and manager.phase is Phase.ENGAGE:
                log("Ctrl-C: stopping: not engaged, the pilot has the vehicle")
                manager.request_land()
            elif interrupts == 1:
                log("Ctrl-C: stopping: hover where the vehicle is and land (again: autopilot "
                    "hold now)")
                manager.request_land()
            elif interrupts == 2:
                log("Ctrl-C again: handing over to the autopilot's hold (a third time: exit "
                    "at once)")
                manager.request_hold()
            else:
                log("Ctrl-C a third time: exiting now, waiting for no answer")
                manager.abandon()

        def on_sigterm() -> None:
            # a service manager's stop (systemd: SIGTERM, SIGKILL 90 s later): the
            # autopilot's hold now, as the second Ctrl-C (before arming: no flight), then
            # exit with the logs closed; in the autopilot's own landing it lands on
            if manager.phase is Phase.LAND:
                log("SIGTERM: exiting; the autopilot's landing goes on")
                manager.abandon()
                return
            if manager.phase is Phase.ENGAGE:
                log("SIGTERM: exiting; not engaged, the pilot has the vehicle")
                manager.request_land()
                return
            log("SIGTERM: handing over to the autopilot's hold and exiting")
            manager.request_hold()

        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(signal.SIGINT, on_sigint)
            loop.add_signal_handler(signal.SIGTERM, on_sigterm)
        gc_watch.start()
        phase = await manager.run()
        summary["result"] = phase.value
    except (FlightError, OSError, ConnectionError) as exc:
        summary["result"] = Phase.FAILED.value
        summary["error"] = str(exc)
    finally:
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            asyncio.get_running_loop().remove_signal_handler(signal.SIGINT)
            asyncio.get_running_loop().remove_signal_handler(signal.SIGTERM)
        gc_watch.stop()
        summary.update(gc_watch.summary())
        if manager is not None:
            summary["transitions"] = [(round(t, 3), p.value, why)
                                      for t, p, why in manager.transitions]
            summary.update(manager.tracking_summary(profile.score.response_tolerance_m,
                                                    profile.score.response_hold_s))
            summary.update(manager.stats.summary(1.0 / args.rate_hz))
            summary["requested_rate_hz"] = args.rate_hz
            if manager.drag_used is not None:
                summary["drag"] = manager.drag_used.describe()
                summary["track_speed_factor"] = manager.track_speed_factor
            changes = manager.inner_loop.changes if manager.inner_loop is not None else ()
            summary["params_to_change" if args.dry_run else "params_changed"] = [
                {"name": c.name, "old": c.old, "new": c.new} for c in changes]
            if changes and args.restore_params and session is not None and not args.dry_run:
                if session.status.armed:
                    # e.g. GUID_TIMEOUT back to 3 s while the vehicle flies on: unsafe
                    log("parameters not restored: the vehicle is still armed")
                    summary["params_restored"] = False
                elif manager.abandoned:
                    log("parameters not restored: the operator exited at once")
                    summary["params_restored"] = False
                else:
                    failed = await restore_params(session, changes, log,
                                                  session.status.flavor)
                    summary["params_restored"] = not failed
                    if failed:
                        summary["params_restore_errors"] = failed
        if session is not None:
            session.close()
            summary["backend"] = args.backend
            summary["link"] = dict(vars(link.counters)) if link is not None else {}
        if server is not None:
            server.close()
        if gcs_link is not None:
            gcs_link.close()
        if link is not None:
            link.close()
        tlog.close()
        trace_task.cancel()
        trace.close()  # writes every row still pending
    return summary


def _serial_baud(connect: str) -> int | None:
    """The baud rate of a serial vehicle link, None for any other."""
    try:
        url = parse_url(connect)
    except LinkUrlError:
        return None  # (refused when the link is opened, with its message)
    return url.baud if url.scheme is Scheme.SERIAL else None


def _new_tlog(log_dir: Path) -> tuple[TlogWriter, str]:
    """A new ``flight-STAMP.tlog`` (local time to the second; ``-2``, ``-3`` ... when a
    flight of that second, or a clockless Pi's restart, already has it) and its STAMP:
    created exclusively, so two flights never share a log."""
    base = time.strftime("%Y%m%d-%H%M%S")
    for n in range(1, 10_000):
        stamp = base if n == 1 else f"{base}-{n}"
        if (log_dir / f"flight-{stamp}.csv").exists():
            continue
        try:
            return TlogWriter(log_dir / f"flight-{stamp}.tlog", exclusive=True), stamp
        except FileExistsError:
            continue
    raise FlightError(Phase.CONNECT, f"{log_dir}: 10000 flight logs of {base} already")


def airframe_drag(airframe: Airframe) -> Drag:
    """The airframe's drag as the observers' known model (``translational.Drag``)."""
    return Drag(airframe.linear_drag_n_s_m, airframe.drag_coefficient_n_s2_m2)


def controller_factory(name: str, cfg, mass_kg: float, drag: Drag = NO_DRAG):
    """The FlightManager's ``make_controller``: controller ``name`` with ``cfg`` adapted
    to the autopilot's inner loop (rate limits and rate-target shaping it reported) and
    the airframe's known ``drag``."""
    def make(tm: ThrustModel, inner: InnerLoop):
        return make_position_controller(
            name, for_inner_loop(cfg, inner.max_rate_rad_s, inner.max_accel_rad_s2),
            mass_kg, tm, drag)
    return make


def _serial_device_missing(url: str) -> bool:
    """A serial URL whose device does not exist (yet): a stat of one path."""
    return url.startswith("serial://") and not Path(parse_url(url).device).exists()


async def _open_vehicle_link(url: str, timeout_s: float, log, **kwargs):
    """``open_link``; a TCP connection the autopilot refuses (it is not up yet, as
    ArduPilot SITL before its start), or a serial device that is not there yet (a flight
    controller on USB appears when it boots), is retried every second until
    ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    told = False
    while True:
        try:
            return await open_link(url, **kwargs)
        except ConnectionError as exc:
            waiting = url.startswith("tcp://") or _serial_device_missing(url)
            if not waiting or time.monotonic() > deadline:
                raise
            if not told:
                log(f"{exc}; retrying every 1 s for up to {timeout_s:.0f} s")
                told = True
            await asyncio.sleep(1.0)


def _position_ned_m(session) -> tuple[float, float, float] | None:
    """The vehicle's local NED position now (m), None before its first pose."""
    state = session.intake.state()
    return None if state is None else tuple(float(c) for c in state.position_m)


def _mission_server(args: FlyArgs, profile: Profile, signing: SigningConfig | None, link,
                    gcs_link, session):
    """The mission server (on the ground-station link ``gcs_link``, else on the vehicle
    link ``link``) and its validator: the uploaded mission must make a trajectory feasible
    under the profile's limits, inside its geofence (if it has one)."""
    from offboard.mission.server import FlightCheck, MissionServer, MissionServerConfig

    check = FlightCheck(profile.limits, profile.geofence, args.default_speed_m_s,
                        frame=lambda: vehicle_frame(session.status, _position_ned_m(session)))
    config = MissionServerConfig(system_id=args.system_id,
                                 allowed_systems=frozenset(args.gcs_systems),
                                 require_signed=signing is not None,
                                 allow_upload_in_flight=args.allow_upload_in_flight)
    carrier = gcs_link if gcs_link is not None else link
    if carrier is None:
        raise FlightError(Phase.CONNECT, "--await-upload with --backend mavsdk needs "
                          "--gcs-connect")
    return MissionServer(carrier.send, config, validate=check), check


class _MissionReader:
    """What the mission client needs of a link (``recv``, ``send``, ``peers``, our ids),
    over the vehicle link whose messages go to ``on_message``: the mission protocol's
    messages are queued here while the autopilot's mission is read."""

    def __init__(self, link) -> None:
        self._link = link
        self.url, self.system_id, self.component_id = link.url, link.system_id, link.component_id
        self._queue: asyncio.Queue = asyncio.Queue()

    @property
    def peers(self):
        return self._link.peers

    def send(self, msg) -> int:
        return self._link.send(msg)

    def deliver(self, msg, peer) -> None:
        self._queue.put_nowait(Received(msg, peer))

    async def recv(self, timeout_s: float | None = None) -> Received:
        async with asyncio.timeout(timeout_s):
            return await self._queue.get()


async def _autopilot_mission(args: FlyArgs, profile: Profile, link, holder: dict,
                             session, log) -> tuple[Trajectory, int]:
    """The mission stored on the autopilot (what QGroundControl or Mission Planner
    uploaded to it), read with the mission protocol (it is not changed) and made the
    trajectory to fly in the vehicle's frame; FlightError when it cannot be read or flown.
    ArduPilot's item 0 is its home; PX4 keeps no home item, so one is put first."""
    from offboard.mission.plan_import import MissionItem
    from offboard.mission.protocol import MissionResult
    from offboard.mission.server import FlightCheck
    from offboard.mission.upload import MissionClient, MissionError

    deadline = time.monotonic() + args.startup_timeout_s
    while session.status.flavor is None:  # the autopilot identified (its HEARTBEAT)
        if time.monotonic() > deadline:
            raise FlightError(Phase.CONNECT, "no autopilot HEARTBEAT within "
                              f"{args.startup_timeout_s:.0f} s: no mission to read")
        await asyncio.sleep(0.1)
    origin_task = asyncio.get_running_loop().create_task(_request_origin(session, log))
    holder["download"] = reader = _MissionReader(link)
    try:
        try:
            items = await MissionClient(reader, *session.target).download()
        except MissionError as exc:
            raise FlightError(Phase.CONNECT, f"the autopilot's mission: {exc}") from None
        if session.status.flavor is Flavor.PX4:
            items = (MissionItem(0, mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_CMD_NAV_WAYPOINT),
                     *(dataclasses.replace(it, seq=it.seq + 1) for it in items))
        log(f"the autopilot's mission: {len(items)} items read (it is not changed)")
        check = FlightCheck(profile.limits, profile.geofence, args.default_speed_m_s,
                            frame=lambda: vehicle_frame(session.status,
                                                        _position_ned_m(session)))
        while check.frame() is None:
            if time.monotonic() > deadline:
                raise FlightError(Phase.CONNECT, "the vehicle's position origin did not "
                                  "come: the mission's waypoints cannot be placed")
            await asyncio.sleep(0.2)
        code, reason = check(items)
        if code != MissionResult.ACCEPTED:
            raise FlightError(Phase.CONNECT, f"the autopilot's mission cannot be flown: "
                              f"{reason}")
        return check.trajectory, len(items)
    finally:
        holder.pop("download", None)
        origin_task.cancel()


async def _request_origin(session, log, period_s: float = 2.0) -> None:
    """Until the autopilot has told its origin (ArduPilot announces it unasked when its
    EKF sets it; PX4 streams it rarely), ask for it and HOME_POSITION every ``period_s``:
    an uploaded mission is placed in that frame."""
    told = False
    while session.status.origin is None:
        try:
            await session.request_origin()
        except Exception as exc:  # CommandError, TimeoutError, MAVSDK's TelemetryError
            if not told:
                log(f"waiting for the vehicle's position origin ({exc}); asking every "
                    f"{period_s:g} s")
                told = True
        await asyncio.sleep(period_s)
    log("vehicle origin at {:.7f} {:.7f} {:.1f} m AMSL".format(*session.status.origin))


def write_summary(summary: dict[str, Any], path: str) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(summary, indent=2, default=str) + "\n")


def format_summary(s: dict[str, Any]) -> str:
    rows = [f"result: {s.get('result')}  ({s.get('profile')})"]
    if "rmse_m" in s:
        rows.append(f"{'':8s}{'MD [m]':>10s}{'RMSE [m]':>10s}{'resp [s]':>10s}")
        for ax in "xyz":
            rt = s["response_time_s"].get(ax)
            rows.append(f"{ax:8s}{s['md_m'][ax]:10.3f}{s['rmse_m'][ax]:10.4f}"
                        f"{'' if rt is None else f'{rt:10.2f}'}")
    if s.get("result") == "checked":
        would = s.get("params_to_change") or []
        rows.append("every pre-arm check passed; nothing armed or written" + (
            "; --configure would set " + ", ".join(f"{c['name']} {c['old']:g} -> {c['new']:g}"
                                                   for c in would) if would else ""))
    elif s.get("updates"):
        rows.append(f"setpoints: {s['updates']} at {s['setpoint_rate_hz']:.1f} Hz (requested "
                    f"{s['requested_rate_hz']:.0f}); e2e latency p50 "
                    f"{s['e2e_latency_us']['p50']:.0f} us, p99 {s['e2e_latency_us']['p99']:.0f} us")
        if "tick_interval_ms" in s:
            ti = s["tick_interval_ms"]
            rows.append(f"ticks: interval p50 {ti['p50']:.1f} ms, p99 {ti['p99']:.1f} ms, max "
                        f"{ti['max']:.1f} ms, {s['late_ticks']} late (> 2 periods); garbage "
                        f"collections {s.get('gc_collections', 0)}, longest "
                        f"{s.get('gc_pause_max_ms', 0.0):.1f} ms")
    rows.append(f"logs: {s.get('tlog')}, {s.get('trace')}")
    return "\n".join(rows)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


async def demo(profile: str, flavor: str = "px4", controller: str = "proposed",
               log_dir: str = "logs", seed: int = 0, backend: str = "pymavlink",
               log=print) -> dict[str, Any]:
    """Start the bundled plant as a process on loopback and fly ``profile`` against it."""
    plant_port, companion_port = free_udp_port(), free_udp_port()
    cmd = [sys.executable, "-m", "sitl_plant.cli", "--flavor", flavor, "--seed", str(seed),
           "--mavlink", f"udpin://127.0.0.1:{plant_port}",
           "--mavlink", f"udpout://127.0.0.1:{companion_port}"]
    log(f"starting the plant: {' '.join(cmd[1:])}")
    plant = await asyncio.create_subprocess_exec(*cmd, stdout=asyncio.subprocess.DEVNULL,
                                                 stderr=asyncio.subprocess.PIPE)
    try:
        await asyncio.sleep(0.5)
        if plant.returncode is not None:
            err = (await plant.stderr.read()).decode()
            raise RuntimeError(f"sitl-plant exited at start: {err}")
        return await fly(FlyArgs(f"udpin://127.0.0.1:{companion_port}", profile, controller,
                                 log_dir=log_dir, configure=True, backend=backend), log=log)
    finally:
        if plant.returncode is None:
            plant.send_signal(signal.SIGINT)
            try:
                await asyncio.wait_for(plant.wait(), 5.0)
            except TimeoutError:
                plant.kill()
                await plant.wait()
