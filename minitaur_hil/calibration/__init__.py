"""Calibration: the file format and the procedures that fill it.

- ``model``: ``Calibration`` (TOML, versioned, validated), ``load_calibration``, ``save_calibration``,
  ``default_calibration``; the shipped files live in the top-level ``calibration/`` folder (FORMAT.md).
- ``apply``: onto the drivers' ``MotorConfig`` (``apply_to_motor_configs``: IDs clear of the IMU and of each
  other), ``check_robot_name`` (a calibration of another robot is refused) and raw configs for procedures.
- ``motors``: ``calibrate_motors`` (reference pose, then the direction check); ``imu``: ``calibrate_imu``;
  ``zeroing``: ``safe_zero`` (the firmware zero with its warnings and verification).
- ``direction_check``: ``check_directions`` (``BusHold`` keeps the motors held while the operator is asked)
  and its observers (the operator, or ``RigObserver`` reading the light rig's true joint angles:
  ``can.stand_rig``, which hides offsets, directions and IMU bias for the tests and the CLI without a robot).
"""
