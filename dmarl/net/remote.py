"""The server's side of a split mission, free of any network library: the agents' streams
as ``Connection`` objects fed bytes by the transport (``dmarl.net.grpc_io``), one
``Session`` per drone, and ``RemoteLink``, a ``DroneLink`` over a session, so the mission
controller (``dmarl.mission.Mission``) flies remote drones exactly as it flies local ones
and writes the same recording.

Rules:

- identity: the first agent accepted for a drone binds it (its ``agent`` id); another id
  for that drone, or that id for another drone, is refused (and recorded);
- a command that gets no reply within ``reply_timeout_s`` (connect: ``connect_timeout_s``,
  the agent prepares its drone; take-off and landing: ``flight_timeout_s``), as when the
  agent died or stopped answering, makes the drone lost (``DroneLost``): the mission goes
  on with the others; the agent's own watchdog lands it (``dmarl.net.protocol``); an agent
  whose stream ended has ``reply_timeout_s`` to come back, whatever the command, and a loss
  for that is said as such (its stream ended with the command pending), not as the
  command's time-out; a command
  sent while an earlier one is still unanswered (the landing's status question, when the
  mission stopped while it waited for a move) is due no later than that earlier one, and
  once that one is answered, its own time-out counts from then (the agent runs commands in
  order: a status question sent during a take-off waits for the take-off to end);
- an agent that comes back (a new stream, same id) while its command waits: its drone still
  flying, the command is re-sent and the mission resumes (the agent answers a command it
  already ran from memory); its drone landed, the drone is lost;
- every connected agent gets a ``hold`` every ``watchdog_s / 4`` seconds while the mission
  loop makes progress or waits for a reply within its deadline, so a drone waiting for its
  turn is not landed by its watchdog, and a hung server's drones are (the holds stop once
  the loop has made no call for ``watchdog_s`` past its deadline);
- refusals, bad messages, losses and reconnections are Fault events in the recording
  (``NetSink``). Imports: numpy, dmarl.
"""

from __future__ import annotations

import contextlib
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from dmarl.config import MissionConfig, to_dict
from dmarl.core import grid as gridlib
from dmarl.core.grid import Cell
from dmarl.drones.link import LinkStatus, Picture
from dmarl.env import MissionEnv
from dmarl.errors import DroneLost, LinkError, SafetyViolation
from dmarl.log import events as ev
from dmarl.net.messages import Command, Malformed, Reply, decode_reply, encode, picture_of


@dataclass
class NetFault:
    drone: str
    kind: str
    message: str


class NetSink:
    """The recorder's sink on the server: the mission's events, plus the network's faults
    (queued from any thread, written at the next step after the MissionStart, before the
    step's events; none after the MissionEnd)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self._pending: list[ev.Event] = []
        self._faults: list[NetFault] = []
        self._lock = threading.Lock()
        self._started = False
        self._ended = False
        self.unwritten: list[NetFault] = []
        """Faults that came after the MissionEnd (reported by ``dmarl serve``)."""

    def fault(self, f: NetFault) -> None:
        with self._lock:
            if self._ended:
                self.unwritten.append(f)
            else:
                self._faults.append(f)

    def write(self, event: ev.Event) -> None:
        self._pending.append(event)

    def flush_step(self) -> None:
        with self._lock:
            faults, events = [], self._pending
            self._pending = []
            if self._started and events:
                faults, self._faults = self._faults, []
            t = events[0].t_ns if events else 0
            for f in faults:
                self.inner.write(ev.Fault(t_ns=t, drone=f.drone, kind=f.kind, message=f.message))
            for e in events:
                self.inner.write(e)
                if isinstance(e, ev.MissionStart):
                    self._started = True
                if isinstance(e, ev.MissionEnd):
                    self._ended = True
                    self.unwritten.extend(self._faults)
                    self._faults = []
            self.inner.flush_step()


class Connection:
    """One agent's stream, as the transport sees it: bytes in, bytes out."""

    def __init__(self, hub: Hub, peer: str) -> None:
        self.hub, self.peer = hub, peer
        self.outbox: queue.Queue[bytes | None] = queue.Queue()
        self.session: Session | None = None
        self.closed = threading.Event()
        self.hello_seen = threading.Event()

    def send(self, cmd: Command) -> None:
        if not self.closed.is_set():
            self.outbox.put(encode(replace(cmd, t_ns=time.time_ns())))

    def close(self, why: Command | None = None) -> None:
        if why is not None:
            self.send(why)
        self.closed.set()
        self.hello_seen.set()  # nothing more to wait for
        self.outbox.put(None)

    def receive(self, data: bytes) -> None:
        """A message from the agent (the transport's reader thread)."""
        msg = decode_reply(data)
        if isinstance(msg, Malformed):
            who = self.session.drone if self.session is not None else ""
            self.hub.fault(who, "protocol", f"bad message from {self.peer}: {msg.reason}; stream closed")
            self.close(Command(op="refuse", message=f"bad message: {msg.reason}"))
            return
        if msg.op == "hello":
            self.hello_seen.set()
            self.hub.attach(self, msg)
        elif self.session is None:
            self.hub.fault("", "protocol", f"{self.peer}: a {msg.op} before its hello; stream closed")
            self.close(Command(op="refuse", message="send a hello first"))
        else:
            self.session.on_reply(self, msg)

    def ended(self) -> None:
        """The agent's side of the stream ended (it closed, died, or the network broke)."""
        self.closed.set()
        self.hello_seen.set()
        self.outbox.put(None)
        if self.session is not None:
            self.session.detach(self)

    def outgoing(self, hello_timeout_s: float) -> Iterator[bytes]:
        """What to send the agent, until the stream closes; no hello in time closes it."""
        if not self.hello_seen.wait(hello_timeout_s) and not self.closed.is_set():
            self.hub.fault(
                "", "protocol", f"{self.peer}: no hello within {hello_timeout_s:g} s; stream closed"
            )
            self.close(Command(op="refuse", message=f"no hello within {hello_timeout_s:g} s"))
        while True:
            item = self.outbox.get()
            if item is None:
                while not self.outbox.empty():  # a last refuse sent just before closing
                    last = self.outbox.get_nowait()
                    if last is not None:
                        yield last
                return
            yield item


@dataclass
class Session:
    """One drone's side of the server: its agent's stream (when connected) and the command
    in flight."""

    drone: str
    kind: str
    hub: Hub
    agent: str = ""
    """The agent id bound to this drone ('' until the first hello is accepted)."""
    peer: str = ""
    conn: Connection | None = None
    hello: Reply | None = None
    lost: str = ""
    """Why the drone is lost ('' while it is not)."""
    airborne: bool = False
    """Whether the server has taken this drone off (and not landed it)."""
    replies: dict[int, Reply] = field(default_factory=dict)
    arrived: dict[int, float] = field(default_factory=dict)
    """When each reply came (perf_counter), for the decision latency."""
    pending: Command | None = None
    owed: tuple[Command, float, float] | None = None
    """The oldest command sent that its agent has not answered yet, when its reply is due
    and its time-out (``send``): a command sent after it (the landing's status, when the
    mission stopped while it waited) gets no fresh time-out while it is owed."""
    answered_at: float = 0.0
    """When the agent last answered its owed command (monotonic): a command sent behind it
    has its own time-out from then on (the agent runs commands one at a time, in order)."""
    away_since: float | None = None
    """When its stream ended (None while connected)."""
    cond: threading.Condition = field(default_factory=threading.Condition)
    joined: threading.Event = field(default_factory=threading.Event)

    def attach(self, conn: Connection, hello: Reply) -> None:
        with self.cond:
            old, self.conn, self.hello, self.peer = self.conn, conn, hello, conn.peer
            self.away_since = None
            conn.session = self
            resumed = self.agent != ""
            self.agent = hello.agent
            if old is not None and old is not conn:
                old.close()
            conn.send(
                Command(
                    op="welcome",
                    config_json=self.hub.config_json,
                    watchdog_s=self.hub.watchdog_s,
                )
            )
            if resumed:
                if self.airborne and not hello.flying and not self.lost:
                    self.lost = (
                        f"{self.drone}: agent {hello.agent} came back with its drone landed: drone lost"
                    )
                    self.hub.fault(self.drone, "reconnect", self.lost)
                elif self.lost:
                    self.hub.fault(
                        self.drone, "reconnect", f"agent {hello.agent} came back after its drone was lost"
                    )
                    conn.send(Command(op="done"))
                else:
                    self.hub.fault(
                        self.drone,
                        "reconnect",
                        f"agent {hello.agent} ({conn.peer}) came back, drone "
                        f"{'still flying' if hello.flying else 'on the ground'}: resumed",
                    )
                    if self.pending is not None:
                        conn.send(self.pending)
            self.joined.set()
            self.cond.notify_all()

    def detach(self, conn: Connection) -> None:
        with self.cond:
            if self.conn is conn:
                self.conn = None
                self.away_since = time.monotonic()
            self.cond.notify_all()

    def on_reply(self, conn: Connection, reply: Reply) -> None:
        with self.cond:
            if conn is not self.conn:
                return
            self.replies[reply.seq] = reply
            self.arrived[reply.seq] = time.perf_counter()
            if self.owed is not None and reply.seq >= self.owed[0].seq:
                self.owed = None  # the agent answers again (in order)
                self.answered_at = time.monotonic()
            self.cond.notify_all()

    def call(self, cmd: Command, timeout_s: float) -> Reply:
        """Send ``cmd`` and wait for its reply (re-sent on a reconnection); DroneLost when
        none comes within ``timeout_s`` or the drone is lost meanwhile."""
        return self.wait(self.send(cmd, timeout_s))

    def send(self, cmd: Command, timeout_s: float) -> tuple[Command, float, float]:
        """Send ``cmd`` (the one command in flight); what ``wait`` needs."""
        with self.cond:
            if self.lost:
                raise DroneLost(self.lost)
            self.pending = cmd
            sent = cmd, time.monotonic() + timeout_s, timeout_s
            if self.owed is None:
                self.owed = sent
            if self.conn is not None:
                self.conn.send(cmd)
            return sent

    def wait(self, sent: tuple[Command, float, float]) -> Reply:
        """The reply to a command ``send`` sent (see ``call``)."""
        cmd, deadline, timeout_s = sent
        with self.cond:
            behind = self.owed is not None and self.owed[0].seq < cmd.seq
            while cmd.seq not in self.replies:
                now = time.monotonic()
                if behind and (self.owed is None or self.owed[0].seq >= cmd.seq):
                    # the earlier command was answered: this one's time-out runs from then, as
                    # the agent only then turns to it (a status question sent while its drone
                    # still took off was called lost 5 s later, the take-off not yet done)
                    behind = False
                    deadline = max(deadline, self.answered_at + timeout_s)
                back_by = None
                if self.conn is None:  # gone: it has reply_timeout_s to come back, whatever the command
                    self.away_since = self.away_since if self.away_since is not None else now
                    back_by = self.away_since + self.hub.reply_timeout_s
                    deadline = min(deadline, back_by)
                due, late, late_s = deadline, cmd, timeout_s
                owed = self.owed
                if behind and owed is not None:
                    # the agent answers the earlier command first: until then, that one's
                    # time-out holds (a hung agent is lost when it ends, not a fresh one later),
                    # or, its stream gone, the time it has to come back (this one's own time-out
                    # runs only once the earlier one is answered)
                    late, due, late_s = owed
                    if back_by is not None:
                        due = min(due, back_by)
                left = due - now
                if self.lost:
                    self.pending = None
                    raise DroneLost(self.lost)
                if left <= 0:
                    self.pending = None
                    if back_by is not None and due == back_by:  # said as such, not as a time-out
                        queued = f", {cmd.op} queued behind it," if late is not cmd else ""
                        why = (
                            f"its stream ended with {late.op} pending{queued} and it did not come "
                            f"back within {self.hub.reply_timeout_s:g} s"
                        )
                    else:
                        why = f"{late.op} got no reply within {late_s:g} s"
                    self.lost = (
                        f"{self.drone}: agent {self.agent or '?'} stopped answering ({why}); its agent's "
                        "watchdog lands the drone"
                    )
                    self.hub.fault(self.drone, "link_lost", self.lost, record=False)  # the mission records it
                    raise DroneLost(self.lost)
                self.cond.wait(left)
            self.pending = None
            return self.replies.pop(cmd.seq)


class Hub:
    """Every drone's session, the token, and the keep-alive of the connected agents."""

    def __init__(
        self,
        cfg: MissionConfig,
        token: str,
        watchdog_s: float = 10.0,
        reply_timeout_s: float = 5.0,
        hello_timeout_s: float = 10.0,
        connect_timeout_s: float = 180.0,
        flight_timeout_s: float = 60.0,
        decode_jpeg: Callable[[bytes], Any] | None = None,
    ) -> None:
        import json

        if not 0 < reply_timeout_s < watchdog_s:
            from dmarl.errors import ConfigError

            raise ConfigError(
                f"the reply time-out ({reply_timeout_s:g} s) must be positive and shorter than the "
                f"agents' watchdog ({watchdog_s:g} s): a drone waiting for a lost one would be landed"
            )
        self.cfg = cfg
        self.token = token
        self.watchdog_s, self.reply_timeout_s, self.hello_timeout_s = (
            watchdog_s,
            reply_timeout_s,
            hello_timeout_s,
        )
        self.config_json = json.dumps(to_dict(cfg), sort_keys=True)
        self.sessions = {d.name: Session(d.name, d.link, self) for d in cfg.drones}
        self.sink: NetSink | None = None
        self._early: list[NetFault] = []
        self.faults: list[NetFault] = []
        """Every fault, also those written to the recording."""
        self._lock = threading.Lock()
        self.connect_timeout_s = connect_timeout_s
        self.flight_timeout_s = flight_timeout_s
        self.progress_at = time.monotonic()
        self._waiting: dict[tuple[str, int], float] = {}
        """(drone, seq) -> when its reply is due, of each command sent and not yet answered."""
        self._progress = threading.Lock()  # drones' commands are sent from several threads (landings)
        self.decision_s: list[float] = []
        """Seconds from each picture's arrival to the next move sent to that drone."""
        self.decode_jpeg = decode_jpeg
        self._stop = threading.Event()
        self._keepalive = threading.Thread(target=self._hold_loop, name="dmarl hold", daemon=True)
        self._keepalive.start()

    def sent_command(self, key: tuple[str, int], wait_s: float) -> None:
        """The mission loop sent a command (``key``: its drone and seq) whose reply is due
        within ``wait_s``: it is not stuck while it waits for it (one lock: the drones land at
        once, each link in its own thread)."""
        with self._progress:
            self.progress_at = time.monotonic()
            self._waiting[key] = self.progress_at + wait_s

    def done_waiting(self, key: tuple[str, int]) -> None:
        """The command ``key`` was answered, or its drone lost: the loop waits for it no more."""
        with self._progress:
            self.progress_at = time.monotonic()
            self._waiting.pop(key, None)

    @property
    def busy_until(self) -> float:
        """Until when the mission loop waits for a reply within its deadline (not stuck): the
        latest deadline of the commands not yet answered. Once answered, a command holds off
        the stuck loop's verdict no more (a take-off's 60 s held the drones up for 60 s of a
        loop stuck right after it, not the watchdog's 10 s)."""
        with self._progress:
            return max(self._waiting.values(), default=-math.inf)

    # -- faults

    def fault(self, drone: str, kind: str, message: str, record: bool = True) -> None:
        f = NetFault(drone, kind, message)
        with self._lock:
            self.faults.append(f)
            if not record:
                return
            if self.sink is None:
                self._early.append(f)
                return
        self.sink.fault(f)

    def record_to(self, sink: NetSink) -> None:
        with self._lock:
            self.sink = sink
            early, self._early = self._early, []
        for f in early:
            sink.fault(f)

    # -- streams

    def open_stream(self, peer: str, authorization: str | None) -> Connection | None:
        """A new stream; None (and a Fault) when its token is wrong."""
        from dmarl.net.protocol import token_ok

        if not token_ok(authorization, self.token):
            self.fault("", "auth", f"refused {peer}: {'wrong' if authorization else 'no'} token")
            return None
        return Connection(self, peer)

    def attach(self, conn: Connection, hello: Reply) -> None:
        from dmarl.net.messages import PROTOCOL_VERSION

        def refuse(why: str) -> None:
            self.fault(hello.drone if hello.drone in self.sessions else "", "refused", f"{conn.peer}: {why}")
            conn.close(Command(op="refuse", message=why))

        if hello.protocol != PROTOCOL_VERSION:
            return refuse(f"protocol {hello.protocol}, this server speaks {PROTOCOL_VERSION}")
        session = self.sessions.get(hello.drone)
        if session is None:
            return refuse(f"no drone {hello.drone!r} in this mission (drones: {', '.join(self.sessions)})")
        if not hello.agent:
            return refuse("the hello names no agent")
        if session.agent and hello.agent != session.agent:
            return refuse(f"{hello.drone} is flown by agent {session.agent}, not {hello.agent}")
        other = next((s for s in self.sessions.values() if s.agent == hello.agent and s is not session), None)
        if other is not None:
            return refuse(f"agent {hello.agent} flies {other.drone}; one agent flies one drone")
        if hello.kind and hello.kind != session.kind:  # '' = the config's link
            return refuse(
                f"{hello.drone} has link {session.kind!r} in the mission config, "
                f"the agent flies {hello.kind!r}"
            )
        session.attach(conn, hello)

    def wait_for_agents(self, timeout_s: float, should_stop: Callable[[], bool] = lambda: False) -> list[str]:
        """Wait until every drone's agent said hello; the drones still missing."""
        deadline = time.monotonic() + timeout_s
        for s in self.sessions.values():
            while not s.joined.wait(0.1):
                if time.monotonic() > deadline or should_stop():
                    return [d for d, x in self.sessions.items() if not x.joined.is_set()]
        return []

    def agents(self) -> dict[str, dict[str, str]]:
        """Which agent flies which drone (for the recording's metadata)."""
        return {d: {"agent": s.agent, "peer": s.peer, "link": s.kind} for d, s in self.sessions.items()}

    def link(self, drone: str) -> RemoteLink:
        d = next(x for x in self.cfg.drones if x.name == drone)
        return RemoteLink(self, self.sessions[drone], d.face, max(1, self.cfg.scene.jitter_variants))

    def bind(self, env: Any) -> None:
        """Let the remote links of ``env`` draw from its generator (one round trip a step)."""
        for link in env.links.values():
            if isinstance(link, RemoteLink):
                link.rng_of = lambda env=env: env.rng

    def finish(self) -> None:
        """The mission is over: tell every agent (they land and exit), stop the holds."""
        self._stop.set()
        for s in self.sessions.values():
            with s.cond:
                if s.conn is not None:
                    s.conn.send(Command(op="done"))
                    s.conn.close()

    def _hold_loop(self) -> None:
        while not self._stop.wait(self.watchdog_s / 4):
            now = time.monotonic()
            if now - self.progress_at > self.watchdog_s and now > self.busy_until:
                continue  # the mission loop is stuck: let the watchdogs land the drones
            for s in self.sessions.values():
                conn = s.conn
                if conn is not None and not s.lost:
                    conn.send(Command(op="hold"))


class RemoteLink:
    """A ``DroneLink`` whose drone is flown by a remote agent (the safety layer runs there)."""

    remote = True
    """Each call waits for the agent's reply, also for a simulated drone (``kind`` 'sim'):
    ``land_all`` lands these drones at once, each in its own thread, never one after the
    other."""

    def __init__(self, hub: Hub, session: Session, face: str, variants: int) -> None:
        self.hub, self.session = hub, session
        self.name, self.face, self.kind = session.drone, face, session.kind
        self.variants = variants
        self._seq = 0
        self._lock = threading.Lock()
        self._visits: dict[Cell, int] = {}
        self._cell: Cell = (0, 0)
        self._picture_at: float | None = None
        self._taken: Reply | None = None
        self._dispatched: tuple[int, tuple[Command, float, float]] | None = None
        self.rng_of: Callable[[], np.random.Generator] | None = None
        """The mission's generator of jitter draws (``Hub.bind``); None: two round trips a step."""
        self._last = LinkStatus(False, False, float("nan"), (0, 0))
        self._loss_told = False
        """Whether a DroneLost of this drone reached the mission (which records the loss)."""

    def _call(self, op: str, **kw: Any) -> Reply:
        return self._wait(self._send(op, **kw))

    def _send(self, op: str, **kw: Any) -> tuple[Command, float, float]:
        hub = self.hub
        with self._lock:
            timeout = {
                "connect": hub.connect_timeout_s,
                "takeoff": hub.flight_timeout_s,
                "land": hub.flight_timeout_s,
            }
            wait_s = timeout.get(op, hub.reply_timeout_s)
            self._seq += 1
            hub.sent_command((self.name, self._seq), wait_s)
            cmd = Command(seq=self._seq, op=op, **kw)
            if op == "move" and self._picture_at is not None:
                hub.decision_s.append(time.perf_counter() - self._picture_at)
                self._picture_at = None
            try:
                return self.session.send(cmd, wait_s)
            except DroneLost:  # lost before it was sent (e.g. its agent came back with it landed)
                hub.done_waiting((self.name, self._seq))
                self._loss_told = self._loss_told or op not in ("status", "land")
                raise

    def _wait(self, sent: tuple[Command, float, float]) -> Reply:
        hub = self.hub
        with self._lock:
            try:
                reply = self.session.wait(sent)
            except DroneLost:
                # the mission records a loss in flight; one found by land_all's status is not
                self._loss_told = self._loss_told or sent[0].op not in ("status", "land")
                raise
            finally:
                hub.done_waiting((self.name, sent[0].seq))
            arrived = self.session.arrived.pop(sent[0].seq, None)
            if reply.has_picture:
                self._picture_at = arrived if arrived is not None else time.perf_counter()
            self._last = reply.status()
            if reply.op == "error":
                err = SafetyViolation if reply.error_kind == "safety" else LinkError
                message = (
                    reply.error if reply.error.startswith(f"{self.name}:") else f"{self.name}: {reply.error}"
                )
                raise err(message)
            return reply

    def connect(self) -> None:
        self._call("connect")

    def takeoff(self, start: Cell) -> None:
        self._call("takeoff", cell=start)
        self.session.airborne = True
        self._cell, self._visits = start, {}

    def dispatch(self, action: int) -> None:
        """Send the move now, its reply awaited by ``move(action)`` (``RemoteMissionEnv``
        sends every drone's move of a step at once)."""
        self._dispatched = (int(action), self._send_move(int(action)))

    def _send_move(self, action: int) -> tuple[Command, float, float]:
        rng = self.rng_of() if self.rng_of is not None else None
        if rng is None:
            return self._send("move", action=action)
        variant = self._draw(gridlib.move(self._cell, action), rng)
        return self._send("move", action=action, variant=variant, then_capture=True)

    def move(self, action: int) -> Cell:
        """One round trip: the move, and the picture at the new cell with its reply (the
        environment takes one after every move it sends), when the mission's generator is
        known (``rng_of``): the jitter variant is drawn here, as ``capture`` would."""
        dispatched, self._dispatched = self._dispatched, None
        if dispatched is not None and dispatched[0] == int(action):
            sent = dispatched[1]
        else:
            if dispatched is not None:
                self._wait(dispatched[1])  # pragma: no cover (the env moves as dispatched)
            sent = self._send_move(int(action))
        reply = self._wait(sent)
        if reply.has_picture:
            self._taken = reply
        self._cell = reply.cell
        return reply.cell

    def capture(self, rng: np.random.Generator) -> Picture:
        reply, self._taken = self._taken, None
        if reply is None:
            reply = self._call("capture", variant=self._draw(self._cell, rng))
        if not reply.has_picture:
            raise LinkError(f"{self.name}: the agent answered a capture without a picture")
        return picture_of(reply, self._image(reply))

    def _draw(self, cell: Cell, rng: np.random.Generator) -> int:
        """The jitter variant the simulated link draws in the one-process mission (-1: none)."""
        if self.kind != "sim":
            return -1
        seen = self._visits.get(cell, 0)
        self._visits[cell] = seen + 1
        return 0 if seen == 0 or self.variants == 1 else int(rng.integers(1, self.variants))

    def _image(self, reply: Reply) -> Any:
        """The picture's pixels: with its features given (a simulated drone) only its shape is
        used, so nothing is decoded; else its JPEG decoded (the features come from it)."""
        if reply.has_features and reply.width > 0 and reply.height > 0:
            return np.broadcast_to(np.zeros((1, 1, 3), np.uint8), (reply.height, reply.width, 3))
        if self.hub.decode_jpeg is None:
            raise LinkError(f"{self.name}: no JPEG decoder on the server")
        try:
            return self.hub.decode_jpeg(reply.jpeg)
        except Exception as e:
            raise LinkError(f"{self.name}: the agent's picture is not a JPEG: {e}") from None

    def land(self) -> None:
        if self.session.lost:
            if self.session.airborne and not self._loss_told:  # lost while being landed (Ctrl-C)
                raise DroneLost(f"{self.session.lost}; the server could not land it")
            return  # out of reach: its agent's watchdog lands it (the mission recorded the loss)
        self._call("land")
        self.session.airborne = False

    def status(self) -> LinkStatus:
        if self.session.lost:
            return LinkStatus(False, False, self._last.battery_pct, self._last.cell)
        if self.session.conn is None:
            return LinkStatus(False, self._last.flying, self._last.battery_pct, self._last.cell)
        return self._call("status").status()

    def close(self) -> None:
        pass


class RemoteMissionEnv(MissionEnv):
    """The mission environment over remote links: every drone's move of a step is sent at
    once (they fly at the same time), then the step is taken as ``MissionEnv`` takes it, in
    drone order (the novelty check, the rewards and the recording are the same); each
    picture comes with its move's reply, its jitter variant drawn from this environment's
    generator in the order the one-process mission draws it."""

    def __init__(self, cfg: MissionConfig, hub: Hub) -> None:
        super().__init__(cfg, links=[hub.link(d) for d in cfg.agents])
        hub.bind(self)

    def step(self, actions: dict[str, int]) -> Any:
        for agent in self.agents:
            link = self.links[agent]
            action = int(actions[agent])
            legal = gridlib.legal_mask(self.cells[agent], self.rows, self.cols, self.blocked[agent])
            if isinstance(link, RemoteLink) and legal[action] and not link.session.lost:
                with contextlib.suppress(DroneLost):  # the step finds it lost
                    link.dispatch(action)
        return super().step(actions)
