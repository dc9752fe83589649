"""The MAVLink 2 dialect every role shares: its XML, the generated module, the codec with signing and the
enums and plain data the robot and the ground exchange."""
