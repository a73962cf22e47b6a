"""``dmarl emulate airsim|bebop``: a stand-in a drone link can connect to, to rehearse a
mission without hardware or a simulator.

Exit codes: 0 served until its --lifetime ended (or Ctrl-C: 130); 1 one line saying what is
wrong; 2 a usage error.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import typer

from dmarl.commands.common import config_file
from dmarl.errors import ConfigError

BEBOP_NOT_SEPARATE = (
    "the Bebop emulator runs inside the flying process only: it stands in for pyparrot's "
    "WifiConnection (virtual time, no socket), and a separate process would have to speak "
    "ARSDK over the network as pyparrot's WifiConnection does, which binds UDP 43210 on every "
    "interface and uses fixed ports; rehearse a Bebop flight in process with "
    "dmarl.drones.emulator.EmulatedConnection (see docs/hardware.md, tests/test_mission_bebop.py)"
)


def emulate(
    target: Annotated[
        str,
        typer.Argument(
            help="airsim: a msgpack-rpc server answering the AirSim link's calls with pictures from "
            "dmarl's renderer. bebop: not available as a separate process (the Bebop emulator "
            "replaces pyparrot's connection inside the flying process; the command says why)."
        ),
    ],
    port: Annotated[
        int, typer.Option(min=0, max=65535, help="TCP port on 127.0.0.1 (0 picks a free one).")
    ] = 41451,
    preset: Annotated[
        str | None, typer.Option(help="Mission preset whose scene and camera it serves.")
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(parser=config_file, help="Mission TOML whose scene, drones and camera it serves."),
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Seed (overrides the config's; sets the scene).")] = None,
    hang_moves_after: Annotated[
        int | None,
        typer.Option(min=0, help="Fault: leave every moveToPosition after the N-th unanswered."),
    ] = None,
    lifetime: Annotated[
        float | None,
        typer.Option(min=0.0, help="Stop serving after this many seconds (default: until Ctrl-C)."),
    ] = None,
    print_settings: Annotated[
        bool,
        typer.Option("--print-settings", help="Print an AirSim settings.json matching the mission and exit."),
    ] = False,
) -> None:
    """Serve a stand-in drone a link can connect to (AirSim only; loopback only).

    `dmarl emulate airsim --config mission.toml --port 41451` answers the AirSim link of every
    drone with link = "airsim" (vehicles named as the config says) with pictures of the
    mission's simulated scene. The first line on stdout says where it listens.
    """
    from dmarl.commands.fly import load_config

    if target == "bebop":
        raise ConfigError(BEBOP_NOT_SEPARATE)
    if target != "airsim":
        raise ConfigError(f"unknown emulator {target!r}: expected airsim or bebop")
    if lifetime is not None and math.isnan(lifetime):  # typer's range lets nan through: it served 0 s
        raise ConfigError("bad --lifetime nan: expected a number of seconds >= 0")
    cfg = load_config(preset, config, seed)
    from dmarl.drones import airsim_frames

    if print_settings:
        typer.echo(json.dumps(airsim_frames.settings_json(cfg), indent=2))
        return
    try:
        from dmarl.drones.airsim_emulator import AirSimEmulator
    except ImportError as e:
        raise ConfigError(f"dmarl emulate airsim needs msgpack ({e}): pip install 'dmarl[airsim]'") from None

    emulator = AirSimEmulator(cfg, hang_moves_after=hang_moves_after)

    def listening(host: str, bound: int) -> None:
        names = ", ".join(emulator.vehicles)
        typer.echo(f"dmarl emulate airsim: listening on {host}:{bound} (vehicles {names})")
        import sys

        sys.stdout.flush()

    emulator.serve(port, lifetime_s=lifetime, on_listening=listening)


def register(app: typer.Typer) -> None:
    app.command()(emulate)
