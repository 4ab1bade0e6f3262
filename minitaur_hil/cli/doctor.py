"""``minitaur-hil doctor``: is this machine ready? Python, packages, kernel CAN support, the buses.

Exit codes: 0 every required check passed, 1 a required check failed, 2 bad config or bus spec.
"""

import importlib.metadata
import platform
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from minitaur_hil.target import RobotTarget

from minitaur_hil.cli.common import BusOpt, DeviceRobotOpt, ExitCode, resolve

REQUIRED = ("python-can", "cantools", "numpy", "typer", "rich", "pydantic", "msgpack", "pyzmq", "mcap")
OPTIONAL = {
    "torch": "training (extra [train])",
    "gymnasium": "gymnasium envs (extra [train])",
    "pybullet": "the pybullet emulator (extra [sim])",
}


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _can_interfaces() -> list[str]:
    """Network interfaces of type CAN (ARPHRD_CAN = 280) known to the kernel."""
    root = Path("/sys/class/net")
    if not root.is_dir():
        return []
    out = []
    for iface in sorted(root.iterdir()):
        try:
            if (iface / "type").read_text().strip() == "280":
                out.append(iface.name)
        except OSError:
            continue
    return out


def _bus_check(target: "RobotTarget") -> tuple[bool, str]:
    """Open the bus and count the motors that answer one limp command."""
    from minitaur_hil.can.motor_bus import MotorCommand
    from minitaur_hil.can.spec import BusSpecError
    from minitaur_hil.target import connect

    try:
        with connect(target) as conn, conn.motor_bus(reply_timeout_s=0.05) as mb:
            states = mb.cycle([MotorCommand.limp()] * len(target.motors))
            conn.bus.recv(timeout=0.05)
            answered = sum(s.fresh for s in states)
    except (BusSpecError, OSError) as err:
        return False, str(err)
    return answered == len(target.motors), f"{answered}/{len(target.motors)} motors answered"


def doctor(
    robot: DeviceRobotOpt = None,
    bus: BusOpt = None,
    probe: Annotated[
        bool,
        typer.Option(
            "--probe/--no-probe",
            help="Send one limp command to each configured motor to see that it answers (default: on).",
        ),
    ] = True,
) -> None:
    """Check Python, the installed packages, kernel CAN support and the configured bus."""
    from rich.console import Console
    from rich.table import Table

    from minitaur_hil.can.spec import kernel_has_can

    rows: list[tuple[str, bool | None, str]] = []  # None = informational, not required
    ok_py = sys.version_info >= (3, 11)
    rows.append(("python", ok_py, f"{platform.python_version()} ({sys.executable})"))
    for dist in REQUIRED:
        v = _version(dist)
        rows.append((dist, v is not None, v or "missing: pip install minitaur-hil"))
    for dist, why in OPTIONAL.items():
        v = _version(dist)
        rows.append((dist, None, v or f"not installed; needed for {why}"))
    has_can, why = kernel_has_can()
    ifaces = _can_interfaces()
    rows.append(
        (
            "kernel CAN (AF_CAN)",
            None,
            why + ("" if has_can else "; use virtual: in one process or socketcand: across processes"),
        )
    )
    rows.append(
        (
            "CAN interfaces",
            None,
            ", ".join(ifaces)
            or "none (for vcan: modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0)",
        )
    )
    target = resolve(robot, bus)
    where = f"bus: {target.spec or 'the light rig'}"
    if probe:
        ok, detail = _bus_check(target)
        rows.append((where, ok, detail))
    else:
        rows.append((where, None, "not probed (--no-probe)"))
    table = Table(title="minitaur-hil doctor")
    table.add_column("check")
    table.add_column("result")
    table.add_column("detail", overflow="fold")
    for name, result, detail in rows:
        mark = "[dim]info[/dim]" if result is None else "[green]ok[/green]" if result else "[red]FAIL[/red]"
        table.add_row(name, mark, detail)
    Console().print(table)
    if any(ok is False for _, ok, _ in rows):
        raise typer.Exit(ExitCode.FAILURE)


def register(app: typer.Typer) -> None:
    """Add the ``doctor`` command to the root app."""
    app.command()(doctor)
