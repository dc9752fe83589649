"""The application on top of the kernel and the three roles: the CLI and its commands, the in-process
mission runner, the design optimizer and the figures. Nothing below imports it."""
