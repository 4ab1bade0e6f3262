"""The package's atomic writes (:func:`atomic_open`, :func:`write_atomic`, :func:`copy_atomic`,
:func:`fsync_dir`): files that survive a kill -9 or a power cut whole or not at all.

The implementation is :mod:`minitaur_hil.rl._durable`, the one copy, kept inside ``rl/`` because ``rl/`` imports
nothing else of ours; this module is the name the rest of the package uses.
"""

from minitaur_hil.rl._durable import atomic_open, copy_atomic, fsync_dir, write_atomic

__all__ = ["atomic_open", "copy_atomic", "fsync_dir", "write_atomic"]
