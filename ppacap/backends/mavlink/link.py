"""The MAVLink drone backend: PX4 (OFFBOARD) and ArduPilot (GUIDED) vehicles through pymavlink.

One I/O thread owns the connection. It reads HEARTBEAT, LOCAL_POSITION_NED and ATTITUDE,
streams the latest position setpoint at ``setpoint_rate_hz`` (also before the vehicle is in
OFFBOARD / GUIDED, which PX4 requires to enter it), sends its own heartbeat at 1 Hz, and
tracks the link: when the vehicle's heartbeat is missing for ``link_timeout_s`` it stops
commanding, and it resumes only once heartbeats are back and the vehicle is in OFFBOARD /
GUIDED again, a mode the operator (or ``Engage.AUTO`` once, at the start) selects. While the
vehicle's heartbeat reports a failsafe (MAV_STATE_CRITICAL) nothing is sent at all: a PX4 in its
offboard-loss failsafe (RTL) returns to OFFBOARD by itself when setpoints stream again. Every
reported position is checked against ``VehicleLimits`` (ppacap.backends.limits): an implausible
one stops commanding until reports are plausible again, and no setpoint outside the limits is
ever sent, a hold included. The vehicle is the one ``vehicle_sysid`` names, or the only one
heard at the start; traffic goes to its address only. Every change is reported by ``events``
for the recording. NED is converted in ``ppacap.backends.mavlink.ned`` only.
"""

from __future__ import annotations

import math
import os
import threading
import time
from enum import Enum
from pathlib import Path
from types import ModuleType
from typing import Self

import numpy as np

from ppacap.backends.drone import GIMBAL_PITCH_LIMITS_RAD, Setpoint, drone_from_camera
from ppacap.backends.limits import VehicleLimits
from ppacap.backends.mavlink import ned
from ppacap.errors import PpacapError
from ppacap.geometry.transforms import pose_from_transform
from ppacap.messages.foxglove import Vector3
from ppacap.messages.ppacap import DroneSource, DroneState

POSITION_ONLY_MASK = 8 | 16 | 32 | 64 | 128 | 256 | 2048
"""SET_POSITION_TARGET type_mask: use x, y, z and yaw; ignore velocity, acceleration and yaw rate."""
POSITION_VELOCITY_MASK = 64 | 128 | 256 | 2048
"""The same with the velocity as a feed-forward (PX4 OFFBOARD and ArduCopter GUIDED both take one)."""
FEEDFORWARD_S = 0.2
"""A setpoint's velocity is sent for this long after it (three frames at 15 Hz), then the target is held still."""


def mavutil_module() -> ModuleType:
    """pymavlink's mavutil speaking MAVLink 2 (MAVLINK20 must be set before its first import)."""
    os.environ.setdefault("MAVLINK20", "1")
    try:
        from pymavlink import mavutil
    except ImportError:
        raise PpacapError("the mavlink drone needs pymavlink: pip install pymavlink") from None
    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        raise PpacapError("pymavlink was imported speaking MAVLink 1: set MAVLINK20=1 before anything imports it")
    return mavutil


def load_signing_key(path: Path) -> bytes:
    """The 32-byte MAVLink 2 signing key from a file: 64 hex digits, or 32 raw bytes."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise PpacapError(f"{path}: cannot read the signing key: {exc.strerror}") from None
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == 32:
        return data
    raise PpacapError(f"{path}: a signing key is 64 hex digits or 32 raw bytes, this file has {len(data)} bytes")


def refuse_unsigned(_mav: object, _message_id: int) -> bool:
    """Refuse every packet without a valid signature (pymavlink counts them in ``signing.reject_count``)."""
    return False


class Engage(str, Enum):
    """Who puts the vehicle into OFFBOARD (PX4) or GUIDED (ArduPilot)."""

    AUTO = "auto"
    """ppacap requests it once, after streaming setpoints for a second; never again after a failsafe."""
    OPERATOR = "operator"
    """ppacap streams setpoints and waits for the operator to switch."""


class LinkState(str, Enum):
    STREAMING = "streaming"
    """Heartbeats arrive; setpoints stream, but the vehicle is not in OFFBOARD / GUIDED."""
    COMMANDING = "commanding"
    """The vehicle follows the setpoints."""
    LOST = "lost"
    """No heartbeat for link_timeout_s: nothing is sent until it is back."""
    FAILSAFE = "failsafe"
    """The vehicle's heartbeat reports a failsafe (MAV_STATE_CRITICAL or EMERGENCY): nothing is sent until it
    clears, since PX4 ends its offboard-loss failsafe and returns to OFFBOARD by itself once setpoints stream again."""


class MavlinkDrone:
    """A real (or SITL, or emulated) vehicle behind the drone interface; use as a context manager."""

    def __init__(
        self,
        url: str,
        *,
        signing_key: bytes | None = None,
        engage: Engage = Engage.AUTO,
        heartbeat_timeout_s: float = 10.0,
        link_timeout_s: float = 2.5,
        setpoint_rate_hz: float = 20.0,
        limits: VehicleLimits | None = None,
        vehicle_sysid: int | None = None,
        identify_s: float = 1.5,
    ) -> None:
        """``vehicle_sysid``: the vehicle to command; without it, a second vehicle heard within
        ``identify_s`` of the first heartbeat (vehicles send one a second) is an error."""
        mavutil = mavutil_module()
        self._mavlink = mavutil.mavlink
        self._mavutil = mavutil
        self.url = url
        self.engage = Engage(engage)
        self._link_timeout_s = link_timeout_s
        self._setpoint_period_s = 1.0 / setpoint_rate_hz
        self.limits = limits if limits is not None else VehicleLimits()
        try:
            self._connection = mavutil.mavlink_connection(
                url, source_system=255, source_component=self._mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
            )
        except Exception as exc:  # noqa: BLE001 (pymavlink raises bare OSError/ValueError/serial errors for bad URLs)
            raise PpacapError(f"cannot open MAVLink connection {url!r}: {exc}") from None
        if signing_key is not None:
            self._connection.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=refuse_unsigned)
        self._sender: tuple[str, int] | None = None  # udpin: the address of the latest datagram
        self._track_senders()
        self._lock = threading.Lock()
        self._events: list[str] = []
        self._position_ned_m: np.ndarray | None = None
        """The latest trusted reported position (never an implausible one)."""
        self._report: tuple[np.ndarray, float] | None = None  # the latest finite report (world frame) and when it came
        self._position_fault = ""
        self._plausible_since_s: float | None = None
        self._others: set[int] = set()
        self._velocity_ned_mps = np.zeros(3)
        self._attitude_rad = (0.0, 0.0, 0.0)
        self._desired: tuple[np.ndarray, float, float] | None = None  # NED position, NED yaw, gimbal pitch (down > 0)
        self._previous_setpoint: tuple[np.ndarray, float] | None = None  # NED position, when it came
        self._feedforward: tuple[np.ndarray, float] | None = None  # NED velocity of the setpoints, when
        self.gimbal_pitch_rad = 0.0
        """The commanded camera pitch below the horizon (the gimbal's own report is not read)."""
        self.mode = ""
        self._vehicle_failsafe = False
        self._mode_requested = False
        self.link_state = LinkState.STREAMING
        self._engaged_once = False
        self.setpoints_sent = 0
        self._stream_start_s: float | None = None
        self._wait_heartbeat(heartbeat_timeout_s, signed=signing_key is not None, sysid=vehicle_sysid, identify_s=identify_s)
        self._last_heartbeat_s = time.monotonic()
        self._request_streams()
        self._stop = threading.Event()
        self._fresh = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ppacap-mavlink", daemon=True)
        self._thread.start()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # the drone interface

    def send_setpoint(self, setpoint: Setpoint) -> None:
        """Stream this target from now on: the position, yaw and gimbal pitch that aim at ``look_at_m``;
        to PX4 with the velocity the setpoints move at as a feed-forward, without which it lagged: PX4
        SIH moved at 0.76 m/s towards a target held 1 m ahead (the loop's step limit). Not to ArduPilot:
        ArduCopter's GUIDED moves a position target by its velocity until GUID_TIMEOUT (3 s), so a
        3 s link loss let SITL fly on 14 m past the last setpoint."""
        position = np.asarray(setpoint.position_m, dtype=float)
        view = np.asarray(setpoint.look_at_m, dtype=float) - position
        yaw = math.atan2(view[1], view[0]) if math.hypot(view[0], view[1]) > 1e-6 else self._world_yaw()
        pitch = min(max(math.atan2(-view[2], math.hypot(view[0], view[1])), GIMBAL_PITCH_LIMITS_RAD[0]), GIMBAL_PITCH_LIMITS_RAD[1])
        target, now = ned.ned_from_world_point(position), time.monotonic()
        with self._lock:
            self._feedforward = (self._setpoint_velocity(target, now), now)
            self._previous_setpoint = (target, now)
            self._desired = (target, ned.ned_yaw_from_world(yaw), pitch)
            self.gimbal_pitch_rad = pitch
        self._fresh.set()  # the I/O thread sends it at once (within its 5 ms poll), not at the next stream tick

    def hold(self, position_m: np.ndarray | None = None) -> None:
        """Stream ``position_m`` (default: the vehicle's trusted position) with its heading; with no
        trusted position, or one outside the limits, stream nothing (the autopilot's failsafe holds)."""
        with self._lock:
            if position_m is not None:
                target = ned.ned_from_world_point(np.asarray(position_m, dtype=float))
            elif self._position_ned_m is not None and not self._position_fault:
                target = self._position_ned_m.copy()
            else:
                target = None
            self._desired = None if target is None else (target, self._attitude_rad[2], self.gimbal_pitch_rad)
            self._previous_setpoint = self._feedforward = None
        self._fresh.set()

    def _setpoint_velocity(self, target_ned_m: np.ndarray, now: float) -> np.ndarray:
        """How fast the setpoints move horizontally (NED, m/s): from the previous one, if it came
        within half a second, and never faster than ``limits.max_speed_mps``; still otherwise. Not
        vertically: with a vertical one PX4 SIH overshot a descent to the 1 m floor down to 0.14 m."""
        if self._previous_setpoint is None:
            return np.zeros(3)
        previous, then = self._previous_setpoint
        interval = now - then
        if not 0.0 < interval <= 0.5:
            return np.zeros(3)
        velocity = (target_ned_m - previous) / max(interval, 1.0 / 60.0)
        velocity[2] = 0.0
        speed = float(np.linalg.norm(velocity))
        if not math.isfinite(speed):
            return np.zeros(3)
        return velocity * min(1.0, self.limits.max_speed_mps / speed) if speed > 0.0 else velocity

    def advance(self, dt_s: float) -> None:
        """Nothing to integrate: a real vehicle moves on the wall clock."""

    @property
    def position_m(self) -> np.ndarray:
        return self.world_from_drone()[:3, 3]

    @property
    def link_alive(self) -> bool:
        return self.link_state is not LinkState.LOST

    @property
    def fault(self) -> str:
        if not self.link_alive:
            return "link lost"
        if self.link_state is LinkState.FAILSAFE:
            return f"vehicle failsafe ({self.mode})"
        return self._position_fault

    def world_from_drone(self) -> np.ndarray:
        """4x4 pose from the latest LOCAL_POSITION_NED and ATTITUDE."""
        with self._lock:
            position = self._position_ned_m if self._position_ned_m is not None else np.zeros(3)
            return ned.world_from_drone(position, *self._attitude_rad)

    def world_from_camera(self) -> np.ndarray:
        return self.world_from_drone() @ drone_from_camera(self.gimbal_pitch_rad)

    def state(self, stamp_ns: int) -> DroneState:
        with self._lock:
            velocity = ned.world_from_ned_point(self._velocity_ned_mps)
            mode = self.mode
        return DroneState(
            stamp_ns=stamp_ns, pose=pose_from_transform(self.world_from_drone()),
            velocity_mps=Vector3(x=float(velocity[0]), y=float(velocity[1]), z=float(velocity[2])),
            gimbal_pitch_rad=self.gimbal_pitch_rad, source=DroneSource.MAVLINK, mode=mode,
        )  # fmt: skip

    def events(self) -> list[str]:
        """What happened on the link since the last call (for the recording's log)."""
        with self._lock:
            out, self._events = self._events, []
        return out

    def wait_for_position(self, timeout_s: float) -> None:
        """Block until the first LOCAL_POSITION_NED has arrived."""
        deadline = time.monotonic() + timeout_s
        while self._position_ned_m is None:
            if time.monotonic() > deadline:
                raise PpacapError(f"{self.url}: no LOCAL_POSITION_NED within {timeout_s:g} s (is the vehicle's position estimate valid?)")
            time.sleep(0.01)

    def close(self, *, hold_s: float = 0.5) -> None:
        """Hold for ``hold_s``, hand a commanded vehicle to its hold mode (``hand_off_mode``), stop the I/O thread and close the link."""
        if not self._stop.is_set():
            self.hold()
            if self.link_state is LinkState.COMMANDING:
                time.sleep(hold_s)
                self._set_mode(self.hand_off_mode)
                self._note(f"closing: vehicle handed to {self.hand_off_mode}")
            self._stop.set()
            self._thread.join(timeout=5.0)
        self._connection.close()

    # the I/O thread

    def _note(self, text: str) -> None:
        with self._lock:
            self._events.append(text)

    @property
    def hand_off_mode(self) -> str:
        """Where ppacap leaves the vehicle: a mode that holds position with no pilot input. PX4 Hold
        (LOITER); ArduCopter BRAKE, since its LOITER flies the RC throttle, which SITL without an RC
        reads at minimum: handed to LOITER it descended from 2.3 m and hit the ground at 2.5 m/s."""
        return "LOITER" if self._autopilot == self._mavlink.MAV_AUTOPILOT_PX4 else "BRAKE"

    def _offboard_mode(self) -> str:
        return "OFFBOARD" if self._autopilot == self._mavlink.MAV_AUTOPILOT_PX4 else "GUIDED"

    def _world_yaw(self) -> float:
        return ned.world_yaw_from_ned(self._attitude_rad[2])

    def _is_vehicle(self, message) -> bool:
        return message.get_srcSystem() == self._target_system and message.get_srcComponent() == self._target_component

    def _reports_failsafe(self, heartbeat) -> bool:
        """PX4 (armed, in a failsafe) and ArduCopter (any failsafe triggered) say MAV_STATE_CRITICAL."""
        return heartbeat.system_status in (self._mavlink.MAV_STATE_CRITICAL, self._mavlink.MAV_STATE_EMERGENCY)

    def _is_other_vehicle(self, message) -> bool:
        """A heartbeat of an autopilot that is not the one commanded (GCS and companion heartbeats are not vehicles)."""
        return (
            message.type != self._mavlink.MAV_TYPE_GCS
            and message.autopilot != self._mavlink.MAV_AUTOPILOT_INVALID
            and message.get_srcSystem() != getattr(self, "_target_system", None)
        )

    def _wait_heartbeat(self, timeout_s: float, *, signed: bool, sysid: int | None, identify_s: float) -> None:
        """The vehicle's heartbeat fixes the target, its address and the autopilot's mode table;
        without ``sysid`` the vehicle must be the only one heard within ``identify_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            message = self._connection.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if message is None or not self._is_other_vehicle(message) or sysid not in (None, message.get_srcSystem()):
                continue
            self._target_system, self._target_component = message.get_srcSystem(), message.get_srcComponent()
            self._autopilot = message.autopilot
            self._vehicle_type = message.type
            self.mode = self._mavutil.mode_string_v10(message)
            self._vehicle_failsafe = self._reports_failsafe(message)
            self._pin_destination()
            if sysid is None:
                self._check_alone(identify_s)
            return
        rejected = self._connection.mav.signing.reject_count
        hint = f"; {rejected} packets had no valid signature (check --signing-key)" if signed and rejected else ""
        named = f" with system id {sysid}" if sysid is not None else ""
        self._connection.close()
        raise PpacapError(f"no heartbeat from a vehicle{named} on {self.url} within {timeout_s:g} s{hint}")

    def _check_alone(self, identify_s: float) -> None:
        """Listen for ``identify_s``: a second vehicle means the first heartbeat may not be the vehicle meant."""
        deadline = time.monotonic() + identify_s
        while time.monotonic() < deadline:
            message = self._connection.recv_match(type="HEARTBEAT", blocking=True, timeout=0.05)
            if message is not None and self._is_other_vehicle(message):
                ids = sorted({self._target_system, message.get_srcSystem()})
                self._connection.close()
                raise PpacapError(
                    f"more than one vehicle on {self.url} (system ids {', '.join(map(str, ids))}): choose one with --vehicle-sysid"
                )

    def _track_senders(self) -> None:
        """udpin: remember who sent each datagram (pymavlink keeps only a set of every sender)."""
        connection = self._connection
        if not getattr(connection, "udp_server", False):
            return
        port = connection.port

        def recv(n: int | None = None) -> bytes | str:
            try:
                data, self._sender = port.recvfrom(65535)
            except (BlockingIOError, ConnectionRefusedError):  # as pymavlink's own recv: nothing to read
                return ""
            return data

        connection.recv = recv

    def _pin_destination(self) -> None:
        """Send to the vehicle's address only: pymavlink's UDP server (udpin) otherwise sends every
        packet to every address it ever heard from, a spoofer's included."""
        connection, address = self._connection, self._sender
        if address is not None:
            port = connection.port

            def write(buf: bytes) -> None:
                try:
                    port.sendto(buf, address)
                except OSError:  # as pymavlink's own write: a datagram that cannot go is dropped, the link monitor notices
                    pass

            connection.write = write

    def _request_streams(self) -> None:
        for message_id in (self._mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self._mavlink.MAVLINK_MSG_ID_ATTITUDE):
            self._connection.mav.command_long_send(
                self._target_system, self._target_component, self._mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                message_id, 1e6 / 30.0, 0, 0, 0, 0, 0,
            )  # fmt: skip

    def _set_mode(self, name: str) -> None:
        """DO_SET_MODE from the table of the autopilot that sent the first heartbeat."""
        if self._autopilot == self._mavlink.MAV_AUTOPILOT_PX4:
            base, main, sub = self._mavutil.px4_map[name]
        else:
            table = self._mavutil.mode_mapping_byname(self._vehicle_type) or {}
            if name not in table:
                self._note(f"mode {name} is unknown to this vehicle type")
                return
            base, main, sub = self._mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, table[name], 0
        self._mode_requested = True
        self._connection.mav.command_long_send(
            self._target_system, self._target_component, self._mavlink.MAV_CMD_DO_SET_MODE, 0, base, main, sub, 0, 0, 0, 0
        )

    def _handle(self, message, now: float) -> None:
        kind = message.get_type()
        if kind == "HEARTBEAT" and self._is_vehicle(message):
            self._last_heartbeat_s = now
            mode = self._mavutil.mode_string_v10(message)
            self._vehicle_failsafe = self._reports_failsafe(message)
            with self._lock:
                self.mode = mode
        elif kind == "HEARTBEAT" and self._is_other_vehicle(message) and message.get_srcSystem() not in self._others:
            self._others.add(message.get_srcSystem())
            self._note(
                f"warning: another vehicle (system id {message.get_srcSystem()}) is on the link; commanding system id {self._target_system} only"
            )
        elif kind == "LOCAL_POSITION_NED" and self._is_vehicle(message):
            self._position_report(np.array([message.x, message.y, message.z]), np.array([message.vx, message.vy, message.vz]), now)
        elif kind == "ATTITUDE" and self._is_vehicle(message):
            attitude = (message.roll, message.pitch, message.yaw)
            if all(math.isfinite(angle) for angle in attitude):
                with self._lock:
                    self._attitude_rad = attitude
        elif kind == "COMMAND_ACK" and message.command == self._mavlink.MAV_CMD_DO_SET_MODE and self._mode_requested:
            self._mode_requested = False  # PX4 acknowledges every command twice on its onboard link: one note a request
            result = self._mavlink.enums["MAV_RESULT"][message.result].name
            self._note(f"mode change: {result}")

    def _position_report(self, position_ned_m: np.ndarray, velocity_ned_mps: np.ndarray, now: float) -> None:
        """Trust a report only when it is plausible (finite, inside the limits, no faster than a
        vehicle flies since the previous one); after an implausible one, only once reports have
        been plausible for ``limits.settle_s`` (a real estimator reset then becomes the new truth)."""
        world = ned.world_from_ned_point(position_ned_m)
        previous_m, interval_s = (None, 0.0) if self._report is None else (self._report[0], now - self._report[1])
        problem = self.limits.report_problem(world, previous_m=previous_m, interval_s=interval_s)
        if np.all(np.isfinite(world)):
            self._report = (world, now)
        if problem:
            self._plausible_since_s = None
            if not self._position_fault:
                self._note(f"{problem}: not commanding until reports are plausible for {self.limits.settle_s:g} s")
                with self._lock:
                    self._desired = None  # planned from a position no longer believed: never resumed
            self._position_fault = problem
            return
        if self._position_fault:
            self._plausible_since_s = now if self._plausible_since_s is None else self._plausible_since_s
            if now - self._plausible_since_s < self.limits.settle_s:
                return
            self._note(f"reported position plausible for {self.limits.settle_s:g} s: commanding again")
        with self._lock:
            self._position_fault = ""
            self._position_ned_m = position_ned_m
            self._velocity_ned_mps = velocity_ned_mps if np.all(np.isfinite(velocity_ned_mps)) else np.zeros(3)

    def _update_link(self, now: float) -> None:
        """The link state machine: lost on missing heartbeats, silent while the vehicle is in a
        failsafe, commanding only in OFFBOARD / GUIDED."""
        offboard = self._offboard_mode()
        alive = now - self._last_heartbeat_s < self._link_timeout_s
        state = self.link_state
        if not alive:
            if state is not LinkState.LOST:
                self._note(f"heartbeat lost for {self._link_timeout_s:.1f} s: setpoints stopped")
            new = LinkState.LOST
        elif self._vehicle_failsafe:
            if state is not LinkState.FAILSAFE:
                back = "link back, " if state is LinkState.LOST else ""
                self._note(f"{back}vehicle in a failsafe ({self.mode}): setpoints stopped until it clears (the operator takes over)")
            new = LinkState.FAILSAFE
        else:
            new = LinkState.COMMANDING if self.mode == offboard else LinkState.STREAMING
            waiting = "" if new is LinkState.COMMANDING else f"; waiting for the operator to select {offboard}"
            if state is LinkState.LOST:
                self._note(f"link back, vehicle in {self.mode}{waiting}")
            elif state is LinkState.FAILSAFE:
                self._note(f"vehicle failsafe cleared, vehicle in {self.mode}{waiting}")
            elif state is LinkState.STREAMING and new is LinkState.COMMANDING:
                self._note(f"vehicle in {offboard}: commanding")
            elif state is LinkState.COMMANDING and new is LinkState.STREAMING:
                self._note(f"vehicle left {offboard} for {self.mode}: streaming only until {offboard} is selected again")
        self.link_state = new
        self._engaged_once = self._engaged_once or new is LinkState.COMMANDING  # a vehicle already engaged counts: never asked again
        streamed_s = None if self._stream_start_s is None else now - self._stream_start_s
        if (
            new is LinkState.STREAMING
            and self.engage is Engage.AUTO
            and not self._engaged_once
            and streamed_s is not None
            and streamed_s >= 1.0
        ):
            self._engaged_once = True
            self._set_mode(offboard)
            self._note(f"requested {offboard}")

    def _send(self, now: float) -> None:
        with self._lock:
            desired = self._desired
        if desired is None:
            return
        (x, y, z), yaw, pitch = desired
        if not (self.limits.contains(ned.world_from_ned_point(desired[0])) and math.isfinite(yaw) and math.isfinite(pitch)):
            with self._lock:
                self._desired = None
            self._note(f"refused to send setpoint NED ({x:.1f}, {y:.1f}, {z:.1f}) m: outside the limits or not finite")
            return
        with self._lock:
            feedforward = self._feedforward if self._autopilot == self._mavlink.MAV_AUTOPILOT_PX4 else None
        if feedforward is not None and now - feedforward[1] <= FEEDFORWARD_S and bool(np.any(feedforward[0])):
            (vx, vy, vz), mask = feedforward[0], POSITION_VELOCITY_MASK
        else:
            (vx, vy, vz), mask = (0.0, 0.0, 0.0), POSITION_ONLY_MASK
        boot_ms = int(now * 1000) & 0xFFFFFFFF
        mav = self._connection.mav
        mav.set_position_target_local_ned_send(
            boot_ms, self._target_system, self._target_component, self._mavlink.MAV_FRAME_LOCAL_NED, mask,
            x, y, z, vx, vy, vz, 0, 0, 0, yaw, 0,
        )  # fmt: skip
        mav.gimbal_manager_set_pitchyaw_send(self._target_system, self._target_component, 0, 0, -pitch, math.nan, math.nan, math.nan)
        self.setpoints_sent += 1
        if self._stream_start_s is None:
            self._stream_start_s = now

    def _run(self) -> None:
        next_setpoint = next_heartbeat = time.monotonic()
        while not self._stop.is_set():
            message = self._connection.recv_match(blocking=True, timeout=0.005)
            now = time.monotonic()
            while message is not None:
                self._handle(message, now)
                message = self._connection.recv_match(blocking=False)
            if now >= next_heartbeat:
                self._connection.mav.heartbeat_send(self._mavlink.MAV_TYPE_ONBOARD_CONTROLLER, self._mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                next_heartbeat = now + 1.0
            self._update_link(now)
            if now >= next_setpoint or self._fresh.is_set():
                self._fresh.clear()
                if not self.fault:
                    self._send(now)
                next_setpoint = now + self._setpoint_period_s
