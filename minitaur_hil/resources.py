"""Find the shipped data folders (``drivers/``, ``calibration/``) in a wheel or a source checkout.

A wheel carries them under ``minitaur_hil/_data/`` (hatch force-include); an editable install or a plain
checkout resolves ``minitaur_hil`` to the source tree, where they sit beside the package folder.
"""

from __future__ import annotations

from importlib.resources import files
from importlib.resources.abc import Traversable
from pathlib import Path

DATA_FOLDERS = ("drivers", "calibration")


def data_dir(name: str) -> Traversable:
    """Return the shipped data folder ``name`` ("drivers" or "calibration").

    :raises ValueError: for a name that is not a shipped data folder.
    :raises FileNotFoundError: when neither the installed nor the source-tree copy exists.
    """
    if name not in DATA_FOLDERS:
        raise ValueError(f"unknown data folder {name!r}; expected one of {DATA_FOLDERS}")
    installed = files("minitaur_hil").joinpath("_data", name)
    if installed.is_dir():
        return installed
    source = Path(__file__).resolve().parent.parent / name
    if source.is_dir():
        return source
    raise FileNotFoundError(
        f"data folder {name!r} not found: looked in the installed package (_data/{name}) and in {source}"
    )


def read_data_text(name: str, filename: str) -> str:
    """Read one shipped text file, e.g. ``read_data_text("drivers", "mit_motor.dbc")``."""
    entry = data_dir(name).joinpath(filename)
    if not entry.is_file():
        raise FileNotFoundError(f"{filename!r} is not in the shipped {name}/ folder")
    return entry.read_text(encoding="utf-8")
