"""The only grpc importer: the server's listening port and the agent's connection.

One bidirectional streaming method, ``/dmarl.net.Mission/Fly``, registered as a generic
handler that passes raw bytes: the messages are protobuf (``dmarl.net.messages``) decoded
by dmarl itself, so a malformed one is answered with a ``refuse`` and recorded, never an
exception inside gRPC. A message over ``MAX_MESSAGE_BYTES`` is refused by gRPC itself
(RESOURCE_EXHAUSTED). The token travels in the call metadata (``authorization: Bearer
...``); a wrong one ends the call with UNAUTHENTICATED. With a certificate and key the port
is TLS; the agent then checks the server against ``--ca-cert``.

The agent reconnects with doubling back-off (``protocol.backoff_s``) until the server has
been out of reach for ``give_up_s``; meanwhile its watchdog lands the drone. A stream that
stays open but brings nothing (no command, no hold) counts the same once the watchdog has
landed the drone. A connection
attempt that has heard nothing from the server is cut at that time too: gRPC's own attempt
at an address that takes the TCP connection but never speaks HTTP/2 (or never accepts it,
or drops its packets) lasts some 20 s.

gRPC's own log lines (its C core writes them to stderr, e.g. ``add_port.cc ... Failed to add
port`` before dmarl's one line) are off unless ``GRPC_VERBOSITY`` is set: dmarl reports
each failure itself. ``GRPC_VERBOSITY=debug`` brings them back. Imports: grpc, dmarl.net.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import grpc

from dmarl.errors import ConfigError, LinkError
from dmarl.net.messages import (
    MAX_MESSAGE_BYTES,
    METHOD,
    SERVICE,
    Command,
    Malformed,
    Reply,
    decode_command,
    encode,
)
from dmarl.net.protocol import TOKEN_HEADER, AgentCore, backoff_s, bearer, check_address, connection_failure
from dmarl.net.remote import Hub

# read by gRPC when it makes its first server or channel (not at import); a user's own wins
os.environ.setdefault("GRPC_VERBOSITY", "NONE")

_OPTIONS: list[tuple[str, int | str]] = [
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ("grpc.enable_http_proxy", 0),  # never through a proxy: only the address given
    # the agent pings every 10 s (a dead server is noticed even without a reset); the server
    # allows it: gRPC's default (5 min) would answer the pings with GOAWAY too_many_pings
    ("grpc.keepalive_time_ms", 10_000),
    ("grpc.keepalive_timeout_ms", 5_000),
    # gRPC 1.86 waits this long for a ping's answer (its default, 60 s, not the keep-alive
    # time-out above): an agent whose server froze or whose network went (no reset) kept
    # its stream for 60 s, past its --give-up-s
    ("grpc.http2.ping_timeout_ms", 5_000),
    ("grpc.keepalive_permit_without_calls", 1),
    ("grpc.http2.max_pings_without_data", 0),
    ("grpc.http2.min_ping_interval_without_data_ms", 5_000),
    ("grpc.http2.min_time_between_pings_ms", 5_000),
    ("grpc.http2.max_ping_strikes", 0),
]
_SERVER_OPTIONS: list[tuple[str, int | str]] = [
    *_OPTIONS,
    # gRPC binds with SO_REUSEPORT by default: a second `dmarl serve` on a port another one
    # listens on was started too, and the kernel handed each agent to one of them at random
    ("grpc.so_reuseport", 0),
]


# ----------------------------------------------------------------------------- server


def _handler(hub: Hub) -> Callable[[Iterator[bytes], grpc.ServicerContext], Iterator[bytes]]:
    def fly(requests: Iterator[bytes], context: grpc.ServicerContext) -> Iterator[bytes]:
        metadata = {k: v for k, v in context.invocation_metadata() if isinstance(v, str)}
        conn = hub.open_stream(context.peer(), metadata.get(TOKEN_HEADER))
        if conn is None:
            context.abort(grpc.StatusCode.UNAUTHENTICATED, "wrong or missing token")
            return

        def read() -> None:
            try:
                for data in requests:
                    conn.receive(data)
                    if conn.closed.is_set():
                        break
            except Exception:
                pass  # the stream broke: the session notices below
            finally:
                conn.ended()

        context.add_callback(conn.ended)
        threading.Thread(target=read, name=f"dmarl read {context.peer()}", daemon=True).start()
        yield from conn.outgoing(hub.hello_timeout_s)

    return fly


@dataclass
class Served:
    server: Any
    port: int

    def stop(self, grace_s: float = 1.0) -> None:
        self.server.stop(grace_s).wait(grace_s + 1)


def _add_port(server: Any, listen: str, cert: bytes | None, key: bytes | None) -> int:
    """The port ``server`` listens on at ``listen``; 0 when gRPC could not add it."""
    try:
        if cert is not None and key is not None:
            return int(server.add_secure_port(listen, grpc.ssl_server_credentials([(key, cert)])))
        return int(server.add_insecure_port(listen))
    except RuntimeError:  # its message only says to set GRPC_VERBOSITY=debug to see why
        return 0


def serve(hub: Hub, listen: str, cert: bytes | None = None, key: bytes | None = None) -> Served:
    """Start listening on ``listen`` (HOST:PORT; port 0 picks one) for the hub's agents."""
    check_address(listen, "listen address", listening=True)
    n = len(hub.sessions)
    workers = 4 * n + 8
    handler = grpc.method_handlers_generic_handler(
        SERVICE, {"Fly": grpc.stream_stream_rpc_method_handler(_handler(hub))}
    )
    server = grpc.server(
        ThreadPoolExecutor(max_workers=workers, thread_name_prefix="dmarl serve"),
        handlers=[handler],
        options=_SERVER_OPTIONS,
        maximum_concurrent_rpcs=workers // 2,
    )
    port = _add_port(server, listen, cert, key)
    if port == 0 and cert is not None:  # the address takes a plain port: the TLS files are wrong
        probe = grpc.server(ThreadPoolExecutor(max_workers=1), options=_SERVER_OPTIONS)
        bound = _add_port(probe, listen, None, None)
        probe.stop(None)
        if bound:
            raise ConfigError(
                f"cannot listen on {listen} with TLS: gRPC refused the certificate and key "
                "(expected --tls-cert: a PEM certificate chain, --tls-key: its own PEM private key)"
            )
    if port == 0:
        raise ConfigError(
            f"cannot listen on {listen}: the port is in use or the address is not this machine's "
            "(choose another, or port 0 for any free port; GRPC_VERBOSITY=debug shows gRPC's reason)"
        )
    server.start()
    return Served(server, port)


# ----------------------------------------------------------------------------- agent


class AgentRefused(LinkError):
    """The server refused this agent (wrong token, another agent's drone, ...)."""


MIN_ATTEMPT_S = 1.0
"""The least time a connection attempt is given (the last one before giving up, or every
one with ``give_up_s`` 0), so that a server that answers at once is still reached."""


def _unanswered(seconds: float, answered_before: bool) -> str:
    """Why a connection attempt cut after ``seconds`` failed; ``answered_before``: the server
    had answered this agent on an earlier connection."""
    if answered_before:
        return (
            f"nothing answered the gRPC handshake there within {seconds:.1f} s: the server froze, "
            "or its host or the network to it went away"
        )
    return (
        f"nothing answered the gRPC handshake there within {seconds:.1f} s: is --server the port "
        "`dmarl serve` listens on (not another service's), and does no firewall drop the packets?"
    )


def run_agent(
    target: str,
    token: str,
    hello: Callable[[], Reply],
    on_welcome: Callable[[Command], AgentCore],
    *,
    ca_cert: bytes | None = None,
    server_name: str | None = None,
    give_up_s: float = 30.0,
    call_deadline_s: float = 6 * 3600.0,
    say: Callable[[str], None] = lambda s: None,
    stop: threading.Event | None = None,
    freeze: threading.Event | None = None,
) -> AgentCore | None:
    """Fly one drone for the server at ``target`` until the mission is done.

    ``hello()`` says who this agent is (before the welcome: its drone and link kind);
    ``on_welcome(cmd)`` builds the drone's AgentCore from the mission config the first time.
    Returns the core (its drone landed) when the server said done; raises AgentRefused when
    refused and LinkError when the server stayed out of reach for ``give_up_s`` (the watchdog
    landed the drone by then), a connection attempt that hung included (cut at that time, or
    after ``MIN_ATTEMPT_S``), or when it sent nothing for ``give_up_s`` on an open stream
    after the watchdog had landed the drone (a server alive, its mission loop stuck).
    ``stop`` (set from another thread) ends it like a kill would, without landing; ``freeze``
    (tests) makes it stop answering, its watchdog still running, as a hung agent would.
    Ctrl-C / SIGTERM: the drone is landed, then the exception goes on.
    """
    check_address(target, "server address")
    state: dict[str, AgentCore | None] = {"core": None}
    done = threading.Event()
    stop = stop if stop is not None else threading.Event()

    said = [0]  # how many of the core's notes were said
    saying = threading.Lock()

    def say_notes() -> None:
        core = state["core"]
        with saying:
            while core is not None and said[0] < len(core.notes):
                say(core.notes[said[0]])
                said[0] += 1

    attempt, last_contact = 0, time.monotonic()
    heard_at = [last_contact]  # when the server last said anything (the watchdog thread reads it)
    current: dict[str, Any] = {"call": None, "heard": False}  # the stream open now; heard on it
    silent = threading.Event()

    def watchdog() -> None:
        while not done.wait(0.05) and not stop.is_set():
            core = state["core"]
            if core is None:
                continue
            now = time.monotonic()
            core.check_watchdog(now)
            say_notes()
            # a server that still answers pings but sends nothing (its mission loop stuck)
            # kept the stream open for good: once the watchdog has landed the drone with
            # nothing heard since, the give-up time counts as for a server out of reach (a
            # stream that ended is the reconnection loop's: a server gone is out of reach)
            landed = core.watchdog_landed_at
            quiet = landed is not None and landed > heard_at[0] and now - heard_at[0] >= give_up_s
            quiet = quiet and current["heard"]
            if quiet and not silent.is_set():
                silent.set()
                call = current["call"]
                if call is not None:
                    call.cancel()

    threading.Thread(target=watchdog, name="dmarl watchdog", daemon=True).start()
    why = ""  # the last failure gRPC gave a reason for, in words
    metadata = ((TOKEN_HEADER, bearer(token)),)
    options = list(_OPTIONS)
    if server_name:
        options.append(("grpc.ssl_target_name_override", server_name))
    try:
        while not stop.is_set():
            if ca_cert is not None:
                channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(ca_cert), options=options)
            else:
                channel = grpc.insecure_channel(target, options=options)
            outbox: queue.Queue[bytes | None] = queue.Queue()
            core = state["core"]
            outbox.put(encode(core.hello() if core is not None else hello()))

            def requests(box: queue.Queue[bytes | None] = outbox) -> Iterator[bytes]:
                while True:
                    item = box.get()
                    if item is None:
                        return
                    yield item

            fly = channel.stream_stream(METHOD)
            began = time.monotonic()
            call = fly(requests(), metadata=metadata, timeout=call_deadline_s)
            current["call"] = call
            if silent.is_set():
                call.cancel()
            heard = False  # whether the server answered on this connection
            # until the server says something, the give-up time holds inside the attempt too:
            # gRPC's own connection attempt can outlast it by far (a port that never answers)
            cut = threading.Event()

            def cut_off(call: Any = call, cut: threading.Event = cut) -> None:
                cut.set()
                call.cancel()

            given_s = max(MIN_ATTEMPT_S, last_contact + give_up_s - began)
            timer = threading.Timer(given_s, cut_off)
            timer.daemon = True
            timer.start()
            try:
                for data in call:
                    timer.cancel()  # the server is there: the stream's own keep-alive takes over
                    if stop.is_set():
                        break
                    if freeze is not None and freeze.is_set():
                        continue
                    last_contact, attempt, why, heard = time.monotonic(), 0, "", True
                    heard_at[0], current["heard"] = last_contact, True
                    cmd = decode_command(data)
                    if isinstance(cmd, Malformed):
                        say(f"ignored a bad message from the server: {cmd.reason}")
                        continue
                    if cmd.op == "refuse":
                        raise AgentRefused(f"the server refused this agent: {cmd.message}")
                    if cmd.op == "welcome":
                        if state["core"] is None:
                            state["core"] = on_welcome(cmd)
                        held = state["core"].take_watchdog(cmd.watchdog_s)  # type: ignore[union-attr]
                        if held is not None:
                            say(held)
                        continue
                    core = state["core"]
                    if core is None:
                        continue
                    reply = core.handle(cmd, time.monotonic())
                    if reply is not None:
                        outbox.put(encode(reply))
                    if core.finished:
                        return core
            except grpc.RpcError as e:
                code = e.code() if hasattr(e, "code") else None
                if code in (grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED):
                    raise AgentRefused(f"the server refused this agent: {e.details()}") from None
                if code == grpc.StatusCode.RESOURCE_EXHAUSTED:
                    say(f"the server refused a message: {e.details()}")
                # a server that answered this agent before is no address or TLS problem now (a
                # reconnection to one that froze ended in a ping time-out that had heard nothing)
                answered = heard or state["core"] is not None
                details = str(e.details() or "")
                why = connection_failure(details, tls=ca_cert is not None, heard=answered) or why
                if cut.is_set() and not heard:
                    # the time it was given, not when the cut took effect (later on a loaded machine)
                    why = _unanswered(given_s, answered_before=state["core"] is not None)
            finally:
                current["heard"] = False
                timer.cancel()
                outbox.put(None)
                call.cancel()
                channel.close()
            if stop.is_set():
                return state["core"]
            away = time.monotonic() - last_contact
            if silent.is_set():
                raise LinkError(
                    f"the server at {target} has sent nothing for {away:.0f} s (no command, no hold: "
                    "its mission loop is stuck, or it counts this drone as lost) and the watchdog "
                    "landed the drone; see the server's output"
                )
            because = f" ({why})" if why else ""
            if away >= give_up_s:
                raise LinkError(f"the server at {target} has been out of reach for {away:.0f} s{because}")
            wait = min(backoff_s(attempt), give_up_s - away)  # the last attempt comes at the give-up time
            say(f"connection to {target} lost or refused{because}; retrying in {wait:.1f} s")
            if stop.wait(wait):
                return state["core"]
            attempt += 1
        return state["core"]
    finally:
        done.set()
        core = state["core"]
        if core is not None and not stop.is_set():
            core.land_now("the agent is stopping")
        say_notes()  # also those the watchdog had not said yet (a failed command just before the end)
