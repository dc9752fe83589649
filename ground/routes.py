"""Profile -> per-robot routes: the one function both drivers fly a plan through.

`team_missions(profile)` plans the profile's traverse (`ground.planner.plan_from_profile`) and cuts it into
each robot's mission as the ground uploads it over MAVLink (`ground.gcs.plan_items`: HOP_TO points, each
item's param1 its slot in the team's hop order, param2 the team's total hops). The SIL's ground uploads
these missions and sends RUN_PLAN; the in-process run (`craterhaul.app.mission`) hands the same missions
to each robot's flight software through the same rebuild (`fsw.link.route_from_mission`), so both
drivers fly the same hops in the same order.
"""

from __future__ import annotations

from dataclasses import dataclass

from craterhaul.mavlink.interfaces import HopPoint
from craterhaul.profile import Profile
from ground.gcs import plan_items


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
    return TeamMissions(landings, hop_order, plan.planner, plan_items(landings, hop_order), plan)
