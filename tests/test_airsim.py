"""The AirSim link against `dmarl emulate airsim` (a subprocess on a free loopback port): a whole
recorded mission, a move that never completes, a lost connection; the frame mapping and the
camera model as pure functions. Every address used is 127.0.0.1."""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from dmarl.config import CameraConfig, DroneConfig, MissionConfig, from_dict, parse_host_port, preset
from dmarl.drones import airsim_frames as frames
from dmarl.drones.airsim import AirSimLink, AirSimParams
from dmarl.drones.safety import SafeLink, SafetyLimits
from dmarl.env import MissionEnv
from dmarl.errors import ConfigError, LinkError
from dmarl.learning.policies import load_policy
from dmarl.log import events as ev
from dmarl.log.mcap_io import RecordingWriter, open_recording
from dmarl.mission import Mission, recording_metadata
from dmarl.replay.doctor import diagnose
from dmarl.world.scene import build_scene
from dmarl.world.viewpoints import viewpoint_pose

LOOPBACK = "127.0.0.1"
FAST = AirSimParams(reply_timeout_s=3, takeoff_timeout_s=3.0, move_timeout_s=1.0, land_timeout_s=3.0)
"""Short deadlines (a hung move costs 4 s), still far above what a loaded test machine needs."""
SPAWN = (1.0, -2.0, 0.0)


def airsim_config(port: int) -> MissionConfig:
    base = preset("tiny")
    return base.replace(
        drones=(
            DroneConfig(
                name="drone_0", face="+x", link="airsim", address=f"{LOOPBACK}:{port}", vehicle="drone_0"
            ),
            DroneConfig(
                name="drone_1",
                face="+y",
                link="airsim",
                address=f"{LOOPBACK}:{port}",
                vehicle="drone_1",
                spawn_ned=SPAWN,
            ),
        )
    )


def write_toml(path: Path, port: int) -> Path:
    lines = ['preset = "tiny"', ""]
    for name, face, spawn in (("drone_0", "+x", (0.0, 0.0, 0.0)), ("drone_1", "+y", SPAWN)):
        lines += [
            "[[drones]]",
            f'name = "{name}"',
            f'face = "{face}"',
            'link = "airsim"',
            f'address = "{LOOPBACK}:{port}"',
            f'vehicle = "{name}"',
            f"spawn_ned = [{spawn[0]}, {spawn[1]}, {spawn[2]}]",
            "",
        ]
    path.write_text("\n".join(lines))
    return path


def dmarl(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([sys.executable, "-m", "dmarl", *args], capture_output=True, text=True, timeout=120)
    if check and proc.returncode != 0:
        raise AssertionError(f"dmarl {' '.join(args)} exited {proc.returncode}:\n{proc.stderr}")
    return proc


Emulator = Callable[..., tuple[subprocess.Popen[str], int]]


def start_emulator(
    folder: Path, procs: list[subprocess.Popen[str]], *options: str
) -> tuple[subprocess.Popen[str], int]:
    """Run `dmarl emulate airsim` for the two-drone tiny config on a free loopback port (port 0:
    it reports the one it bound), bounded to 120 s; returns (process, port)."""
    toml = write_toml(folder / "emulated.toml", 1)  # the emulator reads drones, vehicles, spawns
    log = folder / "emulator.log"
    with log.open("a") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "dmarl", "emulate", "airsim", "--config", str(toml), "--port", "0",
             "--lifetime", "120", *options],
            stdout=subprocess.PIPE, stderr=err, text=True,
        )  # fmt: skip
    procs.append(proc)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "listening on 127.0.0.1:" in line, log.read_text()
    return proc, int(line.split("127.0.0.1:")[1].split()[0])


def stop_emulators(procs: list[subprocess.Popen[str]]) -> None:
    for proc in procs:
        proc.kill()
        proc.wait(10)
        if proc.stdout is not None:
            proc.stdout.close()


@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[Emulator]:
    """start(*options): an emulator of this test's own (to hang or to kill)."""
    procs: list[subprocess.Popen[str]] = []
    yield lambda *options: start_emulator(tmp_path, procs, *options)
    stop_emulators(procs)


@pytest.fixture(scope="module")
def shared_port(tmp_path_factory: pytest.TempPathFactory) -> Iterator[int]:
    """The port of one emulator shared by the tests that leave it working."""
    procs: list[subprocess.Popen[str]] = []
    yield start_emulator(tmp_path_factory.mktemp("shared-emulator"), procs)[1]
    stop_emulators(procs)


def fly_in_process(cfg: MissionConfig, path: Path, on_step: Callable[[int], None] | None = None) -> Mission:
    scene = build_scene(cfg)
    links = []
    for d in cfg.drones:
        host, port = d.airsim_address()
        link = AirSimLink(
            d.name, d.face, cfg.grid, cfg.camera, lambda c, f=d.face: viewpoint_pose(cfg, scene, f, c),
            host=host, port=port, vehicle=d.vehicle, spawn_ned=d.spawn_ned, params=FAST,
        )  # fmt: skip
        links.append(SafeLink(link, cfg.grid, SafetyLimits()))
    env = MissionEnv(cfg, links=links)
    policy = load_policy("sweep", cfg)
    mission = Mission(cfg, policy, env=env)
    try:
        with RecordingWriter(path, recording_metadata(cfg, policy)) as writer:
            mission = Mission(cfg, policy, sink=writer, env=env)
            progress = (lambda done, total: on_step(done)) if on_step is not None else None
            mission.run(1, progress=progress)
    except LinkError:
        with contextlib.suppress(LinkError):  # as dmarl fly: the flight's error is the one to report
            env.close()
        raise
    env.close()
    return mission


# ----------------------------------------------------------------------------- pure


def test_world_and_ned_map_both_ways_and_a_vehicle_pose_is_the_viewpoint_pose() -> None:
    cfg = preset("paper-boxes")
    scene = build_scene(cfg)
    spawn = (3.0, -1.5, 0.2)
    p = np.array([1.0, 2.0, 3.0])
    ned = frames.world_to_local_ned(p, spawn)
    assert np.allclose(ned, [1.0 - 3.0, -2.0 + 1.5, -3.0 - 0.2])
    assert np.allclose(frames.local_ned_to_world(ned, spawn), p)
    camera = frames.quat_wxyz_from_yaw_pitch(0.0, -cfg.camera.tilt_deg)
    for face in ("+x", "-x", "+y", "-y"):
        want = viewpoint_pose(cfg, scene, face, (1, 2))
        yaw = frames.yaw_deg_facing(want.rotation[:, 2])
        got = frames.camera_pose_world(
            frames.world_to_local_ned(want.translation, spawn),
            frames.quat_wxyz_from_yaw_pitch(yaw),
            camera,
            spawn,
        )
        assert np.allclose(got.rotation, want.rotation, atol=1e-12)
        assert np.allclose(got.translation, want.translation, atol=1e-12)


def test_airsim_intrinsics_follow_from_fov_and_a_mismatch_names_the_settings() -> None:
    cam = preset("tiny").camera  # 160x120, fx = fy = 125, principal point at the centre
    fov = frames.fov_deg_of(cam)
    assert np.allclose(frames.intrinsics_from_fov(160, 120, fov), (125.0, 125.0, 80.0, 60.0))
    assert frames.intrinsics_mismatch(cam, 160, 120, fov) is None
    problem = frames.intrinsics_mismatch(cam, 160, 120, 90.0)
    assert problem is not None and "FOV_Degrees 65.2" in problem and "\n" not in problem
    assert frames.intrinsics_mismatch(cam, 320, 240, fov) is not None
    off_centre = CameraConfig(width=160, height=120, fx=125.0, fy=125.0, cx=70.0, cy=60.0)
    assert frames.intrinsics_mismatch(off_centre, 160, 120, fov) is not None


def test_config_takes_an_airsim_drone_and_refuses_a_bad_address() -> None:
    assert parse_host_port("127.0.0.1:41451") == ("127.0.0.1", 41451)
    assert parse_host_port("[::1]:5") == ("::1", 5)
    for bad in ("127.0.0.1", "host:0", "host:99999", ":80", "a b:1", "host:x"):
        assert parse_host_port(bad) is None, bad
    cfg = from_dict({"preset": "tiny", "drones": [{"name": "d", "face": "+x", "link": "airsim"}]})
    assert cfg.drones[0].airsim_address() == ("127.0.0.1", 41451)
    with pytest.raises(ConfigError, match=r"drones\[d\].address"):
        from_dict({"preset": "tiny", "drones": [{"name": "d", "link": "airsim", "address": "nowhere"}]})
    settings = frames.settings_json(cfg)
    capture = settings["Vehicles"]["d"]["Cameras"]["front_center"]["CaptureSettings"][0]
    assert (capture["Width"], capture["Height"]) == (160, 120)
    assert abs(capture["FOV_Degrees"] - frames.fov_deg_of(cfg.camera)) < 1e-5


def test_a_real_drones_safety_layer_takes_the_missions_safety_limits() -> None:
    from dmarl.env import sim_links

    drone = {"name": "d", "face": "+x", "link": "airsim", "address": "127.0.0.1:45999"}  # never dialled
    cfg = from_dict({"preset": "tiny", "drones": [drone], "safety": {"max_altitude_m": 3.0}})
    (link,) = sim_links(cfg)  # builds the link, connects nothing
    assert isinstance(link, SafeLink) and link.limits == cfg.safety and link.limits.max_altitude_m == 3.0


# ----------------------------------------------------------------------------- against the emulator


def test_a_whole_mission_flies_in_emulated_airsim_and_its_recording_verifies(
    tmp_path: Path, shared_port: int
) -> None:
    port = shared_port
    toml = write_toml(tmp_path / "mission.toml", port)
    rec = tmp_path / "airsim.mcap"
    before = time.time_ns()
    dmarl("fly", "--config", str(toml), "--policy", "sweep", "--out", str(rec), "--json")
    after = time.time_ns()
    doctor = dmarl("doctor", str(rec))
    assert doctor.returncode == 0
    verify = dmarl("replay", str(rec), "--verify", "--no-render")
    assert verify.returncode == 0, verify.stdout
    cfg = airsim_config(port)
    scene = build_scene(cfg)
    events = list(open_recording(rec).events())
    start = next(e for e in events if isinstance(e, ev.MissionStart))
    assert start.links == ("airsim", "airsim")
    # the log says when things happened (the wall clock), not the simulated 2 s a step
    assert all(before <= e.t_ns <= after for e in events)
    end = next(e for e in events if isinstance(e, ev.MissionEnd))
    assert end.status == "completed"
    captures = [e for e in events if isinstance(e, ev.Capture)]
    assert len({c.drone for c in captures}) == 2
    for c in captures:  # the pose AirSim reports, in dmarl's world: the emulator flies exactly
        want = viewpoint_pose(cfg, scene, c.face, (c.row, c.col))
        assert np.allclose(c.pose.translation, want.translation, atol=1e-9)
        assert np.allclose(c.pose.rotation, want.rotation, atol=1e-9)
        assert (c.width, c.height, c.fx, c.cx) == (160, 120, 125.0, 80.0)


def test_a_move_that_never_completes_times_out_lands_and_is_recorded(
    tmp_path: Path, emulator: Emulator
) -> None:
    _, port = emulator("--hang-moves-after", "4")  # the climbs to the start cells, then one move each
    cfg = airsim_config(port)
    rec = tmp_path / "hang.mcap"
    with pytest.raises(LinkError) as caught:
        fly_in_process(cfg, rec)
    message = str(caught.value)
    assert "did not answer within" in message and "\n" not in message
    events = list(open_recording(rec).events())
    faults = [e for e in events if isinstance(e, ev.Fault)]
    assert faults and faults[0].kind == "link_lost" and faults[0].drone == "drone_0"
    assert not [f for f in faults if f.kind == "land"]  # the emulator still answered the landings
    end = next(e for e in events if isinstance(e, ev.MissionEnd))
    assert end.status == "link_lost"
    assert diagnose(open_recording(rec)).ok


def test_a_lost_connection_is_one_line_a_fault_and_a_sound_recording(
    tmp_path: Path, emulator: Emulator
) -> None:
    proc, port = emulator()
    cfg = airsim_config(port)
    rec = tmp_path / "lost.mcap"

    def kill_after_two_steps(done: int) -> None:
        if done == 2 and proc.poll() is None:
            proc.kill()
            proc.wait(10)

    with pytest.raises(LinkError) as caught:
        fly_in_process(cfg, rec, on_step=kill_after_two_steps)
    message = str(caught.value)
    assert message.startswith("drone_0: move"), message  # the move that found the server gone
    assert "lost the connection" in message or "did not answer" in message, message
    assert "\n" not in message
    events = list(open_recording(rec).events())
    assert any(isinstance(e, ev.Fault) and e.kind == "link_lost" for e in events)
    assert next(e for e in events if isinstance(e, ev.MissionEnd)).status == "link_lost"
    assert sum(isinstance(e, ev.Step) for e in events) >= 4  # two whole steps of two drones
    assert diagnose(open_recording(rec)).ok
    fixed = tmp_path / "fixed.mcap"
    dmarl("recover", str(rec), "--out", str(fixed))
    assert diagnose(open_recording(fixed)).ok


def test_no_server_at_the_address_is_one_line() -> None:
    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind((LOOPBACK, 0))
        port = s.getsockname()[1]
    cfg = airsim_config(port)
    d = cfg.drones[0]
    link = AirSimLink(
        d.name, d.face, cfg.grid, cfg.camera, lambda c: viewpoint_pose(cfg, build_scene(cfg), "+x", c),
        host=LOOPBACK, port=port, params=FAST,
    )  # fmt: skip
    try:
        with pytest.raises(LinkError, match=f"127.0.0.1:{port}") as caught:
            link.connect()
        assert "\n" not in str(caught.value)
    finally:
        link.close()


def test_a_camera_of_other_intrinsics_is_refused_at_connect(shared_port: int) -> None:
    port = shared_port
    cfg = airsim_config(port)
    wide = cfg.camera.__class__(**{**cfg.camera.__dict__, "fx": 100.0, "fy": 100.0})
    link = AirSimLink(
        "drone_0", "+x", cfg.grid, wide, lambda c: viewpoint_pose(cfg, build_scene(cfg), "+x", c),
        host=LOOPBACK, port=port, vehicle="drone_0", params=FAST,
    )  # fmt: skip
    try:
        with pytest.raises(LinkError, match="FOV_Degrees"):
            link.connect()
        with pytest.raises(LinkError, match="no vehicle 'nobody'"):
            AirSimLink(
                "x", "+x", cfg.grid, cfg.camera, lambda c: viewpoint_pose(cfg, build_scene(cfg), "+x", c),
                host=LOOPBACK, port=port, vehicle="nobody", params=FAST,
            ).connect()  # fmt: skip
    finally:
        link.close()


def test_emulate_cli_bebop_says_why_not_and_airsim_prints_settings() -> None:
    bebop = dmarl("emulate", "bebop", check=False)
    assert bebop.returncode == 1
    lines = bebop.stderr.strip().splitlines()
    assert len(lines) == 1 and "inside the flying process" in lines[0]
    settings = json.loads(dmarl("emulate", "airsim", "--preset", "tiny", "--print-settings").stdout)
    assert settings["SimMode"] == "Multirotor" and set(settings["Vehicles"]) == {"drone_0", "drone_1"}
    nowhere = dmarl("emulate", "airsim", "--preset", "nope", check=False)
    assert nowhere.returncode == 1 and len(nowhere.stderr.strip().splitlines()) == 1


def test_a_missing_client_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "cosysairsim", None)  # import cosysairsim now raises ImportError
    cfg = preset("tiny")
    with pytest.raises(LinkError, match=r"pip install 'dmarl\[airsim\]'") as caught:
        AirSimLink("d", "+x", cfg.grid, cfg.camera, {})
    assert "\n" not in str(caught.value)


def test_a_split_mission_with_an_airsim_agent_flies_and_verifies(tmp_path: Path, shared_port: int) -> None:
    """`dmarl serve` plus two `dmarl agent`s, each flying an emulated AirSim drone through its
    own link: the path a user takes to rehearse a split mission with AirSim."""
    toml = write_toml(tmp_path / "mission.toml", shared_port)
    token = tmp_path / "token"
    token.write_text("a-token-for-this-test\n")
    rec, port_file = tmp_path / "split.mcap", tmp_path / "port"
    run = [sys.executable, "-m", "dmarl"]
    before = time.time_ns()
    server = subprocess.Popen(
        [*run, "serve", "--config", str(toml), "--token-file", str(token), "--listen", f"{LOOPBACK}:0",
         "--port-file", str(port_file), "--policy", "sweep", "--out", str(rec), "--wait-s", "60"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    agents: list[subprocess.Popen[str]] = []
    try:
        deadline = time.monotonic() + 60
        while not (port_file.exists() and port_file.read_text().strip()) and time.monotonic() < deadline:
            assert server.poll() is None, server.communicate()
            time.sleep(0.2)
        port = int(port_file.read_text())
        for drone in ("drone_0", "drone_1"):
            args = ["agent", "--server", f"{LOOPBACK}:{port}", "--drone", drone, "--token-file", str(token)]
            agent = subprocess.Popen(
                [*run, *args, "--link", "airsim"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
            )
            agents.append(agent)
        out, err = server.communicate(timeout=120)
        assert server.returncode == 0, err
        assert "completed" in out
        for agent in agents:
            said, _ = agent.communicate(timeout=60)
            assert agent.returncode == 0 and "flying airsim drone" in said and "drone landed" in said, said
    finally:
        for p in (server, *agents):
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert dmarl("doctor", str(rec)).returncode == 0
    assert dmarl("replay", str(rec), "--verify", "--no-render").returncode == 0
    events = list(open_recording(rec).events())
    start = next(e for e in events if isinstance(e, ev.MissionStart))
    assert start.links == ("airsim", "airsim")
    assert all(before <= e.t_ns <= time.time_ns() for e in events)  # the server logs the wall clock


def test_a_lifetime_of_nan_is_one_line() -> None:
    # typer's range check lets nan through: the emulator served for 0 s and exited 0
    done = subprocess.run(
        [sys.executable, "-m", "dmarl", "emulate", "airsim", "--preset", "tiny", "--port", "0",
         "--lifetime", "nan"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 1, done
    assert done.stderr.strip().splitlines() == [
        "error: bad --lifetime nan: expected a number of seconds >= 0"
    ]
    assert done.stdout == ""
