"""The outages of a SIL run, timed as in one process: when the plant's schedule stopped a robot (killed or
hung), when every live peer had seen it missing (detection), and when every live peer held (hold).

The plant's lockstep log says when each outage began and ended (`outage`, `resumed`, `lost` events, by sim
time); each robot says, in its answer's events, the first frame a peer it had heard is missing and the first
it is heard again (`craterhaul.faults.SilentPeers`); the truths come with the statuses the plant applied.
A robot already without the peer when its outage begins (a flaky link) has noticed it from the start. From these the
ground gives summary.json the same figures as `craterhaul.app.mission.FaultedTeam.fault_summary`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from craterhaul.faults import peer_event
from craterhaul.messages import RobotStatus
from craterhaul.modes import HOLDING


class OutageWatch:
    """Each scheduled outage with its detection and hold times (sim seconds)."""

    def __init__(self, team: int) -> None:
        self.team = team
        self.outages: list[dict] = []
        self._noticed: list[set[int]] = []  # per outage: the robots that said its robot is silent
        self._lost: set[int] = set()
        self._silent_now: dict[int, set[int]] = {}  # robot -> the peers it misses now, by its events

    def on_lockstep_event(self, event: Mapping) -> None:
        kind = event.get("event")
        if kind == "outage":
            since = float(event["time_s"])
            robot = int(event["robot"])
            self.outages.append({"robot": robot, "action": str(event.get("action", "")),
                                 "since_s": since, "detected_s": None, "held_s": None, "back_s": None})
            self._noticed.append({i for i, peers in self._silent_now.items() if robot in peers})
            self._detect(since)  # every live robot already without it (a flaky link): seen at once
        elif kind == "resumed":
            for outage in self._open(int(event["robot"])):
                outage["back_s"] = float(event["time_s"])
        elif kind == "lost":
            self._lost.add(int(event["robot"]))

    def on_robot_event(self, time_s: float, robot: int, text: str) -> None:
        parsed = peer_event(text)
        if parsed is None:
            return
        _, peer, silent = parsed
        (self._silent_now.setdefault(robot, set()).add if silent else
         self._silent_now.setdefault(robot, set()).discard)(peer)
        for outage, noticed in zip(self.outages, self._noticed, strict=True):
            if silent and outage["robot"] == peer and outage["detected_s"] is None and time_s >= outage["since_s"]:
                noticed.add(robot)
        self._detect(time_s)

    def _detect(self, time_s: float) -> None:
        for outage, noticed in zip(self.outages, self._noticed, strict=True):
            if outage["detected_s"] is None and time_s >= outage["since_s"] and noticed >= self._live(time_s):
                outage["detected_s"] = time_s

    def on_truth(self, statuses: Mapping[int, RobotStatus], lost: Iterable[int]) -> None:
        """Holds: every live robot's applied status is in a holding mode (one in flight lands first), timed
        by the frame those statuses answered, as one process times its robots' modes after their step."""
        self._lost.update(lost)
        if not self.outages or not statuses:
            return
        time_s = max(status.time_s for status in statuses.values())
        self._detect(time_s)  # the live robots may be fewer now (one lost)
        live = None
        for outage in self.outages:
            if outage["held_s"] is None and time_s >= outage["since_s"]:
                live = self._live(time_s) if live is None else live
                if all(i in statuses and statuses[i].mode in HOLDING for i in live):
                    outage["held_s"] = time_s

    def _open(self, robot: int) -> list[dict]:
        return [o for o in self.outages if o["robot"] == robot and o["back_s"] is None]

    def _live(self, time_s: float) -> set[int]:
        out = {o["robot"] for o in self.outages if o["since_s"] <= time_s and (o["back_s"] is None
                                                                              or o["back_s"] > time_s)}
        return set(range(self.team)) - out - self._lost

    def summary(self) -> dict:
        """summary.json's outage figures: the in-process run's names (`FaultedTeam.fault_summary`)."""
        return {"outages": [dict(o) for o in self.outages], "detection_latency_s": self._worst("detected_s"),
                "hold_latency_s": self._worst("held_s")}

    def _worst(self, key: str) -> float | None:
        if not self.outages or any(o[key] is None for o in self.outages):
            return None
        return max(o[key] - o["since_s"] for o in self.outages)
