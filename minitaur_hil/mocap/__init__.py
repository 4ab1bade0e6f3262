"""Motion capture: one sample type, NatNet (OptiTrack) and Vicon readers, a NatNet server, clock offset.

``open_source(url)`` opens a reader by URL; ``NatNetServer`` is the Motive stand-in the emulator uses.
"""

from minitaur_hil.mocap.drops import DropReason
from minitaur_hil.mocap.sample import MocapSample, RigidBodyPose
from minitaur_hil.mocap.source import MocapSource

__all__ = ["DropReason", "MocapSample", "MocapSource", "RigidBodyPose"]
