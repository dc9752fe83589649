"""Transport-free MAVLink 2 layer: dialect, codec with signing, robot endpoint and ground helper (issue 5)."""
