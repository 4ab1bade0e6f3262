"""The package layering README's "Where things are" states: each package imports only from the layers below it,
and ``rl/`` imports nothing else of ours. Read from the source text, so a lazy import inside a function counts."""

from __future__ import annotations

import re
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "minitaur_hil"

# Lowest first, as in the README table. Modules on one line form one layer.
LAYERS: list[set[str]] = [
    {"resources", "exit_codes"},
    {"rl"},
    {"durable", "msgpack_arrays"},
    {"can"},
    {"mocap"},
    {"calibration"},
    {"logs"},
    {"config", "target"},
    {"safety"},
    {"robot"},
    {"emulator"},
    {"control"},
    {"gym_env"},
    {"system"},
    {"plots"},
    {"cli", "__main__"},
]
IMPORT = re.compile(r"^\s*(?:from|import) minitaur_hil\.(\w+)", re.MULTILINE)


def _unit(path: Path) -> str:
    parts = path.relative_to(PACKAGE).parts
    return parts[0] if len(parts) > 1 else parts[0].removesuffix(".py")


def test_every_unit_has_a_layer() -> None:
    units = {_unit(p) for p in PACKAGE.rglob("*.py")} - {"__init__"}
    placed = set().union(*LAYERS)
    assert units <= placed, f"not in the layer table (README and here): {sorted(units - placed)}"


def test_imports_go_down_the_layers_only() -> None:
    level = {unit: k for k, layer in enumerate(LAYERS) for unit in layer}
    wrong: list[str] = []
    for path in sorted(PACKAGE.rglob("*.py")):
        unit = _unit(path)
        if unit == "__init__":
            continue
        for target in IMPORT.findall(path.read_text(encoding="utf-8")):
            if target == unit:
                continue
            same_layer = {unit, target} <= LAYERS[level[unit]]
            if unit == "rl" or (level.get(target, -1) >= level[unit] and not same_layer):
                wrong.append(f"{path.relative_to(PACKAGE.parent)} imports minitaur_hil.{target}")
    assert not wrong, "\n".join(wrong)
