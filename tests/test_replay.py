"""Replay: the fold reproduces a mission's derived state, what-if rewards, step selection,
the doctor's problem lists and the commands' exit codes."""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dmarl.cli import app
from dmarl.config import MissionConfig, preset
from dmarl.errors import ConfigError, RecordingError
from dmarl.log import events as ev
from dmarl.log.mcap_io import RecordingWriter, open_recording
from dmarl.replay import golden
from dmarl.replay.doctor import diagnose
from dmarl.replay.fold import MissionFold, fold_events
from dmarl.replay.replayer import Selection, replay
from dmarl.replay.whatif import parse_reward_config

GOLDEN_DIR = Path(__file__).resolve().parent.parent / "recordings" / "golden"
RANDOM = GOLDEN_DIR / "tiny_random_s2.mcap"
SWEEP = GOLDEN_DIR / "tiny_sweep_s1.mcap"
runner = CliRunner()


@pytest.fixture(scope="module")
def flown() -> tuple[MissionConfig, list[ev.Event]]:
    """A tiny random mission, flown in memory (illegal moves, revisits, two episodes)."""
    cfg = preset("tiny").replace(seed=7)
    events, _, _ = golden.fly_config(cfg, "random", 2)
    return cfg, events


def rewrite(src: Path, dst: Path, change: Callable[[ev.Event], ev.Event | None]) -> Path:
    rec = open_recording(src)
    with RecordingWriter(dst, rec.metadata, rec.attachments, fsync=False) as w:
        for e in rec.events():
            out = change(e)
            if out is not None:
                w.write(out)
                w.flush_step()
    return dst


# ----------------------------------------------------------------------------- fold


def test_fold_reproduces_the_mission_exactly(flown: tuple[MissionConfig, list[ev.Event]]) -> None:
    cfg, events = flown
    fold, steps = fold_events(cfg, events)
    assert fold.divergences == []
    logged = [e for e in events if isinstance(e, ev.Step)]
    assert [o.step for o in steps] == logged
    assert any(s.illegal for s in logged) and any(s.reward_case == "revisit" for s in logged)
    for o in steps:
        assert o.parts.reward == o.step.reward and o.parts.n_new == o.step.n_new
    ends = [e for e in events if isinstance(e, ev.EpisodeEnd)]
    assert [t.episode for t in fold.episodes] == [0, 1] and all(t.closed for t in fold.episodes)
    for end, totals in zip(ends, fold.episodes, strict=True):
        assert tuple(totals.drones[d].return_recomputed for d in end.drones) == end.returns
        assert totals.database_size == end.database_size
    # the mission-wide step timeline keeps growing across episodes
    ms = [o.mission_step for o in steps]
    assert ms == sorted(ms) and ms[-1] > max(s.step for s in logged)


def test_fold_names_each_field_it_does_not_reproduce(flown: tuple[MissionConfig, list[ev.Event]]) -> None:
    cfg, events = flown
    step = next(e for e in events if isinstance(e, ev.Step) and e.picture and e.step == 2)
    grid = next(e for e in events if isinstance(e, ev.VisitGrid) and e.step == 3)
    changed = {
        id(step): dataclasses.replace(step, n_new=step.n_new + 1, visits_before=step.visits_before + 3),
        id(grid): dataclasses.replace(grid, counts=tuple(c + 1 for c in grid.counts)),
    }
    fold, _ = fold_events(cfg, [changed.get(id(e), e) for e in events])
    found = {(d.episode, d.step, d.drone, d.event, d.field) for d in fold.divergences}
    assert (step.episode, 2, step.drone, "Step", "n_new") in found
    assert (step.episode, 2, step.drone, "Step", "visits_before") in found
    assert (grid.episode, 3, grid.drone, "VisitGrid", "counts") in found
    assert len(found) == 3


def test_fold_reports_a_missing_picture(flown: tuple[MissionConfig, list[ev.Event]]) -> None:
    cfg, events = flown
    cap = next(e for e in events if isinstance(e, ev.Capture) and e.step == 4)
    fold, steps = fold_events(cfg, [e for e in events if e is not cap])
    assert any((d.step, d.drone, d.field) == (4, cap.drone, "picture") for d in fold.divergences)
    assert len([o for o in steps if o.step.drone == cap.drone]) == len(
        [e for e in events if isinstance(e, ev.Step) and e.drone == cap.drone]
    )


# ----------------------------------------------------------------------------- what-if


def test_what_if_with_the_recordings_own_config_gives_the_logged_returns() -> None:
    rec = open_recording(RANDOM)
    res = replay(rec, reward_cfg=preset("tiny").reward)
    assert res.what_if is not None and res.what_if_changes == {}
    for row in res.what_if:
        assert row.what_if == row.logged


def test_what_if_without_the_illegal_penalty_adds_back_one_per_illegal_move() -> None:
    rec = open_recording(RANDOM)
    base = preset("tiny")
    res = replay(rec, reward_cfg=parse_reward_config({"reward": {"illegal_penalty": 0.0}}, base))
    assert res.what_if is not None
    assert res.what_if_changes == {"illegal_penalty": (-1.0, 0.0)}
    illegal = {(t.episode, d): s.illegal for t in res.episodes for d, s in t.drones.items()}
    assert sum(illegal.values()) > 0
    for row in res.what_if:
        assert row.what_if == pytest.approx(row.logged + illegal[(row.episode, row.drone)], abs=1e-12)


def test_what_if_threshold_refolds_the_database() -> None:
    rec = open_recording(SWEEP)
    base = preset("tiny")
    strict = replay(rec, reward_cfg=parse_reward_config({"hamming_threshold": 10}, base))
    loose = replay(rec, reward_cfg=parse_reward_config({"hamming_threshold": 120}, base))
    assert strict.what_if is not None and loose.what_if is not None
    logged = {(t.episode, d): s.new_features for t in strict.episodes for d, s in t.drones.items()}
    for s, lo in zip(strict.what_if, loose.what_if, strict=True):
        assert s.new_features > logged[(s.episode, s.drone)] > lo.new_features


def test_what_if_refuses_a_rule_that_changes_the_flight_and_unknown_keys() -> None:
    base = preset("tiny")
    with pytest.raises(ConfigError, match="changes the flight"):
        parse_reward_config({"reward": {"illegal_rule": "terminate"}}, base)
    with pytest.raises(ConfigError, match=r"unknown config key reward\.bogus"):
        parse_reward_config({"bogus": 1}, base)
    with pytest.raises(ConfigError, match="only the reward"):
        parse_reward_config({"reward": {"max_visit": 2}, "grid": {"rows": 4}}, base)
    # a file with another section and no [reward] said "unknown config key reward.grid"
    with pytest.raises(ConfigError, match=r"only the reward; found other keys \[grid\] \(expected"):
        parse_reward_config({"grid": {"rows": 4}}, base)


def test_replay_cli_what_if_side_by_side(tmp_path: Path) -> None:
    toml = tmp_path / "whatif.toml"
    toml.write_text('[reward]\nobjective = "paper"\n')
    res = runner.invoke(app, ["replay", str(RANDOM), "--reward-config", str(toml), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["what_if"]["changes"] == {"objective": {"recorded": "features", "what_if": "paper"}}
    rows = out["what_if"]["returns"]
    assert len(rows) == 4 and all({"return_logged", "return_what_if"} <= set(r) for r in rows)
    assert any(r["return_logged"] != r["return_what_if"] for r in rows)


# ----------------------------------------------------------------------------- selection / CLI


def test_replay_selection_shows_only_the_chosen_drone_and_steps() -> None:
    res = runner.invoke(
        app, ["replay", str(RANDOM), "--drone", "drone_1", "--start", "2", "--end", "4", "--json"]
    )
    assert res.exit_code == 0, res.output
    steps = json.loads(res.output)["steps"]
    assert len(steps) == 2 * 3
    assert {s["drone"] for s in steps} == {"drone_1"} and {s["step"] for s in steps} == {2, 3, 4}
    assert all(s["reward"] == s["reward_recomputed"] for s in steps)


def test_verify_of_a_selection_checks_only_it(tmp_path: Path) -> None:
    def change(e: ev.Event) -> ev.Event:
        if isinstance(e, ev.Step) and (e.episode, e.step, e.drone) == (0, 5, "drone_0"):
            return dataclasses.replace(e, reward=0.123)
        return e

    path = rewrite(RANDOM, tmp_path / "altered.mcap", change)
    rec = open_recording(path)
    other = replay(rec, Selection(drone="drone_1"), verify=True, rerender=False)
    assert other.verify is not None and other.verify.ok
    same = replay(rec, Selection(drone="drone_0", start=5, end=5), verify=True, rerender=False)
    assert same.verify is not None and same.verify.first is not None
    assert (same.verify.first.step, same.verify.first.field) == (5, "reward")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--drone", "drone_9"], "unknown drone 'drone_9'"),
        (["--start", "5", "--end", "2"], "--start 5 is after --end 2"),
    ],
)
def test_replay_refuses_a_bad_selection(args: list[str], message: str) -> None:
    res = runner.invoke(app, ["replay", str(RANDOM), *args])
    assert res.exit_code != 0
    assert isinstance(res.exception, ConfigError) and message in str(res.exception)


def test_replay_of_a_missing_file_is_one_line_error(tmp_path: Path) -> None:
    res = runner.invoke(app, ["replay", str(tmp_path / "nope.mcap")])
    assert res.exit_code != 0 and "not found" in str(res.exception)


# ----------------------------------------------------------------------------- doctor


def test_doctor_lists_every_problem(tmp_path: Path) -> None:
    def change(e: ev.Event) -> ev.Event | None:
        if isinstance(e, ev.Capture) and (e.episode, e.step, e.drone) == (0, 3, "drone_1"):
            return None  # a step without its picture
        if isinstance(e, ev.VisitGrid) and (e.episode, e.step, e.drone) == (1, 2, "drone_0"):
            return None  # a step without its visit grid
        if isinstance(e, ev.EpisodeEnd) and e.episode == 1:
            return None  # an episode never closed
        return e

    path = rewrite(RANDOM, tmp_path / "broken.mcap", change)
    report = diagnose(path)
    checks = [(p.check, p.message) for p in report.problems]
    assert (
        "pictures",
        "episode 0 step 3 drone drone_1: the Step took a picture but there is no Capture",
    ) in checks
    assert ("visits", "episode 1 step 2 drone drone_0: no visit grid") in checks
    assert ("episodes", "episode 1 was never closed (no EpisodeEnd)") in checks
    assert any(c == "episodes" and "MissionEnd counts 2 episodes" in m for c, m in checks)
    res = runner.invoke(app, ["doctor", str(path)])
    assert res.exit_code == 1
    assert len(report.problems) > 1 and res.output.endswith(f"\n{len(report.problems)} problems\n")


def test_doctor_reports_a_crashed_recording(tmp_path: Path) -> None:
    src = tmp_path / "crashed.mcap"
    data = SWEEP.read_bytes()
    src.write_bytes(data[: len(data) * 2 // 3])
    report = diagnose(src)
    checks = {p.check for p in report.problems}
    assert "file" in checks and "episodes" in checks
    assert any("without a summary" in p.message for p in report.problems)
    assert any("no MissionEnd" in p.message for p in report.problems)


def test_doctor_of_something_that_is_not_a_recording(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_text("hello")
    report = diagnose(p)
    assert [q.check for q in report.problems] == ["file"] and "not an MCAP file" in report.problems[0].message


def test_doctor_checks_the_attached_checkpoint(tmp_path: Path) -> None:
    src = GOLDEN_DIR / "tiny_untrained_s3.mcap"
    rec = open_recording(src)
    bad = tmp_path / "bad_ckpt.mcap"
    tampered = [(n, m, d[:-1] + bytes([d[-1] ^ 1])) for n, m, d in rec.attachments]
    with RecordingWriter(bad, rec.metadata, tampered, fsync=False) as w:
        for e in rec.events():
            w.write(e)
        w.flush_step()
    report = diagnose(bad)
    assert [p.check for p in report.problems] == ["metadata"]
    assert "policy_sha256" in report.problems[0].message
    res = runner.invoke(app, ["replay", str(bad), "--verify", "--no-render", "--json"])
    assert isinstance(res.exception, RecordingError) and "policy_sha256" in str(res.exception)
    # the library checks the hash before it runs the network, and never uses a mismatched one
    result = replay(open_recording(bad), verify=True, rerender=False)
    assert result.verify is not None and not result.verify.ok
    assert result.verify.first is not None and result.verify.first.field == "policy_sha256"
    assert result.verify.checked["probabilities"] == 0
    assert any("does not have the recorded hash: not used" in why for why in result.verify.skipped)


def test_a_checkpoint_giving_no_probabilities_is_a_divergence_not_a_crash(tmp_path: Path) -> None:
    import hashlib

    import torch

    from dmarl.learning import checkpoint as ck

    src = GOLDEN_DIR / "tiny_untrained_s3.mcap"
    rec = open_recording(src)
    net = ck.from_bytes(rec.attachments[0][2]).network
    with torch.no_grad():
        for p in net.parameters():
            p.fill_(float("nan"))
    data = ck.to_bytes(net, (2, 3), {"untrained": True})
    sha = hashlib.sha256(data).hexdigest()
    nan = tmp_path / "nan.mcap"
    with RecordingWriter(
        nan,
        {**rec.metadata, "policy_sha256": sha},
        [("policy.safetensors", "application/octet-stream", data)],
        fsync=False,
    ) as w:
        for e in rec.events():
            w.write(dataclasses.replace(e, policy_sha256=sha) if isinstance(e, ev.MissionStart) else e)
        w.flush_step()
    assert diagnose(nan).ok  # the hash matches: the recording is sound, its policy is not
    res = runner.invoke(app, ["replay", str(nan), "--verify", "--no-render", "--json"])
    assert res.exit_code == 1, res.output
    first = json.loads(res.stdout)["verify"]["first_divergence"]
    assert first["field"] == "action_probs" and "no probabilities" in first["recomputed"]


def test_fold_state_is_fresh_per_episode(flown: tuple[MissionConfig, list[ev.Event]]) -> None:
    cfg, events = flown
    fold = MissionFold(cfg)
    for e in events:
        fold.apply(e)
        if isinstance(e, ev.EpisodeStart):
            assert fold.database_size == 0
            assert all(int(st.visits.sum()) == 0 for st in fold.drones.values())
    assert fold.finish() == []


def test_the_stopped_episode_note_counts_its_steps_in_words(tmp_path: Path) -> None:
    """The doctor said 'was stopped (interrupted) after 1 steps'."""
    for stop_at, said in ((3, "after 1 step:"), (5, "after 2 steps:")):
        src = tmp_path / f"stopped_{stop_at}.mcap"
        _stopped_recording(src, stop_at)
        notes = diagnose(src).notes
        assert any(f"episode 0 was stopped (interrupted) {said}" in n for n in notes), notes


def test_doctor_and_replay_agree_on_a_copy(tmp_path: Path) -> None:
    copy = tmp_path / "copy.mcap"
    shutil.copy(SWEEP, copy)
    assert diagnose(copy).ok
    res = replay(open_recording(copy), verify=True)
    assert res.verify is not None and res.verify.ok and res.events == 38


def test_doctor_holds_a_stopped_episode_to_its_reason(tmp_path: Path) -> None:
    def stopped_first(e: ev.Event) -> ev.Event:
        return (
            dataclasses.replace(e, reason="interrupted")
            if isinstance(e, ev.EpisodeEnd) and e.episode == 0
            else e
        )

    report = diagnose(rewrite(RANDOM, tmp_path / "a.mcap", stopped_first))
    messages = [p.message for p in report.problems]
    assert (
        "episode 1 starts after episode 0 was stopped (interrupted): a stopped episode is the last one"
        in messages
    )
    assert "MissionEnd says completed, but episode 0 was stopped (interrupted)" in messages

    src = tmp_path / "stopped.mcap"
    _stopped_recording(src)
    assert diagnose(src).ok

    def unreasoned(e: ev.Event) -> ev.Event:
        return dataclasses.replace(e, reason="") if isinstance(e, ev.EpisodeEnd) else e

    report = diagnose(rewrite(src, tmp_path / "b.mcap", unreasoned))
    assert any("closes it as ended, but the last step of" in p.message for p in report.problems)


def _stopped_recording(path: Path, stop_at: int = 5) -> None:
    """A tiny mission (2 drones) stopped by Ctrl-C at the policy's ``stop_at``-th choice."""
    from dmarl.learning.policies import RandomPolicy
    from dmarl.mission import Mission, recording_metadata

    class StopAtFifth(RandomPolicy):
        calls = 0

        def act(self, agent, obs, legal, rng):  # type: ignore[no-untyped-def]
            self.calls += 1
            if self.calls == stop_at:
                raise KeyboardInterrupt
            return super().act(agent, obs, legal, rng)

    cfg = preset("tiny")
    policy = StopAtFifth()
    with (
        RecordingWriter(path, recording_metadata(cfg, policy), fsync=False) as w,
        pytest.raises(KeyboardInterrupt),
    ):
        Mission(cfg, policy, sink=w).run(1)
