"""Acquisition: what a flight does while the actor is not in view (no track yet, or the track was lost).

The live loop holds then (the failsafe's "no actor track" / "track lost"). ``Acquisition`` says so
on the terminal and in the recording's /log, at once and then at most once a second of flight,
and with ``Acquire.YAW_SEARCH`` turns the vehicle in place to look for the actor: its position
setpoint stays where the hold began, only the heading turns, at no more than the set rate, for
at most the set time; then it holds. The first frame with a track hands back to the loop.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from pydantic import Field

from ppacap import topics
from ppacap.backends.drone import CAMERA_OFFSET_M, Setpoint
from ppacap.geometry.transforms import wrap_angle, yaw_from_matrix
from ppacap.live.loop import StepResult
from ppacap.live.safety import Action, SafetyParams, Verdict, check_setpoint
from ppacap.messages.ppacap import ActorTrack, TrackStatus
from ppacap.pipeline.stage import Params

NOTICE_PERIOD_S = 1.0
"""While the actor is not in view, the notice repeats this often (flight time: the camera's clock)."""
LOOK_AHEAD_M = 10.0
"""The search aims the camera at a point this far ahead (what the backends turn the vehicle's heading to)."""


class Acquire(str, Enum):
    """What the vehicle does while the actor is not in view."""

    HOLD = "hold"
    """Hold position and heading."""
    YAW_SEARCH = "yaw-search"
    """Turn in place (counter-clockwise, at the set rate, for at most the set time), then hold."""


class AcquireParams(Params):
    """Acquisition: while the actor is not in view (no track yet, or the track was lost)."""

    mode: Acquire = Field(
        Acquire.HOLD,
        description="While the actor is not in view: hold, or yaw-search (turn in place, never translating, then hold)",
    )
    yaw_rate_radps: float = Field(0.5, gt=0.0, le=1.5, description="yaw-search: the heading's turn rate, counter-clockwise")
    search_s: float = Field(15.0, gt=0.0, le=600.0, description="yaw-search: turn for at most this long, then hold")


@dataclass
class AcquireTurn:
    """What acquisition makes of one turn of the loop."""

    result: StepResult
    """The turn as recorded (a search's setpoint and reason replace the hold's)."""
    setpoint: Setpoint | None = None
    """A search's drone setpoint, to send instead of the loop's hold; None: the loop's command stands."""
    notices: list[str] = field(default_factory=list)
    """For the terminal and /log."""


@dataclass
class _Search:
    """A yaw search under way: the vehicle's fixed position and the heading it was last sent."""

    drone_m: np.ndarray
    yaw_rad: float
    pitch_rad: float
    last_ns: int
    previous_m: np.ndarray
    """The last camera setpoint (the safety module's speed limit)."""


@dataclass
class _Episode:
    """The actor out of view since ``start_ns``."""

    start_ns: int
    search: _Search | None
    searching: bool
    last_notice_ns: int | None = None


class Acquisition:
    """The notices and the yaw search of one flight; feed it every turn of the loop, in order."""

    def __init__(self, params: AcquireParams, *, safety: SafetyParams) -> None:
        self.params = params
        self.safety = safety
        self._episode: _Episode | None = None

    def step(
        self, stamp_ns: int, result: StepResult, *, world_from_drone: np.ndarray, world_from_camera: np.ndarray, dt_s: float
    ) -> AcquireTurn:
        """What to record, send and say for the loop's ``result`` on the frame at ``stamp_ns``
        (``world_from_drone`` and ``world_from_camera``: the poses the drone reported for it)."""
        message = next((envelope.message for envelope in result.outputs if envelope.topic == topics.ACTOR_TRACK), None)
        track = message if isinstance(message, ActorTrack) else None
        episode = self._episode
        if track is not None and track.status is not TrackStatus.LOST:
            if episode is None:
                return AcquireTurn(result)
            self._episode = None
            return AcquireTurn(result, notices=[f"actor in view after {(stamp_ns - episode.start_ns) / 1e9:.1f} s: the loop takes over"])
        if episode is None:
            episode = self._episode = _Episode(stamp_ns, None, searching=self.params.mode is Acquire.YAW_SEARCH)
        turn = AcquireTurn(result)
        if episode.searching:
            if result.action is not Action.HOLD or result.setpoint_m is None:  # nothing may be sent: the search is over
                episode.searching = False
                turn.notices.append(f"actor not in view: yaw search stopped ({'; '.join(result.reasons)})")
            elif (stamp_ns - episode.start_ns) / 1e9 >= self.params.search_s:
                episode.searching = False
                turn.notices.append(f"actor not in view: the yaw search found nothing in {self.params.search_s:g} s: holding")
            else:
                turn = self._search(episode, stamp_ns, result, result.setpoint_m, track, world_from_drone, world_from_camera, dt_s)
        due = episode.last_notice_ns is None or stamp_ns - episode.last_notice_ns >= NOTICE_PERIOD_S * 1e9
        if not turn.notices and due and result.action is Action.HOLD:  # while silent, the link's events say why
            left_s = self.params.search_s - (stamp_ns - episode.start_ns) / 1e9
            turn.notices.append(
                f"actor not in view: yaw search, {left_s:.0f} s left" if episode.searching else "actor not in view: holding"
            )
        if turn.notices:
            episode.last_notice_ns = stamp_ns
        return turn

    def _search(
        self,
        episode: _Episode,
        stamp_ns: int,
        result: StepResult,
        hold_m: np.ndarray,
        track: ActorTrack | None,
        world_from_drone: np.ndarray,
        world_from_camera: np.ndarray,
        dt_s: float,
    ) -> AcquireTurn:
        """One step of the turn: the next heading from the search's fixed position, if the safety module lets it
        through (``hold_m``: the camera position of the loop's hold)."""
        camera_m, axis = world_from_camera[:3, 3], world_from_camera[:3, 2]
        search = episode.search
        if search is None and not np.array_equal(hold_m, camera_m):  # a hold that moves out of R_safe: first that
            return AcquireTurn(result)
        if search is None:  # where the vehicle holds, and the heading and camera pitch it has
            search = episode.search = _Search(
                drone_m=hold_m - (camera_m - world_from_drone[:3, 3]),
                yaw_rad=float(yaw_from_matrix(world_from_drone[:3, :3])), pitch_rad=math.atan2(-axis[2], math.hypot(axis[0], axis[1])),
                last_ns=stamp_ns, previous_m=hold_m.copy(),
            )  # fmt: skip
            turned_s = dt_s
        else:
            turned_s = min((stamp_ns - search.last_ns) / 1e9, dt_s)  # a frame never turns it more than the rate allows
        flown = float(
            yaw_from_matrix(world_from_drone[:3, :3])
        )  # never more than a frame's turn ahead of the vehicle (one not yet following)
        ahead = wrap_angle(search.yaw_rad + self.params.yaw_rate_radps * turned_s - flown)
        yaw = wrap_angle(flown + min(max(ahead, 0.0), self.params.yaw_rate_radps * dt_s))
        c, s = math.cos(yaw), math.sin(yaw)
        camera_setpoint = search.drone_m + np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ CAMERA_OFFSET_M
        actor = None if track is None else np.array([track.state[0], track.state[1], 0.0])
        checked = check_setpoint(
            camera_setpoint, current_m=camera_m, previous_m=search.previous_m, actor_ground_m=actor, dt_s=dt_s, params=self.safety
        )
        if checked.verdict is not Verdict.PASS:  # clamping would move it: hold instead
            episode.searching = False
            return AcquireTurn(result, notices=[f"actor not in view: yaw search stopped ({'; '.join(checked.reasons)}): holding"])
        search.yaw_rad, search.last_ns, search.previous_m = yaw, stamp_ns, camera_setpoint
        cos_pitch = math.cos(search.pitch_rad)
        look_at = camera_setpoint + LOOK_AHEAD_M * np.array([c * cos_pitch, s * cos_pitch, -math.sin(search.pitch_rad)])
        elapsed_s = (stamp_ns - episode.start_ns) / 1e9
        recorded = dataclasses.replace(
            result, setpoint_m=camera_setpoint, look_at_m=look_at, verdict=checked.verdict,
            reasons=(*result.reasons, f"yaw search {elapsed_s:.1f} of {self.params.search_s:g} s"),
        )  # fmt: skip
        return AcquireTurn(recorded, Setpoint(position_m=search.drone_m.copy(), look_at_m=look_at))
