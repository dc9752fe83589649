<?xml version="1.0"?>
<!-- craterhaul MAVLink 2 dialect: common.xml plus the team's climbing-robot messages, modes and commands.
     Message ids 42100-42103: free in every dialect shipped with pymavlink 2.4.50 (icarous uses 42000-42001).
     Command ids 31100-31106: inside the MAV_CMD user region, clear of common's 31000-31014 user commands.
     Frames: our own messages and commands speak the slope frame (x across the slope, y up-slope, z out of
     the surface, metres); common messages (LOCAL_POSITION_NED, MISSION_ITEM_INT) speak NED with
     north = slope y, east = slope x, down = -slope z. -->
<mavlink>
  <include>common.xml</include>
  <version>3</version>
  <dialect>42</dialect>
  <enums>
    <enum name="CRATERHAUL_MODE">
      <description>Custom mode carried in HEARTBEAT.custom_mode.</description>
      <entry value="0" name="CRATERHAUL_MODE_INIT">
        <description>Booting, not yet gripping or holding.</description>
      </entry>
      <entry value="1" name="CRATERHAUL_MODE_HOLD">
        <description>Gripped and holding position; accepts commands.</description>
      </entry>
      <entry value="2" name="CRATERHAUL_MODE_CLIMB">
        <description>Team climb in progress (gripped, tether working).</description>
      </entry>
      <entry value="3" name="CRATERHAUL_MODE_HOP">
        <description>Single hop in progress (released, in flight, or regripping).</description>
      </entry>
      <entry value="4" name="CRATERHAUL_MODE_RUN_PLAN">
        <description>Executing the uploaded hop plan.</description>
      </entry>
      <entry value="5" name="CRATERHAUL_MODE_SAFE">
        <description>Safe mode after a fault or abort: gripped, ignores motion commands until RESUME.</description>
      </entry>
    </enum>
    <enum name="CRATERHAUL_GRIP_STATE">
      <description>State of a robot's microspine grip.</description>
      <entry value="0" name="CRATERHAUL_GRIP_STATE_RELEASED">
        <description>Spines retracted, not attached to the surface.</description>
      </entry>
      <entry value="1" name="CRATERHAUL_GRIP_STATE_ENGAGED">
        <description>Spines engaged and holding.</description>
      </entry>
      <entry value="2" name="CRATERHAUL_GRIP_STATE_SLIPPING">
        <description>Engaged but slipping: load near or above capacity.</description>
      </entry>
    </enum>
    <enum name="CRATERHAUL_TETHER_DIRECTION">
      <description>What the tether winch is doing.</description>
      <entry value="0" name="CRATERHAUL_TETHER_DIRECTION_HOLDING">
        <description>Winch locked.</description>
      </entry>
      <entry value="1" name="CRATERHAUL_TETHER_DIRECTION_PAYING_OUT">
        <description>Tether lengthening.</description>
      </entry>
      <entry value="2" name="CRATERHAUL_TETHER_DIRECTION_REELING_IN">
        <description>Tether shortening.</description>
      </entry>
    </enum>
    <enum name="CRATERHAUL_HOP_PHASE">
      <description>Phase of the current hop.</description>
      <entry value="0" name="CRATERHAUL_HOP_PHASE_IDLE">
        <description>No hop in progress.</description>
      </entry>
      <entry value="1" name="CRATERHAUL_HOP_PHASE_RELEASING">
        <description>Releasing the grip before take-off.</description>
      </entry>
      <entry value="2" name="CRATERHAUL_HOP_PHASE_FLIGHT">
        <description>Ballistic or thrusting flight.</description>
      </entry>
      <entry value="3" name="CRATERHAUL_HOP_PHASE_LANDING">
        <description>Touching down.</description>
      </entry>
      <entry value="4" name="CRATERHAUL_HOP_PHASE_GRIPPING">
        <description>Engaging the grip at the landing point.</description>
      </entry>
      <entry value="5" name="CRATERHAUL_HOP_PHASE_COMPLETE">
        <description>Hop finished and gripped.</description>
      </entry>
      <entry value="6" name="CRATERHAUL_HOP_PHASE_ABORTED">
        <description>Hop aborted.</description>
      </entry>
    </enum>
    <enum name="MAV_CMD">
      <entry value="31100" name="MAV_CMD_CRATERHAUL_HOP_TO" hasLocation="false" isDestination="true">
        <description>Hop to a landing point given in the slope frame. Also the mission item of a hop plan (there in MAV_FRAME_LOCAL_NED, see docs/mavlink.md).</description>
        <param index="1" label="X" units="m">Slope-frame x (across the slope).</param>
        <param index="2" label="Y" units="m">Slope-frame y (up the slope).</param>
        <param index="3">Empty</param>
        <param index="4">Empty</param>
        <param index="5">Empty</param>
        <param index="6">Empty</param>
        <param index="7">Empty</param>
      </entry>
      <entry value="31101" name="MAV_CMD_CRATERHAUL_GRIP" hasLocation="false" isDestination="false">
        <description>Engage the microspine grip.</description>
        <param index="1" label="Force fraction" minValue="0" maxValue="1">Fraction of full grip force; 0 means the configured default.</param>
        <param index="2">Empty</param>
        <param index="3">Empty</param>
        <param index="4">Empty</param>
        <param index="5">Empty</param>
        <param index="6">Empty</param>
        <param index="7">Empty</param>
      </entry>
      <entry value="31102" name="MAV_CMD_CRATERHAUL_RELEASE" hasLocation="false" isDestination="false">
        <description>Release the grip (refused while this robot carries load the team cannot take).</description>
        <param index="1">Empty</param>
        <param index="2">Empty</param>
        <param index="3">Empty</param>
        <param index="4">Empty</param>
        <param index="5">Empty</param>
        <param index="6">Empty</param>
        <param index="7">Empty</param>
      </entry>
      <entry value="31103" name="MAV_CMD_CRATERHAUL_HOLD" hasLocation="false" isDestination="false">
        <description>Stop after the current phase and hold gripped (mode HOLD).</description>
        <param index="1">Empty</param>
        <param index="2">Empty</param>
        <param index="3">Empty</param>
        <param index="4">Empty</param>
        <param index="5">Empty</param>
        <param index="6">Empty</param>
        <param index="7">Empty</param>
      </entry>
      <entry value="31104" name="MAV_CMD_CRATERHAUL_RESUME" hasLocation="false" isDestination="false">
        <description>Resume the plan or climb interrupted by HOLD or SAFE.</description>
        <param index="1">Empty</param>
        <param index="2">Empty</param>
        <param index="3">Empty</param>
        <param index="4">Empty</param>
        <param index="5">Empty</param>
        <param index="6">Empty</param>
        <param index="7">Empty</param>
      </entry>
      <entry value="31105" name="MAV_CMD_CRATERHAUL_ABORT" hasLocation="false" isDestination="false">
        <description>Abort the current activity, grip, and enter SAFE.</description>
        <param index="1">Empty</param>
        <param index="2">Empty</param>
        <param index="3">Empty</param>
        <param index="4">Empty</param>
        <param index="5">Empty</param>
        <param index="6">Empty</param>
        <param index="7">Empty</param>
      </entry>
      <entry value="31106" name="MAV_CMD_CRATERHAUL_RUN_PLAN" hasLocation="false" isDestination="false">
        <description>Start executing the uploaded hop plan.</description>
        <param index="1" label="First item" minValue="0" increment="1">Index of the first hop to fly.</param>
        <param index="2">Empty</param>
        <param index="3">Empty</param>
        <param index="4">Empty</param>
        <param index="5">Empty</param>
        <param index="6">Empty</param>
        <param index="7">Empty</param>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="42100" name="GRIP_STATE">
      <description>Microspine grip of this robot.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot).</field>
      <field type="float" name="capacity" units="N">Estimated holding capacity of the grip.</field>
      <field type="float" name="load" units="N">Load currently carried by the grip.</field>
      <field type="float" name="margin">(capacity - load) / capacity: 1 unloaded, 0 at capacity, negative overloaded.</field>
      <field type="uint8_t" name="state" enum="CRATERHAUL_GRIP_STATE">Grip state.</field>
    </message>
    <message id="42101" name="TETHER_STATE">
      <description>Tether between this robot and the payload.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot).</field>
      <field type="float" name="tension" units="N">Tether tension.</field>
      <field type="float" name="length" units="m">Paid-out tether length.</field>
      <field type="uint8_t" name="direction" enum="CRATERHAUL_TETHER_DIRECTION">What the winch is doing.</field>
    </message>
    <message id="42102" name="HOP_PROGRESS">
      <description>Progress of the current hop.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot).</field>
      <field type="float" name="progress">Fraction of the hop done, 0 to 1.</field>
      <field type="float" name="target_x" units="m">Landing point, slope-frame x.</field>
      <field type="float" name="target_y" units="m">Landing point, slope-frame y.</field>
      <field type="uint16_t" name="hop_index">Index of the hop in the plan (0 outside a plan).</field>
      <field type="uint8_t" name="phase" enum="CRATERHAUL_HOP_PHASE">Hop phase.</field>
    </message>
    <message id="42103" name="PAYLOAD_ESTIMATE">
      <description>This robot's estimate of the payload pose in the slope frame.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot).</field>
      <field type="float" name="x" units="m">Payload slope-frame x.</field>
      <field type="float" name="y" units="m">Payload slope-frame y.</field>
      <field type="float" name="phi" units="rad">Payload orientation about the slope normal, from the slope x axis.</field>
      <field type="float[3]" name="covariance">Variance diagonal of (x, y, phi), in m^2, m^2, rad^2.</field>
    </message>
  </messages>
</mavlink>
