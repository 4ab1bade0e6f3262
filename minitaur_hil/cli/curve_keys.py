"""`minitaur-hil keys`: CURVE key pairs (ZeroMQ's CurveZMQ encryption and authentication) for the links between
the learner, collector and mocap hosts. Exit codes: 0 ok, 1 a key could not be written, 2 a bad key file."""

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from minitaur_hil.cli.common import ExitCode, fail

keys_app = typer.Typer(help="CURVE keys for links between hosts (required on any non-loopback endpoint).")
console = Console()


@keys_app.command("generate")
def generate(
    name: Annotated[str, typer.Argument(help="Key name, e.g. 'learner', 'robot-1', 'mocap'.")],
    directory: Annotated[
        Path, typer.Option("--dir", help="Where to write NAME.key (public) and NAME.key_secret (mode 0600).")
    ] = Path("keys"),
) -> None:
    """Generate a CURVE key pair. Give the learner's public key to every robot and mocap host, and put
    each client's public key into the learner's allow-list directory (`keys allow`)."""
    from minitaur_hil.system.keys import CurveKeyError, generate_keypair

    try:
        public, secret = generate_keypair(directory, name)
    except CurveKeyError as exc:
        fail(str(exc), ExitCode.FAILURE)
    console.print(f"public key: {public}\nsecret key: {secret} (mode 0600; never copy it off this host)")


@keys_app.command("allow")
def allow(
    public_key: Annotated[Path, typer.Argument(help="A client's NAME.key (public) file.", exists=True)],
    allow_dir: Annotated[
        Path, typer.Option("--allow-dir", help="The learner's allow-list directory of client public keys.")
    ] = Path("keys/allowed"),
) -> None:
    """Allow a robot or mocap host to connect to this learner."""
    from minitaur_hil.system.keys import CurveKeyError, allow_client, load_public_key

    try:
        load_public_key(public_key)
        target = allow_client(allow_dir, public_key)  # refuses a secret key
    except CurveKeyError as exc:
        fail(str(exc), ExitCode.USAGE)
    console.print(f"allowed: {target}")


def register(app: typer.Typer) -> None:
    app.add_typer(keys_app, name="keys")
