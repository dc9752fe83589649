"""Microspine grip on rough rock (paper section V): surfaces, engagement (eq. 5), capacity (eq. 6-7).

The plant calls `GripCapacityModel.from_section(profile.surface, seed).draw(rng)` per grip attempt.
"""

from sim_hil.grip.capacity import GripCapacityModel, spine_capacity_n
from sim_hil.grip.engagement import engage, minimum_grip_angle
from sim_hil.grip.materials import MATERIALS, Material
from sim_hil.grip.surface import height_field, surface_profile, traced_surface

__all__ = ["GripCapacityModel", "MATERIALS", "Material", "engage", "height_field", "minimum_grip_angle",
           "spine_capacity_n", "surface_profile", "traced_surface"]
