"""The pybullet Minitaur behind the robot's CAN (MIT motors, CAN IMU) and NatNet protocols.

``Emulator(EmulatorConfig(...))`` is the entry point; ``world.MinitaurWorld`` is the bare physics. Needs the
``sim`` extra (pybullet).
"""

from minitaur_hil.emulator.config import EmulatorConfig
from minitaur_hil.emulator.emulator import Emulator

__all__ = ["Emulator", "EmulatorConfig"]
