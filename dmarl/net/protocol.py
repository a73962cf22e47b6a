"""The agent's side of the protocol and the rules both sides share, free of I/O.

- ``token_ok``: the shared token, compared in constant time;
- ``check_address``: a listening or server address is HOST:PORT with a port in range;
- ``backoff_s``: the reconnection back-off (doubling, capped);
- ``AgentCore``: what an agent does with each command: runs it on its drone's link (a
  ``SafeLink``: the local safety layer), answers with a ``Reply``, answers a command it has
  already run again from memory (a re-sent command is never flown twice), and lands the
  drone by its own watchdog when no command came from the server for ``watchdog_s`` seconds
  while flying.

The clock is passed in (``now`` arguments); nothing here opens a socket. Imports: numpy,
dmarl.
"""

from __future__ import annotations

import hmac
import math
import threading
from dataclasses import replace
from typing import Any

import numpy as np

from dmarl.drones.link import DroneLink, Picture
from dmarl.errors import LinkError, SafetyViolation
from dmarl.net.messages import Command, Reply, picture_reply

TOKEN_HEADER = "authorization"
"""Call metadata key of the token (value ``Bearer <token>``)."""


def token_ok(given: str | None, expected: str) -> bool:
    """Whether the call's ``authorization`` value carries the token (constant-time)."""
    if not expected:
        return False
    want = f"Bearer {expected}".encode()
    return hmac.compare_digest((given or "").encode(), want)


def bearer(token: str) -> str:
    return f"Bearer {token}"


def read_token(text: str, where: str) -> str:
    """The token of a token file's text (its first line, stripped); ConfigError when empty."""
    from dmarl.errors import ConfigError

    lines = text.strip().splitlines()
    token = lines[0].strip() if lines else ""
    if len(token) < 16:
        raise ConfigError(
            f"{where}: the token must be one line of at least 16 characters "
            "(make one with: python -c 'import secrets; print(secrets.token_urlsafe(32))')"
        )
    return token


def check_address(address: str, what: str, listening: bool = False) -> str:
    """``address`` when it is HOST:PORT (``[::1]:PORT`` for IPv6) with a port 1..65535, or
    0..65535 when ``listening`` (0: any free port); else a ConfigError naming ``what`` (the
    option): gRPC would take the port modulo 65536, or 443 for none, and a server address
    that is no address would be retried until the agent gives up."""
    from dmarl.config import parse_host_port
    from dmarl.errors import ConfigError

    if parse_host_port(address, lowest_port=0 if listening else 1) is None:
        ports = "0..65535 (0: any free port" if listening else "1..65535 (the server's --listen"
        raise ConfigError(
            f"bad {what} {address!r}: expected HOST:PORT with a port {ports}; IPv6 as [::1]:PORT)"
        )
    return address


def connection_failure(details: str, tls: bool, heard: bool = False) -> str:
    """Why an agent's connection failed, in words and with the fix where it is known, from
    the details gRPC gives (its own log is off: ``GRPC_VERBOSITY`` unset); "" when none.
    ``heard``: the server had answered on this connection (no TLS or address problem then)."""
    text = " ".join(details.split())
    low = text.lower()
    if heard and ("socket closed" in low or "connection reset" in low or "broken pipe" in low):
        return "the server closed the connection: it stopped, was killed, or the network broke"
    if "ping timeout" in low:  # the connection stayed open, nothing came back (5 s: grpc_io)
        if heard:
            return (
                "the server stopped answering (a ping got no answer): it froze, or its host or the "
                "network to it went away"
            )
        return (
            "nothing answered gRPC there (a ping got no answer): is --server the port `dmarl serve` "
            "listens on (not another service's), or did the server freeze?"
        )
    if "certificate_verify_failed" in low or "certificate verify failed" in low:
        return (
            "the server's TLS certificate is not signed by --ca-cert: give the certificate (or CA)"
            " that signed the server's --tls-cert"
        )
    if "hostname verification" in low:
        return "the server's TLS certificate names another host: give --server-name with a name it holds"
    if "connection refused" in low:
        return "nothing listens there: start `dmarl serve`, or check --server's host and port"
    if not tls and ("socket closed" in low or "handshake" in low or "ssl" in low):
        return (
            "the server closed the connection: if it listens with TLS, give --ca-cert (and --server-name); "
            "else --server may name another service than `dmarl serve` (AirSim's port?)"
        )
    if tls and ("handshake" in low or "ssl" in low or "wrong_version_number" in low):
        return "the TLS handshake failed: does the server listen with --tls-cert and --tls-key?"
    return text[:200]


def backoff_s(attempt: int, first_s: float = 0.2, cap_s: float = 5.0) -> float:
    """Wait before reconnection attempt ``attempt`` (0-based): first_s * 2**attempt, capped."""
    return float(min(cap_s, first_s * (2.0 ** max(0, min(attempt, 30)))))


class _Drawn:
    """Stands in for the generator of a simulated link's capture: the server drew the jitter
    variant (as the one-process mission does), the link takes it from here."""

    def __init__(self, variant: int) -> None:
        self.variant = variant
        self._fallback = np.random.default_rng(0)

    def integers(self, low: int, high: int | None = None, *args: Any, **kwargs: Any) -> int:
        if high is not None and low <= self.variant < high:
            return self.variant
        return int(self._fallback.integers(low, high, *args, **kwargs))


class AgentCore:
    """One drone's agent: commands in, replies out, its own watchdog.

    ``encode_jpeg(image)`` turns a picture without recorded bytes into JPEG (a real drone's
    frame); the simulator's pictures carry their bytes. Thread-safe: the watchdog runs in
    another thread than the command loop.
    """

    def __init__(
        self,
        link: DroneLink,
        drone: str,
        agent: str,
        encode_jpeg: Any = None,
    ) -> None:
        self.link, self.drone, self.agent = link, drone, agent
        self.encode_jpeg = encode_jpeg
        self.watchdog_s = 10.0
        self.max_watchdog_s = math.inf
        """The longest ``watchdog_s`` this agent takes from its server (``dmarl agent
        --watchdog-s``): a server can shorten the watchdog, never lengthen it."""
        self.last_seq = 0
        self._last_reply: Reply | None = None
        self._last_command_at: float | None = None
        self._lock = threading.RLock()
        self.flying = False
        self.finished = False
        self.watchdog_landings = 0
        self.watchdog_landed_at: float | None = None
        """When the watchdog last landed the drone (``check_watchdog``'s clock)."""
        self.connected_once = False
        """Whether the drone ever connected: one that never did has nothing to land."""
        self.took_off = False
        """Whether the drone ever took off, or was seen flying (the agent's last line says
        whether it flew)."""
        self.notes: list[str] = []
        """What happened that the operator should know (a command that failed on the drone,
        landed by the watchdog, ...)."""

    def hello(self) -> Reply:
        with self._lock:
            status = self._status()
            return Reply(
                op="hello",
                seq=self.last_seq,
                drone=self.drone,
                agent=self.agent,
                kind=self.link.kind,
                connected=status[0],
                flying=status[1],
                battery_pct=status[2],
                cell=status[3],
            )

    def _status(self) -> tuple[bool, bool, float, tuple[int, int]]:
        try:
            s = self.link.status()
        except Exception:
            return (False, self.flying, float("nan"), (0, 0))
        self.flying = s.flying
        self.took_off = self.took_off or s.flying  # a failed take-off may have left the ground
        return (s.connected, s.flying, s.battery_pct, s.cell)

    def handle(self, cmd: Command, now: float) -> Reply | None:
        """Run one command; the reply (None for hold and done)."""
        with self._lock:
            self._last_command_at = now
            if cmd.op == "hold":
                return None
            if cmd.op == "done":
                self.finished = True
                self.land_now("the mission is over")
                return None
            if cmd.op in ("welcome", "refuse"):
                return None
            if cmd.seq <= self.last_seq and self._last_reply is not None and cmd.seq == self.last_seq:
                return self._last_reply  # re-sent after a reconnection: answered, not flown again
            if cmd.seq <= self.last_seq:
                return Reply(
                    seq=cmd.seq,
                    op="error",
                    error_kind="protocol",
                    error=f"{self.drone}: command {cmd.seq} is older than the last one run ({self.last_seq})",
                )
            reply = self._run(cmd)
            self.last_seq, self._last_reply = cmd.seq, reply
            return reply

    def _run(self, cmd: Command) -> Reply:
        link = self.link
        try:
            if cmd.op == "capture":
                pic: Picture = link.capture(_Drawn(cmd.variant))  # type: ignore[arg-type]
                jpeg = pic.jpeg if pic.jpeg is not None else self._jpeg(pic)
                return picture_reply(cmd.seq, pic, link.status(), jpeg)
            if cmd.op == "connect":
                link.connect()
                self.connected_once = True
            elif cmd.op == "takeoff":
                link.takeoff(cmd.cell)
                self.took_off = True
            elif cmd.op == "move":
                link.move(cmd.action)
                if cmd.then_capture:
                    shot: Picture = link.capture(_Drawn(cmd.variant))  # type: ignore[arg-type]
                    data = shot.jpeg if shot.jpeg is not None else self._jpeg(shot)
                    return picture_reply(cmd.seq, shot, link.status(), data)
            elif cmd.op == "land":
                link.land()
            elif cmd.op != "status":
                raise LinkError(f"{self.drone}: unknown command {cmd.op!r}")
        except LinkError as e:
            kind = "safety" if isinstance(e, SafetyViolation) else "link"
            self.notes.append(f"{cmd.op} failed: {e}")  # the operator by the drone sees it too
            self._status()
            return Reply(seq=cmd.seq, op="error", error=str(e), error_kind=kind, flying=self.flying)
        except Exception as e:
            self.notes.append(f"{cmd.op} failed: {type(e).__name__}: {e}")
            self._status()
            return Reply(
                seq=cmd.seq, op="error", error=f"{self.drone}: {type(e).__name__}: {e}", error_kind="link"
            )
        connected, flying, battery, cell = self._status()
        return Reply(seq=cmd.seq, op="ok", connected=connected, flying=flying, battery_pct=battery, cell=cell)

    def _jpeg(self, pic: Picture) -> bytes:
        if self.encode_jpeg is None:
            raise LinkError(f"{self.drone}: a picture without JPEG bytes and no encoder")
        data: bytes = self.encode_jpeg(pic.image)
        return data

    # -- the watchdog

    def take_watchdog(self, seconds: float) -> str | None:
        """Set the watchdog the server's welcome asks for, held to ``max_watchdog_s``; the
        line to say when it was held (or not a time at all)."""
        with self._lock:
            if math.isfinite(seconds) and 0 < seconds <= self.max_watchdog_s:
                self.watchdog_s = seconds
                return None
            self.watchdog_s = self.max_watchdog_s if math.isfinite(self.max_watchdog_s) else 10.0
            return f"the server's watchdog of {seconds:g} s is held to this agent's {self.watchdog_s:g} s"

    def watchdog_due(self, now: float) -> bool:
        """Whether the drone flies and no command came for ``watchdog_s`` seconds."""
        last = self._last_command_at
        return self.flying and last is not None and now - last > self.watchdog_s

    def check_watchdog(self, now: float) -> bool:
        """Land when the watchdog is due; whether it landed."""
        with self._lock:
            if not self.watchdog_due(now):
                return False
            self.watchdog_landings += 1
            self.watchdog_landed_at = now
            self.land_now(f"no command from the server for {self.watchdog_s:g} s (watchdog)")
            return True

    def land_now(self, why: str) -> None:
        """Land the drone if it may be airborne (never raises; the reason goes to ``notes``).
        A drone that never connected was never flown from here: nothing is sent to it."""
        with self._lock:
            if not (self.connected_once or self.took_off):
                return
            try:
                status = self.link.status()
                maybe = status.flying or not status.connected
            except Exception:
                maybe = True
            if not maybe:
                self.flying = False
                return
            try:
                self.link.land()
                self.notes.append(f"{self.drone}: landed: {why}")
            except Exception as e:
                self.notes.append(f"{self.drone}: landing FAILED ({why}): {e}")
            self._status()

    def resumed(self) -> Reply:
        """The hello after a reconnection (same as ``hello``: the server decides)."""
        return replace(self.hello())
