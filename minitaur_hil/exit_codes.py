"""The process exit status of every command, where the library can name it too (a run that must stop carries
the status the CLI exits with). Stable: README documents the numbers."""

import enum

__all__ = ["ExitCode"]


class ExitCode(enum.IntEnum):
    """The process exit status of every command."""

    OK = 0
    #: Something did not work: a motor did not answer, a pre-flight check failed, a file could not be read.
    FAILURE = 1
    #: Bad usage or configuration: an option, a robot or calibration file, a bus spec.
    USAGE = 2
    #: Stopped by a safety trip or the operator (or a SafeStop that could not confirm every motor disabled).
    STOPPED = 3
