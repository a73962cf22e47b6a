"""Events, their protobuf/JSON forms, and the crash-safe MCAP recorder, reader and recover."""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

from dmarl.core.geometry import Pose, quat_xyzw_to_matrix, rotation_about
from dmarl.errors import RecordingError
from dmarl.log import schema as wire
from dmarl.log.events import (
    SCHEMA_VERSION,
    Capture,
    EpisodeEnd,
    EpisodeStart,
    Event,
    Fault,
    MissionEnd,
    MissionStart,
    Step,
    VisitGrid,
    event_from_dict,
    event_to_dict,
)
from dmarl.log.mcap_io import (
    NotDmarlRecording,
    NothingToRecover,
    NotMcapFile,
    RecordingNotFound,
    RecordingWriter,
    TruncatedRecording,
    UnsupportedSchemaVersion,
    metadata_for,
    open_recording,
    recover,
    summarize,
)

REPO = Path(__file__).resolve().parents[1]

# ----------------------------------------------------------------------------- strategies

names = st.from_regex(r"[a-z][a-z0-9_]{0,7}", fullmatch=True).filter(lambda s: s != "dmarl")
t_ns = st.integers(0, 2**63 - 1)
i64 = st.integers(-(2**63), 2**63 - 1)
u32 = st.integers(0, 2**32 - 1)
real = st.floats(allow_nan=False, allow_infinity=False)
text = st.text(max_size=12)
small = st.integers(0, 40)


@st.composite
def poses(draw: st.DrawFn) -> Pose:
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)), dtype=np.float64)
    if np.linalg.norm(q) < 1e-3:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    t = draw(st.lists(st.floats(-100, 100), min_size=3, max_size=3))
    return Pose(quat_xyzw_to_matrix(q), np.array(t))


@st.composite
def captures(draw: st.DrawFn, drone: st.SearchStrategy[str] = names) -> Capture:
    n = draw(st.integers(0, 24))
    f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
    return Capture(
        t_ns=draw(t_ns),
        drone=draw(drone),
        episode=draw(i64),
        step=draw(i64),
        face=draw(text),
        row=draw(i64),
        col=draw(i64),
        variant=draw(i64),
        jpeg=draw(st.binary(max_size=64)),
        width=draw(st.integers(1, 2**32 - 1)),
        height=draw(st.integers(1, 2**32 - 1)),
        fx=draw(real),
        fy=draw(real),
        cx=draw(real),
        cy=draw(real),
        pose=draw(poses()),
        keypoints=draw(hnp.arrays(np.float32, (n, 4), elements=f32)),
        descriptors=draw(hnp.arrays(np.uint8, (n, 32))),
        new_mask=draw(hnp.arrays(np.bool_, (n,))),
    )


@st.composite
def visit_grids(draw: st.DrawFn) -> VisitGrid:
    rows, cols = draw(st.integers(1, 5)), draw(st.integers(1, 5))
    return VisitGrid(
        draw(t_ns), draw(names), draw(u32), draw(u32), rows, cols,
        tuple(draw(st.lists(u32, min_size=rows * cols, max_size=rows * cols))),
    )  # fmt: skip


def _pair(ints: st.SearchStrategy[int]) -> st.SearchStrategy[tuple[int, int]]:
    return st.tuples(ints, ints)


def _flatten(cells: list[tuple[int, int]]) -> tuple[int, ...]:
    return tuple(v for cell in cells for v in cell)


steps = st.builds(
    Step,
    t_ns=t_ns, drone=names, episode=i64, step=i64,
    observation=st.lists(real, max_size=12).map(tuple), action=i64,
    action_probs=st.lists(real, max_size=4).map(tuple), logp=real,
    legal_mask=st.lists(st.booleans(), max_size=4).map(tuple),
    cell_before=_pair(i64), cell_after=_pair(i64), illegal=st.booleans(), picture=st.booleans(),
    reward=real, reward_case=text, visits_before=i64, n_descriptors=i64, n_new=i64, n_existing=i64,
    terminated=st.booleans(), truncated=st.booleans(),
)  # fmt: skip


@st.composite
def mission_starts(draw: st.DrawFn) -> MissionStart:
    agents = tuple(draw(st.lists(names, max_size=4)))
    return MissionStart(
        draw(t_ns), draw(i64), draw(text), draw(text), draw(i64), draw(text), draw(text), draw(text),
        agents, tuple(draw(text) for _ in agents),
    )  # fmt: skip


@st.composite
def episode_ends(draw: st.DrawFn) -> EpisodeEnd:
    n = draw(st.integers(0, 4))
    return EpisodeEnd(
        draw(t_ns), draw(i64), tuple(draw(names) for _ in range(n)), tuple(draw(real) for _ in range(n)),
        tuple(draw(i64) for _ in range(n)), tuple(draw(real) for _ in range(n)), draw(i64), draw(i64),
    )  # fmt: skip


events = st.one_of(
    mission_starts(),
    st.builds(EpisodeStart, t_ns=t_ns, episode=i64, cells=st.lists(_pair(i64), max_size=3).map(_flatten)),
    captures(),
    steps,
    visit_grids(),
    episode_ends(),
    st.builds(Fault, t_ns=t_ns, drone=text, kind=text, message=text),
    st.builds(MissionEnd, t_ns=t_ns, status=st.sampled_from(["completed", "interrupted", "failed"]),
              episodes=i64, steps=i64, pictures=i64),
)  # fmt: skip


def roundtrip_protobuf(event: Event) -> list[Event]:
    """event -> protobuf bytes (as written) -> events, through the decoder the reader uses."""
    dec = wire.EventDecoder()
    out = []
    for topic, msg in wire.encode(event):
        got = dec.feed(topic, type(msg).DESCRIPTOR.full_name, event.t_ns, 7, msg.SerializeToString())
        if got is not None:
            out.append(got)
    return out


# ----------------------------------------------------------------------------- sample missions

RNG_SEED = 1234


def _capture(rng: np.random.Generator, t: int, drone: str, episode: int, step: int, n: int = 40) -> Capture:
    return Capture(
        t, drone, episode, step, "+x", step % 3, step % 2, step % 4,
        b"\xff\xd8" + rng.bytes(300), 160, 120, 125.0, 125.0, 80.0, 60.0,
        Pose(rotation_about([0.2, 1.0, 0.1], 0.1 * step), np.array([1.0, 0.5 * step, 1.2])),
        rng.random((n, 4), dtype=np.float32) * 100, rng.integers(0, 256, (n, 32), dtype=np.uint8),
        rng.random(n) < 0.4,
    )  # fmt: skip


def _step(t: int, drone: str, episode: int, step: int, picture: bool = True) -> Step:
    return Step(
        t, drone, episode, step, (0.0, 1.0, 0.5), step % 4, (0.1, 0.2, 0.3, 0.4), -1.2, (True,) * 4,
        (1, 0), (1, 1), not picture, picture, 0.75, "revisit" if picture else "illegal", 1, 40, 30, 40,
        False, False,
    )  # fmt: skip


def _grid(t: int, drone: str, episode: int, step: int) -> VisitGrid:
    return VisitGrid(t, drone, episode, step, 2, 3, tuple((step + i) % 3 for i in range(6)))


def mission_groups(n_steps: int = 5, drones: tuple[str, ...] = ("drone_0", "drone_1")) -> list[list[Event]]:
    """A small mission as the controller writes it: one list of events per flush_step."""
    rng = np.random.default_rng(RNG_SEED)
    start = MissionStart(0, SCHEMA_VERSION, "0.1.0", "tiny", 3, '{"preset": "tiny"}', "random", "ab" * 32,
                         drones, ("sim",) * len(drones))  # fmt: skip
    first: list[Event] = [start, EpisodeStart(0, 0, tuple(v for _ in drones for v in (1, 0)))]
    for d in drones:
        first += [_capture(rng, 0, d, 0, 0), _grid(0, d, 0, 0)]
    groups = [first]
    for s in range(1, n_steps + 1):
        t = s * 2_000_000_000
        g: list[Event] = []
        for d in drones:
            picture = s % 4 != 3  # every 4th step is an illegal move: no picture
            g.append(_step(t, d, 0, s, picture))
            if picture:
                g.append(_capture(rng, t, d, 0, s))
            g.append(_grid(t, d, 0, s))
        groups.append(g)
    t_end, k = (n_steps + 1) * 2_000_000_000, len(drones)
    caps = [e for g in groups for e in g if isinstance(e, Capture)]
    last = _grid(0, "", 0, n_steps).counts
    coverage = sum(c > 0 for c in last) / len(last)
    new = sum(int(c.new_mask.sum()) for c in caps)
    groups.append([  # the totals the controller writes: returns, lengths, coverage, pictures, database
        EpisodeEnd(t_end, 0, drones, (0.75 * n_steps,) * k, (n_steps,) * k, (coverage,) * k, len(caps), new),
        Fault(t_end, drones[0], "land", "simulated fault"),
        MissionEnd(t_end, "completed", 1, n_steps * len(drones), len(caps)),
    ])  # fmt: skip
    return groups


def write_groups(path: Path, groups: list[list[Event]], **kw: object) -> list[int]:
    """Write a mission; returns the bytes on disk after creation and after each flush."""
    start = groups[0][0]
    assert isinstance(start, MissionStart)
    meta = metadata_for(start, created_utc="2026-01-01T00:00:00Z")
    att = [("policy.safetensors", "application/octet-stream", b"\x00weights" * 50)]
    with RecordingWriter(path, meta, att, **kw) as w:  # type: ignore[arg-type]
        offsets = [w.bytes_on_disk]
        for g in groups:
            for e in g:
                w.write(e)
            w.flush_step()
            offsets.append(w.bytes_on_disk)
    return offsets


def chunk_ends(path: Path) -> list[int]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        return sorted(c.chunk_start_offset + c.chunk_length for c in summary.chunk_indexes)


@pytest.fixture(scope="module")
def mission(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[list[Event]], list[int]]:
    path = tmp_path_factory.mktemp("mission") / "mission.mcap"
    groups = mission_groups()
    write_groups(path, groups)
    return path, groups, chunk_ends(path)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    yield tmp_path_factory.mktemp("scratch")


def _fresh(directory: Path, name: str) -> Path:
    return Path(tempfile.mkdtemp(dir=directory)) / name


def flat(groups: list[list[Event]]) -> list[Event]:
    return [e for g in groups for e in g]


# ----------------------------------------------------------------------------- events


@settings(max_examples=150, deadline=None)
@given(events)
def test_every_event_survives_protobuf_and_json(event: Event) -> None:
    assert roundtrip_protobuf(event) == [event]
    back = event_from_dict(json.loads(json.dumps(event_to_dict(event))))
    assert back == event
    assert type(back) is type(event)


@given(captures())
def test_capture_json_keeps_array_dtypes_and_descriptors_compact(c: Capture) -> None:
    d = event_to_dict(c)
    assert all(isinstance(h, str) and len(h) == 64 for h in d["descriptors"])
    back = event_from_dict(d)
    assert isinstance(back, Capture)
    dtypes = (back.keypoints.dtype, back.descriptors.dtype, back.new_mask.dtype)
    assert dtypes == (np.dtype(np.float32), np.dtype(np.uint8), np.dtype(np.bool_))


def test_events_coerce_numpy_values_and_freeze_arrays() -> None:
    s = _step(np.int64(5), "d", np.int32(0), 1)  # type: ignore[arg-type]
    s2 = Step(**{**s.__dict__, "observation": np.array([0.0, 1.0, 0.5], dtype=np.float32)})
    assert s2 == s and hash(s2) == hash(s)
    assert type(s.t_ns) is int and type(s2.observation[0]) is float
    c = _capture(np.random.default_rng(0), 0, "d", 0, 1, n=3)
    assert not c.descriptors.flags.writeable
    with pytest.raises(ValueError, match=r"shape \(n, 32\)"):
        Capture(**{**c.__dict__, "descriptors": np.zeros((3, 16), np.uint8)})
    with pytest.raises(ValueError, match="rows"):
        Capture(**{**c.__dict__, "new_mask": np.zeros(2, bool)})
    with pytest.raises(ValueError, match="not one of"):
        MissionEnd(0, "crashed", 0, 0, 0)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="expected an integer"):
        Step(**{**s.__dict__, "action": 1.5})


def test_event_from_dict_rejects_bad_input_with_a_recording_error() -> None:
    d = event_to_dict(_step(0, "d", 0, 1))
    with pytest.raises(RecordingError, match="unknown event type 'Jump'"):
        event_from_dict({**d, "type": "Jump"})
    with pytest.raises(RecordingError, match=r"missing fields \['reward'\]"):
        event_from_dict({k: v for k, v in d.items() if k != "reward"})
    with pytest.raises(RecordingError, match="bad Step event"):
        event_from_dict({**d, "cell_after": [1, 2, 3]})


def test_schema_names_and_messages_follow_the_fields() -> None:
    assert wire.message_name(Capture) == "dmarl.Features"
    names_ = [f.name for f in wire.message_class(Step).DESCRIPTOR.fields]
    assert names_ == [f.name for f in __import__("dataclasses").fields(Step)]
    feats = [f.name for f in wire.message_class(Capture).DESCRIPTOR.fields]
    assert feats == ["t_ns", "drone", "episode", "step", "face", "row", "col", "variant", "n", "pose",
                     "keypoints", "descriptors", "new_mask"]  # fmt: skip
    c = _capture(np.random.default_rng(0), 5, "drone_0", 0, 1)
    assert wire.schema_names(c) == (
        "foxglove.CompressedImage",
        "foxglove.CameraCalibration",
        "foxglove.PoseInFrame",
        "foxglove.FrameTransform",
        "dmarl.Features",
    )
    assert wire.schema_names(_grid(0, "d", 0, 0)) == ("foxglove.Grid",)


def test_visit_grid_is_drawn_with_row_0_at_the_top() -> None:
    g = VisitGrid(0, "d", 2, 3, 2, 3, (1, 2, 3, 4, 5, 6))  # row 0 = (1, 2, 3)
    grid = wire.to_grid(g)
    cells = np.frombuffer(grid.data, dtype="<u4").reshape(2, 3, 3)  # [data row, col, field]
    # Foxglove draws data row k at y = k (up): data row 0 is the bottom, so it holds row 1
    assert cells[0, :, 0].tolist() == [4, 5, 6] and cells[1, :, 0].tolist() == [1, 2, 3]
    assert (cells[..., 1] == 2).all() and (cells[..., 2] == 3).all()
    assert [f.name for f in grid.fields] == ["visits", "episode", "step"]
    assert (grid.column_count, grid.row_stride, grid.cell_stride, grid.frame_id) == (3, 36, 12, "d/grid")


# ----------------------------------------------------------------------------- write / read


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(st.tuples(st.one_of(events, captures(st.sampled_from(["a", "b"]))), st.booleans()), max_size=12)
)
def test_written_events_read_back_identical(scratch: Path, stream: list[tuple[Event, bool]]) -> None:
    stream = sorted(stream, key=lambda x: x[0].t_ns)
    path = _fresh(scratch, "rec.mcap")
    with RecordingWriter(path, {"preset": "p"}, fsync=False) as w:
        for e, flush in stream:
            w.write(e)
            if flush:
                w.flush_step()
    rec = open_recording(path)
    assert rec.complete
    assert list(rec.events()) == [e for e, _ in stream]
    written = [t for e, _ in stream for t in wire.topics_of(e)]
    assert summarize(rec)["channels"] == {t: written.count(t) for t in sorted(set(written))}


def test_recording_explains_itself(mission: tuple[Path, list[list[Event]], list[int]]) -> None:
    path, groups, _ = mission
    rec = open_recording(path)
    assert rec.complete and rec.schema_version == SCHEMA_VERSION
    assert rec.metadata["preset"] == "tiny" and rec.metadata["seed"] == "3"
    assert (
        rec.metadata["policy_sha256"] == "ab" * 32 and rec.metadata["created_utc"] == "2026-01-01T00:00:00Z"
    )
    assert rec.attachments == [("policy.safetensors", "application/octet-stream", b"\x00weights" * 50)]
    assert list(rec.events()) == flat(groups)
    assert rec.channels["/drone_0/image"] == "foxglove.CompressedImage"
    assert rec.channels["/tf"] == "foxglove.FrameTransform"
    assert rec.channels["/drone_1/visits"] == "foxglove.Grid"
    s = summarize(rec)
    assert (s["steps"], s["pictures"], s["episodes"], s["faults"]) == (10, 10, 1, 1)
    assert s["drones"] == ["drone_0", "drone_1"] and s["status"] == "completed" and s["complete"]
    assert s["duration_s"] == pytest.approx(12.0) and s["size_bytes"] == path.stat().st_size
    assert s["seed"] == 3 and json.loads(json.dumps(s))["seed"] == 3  # a number, as evaluate --json gives


def test_inspect_gives_no_seed_for_metadata_that_holds_none() -> None:
    from dmarl.log.summary import _seed

    assert [_seed(raw) for raw in ("7", "", "-1", "1.5", "x", "\u0661")] == [7, None, None, None, None, None]


def test_an_independent_decoder_reads_every_channel(
    mission: tuple[Path, list[list[Event]], list[int]],
) -> None:
    path, groups, _ = mission
    cap = next(e for e in flat(groups) if isinstance(e, Capture) and e.step == 1)
    seen: dict[str, set[str]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        assert all(
            ch.schema_id != 0 and ch.message_encoding == "protobuf" for ch in summary.channels.values()
        )
        for schema, channel, message, msg in reader.iter_decoded_messages():
            assert schema is not None and schema.encoding == "protobuf"
            seen.setdefault(channel.topic, set()).add(schema.name)
            mine = (
                channel.topic.startswith("/drone_0/")
                or getattr(msg, "child_frame_id", "") == "drone_0/camera"
            )
            if message.log_time != cap.t_ns or not mine:
                continue
            if schema.name == "foxglove.CompressedImage":
                assert (msg.format, msg.frame_id, msg.data) == ("jpeg", "drone_0/camera", cap.jpeg)
            elif schema.name == "foxglove.CameraCalibration":
                assert list(msg.K) == [125.0, 0, 80.0, 0, 125.0, 60.0, 0, 0, 1]
                assert (msg.width, msg.height, msg.distortion_model, list(msg.D)) == (
                    160,
                    120,
                    "plumb_bob",
                    [0.0] * 5,
                )
            elif schema.name in ("foxglove.PoseInFrame", "foxglove.FrameTransform"):
                q = msg.pose.orientation if hasattr(msg, "pose") else msg.rotation
                t = msg.pose.position if hasattr(msg, "pose") else msg.translation
                np.testing.assert_allclose(
                    quat_xyzw_to_matrix(np.array([q.x, q.y, q.z, q.w])), cap.pose.rotation, atol=1e-12
                )
                np.testing.assert_allclose([t.x, t.y, t.z], cap.pose.translation)
                assert (msg.parent_frame_id if hasattr(msg, "parent_frame_id") else msg.frame_id) == "world"
            elif schema.name == "dmarl.Features":
                assert msg.n == 40 and msg.descriptors == cap.descriptors.tobytes()
                assert msg.new_mask == np.packbits(cap.new_mask).tobytes()
    assert seen == {topic: {name} for topic, name in open_recording(path).channels.items()}
    assert seen["/drone_0/step"] == {"dmarl.Step"} and seen["/dmarl/mission"] == {"dmarl.MissionStart"}
    assert set(seen) >= {
        "/drone_1/image",
        "/drone_1/calibration",
        "/drone_1/pose",
        "/drone_1/features",
        "/tf",
    }


# ----------------------------------------------------------------------------- crashes


@settings(max_examples=60, deadline=None)
@given(cut=st.integers(0, 2**40))
def test_a_truncated_recording_yields_a_prefix_of_whole_steps(
    mission: tuple[Path, list[list[Event]], list[int]], scratch: Path, cut: int
) -> None:
    path, groups, ends = mission
    data = path.read_bytes()
    cut %= len(data) + 1
    cut_path = _fresh(scratch, "cut.mcap")
    cut_path.write_bytes(data[:cut])
    assert len(ends) == len(groups)  # one chunk per flush_step
    try:
        rec = open_recording(cut_path)
    except TruncatedRecording as e:
        assert cut < ends[0] and "\n" not in str(e)
        return
    whole = sum(end <= cut for end in ends)  # chunks that are entirely on disk
    expected = flat(groups[:whole])
    assert list(rec.events()) == expected
    assert rec.complete == (cut == len(data))
    if not rec.complete:
        assert summarize(rec)["steps"] == sum(isinstance(e, Step) for e in expected)
    out = _fresh(scratch, "recovered.mcap")
    if whole == 0:  # metadata and attachments only: no step, no picture
        with pytest.raises(NothingToRecover, match="nothing to recover"):
            recover(cut_path, out)
        assert not out.exists()
        return
    report = recover(cut_path, out)
    assert cut_path.read_bytes() == data[:cut]  # the source is never modified
    fixed = open_recording(out)
    assert fixed.complete and fixed.attachments == rec.attachments
    assert {k: v for k, v in fixed.metadata.items()} == rec.metadata
    got = list(fixed.events())
    if whole == len(groups):
        assert got == expected and not report.mission_end_added
        return
    n_steps = sum(isinstance(e, Step) for e in expected)
    n_pics = sum(isinstance(e, Capture) for e in expected)
    assert got[: len(expected)] == expected
    added = got[len(expected) :]
    assert added[-1] == MissionEnd(expected[-1].t_ns, "killed", 1, n_steps, n_pics)
    assert report.mission_end_added and (report.steps, report.captures) == (n_steps, n_pics)
    if whole < len(groups) - 1:  # the episode was open: closed with the totals of what was kept
        closing = added[0]
        assert isinstance(closing, EpisodeEnd) and closing.reason == "killed" and len(added) == 2
        kept = whole - 1  # mission steps kept
        assert closing.lengths == (kept, kept)
        assert closing.pictures == n_pics
        assert closing.database_size == sum(int(e.new_mask.sum()) for e in expected if isinstance(e, Capture))
        assert closing.returns == (0.75 * kept,) * 2
    assert not report.dropped_partial  # with a chunk per flush there is never a partial step
    assert fixed.other_metadata["dmarl.recovery"]["source"] == "cut.mcap"


def test_a_stopped_episode_is_closed_with_the_totals_the_controller_writes(
    mission: tuple[Path, list[list[Event]], list[int]], tmp_path: Path
) -> None:
    path, groups, ends = mission
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: ends[-2]])  # every step, not the EpisodeEnd
    recover(cut, tmp_path / "fixed.mcap")
    closing = [e for e in open_recording(tmp_path / "fixed.mcap").events() if isinstance(e, EpisodeEnd)]
    written = groups[-1][0]
    assert isinstance(written, EpisodeEnd)
    assert closing == [dataclasses.replace(written, t_ns=groups[-2][-1].t_ns, reason="killed")]


@settings(max_examples=60, deadline=None)
@given(cut=st.integers(0, 2**40))
def test_a_step_split_over_chunks_is_dropped_whole_after_a_crash(scratch: Path, cut: int) -> None:
    groups = mission_groups(n_steps=3)
    path = _fresh(scratch, "split.mcap")
    write_groups(path, groups, chunk_limit_bytes=512, fsync=False)  # a chunk every message or two
    data = path.read_bytes()
    cut = cut % (len(data) - 64)  # a crash: the summary never made it
    path.write_bytes(data[:cut])
    try:
        rec = open_recording(path)
    except TruncatedRecording:
        return
    got = list(rec.events())
    written = flat(groups)
    assert got == written[: len(got)]
    pictures = {(e.drone, e.episode, e.step) for e in got if isinstance(e, Capture)}
    stepped = {(e.drone, e.episode, e.step) for e in got if isinstance(e, Step) and e.picture}
    assert stepped <= pictures  # every kept Step with picture=True has its Capture
    assert {p for p in pictures if p[2] > 0} <= stepped  # and no picture of a lost step
    assert {(e.drone, e.step) for e in got if isinstance(e, Step | Capture)} <= {
        (e.drone, e.step) for e in got if isinstance(e, VisitGrid)
    }  # and every kept step has its visit grid
    out = _fresh(scratch, "split_fixed.mcap")
    if not any(isinstance(e, Step | Capture) for e in got):
        with pytest.raises(NothingToRecover):
            recover(path, out)
        return
    report = recover(path, out)
    fixed = list(open_recording(out).events())
    added = int(report.episode_closed is not None) + report.mission_end_added
    assert fixed[: len(got)] == got and len(fixed) == len(got) + added
    assert report.steps == sum(isinstance(e, Step) for e in got)
    assert report.dropped_partial == (report.dropped_events > 0)


@pytest.mark.parametrize("capture_first", [False, True])
def test_a_partial_step_at_any_chunk_boundary_is_dropped(tmp_path: Path, capture_first: bool) -> None:
    groups = mission_groups(n_steps=3)
    if capture_first:  # the controller may write a step's Capture before its Step
        for g in groups:
            for i in range(len(g) - 1):
                if isinstance(g[i], Step) and isinstance(g[i + 1], Capture):
                    g[i], g[i + 1] = g[i + 1], g[i]
    path = tmp_path / "split.mcap"
    write_groups(path, groups, chunk_limit_bytes=512, fsync=False)
    data, written = path.read_bytes(), flat(groups)
    dropped = []
    for end in chunk_ends(path):
        cut = tmp_path / f"cut{end}.mcap"
        cut.write_bytes(data[:end])
        got = list(open_recording(cut).events())
        assert got == written[: len(got)]
        pictures = {(e.drone, e.step) for e in got if isinstance(e, Capture) and e.step > 0}
        assert pictures == {(e.drone, e.step) for e in got if isinstance(e, Step) and e.picture}
        if not any(isinstance(e, Step | Capture) for e in got):
            continue
        report = recover(cut, tmp_path / f"fixed{end}.mcap")
        dropped.append(report.dropped_events)
    assert any(dropped)  # some boundaries did fall inside a step


_KILLED_WRITER = """
import os, signal, sys
import numpy as np
sys.path.insert(0, {tests!r})
from test_log import mission_groups, metadata_for
from dmarl.log.mcap_io import RecordingWriter
groups = mission_groups(n_steps=4)
w = RecordingWriter({path!r}, metadata_for(groups[0][0]), [("policy.bin", "application/octet-stream", b"p")])
for g in groups[:4]:
    for e in g:
        w.write(e)
    w.flush_step()
for e in groups[4]:
    w.write(e)  # the step in flight: written, never flushed
os.kill(os.getpid(), signal.SIGKILL)
"""


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_a_sigkilled_writer_loses_only_the_step_in_flight(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    script = _KILLED_WRITER.format(tests=str(REPO / "tests"), path=str(path))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(script)], env=env, capture_output=True, timeout=120
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    rec = open_recording(path)
    assert not rec.complete
    groups = mission_groups(n_steps=4)
    assert list(rec.events()) == flat(groups[:4])
    report = recover(path, tmp_path / "fixed.mcap")
    assert report.steps == 3 * 2 and report.mission_end_added and not report.source_complete
    assert open_recording(tmp_path / "fixed.mcap").complete


def test_recover_copies_a_complete_recording_unchanged(
    mission: tuple[Path, list[list[Event]], list[int]], tmp_path: Path
) -> None:
    path, groups, _ = mission
    before = hashlib.sha256(path.read_bytes()).hexdigest()
    report = recover(path, tmp_path / "copy.mcap")
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before
    assert report.source_complete and not report.mission_end_added and report.lost_bytes == 0
    assert list(open_recording(tmp_path / "copy.mcap").events()) == flat(groups)
    with pytest.raises(RecordingError, match="already exists"):
        recover(path, tmp_path / "copy.mcap")
    with pytest.raises(RecordingError, match="other than"):
        recover(path, path)


def test_recover_never_writes_over_a_file_another_process_made(
    mission: tuple[Path, list[list[Event]], list[int]], tmp_path: Path
) -> None:
    path, _, _ = mission
    out = tmp_path / "fixed.mcap"
    theirs = out.with_name("fixed.mcap.part")  # someone's file: recover wrote its copy over it
    theirs.write_bytes(b"their file")

    def a_flight_starts_meanwhile(p: Path) -> list[str]:
        out.write_bytes(b"another recording")  # os.replace renamed the recovered copy over it
        return []

    with pytest.raises(RecordingError, match=r"appeared while recovering into it: it is kept"):
        recover(path, out, check=a_flight_starts_meanwhile)
    assert out.read_bytes() == b"another recording" and theirs.read_bytes() == b"their file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fixed.mcap", "fixed.mcap.part"]
    recover(path, tmp_path / "again.mcap")
    assert open_recording(tmp_path / "again.mcap").complete and theirs.read_bytes() == b"their file"


_UNLIMITED = resource.RLIM_INFINITY


@pytest.mark.parametrize(
    ("code", "limit", "advice"),
    [
        pytest.param(
            errno.ENOSPC,
            _UNLIMITED,
            "free some space on the disk of {top}, or give an --out on another disk",
            id="ENOSPC",
        ),
        pytest.param(
            errno.EDQUOT,
            _UNLIMITED,
            "free some space on the disk of {top}, or give an --out on another disk",
            id="EDQUOT",
        ),
        pytest.param(
            errno.EFBIG,
            _UNLIMITED,
            "the file system of {top} holds no file this large: give an --out on another disk",
            id="EFBIG",
        ),
        pytest.param(
            errno.EFBIG,
            2**20,
            "the file outgrew this shell's file size limit (ulimit -f): raise it and recover again",
            id="EFBIG-ulimit",
        ),
        pytest.param(
            errno.EROFS,
            _UNLIMITED,
            "the file system of {top} is read-only (mounted so, or remounted after a disk error): "
            "give an --out elsewhere",
            id="EROFS",
        ),
        pytest.param(
            errno.EACCES,
            _UNLIMITED,
            "{top} may not be written to: check its permissions, or give an --out elsewhere",
            id="EACCES",
        ),
        pytest.param(errno.EIO, _UNLIMITED, "check the free space and permissions of {top}", id="EIO"),
    ],
)
@pytest.mark.parametrize("when", ["create", "write"])
def test_a_recover_whose_write_fails_says_what_to_do_about_that_failure(
    mission: tuple[Path, list[list[Event]], list[int]],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    code: int,
    limit: int,
    advice: str,
    when: str,
) -> None:
    # the advice is the errno's, and names a folder that is still there: the folders recover
    # made for its --out are removed with the half-written copy; the same when the copy's
    # file cannot even be created (where a missing permission shows)
    from dmarl.log import recover as recover_module
    from dmarl.log import writer
    from dmarl.log.writer import RecordingWriteError, RecordingWriter

    path, _, _ = mission
    before = path.read_bytes()

    if when == "write":

        def failing(self: RecordingWriter) -> None:
            raise RecordingWriteError(code, os.strerror(code), str(self.path))

        monkeypatch.setattr(RecordingWriter, "flush_step", failing)
    else:

        def refusing_open(file: Any, *args: Any, **kwargs: Any) -> Any:
            if str(file).endswith(".part"):
                raise OSError(code, os.strerror(code), str(file))
            return open(file, *args, **kwargs)

        monkeypatch.setattr(writer, "open", refusing_open, raising=False)
    soft = (limit, _UNLIMITED)
    monkeypatch.setattr(recover_module.resource, "getrlimit", lambda which: soft)
    top = tmp_path / "out"
    top.mkdir()
    out = top / "new" / "deeper" / "fixed.mcap"
    with pytest.raises(RecordingError) as err:
        recover(path, out)
    message = str(err.value)
    assert message.startswith(f"cannot write the recovered recording {out}: {os.strerror(code)}; "), message
    assert message.endswith(f"nothing was written and {path} is untouched ({advice.format(top=top)})"), (
        message
    )
    assert list(top.iterdir()) == [] and path.read_bytes() == before


def test_a_recover_into_a_relative_out_that_fails_names_the_current_folder(
    mission: tuple[Path, list[list[Event]], list[int]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from dmarl.log.writer import RecordingWriteError, RecordingWriter

    path, _, _ = mission

    def full(self: RecordingWriter) -> None:
        raise RecordingWriteError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.path))

    monkeypatch.setattr(RecordingWriter, "flush_step", full)
    monkeypatch.chdir(tmp_path)
    before = sorted(tmp_path.iterdir())
    for out in ("fixed.mcap", "new/deeper/fixed.mcap"):
        with pytest.raises(RecordingError) as err:
            recover(path, Path(out))
        assert str(err.value).endswith(
            "(free some space on the disk of the current folder, or give an --out on another disk)"
        ), err.value
        assert sorted(tmp_path.iterdir()) == before


# ----------------------------------------------------------------------------- bad files


def _foreign_mcap(path: Path, metadata: dict[str, str] | None = None, topic: str | None = None) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        if metadata is not None:
            w.add_metadata("dmarl", metadata)
        if topic is not None:
            sid = w.register_schema("x", "jsonschema", b"{}")
            cid = w.register_channel(topic, "json", sid)
            w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()  # type: ignore[no-untyped-call]


_V99 = "version 99; this dmarl reads version 1, 2: upgrade dmarl"


@pytest.mark.parametrize(
    ("make", "error", "match"),
    [
        (lambda p: None, RecordingNotFound, "not found"),
        (lambda p: p.write_bytes(b""), TruncatedRecording, r"is empty \(0 bytes\)"),
        (lambda p: p.write_bytes(b"PK\x03\x04 this is a zip file"), NotMcapFile, "not an MCAP file"),
        (lambda p: p.write_bytes(b"\x89MCAP0\r\n\x01\x10\x00"), TruncatedRecording, "before any dmarl data"),
        (lambda p: p.write_bytes(b"\x89MCA"), TruncatedRecording, "before any dmarl data"),
        (lambda p: _foreign_mcap(p, topic="/points"), NotDmarlRecording, r"not a dmarl recording.*/points"),
        (lambda p: _foreign_mcap(p, {"schema_version": "99"}), UnsupportedSchemaVersion, _V99),
        (lambda p: _foreign_mcap(p, {"schema_version": "one"}), UnsupportedSchemaVersion, "a number"),
        (lambda p: p.mkdir(), RecordingError, "not a file"),
    ],
)  # fmt: skip
def test_bad_files_give_one_clear_line(
    tmp_path: Path, make: object, error: type[Exception], match: str
) -> None:
    path = tmp_path / "x.mcap"
    make(path)  # type: ignore[operator]
    with pytest.raises(error, match=match) as info:
        open_recording(path)
    assert isinstance(info.value, RecordingError) and "\n" not in str(info.value)
    assert str(path) in str(info.value)


def test_writer_refuses_misuse(tmp_path: Path) -> None:
    path = tmp_path / "w.mcap"
    with RecordingWriter(path, {}, fsync=False) as w:
        w.write(_grid(10, "d", 0, 0))
        with pytest.raises(RecordingError, match="log-time order"):
            w.write(_grid(9, "d", 0, 0))
        with pytest.raises(RecordingError, match="cannot prefix a topic"):
            w.write(_grid(10, "bad/name", 0, 0))
        with pytest.raises(RecordingError, match="cannot prefix a topic"):
            w.write(_grid(10, "dmarl", 0, 0))
    with pytest.raises(RecordingError, match="is closed"):
        w.write(_grid(11, "d", 0, 0))
    with pytest.raises(RecordingError, match="already exists"):
        RecordingWriter(path, {})
    with pytest.raises(RecordingError, match="schema_version '7'"):
        RecordingWriter(tmp_path / "v.mcap", {"schema_version": "7"})
    assert list(open_recording(path).events()) == [_grid(10, "d", 0, 0)]


def test_the_writer_makes_the_new_file_name_durable(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[str] = []
    real = os.fsync

    def fsync(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    path = tmp_path / "new.mcap"
    with RecordingWriter(path, {"preset": "p"}):
        pass
    assert str(tmp_path) in synced  # the folder, after the file was created in it
    assert synced.index(str(tmp_path)) > synced.index(str(path))


def test_a_small_recordings_events_are_decoded_once_and_a_large_ones_each_time(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import dmarl.log.reader as reader

    path = tmp_path / "m.mcap"
    groups = mission_groups()
    write_groups(path, groups)
    expected = [e for g in groups for e in g]
    rec = open_recording(path)
    first = list(rec.events())
    assert first == expected
    half = next(iter(rec.events()))  # a pass over the kept events, left early
    path.rename(tmp_path / "gone.mcap")
    assert half == expected[0]
    second = list(rec.events())  # kept from the first whole pass: the file is not read again
    assert second == expected and all(a is b for a, b in zip(first, second, strict=True))
    capture = next(e for e in second if isinstance(e, Capture))
    for array in (capture.pose.rotation, capture.pose.translation, capture.descriptors):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 0  # kept events are shared: none of their arrays can be changed
    (tmp_path / "gone.mcap").rename(path)

    monkeypatch.setattr(reader, "EVENT_CACHE_MAX_BYTES", path.stat().st_size - 1)
    big = open_recording(path)
    assert list(big.events()) == expected
    path.rename(tmp_path / "gone.mcap")
    with pytest.raises(OSError):
        list(big.events())  # read from the file each time

    early = open_recording(tmp_path / "gone.mcap")
    monkeypatch.setattr(reader, "EVENT_CACHE_MAX_BYTES", 32 << 20)
    for _ in early.events():
        break  # left after one event: nothing is kept
    (tmp_path / "gone.mcap").unlink()
    with pytest.raises(OSError):
        list(early.events())
