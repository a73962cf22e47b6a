"""The mission controller (the paper's central server): flies episodes with one shared
policy and turns every step into events for the recorder.

It holds the policy, the environment (which holds the drone links and the shared
descriptor database) and, optionally, a recording writer. Simulated time is a
deterministic clock, so a simulated mission is a function of (config, seed, policy); a
flight of real drones is given the wall clock (``clock``), so that its log times say when
each picture came in.

Stops. The events of a step are held until the step is done and then written and made
durable together, with Ctrl-C and SIGTERM held meanwhile (``dmarl.stopping``), so the file
never holds part of a step. However ``run`` ends (completed, Ctrl-C, SIGTERM, a drone that
cannot be reached or stops answering, an error), it closes an open episode with the true
totals of the steps recorded and the reason (``EpisodeEnd.reason``), lands every drone, and
writes the MissionEnd with the true counts and the status; a stop caused by an error is
also a Fault event. Then the exception goes on to the caller.

Imports: numpy, dmarl (the writer is passed in; this module does no file I/O itself).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from dmarl import __version__
from dmarl.config import MissionConfig, to_dict
from dmarl.core import grid
from dmarl.core.policy import ActionChoice, Policy
from dmarl.env import CaptureInfo, MissionEnv
from dmarl.errors import LinkError, SafetyViolation
from dmarl.log import events as ev
from dmarl.log.closing import Tally
from dmarl.stopping import as_stop, signals_held, sigterm_raises, stop_reason

STEP_NS = 2_000_000_000
"""Simulated duration of one mission step (every drone moves once), nanoseconds."""

Clock = Callable[[], int]
"""Nanoseconds since 1970 (``time.time_ns``): the log time of a flight of real drones."""


class EventSink(Protocol):
    def write(self, event: ev.Event) -> None: ...

    def flush_step(self) -> None: ...


class _StepSink:
    """Holds a step's events until ``flush_step``, then writes them all to ``sink`` and makes
    them durable with Ctrl-C and SIGTERM held; folds what it wrote into ``tally``."""

    def __init__(self, sink: EventSink | None) -> None:
        self.sink = sink
        self.tally = Tally()
        self._pending: list[ev.Event] = []

    def write(self, event: ev.Event) -> None:
        self._pending.append(event)

    def flush_step(self) -> None:
        if self.sink is None:  # nothing is written: no half-written step to guard against
            for event in self._pending:
                self.tally.feed(event)
            self._pending.clear()
            return
        with signals_held():
            for event in self._pending:
                self.sink.write(event)
                self.tally.feed(event)
            self._pending.clear()
            self.sink.flush_step()

    def discard(self) -> None:
        """Drop the step in flight (a stop loses at most that step, as a kill does)."""
        self._pending.clear()


@dataclass
class Trajectory:
    """One drone's episode, as on-policy learning needs it."""

    observations: list[npt.NDArray[np.float32]] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    probs: list[tuple[float, float, float, float]] = field(default_factory=list)
    logps: list[float] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    illegal_steps: list[bool] = field(default_factory=list)
    """Whether each move was refused (off the grid or into a no-fly cell)."""
    illegal: int = 0
    no_fly: int = 0
    """Illegal moves that were into a no-fly cell (the rest left the grid)."""
    pictures: int = 0
    new_features: int = 0


@dataclass
class EpisodeResult:
    episode: int
    trajectories: dict[str, Trajectory]
    coverage: dict[str, float]
    database_size: int
    pictures: int
    visits: dict[str, npt.NDArray[np.int64]] = field(default_factory=dict)
    """Each drone's visit counts at the end of the episode."""

    @property
    def new_features(self) -> int:
        """Distinct new descriptors the episode found (every drone's, one database)."""
        return sum(t.new_features for t in self.trajectories.values())

    @property
    def returns(self) -> dict[str, float]:
        return {a: float(sum(t.rewards)) for a, t in self.trajectories.items()}

    @property
    def lengths(self) -> dict[str, int]:
        return {a: len(t.actions) for a, t in self.trajectories.items()}


@dataclass
class MissionResult:
    episodes: list[EpisodeResult]
    status: str
    wall_s: float

    @property
    def steps(self) -> int:
        return sum(sum(e.lengths.values()) for e in self.episodes)

    @property
    def pictures(self) -> int:
        return sum(e.pictures for e in self.episodes)

    @property
    def new_features(self) -> int:
        return sum(t.new_features for e in self.episodes for t in e.trajectories.values())


def policy_sha256(policy: Policy) -> str:
    data = policy.checkpoint
    return hashlib.sha256(data).hexdigest() if data is not None else ""


def recording_metadata(cfg: MissionConfig, policy: Policy) -> dict[str, str]:
    """The metadata record of a recording: enough for it to explain itself."""
    return {
        "schema_version": str(ev.SCHEMA_VERSION),
        "dmarl_version": __version__,
        "preset": cfg.preset,
        "seed": str(cfg.seed),
        "config_json": json.dumps(to_dict(cfg), sort_keys=True),
        "policy": policy.name,
        "policy_sha256": policy_sha256(policy),
        "agents": ",".join(cfg.agents),
        "links": ",".join(d.link for d in cfg.drones),
        "reward_existing": cfg.reward.existing,
        "hamming_threshold": str(cfg.reward.hamming_threshold),
    }


class Mission:
    """Flies ``episodes`` episodes of ``cfg`` with ``policy``, sending events to ``sink``."""

    def __init__(
        self,
        cfg: MissionConfig,
        policy: Policy,
        sink: EventSink | None = None,
        env: MissionEnv | None = None,
        t0_ns: int = 0,
        clock: Clock | None = None,
    ) -> None:
        self.cfg = cfg
        self.policy = policy
        self.sink: _StepSink = _StepSink(sink)
        self.env = env if env is not None else MissionEnv(cfg)
        seeds = np.random.SeedSequence(cfg.seed).spawn(2)
        self.env.rng = np.random.default_rng(seeds[0])
        self.policy_rng = np.random.default_rng(seeds[1])
        self.clock = clock
        """None: the simulated clock (log time ``t0_ns`` + STEP_NS a step, so a simulated
        mission is a function of its inputs); else the log time is when things happened:
        a step's events carry the time its pictures came in."""
        self.t_ns = t0_ns if clock is None else clock()
        self._jpeg_cache: dict[tuple[str, tuple[int, int], int], bytes] = {}
        self._faces = {d.name: d.face for d in cfg.drones}
        self.result: MissionResult | None = None
        """What ``run`` flew, set however it ended (also when it raises)."""
        self.landing_failures: dict[str, str] = {}
        """Drone -> why its landing failed, after ``run`` (each is a Fault event too)."""

    @property
    def recorded(self) -> Tally:
        """What the events written so far add up to (episodes closed, steps, pictures)."""
        return self.sink.tally

    # -- events ---------------------------------------------------------------------

    def _tick(self) -> None:
        """Move the log time on: STEP_NS (the simulated clock), or to the clock's time, never
        back and always on by at least 1 ns (a clock set back keeps the log in order)."""
        if self.clock is None:
            self.t_ns += STEP_NS
        else:
            self.t_ns = max(self.t_ns + 1, self.clock())

    def _emit(self, event: ev.Event) -> None:
        self.sink.write(event)

    def _jpeg(self, agent: str, cap: CaptureInfo) -> bytes:
        if cap.jpeg is not None:
            return cap.jpeg
        from dmarl.features import cv

        key = (self._faces[agent], cap.cell, cap.variant)
        kind = self.env.links[agent].kind
        data = self._jpeg_cache.get(key) if kind == "sim" else None
        if data is None:
            data = cv.encode_jpeg(cap.image, self.cfg.camera.jpeg_quality)
            if kind == "sim":
                self._jpeg_cache[key] = data
        return data

    def _capture_event(self, agent: str, episode: int, step: int, cap: CaptureInfo) -> ev.Capture:
        cam = self.cfg.camera
        return ev.Capture(
            t_ns=self.t_ns,
            drone=agent,
            episode=episode,
            step=step,
            face=self._faces[agent],
            row=cap.cell[0],
            col=cap.cell[1],
            variant=cap.variant,
            jpeg=self._jpeg(agent, cap),
            width=int(cap.image.shape[1]),
            height=int(cap.image.shape[0]),
            fx=cam.fx,
            fy=cam.fy,
            cx=cam.cx,
            cy=cam.cy,
            pose=cap.pose,
            keypoints=cap.keypoints,
            descriptors=cap.descriptors,
            new_mask=cap.new_mask,
        )

    def _visit_event(
        self, agent: str, episode: int, step: int, visits: npt.NDArray[np.int64]
    ) -> ev.VisitGrid:
        return ev.VisitGrid(
            t_ns=self.t_ns,
            drone=agent,
            episode=episode,
            step=step,
            rows=self.cfg.grid.rows,
            cols=self.cfg.grid.cols,
            counts=tuple(int(v) for v in visits.reshape(-1)),
        )

    def _step_event(
        self,
        agent: str,
        episode: int,
        obs: npt.NDArray[np.float32],
        choice: ActionChoice,
        legal: tuple[bool, ...],
        before: grid.Cell,
        info: dict[str, Any],
        reward: float,
        terminated: bool,
        truncated: bool,
    ) -> ev.Step:
        parts = info["reward_parts"]
        cap = info["capture"]
        return ev.Step(
            t_ns=self.t_ns,
            drone=agent,
            episode=episode,
            step=info["step"],
            observation=tuple(float(x) for x in obs),
            action=choice.action,
            action_probs=choice.probs,
            logp=choice.logp,
            legal_mask=tuple(legal),
            cell_before=before,
            cell_after=info["cell"],
            illegal=bool(info["illegal"]),
            picture=cap is not None,
            reward=reward,
            reward_case=parts.case,
            visits_before=parts.visits_before,
            n_descriptors=0 if cap is None else len(cap.descriptors),
            n_new=parts.n_new,
            n_existing=parts.n_existing,
            terminated=terminated,
            truncated=truncated,
        )

    def start(self) -> None:
        # the config's JSON and the policy's hash are for a recorder; without one (training
        # rollouts) nothing reads them, and they cost more than a step
        meta = (
            recording_metadata(self.cfg, self.policy)
            if self.sink.sink is not None
            else {"config_json": "", "policy_sha256": ""}
        )
        self._emit(
            ev.MissionStart(
                t_ns=self.t_ns,
                schema_version=ev.SCHEMA_VERSION,
                dmarl_version=__version__,
                preset=self.cfg.preset,
                seed=self.cfg.seed,
                config_json=meta["config_json"],
                policy=self.policy.name,
                policy_sha256=meta["policy_sha256"],
                agents=self.cfg.agents,
                links=tuple(self.env.links[a].kind for a in self.cfg.agents),
            )
        )

    def finish(self, status: str) -> None:
        """Close an open episode (stopped for ``status``), then write the MissionEnd."""
        with signals_held():
            if self.clock is not None:
                self._tick()
            closing = self.sink.tally.close_episode("" if status == "completed" else status, self.t_ns)
            if closing is not None:
                self._emit(closing)
                self.sink.flush_step()
            self._emit(self.sink.tally.mission_end(status, self.t_ns))
            self.sink.flush_step()

    # -- flying ---------------------------------------------------------------------

    def run_episode(self, episode: int, on_step: Callable[[], None] | None = None) -> EpisodeResult:
        env = self.env
        obs, infos = env.reset()
        if self.clock is not None:
            self._tick()  # take-off and the start pictures took real time
        self.policy.reset(dict(env.starts))
        trajs = {a: Trajectory() for a in env.possible_agents}
        pictures = 0
        recording = self.sink.sink is not None  # step events are built only for a recorder
        self._emit(
            ev.EpisodeStart(
                t_ns=self.t_ns,
                episode=episode,
                cells=tuple(v for a in env.possible_agents for v in env.starts[a]),
            )
        )
        for agent in env.possible_agents:
            cap = infos[agent]["capture"]
            assert cap is not None
            pictures += 1
            trajs[agent].pictures += 1
            trajs[agent].new_features += int(cap.new_mask.sum())
            if recording:
                self._emit(self._capture_event(agent, episode, 0, cap))
                self._emit(self._visit_event(agent, episode, 0, infos[agent]["visits"]))
        if self.sink is not None:
            self.sink.flush_step()
        legal = {a: infos[a]["legal_mask"] for a in env.agents}
        while env.agents:
            self._tick()
            choices = {a: self.policy.act(a, obs[a], legal[a], self.policy_rng) for a in env.agents}
            before = {a: env.cells[a] for a in env.agents}
            acting = list(env.agents)
            next_obs, rewards, terms, truncs, infos = env.step({a: c.action for a, c in choices.items()})
            if self.clock is not None:
                self._tick()  # the moves and pictures took real time
            for agent in acting:
                if agent not in infos:  # lost in flight (a remote agent stopped answering)
                    self._emit(
                        ev.Fault(t_ns=self.t_ns, drone=agent, kind="link_lost", message=env.lost[agent])
                    )
                    continue
                info, choice, traj = infos[agent], choices[agent], trajs[agent]
                cap = info["capture"]
                traj.observations.append(obs[agent])
                traj.actions.append(choice.action)
                traj.probs.append(choice.probs)
                traj.logps.append(choice.logp)
                traj.rewards.append(rewards[agent])
                traj.illegal_steps.append(bool(info["illegal"]))
                traj.illegal += int(info["illegal"])
                traj.no_fly += int(info["reward_parts"].case == "no_fly")
                step = info["step"]
                if recording:
                    self._emit(
                        self._step_event(
                            agent,
                            episode,
                            obs[agent],
                            choice,
                            legal[agent],
                            before[agent],
                            info,
                            float(rewards[agent]),
                            bool(terms[agent]),
                            bool(truncs[agent]),
                        )
                    )
                if cap is not None:
                    pictures += 1
                    traj.pictures += 1
                    traj.new_features += int(cap.new_mask.sum())
                    if recording:
                        self._emit(self._capture_event(agent, episode, step, cap))
                if recording:
                    self._emit(self._visit_event(agent, episode, step, info["visits"]))
                legal[agent] = info["legal_mask"]
            obs = next_obs
            if self.sink is not None:
                self.sink.flush_step()
            if on_step is not None:
                on_step()
        coverage = {a: grid.coverage(env.visits[a], env.blocked[a]) for a in env.possible_agents}
        visits = {a: env.visits[a].copy() for a in env.possible_agents}
        result = EpisodeResult(episode, trajs, coverage, len(env.database), pictures, visits)
        self._tick()
        self._emit(
            ev.EpisodeEnd(
                t_ns=self.t_ns,
                episode=episode,
                drones=tuple(env.possible_agents),
                returns=tuple(result.returns[a] for a in env.possible_agents),
                lengths=tuple(result.lengths[a] for a in env.possible_agents),
                coverage=tuple(coverage[a] for a in env.possible_agents),
                pictures=pictures,
                database_size=len(env.database),
                reason="link_lost" if env.lost else "",
            )
        )
        if self.sink is not None:
            self.sink.flush_step()
        return result

    def run(self, episodes: int, progress: Callable[[int, int], None] | None = None) -> MissionResult:
        """Fly ``episodes`` episodes; however it ends, every drone lands and the recording is
        closed (see the module docstring). ``progress(done, total)`` counts mission steps:
        those flown, of those the mission may still fly (``max_steps`` an episode to come; an
        episode that ends early takes its unflown steps off the total, so the bar does not sit
        low and jump at its end)."""
        t = time.perf_counter()
        results: list[EpisodeResult] = []
        per = self.cfg.episode.max_steps
        done, total = [0], [episodes * per]

        def on_step() -> None:
            done[0] += 1
            if progress is not None:
                progress(done[0], total[0])

        status = "failed"
        with sigterm_raises():
            try:
                self.start()
                self.sink.flush_step()  # the MissionStart is durable before any drone is contacted
                for e in range(episodes):
                    before = done[0]
                    results.append(self.run_episode(e, on_step))
                    if self.env.lost:  # an episode that lost a drone is the mission's last
                        status = "link_lost"
                        break
                    total[0] -= per - (done[0] - before)  # the steps it did not need
                    if progress is not None:
                        progress(done[0], total[0])
                else:
                    status = "completed"
            except BaseException as exc:
                stop = as_stop(exc)
                status = self._stopped_by(stop if stop is not None else exc)
                if stop is not None and stop is not exc:
                    raise stop from None  # a stop Python wrapped: the caller sees the stop itself
                raise
            finally:
                self.sink.discard()
                again = self._land_all()
                self.finish(status)
                self.result = MissionResult(results, status, time.perf_counter() - t)
                if again is not None:  # a second Ctrl-C cut the landings short: the recording is closed
                    raise again
        return self.result

    def _stopped_by(self, exc: BaseException) -> str:
        """The MissionEnd status a stop by ``exc`` means; a Fault event for an error."""
        if isinstance(exc, KeyboardInterrupt):  # Ctrl-C or SIGTERM: the operator's stop, no fault
            return stop_reason(exc)
        drone = next((a for a in self.cfg.agents if str(exc).startswith(f"{a}:")), "")
        if isinstance(exc, LinkError) and not isinstance(exc, SafetyViolation):
            kind, status = "link_lost", "link_lost"
        else:
            kind, status = ("safety" if isinstance(exc, SafetyViolation) else "error"), "failed"
        message = str(exc) if isinstance(exc, LinkError) else f"{type(exc).__name__}: {exc}"
        self.sink.discard()
        with signals_held():
            self._emit(ev.Fault(t_ns=self.t_ns, drone=drone, kind=kind, message=message))
            self.sink.flush_step()
        return status

    def _land_all(self) -> KeyboardInterrupt | None:
        """Land every drone at once; a Fault event for each landing that failed (or that a
        Ctrl-C or SIGTERM cut short: that stop is returned, to be raised once the recording
        is closed)."""
        from dmarl.drones.safety import land_all

        stops: list[KeyboardInterrupt] = []
        for name, failure in land_all(self.env.links, stops=stops).items():
            if failure is not None:
                self.landing_failures[name] = failure
                self._emit(ev.Fault(t_ns=self.t_ns, drone=name, kind="land", message=failure))
        return stops[0] if stops else None


def summary_dict(cfg: MissionConfig, result: MissionResult) -> dict[str, Any]:
    """The short summary ``dmarl fly`` prints."""
    last = result.episodes[-1] if result.episodes else None
    return {
        "drones": list(cfg.agents),
        "episodes": len(result.episodes),
        "steps": result.steps,
        "pictures": result.pictures,
        "new_features": result.new_features,
        "coverage": {}
        if last is None
        else {cfg.drones[i].face: last.coverage[a] for i, a in enumerate(cfg.agents)},
        "status": result.status,
        "wall_s": round(result.wall_s, 3),
    }
