"""The robot side of MAVLink: its endpoint and its parameter table."""
