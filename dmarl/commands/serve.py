"""``dmarl serve`` (the central control server of a split mission) and ``dmarl agent``
(one per drone, next to it).

The server holds the policy, the descriptor database, the mission state and the recorder;
each agent flies its drone through its local safety layer, sends its pictures and state
and receives each move (docs/hardware.md, "Several drones: a server and one agent each").

Exit codes: 0 done; 1 one line on stderr saying what is wrong; 2 a usage error; 130 / 143
stopped by Ctrl-C / SIGTERM (the server: every drone landed and the recording closed; an
agent: its drone landed).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from dmarl.commands.common import (
    RecordingOut,
    config_file,
    json_dump,
    progress_bar,
    text_console,
    writable_file,
)
from dmarl.commands.fly import (
    _after_a_stop,
    default_recording_path,
    load_config,
    new_recording,
    resolve_policy,
)
from dmarl.errors import ConfigError
from dmarl.words import counted


def _read(path: Path, what: str) -> bytes:
    from dmarl.config import read_small_file

    try:
        return read_small_file(path, what)
    except OSError as e:
        raise ConfigError(f"cannot read the {what} {path}: {e.strerror or e}") from None


def _seconds(value: float, option: str) -> None:
    """A time option: a finite number of seconds >= 0 (nan would wait or retry forever)."""
    if not (math.isfinite(value) and value >= 0):
        raise ConfigError(f"bad {option} {value}: expected a finite number of seconds >= 0")


def _token(path: Path) -> str:
    from dmarl.net.protocol import read_token

    data = _read(path, "token file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: the token file is not text") from None
    return read_token(text, str(path))


def serve(
    token_file: Annotated[Path, typer.Option(help="File holding the shared token (one line).")],
    preset: Annotated[str | None, typer.Option(help="Mission preset (default paper-boxes).")] = None,
    config: Annotated[
        Path | None, typer.Option(parser=config_file, help="Mission TOML file (instead of --preset).")
    ] = None,
    out: RecordingOut = None,
    seed: Annotated[int | None, typer.Option(help="Seed (overrides the config's).")] = None,
    policy: Annotated[str, typer.Option(help="As for dmarl fly.")] = "default",
    episodes: Annotated[int, typer.Option(min=1, help="Episodes to fly.")] = 1,
    listen: Annotated[str, typer.Option(help="HOST:PORT to listen on (port 0: any free port).")] = (
        "127.0.0.1:50051"
    ),
    tls_cert: Annotated[Path | None, typer.Option(help="TLS certificate (PEM); with --tls-key.")] = None,
    tls_key: Annotated[Path | None, typer.Option(help="TLS private key (PEM); with --tls-cert.")] = None,
    watchdog_s: Annotated[
        float, typer.Option(help="An agent lands its drone after this long without a command.")
    ] = 10.0,
    reply_timeout_s: Annotated[
        float, typer.Option(help="A drone whose agent does not answer within this is lost.")
    ] = 5.0,
    wait_s: Annotated[float, typer.Option(help="How long to wait for every drone's agent.")] = 120.0,
    port_file: Annotated[Path | None, typer.Option(help="Write the port listened on here.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Fly the mission's drones through their agents (`dmarl agent`) and record it.

    The server holds the policy, the descriptor database and the recorder, and records the
    mission as `dmarl fly` would.
    """
    import json

    from dmarl.config import REAL_LINKS, WALL_CLOCK_LINKS
    from dmarl.errors import DmarlError
    from dmarl.features import cv
    from dmarl.learning.policies import SweepPolicy, default_checkpoint
    from dmarl.mission import Mission, recording_metadata, summary_dict
    from dmarl.net.grpc_io import serve as listen_on
    from dmarl.net.protocol import check_address
    from dmarl.net.remote import Hub, NetSink, RemoteMissionEnv
    from dmarl.stopping import EXIT_INTERRUPTED, EXIT_TERMINATED, Terminated, stop_reason

    check_address(listen, "--listen", listening=True)
    for value, option in (
        (watchdog_s, "--watchdog-s"),
        (reply_timeout_s, "--reply-timeout-s"),
        (wait_s, "--wait-s"),
    ):
        _seconds(value, option)
    if (tls_cert is None) != (tls_key is None):
        raise ConfigError("give both --tls-cert and --tls-key, or neither")
    token = _token(token_file)
    cert = _read(tls_cert, "TLS certificate") if tls_cert is not None else None
    key = _read(tls_key, "TLS key") if tls_key is not None else None
    cfg = load_config(preset, config, seed)
    real = [d.name for d in cfg.drones if d.link in REAL_LINKS]
    if real and episodes > 1:
        raise ConfigError(f"real drones ({', '.join(real)}) fly one episode per mission")
    pol = resolve_policy(policy, cfg)
    path = out if out is not None else default_recording_path(cfg.preset)
    if path.exists():
        raise ConfigError(f"{path} already exists: choose another --out (recordings are never overwritten)")
    writable_file(path, "recording", ".mcap", make_folder=False)  # now, not once every agent has joined
    hub = Hub(cfg, token, watchdog_s, reply_timeout_s, decode_jpeg=cv.decode_jpeg)
    console = text_console(stderr=True, soft_wrap=True)  # a line each, also in a log
    if policy == "default" and isinstance(pol, SweepPolicy):  # as dmarl fly says it
        console.print(f"{default_checkpoint(cfg)[1]}: flying 'sweep'")
    served = listen_on(hub, listen, cert, key)
    host = listen.rsplit(":", 1)[0]
    console.print(f"dmarl serve: listening on {host}:{served.port} ({'TLS' if cert else 'no TLS'})")
    if port_file is not None:
        port_file.write_text(f"{served.port}\n")
    stopped: KeyboardInterrupt | None = None
    mission: Any = None
    try:
        missing = hub.wait_for_agents(wait_s)
        if missing:
            # the agents the server turned away (a wrong token, another drone's name, ...)
            refused = [
                f.message.removeprefix("refused ")
                for f in hub.faults
                if f.kind in ("auth", "refused", "protocol")
            ]
            meanwhile = (
                f"; the server refused meanwhile: {refused[-1]}"
                + (f" (and {len(refused) - 1} more)" if len(refused) > 1 else "")
                if refused
                else ""
            )
            raise ConfigError(
                f"no agent for {', '.join(missing)} within {wait_s:g} s: start `dmarl agent --drone NAME` "
                "for each drone (an agent that started but cannot connect says why in its own output)"
                + meanwhile
            )
        env = RemoteMissionEnv(cfg, hub)
        meta = {
            **recording_metadata(cfg, pol),
            "net_agents": json.dumps(hub.agents(), sort_keys=True),
            "net_transport": "grpc+tls" if cert else "grpc",
        }
        attachments = (
            []
            if pol.checkpoint is None
            else [("policy.safetensors", "application/octet-stream", pol.checkpoint)]
        )
        with new_recording(out, cfg.preset, meta, attachments) as writer:
            path = writer.path
            sink = NetSink(writer)
            hub.record_to(sink)
            wall = any(d.link in WALL_CLOCK_LINKS for d in cfg.drones)  # an agent flies its drone's link
            mission = Mission(cfg, pol, sink=sink, env=env, clock=time.time_ns if wall else None)
            with progress_bar("flying", episodes * cfg.episode.max_steps, quiet=as_json) as advance:
                try:
                    result = mission.run(episodes, progress=advance)
                except KeyboardInterrupt as e:
                    stopped = e
                except DmarlError as e:
                    raise type(e)(f"{e}; {_after_a_stop(mission, path)}") from None
    finally:
        hub.finish()
        served.stop(1.0)
    if stopped is not None:
        typer.echo(f"{stop_reason(stopped)}: {_after_a_stop(mission, path)}", err=True)
        raise typer.Exit(EXIT_TERMINATED if isinstance(stopped, Terminated) else EXIT_INTERRUPTED)
    summary = summary_dict(cfg, result)
    summary.update(
        policy=pol.name,
        recording=str(path),
        agents=hub.agents(),
        faults=[f"{f.drone or 'mission'}: {f.kind}: {f.message}" for f in hub.faults],
    )
    if as_json:
        typer.echo(json_dump(summary))
        return
    typer.echo(
        f"dmarl serve {cfg.preset}: {summary['status']}, {counted(summary['steps'], 'step')}, "
        f"{counted(summary['pictures'], 'picture')}, recording {path}"
    )
    for line in summary["faults"]:
        typer.echo(f"  fault {line}")


def _agent_link(
    cfg: Any,
    drone: str,
    link: str | None,
    cap: Any = None,
    say: Callable[[str], None] = lambda _: None,
) -> Any:
    """The drone's link behind the local safety layer, whose limits are the mission's held to
    the agent's own ``cap`` (a SafetyLimits; None: the defaults): the server can tighten
    them, never loosen them; ``say`` gets a line for each limit the cap tightened."""
    import dataclasses

    from dmarl.drones.safety import SafeLink

    d = next((x for x in cfg.drones if x.name == drone), None)
    if d is None:
        raise ConfigError(f"the server's mission has no drone {drone!r} (drones: {', '.join(cfg.agents)})")
    if link is not None and link != d.link:
        d = dataclasses.replace(d, link=link)
        cfg = cfg.replace(drones=tuple(d if x.name == drone else x for x in cfg.drones))
    from dmarl.config import SafetyLimits

    limits, held = cfg.safety.within(cap if cap is not None else SafetyLimits())
    if held:
        say(f"the mission's limits are looser than this agent's own, which it keeps: {'; '.join(held)}")
    cfg = cfg.replace(safety=limits)
    if d.link == "sim":
        from dmarl.drones.sim import SimLink
        from dmarl.world.viewcache import ViewCache

        views = ViewCache(cfg)
        for r in range(cfg.grid.rows):  # render (or read) each first-visit view now, not in flight
            for c in range(cfg.grid.cols):
                views.shot(d.face, (r, c), 0)
        raw: Any = SimLink(d.name, d.face, cfg.grid, cfg.scene, views)
    else:
        from dmarl.env import sim_links

        raw = sim_links(cfg.replace(drones=(d,)))[0]
    return raw if isinstance(raw, SafeLink) else SafeLink(raw, cfg.grid, cfg.safety)


AGENT_LINKS = ("sim", "bebop", "airsim")
"""The links an agent flies (``--link``); a replay is flown by ``dmarl fly`` alone."""


def agent(
    server: Annotated[str, typer.Option(help="The server's HOST:PORT.")],
    drone: Annotated[str, typer.Option(help="The drone this agent flies (its name in the mission).")],
    token_file: Annotated[Path, typer.Option(help="File holding the shared token (one line).")],
    link: Annotated[
        str | None, typer.Option(help="sim, bebop or airsim (default: the mission config's).")
    ] = None,
    ca_cert: Annotated[Path | None, typer.Option(help="CA certificate (PEM) of a TLS server.")] = None,
    server_name: Annotated[
        str | None, typer.Option(help="The name in the server's certificate (if not HOST).")
    ] = None,
    agent_id: Annotated[str | None, typer.Option(help="This agent's identity (default HOST/DRONE).")] = None,
    give_up_s: Annotated[
        float, typer.Option(help="Stop after the server has been out of reach this long.")
    ] = 30.0,
    watchdog_s: Annotated[
        float,
        typer.Option(
            help="Land the drone after this long without a command from the server; the server's"
            " --watchdog-s can shorten it, never lengthen it."
        ),
    ] = 10.0,
    safety: Annotated[
        Path | None,
        typer.Option(
            help="A TOML file whose \\[safety] table holds this agent's own limits (default: dmarl's"
            " defaults, docs/hardware.md): the mission's can tighten them, never loosen them."
        ),
    ] = None,
) -> None:
    """Fly one drone for `dmarl serve`, through the local safety layer.

    Pictures and state go to the server and each move comes back; the drone lands when the
    server stops answering.
    """
    import json
    import socket

    from dmarl import config as cfgmod
    from dmarl.features import cv
    from dmarl.net.grpc_io import run_agent
    from dmarl.net.messages import Command, Reply
    from dmarl.net.protocol import AgentCore, check_address
    from dmarl.stopping import EXIT_INTERRUPTED, EXIT_TERMINATED, Terminated, as_stop, stop_reason

    check_address(server, "--server")
    _seconds(give_up_s, "--give-up-s")
    _seconds(watchdog_s, "--watchdog-s")
    if watchdog_s <= 0:
        raise ConfigError(f"bad --watchdog-s {watchdog_s:g}: expected a positive number of seconds")
    if link is not None and link not in AGENT_LINKS:
        raise ConfigError(
            f"bad --link {link!r}: expected sim, bebop or airsim (default: the mission config's)"
        )
    cap = cfgmod.load_safety(safety) if safety is not None else cfgmod.SafetyLimits()
    token = _token(token_file)
    ca = _read(ca_cert, "CA certificate") if ca_cert is not None else None
    ident = agent_id or f"{socket.gethostname()}/{drone}"
    kind = link or ""  # '' = the mission config's link for this drone
    built: dict[str, Any] = {}

    def say(line: str) -> None:
        typer.echo(f"dmarl agent {drone}: {line}", err=True)

    def hello() -> Reply:
        return Reply(op="hello", drone=drone, agent=ident, kind=kind)

    def on_welcome(cmd: Command) -> AgentCore:
        cfg = cfgmod.from_dict(json.loads(cmd.config_json))
        safe = _agent_link(cfg, drone, link, cap, say)
        built["link"] = safe
        say(f"flying {safe.kind} drone {drone} for the server (agent {ident}, pid {os.getpid()})")
        core = AgentCore(
            safe, drone, ident, encode_jpeg=lambda im: cv.encode_jpeg(im, cfg.camera.jpeg_quality)
        )
        core.max_watchdog_s = watchdog_s
        built["core"] = core
        return core

    def flown() -> str:
        core = built.get("core")
        if core is None:
            return "no drone was flown"
        return "drone landed" if core.took_off else "the drone never took off"

    try:
        core = run_agent(
            server,
            token,
            hello,
            on_welcome,
            ca_cert=ca,
            server_name=server_name,
            give_up_s=give_up_s,
            say=say,
        )
    except (KeyboardInterrupt, RuntimeError, ImportError) as e:
        stop = as_stop(e)  # a RuntimeError or ImportError: a stop an import wrapped
        if stop is None:
            raise
        say(f"{stop_reason(stop)}: {flown()}")
        raise typer.Exit(EXIT_TERMINATED if isinstance(stop, Terminated) else EXIT_INTERRUPTED) from None
    finally:
        if "link" in built:
            built["link"].close()
    say(f"mission over: {flown()}" if core is not None else "stopped")


def register(app: typer.Typer) -> None:
    app.command()(serve)
    app.command()(agent)
