"""CAN drivers and device models: the MIT-mode motors and the CAN IMU on one python-can bus.

=====================  ==========================================================================
module                 what it is
=====================  ==========================================================================
``spec``               ``open_bus("virtual:X" | "inproc:X" | "socketcan:can0" | "socketcand:H:P")``
``config``             ``MitRanges``, ``MotorConfig``, ``ImuConfig``, ``default_motor_configs()``
``mit``                bit-exact MIT codec (truncation, wrap, special frames)
``motor_bus``          ``MotorBus``: ``enable``/``disable``/``zero``/``cycle(commands) -> states``
``imu``                ``Imu``: ``latest() -> ImuSample`` (fed by ``MotorBus.cycle`` or ``poll``)
``devices``            firmware side: ``EmulatedMotor``, ``EmulatedImu``, ``DeviceHost`` (+ fault knobs)
``stand_rig``          ``StandRig``: the light rig, device models + joints on a stand (CLI without a robot)
``probe``              ``scan_ids`` (who answers on which CAN ID), ``hold_pose`` (enable, hold, disable)
``socketcand``         the socketcand grammar (strict, both ways) and ``SocketcandServer``: a bus for other
                       processes, on 127.0.0.1
``socketcand_client``  ``SocketcandBus``: the client ``open_bus("socketcand:H:P")`` returns
``inproc``             ``InProcessBus``: python-can virtual semantics without per-frame deep copies
``dbc``                DBC text for the configuration in use; the shipped ``drivers/*.dbc``
``backend``            ``MotorBackend``: what control and ``probe`` drive (``MotorBus``; a moteus or ODrive
                       backend would implement it)
``budget``             frame bits, bus load, highest cycle rate
=====================  ==========================================================================
"""
