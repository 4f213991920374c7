"""A MAVLink vehicle emulator on a UDP port: what ``ppacap fly --drone mavlink`` is tested against.

It speaks real MAVLink 2 through pymavlink and behaves as PX4 SITL (SIH) and ArduCopter SITL were
seen to (docs/live.md, "Against the real flight stacks"): PX4 streams LOCAL_POSITION_NED (30 Hz),
ATTITUDE (100 Hz) and GLOBAL_POSITION_INT (50 Hz) unasked and acknowledges every command twice;
ArduCopter streams nothing but its heartbeat until asked with MAV_CMD_SET_MESSAGE_INTERVAL. Both
honour that command, DO_SET_MODE (refused: PX4 TEMPORARILY_REJECTED, ArduPilot FAILED), arming
(refused until the estimator is ready) and takeoff (ArduCopter: in GUIDED, to a height above
home; PX4: to an altitude above mean sea level, then Hold), and disarm when left on the ground.
Position targets (with a velocity feed-forward when they carry one, which ArduCopter also adds to
the target until GUID_TIMEOUT) are followed in OFFBOARD / GUIDED with first-order dynamics as slow
as the real position controllers. PX4's offboard loss (COM_OF_LOSS_T) with no RC is a Return (RTL), reported
as MAV_STATE_CRITICAL, which setpoints streaming again end by putting the vehicle back in OFFBOARD;
ArduPilot's GUIDED targets never time out, and its GCS failsafe (FS_GCS_ENABLE, off by default)
returns when the ground station's heartbeat (system id 255) stops. ``drop_link`` cuts the link
both ways for a while; ``lie`` makes it report a position it is not at; with a signing key,
unsigned or wrongly signed packets are dropped by the parser. The emulator works in NED.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from enum import Enum
from typing import Self

import numpy as np

from ppacap.backends.mavlink.link import mavutil_module, refuse_unsigned


class Autopilot(str, Enum):
    PX4 = "px4"
    ARDUPILOT = "ardupilot"


class Rc(str, Enum):
    """The operator's radio, as ArduCopter's LOITER reads its throttle stick."""

    CENTRED = "centred"
    """An RC with its sticks centred: LOITER holds its altitude."""
    NONE = "none"
    """No RC, as SITL without a joystick: the throttle reads minimum and LOITER descends at PILOT_SPEED_DN (2.5 m/s)."""


class Start(str, Enum):
    """Where the emulated vehicle is when the emulator starts."""

    HOVERING = "hovering"
    """Armed and hovering at ``position_ned_m`` in the hold mode (PX4 Hold, ArduCopter LOITER; GUIDED with ``Rc.NONE``), as after the operator's takeoff."""
    LANDED = "landed"
    """Disarmed on the ground below ``position_ned_m``, its estimator not yet ready: the operator arms and takes off."""


@dataclass(frozen=True)
class EmulatorDynamics:
    """How the emulated vehicle moves towards its position target (NED).

    The default gain is the real stacks': a target held 1 m ahead of PX4 SIH (the loop's step
    limit) moved it at 0.76 m/s, and ArduCopter's 3 m move settled within 0.3 m in 2.5 s."""

    gain_per_s: float = 0.9
    max_speed_mps: float = 4.0
    max_climb_mps: float = 1.0
    max_yaw_rate_radps: float = math.radians(120.0)


@dataclass(frozen=True)
class Failsafes:
    """The autopilot's failsafe settings, as its parameters name them."""

    offboard_loss_s: float = 1.0
    """PX4 COM_OF_LOSS_T: OFFBOARD without setpoints for this long is the offboard-loss failsafe."""
    gcs_loss_s: float | None = None
    """ArduPilot FS_GCS_ENABLE (RTL) with FS_GCS_TIMEOUT: no GCS heartbeat for this long, armed, returns; None: disabled (the default)."""
    return_altitude_m: float | None = None
    """The return's altitude above home (default: what the stacks did here, PX4 5 m from close by, ArduCopter RTL_ALT 15 m)."""


DEFAULT_RATES_HZ = {
    Autopilot.PX4: {"LOCAL_POSITION_NED": 30.0, "ATTITUDE": 100.0, "GLOBAL_POSITION_INT": 50.0},
    Autopilot.ARDUPILOT: {},
}
"""What each stack streamed on the companion link before anything was asked (PX4's onboard instance; ArduCopter's SERIAL1)."""
READY_S = {Autopilot.PX4: 3.3, Autopilot.ARDUPILOT: 42.0}
"""Seconds from start until each stack's estimator let it arm (ArduCopter: "EKF3 IMU0 is using GPS")."""
HOLD_MODE = {Autopilot.PX4: "LOITER", Autopilot.ARDUPILOT: "LOITER"}
"""The mode a hovering vehicle holds in (pymavlink's name for PX4 Hold, AUTO.LOITER, is LOITER)."""
HOME_LATLON_DEG = (47.397742, 8.545594)
HOME_AMSL_M = 489.0
GCS_SYSTEM_ID = 255
"""ArduPilot's SYSID_MYGCS: only this system's heartbeats keep its GCS failsafe quiet."""
GUIDED_TIMEOUT_S = 3.0
"""ArduCopter GUID_TIMEOUT: how long it moves a position target by the target's velocity after the last one."""
DISARM_ON_GROUND_S = 10.0
"""Both stacks disarm a vehicle armed and left on the ground (PX4 COM_DISARM_PRFLT, ArduCopter DISARM_DELAY)."""


class VehicleEmulator:
    """One emulated multirotor on a UDP port, in a thread (see ``Start`` for where it begins)."""

    def __init__(
        self,
        port: int,
        *,
        autopilot: Autopilot = Autopilot.PX4,
        start: Start = Start.HOVERING,
        position_ned_m: tuple[float, float, float] = (0.0, 0.0, -2.0),
        yaw_ned_rad: float = 0.0,
        signing_key: bytes | None = None,
        offboard_loss_s: float = 1.0,
        failsafes: Failsafes | None = None,
        ready_s: float | None = None,
        rc: Rc = Rc.CENTRED,
        dynamics: EmulatorDynamics = EmulatorDynamics(),
        rate_hz: float = 50.0,
        system_id: int = 1,
    ) -> None:
        """``offboard_loss_s`` is ``failsafes.offboard_loss_s`` when no ``failsafes`` are given;
        ``ready_s`` overrides ``READY_S`` (how long a landed vehicle refuses to arm)."""
        mavutil = mavutil_module()
        self._mavlink = mavutil.mavlink
        self._mavutil = mavutil
        self.autopilot = Autopilot(autopilot)
        self.system_id = system_id
        self._connection = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=system_id, source_component=1)
        if signing_key is not None:
            self._connection.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=refuse_unsigned)
        self._lock = threading.Lock()
        self.failsafes = failsafes if failsafes is not None else Failsafes(offboard_loss_s=offboard_loss_s)
        landed = Start(start) is Start.LANDED
        self.position_ned_m = np.array(position_ned_m, dtype=float)
        if landed:
            self.position_ned_m[2] = 0.0
        self.home_ned_m = np.array([self.position_ned_m[0], self.position_ned_m[1], 0.0]) if landed else np.zeros(3)
        """Where a return goes: the local origin, from which a hovering vehicle took off (or where a landed one stands)."""
        self.velocity_ned_mps = np.zeros(3)
        self.yaw_ned_rad = float(yaw_ned_rad)
        self.gimbal_pitch_rad = 0.0
        """Last commanded gimbal pitch (MAVLink sign: positive up)."""
        self.armed = not landed
        if landed:
            self.mode = HOLD_MODE[self.autopilot] if self.autopilot is Autopilot.PX4 else "STABILIZE"
        elif self.autopilot is Autopilot.ARDUPILOT and Rc(rc) is Rc.NONE:
            self.mode = "GUIDED"  # with no RC, LOITER would descend: where SITL's pilot leaves ArduCopter
        else:
            self.mode = HOLD_MODE[self.autopilot]
        self.failsafe = ""
        """The failsafe in force ("offboard loss", "GCS loss"), empty when none."""
        self._resume_mode = ""  # PX4: the mode its user intended when the failsafe began, resumed when it clears
        self.setpoints_accepted = 0
        self.targets_ned_m: list[np.ndarray] = []
        """Every position target received, in order (NED)."""
        self.target_yaws_ned_rad: list[float] = []
        """The yaw of each of those targets (NED heading)."""
        self._lie: tuple[np.ndarray, float] | None = None
        self.mode_requests: list[tuple[float, float]] = []
        """(param1, param2) of every DO_SET_MODE received."""
        self.texts: list[str] = []
        """Every STATUSTEXT sent."""
        self._target: tuple[np.ndarray, float] | None = None
        self._target_velocity = np.zeros(3)  # the target's feed-forward velocity, when it has one
        self._climb_to_m: float | None = None  # a takeoff's height above home, until reached
        self._last_setpoint_s = -math.inf
        self._last_gcs_s: float | None = None
        self._armed_on_ground_s: float | None = None
        self._link_down_until_s = -math.inf
        self._dynamics = dynamics
        self._rc = Rc(rc)
        self._period_s = 1.0 / rate_hz
        self._boot_s = time.monotonic()
        self._ready_at_s = self._boot_s + (READY_S[self.autopilot] if ready_s is None else ready_s) if landed else self._boot_s
        self._ready_said = not landed
        self._intervals_s = {name: 1.0 / hz for name, hz in DEFAULT_RATES_HZ[self.autopilot].items()}
        self._next_send_s: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ppacap-vehicle-emulator", daemon=True)

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        self._connection.close()

    @property
    def offboard_mode(self) -> str:
        return "OFFBOARD" if self.autopilot is Autopilot.PX4 else "GUIDED"

    @property
    def signing_rejected(self) -> int:
        """Packets the parser refused for a missing or wrong signature."""
        return self._connection.mav.signing.reject_count

    @property
    def local_port(self) -> int:
        """The UDP port the emulator sends from (and receives on)."""
        return self._connection.port.getsockname()[1]

    @property
    def stream_rates_hz(self) -> dict[str, float]:
        """The messages streamed now and their rates (what SET_MESSAGE_INTERVAL asked for, or the stack's default)."""
        with self._lock:
            return {name: 1.0 / interval for name, interval in self._intervals_s.items()}

    def drop_link(self, duration_s: float) -> None:
        """Cut the link both ways for ``duration_s``: nothing sent, everything received discarded."""
        with self._lock:
            self._link_down_until_s = time.monotonic() + duration_s

    def lie(self, position_ned_m: tuple[float, float, float], duration_s: float) -> None:
        """Report ``position_ned_m`` instead of the true position for ``duration_s`` (the vehicle does not move there)."""
        with self._lock:
            self._lie = (np.array(position_ned_m, dtype=float), time.monotonic() + duration_s)

    def set_mode(self, mode: str) -> None:
        """The operator switches the mode (from the RC or a ground station): it also ends a failsafe."""
        with self._lock:
            self._enter(mode)

    # the vehicle's thread

    def _enter(self, mode: str) -> None:
        """A mode selected by the operator or a command: it ends a takeoff and a failsafe."""
        self.mode, self.failsafe, self._resume_mode, self._climb_to_m = mode, "", "", None

    def _text(self, text: str, severity: int) -> None:
        self.texts.append(text)
        self._connection.mav.statustext_send(severity, text.encode())

    def _ack(self, command: int, result: int) -> None:
        for _ in range(2 if self.autopilot is Autopilot.PX4 else 1):  # PX4's onboard link carries every ACK twice
            self._connection.mav.command_ack_send(command, result)

    def _custom_mode(self) -> int:
        if self.autopilot is Autopilot.PX4:
            _, main, sub = self._mavutil.px4_map[self.mode]
            return (main << 16) | (sub << 24)
        return self._mavutil.mode_mapping_byname(self._mavlink.MAV_TYPE_QUADROTOR)[self.mode]

    def _system_status(self) -> int:
        if self.failsafe and self.armed:
            return self._mavlink.MAV_STATE_CRITICAL
        return self._mavlink.MAV_STATE_ACTIVE if self.armed else self._mavlink.MAV_STATE_STANDBY

    def _run(self) -> None:
        next_heartbeat = time.monotonic()
        last = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                linked = now >= self._link_down_until_s
                self._receive(now, linked)
                self._failsafes(now)
                self._move(now - last, now)
                last = now
                if not self._ready_said and now >= self._ready_at_s:
                    self._ready_said = True
                    if linked and self.autopilot is Autopilot.ARDUPILOT:
                        self._text("EKF3 IMU0 is using GPS", self._mavlink.MAV_SEVERITY_INFO)
                if linked and now >= next_heartbeat:
                    base = self._mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (self._mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                    autopilot = (
                        self._mavlink.MAV_AUTOPILOT_PX4 if self.autopilot is Autopilot.PX4 else self._mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
                    )
                    self._connection.mav.heartbeat_send(
                        self._mavlink.MAV_TYPE_QUADROTOR, autopilot, base, self._custom_mode(), self._system_status()
                    )
                if now >= next_heartbeat:
                    next_heartbeat += 1.0
                if linked:
                    self._stream(now)
            time.sleep(self._period_s)

    def _stream(self, now: float) -> None:
        """Each streamed message when it is due (at most once per pass of the thread)."""
        boot_ms = int((now - self._boot_s) * 1000)
        lying = self._lie is not None and now < self._lie[1]
        (x, y, z), (vx, vy, vz) = (self._lie[0] if self._lie is not None and lying else self.position_ned_m, self.velocity_ned_mps)
        mav = self._connection.mav
        for name, interval_s in self._intervals_s.items():
            due = self._next_send_s.get(name, now)
            if now < due:
                continue
            self._next_send_s[name] = max(due + interval_s, now - interval_s)
            if name == "LOCAL_POSITION_NED":
                mav.local_position_ned_send(boot_ms, x, y, z, vx, vy, vz)
            elif name == "ATTITUDE":
                mav.attitude_send(boot_ms, 0.0, 0.0, self.yaw_ned_rad, 0.0, 0.0, 0.0)
            elif name == "GLOBAL_POSITION_INT":
                lat, lon = HOME_LATLON_DEG
                lat += math.degrees(x / 6378137.0)
                lon += math.degrees(y / (6378137.0 * math.cos(math.radians(lat))))
                heading_cdeg = int(math.degrees(self.yaw_ned_rad) % 360 * 100)
                mav.global_position_int_send(
                    boot_ms, int(lat * 1e7), int(lon * 1e7), int((HOME_AMSL_M - z) * 1000), int(-z * 1000),
                    int(vx * 100), int(vy * 100), int(vz * 100), heading_cdeg,
                )  # fmt: skip

    def _receive(self, now: float, linked: bool) -> None:
        while (message := self._connection.recv_match(blocking=False)) is not None:
            if not linked:
                continue
            kind = message.get_type()
            if kind == "HEARTBEAT" and message.get_srcSystem() == GCS_SYSTEM_ID:
                self._last_gcs_s = now
            elif kind == "SET_POSITION_TARGET_LOCAL_NED" and message.target_system == self.system_id:
                self._target = (np.array([message.x, message.y, message.z]), float(message.yaw))
                with_velocity = not message.type_mask & (8 | 16 | 32)
                self._target_velocity = np.array([message.vx, message.vy, message.vz]) if with_velocity else np.zeros(3)
                self.targets_ned_m.append(self._target[0])
                self.target_yaws_ned_rad.append(self._target[1])
                self._last_setpoint_s = now
                self.setpoints_accepted += 1
            elif kind == "GIMBAL_MANAGER_SET_PITCHYAW":
                self.gimbal_pitch_rad = float(message.pitch)
            elif kind == "COMMAND_LONG":
                self._command(message, now)

    def _command(self, message, now: float) -> None:
        mavlink, command = self._mavlink, message.command
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            self._ack(command, self._set_mode_from(message, now))
        elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._ack(command, self._set_interval(int(message.param1), message.param2))
        elif command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self._ack(command, self._arm(message.param1 == 1.0, now))
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            self._ack(command, self._takeoff(message.param7))
        else:
            self._ack(command, mavlink.MAV_RESULT_UNSUPPORTED)

    def _refused(self) -> int:
        return self._mavlink.MAV_RESULT_TEMPORARILY_REJECTED if self.autopilot is Autopilot.PX4 else self._mavlink.MAV_RESULT_FAILED

    def _set_interval(self, message_id: int, interval_us: float) -> int:
        names = {"LOCAL_POSITION_NED", "ATTITUDE", "GLOBAL_POSITION_INT"}
        name = next((n for n in names if getattr(self._mavlink, f"MAVLINK_MSG_ID_{n}") == message_id), None)
        if name is None:
            return self._mavlink.MAV_RESULT_UNSUPPORTED
        if interval_us == -1:
            self._intervals_s.pop(name, None)
        elif interval_us > 0:
            self._intervals_s[name] = interval_us / 1e6
        return self._mavlink.MAV_RESULT_ACCEPTED

    def _arm(self, arm: bool, now: float) -> int:
        if not arm:
            if self.position_ned_m[2] < -0.1:
                return self._refused()  # neither disarms in flight without forcing
            self.armed, self._armed_on_ground_s = False, None
            return self._mavlink.MAV_RESULT_ACCEPTED
        if now < self._ready_at_s:
            refusal = (
                "Arming denied: Resolve system health failures first" if self.autopilot is Autopilot.PX4 else "Arm: Need Position Estimate"
            )
            self._text(refusal, self._mavlink.MAV_SEVERITY_CRITICAL)
            return self._refused()
        if not self.armed:
            self.armed, self._armed_on_ground_s = True, now
            if self.autopilot is Autopilot.PX4:
                self._text("Armed by external command", self._mavlink.MAV_SEVERITY_INFO)
        return self._mavlink.MAV_RESULT_ACCEPTED

    def _takeoff(self, altitude_m: float) -> int:
        """ArduCopter: a height above home, in GUIDED; PX4: an altitude above mean sea level, then Hold."""
        if not self.armed or (self.autopilot is Autopilot.ARDUPILOT and self.mode != "GUIDED"):
            return self._refused()
        height = altitude_m - HOME_AMSL_M if self.autopilot is Autopilot.PX4 else altitude_m
        if not math.isfinite(height) or height <= 0.0:
            return self._mavlink.MAV_RESULT_DENIED
        self._climb_to_m = height
        self._target = None
        if self.autopilot is Autopilot.PX4:
            self.mode = "TAKEOFF"
        return self._mavlink.MAV_RESULT_ACCEPTED

    def _set_mode_from(self, message, now: float) -> int:
        self.mode_requests.append((message.param1, message.param2))
        if self.autopilot is Autopilot.PX4:
            custom = (int(message.param2) << 16) | (int(message.param3) << 24)
            mode = self._mavutil.interpret_px4_mode(int(message.param1), custom)
        else:
            mode = self._mavutil.mode_mapping_bynumber(self._mavlink.MAV_TYPE_QUADROTOR).get(int(message.param2), "UNKNOWN")
        if mode == "UNKNOWN":
            return self._refused()
        if self.autopilot is Autopilot.ARDUPILOT and mode in ("GUIDED", "LOITER", "RTL", "BRAKE") and now < self._ready_at_s:
            self._text(f"Mode change failed: {mode} requires position", self._mavlink.MAV_SEVERITY_WARNING)
            return self._refused()  # ArduCopter's position modes need its position estimate
        if mode == "OFFBOARD" and now - self._last_setpoint_s > self.failsafes.offboard_loss_s:
            return self._refused()  # PX4 enters OFFBOARD only while setpoints stream
        self._enter(mode)
        return self._mavlink.MAV_RESULT_ACCEPTED

    def _failsafes(self, now: float) -> None:
        """PX4's offboard loss (and its end when setpoints return), ArduPilot's GCS loss, the disarm on the ground."""
        silent_s = now - self._last_setpoint_s
        if self.autopilot is Autopilot.PX4 and self.mode == "OFFBOARD" and silent_s > self.failsafes.offboard_loss_s and self.armed:
            self._text("Failsafe activated", self._mavlink.MAV_SEVERITY_CRITICAL)
            self.mode, self.failsafe, self._resume_mode = "RTL", "offboard loss", "OFFBOARD"
        elif self.failsafe == "offboard loss" and silent_s <= self.failsafes.offboard_loss_s:
            self.mode, self.failsafe, self._resume_mode = self._resume_mode, "", ""  # the user's intention was OFFBOARD
        gcs_loss_s = self.failsafes.gcs_loss_s
        if (
            self.autopilot is Autopilot.ARDUPILOT and gcs_loss_s is not None and self._last_gcs_s is not None
            and now - self._last_gcs_s > gcs_loss_s and self.armed and not self.failsafe and self.position_ned_m[2] < -0.1
        ):  # fmt: skip
            self._text("GCS Failsafe On", self._mavlink.MAV_SEVERITY_CRITICAL)
            self.mode, self.failsafe = "RTL", "GCS loss"
        elif self.failsafe == "GCS loss" and self._last_gcs_s is not None and now - self._last_gcs_s <= 1.0:
            self.failsafe = ""  # the GCS is back: the failsafe clears, the vehicle stays in RTL
            self._text("GCS Failsafe Cleared", self._mavlink.MAV_SEVERITY_INFO)
        on_ground = self.position_ned_m[2] > -0.05
        if self.armed and on_ground and self._climb_to_m is None and self.mode != "OFFBOARD":
            self._armed_on_ground_s = now if self._armed_on_ground_s is None else self._armed_on_ground_s
            if now - self._armed_on_ground_s > DISARM_ON_GROUND_S:
                self.armed, self._armed_on_ground_s = False, None
        else:
            self._armed_on_ground_s = None

    def _goal(self) -> tuple[np.ndarray, float] | None:
        """Where the vehicle is flying now: a takeoff, a return, the position target, or nowhere (holding)."""
        if not self.armed:
            return None
        if self._climb_to_m is not None:
            goal = np.array([self.position_ned_m[0], self.position_ned_m[1], self.home_ned_m[2] - self._climb_to_m])
            if abs(self.position_ned_m[2] - goal[2]) < 0.05:
                self._climb_to_m = None
                if self.mode == "TAKEOFF":
                    self.mode = HOLD_MODE[self.autopilot]
            return goal, math.nan
        if self.mode == "RTL":
            return self._return_goal(), math.nan
        if self.autopilot is Autopilot.ARDUPILOT and self.mode == "LOITER" and self._rc is Rc.NONE:
            return np.array([self.position_ned_m[0], self.position_ned_m[1], 0.0]), math.nan  # down at the throttle's minimum
        if self.mode == self.offboard_mode and self._target is not None:
            return self._target
        return None

    def _return_goal(self) -> np.ndarray:
        """Climb to the return altitude, fly home above it, then land (and disarm once down)."""
        default = 5.0 if self.autopilot is Autopilot.PX4 else 15.0
        altitude = self.failsafes.return_altitude_m if self.failsafes.return_altitude_m is not None else default
        home, here = self.home_ned_m, self.position_ned_m
        if np.hypot(*(here[:2] - home[:2])) < 0.3:
            if here[2] > -0.05:  # down: disarmed; PX4 is back in the mode its user intended
                self.armed = False
                self.mode, self.failsafe = self._resume_mode or self.mode, ""
            return np.array([home[0], home[1], 0.0])
        if here[2] > -altitude + 0.3:
            return np.array([here[0], here[1], -altitude])
        return np.array([home[0], home[1], -altitude])

    def _move(self, dt_s: float, now: float) -> None:
        if self.autopilot is Autopilot.ARDUPILOT and self._target is not None and now - self._last_setpoint_s < GUIDED_TIMEOUT_S:
            position, yaw = self._target  # ArduCopter's GUIDED moves a position target by its velocity
            self._target = (position + self._target_velocity * dt_s, yaw)
        goal = self._goal()
        if goal is None:
            self.velocity_ned_mps = np.zeros(3)
            return
        target, yaw = goal
        dynamics = self._dynamics
        following = self.mode == self.offboard_mode and self._climb_to_m is None
        feedforward = self._target_velocity if following and now - self._last_setpoint_s < GUIDED_TIMEOUT_S else 0.0
        velocity = dynamics.gain_per_s * (target - self.position_ned_m) + feedforward
        speed = float(np.hypot(velocity[0], velocity[1]))
        if speed > dynamics.max_speed_mps:
            velocity[:2] *= dynamics.max_speed_mps / speed
        velocity[2] = min(max(velocity[2], -dynamics.max_climb_mps), dynamics.max_climb_mps)
        if self.autopilot is Autopilot.ARDUPILOT and self.mode == "LOITER" and self._rc is Rc.NONE:
            velocity = np.array([0.0, 0.0, 2.5])  # the throttle at its minimum: down at PILOT_SPEED_DN
        self.velocity_ned_mps = velocity
        self.position_ned_m = self.position_ned_m + velocity * dt_s
        self.position_ned_m[2] = min(self.position_ned_m[2], 0.0)  # the ground
        if math.isfinite(yaw):
            error = math.remainder(yaw - self.yaw_ned_rad, 2 * math.pi)
            turn = dynamics.max_yaw_rate_radps * dt_s
            self.yaw_ned_rad = math.remainder(self.yaw_ned_rad + max(-turn, min(turn, error)), 2 * math.pi)
