"""Golden recordings (recordings/golden/): they stay readable, fly again event for event,
verify, and a deliberately altered copy fails naming the step that was altered.

When an upstream change (renderer, ORB, threshold, policies, reward, schema) is intended,
regenerate them with ``.venv/bin/python tools/regen_golden.py`` and commit the result.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dmarl.cli import app
from dmarl.config import from_dict
from dmarl.log import events as ev
from dmarl.log.mcap_io import RecordingWriter, open_recording
from dmarl.replay import golden
from dmarl.replay.replayer import recording_config

GOLDEN_DIR = Path(__file__).resolve().parent.parent / "recordings" / "golden"
REGEN = "regenerate them with `.venv/bin/python tools/regen_golden.py` if the change is intended"
SPECS = {s.name: s for s in golden.GOLDENS}
runner = CliRunner()


def golden_path(name: str) -> Path:
    return GOLDEN_DIR / f"{name}.mcap"


def rewrite(src: Path, dst: Path, change: Callable[[ev.Event], ev.Event | None]) -> Path:
    """A copy of a recording with each event passed through ``change`` (None drops it)."""
    rec = open_recording(src)
    with RecordingWriter(dst, rec.metadata, rec.attachments, fsync=False) as w:
        for e in rec.events():
            out = change(e)
            if out is not None:
                w.write(out)
                w.flush_step()
    return dst


@pytest.mark.parametrize("name", sorted(SPECS))
def test_golden_is_small_and_read_by_todays_reader(name: str) -> None:
    path = golden_path(name)
    assert path.stat().st_size <= 1_100_000
    rec = open_recording(path)
    assert rec.complete
    assert rec.schema_version in ev.READABLE_SCHEMA_VERSIONS
    want = golden.load_dump(path.with_suffix(".json"))
    got = golden.dump(rec)
    assert want["format"] == golden.DUMP_FORMAT
    assert got["metadata"] == want["metadata"]
    assert got["attachments"] == want["attachments"]
    diff = golden.first_difference(want["events"], got["events"])
    assert diff is None, f"{name}: today's reader reads {diff}"
    cfg = recording_config(rec)
    assert cfg.preset == "tiny" and len(cfg.drones) == 2


@pytest.mark.parametrize("name", sorted(SPECS))
def test_golden_flies_again_event_for_event(name: str) -> None:
    dump = golden.load_dump(golden_path(name).with_suffix(".json"))
    meta = dump["metadata"]
    cfg = from_dict(json.loads(meta["config_json"]))
    episodes = sum(e["type"] == "EpisodeStart" for e in dump["events"])
    events, metadata, checkpoint = golden.fly_config(cfg, meta["policy"], episodes)
    got = golden.without_versions([ev.event_to_dict(e) for e in events])
    diff = golden.first_difference(golden.without_versions(dump["events"]), got, golden.FLOWN_AGAIN_TOLERANCE)
    assert diff is None, f"{name} no longer flies the same: {diff}; {REGEN}"
    assert {k: v for k, v in metadata.items() if k != "dmarl_version"} == {
        k: v for k, v in meta.items() if k not in ("dmarl_version", "created_utc")
    }
    assert [a["sha256"] for a in dump["attachments"]] == (
        [] if checkpoint is None else [hashlib.sha256(checkpoint).hexdigest()]
    )


@pytest.mark.parametrize("name", sorted(SPECS))
def test_golden_verifies_and_passes_the_doctor(name: str) -> None:
    res = runner.invoke(app, ["replay", str(golden_path(name)), "--verify", "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.output)["verify"]
    assert report["ok"] and report["divergences"] == 0
    checked = report["checked"]
    assert checked["steps"] > 0 and checked["probabilities"] == checked["steps"]
    assert checked["pictures"] > checked["steps"] / 2 and checked["renders"] > 0
    assert report["skipped"] == []
    doc = runner.invoke(app, ["doctor", str(golden_path(name))])
    assert doc.exit_code == 0, doc.output
    assert "no problems found" in doc.output


LEGACY = GOLDEN_DIR / "legacy" / "tiny_random_s2_paper_reward.mcap"
"""A recording written before ``reward.objective`` existed (flown under the paper's reward)."""


def test_a_recording_from_before_the_objective_key_still_verifies_under_the_papers_reward() -> None:
    rec = open_recording(LEGACY)
    cfg = recording_config(rec)
    assert cfg.reward.objective == "paper"
    assert "objective" not in json.loads(rec.metadata["config_json"])["reward"]
    res = runner.invoke(app, ["replay", str(LEGACY), "--verify", "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.output)["verify"]
    assert report["ok"] and report["checked"]["rewards"] > 0 and report["checked"]["renders"] > 0
    doc = runner.invoke(app, ["doctor", str(LEGACY)])
    assert doc.exit_code == 0, doc.output


def test_a_schema_1_recording_still_opens_verifies_and_passes_the_doctor(tmp_path: Path) -> None:
    """LEGACY was written with event schema version 1 (no EpisodeEnd.reason, no data-section CRC)."""
    rec = open_recording(LEGACY)
    assert rec.schema_version == 1 and rec.complete
    ends = [e for e in rec.events() if isinstance(e, ev.EpisodeEnd)]
    assert [e.reason for e in ends] == ["", ""]  # read as episodes that ran to their end
    fixed = tmp_path / "upgraded.mcap"  # recover rewrites it in today's schema, events unchanged
    assert runner.invoke(app, ["recover", str(LEGACY), "--out", str(fixed)]).exit_code == 0
    upgraded = open_recording(fixed)
    assert upgraded.schema_version == ev.SCHEMA_VERSION
    old, new = list(rec.events()), list(upgraded.events())
    assert new[0] == dataclasses.replace(old[0], schema_version=ev.SCHEMA_VERSION) and new[1:] == old[1:]
    assert runner.invoke(app, ["doctor", str(fixed)]).exit_code == 0
    assert runner.invoke(app, ["replay", str(fixed), "--verify", "--no-render"]).exit_code == 0


def _verify_fails(path: Path) -> dict[str, object]:
    res = runner.invoke(app, ["replay", str(path), "--verify", "--json"])
    assert res.exit_code == 1, res.output
    first = json.loads(res.output)["verify"]["first_divergence"]
    assert isinstance(first, dict)
    return first


@pytest.mark.parametrize("nudge", [0.25, "one ulp"])
def test_an_altered_reward_fails_naming_its_step(tmp_path: Path, nudge: float | str) -> None:
    """Rewards are compared exactly (the same float arithmetic): a reward one unit in the
    last place off is a divergence too, so no tolerance can creep into the check."""

    def change(e: ev.Event) -> ev.Event:
        if isinstance(e, ev.Step) and (e.episode, e.step, e.drone) == (1, 4, "drone_1"):
            r = e.reward - nudge if isinstance(nudge, float) else math.nextafter(e.reward, -math.inf)
            return dataclasses.replace(e, reward=r)
        return e

    path = rewrite(golden_path("tiny_random_s2"), tmp_path / "altered.mcap", change)
    first = _verify_fails(path)
    assert (first["episode"], first["step"], first["drone"], first["field"]) == (1, 4, "drone_1", "reward")
    text = runner.invoke(app, ["replay", str(path), "--verify"])
    assert text.exit_code == 1
    assert "episode 1 step 4 drone drone_1: Step.reward" in " ".join(text.output.split())


def test_altered_descriptors_fail_naming_their_picture(tmp_path: Path) -> None:
    def change(e: ev.Event) -> ev.Event:
        if isinstance(e, ev.Capture) and (e.episode, e.step, e.drone) == (0, 2, "drone_0"):
            d = np.array(e.descriptors)
            d[0] ^= 0xFF  # one descriptor, every bit flipped
            return dataclasses.replace(e, descriptors=d)
        return e

    path = rewrite(golden_path("tiny_sweep_s1"), tmp_path / "altered.mcap", change)
    first = _verify_fails(path)
    assert (first["episode"], first["step"], first["drone"]) == (0, 2, "drone_0")
    assert first["field"] in ("descriptors", "new_mask")


def test_a_recording_whose_pictures_alone_differ_gets_a_hint(tmp_path: Path) -> None:
    """Pictures rendered elsewhere (another dmarl, another kind of CPU) fail verify on the
    pictures only; the report says what that usually means and how to check the rest."""
    from dmarl.features import cv

    def change(e: ev.Event) -> ev.Event:
        if isinstance(e, ev.Capture) and (e.episode, e.step, e.drone) == (0, 1, "drone_1"):
            return dataclasses.replace(e, jpeg=cv.encode_jpeg(cv.decode_jpeg(e.jpeg), 60))
        return e

    path = rewrite(golden_path("tiny_sweep_s1"), tmp_path / "elsewhere.mcap", change)
    res = runner.invoke(app, ["replay", str(path), "--verify", "--json"])
    assert res.exit_code == 1, res.output
    report = json.loads(res.output)["verify"]
    assert [(d["event"], d["field"]) for d in report["all_divergences"]] == [("Capture", "jpeg")]
    assert "--no-render" in report["hint"]
    text = runner.invoke(app, ["replay", str(path), "--verify"])
    assert text.exit_code == 1 and "hint: only pictures" in " ".join(text.output.split())
    assert runner.invoke(app, ["replay", str(path), "--verify", "--no-render"]).exit_code == 0

    # a changed reward is no picture matter: no hint
    def more_reward(e: ev.Event) -> ev.Event:
        return dataclasses.replace(e, reward=e.reward + 1) if isinstance(e, ev.Step) and e.step == 2 else e

    altered = rewrite(golden_path("tiny_sweep_s1"), tmp_path / "reward.mcap", more_reward)
    res = runner.invoke(app, ["replay", str(altered), "--verify", "--json"])
    assert res.exit_code == 1 and json.loads(res.output)["verify"]["hint"] is None


def test_altered_action_probabilities_fail_against_the_attached_checkpoint(tmp_path: Path) -> None:
    def change(e: ev.Event) -> ev.Event:
        if isinstance(e, ev.Step) and (e.episode, e.step, e.drone) == (0, 3, "drone_0"):
            p = list(e.action_probs)
            p[0], p[1] = p[1], p[0]
            return dataclasses.replace(e, action_probs=tuple(p))
        return e

    src = golden_path("tiny_untrained_s3")
    assert [a[0] for a in open_recording(src).attachments] == ["policy.safetensors"]
    first = _verify_fails(rewrite(src, tmp_path / "altered.mcap", change))
    assert (first["episode"], first["step"], first["drone"], first["field"]) == (
        0,
        3,
        "drone_0",
        "action_probs",
    )


def test_first_difference_names_event_and_field() -> None:
    a = [{"type": "Step", "episode": 0, "step": 3, "drone": "drone_1", "reward": 1.0, "n_new": 5}]
    b = [{"type": "Step", "episode": 0, "step": 3, "drone": "drone_1", "reward": 0.5, "n_new": 4}]
    diff = golden.first_difference(a, b)
    assert diff is not None and diff.startswith(
        "event 0 (Step, episode 0 step 3 drone_1): n_new expected 5, got 4"
    )
    assert "reward" in diff
    assert golden.first_difference(a, a) is None
    assert golden.first_difference(a, a + a) == "1 event expected, 2 got"


def test_verify_judges_novelty_through_the_known_views_and_still_catches_a_changed_mask(
    tmp_path: Path,
) -> None:
    """A simulated recording's novelty is refolded through the views' match tables (the
    fold's database has the view index) and gives the logged masks; a mask changed in
    the file, descriptors intact, is still a divergence on that path."""
    from dmarl.replay.replayer import replay

    src = golden_path("tiny_sweep_s1")
    seen: list[bool] = []
    res = replay(
        open_recording(src),
        verify=True,
        observer=lambda e, o, fold: seen.append(fold.database.views is not None),
    )
    assert res.verify is not None and res.verify.ok, res.verify.first
    assert seen and seen[-1]
    scanned = replay(open_recording(src), verify=True, rerender=False)  # no views: every picture scanned
    assert scanned.verify is not None and scanned.verify.ok
    assert [e.to_dict() for e in scanned.episodes] == [e.to_dict() for e in res.episodes]

    def change(e: ev.Event) -> ev.Event:
        if isinstance(e, ev.Capture) and (e.episode, e.step, e.drone) == (0, 2, "drone_0"):
            m = np.array(e.new_mask)
            m[0] = not m[0]
            return dataclasses.replace(e, new_mask=m)
        return e

    first = _verify_fails(rewrite(src, tmp_path / "mask.mcap", change))
    assert (first["episode"], first["step"], first["drone"], first["field"]) == (0, 2, "drone_0", "new_mask")


def _nudged_pose(by: float, where: tuple[int, int, str]) -> Callable[[ev.Event], ev.Event]:
    def change(e: ev.Event) -> ev.Event:
        if isinstance(e, ev.Capture) and (e.episode, e.step, e.drone) == where:
            t = np.array(e.pose.translation, dtype=np.float64)
            t[0] += by
            return dataclasses.replace(e, pose=dataclasses.replace(e.pose, translation=t))
        return e

    return change


def _nudged_probs(by: float, where: tuple[int, int, str]) -> Callable[[ev.Event], ev.Event]:
    def change(e: ev.Event) -> ev.Event:
        if isinstance(e, ev.Step) and (e.episode, e.step, e.drone) == where:
            p = list(e.action_probs)
            p[0] += by
            p[1] -= by
            return dataclasses.replace(e, action_probs=tuple(p))
        return e

    return change


def test_verify_absorbs_another_cpus_last_bits_and_nothing_more(tmp_path: Path) -> None:
    """Another CPU's float32 kernels and BLAS round the last bits differently (8e-9 in a
    probability, 1 ulp in a pose, measured between two machines of this project): such a
    recording still verifies; a difference a thousand times larger is a divergence."""
    sweep, untrained = golden_path("tiny_sweep_s1"), golden_path("tiny_untrained_s3")
    last_bits = rewrite(sweep, tmp_path / "pose_ulp.mcap", _nudged_pose(4e-16, (0, 2, "drone_0")))
    assert runner.invoke(app, ["replay", str(last_bits), "--verify"]).exit_code == 0
    moved = rewrite(sweep, tmp_path / "pose_um.mcap", _nudged_pose(1e-6, (0, 2, "drone_0")))
    first = _verify_fails(moved)
    assert (first["episode"], first["step"], first["drone"], first["field"]) == (0, 2, "drone_0", "pose")
    other_cpu = rewrite(untrained, tmp_path / "probs_ulp.mcap", _nudged_probs(8e-9, (0, 3, "drone_0")))
    assert runner.invoke(app, ["replay", str(other_cpu), "--verify"]).exit_code == 0
    altered = rewrite(untrained, tmp_path / "probs_1e-5.mcap", _nudged_probs(1e-5, (0, 3, "drone_0")))
    first = _verify_fails(altered)
    assert (first["episode"], first["step"], first["drone"], first["field"]) == (
        0,
        3,
        "drone_0",
        "action_probs",
    )


def test_a_golden_flown_again_compares_the_network_and_poses_to_the_last_bits_only() -> None:
    step = {
        "type": "Step",
        "episode": 0,
        "step": 3,
        "drone": "drone_1",
        "reward": 1.0,
        "action_probs": [0.25, 0.75],
    }
    cap = {
        "type": "Capture",
        "episode": 0,
        "step": 3,
        "pose": {"rotation": [[1.0, 0.0]], "translation": [2.0]},
    }
    tol = golden.FLOWN_AGAIN_TOLERANCE
    from dmarl.replay.verify import LOGP_TOLERANCE, NETWORK_TOLERANCE, POSE_TOLERANCE

    # the tolerated fields are the ones the event dicts really have, at verify's tolerances
    events = golden.load_dump(golden_path("tiny_untrained_s3").with_suffix(".json"))["events"]
    keys = {k for e in events if e["type"] in ("Step", "Capture") for k in e}
    assert set(tol) <= keys
    assert tol == {"action_probs": NETWORK_TOLERANCE, "logp": LOGP_TOLERANCE, "pose": POSE_TOLERANCE}

    def with_(e: dict[str, object], **kw: object) -> dict[str, object]:
        return {**e, **kw}

    assert (
        golden.first_difference([step], [with_(step, action_probs=[0.25 + 8e-9, 0.75 - 8e-9])], tol) is None
    )
    assert (
        golden.first_difference([step], [with_(step, action_probs=[0.25 + 8e-9, 0.75])]) is not None
    )  # exact
    far = golden.first_difference([step], [with_(step, action_probs=[0.26, 0.74])], tol)
    assert far is not None and "action_probs expected" in far
    assert golden.first_difference([step], [with_(step, action_probs=[0.25])], tol) is not None
    # any other field, a float included, must be equal exactly
    diff = golden.first_difference([step], [with_(step, reward=1.0 + 1e-12)], tol)
    assert diff is not None and "reward expected" in diff
    ulp = {"rotation": [[1.0, 2e-16]], "translation": [2.0 + 4e-16]}
    assert golden.first_difference([cap], [with_(cap, pose=ulp)], tol) is None
    moved = {"rotation": [[1.0, 0.0]], "translation": [2.0 + 1e-6]}
    assert golden.first_difference([cap], [with_(cap, pose=moved)], tol) is not None
    assert golden.first_difference([cap], [{k: v for k, v in cap.items() if k != "pose"}], tol) is not None
