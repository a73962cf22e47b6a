"""A whole recorded mission with one drone flown through pyparrot's real Bebop class over
the emulated connection (pictures rendered from the commanded pose), beside a simulated one."""

from __future__ import annotations

from pathlib import Path

from dmarl.config import DroneConfig, preset
from dmarl.drones.bebop import BebopLink, CallableFrames
from dmarl.drones.emulator import EmulatedConnection
from dmarl.drones.safety import SafeLink, SafetyLimits
from dmarl.drones.sim import SimLink
from dmarl.env import MissionEnv
from dmarl.learning.policies import load_policy
from dmarl.log import events as ev
from dmarl.log.mcap_io import RecordingWriter, open_recording
from dmarl.mission import Mission, recording_metadata
from dmarl.world.render import ViewCache
from dmarl.world.scene import build_scene
from dmarl.world.viewpoints import viewpoint_pose


def test_mission_with_an_emulated_bebop_records_and_never_sends_illegal_moves(tmp_path: Path) -> None:
    base = preset("tiny")
    cfg = base.replace(
        drones=(DroneConfig(name="drone_0", face="+x", link="bebop"), DroneConfig(name="drone_1", face="+y"))
    )
    scene = build_scene(cfg)
    views = ViewCache(cfg, scene)
    conn = EmulatedConnection()
    bebop = BebopLink(
        "drone_0",
        "+x",
        cfg.grid,
        cfg.camera,
        poses=lambda cell: viewpoint_pose(cfg, scene, "+x", cell),
        connection=conn,
        frames=CallableFrames(views.renderer.render),
    )
    links = [SafeLink(bebop, cfg.grid, SafetyLimits()), SimLink("drone_1", "+y", cfg.grid, cfg.scene, views)]
    env = MissionEnv(cfg, links=links)
    policy = load_policy("random", cfg)
    path = tmp_path / "emulated.mcap"
    try:
        with RecordingWriter(path, recording_metadata(cfg, policy)) as writer:
            result = Mission(cfg, policy, sink=writer, env=env).run(1)
    finally:
        env.close()
    assert result.status == "completed"
    steps = [e for e in open_recording(path).events() if isinstance(e, ev.Step) and e.drone == "drone_0"]
    legal_moves = [s for s in steps if not s.illegal]
    assert any(s.illegal for s in steps)  # the random policy did try to leave the grid
    moves = conn.sent("moveBy")
    climb, cell_moves = moves[0], moves[1:]  # the first moveBy climbs to the start cell
    assert climb.args["dZ"] < 0
    assert len(cell_moves) == len(legal_moves)  # illegal moves never reached the drone
    for cmd, step in zip(cell_moves, legal_moves, strict=True):
        d = {0: ("dY", -0.5), 1: ("dY", 0.5), 2: ("dZ", -0.5), 3: ("dZ", 0.5)}[step.action]
        assert abs(cmd.args[d[0]] - d[1]) < 1e-6
    start = next(e for e in open_recording(path).events() if isinstance(e, ev.MissionStart))
    assert start.links == ("bebop", "sim")
