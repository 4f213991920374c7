"""A MAVLink vehicle emulator on a UDP port: what ``ppacap fly --drone mavlink`` is tested against.

It speaks real MAVLink 2 through pymavlink, like PX4 SITL on its offboard port: heartbeats
with the autopilot's mode encoding (PX4 or ArduPilot Copter), LOCAL_POSITION_NED and ATTITUDE
at 30 Hz, DO_SET_MODE with acknowledgements, and position setpoints followed with simple
first-order dynamics in OFFBOARD / GUIDED. Like PX4 (COM_OF_LOSS_T) it falls back to Hold when
setpoints stop in OFFBOARD; like ArduPilot, GUIDED targets never time out. ``drop_link`` cuts
the link both ways for a while; ``lie`` makes it report a position it is not at (a spoof, a
glitch, an estimator reset; NaN too); with a signing key, unsigned or wrongly signed packets are
dropped by the parser and never reach the vehicle. The emulator works in NED, as a vehicle does.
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


@dataclass(frozen=True)
class EmulatorDynamics:
    """How the emulated vehicle moves towards its position target (NED)."""

    gain_per_s: float = 2.0
    max_speed_mps: float = 4.0
    max_yaw_rate_radps: float = math.radians(120.0)


class VehicleEmulator:
    """One emulated multirotor, armed and hovering at ``position_ned_m``, in a thread."""

    def __init__(
        self,
        port: int,
        *,
        autopilot: Autopilot = Autopilot.PX4,
        position_ned_m: tuple[float, float, float] = (0.0, 0.0, -2.0),
        yaw_ned_rad: float = 0.0,
        signing_key: bytes | None = None,
        offboard_loss_s: float = 1.0,
        dynamics: EmulatorDynamics = EmulatorDynamics(),
        rate_hz: float = 50.0,
        system_id: int = 1,
    ) -> None:
        mavutil = mavutil_module()
        self._mavlink = mavutil.mavlink
        self._mavutil = mavutil
        self.autopilot = Autopilot(autopilot)
        self.system_id = system_id
        self._connection = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=system_id, source_component=1)
        if signing_key is not None:
            self._connection.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=refuse_unsigned)
        self._lock = threading.Lock()
        self.position_ned_m = np.array(position_ned_m, dtype=float)
        self.velocity_ned_mps = np.zeros(3)
        self.yaw_ned_rad = float(yaw_ned_rad)
        self.gimbal_pitch_rad = 0.0
        """Last commanded gimbal pitch (MAVLink sign: positive up)."""
        self.mode = "POSCTL" if self.autopilot is Autopilot.PX4 else "LOITER"
        self.setpoints_accepted = 0
        self.targets_ned_m: list[np.ndarray] = []
        """Every position target received, in order (NED)."""
        self.target_yaws_ned_rad: list[float] = []
        """The yaw of each of those targets (NED heading)."""
        self._lie: tuple[np.ndarray, float] | None = None
        self.mode_requests: list[tuple[float, float]] = []
        """(param1, param2) of every DO_SET_MODE received."""
        self._target: tuple[np.ndarray, float] | None = None
        self._last_setpoint_s = -math.inf
        self._link_down_until_s = -math.inf
        self._offboard_loss_s = offboard_loss_s
        self._dynamics = dynamics
        self._period_s = 1.0 / rate_hz
        self._boot_s = time.monotonic()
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

    def drop_link(self, duration_s: float) -> None:
        """Cut the link both ways for ``duration_s``: nothing sent, everything received discarded."""
        with self._lock:
            self._link_down_until_s = time.monotonic() + duration_s

    def lie(self, position_ned_m: tuple[float, float, float], duration_s: float) -> None:
        """Report ``position_ned_m`` instead of the true position for ``duration_s`` (the vehicle does not move there)."""
        with self._lock:
            self._lie = (np.array(position_ned_m, dtype=float), time.monotonic() + duration_s)

    def set_mode(self, mode: str) -> None:
        """The operator switches the mode (from the RC or a ground station)."""
        with self._lock:
            self.mode = mode

    def _custom_mode(self) -> int:
        if self.autopilot is Autopilot.PX4:
            _, main, sub = self._mavutil.px4_map[self.mode]
            return (main << 16) | (sub << 24)
        return self._mavutil.mode_mapping_byname(self._mavlink.MAV_TYPE_QUADROTOR)[self.mode]

    def _run(self) -> None:
        mav = self._connection.mav
        next_heartbeat = next_state = time.monotonic()
        last = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                linked = now >= self._link_down_until_s
                self._receive(now, linked)
                self._move(now - last, now)
                last = now
                if linked and now >= next_heartbeat:
                    base = self._mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | self._mavlink.MAV_MODE_FLAG_SAFETY_ARMED
                    autopilot = (
                        self._mavlink.MAV_AUTOPILOT_PX4 if self.autopilot is Autopilot.PX4 else self._mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
                    )
                    mav.heartbeat_send(
                        self._mavlink.MAV_TYPE_QUADROTOR, autopilot, base, self._custom_mode(), self._mavlink.MAV_STATE_ACTIVE
                    )
                if now >= next_heartbeat:
                    next_heartbeat += 1.0
                if linked and now >= next_state:
                    boot_ms = int((now - self._boot_s) * 1000)
                    lying = self._lie is not None and now < self._lie[1]
                    (x, y, z), (vx, vy, vz) = (
                        self._lie[0] if self._lie is not None and lying else self.position_ned_m,
                        self.velocity_ned_mps,
                    )
                    mav.local_position_ned_send(boot_ms, x, y, z, vx, vy, vz)
                    mav.attitude_send(boot_ms, 0.0, 0.0, self.yaw_ned_rad, 0.0, 0.0, 0.0)
                if now >= next_state:
                    next_state += 1.0 / 30.0
            time.sleep(self._period_s)

    def _receive(self, now: float, linked: bool) -> None:
        while (message := self._connection.recv_match(blocking=False)) is not None:
            if not linked:
                continue
            kind = message.get_type()
            if kind == "SET_POSITION_TARGET_LOCAL_NED" and message.target_system == self.system_id:
                self._target = (np.array([message.x, message.y, message.z]), float(message.yaw))
                self.targets_ned_m.append(self._target[0])
                self.target_yaws_ned_rad.append(self._target[1])
                self._last_setpoint_s = now
                self.setpoints_accepted += 1
            elif kind == "GIMBAL_MANAGER_SET_PITCHYAW":
                self.gimbal_pitch_rad = float(message.pitch)
            elif kind == "COMMAND_LONG" and message.command == self._mavlink.MAV_CMD_DO_SET_MODE:
                self._connection.mav.command_ack_send(message.command, self._set_mode_from(message, now))

    def _set_mode_from(self, message, now: float) -> int:
        self.mode_requests.append((message.param1, message.param2))
        if self.autopilot is Autopilot.PX4:
            custom = (int(message.param2) << 16) | (int(message.param3) << 24)
            mode = self._mavutil.interpret_px4_mode(int(message.param1), custom)
        else:
            mode = self._mavutil.mode_mapping_bynumber(self._mavlink.MAV_TYPE_QUADROTOR).get(int(message.param2), "UNKNOWN")
        if mode == "UNKNOWN":
            return self._mavlink.MAV_RESULT_DENIED
        if mode == "OFFBOARD" and now - self._last_setpoint_s > 0.5:
            return self._mavlink.MAV_RESULT_DENIED  # PX4 enters OFFBOARD only while setpoints stream
        self.mode = mode
        return self._mavlink.MAV_RESULT_ACCEPTED

    def _move(self, dt_s: float, now: float) -> None:
        if self.mode == "OFFBOARD" and now - self._last_setpoint_s > self._offboard_loss_s:
            self.mode = "LOITER"  # PX4's offboard-loss failsafe (COM_OF_LOSS_T, action Hold)
        following = self._target if self.mode == self.offboard_mode else None
        if following is None:
            self.velocity_ned_mps = np.zeros(3)
            return
        target, yaw = following
        dynamics = self._dynamics
        velocity = dynamics.gain_per_s * (target - self.position_ned_m)
        speed = float(np.linalg.norm(velocity))
        if speed > dynamics.max_speed_mps:
            velocity *= dynamics.max_speed_mps / speed
        self.velocity_ned_mps = velocity
        self.position_ned_m = self.position_ned_m + velocity * dt_s
        if math.isfinite(yaw):
            error = math.remainder(yaw - self.yaw_ned_rad, 2 * math.pi)
            turn = dynamics.max_yaw_rate_radps * dt_s
            self.yaw_ned_rad = math.remainder(self.yaw_ned_rad + max(-turn, min(turn, error)), 2 * math.pi)
