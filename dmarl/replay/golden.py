"""Golden recordings: small recorded missions, committed with a normalised JSON dump of each,
that pin the whole pipeline down (renderer, ORB, novelty threshold, policies, reward,
recording format).

``GOLDENS`` names them; ``fly(spec)`` flies one (the events, in memory); ``record(spec, dir)``
writes ``<name>.mcap`` and ``<name>.json``; ``dump(rec)`` is the normalised form of a
recording (metadata without its creation time, attachments by hash, every event as
``dmarl.log.events.event_to_dict``); ``first_difference`` names the first event and field
where two event lists differ (for a flight flown again, maybe on another CPU: the network's
probabilities and the poses to their last bits, :data:`FLOWN_AGAIN_TOLERANCE`).
``tools/regen_golden.py`` regenerates the files; the tests read them with today's reader,
fly them again and verify them.

Imports: stdlib, dmarl (the mission controller, the recorder, verify's tolerances).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dmarl.config import MissionConfig, preset
from dmarl.log import events as ev
from dmarl.replay.verify import LOGP_TOLERANCE, NETWORK_TOLERANCE, POSE_TOLERANCE
from dmarl.words import counted

DUMP_FORMAT = "dmarl-golden-dump/1"
VOLATILE_METADATA = ("created_utc",)
"""Metadata that differs between two flights of the same mission (left out of dumps)."""
VERSION_FIELDS = ("dmarl_version",)
"""Fields that change with every release: compared when reading a golden, not when flying it again."""


@dataclass(frozen=True)
class GoldenSpec:
    name: str
    preset: str
    policy: str
    seed: int
    episodes: int

    def config(self) -> MissionConfig:
        return preset(self.preset).replace(seed=self.seed)


GOLDENS: tuple[GoldenSpec, ...] = (
    GoldenSpec("tiny_sweep_s1", "tiny", "sweep", 1, 1),
    GoldenSpec("tiny_random_s2", "tiny", "random", 2, 2),
    GoldenSpec("tiny_untrained_s3", "tiny", "untrained", 3, 1),
)
"""The committed goldens: a deterministic survey, a random walk with illegal moves and
revisits over two episodes, and a network policy (its checkpoint attached)."""


class _ListSink:
    def __init__(self) -> None:
        self.events: list[ev.Event] = []

    def write(self, event: ev.Event) -> None:
        self.events.append(event)

    def flush_step(self) -> None:
        pass


def fly_config(
    cfg: MissionConfig, policy_name: str, episodes: int
) -> tuple[list[ev.Event], dict[str, str], bytes | None]:
    """(events, metadata, checkpoint) of a simulated mission flown in memory."""
    from dmarl.learning.policies import load_policy
    from dmarl.mission import Mission, recording_metadata

    policy = load_policy(policy_name, cfg, seed=cfg.seed)
    sink = _ListSink()
    Mission(cfg, policy, sink=sink).run(episodes)
    return sink.events, recording_metadata(cfg, policy), policy.checkpoint


def fly(spec: GoldenSpec) -> list[ev.Event]:
    """The events of a golden mission, flown now."""
    return fly_config(spec.config(), spec.policy, spec.episodes)[0]


def record(spec: GoldenSpec, directory: Path) -> tuple[Path, Path]:
    """Fly ``spec`` into ``directory/<name>.mcap`` (replacing it) and write its dump."""
    from dmarl.learning.policies import load_policy
    from dmarl.log.mcap_io import RecordingWriter, open_recording
    from dmarl.mission import Mission, recording_metadata

    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{spec.name}.mcap"
    cfg = spec.config()
    policy = load_policy(spec.policy, cfg, seed=cfg.seed)
    attachments = (
        []
        if policy.checkpoint is None
        else [("policy.safetensors", "application/octet-stream", policy.checkpoint)]
    )
    part = path.with_name(path.name + ".part")
    part.unlink(missing_ok=True)
    with RecordingWriter(part, recording_metadata(cfg, policy), attachments, fsync=False) as writer:
        Mission(cfg, policy, sink=writer).run(spec.episodes)
    part.replace(path)
    dump_path = path.with_suffix(".json")
    dump_path.write_text(format_dump(dump(open_recording(path))), encoding="utf-8")
    return path, dump_path


def dump(rec: Any) -> dict[str, Any]:
    """The normalised JSON form of an opened recording (see the module doc)."""
    return {
        "format": DUMP_FORMAT,
        "schema_version": rec.schema_version,
        "metadata": {k: v for k, v in sorted(rec.metadata.items()) if k not in VOLATILE_METADATA},
        "attachments": [
            {"name": n, "media_type": m, "size": len(d), "sha256": hashlib.sha256(d).hexdigest()}
            for n, m, d in rec.attachments
        ],
        "events": [ev.event_to_dict(e) for e in rec.events()],
    }


def format_dump(d: dict[str, Any]) -> str:
    """JSON text of a dump with one event per line (small, readable diffs)."""
    head = {k: v for k, v in d.items() if k != "events"}
    lines = [json.dumps(e, sort_keys=True, separators=(",", ":")) for e in d["events"]]
    text = json.dumps(head, indent=1, sort_keys=True)[:-2]
    return text + ',\n "events": [\n' + ",\n".join(lines) + "\n ]\n}\n"


def load_dump(path: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    return data


def without_versions(events: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Event dicts with the release-dependent fields blanked (for flying a golden again)."""
    return [{k: ("*" if k in VERSION_FIELDS else v) for k, v in e.items()} for e in events]


FLOWN_AGAIN_TOLERANCE: dict[str, float] = {
    "action_probs": NETWORK_TOLERANCE,
    "logp": LOGP_TOLERANCE,
    "pose": POSE_TOLERANCE,
}
"""For a golden flown again, possibly on another CPU: the fields whose numbers may differ in
the last bits there, and by how much (the same as ``dmarl replay --verify``'s
``NETWORK_TOLERANCE`` and ``POSE_TOLERANCE``: float32 network kernels, BLAS and vectorised
trigonometry round differently on another CPU). Everything else must be equal."""


def _close(a: Any, b: Any, tol: float) -> bool:
    """Equal structure, numbers within ``tol`` of each other (bools and other values equal)."""
    if isinstance(a, bool) or isinstance(b, bool):
        return bool(a == b)
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b or abs(a - b) <= tol
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y, tol) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], tol) for k in a)
    return bool(a == b)


def first_difference(
    expected: Sequence[dict[str, Any]],
    got: Sequence[dict[str, Any]],
    tolerance: dict[str, float] | None = None,
) -> str | None:
    """Where two event-dict lists first differ ("event 12 (Step, episode 0 step 3 drone_1): reward ..."),
    None when they are equal. ``tolerance``: fields whose numbers may differ by up to so much
    (:data:`FLOWN_AGAIN_TOLERANCE` for a flight flown again); every other field exactly."""
    tol = tolerance or {}

    def same(a: dict[str, Any], b: dict[str, Any], k: str) -> bool:
        if k in tol and k in a and k in b:
            return _close(a[k], b[k], tol[k])
        return bool(a.get(k) == b.get(k)) and (k in a) == (k in b)

    for i, (a, b) in enumerate(zip(expected, got, strict=False)):
        if a == b or all(same(a, b, k) for k in set(a) | set(b)):
            continue
        where = f"event {i} ({a.get('type')}"
        if "episode" in a:
            where += f", episode {a['episode']}"
        if "step" in a:
            where += f" step {a['step']}"
        if "drone" in a:
            where += f" {a['drone']}"
        where += ")"
        keys = [k for k in sorted(set(a) | set(b)) if not same(a, b, k)]
        k = keys[0]
        return f"{where}: {k} expected {str(a.get(k))[:80]}, got {str(b.get(k))[:80]}" + (
            f" (and {', '.join(keys[1:])})" if len(keys) > 1 else ""
        )
    if len(expected) != len(got):
        return f"{counted(len(expected), 'event')} expected, {len(got)} got"
    return None
