"""craterhaul: the shell shared by the flight software, the plant and the ground station.

It holds what every process imports once: the mission profile, the CLI, and the bus messages.
"""

__version__ = "0.1.0"
