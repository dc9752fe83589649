"""The mission's judge: when a mission is over, whether it succeeded, and the summary it leaves.

One definition for both drivers: `craterhaul.app.mission.run_mission` in one process and the SIL ground
station, which imports it without the flight software or the plant (and so without their start-up
cost).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from craterhaul.modes import Mode
from craterhaul.profile import Profile

# The members as module names: read every frame, and a global is read faster than an enum class attribute.
DONE, SAFE = Mode.DONE, Mode.SAFE
# After the last hop the payload is watched until it rests (or this long) before it is measured.
SETTLE_LIMIT_S = 30.0
REST_SPEED_M_S = 0.005


class MissionJudge:
    """Decides, frame by frame, when a mission is over and whether it succeeded.

    Fed the same facts in one process and in the SIL ground station: the sim time, the payload's
    in-plane speed, how many robots the plant says are released, and the robots' statuses. The
    mission is complete when every robot is DONE and the payload has then come to rest (or
    `SETTLE_LIMIT_S` passed); it fails when a robot is SAFE, a robot is lost, or time runs out. A robot
    lost once every robot is DONE does not undo a complete mission (the SIL notes the late loss).
    """

    def __init__(self, profile: Profile, frame_period: float):
        self.profile = profile
        self.frame_period = frame_period
        self.max_released = 0
        self.finished = False
        self.over = False
        self.reason = ""
        self._still_frames = 0
        self._settle_until_s = float("inf")

    def observe(self, time_s: float, payload_speed: float, released: int, modes: Sequence[Mode | str],
                robots_lost: int = 0) -> bool:
        """Take one frame's facts; True once the mission is over (then see `finished`, `reason`)."""
        if released > self.max_released:
            self.max_released = released
        # count: one C loop of the same == comparisons as all(mode == DONE for mode in modes), every frame
        if not self.finished and modes and modes.count(DONE) == len(modes):
            self.finished = True
            self._settle_until_s = time_s + SETTLE_LIMIT_S
        if self.finished:
            # Measure the payload where it comes to rest, not while it still swings.
            self._still_frames = self._still_frames + 1 if payload_speed < REST_SPEED_M_S else 0
            if self._still_frames * self.frame_period >= 1.0 or time_s >= self._settle_until_s:
                self.over, self.reason = True, "complete"
        elif SAFE in modes:
            self.over, self.reason = True, "a robot is SAFE"
        elif robots_lost:
            self.over, self.reason = True, "robot lost"
        elif time_s >= self.profile.mission.time_limit_s:
            self.over, self.reason = True, "time limit"
        return self.over


# Every way a run ends: summary.json's `end`, the exit code of `craterhaul sil` (and `simulate`), and what
# it means. README.md and docs/endings.md list the same (tests/test_endings.py checks they agree).
ENDINGS: dict[str, tuple[str, str]] = {
    "complete": ("0", "every robot DONE, the payload at rest within the goal tolerance, never two released (a robot "
                      "lost after that is noted in robots_lost_after_complete)"),
    "goal missed": ("1", "every robot DONE, but the payload outside the goal tolerance or two robots released at once"),
    "time limit": ("1", "mission.time_limit_s of sim time passed"),
    "a robot is SAFE": ("1", "a robot gave up (repeated failed grips or missed landings, an abort)"),
    "robot lost before start": ("1", "a robot left the bus before the start for longer than sil.robot_lost_after_s: "
                                     "the mission never starts"),
    "robot lost": ("1", "a robot was gone (or silent on the bus) longer than sil.robot_lost_after_s; "
                        "the survivors held for sil.loss_watch_s"),
    "plant lost": ("1", "the plant was gone from the bus longer than sil.robot_lost_after_s"),
    "plant silent": ("1", "the plant is on the bus but no frame came for 15 s plus sil.robot_lost_after_s "
                          "(broken links)"),
    "ground lost": ("1", "the ground station died: `sil` writes the summary"),
    "diverged": ("1", "the plant's state turned non-finite: the run ends at once"),
    "plan upload failed": ("1", "[mavlink] upload_plan: the plan was not accepted"),
    "not on the bus": ("1", "a process never joined the bus within 60 s"),
    "interrupted": ("130 / 143", "SIGINT (Ctrl-C) / SIGTERM to `sil`: every process stops, run.mcap is finished"),
    "interrupted before the start": ("130 / 143", "as interrupted, before the team was up"),
}


def ending(reason: str, success: bool) -> str:
    """The `end` of a run the judge ended: its reason, but a complete run that failed missed its goal."""
    return "goal missed" if reason == "complete" and not success else reason


def goal_error_m(profile: Profile, payload_final) -> float:
    return float(np.linalg.norm(np.asarray(payload_final[:2]) - np.asarray(profile.payload.goal[:2])))


def succeeded(profile: Profile, payload_final, max_released: int, finished: bool) -> bool:
    """The mission's result: finished, the payload within the goal tolerance, never two robots released."""
    return bool(finished and goal_error_m(profile, payload_final) <= profile.mission.goal_tolerance_m
                and max_released <= 1)


def summarise(profile: Profile, payload_final, hops: int, max_released: int, sim_time: float,
              wall_time: float, finished: bool) -> dict:
    """The summary both `simulate` and `sil` write (summary.json)."""
    goal = list(profile.payload.goal)
    error = goal_error_m(profile, payload_final)
    return {"profile": profile.mission.name, "payload_final": [float(v) for v in payload_final], "goal": goal,
            "goal_error_m": error, "hops": int(hops), "max_released_at_once": int(max_released),
            "sim_time_s": float(sim_time), "wall_time_s": float(wall_time),
            "success": succeeded(profile, payload_final, max_released, finished)}


def final_modes(modes: Mapping[int, Mode | str]) -> dict[str, str]:
    """summary.json's `final_modes`: each robot's last `Mode` word, by robot number."""
    return {str(robot): str(Mode(modes[robot])) for robot in sorted(modes)}


def progress_line(time_s: float, hops: int, payload, modes: Sequence[Mode | str]) -> str:
    """The progress line `simulate` and `sil` print: sim time, hops, payload position, each robot's Mode."""
    return (f"  t = {time_s:7.1f} s   hops {hops:3d}   payload [{payload[0]:.2f}, {payload[1]:.2f}]   "
            f"modes {' '.join(str(Mode(mode)) for mode in modes)}")
