"""Profile -> per-robot routes: the one function both drivers fly a plan through.

`team_missions(profile)` plans the profile's traverse (`ground.planner.plan_from_profile`) and cuts it into
each robot's mission as the ground uploads it over MAVLink (`ground.gcs.plan_items`: HOP_TO points, each
item's param1 its slot in the team's hop order, param2 the team's total hops). The SIL's ground uploads
these missions and sends RUN_PLAN; the in-process run (`craterhaul.app.mission`) hands the same missions
to each robot's flight software through the same rebuild (`fsw.link.route_from_mission`), so both
drivers fly the same hops in the same order.

The plan starts from its own start formation (the one that rests the payload at payload.start on the
terrain), while the robots start where the plant places them (`craterhaul.statics.initial_robot_positions`,
the plane's formation slots). A robot farther than `FORMATION_TOLERANCE_M` from its plan start first hops
there (in the order of the plan's first round), so the route begins where the plan does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from craterhaul.mavlink.interfaces import HopPoint
from craterhaul.profile import Profile
from craterhaul.statics import initial_robot_positions
from ground.gcs import plan_items

# A robot this close to its plan's start formation (m) flies the plan from where it is.
FORMATION_TOLERANCE_M = 0.05


@dataclass(frozen=True)
class TeamMissions:
    """A team plan as lists (plan.json's fields) and each robot's mission: (points, (param1, param2) per item)."""

    landings: list[list[list[float]]]
    hop_order: list[list[int]]
    planner: str
    missions: dict[int, tuple[list[HopPoint], list[tuple[float, float]]]]
    plan: object  # the planner's TeamPlan (turn, payload path, jumps) for reports

    def plan_json(self) -> dict:
        """What plan.json records of the plan."""
        return {"landings": self.landings, "hop_order": self.hop_order, "planner": self.planner}


def team_missions(profile: Profile) -> TeamMissions:
    """Plan the profile's traverse and each robot's mission; raises what the planner raises (PlanningFailed)."""
    from ground.planner import plan_from_profile  # OMPL and the terrain only when a plan is asked for

    _, plan = plan_from_profile(profile)
    landings = [[list(map(float, point)) for point in points] for points in plan.landings]
    hop_order = [[int(robot), int(index)] for robot, index in plan.hop_order]
    landings, hop_order = from_the_robots_start(initial_robot_positions(profile)[:, :2], landings, hop_order,
                                                profile.planner.max_hop_m)
    return TeamMissions(landings, hop_order, plan.planner, plan_items(landings, hop_order), plan)


def from_the_robots_start(starts: np.ndarray, landings: list[list[list[float]]], hop_order: list[list[int]],
                          max_hop_m: float = np.inf) -> tuple[list[list[list[float]]], list[list[int]]]:
    """The plan with hops to its start formation first for each robot that starts elsewhere (see the module): in
    rounds of one hop per such robot (the plan's first-round order), each at most `max_hop_m` long."""
    first_round = list(dict.fromkeys(robot for robot, _ in hop_order))
    gaps = {robot: float(np.hypot(*(np.asarray(landings[robot][0]) - starts[robot]))) for robot in first_round}
    moving = [robot for robot in first_round if gaps[robot] > FORMATION_TOLERANCE_M]
    if not moving:
        return landings, hop_order
    steps = max(1, *(int(np.ceil(gaps[robot] / max_hop_m - 1e-9)) for robot in moving))
    added = {robot: [[float(v) for v in starts[robot] + (np.asarray(landings[robot][0]) - starts[robot]) * k / steps]
                     for k in range(steps)] for robot in moving}
    landings = [[*added[robot], *points] if robot in moving else points for robot, points in enumerate(landings)]
    shifted = [[robot, index + steps if robot in moving else index] for robot, index in hop_order]
    return landings, [[robot, k] for k in range(1, steps + 1) for robot in moving] + shifted
