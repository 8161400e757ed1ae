<?xml version="1.0"?>
<!--
  helivs MAVLink dialect: what common.xml lacks for image-based visual servoing co-simulation.
  Message ids 44000-44002 are used by no dialect shipped with pymavlink 2.4.50 (common, ardupilotmega,
  all); tests/test_mavlink_codec.py checks that.  Field mapping and scalings: docs/mavlink.md.
-->
<mavlink>
  <include>common.xml</include>
  <dialect>44</dialect>
  <messages>
    <message id="44000" name="IMAGE_FEATURES">
      <description>Pixel coordinates of tracked image feature points of one camera frame. Image frame: u to the right, v down, origin at the top-left pixel. Entries beyond count are zero.</description>
      <field type="uint64_t" name="time_usec" units="us">Timestamp of the image (time since system boot / start of the simulation).</field>
      <field type="float[8]" name="u" units="px">Horizontal pixel coordinate u of each feature point.</field>
      <field type="float[8]" name="v" units="px">Vertical pixel coordinate v of each feature point.</field>
      <field type="uint8_t" name="camera_id">Camera id (0: the first camera).</field>
      <field type="uint8_t" name="count">Number of valid entries in u, v (0..8).</field>
      <field type="uint8_t" name="visible">Bitmask: bit i set when point i is in front of the camera and inside the image. A point whose bit is clear carries no measurement.</field>
    </message>
    <message id="44001" name="THRUST_TORQUE_SETPOINT">
      <description>Thrust and torque input in SI units (torque mode of the helivs controller): the inputs u and tau of paper eq. 4. In lockstep time_usec echoes the time_usec of the state the setpoint answers.</description>
      <field type="uint64_t" name="time_usec" units="us">Timestamp of the state this setpoint was computed from.</field>
      <field type="float" name="thrust" units="N">Main-rotor thrust u (along -z of the body FRD frame).</field>
      <field type="float[3]" name="tau" units="N">The input tau of eq. 4 (lateral flapping times thrust, longitudinal flapping times thrust, tail-rotor thrust); the body torque is P tau [N.m].</field>
      <field type="uint8_t" name="target_system">System ID of the vehicle.</field>
      <field type="uint8_t" name="target_component">Component ID of the vehicle.</field>
    </message>
    <message id="44002" name="IBVS_DIAGNOSTICS">
      <description>Diagnostics of the adaptive visual-servoing controller for one control step (sent with each setpoint, echoing its stamp).</description>
      <field type="uint64_t" name="time_usec" units="us">Stamp of the state the step was computed from.</field>
      <field type="float" name="theta_hat_norm">Euclidean norm of the parameter estimate theta-hat (eq. 37); NaN if none.</field>
      <field type="float" name="e_norm" units="px">Norm of the image error; NaN if none.</field>
      <field type="float[2]" name="e1" units="px">Image error e1 (u, v); NaN if none.</field>
    </message>
  </messages>
</mavlink>
