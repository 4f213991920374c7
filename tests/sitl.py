"""ArduCopter and PX4 SITL for the tests that fly against a real flight stack, and the safety pilot.

The binaries are not part of ppacap: a test takes one from an environment variable
(``PPACAP_ARDUCOPTER_SITL``, ``PPACAP_PX4_SITL``; docs/live.md says how each was built and run)
and skips, saying so, without it. ``Pilot`` does what the operator does before ppacap takes over
(waits for the vehicle to be ready, arms, takes off, brings it to the start facing the actor)
over its own MAVLink link, as a ground station does; ppacap itself never arms or takes off.
"""

from __future__ import annotations

import math
import os
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from ppacap.backends.mavlink.link import POSITION_ONLY_MASK, mavutil_module, refuse_unsigned

ARDUCOPTER_ENV = "PPACAP_ARDUCOPTER_SITL"
ARDUCOPTER_DEFAULTS_ENV = "PPACAP_ARDUCOPTER_DEFAULTS"
PX4_ENV = "PPACAP_PX4_SITL"


@dataclass
class Sitl:
    """A running SITL process: where the pilot and ppacap connect, and its output."""

    process: subprocess.Popen
    pilot_url: str
    ppacap_url: str
    log: Path
    autopilot: str

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=10.0)


def arducopter_or_skip() -> list[str]:
    """The ArduCopter SITL command line (binary, and the defaults file if given), or skip the test."""
    binary = os.environ.get(ARDUCOPTER_ENV)
    if not binary:
        pytest.skip(
            f"no ArduCopter SITL: set {ARDUCOPTER_ENV} to an arducopter binary built with `./waf configure --board sitl && ./waf copter` "
            f"(and {ARDUCOPTER_DEFAULTS_ENV} to Tools/autotest/default_params/copter.parm); docs/live.md"
        )
    command = [str(Path(binary).expanduser())]
    defaults = os.environ.get(ARDUCOPTER_DEFAULTS_ENV)
    return command + (["--defaults", defaults] if defaults else [])


def px4_or_skip() -> Path:
    """The PX4 SITL build directory (holding bin/px4 and etc/), or skip the test."""
    build = os.environ.get(PX4_ENV)
    if not build:
        pytest.skip(f"no PX4 SITL: set {PX4_ENV} to PX4's build/px4_sitl_sih directory (`make px4_sitl_sih`); docs/live.md")
    return Path(build).expanduser()


def start_arducopter(workdir: Path, *, instance: int = 0, speedup: float = 1.0) -> Sitl:
    """ArduCopter with its built-in physics (``--model +``), parameters wiped (``-w``); ports 5760 + 10 x instance.

    It serves MAVLink 2 on TCP: SERIAL0 (5760, which it waits for before it starts) for the pilot,
    SERIAL1 (5762) for ppacap."""
    command = [*arducopter_or_skip(), "--model", "+", "-w", "-I", str(instance), "--speedup", f"{speedup:g}"]
    log = workdir / "arducopter.log"
    process = subprocess.Popen(command, cwd=workdir, stdout=log.open("w"), stderr=subprocess.STDOUT)
    base = 5760 + 10 * instance
    return Sitl(process, f"tcp:127.0.0.1:{base}", f"tcp:127.0.0.1:{base + 2}", log, "ardupilot")


def start_px4(workdir: Path, *, instance: int = 0) -> Sitl:
    """PX4 with its SIH quadrotor (airframe 10040): the GCS link on UDP 14550, the offboard link on 14540 + instance."""
    build = px4_or_skip()
    rootfs = workdir / "rootfs"
    rootfs.mkdir(exist_ok=True)
    env = {**os.environ, "PX4_SIMULATOR": "sihsim", "PX4_SIM_MODEL": "sihsim_quadx"}
    command = [str(build / "bin" / "px4"), "-d", "-i", str(instance), str(build / "etc")]
    log = workdir / "px4.log"
    process = subprocess.Popen(command, cwd=rootfs, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    return Sitl(process, f"udpin:127.0.0.1:{14550 + instance}", f"udpin:127.0.0.1:{14540 + instance}", log, "px4")


@dataclass
class _State:
    position_ned_m: np.ndarray | None = None
    yaw_ned_rad: float = math.nan
    altitude_amsl_m: float = math.nan
    mode: str = ""
    armed: bool = False
    texts: list[tuple[float, str]] = field(default_factory=list)
    acks: dict[int, int] = field(default_factory=dict)


class Pilot:
    """The operator's ground station on its own link: arm, take off, fly to the start, hand over."""

    def __init__(self, url: str, *, signing_key: bytes | None = None, timeout_s: float = 60.0, source_system: int = 254) -> None:
        mavutil = mavutil_module()
        self.mavutil, self.mavlink = mavutil, mavutil.mavlink
        self.connection = mavutil.mavlink_connection(url, source_system=source_system, source_component=190, autoreconnect=True)
        if signing_key is not None:
            self.connection.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=refuse_unsigned)
        self.started_s = time.monotonic()
        self.state = _State()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._target: tuple[np.ndarray, float] | None = None
        heartbeat = self._wait_vehicle(timeout_s)
        self.system, self.component = heartbeat.get_srcSystem(), heartbeat.get_srcComponent()
        self.px4 = heartbeat.autopilot == self.mavlink.MAV_AUTOPILOT_PX4
        self.vehicle_type = heartbeat.type
        self._thread = threading.Thread(target=self._run, name="sitl-pilot", daemon=True)
        self._thread.start()
        for message_id in (
            self.mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            self.mavlink.MAVLINK_MSG_ID_ATTITUDE,
            self.mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        ):
            self.command(self.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, 1e5, wait=False)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.connection.close()

    def _wait_vehicle(self, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.connection.mav.heartbeat_send(self.mavlink.MAV_TYPE_GCS, self.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            message = self.connection.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if message is not None and message.autopilot != self.mavlink.MAV_AUTOPILOT_INVALID:
                return message
        raise AssertionError(f"no vehicle heartbeat on {self.connection.address} within {timeout_s:g} s")

    def _send(self, function, *args) -> None:
        with self._send_lock:
            function(*args)

    def _run(self) -> None:
        next_heartbeat = next_target = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_heartbeat:
                self._send(self.connection.mav.heartbeat_send, self.mavlink.MAV_TYPE_GCS, self.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                next_heartbeat = now + 1.0
            if self._target is not None and now >= next_target:
                (x, y, z), yaw = self._target
                self._send(
                    self.connection.mav.set_position_target_local_ned_send, 0, self.system, self.component,
                    self.mavlink.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK, x, y, z, 0, 0, 0, 0, 0, 0, yaw, 0,
                )  # fmt: skip
                next_target = now + 0.05
            message = self.connection.recv_match(blocking=True, timeout=0.02)
            if message is None or message.get_srcSystem() != self.system:
                continue
            kind, state = message.get_type(), self.state
            if kind == "HEARTBEAT" and message.get_srcComponent() == self.component:
                state.mode = self.mavutil.mode_string_v10(message)
                state.armed = bool(message.base_mode & self.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            elif kind == "LOCAL_POSITION_NED":
                state.position_ned_m = np.array([message.x, message.y, message.z])
            elif kind == "ATTITUDE":
                state.yaw_ned_rad = message.yaw
            elif kind == "GLOBAL_POSITION_INT":
                state.altitude_amsl_m = message.alt / 1000.0
            elif kind == "STATUSTEXT":
                state.texts.append((time.monotonic() - self.started_s, message.text))
            elif kind == "COMMAND_ACK":
                state.acks[message.command] = message.result

    def command(self, command: int, *params: float, wait: bool = True, timeout_s: float = 5.0) -> int | None:
        """COMMAND_LONG to the vehicle; its ACK's result (or None: none came, or not waited for)."""
        values = [*params, *[0.0] * (7 - len(params))]
        self.state.acks.pop(command, None)
        self._send(self.connection.mav.command_long_send, self.system, self.component, command, 0, *values)
        deadline = time.monotonic() + timeout_s
        while wait and time.monotonic() < deadline:
            if command in self.state.acks:
                return self.state.acks[command]
            time.sleep(0.02)
        return None

    def set_mode(self, name: str) -> int | None:
        if self.px4:
            base, main, sub = self.mavutil.px4_map[name]
        else:
            base, main, sub = self.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, self.mavutil.mode_mapping_byname(self.vehicle_type)[name], 0
        return self.command(self.mavlink.MAV_CMD_DO_SET_MODE, base, main, sub)

    def wait_for(self, condition, timeout_s: float, what: str) -> float:
        """Seconds until ``condition()`` held; an AssertionError naming ``what`` after ``timeout_s``."""
        start = time.monotonic()
        while not condition():
            if time.monotonic() - start > timeout_s:
                texts = "; ".join(text for _, text in self.state.texts[-5:])
                raise AssertionError(f"{what}: not within {timeout_s:g} s (mode {self.state.mode}; last texts: {texts})")
            time.sleep(0.05)
        return time.monotonic() - start

    def arm(self, timeout_s: float = 120.0) -> float:
        """Arm as soon as the vehicle allows it (ArduCopter refuses until its EKF uses GPS, and is armed in GUIDED,
        where its takeoff command works); seconds since the link opened."""
        deadline = time.monotonic() + timeout_s
        while not self.state.armed:
            if time.monotonic() > deadline:
                texts = "; ".join(text for _, text in self.state.texts[-5:])
                raise AssertionError(f"not armed within {timeout_s:g} s: {texts}")
            if not self.px4 and self.state.mode != "GUIDED":
                self.set_mode("GUIDED")
            else:
                self.command(self.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout_s=2.0)
            time.sleep(0.5)
        return time.monotonic() - self.started_s

    def take_off(self, height_m: float) -> float:
        """Take off to ``height_m`` above the start; seconds until within 0.3 m of it."""
        if self.px4:  # PX4's takeoff altitude is above mean sea level
            ground_amsl = self.state.altitude_amsl_m - (-self.state.position_ned_m[2] if self.state.position_ned_m is not None else 0.0)
            result = self.command(self.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, ground_amsl + height_m)
        else:
            result = self.command(self.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, height_m)
        if result != self.mavlink.MAV_RESULT_ACCEPTED:
            raise AssertionError(f"takeoff refused ({result})")
        return self.wait_for(
            lambda: self.state.position_ned_m is not None and abs(-self.state.position_ned_m[2] - height_m) < 0.3, 60.0, "takeoff"
        )

    def fly_to(self, position_ned_m: tuple[float, float, float], yaw_ned_rad: float, *, hold_mode: str | None) -> float:
        """Fly to the start in OFFBOARD / GUIDED and, with ``hold_mode``, hand the vehicle to it there; seconds until settled."""
        target = np.array(position_ned_m, dtype=float)
        self._target = (target, yaw_ned_rad)
        time.sleep(0.5)  # PX4 enters OFFBOARD only while setpoints stream
        offboard = "OFFBOARD" if self.px4 else "GUIDED"
        if self.set_mode(offboard) != self.mavlink.MAV_RESULT_ACCEPTED:
            raise AssertionError(f"{offboard} refused")

        def settled() -> bool:
            position = self.state.position_ned_m
            return (
                position is not None
                and float(np.linalg.norm(position - target)) < 0.2
                and abs(math.remainder(self.state.yaw_ned_rad - yaw_ned_rad, 2 * math.pi)) < math.radians(3.0)
            )

        since: list[float] = []

        def settled_for_a_second() -> bool:  # a vehicle passing through the start at speed has not settled
            if not settled():
                since.clear()
                return False
            since[:] = since or [time.monotonic()]
            return time.monotonic() - since[0] >= 1.0

        seconds = self.wait_for(settled_for_a_second, 60.0, "reaching the start") - 1.0
        if hold_mode is not None:
            if self.set_mode(hold_mode) != self.mavlink.MAV_RESULT_ACCEPTED:
                raise AssertionError(f"{hold_mode} refused")
            self.wait_for(lambda: self.state.mode == hold_mode, 5.0, hold_mode)
        self._target = None
        return seconds
