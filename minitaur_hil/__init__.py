"""minitaur-hil: hardware-in-the-loop deep RL for an 8-motor quadruped."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("minitaur-hil")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0+source"

__all__ = ["__version__"]
