"""A stopped mission (Ctrl-C, SIGTERM, a lost or unreachable drone, an error, a kill) ends as a
recording that `dmarl doctor` accepts and `replay --verify` verifies: the open episode closed
with its true totals and the reason, the MissionEnd counting what the file holds."""

from __future__ import annotations

import gc
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dmarl.config import DroneConfig, MissionConfig, preset
from dmarl.core.policy import ActionChoice
from dmarl.drones.bebop import BebopLink, CallableFrames
from dmarl.drones.emulator import EmulatedConnection
from dmarl.drones.safety import SafeLink, SafetyLimits
from dmarl.env import MissionEnv, sim_links
from dmarl.errors import LinkError
from dmarl.learning.policies import RandomPolicy
from dmarl.log import events as ev
from dmarl.log.mcap_io import RecordingWriter, open_recording
from dmarl.mission import Mission, recording_metadata
from dmarl.replay.doctor import diagnose
from dmarl.replay.replayer import replay
from dmarl.stopping import Terminated, signals_held, sigterm_raises
from dmarl.world.render import ViewCache
from dmarl.world.scene import build_scene
from dmarl.world.viewpoints import viewpoint_pose


@pytest.fixture(autouse=True)
def default_sigterm() -> Iterator[None]:
    """SIGTERM as a fresh process has it (a Ray instance started by another test sets its own)."""
    before = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


class StopAt(RandomPolicy):
    """The random policy, raising ``error`` at its ``at``-th action."""

    def __init__(self, at: int, error: BaseException) -> None:
        super().__init__()
        self.at, self.error, self.calls = at, error, 0

    def act(self, agent: str, obs: Any, legal: tuple[bool, ...], rng: np.random.Generator) -> ActionChoice:
        self.calls += 1
        if self.calls == self.at:
            raise self.error
        return super().act(agent, obs, legal, rng)


def _fly(
    path: Path, cfg: MissionConfig, policy: Any, episodes: int = 2, env: MissionEnv | None = None
) -> Mission:
    with RecordingWriter(path, recording_metadata(cfg, policy), fsync=False) as writer:
        mission = Mission(cfg, policy, sink=writer, env=env)
        try:
            mission.run(episodes)
        finally:
            mission.env.close()
    return mission


def _sound_and_verified(path: Path) -> tuple[list[ev.Event], list[str]]:
    report = diagnose(path)
    assert report.ok, report.problems
    res = replay(open_recording(path), verify=True)
    assert res.verify is not None and res.verify.ok, res.verify.first
    return list(open_recording(path).events()), report.notes


@pytest.mark.parametrize(
    ("error", "status"), [(KeyboardInterrupt(), "interrupted"), (Terminated(), "terminated")]
)
def test_a_stop_mid_episode_closes_it_with_its_true_totals(
    tmp_path: Path, error: BaseException, status: str
) -> None:
    cfg = preset("tiny").replace(seed=4)
    path = tmp_path / "stopped.mcap"
    at = 2 * 13 + 2 * 3  # episode 0 takes 12-13 mission steps (2 drones): this is inside episode 1
    with pytest.raises(type(error)):
        _fly(path, cfg, StopAt(at, error))
    events, notes = _sound_and_verified(path)
    ends = [e for e in events if isinstance(e, ev.EpisodeEnd)]
    assert [e.reason for e in ends] == ["", status]
    steps = [e for e in events if isinstance(e, ev.Step) and e.episode == 1]
    assert ends[1].lengths == tuple(max(s.step for s in steps if s.drone == d) for d in cfg.agents)
    end = events[-1]
    assert isinstance(end, ev.MissionEnd) and end.status == status
    assert (end.episodes, end.steps) == (2, sum(isinstance(e, ev.Step) for e in events))
    assert any("stopped" in n for n in notes)


def test_a_stop_between_episodes_closes_nothing_twice(tmp_path: Path) -> None:
    cfg = preset("tiny").replace(seed=4)
    path = tmp_path / "stopped.mcap"
    with pytest.raises(KeyboardInterrupt):
        _fly(path, cfg, StopAt(1, KeyboardInterrupt()))  # before the first move
    events, _ = _sound_and_verified(path)
    assert [e.reason for e in events if isinstance(e, ev.EpisodeEnd)] == ["interrupted"]
    assert sum(isinstance(e, ev.Capture) for e in events) == 2  # the start pictures


class LosesContact:
    """A simulated link that stops answering at its ``at``-th move."""

    def __init__(self, link: Any, at: int) -> None:
        self.link, self.at, self.moves = link, at, 0
        self.name, self.face, self.kind = link.name, link.face, link.kind

    def __getattr__(self, name: str) -> Any:
        return getattr(self.link, name)

    def move(self, action: int) -> Any:
        self.moves += 1
        if self.moves == self.at:
            raise LinkError(f"{self.name}: lost contact with the drone")
        return self.link.move(action)


def test_a_lost_drone_is_a_fault_the_others_land_and_the_file_is_sound(tmp_path: Path) -> None:
    cfg = preset("tiny").replace(seed=5)
    links = sim_links(cfg)
    links[1] = LosesContact(links[1], at=4)
    env = MissionEnv(cfg, links=links)
    path = tmp_path / "lost.mcap"
    with pytest.raises(LinkError, match="lost contact"):
        _fly(path, cfg, RandomPolicy(), env=env)
    assert not any(link.status().flying for link in links)
    events, notes = _sound_and_verified(path)
    faults = [e for e in events if isinstance(e, ev.Fault)]
    assert [(f.drone, f.kind) for f in faults] == [("drone_1", "link_lost")]
    assert events[-1] == ev.MissionEnd(events[-1].t_ns, "link_lost", 1, *(_counts(events)))
    assert any("link_lost" in n for n in notes)


def _counts(events: list[ev.Event]) -> tuple[int, int]:
    return sum(isinstance(e, ev.Step) for e in events), sum(isinstance(e, ev.Capture) for e in events)


@pytest.fixture
def closed_loopback_port() -> Iterator[str]:
    """127.0.0.1:44444 (pyparrot's handshake port) bound but not listening: connects are refused."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        sock.bind(("127.0.0.1", 44444))
    except OSError:
        sock.close()
        pytest.skip("127.0.0.1:44444 is in use here")
    try:
        yield "127.0.0.1"
    finally:
        sock.close()
        with warnings.catch_warnings():  # collect pyparrot's leaked socket here, not in a later test
            warnings.simplefilter("ignore", ResourceWarning)
            gc.collect()


PYPARROT_LEAK = pytest.mark.filterwarnings("ignore:unclosed <socket.socket:ResourceWarning")
"""pyparrot 1.5.20 does not close its handshake socket when the connection is refused."""


@PYPARROT_LEAK
def test_an_unreachable_bebop_is_one_fault_and_the_other_drone_lands(
    tmp_path: Path, closed_loopback_port: str
) -> None:
    base = preset("tiny")
    cfg = base.replace(
        drones=(
            DroneConfig(name="drone_0", face="+x", link="bebop"),
            DroneConfig(name="drone_1", face="+y", link="bebop", ip_address=closed_loopback_port),
        )
    )
    scene = build_scene(cfg)
    views = ViewCache(cfg, scene)
    conn = EmulatedConnection()

    def bebop(name: str, face: str, **kw: Any) -> SafeLink:
        link = BebopLink(
            name, face, cfg.grid, cfg.camera, poses=lambda c: viewpoint_pose(cfg, scene, face, c), **kw
        )
        return SafeLink(link, cfg.grid, SafetyLimits())

    links = [
        bebop("drone_0", "+x", connection=conn, frames=CallableFrames(views.renderer.render)),
        bebop("drone_1", "+y", ip_address=closed_loopback_port, frames=CallableFrames(views.renderer.render)),
    ]
    path = tmp_path / "unreachable.mcap"
    with pytest.raises(LinkError, match=f"drone_1: no Bebop 2 answered at {closed_loopback_port}"):
        _fly(path, cfg, RandomPolicy(), episodes=1, env=MissionEnv(cfg, links=links))
    assert conn.sent("TakeOff") and conn.flying_state == "landed"  # drone_0 had taken off: it landed
    report = diagnose(path)
    assert report.ok, report.problems
    events = list(open_recording(path).events())
    assert [(type(e).__name__, getattr(e, "drone", "")) for e in events if isinstance(e, ev.Fault)] == [
        ("Fault", "drone_1")
    ]
    assert isinstance(events[-1], ev.MissionEnd) and events[-1].status == "link_lost"


def test_a_held_signal_is_delivered_when_the_section_ends() -> None:
    with pytest.raises(KeyboardInterrupt):
        with signals_held():
            os.kill(os.getpid(), signal.SIGINT)
            reached = True  # the signal waited
        pytest.fail("the held Ctrl-C was not delivered")  # pragma: no cover
    assert reached
    with pytest.raises(Terminated), sigterm_raises():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # pragma: no cover - interrupted at once
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


# ----------------------------------------------------------------------------- the command line


def dmarl(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "dmarl", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


@pytest.mark.parametrize(
    ("sig", "code", "word"), [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
)
def test_a_stopped_fly_leaves_a_sound_closed_file(
    tmp_path: Path, sig: int, code: int, word: str, long_flight: Callable[..., subprocess.Popen[str]]
) -> None:
    rec = tmp_path / "stopped.mcap"
    proc = long_flight(rec, 300_000, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    line = err.strip().splitlines()[-1]
    assert (
        line.startswith(f"{word}: every drone landed; {rec} is closed and complete")
        and "nothing to recover" in line
    )
    assert "Traceback" not in err
    doc = dmarl("doctor", str(rec))
    assert doc.returncode == 0, doc.stdout
    assert dmarl("replay", str(rec), "--verify").returncode == 0
    end = list(open_recording(rec).events())[-1]
    assert isinstance(end, ev.MissionEnd) and end.status == word


def test_a_file_killed_before_its_first_step_has_nothing_to_recover(tmp_path: Path) -> None:
    cfg = preset("tiny")
    src = tmp_path / "early.mcap"
    with RecordingWriter(src, recording_metadata(cfg, RandomPolicy()), fsync=False):
        pass  # metadata, no event: what a kill before the first flush leaves (here closed)
    src.write_bytes(src.read_bytes()[:-200])  # and without its summary
    proc = dmarl("recover", str(src), "--out", str(tmp_path / "fixed.mcap"))
    assert proc.returncode == 1 and proc.stderr.startswith("error: nothing to recover")
    assert len(proc.stderr.strip().splitlines()) == 1 and not (tmp_path / "fixed.mcap").exists()


@PYPARROT_LEAK
def test_an_unreachable_bebop_is_one_clear_line_and_a_fault_in_the_recording(
    tmp_path: Path, closed_loopback_port: str
) -> None:
    (tmp_path / "real.toml").write_text(
        'preset = "tiny"\n[[drones]]\nname = "drone_0"\nface = "+x"\n'
        f'[[drones]]\nname = "drone_1"\nface = "+y"\nlink = "bebop"\nip_address = "{closed_loopback_port}"\n'
    )
    proc = dmarl("fly", "--config", "real.toml", "--out", "real.mcap", cwd=tmp_path)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"error: drone_1: no Bebop 2 answered at {closed_loopback_port}"
    )
    assert "every drone landed" in lines[0] and "real.mcap is closed and complete" in lines[0]
    assert dmarl("doctor", "real.mcap", cwd=tmp_path).returncode == 0
    faults = [e for e in open_recording(tmp_path / "real.mcap").events() if isinstance(e, ev.Fault)]
    assert [(f.drone, f.kind) for f in faults] == [("drone_1", "link_lost")]


def test_sigterm_still_stops_a_rebuild_cleanly_after_pycolmap_is_imported() -> None:
    """pycolmap's import installs glog's failure handler over SIGTERM (a native stack trace,
    no cleanup); the command's own handler must be the one that runs."""
    code = (
        "import os, signal, sys, time\n"
        "from dmarl.stopping import Terminated, sigterm_raises\n"
        "with sigterm_raises():\n"
        "    import dmarl.recon.colmap\n"
        "    try:\n"
        "        os.kill(os.getpid(), signal.SIGTERM)\n"
        "        time.sleep(30)\n"
        "    except Terminated:\n"
        "        print('terminated')\n"
        "        sys.exit(143)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert (out.returncode, out.stdout.strip()) == (143, "terminated"), out.stderr
    assert "SIGTERM" not in out.stderr


class _StopsInClassBody:
    """A descriptor whose ``__set_name__`` is where a SIGTERM lands (an import that runs then)."""

    def __set_name__(self, owner: type, name: str) -> None:
        raise Terminated()


def _class_body_stop() -> BaseException:
    """What a SIGTERM inside a class body raises: on Python 3.11 a RuntimeError with the stop
    as its cause ("Error calling __set_name__"), from 3.12 on the stop itself."""
    try:
        type("Imported", (), {"attr": _StopsInClassBody()})
    except BaseException as e:  # whatever this Python raises there
        return e
    raise AssertionError("the class body did not raise")


def test_a_stop_python_wraps_is_still_the_stop() -> None:
    from dmarl.stopping import as_stop

    wrapped = _class_body_stop()
    assert isinstance(as_stop(wrapped), Terminated)
    assert isinstance(as_stop(KeyboardInterrupt()), KeyboardInterrupt)
    assert as_stop(RuntimeError("no stop")) is None
    try:
        raise RuntimeError("an error from another") from ValueError("x")
    except RuntimeError as e:
        assert as_stop(e) is None
    assert as_stop(ValueError("x")) is None
    # a stop in a C extension's initialisation: pybind11's ImportError, wrapped again by the
    # package (pycolmap's "Cannot import the C++ backend")
    try:
        try:
            raise ImportError("initialization failed") from KeyboardInterrupt()
        except ImportError as e:
            raise RuntimeError("Cannot import the C++ backend") from e
    except RuntimeError as e:
        assert isinstance(as_stop(e), KeyboardInterrupt)
    try:
        raise ImportError("no module named x") from ValueError("x")
    except ImportError as e:
        assert as_stop(e) is None


class StopsInAClassBody(RandomPolicy):
    """The random policy; its ``at``-th action meets a SIGTERM inside a class body."""

    def __init__(self, at: int) -> None:
        super().__init__()
        self.at, self.calls = at, 0

    def act(self, agent: str, obs: Any, legal: tuple[bool, ...], rng: np.random.Generator) -> ActionChoice:
        self.calls += 1
        if self.calls == self.at:
            type("Imported", (), {"attr": _StopsInClassBody()})
        return super().act(agent, obs, legal, rng)


def test_a_sigterm_inside_a_class_body_stops_the_mission_as_a_sigterm(tmp_path: Path) -> None:
    """Python 3.11 wraps it in a RuntimeError: the mission recorded a failure with a Fault and
    `dmarl fly` printed a traceback and exited 1 (found by the SIGTERM test of `fly`, whose
    signal once landed in skimage.io's import of tifffile); it is the operator's stop."""
    cfg = preset("tiny").replace(seed=4)
    path = tmp_path / "stopped.mcap"
    with pytest.raises(Terminated):
        _fly(path, cfg, StopsInAClassBody(7))
    events, _ = _sound_and_verified(path)
    assert not any(isinstance(e, ev.Fault) for e in events)
    end = events[-1]
    assert isinstance(end, ev.MissionEnd) and end.status == "terminated"


def test_the_command_line_says_terminated_for_a_wrapped_sigterm(monkeypatch: pytest.MonkeyPatch) -> None:
    import dmarl.cli

    def command() -> None:
        raise _class_body_stop()

    monkeypatch.setattr(dmarl.cli, "app_for", lambda args: command)
    monkeypatch.setattr(sys, "argv", ["dmarl", "fly"])
    with pytest.raises(SystemExit) as exit_info:
        dmarl.cli._main()
    assert exit_info.value.code == 143


class StopsAgainWhileLanding:
    """A simulated link whose landing a second Ctrl-C cuts short (the operator pressed it twice)."""

    def __init__(self, link: Any) -> None:
        self.link = link
        self.name, self.face, self.kind = link.name, link.face, link.kind

    def __getattr__(self, name: str) -> Any:
        return getattr(self.link, name)

    def land(self) -> None:
        raise KeyboardInterrupt


def test_a_second_stop_while_the_drones_land_still_closes_the_recording(tmp_path: Path) -> None:
    # it left the episode and the mission unclosed (no EpisodeEnd, no MissionEnd: the doctor
    # refused the file) while the stop line said "every drone landed; ... nothing to recover"
    cfg = preset("tiny").replace(seed=4)
    links = sim_links(cfg)
    links[0] = StopsAgainWhileLanding(links[0])
    env = MissionEnv(cfg, links=links)
    path = tmp_path / "stopped-twice.mcap"
    policy = StopAt(6, KeyboardInterrupt())
    with RecordingWriter(path, recording_metadata(cfg, policy), fsync=False) as writer:
        mission = Mission(cfg, policy, sink=writer, env=env)
        with pytest.raises(KeyboardInterrupt):
            mission.run(1)
    events, _ = _sound_and_verified(path)
    end = events[-1]
    assert isinstance(end, ev.MissionEnd) and end.status == "interrupted"
    faults = [(e.drone, e.kind, e.message) for e in events if isinstance(e, ev.Fault)]
    cut = "landing not confirmed: interrupted again while the drones landed"
    assert faults == [("drone_0", "land", cut), ("drone_1", "land", cut)]  # drone_1's was never sent
    assert list(mission.landing_failures) == ["drone_0", "drone_1"]
