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
``demo``               ``DemoRobot``: the device models with simple dynamics (CLI without a robot)
``socketcand``         ``SocketcandServer``: a bus for other processes, on 127.0.0.1
``inproc``             ``InProcessBus``: python-can virtual semantics without per-frame deep copies
``dbc``                DBC text for the configuration in use; the shipped ``drivers/*.dbc``
``backend``            ``MotorBackend``: the boundary a moteus or ODrive backend would implement
``budget``             frame bits, bus load, highest cycle rate
``session``            which bus/devices a CLI command talks to (robot file, bus spec or the demo)
=====================  ==========================================================================
"""
