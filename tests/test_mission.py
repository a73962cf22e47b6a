from __future__ import annotations

import itertools

import pytest

from dmarl.config import preset
from dmarl.learning.policies import load_policy
from dmarl.log import events as ev
from dmarl.mission import Mission


class ListSink:
    def __init__(self) -> None:
        self.events: list[ev.Event] = []
        self.flushes = 0

    def write(self, event: ev.Event) -> None:
        self.events.append(event)

    def flush_step(self) -> None:
        self.flushes += 1


def fly(policy: str, seed: int, episodes: int = 2) -> ListSink:
    cfg = preset("tiny").replace(seed=seed)
    sink = ListSink()
    Mission(cfg, load_policy(policy, cfg, seed=seed), sink=sink).run(episodes)
    return sink


@pytest.mark.parametrize("policy", ["random", "untrained"])
def test_same_config_and_seed_give_the_same_event_stream(policy: str) -> None:
    a, b = fly(policy, 5), fly(policy, 5)
    assert [ev.event_to_dict(e) for e in a.events] == [ev.event_to_dict(e) for e in b.events]
    c = fly(policy, 6)
    assert [ev.event_to_dict(e) for e in a.events] != [ev.event_to_dict(e) for e in c.events]


def test_event_stream_structure() -> None:
    sink = fly("random", 1, episodes=2)
    kinds = [type(e).__name__ for e in sink.events]
    assert kinds[0] == "MissionStart" and kinds[-1] == "MissionEnd"
    assert kinds.count("EpisodeStart") == 2 and kinds.count("EpisodeEnd") == 2
    steps = [e for e in sink.events if isinstance(e, ev.Step)]
    caps = [e for e in sink.events if isinstance(e, ev.Capture)]
    # one start picture per drone per episode + one per legal move
    assert len(caps) == 2 * 2 + sum(s.picture for s in steps)
    assert all(s.picture != s.illegal for s in steps)
    for s in steps:
        assert len(s.action_probs) == 4 and abs(sum(s.action_probs) - 1) < 1e-9
        assert -1.0 <= s.reward <= 1.0
    # every step is flushed: at most the step in flight is lost on a crash
    assert sink.flushes >= len({(s.episode, s.step) for s in steps})
    end = sink.events[-1]
    assert isinstance(end, ev.MissionEnd) and end.status == "completed" and end.steps == len(steps)


def test_progress_counts_the_steps_flown_of_those_still_possible() -> None:
    cfg = preset("tiny").replace(seed=1)
    seen: list[tuple[int, int]] = []
    result = Mission(cfg, load_policy("sweep", cfg)).run(
        2, progress=lambda done, total: seen.append((done, total))
    )
    per_episode = [max(e.lengths.values()) for e in result.episodes]  # mission steps
    flown = sum(per_episode)
    assert flown < 2 * cfg.episode.max_steps  # the sweep covers the grid early
    assert seen[-1] == (flown, flown)
    # done counts the steps flown (it jumped to the episode's max_steps at its early end), and
    # the total drops by the steps an episode did not need: never below what is done
    assert sorted({d for d, _ in seen}) == list(range(1, flown + 1))
    assert all(d <= t for d, t in seen)
    assert [t for _, t in seen] == sorted((t for _, t in seen), reverse=True)
    assert (per_episode[0], per_episode[0] + cfg.episode.max_steps) in seen


def test_a_mission_without_a_recorder_builds_no_step_events(monkeypatch: pytest.MonkeyPatch) -> None:
    """Training and evaluation fly without a recorder: they must not pay for events (JPEG
    encoding above all) that nobody writes; the results are the same as with one."""
    cfg = preset("tiny")
    recorded = Mission(cfg, load_policy("random", cfg), sink=ListSink()).run(2)

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("a step event was built without a recorder")

    for name in ("_step_event", "_capture_event", "_visit_event", "_jpeg"):
        monkeypatch.setattr(Mission, name, refuse)
    bare = Mission(cfg, load_policy("random", cfg)).run(2)
    assert [e.returns for e in bare.episodes] == [e.returns for e in recorded.episodes]
    assert bare.pictures == recorded.pictures and bare.steps == recorded.steps


def test_a_mission_given_a_clock_logs_its_times_in_order_even_when_it_goes_back() -> None:
    """Real drones log the wall clock; a clock set back (NTP) never puts the log out of order,
    and everything but the times is what the simulated clock gives."""
    cfg = preset("tiny").replace(seed=4)
    readings = iter([10**18 + 5 * 10**9, *(10**18 + (i % 7) * 10**9 for i in range(10_000))])
    sink = ListSink()
    Mission(cfg, load_policy("random", cfg, seed=4), sink=sink, clock=lambda: next(readings)).run(2)
    times = [e.t_ns for e in sink.events]
    assert times[0] == 10**18 + 5 * 10**9  # the MissionStart: when the mission began
    assert all(a <= b for a, b in itertools.pairwise(times))
    steps = [e.t_ns for e in sink.events if isinstance(e, ev.EpisodeStart | ev.EpisodeEnd | ev.MissionEnd)]
    assert len(set(steps)) == len(steps)  # each moment of the mission at its own time
    simulated = fly("random", 4)
    assert [{**ev.event_to_dict(e), "t_ns": 0} for e in sink.events] == [
        {**ev.event_to_dict(e), "t_ns": 0} for e in simulated.events
    ]
