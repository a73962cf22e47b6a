"""``dmarl cache info`` and ``dmarl cache clear``: the view store (dmarl/world/store.py).

The store keeps every simulated picture, its features and JPEG bytes and the match tables
of the novelty check, so repeated missions, training, evaluation and verification of a scene
render nothing twice. Its folder is ``$DMARL_CACHE_DIR`` (default ``~/.cache/dmarl``), its
bound ``$DMARL_CACHE_MAX_MB`` (default 2048); ``DMARL_CACHE=off`` runs without it.
Imports: typer, rich (lazily), dmarl.world.store.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Annotated

import typer

from dmarl.words import counted

if TYPE_CHECKING:
    from dmarl.world.store import ViewStore

cache_app = typer.Typer(
    name="cache",
    help="The view store: renders, features and match tables kept between runs.",
    no_args_is_help=True,
)


def _store() -> ViewStore:
    from dmarl.world.store import ViewStore, default_root, max_bytes_from_env

    return ViewStore(default_root(), max_bytes_from_env(), create=False)  # looking makes no folder


def _size(n: int) -> str:
    from dmarl.commands.common import human_size

    return human_size(n)  # 2.0 GB, not 2048.0 MB


@cache_app.command("info")
def info_cmd(
    verify: Annotated[bool, typer.Option("--verify", help="Check every entry's checksum too.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print as JSON.")] = False,
) -> None:
    """Where the view store is, how much it holds, and (--verify) whether it is intact (exit
    1 when an entry is not)."""
    from dmarl.world.store import enabled

    info = _store().info(verify=verify).to_dict()
    info["enabled"] = enabled()
    bad = info["corrupt"] if verify else 0
    if as_json:
        typer.echo(json.dumps(info, indent=2, sort_keys=True))
        if bad:
            raise typer.Exit(1)  # like a checksum tool's: something did not check out
        return
    state = "on" if info["enabled"] else "off (DMARL_CACHE=off): nothing is read or kept"
    lines = [
        f"view store {info['root']} ({state})",
        f"  {counted(info['total_entries'], 'entry', 'entries')}, {_size(info['total_bytes'])} of "
        f"{_size(info['max_bytes'])}",
    ]
    for kind in sorted(info["entries"]):
        lines.append(f"  {kind:8s} {info['entries'][kind]:6d} entries  {_size(info['bytes'][kind]):>10s}")
    if verify:
        state = (
            "all intact"
            if not bad
            else f"{bad} corrupt (never used: each is computed again and replaced when next asked "
            "for; `dmarl cache clear` removes every entry now)"
        )
        lines.append(f"  checksums: {state}")
    typer.echo("\n".join(lines))
    if bad:
        raise typer.Exit(1)


@cache_app.command("clear")
def clear_cmd() -> None:
    """Delete every entry of the view store (it fills again as missions fly)."""
    store = _store()
    n = store.clear()
    typer.echo(f"removed {counted(n, 'entry', 'entries')} from {store.root}")


def register(app: typer.Typer) -> None:
    app.add_typer(cache_app)
