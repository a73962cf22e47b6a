"""A split mission (`dmarl serve` + one `dmarl agent` per drone) on loopback: the same
recording as `dmarl fly`, a lost agent leaves its drone to its watchdog while the mission
goes on, a killed server leaves a recoverable recording and landed drones, and a wrong
token, garbage bytes or a malformed or oversized message never stop the server.

Every socket is on 127.0.0.1; every server and agent stops by itself (bounded waits)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

from dmarl.commands.serve import _agent_link
from dmarl.config import MissionConfig, SafetyLimits, from_dict, load_safety, preset
from dmarl.core import grid as gridlib
from dmarl.drones.safety import SafeLink
from dmarl.drones.sim import SimLink
from dmarl.errors import ConfigError, DroneLost, LinkError, SafetyViolation
from dmarl.features import cv
from dmarl.learning.policies import load_policy
from dmarl.log import events as ev
from dmarl.log.mcap_io import RecordingWriter, open_recording, recover
from dmarl.mission import Mission, recording_metadata
from dmarl.net import grpc_io
from dmarl.net.messages import METHOD, Command, Malformed, Reply, decode_command, decode_reply, encode
from dmarl.net.protocol import AgentCore, backoff_s, bearer, check_address, connection_failure, token_ok
from dmarl.net.remote import Connection, Hub, NetSink, RemoteLink, RemoteMissionEnv
from dmarl.replay.doctor import diagnose
from dmarl.replay.replayer import replay

TOKEN = "test-token-0123456789abcdef"
LOOPBACK = "127.0.0.1"


@pytest.fixture(autouse=True)
def default_sigterm() -> Iterator[None]:
    before = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


def _verified(path: Path) -> list[ev.Event]:
    report = diagnose(path)
    assert report.ok, report.problems
    res = replay(open_recording(path), verify=True)
    assert res.verify is not None
    assert res.verify.ok, res.verify.first
    return list(open_recording(path).events())


def _fly_here(path: Path, cfg: MissionConfig, policy: str) -> list[ev.Event]:
    pol = load_policy(policy, cfg, seed=cfg.seed)
    with RecordingWriter(path, recording_metadata(cfg, pol), fsync=False) as writer:
        mission = Mission(cfg, pol, sink=writer)
        try:
            mission.run(1)
        finally:
            mission.env.close()
    return list(open_recording(path).events())


def _same(a: list[ev.Event], b: list[ev.Event]) -> bool:
    def plain(events: list[ev.Event]) -> list[Any]:
        return [ev.event_to_dict(e) for e in events if not isinstance(e, ev.Fault)]

    return plain(a) == plain(b)


# ----------------------------------------------------------------------------- pure parts


def test_messages_round_trip_and_garbage_is_malformed() -> None:
    kps = np.arange(20, dtype=np.float32).reshape(5, 4)
    desc = np.arange(160, dtype=np.uint8).reshape(5, 32)
    r = Reply(seq=7, op="ok", cell=(1, 2), has_features=True, keypoints=kps, descriptors=desc, jpeg=b"\xff")
    back = decode_reply(encode(r))
    assert isinstance(back, Reply) and back.seq == 7 and back.cell == (1, 2)
    assert np.array_equal(back.keypoints, kps) and np.array_equal(back.descriptors, desc)
    cmd = decode_command(encode(Command(seq=3, op="move", action=2)))
    assert isinstance(cmd, Command) and (cmd.op, cmd.action) == ("move", 2)
    for junk in (b"\xff\xff\xff", b"\x0a\xff", os.urandom(64), encode(Command(op="move"))[:1] + b"\x80"):
        assert isinstance(decode_reply(junk), Malformed | Reply)
        assert isinstance(decode_command(b"\x1a\x05move!"), Malformed)  # op not one of the commands


def test_token_is_checked_and_back_off_doubles_to_a_cap() -> None:
    assert token_ok(bearer(TOKEN), TOKEN)
    assert not token_ok(bearer(TOKEN + "x"), TOKEN)
    assert not token_ok(None, TOKEN)
    assert not token_ok(bearer(""), "")
    waits = [backoff_s(i) for i in range(10)]
    assert waits[:3] == [0.2, 0.4, 0.8] and max(waits) == 5.0 and waits == sorted(waits)


def test_an_agent_id_is_bound_to_one_drone(tiny: MissionConfig) -> None:
    hub = Hub(tiny, TOKEN, watchdog_s=4, reply_timeout_s=2)
    assert hub.open_stream("p0", "Bearer wrong-token") is None
    assert hub.faults[-1].kind == "auth"

    def hello(conn: Connection, drone: str, agent: str, kind: str = "sim") -> list[Command]:
        hub.attach(conn, Reply(op="hello", drone=drone, agent=agent, kind=kind))
        out = []
        while not conn.outbox.empty():
            item = conn.outbox.get_nowait()
            if item is not None:
                got = decode_command(item)
                assert isinstance(got, Command)
                out.append(got)
        return out

    a = hub.open_stream("p1", bearer(TOKEN))
    assert a is not None and [c.op for c in hello(a, "drone_0", "agent-a")] == ["welcome"]
    for drone, agent, kind in [
        ("drone_0", "agent-b", "sim"),  # another agent for a bound drone
        ("drone_1", "agent-a", "sim"),  # a bound agent for another drone
        ("drone_9", "agent-c", "sim"),  # no such drone
        ("drone_1", "agent-d", "bebop"),  # not the config's link
    ]:
        conn = hub.open_stream("p2", bearer(TOKEN))
        assert conn is not None
        assert [c.op for c in hello(conn, drone, agent, kind)] == ["refuse"]
        assert conn.closed.is_set() and hub.faults[-1].kind == "refused"
    hub.finish()


class Counting:
    """A simulated drone that counts every move it receives that would leave the grid."""

    kind = "sim"

    def __init__(self, rows: int, cols: int) -> None:
        self.name, self.face = "drone_0", "+x"
        self.rows, self.cols = rows, cols
        self.cell: tuple[int, int] = (0, 0)
        self.flying = False
        self.sent = self.outside = 0

    def connect(self) -> None:
        pass

    def takeoff(self, start: tuple[int, int]) -> None:
        self.cell, self.flying = start, True

    def move(self, action: int) -> tuple[int, int]:
        self.sent += 1
        nxt = gridlib.move(self.cell, action)
        if not gridlib.inside(nxt, self.rows, self.cols):
            self.outside += 1
        self.cell = nxt
        return nxt

    def capture(self, rng: Any) -> Any:
        raise AssertionError("not used")

    def land(self) -> None:
        self.flying = False

    def status(self) -> Any:
        from dmarl.drones.link import LinkStatus

        return LinkStatus(True, self.flying, 100.0, self.cell)

    def close(self) -> None:
        pass


def test_a_policy_that_always_leaves_the_grid_sends_no_out_of_grid_command(tiny: MissionConfig) -> None:
    """100,000 moves off the grid through the agent's supervisor (its safety layer), and
    2,000 more through the agent's whole command path (message in, reply out)."""
    drone = Counting(tiny.grid.rows, tiny.grid.cols)
    safe = SafeLink(drone, tiny.grid)  # type: ignore[arg-type]
    safe.takeoff((0, 0))
    rng = np.random.default_rng(0)

    def leaving() -> int:
        cell = drone.cell
        out = [a for a in range(4) if not gridlib.inside(gridlib.move(cell, a), drone.rows, drone.cols)]
        return int(rng.choice(out))

    refused = 0
    for _ in range(100_000):
        try:
            safe.move(leaving())
        except SafetyViolation:
            refused += 1
    assert (drone.outside, drone.sent, refused) == (0, 0, 100_000)
    core = AgentCore(safe, "drone_0", "agent")
    for i in range(2_000):
        data = encode(Command(seq=i + 1, op="move", action=leaving()))
        cmd = decode_command(data)
        assert isinstance(cmd, Command)
        reply = core.handle(cmd, 0.0)
        assert reply is not None and reply.op == "error" and reply.error_kind == "safety"
    assert (drone.outside, drone.sent) == (0, 0)
    assert drone.flying and safe.grounded is None  # a refused move is no failure of the drone


# ----------------------------------------------------------------------------- in-process missions


class Split:
    """A server (in this process) and one agent thread per drone, on loopback."""

    def __init__(
        self,
        cfg: MissionConfig,
        *,
        watchdog_s: float = 6.0,
        reply_timeout_s: float = 3.0,
        cert: bytes | None = None,
        key: bytes | None = None,
        ca: bytes | None = None,
    ) -> None:
        self.cfg = cfg
        self.hub = Hub(cfg, TOKEN, watchdog_s, reply_timeout_s, decode_jpeg=cv.decode_jpeg)
        self.served = grpc_io.serve(self.hub, f"{LOOPBACK}:0", cert, key)
        self.cores: dict[str, AgentCore] = {}
        self.freeze = {d: threading.Event() for d in cfg.agents}
        self.errors: dict[str, BaseException] = {}
        self.threads = [threading.Thread(target=self._agent, args=(d, ca), daemon=True) for d in cfg.agents]
        for t in self.threads:
            t.start()

    def _agent(self, drone: str, ca: bytes | None) -> None:
        def hello() -> Reply:
            return Reply(op="hello", drone=drone, agent=f"test/{drone}", kind="sim")

        def welcome(cmd: Command) -> AgentCore:
            cfg = from_dict(json.loads(cmd.config_json))
            core = AgentCore(_agent_link(cfg, drone, None), drone, f"test/{drone}")
            self.cores[drone] = core
            return core

        try:
            grpc_io.run_agent(
                f"localhost:{self.served.port}" if ca else f"{LOOPBACK}:{self.served.port}",
                TOKEN,
                hello,
                welcome,
                ca_cert=ca,
                server_name="localhost" if ca else None,
                give_up_s=2.0,
                freeze=self.freeze[drone],
            )
        except BaseException as e:
            self.errors[drone] = e

    def fly(self, path: Path, policy: Any, episodes: int = 1) -> Mission:
        assert self.hub.wait_for_agents(60) == []
        env = RemoteMissionEnv(self.cfg, self.hub)
        meta = {**recording_metadata(self.cfg, policy), "net_agents": json.dumps(self.hub.agents())}
        with RecordingWriter(path, meta, fsync=False) as writer:
            sink = NetSink(writer)
            self.hub.record_to(sink)
            mission = Mission(self.cfg, policy, sink=sink, env=env)
            mission.run(episodes)
        return mission

    def close(self) -> None:
        self.hub.finish()
        self.served.stop(0.5)
        for t in self.threads:
            t.join(10)


class FreezeAt:
    """Wraps a policy: at its ``at``-th action, ``then()`` runs."""

    def __init__(self, policy: Any, at: int, then: Callable[[], None]) -> None:
        self.policy, self.at, self.then, self.calls = policy, at, then, 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.policy, name)

    def act(self, agent: str, obs: Any, legal: Any, rng: Any) -> Any:
        self.calls += 1
        if self.calls == self.at:
            self.then()
        return self.policy.act(agent, obs, legal, rng)


@pytest.mark.slow
def test_a_hung_agent_lands_its_drone_and_the_mission_goes_on(tmp_path: Path) -> None:
    cfg = preset("tiny").replace(seed=3)
    split = Split(cfg)
    try:
        pol = FreezeAt(load_policy("random", cfg, seed=cfg.seed), 5, split.freeze["drone_1"].set)
        mission = split.fly(tmp_path / "hung.mcap", pol)
        deadline = time.monotonic() + 30  # its watchdog lands it within watchdog_s of the last command
        while split.cores["drone_1"].watchdog_landings == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        split.close()
    assert mission.result is not None and mission.result.status == "link_lost"
    events = _verified(tmp_path / "hung.mcap")
    faults = [e for e in events if isinstance(e, ev.Fault)]
    assert [(f.drone, f.kind) for f in faults] == [("drone_1", "link_lost")]
    steps = [e for e in events if isinstance(e, ev.Step)]
    last_1 = max(s.step for s in steps if s.drone == "drone_1")
    last_0 = [s for s in steps if s.drone == "drone_0"][-1]
    assert last_0.step > last_1 and (last_0.terminated or last_0.truncated)  # the other flew on
    end = next(e for e in events if isinstance(e, ev.EpisodeEnd))
    assert end.reason == "link_lost"
    # the hung agent's own watchdog landed its drone
    core = split.cores["drone_1"]
    assert core.watchdog_landings == 1
    assert isinstance(core.link, SafeLink) and isinstance(core.link.link, SimLink)
    assert not core.link.link.flying
    assert not split.cores["drone_0"].link.status().flying


@pytest.mark.slow
def test_a_cut_stream_reconnects_and_resumes(tmp_path: Path) -> None:
    cfg = preset("tiny").replace(seed=5)

    def cut() -> None:
        conn = split.hub.sessions["drone_0"].conn
        assert conn is not None
        conn.close()

    split = Split(cfg, watchdog_s=8.0, reply_timeout_s=4.0)
    try:
        pol = FreezeAt(load_policy("random", cfg, seed=cfg.seed), 4, cut)
        mission = split.fly(tmp_path / "cut.mcap", pol)
    finally:
        split.close()
    assert mission.result is not None and mission.result.status == "completed"
    events = _verified(tmp_path / "cut.mcap")
    faults = [(e.drone, e.kind) for e in events if isinstance(e, ev.Fault)]
    assert faults == [("drone_0", "reconnect")]
    assert _same(events, _fly_here(tmp_path / "fly.mcap", cfg, "random"))


@pytest.mark.slow
def test_malformed_and_oversized_messages_get_an_error_and_the_server_goes_on(tmp_path: Path) -> None:
    cfg = preset("tiny").replace(seed=6)
    hub = Hub(cfg, TOKEN, 4.0, 2.0, decode_jpeg=cv.decode_jpeg)
    served = grpc_io.serve(hub, f"{LOOPBACK}:0")
    target = f"{LOOPBACK}:{served.port}"
    try:
        with socket.create_connection((LOOPBACK, served.port), timeout=5) as s:
            s.sendall(b"GET / HTTP/1.1\r\n\r\n" + os.urandom(4096))
            s.settimeout(5)
            with contextlib.suppress(OSError):
                s.recv(100)
        with grpc.insecure_channel(target) as channel:
            fly = channel.stream_stream(METHOD)
            answers = list(
                fly(iter([b"\xff\xfe garbage"]), metadata=(("authorization", bearer(TOKEN)),), timeout=10)
            )
            refused = decode_command(answers[-1])
            assert (
                isinstance(refused, Command) and refused.op == "refuse" and "bad message" in refused.message
            )
            with pytest.raises(grpc.RpcError) as big:
                list(
                    fly(iter([b"\x00" * (9 << 20)]), metadata=(("authorization", bearer(TOKEN)),), timeout=10)
                )
            assert big.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            with pytest.raises(grpc.RpcError) as wrong:
                list(fly(iter([b""]), metadata=(("authorization", "Bearer nope"),), timeout=10))
            assert wrong.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert {f.kind for f in hub.faults} == {"protocol", "auth"}
        # still serving: an agent joins
        core = AgentCore(_agent_link(cfg, "drone_0", None), "drone_0", "ok-agent")
        done = threading.Event()

        def run() -> None:
            grpc_io.run_agent(target, TOKEN, core.hello, lambda cmd: core, give_up_s=2.0)
            done.set()

        threading.Thread(target=run, daemon=True).start()
        assert hub.sessions["drone_0"].joined.wait(30)
    finally:
        hub.finish()
        served.stop(0.5)
    assert done.wait(10)


@pytest.mark.slow
def test_tls_with_a_certificate_and_key(tmp_path: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
         "-days", "1", "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    cfg = preset("tiny").replace(seed=7)
    split = Split(cfg, cert=cert.read_bytes(), key=key.read_bytes(), ca=cert.read_bytes())
    try:
        mission = split.fly(tmp_path / "tls.mcap", load_policy("random", cfg, seed=cfg.seed))
    finally:
        split.close()
    assert mission.result is not None and mission.result.status == "completed"
    _verified(tmp_path / "tls.mcap")


# ----------------------------------------------------------------------------- processes


def _dmarl(*args: str, **popen: Any) -> subprocess.Popen[str]:
    return subprocess.Popen(  # type: ignore[call-overload, no-any-return]
        [sys.executable, "-m", "dmarl", *args],
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        **popen,
    )


def _serve(tmp: Path, out: Path, *extra: str) -> tuple[subprocess.Popen[str], int]:
    token, port_file = tmp / "token", tmp / "port"
    token.write_text(TOKEN + "\n")
    proc = _dmarl(
        "serve", "--token-file", str(token), "--listen", f"{LOOPBACK}:0", "--port-file", str(port_file),
        "--out", str(out), "--wait-s", "60", "--json", *extra,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (port_file.exists() and port_file.read_text().strip()):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    return proc, int(port_file.read_text())


def _agent(tmp: Path, port: int, drone: str, *extra: str) -> subprocess.Popen[str]:
    return _dmarl(
        "agent", "--server", f"{LOOPBACK}:{port}", "--drone", drone, "--token-file", str(tmp / "token"),
        "--give-up-s", "3", *extra,
    )  # fmt: skip


def _wait(proc: subprocess.Popen[str], timeout: float = 120) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


@pytest.mark.slow
def test_a_server_and_two_sim_agents_fly_paper_boxes_as_fly_does(tmp_path: Path) -> None:
    cfg = preset("paper-boxes")
    flown = _fly_here(tmp_path / "fly.mcap", cfg, "default")  # also fills the view store
    rec = tmp_path / "served.mcap"
    server, port = _serve(tmp_path, rec, "--preset", "paper-boxes")
    try:
        with socket.create_connection((LOOPBACK, port), timeout=5) as s:  # garbage on the port
            s.sendall(os.urandom(2048))
        bad_token = tmp_path / "bad"
        bad_token.write_text("not-the-token-0123456789\n")
        intruder = _dmarl(
            "agent", "--server", f"{LOOPBACK}:{port}", "--drone", "drone_0", "--token-file", str(bad_token)
        )
        agents = [_agent(tmp_path, port, d) for d in cfg.agents]
        code, _, err = _wait(intruder, 60)
        assert code == 1 and err.strip().splitlines()[-1].startswith("error: the server refused this agent")
        assert "Traceback" not in err
        results = [_wait(a) for a in agents]
        code, out, err = _wait(server)
    finally:
        for p in (server, *locals().get("agents", [])):
            if p.poll() is None:
                p.kill()
    assert code == 0, err
    assert all(r[0] == 0 for r in results), results
    summary = json.loads(out)
    assert summary["status"] == "completed" and summary["agents"]["drone_1"]["agent"].endswith("/drone_1")
    events = _verified(rec)
    assert _same(events, flown)  # the drones' recordings are the same whichever way they flew
    faults = [e for e in events if isinstance(e, ev.Fault)]
    assert [f.kind for f in faults] == ["auth"] and "wrong token" in faults[0].message
    meta = open_recording(rec).metadata
    assert set(json.loads(meta["net_agents"])) == {"drone_0", "drone_1"}


def _long_split_mission(
    tmp_path: Path, rec: Path, seed: int, max_steps: int
) -> tuple[subprocess.Popen[str], dict[str, subprocess.Popen[str]]]:
    """A server flying one long random episode of tiny with an agent per drone, returned once
    the recording holds some 60 kB of steps (or after 90 s)."""
    long = tmp_path / "long.toml"
    long.write_text(
        f'preset = "tiny"\nseed = {seed}\n[episode]\nmax_steps = {max_steps}\nend_when_covered = false\n'
    )
    server, port = _serve(
        tmp_path,
        rec,
        "--config",
        str(long),
        "--policy",
        "random",
        "--watchdog-s",
        "12",
        "--reply-timeout-s",
        "6",
    )
    agents = {d: _agent(tmp_path, port, d) for d in ("drone_0", "drone_1")}
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and (not rec.exists() or rec.stat().st_size < 60_000):
            time.sleep(0.05)
    except BaseException:
        for p in (server, *agents.values()):
            p.kill()
        raise
    return server, agents


@pytest.mark.slow
def test_an_agent_killed_mid_mission_the_mission_ends_with_the_other(tmp_path: Path) -> None:
    rec = tmp_path / "killed.mcap"
    server, agents = _long_split_mission(tmp_path, rec, seed=9, max_steps=60)  # the kill comes mid-episode
    try:
        agents["drone_1"].send_signal(signal.SIGKILL)
        snapshot = tmp_path / "before.mcap"
        shutil.copy(rec, snapshot)
        code, out, err = _wait(server)
        results = {d: _wait(a) for d, a in agents.items()}
    finally:
        for p in (server, *agents.values()):
            if p.poll() is None:
                p.kill()
    assert code == 0, err
    assert results["drone_0"][0] == 0 and results["drone_1"][0] == -signal.SIGKILL
    assert json.loads(out)["status"] == "link_lost"
    events = _verified(rec)
    faults = [e for e in events if isinstance(e, ev.Fault)]
    assert [(f.drone, f.kind) for f in faults] == [("drone_1", "link_lost")]
    assert "stopped answering" in faults[0].message
    before = [e for e in open_recording(snapshot).events() if isinstance(e, ev.Step)]
    after = [e for e in events if isinstance(e, ev.Step)]
    assert before and [ev.event_to_dict(e) for e in after[: len(before)]] == [
        ev.event_to_dict(e) for e in before
    ]  # nothing already recorded is lost
    last = [s for s in after if s.episode == after[-1].episode]
    assert any(s.drone == "drone_1" for s in before)
    final_0 = [s for s in last if s.drone == "drone_0"][-1]
    assert final_0.terminated or final_0.truncated  # the other drone finished its episode
    assert open_recording(rec).metadata["net_agents"]


@pytest.mark.slow
def test_a_killed_server_its_agents_land_and_the_recording_recovers(tmp_path: Path) -> None:
    cfg = preset("tiny")
    rec = tmp_path / "server-killed.mcap"
    server, port = _serve(
        tmp_path, rec, "--preset", "tiny", "--seed", "9", "--policy", "random", "--episodes", "200",
        "--watchdog-s", "3", "--reply-timeout-s", "2",
    )  # fmt: skip
    cores: dict[str, AgentCore] = {}
    errors: dict[str, BaseException] = {}
    said: list[str] = []

    def agent(drone: str) -> None:
        def welcome(cmd: Command) -> AgentCore:
            core = AgentCore(_agent_link(from_dict(json.loads(cmd.config_json)), drone, None), drone, drone)
            cores[drone] = core
            return core

        try:
            grpc_io.run_agent(
                f"{LOOPBACK}:{port}",
                TOKEN,
                lambda: Reply(op="hello", drone=drone, agent=drone, kind="sim"),
                welcome,
                give_up_s=6.0,
                say=said.append,
            )
        except BaseException as e:
            errors[drone] = e

    threads = [threading.Thread(target=agent, args=(d,), daemon=True) for d in cfg.agents]
    for t in threads:
        t.start()
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and (not rec.exists() or rec.stat().st_size < 100_000):
            time.sleep(0.05)
        server.send_signal(signal.SIGKILL)
        _wait(server)
        for t in threads:
            t.join(30)
    finally:
        if server.poll() is None:
            server.kill()
    # the connection the kill cut is not taken for a TLS problem ("if it listens with TLS, give --ca-cert")
    assert not any("--ca-cert" in line for line in said), said
    assert any("the server closed the connection: it stopped, was killed" in line for line in said), said
    for d in cfg.agents:
        assert isinstance(errors.get(d), LinkError) and "out of reach" in str(errors[d])
        core = cores[d]
        assert core.watchdog_landings == 1, core.notes
        assert isinstance(core.link, SafeLink) and not core.link.link.status().flying  # type: ignore[attr-defined]
    fixed = tmp_path / "recovered.mcap"
    report = recover(rec, fixed, check=lambda p: [str(x) for x in diagnose(p).problems])
    assert report.steps > 0
    assert diagnose(fixed).ok


def test_bad_input_is_one_line_and_exit_1(tmp_path: Path) -> None:
    (tmp_path / "short").write_text("abc\n")
    serve = _dmarl("serve", "--token-file", str(tmp_path / "short"), "--preset", "tiny")
    agent = _dmarl(
        "agent", "--server", f"{LOOPBACK}:1", "--drone", "drone_0", "--token-file", str(tmp_path / "nope")
    )
    code, _, err = _wait(serve, 60)
    assert code == 1 and len(err.strip().splitlines()) == 1 and "at least 16 characters" in err
    code, _, err = _wait(agent, 60)
    assert code == 1 and len(err.strip().splitlines()) == 1 and "cannot read the token file" in err


def test_a_time_option_that_is_no_finite_number_of_seconds_is_one_line(tmp_path: Path) -> None:
    # --wait-s nan waited for the agents forever, --give-up-s nan retried forever, --wait-s -1
    # said "no agent ... within -1 s" and --watchdog-s inf never landed a drone whose server left
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    serve = ("serve", "--token-file", str(token), "--preset", "tiny", "--listen", f"{LOOPBACK}:0")
    cases = [
        ((*serve, "--wait-s", "nan"), "--wait-s nan"),
        ((*serve, "--wait-s", "-1"), "--wait-s -1.0"),
        ((*serve, "--watchdog-s", "inf"), "--watchdog-s inf"),
        (("agent", "--server", f"{LOOPBACK}:1", "--drone", "drone_0", "--token-file", str(token),
          "--give-up-s", "nan"), "--give-up-s nan"),
    ]  # fmt: skip
    procs = [_dmarl(*args) for args, _ in cases]
    try:
        for proc, (_, option) in zip(procs, cases, strict=True):
            code, _, err = _wait(proc, 60)
            assert code == 1 and err.strip().splitlines() == [
                f"error: bad {option}: expected a finite number of seconds >= 0"
            ], err
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()


def test_an_out_that_cannot_be_written_is_refused_before_the_agents_join(tmp_path: Path) -> None:
    # it was refused only once every agent had joined and built its drone's link
    token, blocker = tmp_path / "token", tmp_path / "a file"
    token.write_text(TOKEN + "\n")
    blocker.write_text("not a folder\n")
    out = blocker / "x.mcap"
    t0 = time.monotonic()
    serve = _dmarl(
        "serve", "--token-file", str(token), "--preset", "tiny", "--listen", f"{LOOPBACK}:0",
        "--wait-s", "30", "--out", str(out),
    )  # fmt: skip
    code, _, err = _wait(serve, 60)
    assert code == 1 and err.strip().splitlines() == [
        f"error: cannot write recording {out}: {blocker} is a file, not a folder; choose another path"
    ], err
    assert time.monotonic() - t0 < 20  # at once, not after --wait-s
    assert blocker.read_text() == "not a folder\n"


# Bad addresses below are loopback or no address at all: on the old code (which passed them
# to gRPC) they stayed on 127.0.0.1 (a port taken modulo 65536, or 443), never a DNS lookup.
BAD_LISTEN = [f"{LOOPBACK}:99999", f"{LOOPBACK}:-5", f"{LOOPBACK}:65537", LOOPBACK, "::1:5005"]


def test_an_address_is_host_port_with_a_port_in_range() -> None:
    assert check_address(f"{LOOPBACK}:0", "--listen", listening=True) == f"{LOOPBACK}:0"
    assert check_address("[::1]:50051", "--server") == "[::1]:50051"
    assert check_address("localhost:65535", "--server") == "localhost:65535"
    for bad in [*BAD_LISTEN, "nonsense", ":50051", "[nonsense]:1", f"{LOOPBACK}:５"]:
        with pytest.raises(
            ConfigError, match=r"expected HOST:PORT with a port 0\.\.65535 \(0: any free port"
        ):
            check_address(bad, "--listen", listening=True)
    for bad in [f"{LOOPBACK}:0", f"{LOOPBACK}:99999", LOOPBACK, "nonsense"]:
        with pytest.raises(
            ConfigError, match=rf"bad --server '{bad}': expected HOST:PORT with a port 1\.\.65535"
        ):
            check_address(bad, "--server")


def test_a_bad_listen_address_is_refused_before_grpc_binds_another_port(tiny: MissionConfig) -> None:
    hub = Hub(tiny, TOKEN, 4.0, 2.0)
    served: list[grpc_io.Served] = []  # the old code listened on the port modulo 65536 (or 443)
    try:
        for bad in BAD_LISTEN:
            with pytest.raises(ConfigError, match="expected HOST:PORT"):
                served.append(grpc_io.serve(hub, bad))
    finally:
        for x in served:
            x.stop(0)
        hub.finish()


def test_a_bad_server_address_is_refused_before_any_connection() -> None:
    said: list[str] = []
    for bad in [f"{LOOPBACK}:99999", LOOPBACK, f"{LOOPBACK}:0"]:
        t0 = time.monotonic()
        with pytest.raises(ConfigError, match="expected HOST:PORT"):
            grpc_io.run_agent(
                bad,
                TOKEN,
                lambda: Reply(op="hello", drone="drone_0", agent="a"),
                lambda cmd: pytest.fail("welcomed"),
                give_up_s=2.0,
                say=said.append,
            )
        assert time.monotonic() - t0 < 1.0
    assert said == []  # no "connection ... lost or refused; retrying"


def test_bad_listen_and_server_addresses_are_one_line_and_exit_1(tmp_path: Path) -> None:
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    out = tmp_path / "never.mcap"
    bads = (f"{LOOPBACK}:99999", LOOPBACK)
    t0 = time.monotonic()
    serves = [
        _dmarl("serve", "--token-file", str(token), "--preset", "tiny", "--listen", bad, "--wait-s", "1",
               "--out", str(out))
        for bad in bads
    ]  # fmt: skip
    agents = [
        _dmarl("agent", "--server", bad, "--drone", "drone_0", "--token-file", str(token)) for bad in bads
    ]
    for proc, bad in zip(serves, bads, strict=True):
        code, _, err = _wait(proc, 60)
        assert code == 1, err
        assert err.strip().splitlines() == [
            f"error: bad --listen '{bad}': expected HOST:PORT with a port 0..65535 (0: any free port; "
            "IPv6 as [::1]:PORT)"
        ], err
    for proc, bad in zip(agents, bads, strict=True):
        code, _, err = _wait(proc, 60)
        assert code == 1 and len(err.strip().splitlines()) == 1, err
        assert err.startswith(f"error: bad --server '{bad}': expected HOST:PORT with a port 1..65535"), err
    assert time.monotonic() - t0 < 20  # at once, not after retrying for --give-up-s (30 s)
    assert not out.exists()


def test_a_port_in_use_is_dmarls_one_line_without_grpcs_log(tmp_path: Path) -> None:
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    with socket.socket() as taken:
        taken.bind((LOOPBACK, 0))
        taken.listen()
        port = taken.getsockname()[1]
        env = {k: v for k, v in os.environ.items() if k != "GRPC_VERBOSITY"}
        proc = _dmarl(
            "serve", "--token-file", str(token), "--preset", "tiny", "--listen", f"{LOOPBACK}:{port}",
            "--wait-s", "1", "--out", str(tmp_path / "never.mcap"), env=env,
        )  # fmt: skip
        code, _, err = _wait(proc, 60)
    assert code == 1 and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"error: cannot listen on {LOOPBACK}:{port}: the port is in use"), err


def test_tls_files_grpc_refuses_are_one_line_naming_them(tmp_path: Path) -> None:
    token, bad = tmp_path / "token", tmp_path / "not.pem"
    token.write_text(TOKEN + "\n")
    bad.write_text("not a certificate\n")
    env = {k: v for k, v in os.environ.items() if k != "GRPC_VERBOSITY"}
    proc = _dmarl(
        "serve", "--token-file", str(token), "--preset", "tiny", "--listen", f"{LOOPBACK}:0",
        "--tls-cert", str(bad), "--tls-key", str(bad), "--wait-s", "1", "--out", str(tmp_path / "never.mcap"),
        env=env,
    )  # fmt: skip
    code, _, err = _wait(proc, 60)
    assert code == 1 and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"error: cannot listen on {LOOPBACK}:0 with TLS: gRPC refused the certificate"), err


def test_ipv6_loopback_with_any_free_port_is_listened_on(tiny: MissionConfig) -> None:
    try:
        with socket.socket(socket.AF_INET6) as probe:
            probe.bind(("::1", 0))
    except OSError:
        pytest.skip("no IPv6 loopback here")
    hub = Hub(tiny, TOKEN, 4.0, 2.0)
    try:
        served = grpc_io.serve(hub, "[::1]:0")
        assert 0 < served.port <= 65535
        served.stop(0)
    finally:
        hub.finish()


class _InProcessAgent:
    """Answers a server session's commands as an agent would (drone_0 behind the safety
    layer, 2 pictures of 3 features), without a network; silent once ``hung`` is set."""

    def __init__(self, session: Any, cfg: MissionConfig, hung: threading.Event | None = None) -> None:
        self.session, self.hung = session, hung
        self.core = AgentCore(SafeLink(Counting(2, 3), cfg.grid), "drone_0", "a")  # type: ignore[arg-type]

    def send(self, cmd: Command) -> None:
        reply = self.core.handle(cmd, time.monotonic())
        if reply is not None and not (self.hung is not None and self.hung.is_set()):
            self.session.on_reply(self.session.conn, reply)

    def close(self) -> None:
        pass


def test_safety_violation_at_the_agent_reaches_the_server_as_one() -> None:
    cfg = preset("tiny")
    hub = Hub(cfg, TOKEN, 4.0, 2.0)
    link = hub.link("drone_0")
    session = hub.sessions["drone_0"]

    session.conn = _InProcessAgent(session, cfg)  # type: ignore[assignment]
    link.takeoff((0, 0))
    with pytest.raises(SafetyViolation, match="would leave"):
        link.move(0)
    assert link.move(1) == (0, 1)
    hub.finish()


@pytest.mark.slow
def test_sigterm_lands_what_each_process_flies(tmp_path: Path) -> None:
    rec = tmp_path / "sigterm.mcap"
    server, agents = _long_split_mission(tmp_path, rec, seed=2, max_steps=100000)
    try:
        agents["drone_1"].send_signal(signal.SIGTERM)
        code_1, _, err_1 = _wait(agents["drone_1"])
        server.send_signal(signal.SIGTERM)
        code, _, err = _wait(server)
        code_0, _, err_0 = _wait(agents["drone_0"])
    finally:
        for p in (server, *agents.values()):
            if p.poll() is None:
                p.kill()
    assert code_1 == 143 and "terminated: drone landed" in err_1, err_1
    # drone_1's agent landed it and left; the server says so, or (when it had not yet noticed)
    # that it could not land it: never that drone_0 failed
    assert code == 143 and ("every drone landed" in err or "landing FAILED for drone_1 (" in err), err
    assert code_0 == 0 and "mission over: drone landed" in err_0, err_0
    events = _verified(rec)
    end = events[-1]
    assert isinstance(end, ev.MissionEnd) and end.status == "terminated"
    assert not [e for e in events if isinstance(e, ev.Fault) and e.drone == "drone_0"]


def test_what_grpc_says_of_a_failed_connection_becomes_the_fix() -> None:
    # (an agent dialling AirSim's port instead of the server's was told only to give --ca-cert)
    # gRPC's own log is off, so these details are all a user learns (as gRPC 1.86 words them)
    cases = [
        ("Socket closed", False, "if it listens with TLS, give --ca-cert"),
        ("Socket closed", False, "else --server may name another service than `dmarl serve`"),
        (
            "Tls handshake failed (TSI_PROTOCOL_FAILURE): SSL_ERROR_SSL: error:1000007d:SSL routines:"
            "OPENSSL_internal:CERTIFICATE_VERIFY_FAILED: self signed certificate",
            True,
            "not signed by --ca-cert",
        ),
        ("Hostname Verification Check failed.", True, "give --server-name"),
        (
            "failed to connect to all addresses; last error: UNAVAILABLE: ipv4:127.0.0.1:9: "
            "Connection refused",
            False,
            "nothing listens there",
        ),
        (
            "failed to connect: Ssl handshake failed: WRONG_VERSION_NUMBER",
            True,
            "does the server listen with --tls-cert",
        ),
    ]
    for details, tls, needle in cases:
        assert needle in connection_failure(details, tls), details
    # a server that had answered and then went away (killed): no TLS advice (it was given)
    for details in ("Socket closed", "Connection reset by peer"):
        for tls in (False, True):
            why = connection_failure(details, tls, heard=True)
            assert why.startswith("the server closed the connection: it stopped, was killed"), why
    # a connection that stayed open and answered no ping (a frozen server, a port that never speaks)
    assert connection_failure("Stream removed (ping timeout)", False, heard=True).startswith(
        "the server stopped answering (a ping got no answer): it froze"
    )
    late = (
        "UNAVAILABLE: ipv4:127.0.0.1:9: Delayed close due to in-progress write (ping timeout) (goaway sent)"
    )
    assert "is --server the port `dmarl serve` listens on" in connection_failure(late, False)
    assert connection_failure("something  new\n from gRPC", False) == "something new from gRPC"
    assert connection_failure("", True) == ""


@pytest.mark.slow
def test_an_agent_that_cannot_reach_a_tls_server_says_what_to_give(tmp_path: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    for name, cn in (("server", "localhost"), ("other", "other")):
        subprocess.run(
            ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes",
             "-keyout", str(tmp_path / f"{name}.key"), "-out", str(tmp_path / f"{name}.pem"),
             "-days", "1", "-subj", f"/CN={cn}",
             "-addext", f"subjectAltName=DNS:{cn},IP:127.0.0.1"],
            check=True, capture_output=True, timeout=60,
        )  # fmt: skip
    cfg = preset("tiny")
    hub = Hub(cfg, TOKEN, 4.0, 2.0, decode_jpeg=cv.decode_jpeg)
    cert, key = (tmp_path / "server.pem").read_bytes(), (tmp_path / "server.key").read_bytes()
    served = grpc_io.serve(hub, f"{LOOPBACK}:0", cert, key)
    target = f"{LOOPBACK}:{served.port}"
    try:
        for ca, needle in (
            (None, "give --ca-cert"),
            ((tmp_path / "other.pem").read_bytes(), "not signed by --ca-cert"),
        ):
            said: list[str] = []
            with pytest.raises(LinkError, match=needle):
                grpc_io.run_agent(
                    target,
                    TOKEN,
                    lambda: Reply(op="hello", drone="drone_0", agent="a"),
                    lambda cmd: pytest.fail("welcomed"),
                    ca_cert=ca,
                    give_up_s=1.0,
                    say=said.append,
                )
            assert said and all(needle in line for line in said if "retrying" in line), said
    finally:
        hub.finish()
        served.stop(0.5)


def test_serve_says_why_default_flies_the_sweep_as_fly_does(tmp_path: Path) -> None:
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    toml = tmp_path / "m.toml"
    toml.write_text('preset = "tiny"\n[reward]\nmax_visit = 4\n')
    proc = _dmarl(
        "serve", "--token-file", str(token), "--config", str(toml), "--listen", f"{LOOPBACK}:0",
        "--wait-s", "0.5", "--out", str(tmp_path / "never.mcap"),
    )  # fmt: skip
    code, _, err = _wait(proc, 60)
    assert code != 0  # no agent joined
    assert (
        "the trained policy shipped for a 2x3 grid was trained with reward.max_visit 10, this "
        "mission's is 4: flying 'sweep'"
    ) in " ".join(err.split()), err


def test_an_agent_link_that_is_no_link_kind_is_refused_before_connecting(tmp_path: Path) -> None:
    # --link bogus retried the server for --give-up-s and said nothing of the link; with a
    # server it was refused only after the connection, by the server
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    t0 = time.monotonic()
    agent = _dmarl(
        "agent", "--server", f"{LOOPBACK}:1", "--drone", "drone_0", "--token-file", str(token),
        "--link", "bogus",
    )  # fmt: skip
    code, _, err = _wait(agent, 60)
    assert code == 1 and err.strip().splitlines() == [
        "error: bad --link 'bogus': expected sim, bebop or airsim (default: the mission config's)"
    ], err
    assert time.monotonic() - t0 < 20  # at once, not after retrying for --give-up-s (30 s)


def test_a_port_another_dmarl_serve_listens_on_is_refused(tiny: MissionConfig) -> None:
    # gRPC sets SO_REUSEPORT by default: a second server on the same port was started too,
    # and the kernel then handed each agent's connection to one of the two at random
    first, second = Hub(tiny, TOKEN, 4.0, 2.0), Hub(tiny, TOKEN, 4.0, 2.0)
    try:
        served = grpc_io.serve(first, f"{LOOPBACK}:0")
        try:
            with pytest.raises(ConfigError, match="the port is in use"):
                grpc_io.serve(second, f"{LOOPBACK}:{served.port}")
        finally:
            served.stop(0)
    finally:
        first.finish()
        second.finish()


def test_the_agents_safety_layer_takes_the_missions_safety_limits(tiny: MissionConfig) -> None:
    # the agent built its SafeLink with the defaults, whatever the mission's [safety] said
    cfg = from_dict({"preset": "tiny", "safety": {"max_altitude_m": 3.0, "takeoff_battery_pct": 80.0}})
    hub = Hub(cfg, TOKEN, 4.0, 2.0)
    hub.finish()
    sent = from_dict(json.loads(hub.config_json))  # what the welcome carries
    said: list[str] = []
    link = _agent_link(sent, "drone_0", None, SafetyLimits(), said.append)
    try:
        assert isinstance(link, SafeLink)
        assert link.limits == cfg.safety and link.limits.max_altitude_m == 3.0
        assert said == []  # both stricter than the agent's defaults: nothing held back
    finally:
        link.close()


def test_a_server_can_tighten_an_agents_limits_but_never_loosen_them(tmp_path: Path) -> None:
    # the agent is the last safety layer before the drone: a server's [safety] (a mistyped
    # ceiling, a config from another site) must not lift its limits
    cfg = from_dict(
        {"preset": "tiny", "safety": {"max_altitude_m": 40.0, "land_battery_pct": 5.0, "max_speed_m_s": 0.3}}
    )
    said: list[str] = []
    link = _agent_link(cfg, "drone_0", None, SafetyLimits(), said.append)
    try:
        assert isinstance(link, SafeLink)
        assert link.limits == dataclasses.replace(SafetyLimits(), max_speed_m_s=0.3)
        assert said == [
            "the mission's limits are looser than this agent's own, which it keeps: "
            "safety.max_altitude_m 40 held to 5; safety.land_battery_pct 5 held to 25"
        ], said
    finally:
        link.close()
    own = tmp_path / "own.toml"  # the agent's operator allows more, on the agent's side
    own.write_text("[safety]\nmax_altitude_m = 50.0\nland_battery_pct = 10.0\n")
    link = _agent_link(cfg, "drone_0", None, load_safety(own), said.append)
    try:
        assert isinstance(link, SafeLink)
        assert (link.limits.max_altitude_m, link.limits.land_battery_pct) == (40.0, 10.0)
    finally:
        link.close()
    high = from_dict({"preset": "tiny", "safety": {"min_altitude_m": 6.0, "max_altitude_m": 9.0}})
    with pytest.raises(ConfigError, match="leave no altitude to fly"):
        _agent_link(high, "drone_0", None, SafetyLimits())


def test_an_agents_safety_file_is_checked_before_it_connects(tmp_path: Path) -> None:
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    cases = {
        "none.toml": ("[grid]\nrows = 3\n", "has no [safety] table"),
        "bad.toml": ("[safety]\nmax_speed_m_s = -1.0\n", "bad value for safety.max_speed_m_s"),
        "typo.toml": ("[safety]\nmax_altitud_m = 3.0\n", "unknown config key safety.max_altitud_m"),
    }
    for name, (text, needle) in cases.items():
        (tmp_path / name).write_text(text)
        agent = _dmarl(
            "agent", "--server", f"{LOOPBACK}:1", "--drone", "drone_0", "--token-file", str(token),
            "--safety", str(tmp_path / name),
        )  # fmt: skip
        code, _, err = _wait(agent, 60)
        assert code == 1 and len(err.strip().splitlines()) == 1 and needle in err, (name, err)


def test_a_command_that_fails_on_the_drone_is_said_by_its_agent_too(tiny: MissionConfig) -> None:
    # the agent said nothing of it: an operator by the drone saw only "mission over: drone
    # landed" (exit 0) while the server's line named the failed connect
    class Unreachable(Counting):
        def connect(self) -> None:
            raise LinkError("drone_0: no Bebop 2 answered at 127.0.0.1 (Connection refused)")

        def status(self) -> Any:
            from dmarl.drones.link import LinkStatus

            return LinkStatus(False, False, float("nan"), self.cell)

    hub = Hub(tiny, TOKEN, 4.0, 2.0)
    served = grpc_io.serve(hub, f"{LOOPBACK}:0")
    said: list[str] = []
    ended: list[Any] = []
    core = AgentCore(Unreachable(3, 3), "drone_0", "test/drone_0")  # type: ignore[arg-type]

    def agent() -> None:
        try:
            ended.append(
                grpc_io.run_agent(
                    f"{LOOPBACK}:{served.port}",
                    TOKEN,
                    core.hello,
                    lambda cmd: core,
                    give_up_s=2.0,
                    say=said.append,
                )
            )
        except BaseException as e:
            ended.append(e)

    thread = threading.Thread(target=agent, daemon=True)
    thread.start()
    try:
        assert hub.sessions["drone_0"].joined.wait(30)
        with pytest.raises(LinkError, match="no Bebop 2 answered"):
            hub.link("drone_0").connect()
    finally:
        hub.finish()  # done at once: before the agent's watchdog loop next says its notes
        thread.join(30)
        served.stop(0)
    assert ended == [core], ended
    assert any(
        line.startswith("connect failed: drone_0: no Bebop 2 answered at 127.0.0.1") for line in said
    ), said
    # a drone that never connected was never flown: no landing is sent to it or said of it
    # (the agent said "drone_0: landed: the mission is over", twice, then "drone landed")
    assert not core.took_off and not [line for line in said if "landed" in line], said


def test_a_drone_lost_while_being_landed_is_no_landed_drone() -> None:
    # Ctrl-C on the server while an agent hung: land_all's status call found the drone lost,
    # land() then returned as for a loss the mission had recorded, and the server said
    # "every drone landed" with no Fault in the recording
    from dmarl.drones.safety import land_all

    cfg = preset("tiny")
    hub = Hub(cfg, TOKEN, 1.0, 0.2)
    link = hub.link("drone_0")
    session = hub.sessions["drone_0"]
    hung = threading.Event()

    session.conn = _InProcessAgent(session, cfg, hung)  # type: ignore[assignment]
    try:
        link.takeoff((0, 0))
        hung.set()  # the agent stops answering
        outcome = land_all([link], timeout_s=10)
    finally:
        hub.finish()
    assert outcome["drone_0"] is not None and "the server could not land it" in outcome["drone_0"], outcome
    assert "stopped answering (status got no reply" in outcome["drone_0"]


def test_a_drone_the_mission_found_lost_before_sending_is_not_a_failed_landing() -> None:
    # lost before its move was even sent (its agent came back with it landed): the mission
    # records that loss, and the landing afterwards is its agent's, not a failure of the server
    from dmarl.drones.safety import land_all

    cfg = preset("tiny")
    hub = Hub(cfg, TOKEN, 1.0, 0.2)
    link = hub.link("drone_0")
    session = hub.sessions["drone_0"]

    session.conn = _InProcessAgent(session, cfg)  # type: ignore[assignment]
    try:
        link.takeoff((0, 0))
        session.lost = "drone_0: agent a came back with its drone landed: drone lost"
        with pytest.raises(DroneLost):
            link.move(1)
        outcome = land_all([link], timeout_s=10)
    finally:
        hub.finish()
    assert outcome == {"drone_0": None}


def test_an_agent_stopped_before_its_server_answered_says_it_flew_no_drone(tmp_path: Path) -> None:
    # it said "interrupted: drone landed" when it had never been given a drone to fly
    token, err_file = tmp_path / "token", tmp_path / "err"
    token.write_text(TOKEN + "\n")
    with socket.socket() as probe:  # a loopback port nothing listens on
        probe.bind((LOOPBACK, 0))
        port = probe.getsockname()[1]
    with err_file.open("w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "dmarl", "agent", "--server", f"{LOOPBACK}:{port}", "--drone", "drone_0",
             "--token-file", str(token), "--give-up-s", "60"],
            stderr=err, stdout=subprocess.DEVNULL, text=True,
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and "retrying" not in err_file.read_text():
                time.sleep(0.05)
            proc.send_signal(signal.SIGINT)
            code = proc.wait(30)
        finally:
            if proc.poll() is None:
                proc.kill()
    last = err_file.read_text().strip().splitlines()[-1]
    assert code == 130 and last == "dmarl agent drone_0: interrupted: no drone was flown", last


def test_no_agent_in_time_names_the_agents_the_server_refused(tmp_path: Path) -> None:
    # the line said only "no agent for ...": an agent turned away for its token went unmentioned
    server, port = _serve(tmp_path, tmp_path / "never.mcap", "--preset", "tiny", "--wait-s", "4")
    try:
        with pytest.raises(grpc_io.AgentRefused, match="wrong or missing token"):
            grpc_io.run_agent(
                f"{LOOPBACK}:{port}",
                "another-token-0123456789",
                lambda: Reply(op="hello", drone="drone_0", agent="x", kind="sim"),
                lambda cmd: None,  # type: ignore[arg-type, return-value]
                give_up_s=2.0,
            )
        code, _, err = _wait(server, 60)
    finally:
        if server.poll() is None:
            server.kill()
    assert code == 1 and len(err.strip().splitlines()) == 2, err  # the listening line, then the error
    last = err.strip().splitlines()[-1]
    assert last.startswith("error: no agent for drone_0, drone_1 within 4 s"), last
    assert "; the server refused meanwhile: ipv4:127.0.0.1:" in last and last.endswith(": wrong token"), last


def test_agent_and_serve_end_without_the_interpreters_finalisation() -> None:
    # gRPC's C++ threads could meet the exit-time destructors and abort a SIGTERM-stopped
    # agent (exit -6, 'terminate called without an active exception', ~1 in 10 under load)
    from dmarl.cli import leaves_at_once

    assert leaves_at_once(["agent", "--server", "127.0.0.1:1"], {})
    assert leaves_at_once(["serve", "--preset", "tiny"], {})
    assert not leaves_at_once(["fly", "--preset", "tiny"], {})
    assert not leaves_at_once(["--help"], {})
    assert not leaves_at_once(["serve"], {"ray": object()})  # Ray's exit hooks stop its instance


def test_a_server_can_shorten_an_agents_watchdog_but_never_lengthen_it(tmp_path: Path) -> None:
    # the welcome's watchdog_s replaced the agent's own: a server started with a huge
    # --watchdog-s switched off the landing of a drone whose server went quiet
    core = AgentCore(SafeLink(Counting(2, 3), preset("tiny").grid), "drone_0", "a")  # type: ignore[arg-type]
    core.max_watchdog_s = 10.0
    assert core.take_watchdog(4.0) is None and core.watchdog_s == 4.0
    assert core.take_watchdog(1e9) == "the server's watchdog of 1e+09 s is held to this agent's 10 s"
    assert core.watchdog_s == 10.0
    assert core.take_watchdog(float("nan")) is not None and core.watchdog_s == 10.0
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    for bad in ("0", "nan", "-1"):
        agent = _dmarl(
            "agent", "--server", f"{LOOPBACK}:1", "--drone", "drone_0", "--token-file", str(token),
            "--watchdog-s", bad,
        )  # fmt: skip
        code, _, err = _wait(agent, 60)
        assert code == 1 and "bad --watchdog-s" in err and len(err.strip().splitlines()) == 1, (bad, err)


# ----------------------------------------------------------------------------- a port that never answers


class _Relay:
    """A loopback port that relays TCP to ``port`` until ``go_silent()``: then it cuts every
    relayed connection and takes new ones without a word (no HTTP/2), as a port of another
    service, or a server whose host went away behind a firewall that drops the packets,
    would. Every thread stops within ``life_s``."""

    def __init__(self, port: int | None, life_s: float = 30.0) -> None:
        self.target, self.end = port, time.monotonic() + life_s
        self.silent = threading.Event()
        self.sock = socket.socket()
        self.sock.bind((LOOPBACK, 0))
        self.sock.listen(16)
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.held: list[socket.socket] = []
        self.relayed: list[socket.socket] = []
        self.lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _alive(self) -> bool:
        return time.monotonic() < self.end

    def _accept(self) -> None:
        while self._alive():
            try:
                client, _ = self.sock.accept()
            except OSError:
                if self.sock.fileno() < 0:
                    return
                continue
            with self.lock:
                if self.silent.is_set() or self.target is None:
                    self.held.append(client)
                    continue
                server = socket.create_connection((LOOPBACK, self.target), timeout=5)
                self.relayed += [client, server]
            for a, b in ((client, server), (server, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, a: socket.socket, b: socket.socket) -> None:
        a.settimeout(0.1)
        while self._alive() and not self.silent.is_set():
            try:
                data = a.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            with contextlib.suppress(OSError):
                b.sendall(data)

    def freeze(self) -> None:
        """Relay nothing more, every connection left open (a server that froze, a network
        that went without a reset)."""
        self.silent.set()

    def go_silent(self) -> None:
        with self.lock:
            self.silent.set()
            for s in self.relayed:
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)

    def close(self) -> None:
        self.end = 0.0
        with self.lock:
            for s in (*self.held, *self.relayed, self.sock):
                s.close()


def test_an_agent_at_a_port_that_never_answers_gives_up_in_time(tmp_path: Path) -> None:
    # a connection attempt gRPC itself gives some 20 s: `--give-up-s 2` gave up after 13-20 s
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    accepting = _Relay(None)  # takes the TCP connection, never speaks HTTP/2
    never = socket.socket()  # listens, never accepts (the kernel's queue takes the connection)
    never.bind((LOOPBACK, 0))
    never.listen(1)
    try:
        began = time.monotonic()
        ports = (accepting.port, never.getsockname()[1])
        common = ("--drone", "drone_0", "--token-file", str(token), "--give-up-s", "2")
        agents = [_dmarl("agent", "--server", f"{LOOPBACK}:{port}", *common) for port in ports]
        results = [(*_wait(a, 60), time.monotonic() - began) for a in agents]
    finally:
        accepting.close()
        never.close()
        for a in locals().get("agents", []):
            if a.poll() is None:
                a.kill()
    for code, _, err, took in results:
        lines = err.strip().splitlines()
        assert code == 1 and len(lines) == 1, err
        assert lines[0].startswith("error: the server at 127.0.0.1:") and "out of reach for 2 s" in lines[0]
        assert "nothing answered the gRPC handshake there within 2.0 s" in lines[0], lines[0]
        assert took < 2 + 8, took  # the process's own start included (it took 20 s)


def test_a_cut_attempt_says_the_time_it_was_given_not_when_the_cut_took_effect(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # the line said how long the attempt had lasted when its cancel took effect: on a loaded
    # machine 'within 2.1 s' for `--give-up-s 2` (the port test asserts 'within 2.0 s')
    class LateTimer(threading.Timer):
        def run(self) -> None:
            if not self.finished.wait(self.interval):
                time.sleep(0.3)  # the timer thread gets the CPU late
                self.function(*self.args, **self.kwargs)
            self.finished.set()

    monkeypatch.setattr(threading, "Timer", LateTimer)  # as grpc_io calls it
    silent = _Relay(None)  # takes the TCP connection, never speaks HTTP/2
    try:
        with pytest.raises(LinkError) as info:
            grpc_io.run_agent(
                f"{LOOPBACK}:{silent.port}",
                TOKEN,
                lambda: Reply(op="hello", drone="drone_0", agent="a"),
                lambda cmd: None,  # type: ignore[arg-type,return-value]
                give_up_s=2.0,
            )
    finally:
        silent.close()
    assert "nothing answered the gRPC handshake there within 2.0 s" in str(info.value), info.value


def _agent_thread(port: int, core: AgentCore, ended: dict[str, Any], **kw: Any) -> threading.Thread:
    """``run_agent`` for ``core`` against the server at loopback ``port``, in a started daemon
    thread; ``ended`` gets the error it ended with ("error") and when ("at")."""

    def run() -> None:
        try:
            grpc_io.run_agent(f"{LOOPBACK}:{port}", TOKEN, core.hello, lambda cmd: core, **kw)
        except BaseException as e:
            ended["error"] = e
        ended["at"] = time.monotonic()

    agent = threading.Thread(target=run, daemon=True)
    agent.start()
    return agent


@contextlib.contextmanager
def _one_agent(
    cfg: MissionConfig, relay: bool = False, ended: dict[str, Any] | None = None, **kw: Any
) -> Iterator[tuple[Hub, AgentCore, threading.Thread, Any]]:
    """A server (watchdog 1 s, replies due in 0.5 s) on loopback, and one agent for drone_0 in
    a thread (``_agent_thread``, ``kw`` for ``run_agent``), joined; through a ``_Relay``
    (yielded, else None) with ``relay``. The server stops at the end with a grace time, as
    ``dmarl serve`` does (without it a stream could be cut before its "done" went out)."""
    hub = Hub(cfg, TOKEN, watchdog_s=1.0, reply_timeout_s=0.5)
    served = grpc_io.serve(hub, f"{LOOPBACK}:0")
    via = _Relay(served.port) if relay else None
    core = AgentCore(_agent_link(cfg, "drone_0", None), "drone_0", "a")
    agent = _agent_thread(via.port if via else served.port, core, {} if ended is None else ended, **kw)
    try:
        assert hub.sessions["drone_0"].joined.wait(30)
        yield hub, core, agent, via
    finally:
        stop = kw.get("stop")
        if stop is not None:
            stop.set()
        hub.finish()
        served.stop(1.0)  # as `dmarl serve` does: the agent's stream gets its "done" first
        if via is not None:
            via.close()


def test_an_agent_whose_reconnection_hangs_gives_up_in_time_its_watchdog_landing_the_drone(
    tiny: MissionConfig,
) -> None:
    said: list[str] = []
    ended: dict[str, Any] = {}
    with _one_agent(tiny, relay=True, ended=ended, give_up_s=2.0, say=said.append) as (
        hub,
        core,
        agent,
        relay,
    ):
        link = hub.link("drone_0")
        link.connect()
        link.takeoff(tiny.drones[0].start_cell(tiny.grid))
        assert core.flying
        relay.go_silent()  # the server's host vanishes: each reconnection hangs
        cut = time.monotonic()
        agent.join(30)
    assert not agent.is_alive()
    error = ended.get("error")
    assert isinstance(error, LinkError) and "out of reach for 2 s" in str(error), error
    assert "nothing answered the gRPC handshake" in str(error), error
    assert "the server froze, or its host or the network to it went away" in str(error), error
    assert ended["at"] - cut < 2 + 3, ended["at"] - cut  # it took 20 s
    assert core.watchdog_landings == 1, core.notes  # its watchdog landed the drone meanwhile
    assert not core.link.status().flying


def test_a_drone_whose_stream_ended_with_a_command_queued_is_lost_for_that_not_a_time_out(
    tiny: MissionConfig,
) -> None:
    # an agent's stream ended while its take-off was unanswered and the landing's status
    # question waited behind it: the drone was lost "stopped answering (takeoff got no reply
    # within 60 s)", half a second after the stream ended, the take-off's time-out far off
    hub = Hub(tiny, TOKEN, watchdog_s=2.0, reply_timeout_s=0.5)
    served = grpc_io.serve(hub, f"{LOOPBACK}:0")
    relay = _Relay(served.port)
    core = AgentCore(_agent_link(tiny, "drone_0", None), "drone_0", "a")
    freeze = threading.Event()
    ended: dict[str, Any] = {}
    agent = _agent_thread(relay.port, core, ended, give_up_s=2.0, freeze=freeze)
    session = hub.sessions["drone_0"]
    try:
        assert session.joined.wait(30)
        link = hub.link("drone_0")
        link.connect()
        freeze.set()  # the agent answers nothing more (its take-off, say, is still running)
        link._send("takeoff", cell=tiny.drones[0].start_cell(tiny.grid))
        status = link._send("status")  # queued behind the take-off (as land_all's after a stop)
        assert session.owed is not None and session.owed[0].op == "takeoff"
        relay.go_silent()  # its stream ends, and a new one never gets through
        cut = time.monotonic()
        with pytest.raises(DroneLost) as lost:
            link._wait(status)
        took = time.monotonic() - cut
        agent.join(30)
    finally:
        hub.finish()
        served.stop(0)
        relay.close()
    assert not agent.is_alive()
    why = str(lost.value)
    assert why.startswith("drone_0: agent a stopped answering (its stream ended with takeoff pending, "), why
    assert "status queued behind it, and it did not come back within 0.5 s)" in why, why
    assert "no reply within" not in why, why
    assert session.away_since is not None and session.away_since - cut < 5, session.away_since - cut
    assert took < 0.5 + 5, took  # lost once it had not come back, not after the take-off's 60 s
    assert [(f.drone, f.kind, f.message) for f in hub.faults if f.kind == "link_lost"] == [
        ("drone_0", "link_lost", why)
    ]


# ----------------------------------------------------------------------------- landing the drones at the end


class _FailingLand(Counting):
    def land(self) -> None:
        raise LinkError("the drone refused to land")


class _Agent:
    """Answers one server session's commands in process, as ``_InProcessAgent`` does, for
    any drone: silent once ``hung`` is set; ``seen`` gets (drone, op, the drones the server
    had found lost by then) of each command."""

    def __init__(
        self,
        session: Any,
        cfg: MissionConfig,
        seen: list[tuple[str, str, list[str]]],
        hung: threading.Event | None = None,
        drone: Counting | None = None,
        slow: dict[str, float] | None = None,
    ) -> None:
        self.session, self.hung, self.seen = session, hung, seen
        link = drone if drone is not None else Counting(cfg.grid.rows, cfg.grid.cols)
        link.name = session.drone
        self.core = AgentCore(SafeLink(link, cfg.grid), session.drone, f"a/{session.drone}")  # type: ignore[arg-type]
        self.slow = slow  # seconds per command (one at a time, in order, as an agent runs them)
        self.inbox: queue.Queue[Command] = queue.Queue()
        if slow is not None:
            threading.Thread(target=self._run_slowly, daemon=True).start()

    def _run_slowly(self) -> None:
        end = time.monotonic() + 30
        while time.monotonic() < end:
            with contextlib.suppress(queue.Empty):
                cmd = self.inbox.get(timeout=0.1)
                time.sleep(self.slow.get(cmd.op, 0.0))  # type: ignore[union-attr]
                self._answer(cmd)

    def send(self, cmd: Command) -> None:
        lost = [d for d, x in self.session.hub.sessions.items() if x.lost]
        self.seen.append((self.session.drone, cmd.op, lost))
        if self.slow is not None:
            self.inbox.put(cmd)
        else:
            self._answer(cmd)

    def _answer(self, cmd: Command) -> None:
        reply = self.core.handle(cmd, time.monotonic())
        if reply is not None and not (self.hung is not None and self.hung.is_set()):
            self.session.on_reply(self.session.conn, reply)

    def close(self) -> None:
        pass


def _airborne(
    hub: Hub,
    cfg: MissionConfig,
    seen: list[tuple[str, str, list[str]]],
    links: list[Any] | None = None,
    **agents: Any,
) -> list[RemoteLink]:
    """Every drone's link (``links``, or new ones), its drone taken off by its agent
    ``_Agent(**agents[drone])``."""
    links = links if links is not None else [hub.link(d) for d in cfg.agents]
    for d, link in zip(cfg.agents, links, strict=True):
        session = hub.sessions[d]
        session.conn = _Agent(session, cfg, seen, **agents.get(d, {}))  # type: ignore[assignment]
        link.takeoff(cfg.drones[cfg.agents.index(d)].start_cell(cfg.grid))
    return links


def test_simulated_remote_drones_land_at_once_not_after_a_hung_one() -> None:
    # land_all landed an agent's simulated drones one after the other in the server's thread:
    # on Ctrl-C the drones after a hung one waited for its reply time-out before their landing
    from dmarl.drones.safety import land_all

    cfg = preset("tiny")
    hub = Hub(cfg, TOKEN, 6.0, 3.0)
    seen: list[tuple[str, str, list[str]]] = []
    hung = threading.Event()
    try:
        links = _airborne(hub, cfg, seen, drone_0={"hung": hung})
        hung.set()  # drone_0's agent stops answering
        outcome = land_all(links, timeout_s=30)
    finally:
        hub.finish()
    assert list(outcome) == ["drone_0", "drone_1"]
    assert outcome["drone_1"] is None
    assert outcome["drone_0"] is not None and "the server could not land it" in outcome["drone_0"]
    # drone_1 was landed while the server still waited for drone_0's answer, not after its 3 s
    assert [lost for d, op, lost in seen if (d, op) == ("drone_1", "land")] == [[]], seen
    assert not hub.sessions["drone_1"].airborne and hub.sessions["drone_0"].lost


def test_the_landing_faults_are_recorded_in_drone_order_whichever_comes_first() -> None:
    # the landings run at once, each in its own thread: the recording does not follow them
    cfg = preset("tiny")
    hub = Hub(cfg, TOKEN, 4.0, 1.0)
    seen: list[tuple[str, str, list[str]]] = []
    hung = threading.Event()

    from dmarl.replay.golden import _ListSink

    sink = _ListSink()
    try:
        mission = Mission(cfg, load_policy("random", cfg, seed=0), sink=sink, env=RemoteMissionEnv(cfg, hub))
        refusing = _FailingLand(cfg.grid.rows, cfg.grid.cols)
        links = list(mission.env.links.values())
        _airborne(hub, cfg, seen, links, drone_0={"hung": hung}, drone_1={"drone": refusing})
        hung.set()  # drone_0's landing fails last (after its reply time-out), drone_1's at once
        assert mission._land_all() is None
        mission.sink.flush_step()
    finally:
        hub.finish()
    faults = [(e.drone, e.kind) for e in sink.events if isinstance(e, ev.Fault)]
    assert faults == [("drone_0", "land"), ("drone_1", "land")]
    assert "refused to land" in mission.landing_failures["drone_1"]
    assert "could not land it" in mission.landing_failures["drone_0"]


def test_a_drone_hung_before_the_stop_is_not_given_a_fresh_reply_time_out_to_land() -> None:
    # Ctrl-C while the server waited for a hung agent's move: the landing's status question
    # got a whole new --reply-timeout-s (5 s more, after the move's own) before the recording closed
    from dmarl.drones.safety import land_all

    cfg = preset("tiny")
    hub = Hub(cfg, TOKEN, 6.0, 3.0)
    seen: list[tuple[str, str, list[str]]] = []
    hung = threading.Event()
    try:
        links = _airborne(hub, cfg, seen, drone_0={"hung": hung})
        hung.set()
        links[0].dispatch(1)  # its move: no answer
        sent = time.monotonic()
        time.sleep(2.5)  # the mission waits ... then Ctrl-C
        outcome = land_all(links, timeout_s=30)
        took = time.monotonic() - sent
    finally:
        hub.finish()
    why = outcome["drone_0"]
    assert why is not None and "stopped answering (move got no reply within 3 s)" in why, why
    assert "the server could not land it" in why and outcome["drone_1"] is None
    assert took < 3.0 + 1.5, took  # lost at the move's own time-out (it took 2.5 + 3 s)


def test_an_agent_that_answers_late_but_within_its_time_out_is_not_lost_at_the_stop() -> None:
    # the status question sent while a move is owed waits for the agent to answer that move
    # first: a slow agent is no hung one
    from dmarl.drones.safety import land_all

    cfg = preset("tiny")
    hub = Hub(cfg, TOKEN, 6.0, 2.0)
    seen: list[tuple[str, str, list[str]]] = []
    try:
        links = _airborne(hub, cfg, seen, drone_0={"slow": {"move": 1.5}})
        links[0].dispatch(1)  # answered 1.5 s later, then the status question at once
        time.sleep(1.0)
        outcome = land_all(links, timeout_s=30)
    finally:
        hub.finish()
    assert outcome == {"drone_0": None, "drone_1": None}
    assert not hub.sessions["drone_0"].lost and not hub.sessions["drone_0"].airborne


def test_a_stop_during_a_take_off_waits_for_it_and_lands_the_drone() -> None:
    # Ctrl-C while an agent's drone took off: the landing's status question, queued behind the
    # take-off on the agent, got its own --reply-timeout-s from when it was sent, and the
    # drone was recorded as 'landing FAILED' while its agent, done taking off, landed it
    from dmarl.drones.safety import land_all

    cfg = preset("tiny")
    hub = Hub(cfg, TOKEN, 6.0, 1.0)
    seen: list[tuple[str, str, list[str]]] = []
    try:
        links = [hub.link(d) for d in cfg.agents]
        for d in cfg.agents:
            session = hub.sessions[d]
            slow = {"takeoff": 2.5} if d == "drone_0" else None
            session.conn = _Agent(session, cfg, seen, slow=slow)  # type: ignore[assignment]
        links[1].takeoff(cfg.drones[1].start_cell(cfg.grid))
        links[0]._send("takeoff", cell=cfg.drones[0].start_cell(cfg.grid))  # the wait cut by Ctrl-C
        time.sleep(0.3)
        outcome = land_all(links, timeout_s=30)
    finally:
        hub.finish()
    assert outcome == {"drone_0": None, "drone_1": None}, outcome
    assert not hub.sessions["drone_0"].lost
    ops = [op for d, op, _ in seen if d == "drone_0" and op != "hold"]
    assert ops[:4] == ["takeoff", "status", "land", "done"], ops  # landed once it had taken off


def test_an_agent_whose_server_froze_gives_up_without_waiting_a_minute_for_a_ping(
    tiny: MissionConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the stream of a server that froze (SIGSTOP) or whose network went stayed open 60 s, gRPC's
    # own ping time-out, whatever keepalive_timeout_ms said: `--give-up-s 2` gave up after 60 s
    options = [(k, 1_000 if k == "grpc.keepalive_time_ms" else v) for k, v in grpc_io._OPTIONS]
    monkeypatch.setattr(grpc_io, "_OPTIONS", options)  # the agent pings every second, not 10 s
    ended: dict[str, Any] = {}
    with _one_agent(tiny, relay=True, ended=ended, give_up_s=2.0) as (hub, core, agent, relay):
        link = hub.link("drone_0")
        link.connect()
        link.takeoff(tiny.drones[0].start_cell(tiny.grid))
        relay.freeze()
        frozen = time.monotonic()
        agent.join(30)
    assert not agent.is_alive()
    assert isinstance(ended.get("error"), LinkError), ended
    assert ended["at"] - frozen < 1 + 5 + 3, ended["at"] - frozen  # a ping, its 5 s (it took 60 s)
    assert core.watchdog_landings == 1, core.notes


def test_a_reconnection_to_a_server_that_froze_is_not_called_another_services_port(
    tiny: MissionConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    # after the frozen server's stream died, the reconnection (its TCP taken by the kernel, no
    # HTTP/2 answer) ended in a ping time-out of a connection that had heard nothing: the line
    # asked whether --server was the port `dmarl serve` listens on, of a server it had flown with
    options = [(k, 1_000 if k == "grpc.keepalive_time_ms" else v) for k, v in grpc_io._OPTIONS]
    monkeypatch.setattr(grpc_io, "_OPTIONS", options)  # the agent pings every second, not 10 s
    said: list[str] = []
    stop = threading.Event()
    with _one_agent(tiny, relay=True, give_up_s=25.0, say=said.append, stop=stop) as (hub, _, agent, relay):
        hub.link("drone_0").connect()  # the agent has its welcome (joined is the server's side only)
        relay.freeze()  # the stream stays open, silent; each new connection is taken, never answered
        end = time.monotonic() + 20
        while time.monotonic() < end and sum("lost or refused" in s for s in said) < 2:
            time.sleep(0.1)
    agent.join(10)
    lost = [s for s in said if "lost or refused" in s]
    assert len(lost) >= 2, said
    assert "the server stopped answering (a ping got no answer)" in lost[0], lost
    assert "is --server the port" not in lost[1] and "the server stopped answering" in lost[1], lost


def test_an_agent_whose_servers_mission_loop_is_stuck_gives_up_in_time(tiny: MissionConfig) -> None:
    # a server that is alive (it answers the stream's pings) but whose mission loop stopped
    # sends no command and no hold: the watchdog landed the drone, and the agent stayed
    # connected until the call's 6 h deadline; now the give-up time holds there too
    ended: dict[str, Any] = {}
    with _one_agent(tiny, ended=ended, give_up_s=2.0) as (hub, core, agent, _):
        link = hub.link("drone_0")
        link.connect()
        link.takeoff(tiny.drones[0].start_cell(tiny.grid))
        stuck = time.monotonic()  # the mission loop sends nothing more
        agent.join(30)
    assert not agent.is_alive()
    error = ended.get("error")
    assert isinstance(error, LinkError) and "has sent nothing for" in str(error), error
    assert "its mission loop is stuck" in str(error), error
    assert ended["at"] - stuck < 1 + 2 + 3, ended["at"] - stuck
    assert core.watchdog_landings == 1 and not core.link.status().flying, core.notes


def test_an_agent_waiting_on_the_ground_does_not_give_up_on_a_quiet_server(tiny: MissionConfig) -> None:
    # before the mission (the server waiting for the other agents) nothing is sent either:
    # no drone flies, nothing was landed, and the agent waits
    ended: dict[str, Any] = {}
    with _one_agent(tiny, ended=ended, give_up_s=1.0) as (_, _, agent, _):
        agent.join(3.5)
        assert agent.is_alive() and not ended, ended
    agent.join(30)
    assert not agent.is_alive() and "error" not in ended, ended


def test_a_command_answered_no_longer_holds_off_the_stuck_loops_verdict() -> None:
    # the hold loop kept sending holds for a take-off's whole 60 s time-out after it was
    # answered: a mission loop stuck right after it held its drones up 60 s, not the watchdog's
    cfg = preset("tiny")
    hub = Hub(cfg, TOKEN, 4.0, 1.0)
    seen: list[tuple[str, str, list[str]]] = []
    slow = {"status": 0.3}
    try:
        links = _airborne(hub, cfg, seen)  # connected and taken off: every command answered
        assert len(links) == 2 and hub.busy_until == -math.inf
    finally:
        hub.finish()
    hub = Hub(cfg, TOKEN, 4.0, 1.0)
    try:
        links = _airborne(hub, cfg, seen, drone_0={"slow": slow})
        waiting = threading.Thread(target=links[0].status)
        waiting.start()
        time.sleep(0.1)
        assert hub.busy_until > time.monotonic()  # a reply due, not yet there: not stuck
        waiting.join(10)
        assert not waiting.is_alive() and hub.busy_until == -math.inf
    finally:
        hub.finish()
