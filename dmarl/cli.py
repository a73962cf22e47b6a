"""The ``dmarl`` command line: one Typer app; command groups live in dmarl/commands/.

Each command module defines ``register(app)``. Heavy libraries (torch, cv2, mcap, rerun,
pycolmap) are imported inside the commands so ``dmarl --help`` answers fast. Library code
raises ``DmarlError``; ``main`` turns it into one line on stderr and exit code 1 (Ctrl-C: 130,
SIGTERM: 143).
"""

from __future__ import annotations

import atexit
import contextlib
import copy
import gc
import os
import sys
from collections.abc import Mapping
from typing import NoReturn

import typer

from dmarl import __version__
from dmarl.commands import cache, emulate, evaluate, fly, pretrain, recon, replay, serve, train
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
    from dmarl.commands.common import progress_interval_s

    progress_interval_s()  # a bad DMARL_PROGRESS_EVERY_S is refused before any command starts


for _module in (fly, serve, pretrain, train, evaluate, replay, recon, cache, emulate):
    _module.register(app)


def app_for(args: list[str]) -> typer.Typer:
    """The app that runs ``args``: when they start with the name of one command (or command
    group), a copy of the app holding only that one, else the whole app.

    Typer builds the click tree of every command it holds on each call (signatures,
    annotations, help: 25-30 ms of every command's start, measured); the one command's tree
    is all a run of it uses. Its help, usage errors and exit codes are the whole app's
    (tests/test_cli.py compares them). ``dmarl --help``, ``--version`` and an unknown
    name get the whole app.
    """
    if not args or args[0].startswith("-"):
        return app
    name = args[0]
    commands = [c for c in app.registered_commands if _command_name(c) == name]
    groups = [g for g in app.registered_groups if _group_name(g) == name]
    if len(commands) + len(groups) != 1:
        return app
    one = copy.copy(app)
    one.registered_commands = commands
    one.registered_groups = groups
    return one


def _command_name(info: typer.models.CommandInfo) -> str | None:
    from typer.main import get_command_name

    if info.name:
        return info.name
    return get_command_name(info.callback.__name__) if info.callback is not None else None


def _group_name(info: typer.models.TyperInfo) -> str | None:
    for name in (info.name, info.typer_instance.info.name if info.typer_instance is not None else None):
        if isinstance(name, str):  # not unset, nor typer's placeholder of a default
            return name
    return None


def main() -> None:
    """Console entry point: DmarlError, OSError or a dependency not installed -> one line,
    exit 1; Ctrl-C -> exit 130; SIGTERM -> 143.

    Typer's standalone mode prints usage errors itself and turns ``typer.Exit(code)`` into
    the process's exit code; a DmarlError passes through it to here. SIGTERM raises
    ``Terminated`` (a KeyboardInterrupt) so every command cleans up as on Ctrl-C; a command
    that stops on one says so itself (``dmarl fly``), others get one line here.
    """
    # Registered first, so run last at the interpreter's exit (after rerun's and the process
    # pools' own atexit hooks), and only then: a caller of main() inside a longer-lived
    # process (the tests) keeps its collector. By then every file is written and closed; what
    # is left is the heap, which the OS frees: this spares the final garbage collection over
    # numba's and COLMAP's objects (0.3-0.45 s of `dmarl reconstruct`, measured). Only
    # objects in reference cycles are not visited any more.
    atexit.register(gc.freeze)
    try:
        _main()
    except SystemExit as e:
        if leaves_at_once(sys.argv[1:], sys.modules):
            _exit_now(e.code)
        raise
    if leaves_at_once(sys.argv[1:], sys.modules):
        _exit_now(0)


HARD_EXIT_COMMANDS = frozenset({"agent", "serve"})
"""Commands that end the process at once, skipping the interpreter's finalisation: gRPC's
C++ threads are still running then, and the C++ runtime's exit-time destructors could meet
them and abort the process (SIGABRT, 'terminate called without an active exception'):
seen about once in 10 SIGTERM-stopped agents under load, exit -6 instead of 143, after the
drone had landed and the agent had said so."""


def leaves_at_once(argv: list[str], modules: Mapping[str, object]) -> bool:
    """Whether this command ends with ``os._exit`` (``HARD_EXIT_COMMANDS``), not when Ray is
    loaded (its exit hooks stop the local instance it started)."""
    command = next((a for a in argv if not a.startswith("-")), None)
    return command in HARD_EXIT_COMMANDS and "ray" not in modules


def _exit_now(code: object) -> NoReturn:
    """``sys.exit(code)``'s exit status, after flushing what is left to say, without the
    interpreter's finalisation (everything the command writes is written and closed by now)."""
    if code is None:
        status = 0
    elif isinstance(code, int):
        status = code
    else:  # sys.exit("message"): printed, status 1
        print(code, file=sys.stderr)
        status = 1
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    logging = sys.modules.get("logging")  # not imported by dmarl itself: about 4 ms a command
    if logging is not None:  # a library's handlers (gRPC's, Ray's) flushed and closed
        logging.shutdown()
    os._exit(status)


def expand_option_tilde(arg: str) -> str:
    """``--out=~/r.mcap`` -> ``--out=/home/me/r.mcap``: the shell expands a ``~`` only at the
    start of a word, so in ``--opt=~/...`` it reached dmarl as typed, and an output went into
    a folder named ``~`` under the current one. A ``~user`` naming no user stays as typed."""
    name, eq, value = arg.partition("=")
    if not (eq and name.startswith("--") and value.startswith("~")):
        return arg
    return f"{name}={os.path.expanduser(value)}"


def _main() -> None:
    from dmarl.stopping import EXIT_INTERRUPTED, EXIT_TERMINATED, Terminated, as_stop, sigterm_raises

    sys.argv[1:] = [expand_option_tilde(a) for a in sys.argv[1:]]
    try:
        with sigterm_raises():
            app_for(sys.argv[1:])()
    except DmarlError as e:
        typer.echo(f"error: {e}", err=True)
        sys.exit(1)
    except OSError as e:  # a file the command could not read or write, not named by it: still one line
        where = f"{e.filename}: " if e.filename else ""
        fix = "check the path, its permissions and free space"
        typer.echo(f"error: {where}{e.strerror or e}; {fix}", err=True)
        sys.exit(1)
    except SystemExit as e:  # typer turns an uncaught KeyboardInterrupt into exit 130
        cause = getattr(e.__context__, "__cause__", None)
        if isinstance(cause, KeyboardInterrupt):
            terminated = isinstance(cause, Terminated)
            typer.echo("terminated" if terminated else "interrupted", err=True)
            sys.exit(EXIT_TERMINATED if terminated else EXIT_INTERRUPTED)
        raise
    except (KeyboardInterrupt, RuntimeError, ImportError) as e:
        stop = as_stop(e)  # a RuntimeError or ImportError: a stop an import wrapped
        if stop is None:
            if isinstance(e, ModuleNotFoundError) and e.name:  # a dependency not installed here
                package = e.name.split(".")[0]
                typer.echo(
                    f"error: the Python package '{package}' that dmarl needs is not installed in "
                    f"this environment: reinstall dmarl (pip install -e . in its folder) or "
                    f"pip install {package}",
                    err=True,
                )
                sys.exit(1)
            raise
        terminated = isinstance(stop, Terminated)
        typer.echo("terminated" if terminated else "interrupted", err=True)
        sys.exit(EXIT_TERMINATED if terminated else EXIT_INTERRUPTED)
