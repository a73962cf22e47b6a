"""One pass over a recording: fold it, optionally verify it and refold it under a what-if
reward config, and hand every event to an observer (the Rerun stream of ``--rate``).

This is what ``dmarl replay`` runs. ``replay(rec, ...)`` returns a :class:`ReplayResult`:
the folded steps of the selection (drone and step range), the per-episode totals, the
what-if returns, and the :class:`VerifyReport` whose ``divergences`` are in event order (the
first one is the first place the recording does not reproduce).

Imports: stdlib, numpy, dmarl (the verify oracles import torch / the renderer lazily).
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from dmarl.config import MissionConfig, RewardConfig, from_recorded_dict
from dmarl.errors import CacheError, ConfigError, DmarlError, RecordingError
from dmarl.log import events as ev
from dmarl.log.mcap_io import Recording
from dmarl.replay.fold import Divergence, EpisodeTotals, MissionFold, StepOutcome
from dmarl.replay.verify import PolicyOracle, RenderOracle, SourceOracle
from dmarl.replay.whatif import WhatIfRow, reward_changes, what_if_rows


def recording_config(rec: Recording) -> MissionConfig:
    """The mission config a recording was flown with (from its metadata)."""
    raw = rec.metadata.get("config_json")
    if not raw:
        raise RecordingError(
            f"{rec.path} has no config_json in its metadata: expected the mission's full config"
        )
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as e:
        raise RecordingError(f"{rec.path}: config_json in its metadata is not JSON ({e})") from None
    if not isinstance(data, dict):
        raise RecordingError(f"{rec.path}: config_json in its metadata is not a JSON object")
    try:
        return from_recorded_dict(data)
    except ConfigError as e:
        raise RecordingError(
            f"{rec.path}: the config in its metadata is not valid for this dmarl ({e})"
        ) from None


@dataclass(frozen=True)
class Selection:
    """Which steps a replay shows and verifies: one drone or all, a step range or all.

    Steps are numbered within each episode (0 is the start picture). The state is always
    folded from the first event; the selection only narrows what is reported.
    """

    drone: str | None = None
    start: int | None = None
    end: int | None = None

    def check(self, cfg: MissionConfig) -> Selection:
        if self.drone is not None and self.drone not in cfg.agents:
            raise ConfigError(
                f"unknown drone {self.drone!r}: the recording's drones are {', '.join(cfg.agents)}"
            )
        if self.start is not None and self.end is not None and self.start > self.end:
            raise ConfigError(f"--start {self.start} is after --end {self.end}: expected start <= end")
        return self

    @property
    def everything(self) -> bool:
        return self.drone is None and self.start is None and self.end is None

    def covers(self, drone: str, step: int) -> bool:
        if self.drone is not None and drone and drone != self.drone:
            return False
        if step < 0:  # episode totals and mission-wide checks belong to a whole selection only
            return self.start is None and self.end is None
        return (self.start is None or step >= self.start) and (self.end is None or step <= self.end)


@dataclass
class VerifyReport:
    """What ``--verify`` checked and every divergence it found, in event order."""

    divergences: list[Divergence] = field(default_factory=list)
    checked: dict[str, int] = field(
        default_factory=lambda: {
            "steps": 0,
            "rewards": 0,
            "pictures": 0,
            "probabilities": 0,
            "renders": 0,
            "computed": 0,
            "source_pictures": 0,
        }
    )
    """What was checked: ``renders`` the distinct views reproduced, ``computed`` how many of
    them were rendered and described in this run (the others were read back from the view
    store), ``source_pictures`` the pictures checked against a source recording's."""
    skipped: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.divergences

    @property
    def first(self) -> Divergence | None:
        return self.divergences[0] if self.divergences else None

    @property
    def hint(self) -> str | None:
        """What a failure that only the rendered pictures show usually means, or None."""
        pictures = {"jpeg", "keypoints", "descriptors"}
        if not self.divergences or self.checked["renders"] == 0 or self.checked["source_pictures"]:
            return None
        if not all(d.event == "Capture" and d.field in pictures for d in self.divergences):
            return None
        return (
            "only pictures or their features differ from this machine's renders, everything else "
            "reproduces: a recording made by another dmarl version, or on a machine whose OpenCV "
            "rounds ORB differently (an x86 CPU without AVX2, possibly ARM), gives this; --no-render checks "
            "the rest alone (docs/world.md, 'The same pictures on every CPU')"
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "checked": dict(self.checked),
            "skipped": list(self.skipped),
            "divergences": len(self.divergences),
            "first_divergence": None if self.first is None else self.first.to_dict(),
            "all_divergences": [d.to_dict() for d in self.divergences[:100]],
            "hint": self.hint,
        }


@dataclass
class ReplayResult:
    cfg: MissionConfig
    links: tuple[str, ...]
    events: int
    steps: list[StepOutcome]
    """Folded steps inside the selection."""
    episodes: list[EpisodeTotals]
    what_if: list[WhatIfRow] | None
    what_if_changes: dict[str, tuple[Any, Any]]
    verify: VerifyReport | None
    wall_s: float
    log_s: float
    """Log-time span of the recording, seconds."""


Observer = Callable[[ev.Event, list[StepOutcome], MissionFold], None]


def replay(
    rec: Recording,
    selection: Selection | None = None,
    *,
    verify: bool = False,
    rerender: bool = True,
    reward_cfg: RewardConfig | None = None,
    observer: Observer | None = None,
    progress: Callable[[int], None] | None = None,
) -> ReplayResult:
    """Fold ``rec`` once; see the module doc. ``rerender=False`` skips re-rendering."""
    t = time.perf_counter()
    cfg = recording_config(rec)
    sel = (selection or Selection()).check(cfg)
    fold = MissionFold(cfg, check=verify)
    alt = MissionFold(cfg, reward_cfg=reward_cfg, check=False) if reward_cfg is not None else None
    report = VerifyReport() if verify else None
    policy: PolicyOracle | None = None
    render: RenderOracle | None = None
    source: SourceOracle | None = None
    links: tuple[str, ...] = ()
    if report is not None:
        policy, why, problems = PolicyOracle.from_recording(cfg, rec.metadata, rec.attachments)
        report.divergences.extend(problems)
        if why:
            report.skipped.append(why)
    starts = {d.name: d.start_cell(cfg.grid) for d in cfg.drones}
    steps: list[StepOutcome] = []
    seen = 0
    first_t: int | None = None
    last_t = 0
    n = 0
    for event in rec.events():
        n += 1
        first_t = event.t_ns if first_t is None else first_t
        last_t = event.t_ns
        if isinstance(event, ev.MissionStart):
            links = tuple(event.links)
            if report is not None and rerender:
                if links and all(k == "sim" for k in links):
                    render = RenderOracle(cfg)
                    _known_views(fold, render)
                elif links and all(k == "replay" for k in links):
                    source, why_not = SourceOracle.from_metadata(rec.metadata)
                    if why_not:
                        report.skipped.append(why_not)
                elif rerender:
                    report.skipped.append("not a simulated recording: pictures not re-rendered")
            elif report is not None:
                report.skipped.append("pictures: not re-rendered (--no-render)")
        outcomes = fold.apply(event)
        if alt is not None:
            alt.apply(event)
        if report is not None:
            _oracles(event, report, sel, policy, render, starts, source)
            report.divergences.extend(d for d in fold.divergences[seen:] if sel.covers(d.drone, d.step))
            seen = len(fold.divergences)
        for o in outcomes:
            if sel.covers(o.step.drone, o.step.step):
                steps.append(o)
                if report is not None:
                    report.checked["steps"] += 1
                    report.checked["rewards"] += 1
        if observer is not None:
            observer(event, outcomes, fold)
        if progress is not None:
            progress(n)
    for o in fold.finish():
        if sel.covers(o.step.drone, o.step.step):
            steps.append(o)
    if report is not None:
        report.divergences.extend(d for d in fold.divergences[seen:] if sel.covers(d.drone, d.step))
        if render is not None:
            report.checked["renders"] = render.rendered
            report.checked["computed"] = min(render.rendered, render.views.extractions)
        if source is not None:
            report.checked["source_pictures"] = source.checked
    whatif = None
    if alt is not None:
        alt.finish()
        whatif = [r for r in what_if_rows(alt.episodes) if sel.drone is None or r.drone == sel.drone]
    if render is not None:
        # the views' match tables, computed once, kept for the next verification; a store
        # that cannot take them (a full disk) costs the next one time, not this one its answer
        with contextlib.suppress(CacheError):
            render.views.flush()
    return ReplayResult(
        cfg=cfg,
        links=links,
        events=n,
        steps=steps,
        episodes=fold.episodes,
        what_if=whatif,
        what_if_changes=reward_changes(cfg.reward, reward_cfg) if reward_cfg is not None else {},
        verify=report,
        wall_s=time.perf_counter() - t,
        log_s=(last_t - (first_t or 0)) / 1e9,
    )


def _known_views(fold: MissionFold, render: RenderOracle) -> None:
    """Let the fold judge a simulated recording's novelty through the match tables of the
    views the render oracle reproduces (in the view store after a first verify): each
    picture's view is registered with the descriptors the simulator gives it, and the fold's
    database takes the table path only where the recorded descriptors are exactly those."""
    views = render.views
    index = views.novelty_index(fold.reward_cfg.hamming_threshold)

    def view_of(c: ev.Capture) -> int | None:
        try:
            shot = views.shot(c.face, (c.row, c.col), c.variant)
        except (ConfigError, ValueError):  # no view of this mission: the capture is scanned
            return None
        return index.register(shot.key, shot.descriptors)

    fold.use_known_views(index, view_of)


def _oracles(
    event: ev.Event,
    report: VerifyReport,
    sel: Selection,
    policy: PolicyOracle | None,
    render: RenderOracle | None,
    starts: dict[str, tuple[int, int]],
    source: SourceOracle | None = None,
) -> None:
    if isinstance(event, ev.EpisodeStart) and policy is not None:
        policy.reset(dict(starts))
    elif isinstance(event, ev.Step) and policy is not None and sel.covers(event.drone, event.step):
        try:
            report.divergences.extend(policy.check(event))
        except DmarlError as e:
            report.divergences.append(
                Divergence(event.episode, event.step, event.drone, "action_probs", "logged", str(e), "Step")
            )
        report.checked["probabilities"] += 1
    elif isinstance(event, ev.Capture) and sel.covers(event.drone, event.step):
        report.checked["pictures"] += 1
        if render is not None:
            report.divergences.extend(render.check(event))
        if source is not None:
            report.divergences.extend(source.check(event))


def event_total(rec: Recording) -> int:
    """How many events the recording holds (for a progress bar; an estimate after a crash)."""
    from dmarl.log.schema import split_topic

    total = 0
    for topic, count in rec.message_counts.items():
        parsed = split_topic(topic)
        if parsed is None:
            total += 0 if topic == "/tf" else count
        elif parsed[1] in ("features", "step", "visits"):
            total += count
    return total
