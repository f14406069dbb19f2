"""The controller's MAVLink client: one pymavlink address string, PX4 or ArduPilot, waits with timeouts.

``MavLink(address)`` opens any transport pymavlink knows (``udpin:0.0.0.0:14540``, ``udpout:…``,
``tcp:host:5760``, a serial device). A receiver thread parses everything that arrives (bytes that are not
MAVLink are skipped and counted), logs it to a ``.tlog``, keeps the vehicle state and feeds the
:class:`~mission.lidar.pose_buffer.PoseBuffer`. Every wait takes a timeout and raises :class:`LinkTimeout`
with what it waited for; refusals raise :class:`CommandRejected` with the autopilot's own words.

Following one autopilot: the first autopilot HEARTBEAT (or the first of ``target_system``) pins the
(system, component) whose telemetry and answers count; other senders' HEARTBEATs are ignored (one warning
each through ``on_warning``); a HEARTBEAT saying "disarmed" in flight counts only when it holds and the
telemetry agrees, and NaN/inf telemetry is dropped (``bad_values``).

Dialects (detected from the first autopilot HEARTBEAT): PX4 (custom_mode = main << 16 | sub << 24,
OFFBOARD = main 6, takeoff via NAV_TAKEOFF to an AMSL altitude) and ArduPilot copter (custom_mode is
the mode number: GUIDED 4, RTL 6, LAND 9; takeoff in GUIDED to metres above home).

Signing (``signing_key``, 32 bytes from :func:`mission.mavlink.signing.load_key`): everything sent is MAVLink 2
signed. With ``require_signing`` every message received must be signed with that key (fresh timestamp);
the rest is refused (counted in ``refused``, never handled or logged to the tlog), the first refusal is
reported through ``on_statustext``-style logging (``on_refused``), and :meth:`MavLink.wait_heartbeat`
says how many were refused when it times out. Without ``require_signing`` unsigned messages are accepted.
Replays are refused as the spec means it (:class:`mission.mavlink.signing.SigningSystem`): the signing
timestamp follows real time and, with ``signing_state_file``, survives restarts, so frames captured before
a restart stay refused after it.
"""
from __future__ import annotations

import collections
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mission.mavlink import signing as _signing  # noqa: E402
from mission.lidar.pose_buffer import PoseBuffer  # noqa: E402
from mission.mavlink.readiness import Readiness  # noqa: E402

M = mavutil.mavlink
COMPANION_SYSTEM, COMPANION_COMPONENT = 245, M.MAV_COMP_ID_ONBOARD_COMPUTER
POSITION_TYPE_MASK = (M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE |
                      M.POSITION_TARGET_TYPEMASK_VZ_IGNORE | M.POSITION_TARGET_TYPEMASK_AX_IGNORE |
                      M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE |
                      M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)


class LinkError(RuntimeError):
    """The MAVLink link failed (cannot open, lost, bad address)."""


class LinkTimeout(LinkError):
    """A wait ran out of time; the message says what was awaited."""


class CommandRejected(LinkError):
    """The autopilot refused a command. ``temporary`` for MAV_RESULT_TEMPORARILY_REJECTED."""

    def __init__(self, message: str, result: int):
        super().__init__(message)
        self.result = result
        self.temporary = result == M.MAV_RESULT_TEMPORARILY_REJECTED


@dataclass(frozen=True)
class Dialect:
    """How one autopilot family names its modes on the wire."""
    name: str                              # "px4" or "ardupilot"
    modes: dict[str, tuple[int, int]]      # role -> (DO_SET_MODE param2, param3)
    custom: dict[str, int]                 # role -> HEARTBEAT custom_mode

    def mode_role(self, custom_mode: int) -> str:
        """Role ("external", "land", "rtl", "hold", "takeoff") of a HEARTBEAT custom_mode, or its number."""
        for role, word in self.custom.items():
            if self.name == "px4" and role == "external":
                if (custom_mode >> 16) & 0xFF == 6:
                    return role
            elif word == custom_mode:
                return role
        return f"mode {custom_mode}"


def _px4(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


PX4 = Dialect("px4", modes={"external": (6, 0), "land": (4, 6), "rtl": (4, 5), "hold": (4, 3), "takeoff": (4, 2)},
              custom={"external": _px4(6), "land": _px4(4, 6), "rtl": _px4(4, 5), "hold": _px4(4, 3),
                      "takeoff": _px4(4, 2)})
ARDUPILOT = Dialect("ardupilot", modes={"external": (4, 0), "land": (9, 0), "rtl": (6, 0), "hold": (5, 0)},
                    custom={"external": 4, "land": 9, "rtl": 6, "hold": 5})
#: the messages :class:`~mission.mavlink.readiness.Readiness` reads
READINESS_KINDS = frozenset({"SYS_STATUS", "GPS_RAW_INT", "EKF_STATUS_REPORT", "ESTIMATOR_STATUS", "STATUSTEXT"})
#: ArduPilot stream groups (REQUEST_DATA_STREAM) that carry each message the controller asks for
STREAM_GROUPS = {M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: M.MAV_DATA_STREAM_POSITION,
                 M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: M.MAV_DATA_STREAM_POSITION,
                 M.MAVLINK_MSG_ID_ATTITUDE: M.MAV_DATA_STREAM_EXTRA1,
                 M.MAVLINK_MSG_ID_SYS_STATUS: M.MAV_DATA_STREAM_EXTENDED_STATUS,
                 M.MAVLINK_MSG_ID_GPS_RAW_INT: M.MAV_DATA_STREAM_EXTENDED_STATUS,
                 M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: M.MAV_DATA_STREAM_EXTENDED_STATUS,
                 M.MAVLINK_MSG_ID_EKF_STATUS_REPORT: M.MAV_DATA_STREAM_EXTRA3,
                 M.MAVLINK_MSG_ID_SYSTEM_TIME: M.MAV_DATA_STREAM_EXTRA3}
RESULT_NAMES = {v: k for k, v in vars(M).items() if k.startswith("MAV_RESULT_") and isinstance(v, int)}
#: HEARTBEAT types that are never the autopilot the link follows
NOT_AUTOPILOTS = frozenset({M.MAV_TYPE_GCS, M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_TYPE_GIMBAL, M.MAV_TYPE_CAMERA,
                            M.MAV_TYPE_ANTENNA_TRACKER, M.MAV_TYPE_ADSB})
DISARM_HOLD_S = 1.2      # a "disarmed" HEARTBEAT counts after this long with none "armed" since, if telemetry agrees
DISARM_BELIEVE_S = 5.0   # ... or after this long whatever telemetry says


@dataclass
class VehicleState:
    """What the link knows of the vehicle (updated by the receiver thread)."""
    heartbeat_wall_s: float = -math.inf
    message_wall_s: float = -math.inf      # newest message of any kind from the autopilot
    armed: bool = False
    custom_mode: int = 0
    system_status: int = 0
    landed_state: int = M.MAV_LANDED_STATE_UNDEFINED
    prearm_ok: Optional[bool] = None       # SYS_STATUS prearm bit, None if the autopilot does not report it
    home_amsl_m: Optional[float] = None    # from GLOBAL_POSITION_INT (alt - relative_alt)
    boot_s: float = -math.inf              # newest time_boot_ms seen, seconds
    # HOME_POSITION: lat, lon (deg), alt (m AMSL), x, y, z (local NED m)
    home: Optional[tuple[float, float, float, float, float, float]] = None
    # GPS_GLOBAL_ORIGIN: lat, lon (deg), alt (m AMSL) of the local frame's origin
    gps_origin: Optional[tuple[float, float, float]] = None
    system_time: Optional[tuple[float, float]] = None   # the newest SYSTEM_TIME with a UTC: (boot s, UTC − boot s)

    @property
    def unix_minus_boot_s(self) -> Optional[float]:
        """SYSTEM_TIME: UTC − boot time (s); None until it carries a UTC."""
        return None if self.system_time is None else self.system_time[1]


class MavLink:
    """A MAVLink client over one pymavlink address. Positions NED metres, angles radians."""

    def __init__(self, address: str, *, poses: PoseBuffer | None = None, tlog=None,
                 on_pose: Callable[[float, np.ndarray, np.ndarray, np.ndarray], None] | None = None,
                 on_statustext: Callable[[int, str], None] | None = None,
                 signing_key: bytes | None = None, require_signing: bool = False,
                 on_refused: Callable[[str], None] | None = None, signing_link_id: int = 0,
                 signing_state_file: str | os.PathLike | None = None, target_system: int | None = None,
                 on_warning: Callable[[str], None] | None = None):
        self.address = address
        if require_signing and signing_key is None:
            raise LinkError("require_signing needs a signing key (fly.signing_key_file / --signing-key)")
        try:
            self.conn = mavutil.mavlink_connection(address, source_system=COMPANION_SYSTEM,
                                                   source_component=COMPANION_COMPONENT, autoreconnect=False)
        except Exception as e:  # noqa: BLE001 - pymavlink raises anything from OSError to SerialException
            raise LinkError(f"cannot open MAVLink address {address!r}: {e}") from None
        self.signed, self.require_signing = signing_key is not None, bool(require_signing)
        self.refused = 0                   # messages refused as unsigned or wrongly signed
        self.on_refused = on_refused
        self._refusal_reported = False
        self.signing: _signing.SigningSystem | None = None
        if signing_key is not None:
            # signing is MAVLink 2 only: switch now (as pymavlink would on the first v2 byte it receives,
            # replacing conn.mav and so dropping a signing setup made before)
            self.conn.auto_mavlink_version(b"\xfd")
            try:
                self.signing = _signing.SigningSystem(signing_key, signing_state_file, on_error=on_refused)
                self.signing.install(self.conn.mav, link_id=signing_link_id,
                                     accept_unsigned=None if require_signing else (lambda _mav, _msg_id: True))
            except _signing.SigningKeyError as e:
                self.conn.close()
                raise LinkError(str(e)) from None
        self.poses = poses or PoseBuffer()
        self.tlog, self.on_pose, self.on_statustext = tlog, on_pose, on_statustext
        self.state = VehicleState()
        self.dialect: Dialect | None = None
        self.target_system, self.target_component = 1, 1
        self.statustexts: collections.deque[tuple[float, int, str]] = collections.deque(maxlen=200)
        self.bad_bytes = 0
        self.pinned_system = target_system  # follow only this system's autopilot (None: the first autopilot heard)
        self.on_warning = on_warning
        self.ignored_heartbeats = 0        # autopilot HEARTBEATs of systems/components the link does not follow
        self.bad_values = 0                # telemetry with NaN/inf fields, dropped
        self._warned: set[tuple[int, int]] = set()
        self._disarm_claim: Optional[float] = None   # when HEARTBEATs began saying "disarmed" while armed
        self._silent = False               # no more HEARTBEATs of ours (go_silent)
        self.readiness = Readiness()       # what the autopilot says it lacks (SYS_STATUS, EKF, GPS, pre-arm texts)
        self.seen: dict[str, float] = {}   # message type -> monotonic s it last arrived from the autopilot
        self._acks: dict[int, tuple[int, float, int]] = {}   # command -> (result, wall, result_param2)
        self._timesync: Optional[tuple[int, int, float]] = None
        self._velocity = np.zeros(3)
        self._last_att = np.zeros(3)
        self._clock: collections.deque[tuple[float, float]] = collections.deque(maxlen=64)
        self._cond = threading.Condition()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive_loop, name="mavlink-rx", daemon=True)
        self._thread.start()
        self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="mavlink-hb", daemon=True)
        self._hb_thread.start()

    # ------------------------------------------------------------------ receiving
    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.05)
            except (OSError, ValueError, TypeError) as e:
                if self._stop.is_set():
                    return
                if isinstance(e, OSError):
                    time.sleep(0.01)       # an ICMP "port unreachable" on UDP: keep listening
                continue
            if msg is None:
                continue
            if msg.get_type() == "BAD_DATA":
                if getattr(msg, "reason", None) == _signing.REJECT_REASON:
                    self._refuse()
                    continue
                self.bad_bytes += len(getattr(msg, "data", b"")) or 1
                continue
            if self.tlog is not None:
                self.tlog.write(msg.get_msgbuf())
            try:
                self._handle(msg)
            except Exception:  # noqa: BLE001 - a malformed field must never kill the receiver
                continue

    def _refuse(self) -> None:
        self.refused += 1
        if not self._refusal_reported and self.on_refused is not None:
            self._refusal_reported = True          # once per link, to whoever listens by then
            try:
                self.on_refused(f"refusing unsigned or wrongly signed MAVLink on {self.address} "
                                "(fly.require_signing is on)")
            except Exception:  # noqa: BLE001 - a logging callback must never kill the receiver
                pass

    def _from_autopilot(self, msg) -> bool:
        if self.dialect is None or msg.get_srcSystem() != self.target_system:
            return False
        return msg.get_srcComponent() == self.target_component or msg.get_type() == "STATUSTEXT"

    def _handle(self, msg) -> None:
        """Dispatch one received message through :data:`HANDLERS` (HEARTBEAT from anyone; the rest only
        from the autopilot the link follows)."""
        kind = msg.get_type()
        now = time.monotonic()
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, now)
            return
        if not self._from_autopilot(msg):
            return
        self.state.message_wall_s = now
        self.seen[kind] = now
        if hasattr(msg, "time_boot_ms"):
            self.state.boot_s = max(self.state.boot_s, msg.time_boot_ms * 1e-3)
        if kind in READINESS_KINDS:
            self.readiness.px4 = self.dialect is PX4
            self.readiness.update(msg)
        handler = HANDLERS.get(kind)
        if handler is not None:
            handler(self, msg, now)

    def _on_heartbeat(self, msg, now: float) -> None:
        """The first autopilot HEARTBEAT (a vehicle type, an autopilot type; from ``target_system`` when
        pinned) chooses the (system, component) the link follows; other autopilots' HEARTBEATs are ignored,
        with a warning once per sender. "Armed" counts at once; "disarmed" while armed only when it holds
        and telemetry agrees (:meth:`_check_disarm`), so forged HEARTBEATs cannot end a flight."""
        if msg.type in NOT_AUTOPILOTS or msg.autopilot == M.MAV_AUTOPILOT_INVALID:
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        with self._cond:
            if self.dialect is None and self.pinned_system in (None, src[0]):
                self.dialect = PX4 if msg.autopilot == M.MAV_AUTOPILOT_PX4 else ARDUPILOT
                self.target_system, self.target_component = src
            if self.dialect is None or src != (self.target_system, self.target_component):
                self._ignore(src)
                return
            s = self.state
            s.heartbeat_wall_s = s.message_wall_s = now
            s.custom_mode, s.system_status = int(msg.custom_mode), int(msg.system_status)
            if msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED:
                s.armed, self._disarm_claim = True, None
            elif s.armed:
                if self._disarm_claim is None:
                    self._disarm_claim = now
                self._check_disarm(now)
            self._cond.notify_all()

    def _ignore(self, src: tuple[int, int]) -> None:
        self.ignored_heartbeats += 1
        if src in self._warned or len(self._warned) > 64:
            return
        self._warned.add(src)
        if self.on_warning is not None:
            following = (f"following system {self.target_system} component {self.target_component}"
                         if self.dialect is not None else f"waiting for system {self.pinned_system}")
            try:
                self.on_warning(f"ignoring autopilot HEARTBEATs of system {src[0]} component {src[1]} ({following})")
            except Exception:  # noqa: BLE001 - a logging callback must never kill the receiver
                pass

    def _check_disarm(self, now: float) -> None:
        """Believe a disarm (HEARTBEATs saying so since ``_disarm_claim``, none armed since) once it has held
        :data:`DISARM_HOLD_S` and telemetry agrees -- on the ground (EXTENDED_SYS_STATE, or within 0.5 m of
        home and still), falling, or a critical STATUSTEXT -- or once it has held :data:`DISARM_BELIEVE_S`.
        Called with ``_cond`` held."""
        claim = self._disarm_claim
        if claim is None or not self.state.armed or now - claim < DISARM_HOLD_S:
            return
        pos = self.poses.latest()[1] if self.poses.latest_time_s > -math.inf else None
        v_down = float(self._velocity[2])
        agrees = (self.state.landed_state == M.MAV_LANDED_STATE_ON_GROUND or v_down > 1.0
                  or (pos is not None and pos[2] > -0.5 and abs(v_down) < 0.3)
                  or any(w >= claim - 2.0 and sev <= M.MAV_SEVERITY_CRITICAL for (w, sev, _) in list(self.statustexts)))
        if agrees or now - claim >= DISARM_BELIEVE_S:
            self.state.armed, self._disarm_claim = False, None
            self._cond.notify_all()

    def _on_local_position(self, msg, now: float) -> None:
        t = msg.time_boot_ms * 1e-3
        pos, vel = np.array([msg.x, msg.y, msg.z]), np.array([msg.vx, msg.vy, msg.vz])
        if not (np.isfinite(pos).all() and np.isfinite(vel).all()):
            self.bad_values += 1           # never a NaN pose (a forged or corrupt message)
            return
        self._velocity = vel
        self._clock.append((now, t))
        self.poses.add_position(t, pos, vel)
        if self.on_pose is not None:
            self.on_pose(t, pos, vel, self._last_att.copy())
        with self._cond:
            self._check_disarm(now)
            self._cond.notify_all()

    def _on_attitude(self, msg, now: float) -> None:
        if not all(math.isfinite(x) for x in (msg.roll, msg.pitch, msg.yaw)):
            self.bad_values += 1
            return
        self._last_att = np.array([msg.roll, msg.pitch, msg.yaw])
        self.poses.add_attitude(msg.time_boot_ms * 1e-3, msg.roll, msg.pitch, msg.yaw)

    def _on_command_ack(self, msg, now: float) -> None:
        with self._cond:
            self._acks[msg.command] = (msg.result, now, getattr(msg, "result_param2", 0))
            self._cond.notify_all()

    def _on_statustext(self, msg, now: float) -> None:
        text = msg.text.rstrip("\x00") if isinstance(msg.text, str) else str(msg.text)
        self.statustexts.append((now, msg.severity, text))
        if self.on_statustext is not None:
            self.on_statustext(msg.severity, text)

    def _on_extended_sys_state(self, msg, now: float) -> None:
        with self._cond:
            self.state.landed_state = int(msg.landed_state)
            self._cond.notify_all()

    def _on_sys_status(self, msg, now: float) -> None:
        present = msg.onboard_control_sensors_present & M.MAV_SYS_STATUS_PREARM_CHECK or self.dialect is PX4
        with self._cond:
            self.state.prearm_ok = bool(msg.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK) \
                if present else None
            self._cond.notify_all()

    def _on_global_position(self, msg, now: float) -> None:
        self.state.home_amsl_m = (msg.alt - msg.relative_alt) * 1e-3

    def _on_home_position(self, msg, now: float) -> None:
        self.state.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3,
                           float(msg.x), float(msg.y), float(msg.z))

    def _on_gps_global_origin(self, msg, now: float) -> None:
        self.state.gps_origin = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)

    def _on_system_time(self, msg, now: float) -> None:
        if msg.time_unix_usec > 0:                     # 0: the autopilot has no UTC yet (no GPS time)
            boot_s = msg.time_boot_ms * 1e-3
            self.state.system_time = (boot_s, msg.time_unix_usec * 1e-6 - boot_s)

    def _on_timesync(self, msg, now: float) -> None:
        if msg.tc1 != 0:
            with self._cond:
                self._timesync = (int(msg.tc1), int(msg.ts1), time.monotonic_ns())
                self._cond.notify_all()

    def go_silent(self) -> None:
        """Send no more HEARTBEATs: the autopilot's own link-loss failsafe takes over (PX4: offboard loss;
        ArduPilot: FS_GCS_ENABLE with SYSID_MYGCS = our system id, 245)."""
        self._silent = True

    def _heartbeat_loop(self) -> None:
        # 1 Hz of autopilot time: a simulator at --speedup K hears us K times a wall second, so its
        # link-loss failsafes (ArduPilot FS_GCS_TIMEOUT in sim seconds) see what a real autopilot would
        while not self._stop.wait(1.0 / min(max(self.clock_ratio(), 1.0), 20.0)):
            if self._silent:
                continue
            try:
                self.send(self.conn.mav.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                                         M.MAV_STATE_ACTIVE))
            except (OSError, LinkError):
                pass

    # ------------------------------------------------------------------ sending
    def send(self, msg) -> float:
        """Send one message (any thread); returns the wall time (monotonic s) it left."""
        with self._send_lock:
            try:
                self.conn.mav.send(msg)
            except OSError as e:
                raise LinkError(f"cannot send on {self.address}: {e}") from None
            t = time.monotonic()
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf())
        return t

    # ------------------------------------------------------------------ waiting
    def wait_until(self, predicate: Callable[[], bool], timeout_s: float, what: str,
                   on_tick: Callable[[], None] | None = None) -> None:
        """Block until ``predicate()`` (checked on every state change) or raise :class:`LinkTimeout`."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LinkTimeout(f"timed out after {timeout_s:g} s waiting for {what}")
                self._cond.wait(min(left, 0.1))
                if on_tick is not None:
                    on_tick()

    def wait_heartbeat(self, timeout_s: float) -> Dialect:
        """The first autopilot HEARTBEAT: sets the dialect and the target system."""
        try:
            self.wait_until(lambda: self.dialect is not None and self.state.heartbeat_wall_s > -math.inf, timeout_s,
                            f"a HEARTBEAT from an autopilot on {self.address} (is it running and sending there?)")
        except LinkTimeout as e:
            if self.refused:
                raise LinkTimeout(f"timed out after {timeout_s:g} s waiting for a signed HEARTBEAT on {self.address}: "
                                  f"refused {self.refused} unsigned or wrongly signed messages (signing is required;"
                                  " does the autopilot sign with the same key?)") from None
            raise e from None
        return self.dialect

    def heartbeat_age_s(self) -> float:
        """Seconds since the last HEARTBEAT of the autopilot."""
        return time.monotonic() - self.state.heartbeat_wall_s

    def silence_s(self) -> float:
        """Seconds since the last message of any kind from the autopilot."""
        return time.monotonic() - self.state.message_wall_s

    def mode_role(self) -> str:
        return self.dialect.mode_role(self.state.custom_mode) if self.dialect else "unknown"

    # ------------------------------------------------------------------ commands
    def command(self, command: int, params: tuple[float, ...] = (), *, timeout_s: float = 3.0,
                retries: int = 4) -> int:
        """COMMAND_LONG and its COMMAND_ACK, sent again (confirmation + 1) when no ACK comes within ``timeout_s``:
        5 tries by default, so a link losing 20 % each way fails a command 0.6 % of the time, not 4.7 %.
        Raises :class:`CommandRejected` unless ACCEPTED."""
        p = list(params) + [0.0] * (7 - len(params))
        name = mavutil.mavlink.enums["MAV_CMD"][command].name if command in mavutil.mavlink.enums["MAV_CMD"] else str(command)
        for attempt in range(retries + 1):
            with self._cond:
                self._acks.pop(command, None)
            sent = self.send(self.conn.mav.command_long_encode(self.target_system, self.target_component, command,
                                                               attempt, *p))
            try:
                self.wait_until(lambda sent=sent: command in self._acks and self._acks[command][1] >= sent
                                and self._acks[command][0] != M.MAV_RESULT_IN_PROGRESS,
                                timeout_s, f"COMMAND_ACK of {name}")
            except LinkTimeout:
                if attempt == retries:
                    raise
                continue
            result = self._acks[command][0]
            if result == M.MAV_RESULT_ACCEPTED:
                return result
            why = self.recent_statustext(since_wall_s=sent - 0.05)
            raise CommandRejected(f"{name} refused ({RESULT_NAMES.get(result, result)})"
                                  + (f": {why}" if why else ""), result)
        raise LinkTimeout(f"no COMMAND_ACK of {name}")  # pragma: no cover - loop always returns or raises

    def recent_statustext(self, since_wall_s: float) -> str:
        time.sleep(0)  # let the receiver deliver the STATUSTEXT that usually follows a refusal
        texts = [t for (w, _, t) in list(self.statustexts) if w >= since_wall_s]
        return "; ".join(texts[-2:])

    def request_interval(self, msg_id: int, rate_hz: float, timeout_s: float = 3.0) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL; False (not an error) if the autopilot refuses or ignores it."""
        try:
            self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 1e6 / rate_hz), timeout_s=timeout_s, retries=1)
            return True
        except LinkError:
            return False

    def request_streams(self, rates_hz: dict[int, float]) -> None:
        """Ask for each message id at its rate (Hz) without waiting for answers: SET_MESSAGE_INTERVAL, and
        for ArduPilot also REQUEST_DATA_STREAM for the groups that carry them (some firmwares honour only
        that). Call it again for what has not arrived: ArduPilot may drop requests made while it boots."""
        if self.dialect is ARDUPILOT:
            groups: dict[int, float] = {}
            for msg_id, hz in rates_hz.items():
                g = STREAM_GROUPS.get(msg_id)
                if g is not None:
                    groups[g] = max(groups.get(g, 0.0), hz)
            for g, hz in groups.items():
                self.send(self.conn.mav.request_data_stream_encode(self.target_system, self.target_component, g,
                                                                   max(1, min(int(round(hz)), 65535)), 1))
        for msg_id, hz in rates_hz.items():
            self.send(self.conn.mav.command_long_encode(self.target_system, self.target_component,
                                                        M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / hz,
                                                        0, 0, 0, 0, 0))

    def seen_within(self, kind: str, seconds: float) -> bool:
        """Whether a ``kind`` message (e.g. "LOCAL_POSITION_NED") came from the autopilot in the last ``seconds``."""
        return time.monotonic() - self.seen.get(kind, -math.inf) <= seconds

    def set_mode(self, role: str, timeout_s: float = 5.0, resend_s: float = 1.0) -> None:
        """Switch to the dialect's mode for ``role`` and wait until the HEARTBEAT shows it, sending the
        command again every ``resend_s`` while it does not (ArduPilot accepts and then loses mode changes
        made while it boots). Refusals raise :class:`CommandRejected`."""
        main, sub = self.dialect.modes[role]
        deadline = time.monotonic() + timeout_s
        while True:
            self.command(M.MAV_CMD_DO_SET_MODE, (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub), timeout_s=timeout_s)
            left = deadline - time.monotonic()
            try:
                self.wait_until(lambda: self.mode_role() == role, max(min(resend_s, left), 0.0),
                                f"the HEARTBEAT to show mode {role}")
                return
            except LinkTimeout:
                if time.monotonic() >= deadline:
                    raise LinkTimeout(f"timed out after {timeout_s:g} s waiting for the HEARTBEAT to show mode "
                                      f"{role} (sent {self.dialect.name} mode {main}/{sub}; it shows "
                                      f"{self.mode_role()})") from None

    def arm(self, timeout_s: float = 3.0) -> None:
        self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout_s=timeout_s)
        self.wait_until(lambda: self.state.armed, timeout_s, "the HEARTBEAT to show the vehicle armed")

    def takeoff(self, altitude_m: float, timeout_s: float = 3.0) -> None:
        """NAV_TAKEOFF to ``altitude_m`` above home (PX4: sent as AMSL from GLOBAL_POSITION_INT)."""
        if self.dialect is PX4:
            alt = altitude_m + self.state.home_amsl_m if self.state.home_amsl_m is not None else float("nan")
        else:
            alt = altitude_m
        self.command(M.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, float("nan"), float("nan"), float("nan"), alt),
                     timeout_s=timeout_s)

    def land(self, timeout_s: float = 3.0) -> None:
        self.command(M.MAV_CMD_NAV_LAND, (0, 0, 0, float("nan"), float("nan"), float("nan"), float("nan")),
                     timeout_s=timeout_s)

    def return_to_launch(self, timeout_s: float = 3.0) -> None:
        self.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH, (), timeout_s=timeout_s)

    def send_position_target(self, position_ned: np.ndarray, yaw_rad: float = 0.0) -> float:
        """One SET_POSITION_TARGET_LOCAL_NED (position + yaw); returns the send time."""
        p = np.asarray(position_ned, dtype=np.float64)
        boot_ms = int(max(self.state.boot_s, 0.0) * 1000) & 0xFFFFFFFF
        return self.send(self.conn.mav.set_position_target_local_ned_encode(
            boot_ms, self.target_system, self.target_component, M.MAV_FRAME_LOCAL_NED, POSITION_TYPE_MASK,
            float(p[0]), float(p[1]), float(p[2]), 0, 0, 0, 0, 0, 0, float(yaw_rad), 0))

    def timesync(self, timeout_s: float = 1.0) -> Optional[float]:
        """Offset (s) of the autopilot clock from ours: autopilot_s ≈ time.monotonic() + offset. None if unanswered."""
        ts1 = time.monotonic_ns()
        with self._cond:
            self._timesync = None
        self.send(self.conn.mav.timesync_encode(0, ts1))
        try:
            self.wait_until(lambda: self._timesync is not None and self._timesync[1] == ts1, timeout_s,
                            "a TIMESYNC reply")
        except LinkTimeout:
            return None
        tc1, _, t_rx = self._timesync
        return (tc1 - (ts1 + t_rx) / 2) * 1e-9

    def clock_samples(self) -> list[tuple[float, float]]:
        """(monotonic arrival s, time_boot_ms s) of the recent LOCAL_POSITION_NED, oldest first (the boot
        clock of :class:`mission.lidar.clock.BootClock`)."""
        return list(self._clock)

    def clock_ratio(self) -> float:
        """Autopilot seconds per wall second, measured over the last second of LOCAL_POSITION_NED
        (1 for a real autopilot; K for a simulator at ``--speedup K``)."""
        samples = list(self._clock)
        if len(samples) < 2:
            return 1.0
        w1, b1 = samples[-1]
        w0, b0 = next(((w, b) for w, b in samples if w1 - w <= 1.0), samples[0])
        if w1 - w0 < 0.2 or b1 <= b0:
            return 1.0
        return (b1 - b0) / (w1 - w0)

    @property
    def velocity_ned(self) -> np.ndarray:
        return self._velocity.copy()

    # ------------------------------------------------------------------ closing
    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._hb_thread.join(timeout=1.5)
        try:
            self.conn.close()
        except OSError:
            pass
        if self.signing is not None:
            self.signing.close()              # the signing timestamp, saved for the next start


#: message type -> handler(link, msg, monotonic arrival s), for messages from the followed autopilot
#: (HEARTBEAT is handled before the table: it also chooses that autopilot).
HANDLERS: dict[str, Callable[[MavLink, object, float], None]] = {
    "LOCAL_POSITION_NED": MavLink._on_local_position,
    "ATTITUDE": MavLink._on_attitude,
    "COMMAND_ACK": MavLink._on_command_ack,
    "STATUSTEXT": MavLink._on_statustext,
    "EXTENDED_SYS_STATE": MavLink._on_extended_sys_state,
    "SYS_STATUS": MavLink._on_sys_status,
    "GLOBAL_POSITION_INT": MavLink._on_global_position,
    "TIMESYNC": MavLink._on_timesync,
    "HOME_POSITION": MavLink._on_home_position,
    "GPS_GLOBAL_ORIGIN": MavLink._on_gps_global_origin,
    "SYSTEM_TIME": MavLink._on_system_time,
}


class SetpointStreamer:
    """Sends the current position target at ``rate_hz`` (autopilot clock) from its own thread
    (OFFBOARD needs a stream; a simulator running K times faster gets it K times as often, ≤ 250 Hz).

    ``set_target`` changes the target; ``first_send_s`` is when the newest target first went out.
    """

    def __init__(self, link: MavLink, rate_hz: float):
        self.link, self.period = link, 1.0 / rate_hz
        self._target: Optional[tuple[np.ndarray, float]] = None
        self._new = threading.Event()
        self._lock = threading.Lock()
        self.first_send_s: Optional[float] = None
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="setpoints", daemon=True)

    def start(self, position_ned: np.ndarray, yaw_rad: float = 0.0) -> None:
        self.set_target(position_ned, yaw_rad)
        self._thread.start()

    def set_target(self, position_ned: np.ndarray, yaw_rad: float = 0.0) -> float:
        """New target, sent at once from the calling thread; returns that send time."""
        with self._lock:
            self._target = (np.asarray(position_ned, dtype=np.float64).copy(), float(yaw_rad))
            t = self.link.send_position_target(*self._target)
            self.first_send_s = t
            self.sent += 1
        return t

    @property
    def target(self) -> Optional[np.ndarray]:
        with self._lock:
            return None if self._target is None else self._target[0].copy()

    def _loop(self) -> None:
        # rate_hz is in autopilot time: against a sped-up simulator the stream is sent faster (≤ 250 Hz)
        while not self._stop.wait(max(self.period / max(self.link.clock_ratio(), 1.0), 0.004)):
            with self._lock:
                if self._target is None:
                    continue
                try:
                    self.link.send_position_target(*self._target)
                    self.sent += 1
                except LinkError:
                    pass

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
