"""The multi-drone scanning mission as a PettingZoo ``ParallelEnv``.

Each agent is one drone flying the grid of one face. Observation: the paper's state
(one-hot current cell + visit counts, ``dmarl.core.grid.encode_observation``); actions
Left/Right/Up/Down. All drones share one descriptor database per episode; within a step,
drones move in the order of ``possible_agents`` and each picture is checked against the
database as the drones before it left it. An illegal move (leaving the grid, or entering one
of the drone's ``no_fly`` cells) is never sent to the link: the drone stays in place, takes
no picture and earns the illegal penalty (``reward.illegal_rule = "terminate"`` also ends
its episode). A drone's episode ends once it has visited every cell it may enter
(``episode.end_when_covered``), after ``episode.max_steps`` moves, or once it has taken
``episode.max_pictures`` pictures.

Per-agent ``infos`` carry what a recorder needs: the cell, the legal mask for the next
move, the reward parts, and the ``Capture`` of the picture just taken (``None`` when none).

    from dmarl import make_env
    env = make_env("tiny")
    obs, infos = env.reset(seed=0)

Imports: numpy, gymnasium/pettingzoo (spaces, base class), dmarl.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from gymnasium import spaces
from pettingzoo import ParallelEnv

from dmarl.config import MissionConfig, preset
from dmarl.core import grid
from dmarl.core import reward as rw
from dmarl.core.geometry import Pose
from dmarl.core.grid import Cell
from dmarl.drones.link import DroneLink
from dmarl.errors import ConfigError, DroneLost
from dmarl.features.novelty import DescriptorDatabase
from dmarl.features.views import ViewIndex

U8 = npt.NDArray[np.uint8]
F32 = npt.NDArray[np.float32]


@dataclass(frozen=True, eq=False)
class CaptureInfo:
    """A picture taken during a step, with its features and their novelty.

    Compares with ``==`` field by field, arrays by value (PettingZoo's seed test compares
    infos with ``==``); not hashable, as it holds arrays.
    """

    image: U8
    pose: Pose
    variant: int
    cell: Cell
    keypoints: F32
    """(N, 4) float32: x, y, size, angle_deg."""
    descriptors: U8
    """(N, 32) uint8: 256-bit ORB descriptors."""
    new_mask: npt.NDArray[np.bool_]
    """(N,) which descriptors were new to the mission database."""
    database_size_before: int
    jpeg: bytes | None = None
    """The picture's recorded bytes when the link gave them (else the recorder encodes)."""

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CaptureInfo):
            return NotImplemented
        return all(
            _same(getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(CaptureInfo)
        )

    __hash__ = None  # type: ignore[assignment]  # holds arrays: not hashable


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and bool(np.array_equal(a, b))
        )
    return bool(a == b)


def _features(image: U8, n_features: int) -> tuple[F32, U8]:
    from dmarl.features import cv

    return cv.extract_orb(image, n_features)


class MissionEnv(ParallelEnv[str, F32, int]):  # type: ignore[misc]  # pettingzoo ships no type hints
    """A scanning mission: one agent per drone, one face each."""

    metadata: dict[str, Any] = {"name": "dmarl_mission_v0", "render_modes": []}  # noqa: RUF012 (PettingZoo API)

    def __init__(self, cfg: MissionConfig, links: Sequence[DroneLink] | None = None) -> None:
        self.cfg = cfg.validate()
        self.possible_agents = list(cfg.agents)
        self.agents: list[str] = []
        if links is None:
            links = sim_links(cfg)
        self.links: dict[str, DroneLink] = {link.name: link for link in links}
        if set(self.links) != set(self.possible_agents):
            raise ValueError("one link per configured drone is required")
        self.rows, self.cols = cfg.grid.rows, cfg.grid.cols
        n = grid.observation_size(self.rows, self.cols)
        self._obs_space = spaces.Box(0.0, 1.0, shape=(n,), dtype=np.float32)
        self._act_space = spaces.Discrete(grid.N_ACTIONS)
        self._feature_cache: dict[tuple[str, str, Cell, int], tuple[F32, U8]] = {}
        self.rng = np.random.default_rng(cfg.seed)
        self.views, self._indexed = _view_index(self.links, cfg.reward.hamming_threshold)
        self.database = DescriptorDatabase(cfg.reward.hamming_threshold, views=self.views)
        if self._indexed != set(self.possible_agents):  # pictures no known view answers for:
            self.database.warm_up()  # their scans' prices and kernels ready before the 8192nd row
        self.visits: dict[str, npt.NDArray[np.int64]] = {}
        self.cells: dict[str, Cell] = {}
        self.steps: dict[str, int] = {}
        self.starts: dict[str, Cell] = {d.name: d.start_cell(cfg.grid) for d in cfg.drones}
        self.blocked: dict[str, frozenset[Cell]] = {d.name: d.no_fly_cells(cfg.grid) for d in cfg.drones}
        self.pictures: dict[str, int] = {}
        self._unseen: dict[str, int] = {}
        """Cells outside the no-fly ones not visited yet, per drone (0: the face is covered)."""
        self.lost: dict[str, str] = {}
        """Drones lost in flight this episode (a remote agent that stopped answering) -> why:
        they leave the episode without a step; the others fly on."""
        self._taken_off = False

    # -- PettingZoo API -------------------------------------------------------------

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, F32], dict[str, dict[str, Any]]]:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self.lost = {}
        self.database = DescriptorDatabase(self.cfg.reward.hamming_threshold, views=self.views)
        infos: dict[str, dict[str, Any]] = {}
        for agent in self.agents:
            link = self.links[agent]
            if not self._taken_off:
                link.connect()
            link.takeoff(self.starts[agent])
            self.cells[agent] = self.starts[agent]
            self.visits[agent] = np.zeros((self.rows, self.cols), dtype=np.int64)
            self.steps[agent] = 0
            cap = self._capture(agent)
            self.visits[agent][self.cells[agent]] += 1
            blocked = self.blocked[agent]
            self._unseen[agent] = self.rows * self.cols - len(blocked) - (self.cells[agent] not in blocked)
            self.pictures[agent] = 1
            infos[agent] = self._info(agent, cap, None, illegal=False)
        self._taken_off = True
        return {a: self._observe(a) for a in self.agents}, infos

    def step(
        self, actions: dict[str, int]
    ) -> tuple[dict[str, F32], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict[str, Any]]]:
        obs: dict[str, F32] = {}
        rewards: dict[str, float] = {}
        terms: dict[str, bool] = {}
        truncs: dict[str, bool] = {}
        infos: dict[str, dict[str, Any]] = {}
        for agent in list(self.agents):
            action = int(actions[agent])
            cell = self.cells[agent]
            self.steps[agent] += 1
            blocked = self.blocked[agent]
            legal = grid.legal_mask(cell, self.rows, self.cols, blocked)
            visits = self.visits[agent]
            cap: CaptureInfo | None = None
            terminated = False
            if not legal[action]:
                case = "no_fly" if grid.move(cell, action) in blocked else "illegal"
                parts = rw.illegal(self.cfg.reward, int(visits[cell]), case)
                terminated = self.cfg.reward.illegal_rule == "terminate"
            else:
                try:
                    self.cells[agent] = self.links[agent].move(action)
                    target = self.cells[agent]
                    before = int(visits[target])
                    cap = self._capture(agent)
                except DroneLost as e:  # only a remote link raises it: the others fly on
                    self.lost[agent] = str(e)
                    self.steps[agent] -= 1
                    self.cells[agent] = cell
                    continue
                parts = rw.move_reward(
                    self.cfg.reward,
                    before,
                    int(cap.new_mask.sum()),
                    len(cap.descriptors),
                    cap.database_size_before,
                    self.cfg.episode.n_features,
                )
                visits[target] += 1
                if before == 0 and target not in blocked:
                    self._unseen[agent] -= 1
                self.pictures[agent] += 1
            if self.cfg.episode.end_when_covered and self._unseen[agent] == 0:  # grid.covered, counted
                terminated = True
            budget = self.cfg.episode.max_pictures
            truncated = not terminated and (
                self.steps[agent] >= self.cfg.episode.max_steps
                or (budget > 0 and self.pictures[agent] >= budget)
            )
            obs[agent] = self._observe(agent)
            rewards[agent] = parts.reward
            terms[agent] = terminated
            truncs[agent] = truncated
            infos[agent] = self._info(agent, cap, parts, illegal=not legal[action])
        self.agents = [a for a in self.agents if a in terms and not (terms[a] or truncs[a])]
        return obs, rewards, terms, truncs, infos

    def close(self) -> None:
        for link in self.links.values():
            link.close()

    # -- internals ------------------------------------------------------------------

    def _observe(self, agent: str) -> F32:
        return grid.encode_observation(
            self.cells[agent], self.visits[agent], self.cfg.reward.max_visit, self.blocked[agent]
        )

    def _info(
        self, agent: str, cap: CaptureInfo | None, parts: rw.RewardParts | None, illegal: bool
    ) -> dict[str, Any]:
        return {
            "cell": self.cells[agent],
            "legal_mask": grid.legal_mask(self.cells[agent], self.rows, self.cols, self.blocked[agent]),
            "reward_parts": parts,
            "capture": cap,
            "illegal": illegal,
            "step": self.steps[agent],
            "visits": self.visits[agent].copy(),
            "database_size": len(self.database),
        }

    def _capture(self, agent: str) -> CaptureInfo:
        link = self.links[agent]
        pic = link.capture(self.rng)
        if pic.descriptors is not None and pic.keypoints is not None:
            feats = (pic.keypoints, pic.descriptors)
        else:
            key = (link.kind, link.face, self.cells[agent], pic.variant)
            cached = self._feature_cache.get(key) if link.kind == "sim" else None
            feats = cached if cached is not None else _features(pic.image, self.cfg.episode.n_features)
            if link.kind == "sim":
                self._feature_cache[key] = feats
        kps, desc = feats
        view = None
        if self.views is not None and pic.view is not None and agent in self._indexed:
            view = self.views.register(pic.view, desc)
        before = len(self.database)
        mask = self.database.check_and_add(desc, view)
        return CaptureInfo(
            pic.image, pic.pose, pic.variant, self.cells[agent], kps, desc, mask, before, jpeg=pic.jpeg
        )


def _view_index(links: dict[str, DroneLink], threshold: int) -> tuple[ViewIndex | None, set[str]]:
    """The match tables of the links' known views, and the agents whose pictures they cover
    (links that serve known views share one index; any other picture is scanned)."""
    index: ViewIndex | None = None
    agents: set[str] = set()
    for agent, link in links.items():
        get = getattr(link, "novelty_index", None)
        mine = get(threshold) if callable(get) else None
        if mine is None:
            continue
        index = index if index is not None else mine
        if mine is index:
            agents.add(agent)
    return index, agents


def sim_links(cfg: MissionConfig) -> list[DroneLink]:
    """One link per configured drone: simulated ones share one view cache (and its view
    store); ``link = "bebop"`` drones get a Bebop 2 link and ``link = "airsim"`` drones an
    AirSim link, each behind the safety layer (geofence, watchdog, battery and altitude
    limits; see docs/hardware.md)."""
    from dmarl.world.viewcache import ViewCache

    views = ViewCache(cfg) if any(d.link == "sim" for d in cfg.drones) else None
    links: list[DroneLink] = []
    for d in cfg.drones:
        if d.link == "replay":
            raise ConfigError(
                f"drone {d.name} has link 'replay': name the recording it flies in "
                "(dmarl fly --link replay:FILE.mcap)"
            )
        if d.link == "bebop":
            from dmarl.drones.bebop import BebopLink
            from dmarl.drones.safety import SafeLink
            from dmarl.world.scene import build_scene
            from dmarl.world.viewpoints import viewpoint_pose

            scene = views.scene if views is not None else build_scene(cfg)

            def poses(cell: Cell, _face: str = d.face, _scene: Any = scene) -> Pose:
                return viewpoint_pose(cfg, _scene, _face, cell)

            bebop = BebopLink(d.name, d.face, cfg.grid, cfg.camera, poses=poses, ip_address=d.ip_address)
            links.append(SafeLink(bebop, cfg.grid, cfg.safety))
        elif d.link == "airsim":
            from dmarl.drones.airsim import AirSimLink
            from dmarl.drones.safety import SafeLink
            from dmarl.world.scene import build_scene
            from dmarl.world.viewpoints import viewpoint_pose

            scene = views.scene if views is not None else build_scene(cfg)

            def cell_pose(cell: Cell, _face: str = d.face, _scene: Any = scene) -> Pose:
                return viewpoint_pose(cfg, _scene, _face, cell)

            host, port = d.airsim_address()
            airsim = AirSimLink(
                d.name, d.face, cfg.grid, cfg.camera, poses=cell_pose, host=host, port=port,
                vehicle=d.vehicle, spawn_ned=d.spawn_ned,
            )  # fmt: skip
            links.append(SafeLink(airsim, cfg.grid, cfg.safety))
        else:
            from dmarl.drones.sim import SimLink

            assert views is not None
            links.append(SimLink(d.name, d.face, cfg.grid, cfg.scene, views))
    return links


def make_env(cfg: MissionConfig | str = "paper-boxes", *, seed: int | None = None) -> MissionEnv:
    """The PettingZoo ParallelEnv of a simulated mission (a preset name or a config)."""
    mission = preset(cfg) if isinstance(cfg, str) else cfg
    if seed is not None:
        mission = mission.replace(seed=seed)
    return MissionEnv(mission)
