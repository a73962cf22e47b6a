"""The ``dmarl`` command line: one Typer app; command groups live in dmarl/commands/.

Each command module defines ``register(app)``. Heavy libraries (torch, cv2, mcap, rerun,
pycolmap) are imported inside the commands so ``dmarl --help`` answers fast. Library code
raises ``DmarlError``; ``main`` turns it into one line on stderr and exit code 1.
"""

from __future__ import annotations

import sys

import typer

from dmarl import __version__
from dmarl.commands import cache, evaluate, fly, pretrain, recon, replay, train
from dmarl.errors import DmarlError

app = typer.Typer(
    name="dmarl",
    help="Record, replay and learn from multi-drone scanning missions.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"dmarl {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version."
    ),
) -> None:
    """Record, replay and learn from multi-drone scanning missions."""


for _module in (fly, pretrain, train, evaluate, replay, recon, cache):
    _module.register(app)


def main() -> None:
    """Console entry point: DmarlError -> one line, exit 1; Ctrl-C -> exit 130.

    Typer's standalone mode prints usage errors itself and turns ``typer.Exit(code)`` into
    the process's exit code; a DmarlError passes through it to here.
    """
    try:
        app()
    except DmarlError as e:
        typer.echo(f"error: {e}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)
