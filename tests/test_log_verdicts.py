"""One verdict per file: every CRC of the MCAP format is checked, damage is told from a cut,
and mcap's own validating reader agrees wherever it checks the same thing."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import NonSeekingReader, make_reader

from dmarl.errors import RecordingError
from dmarl.log.events import Capture, Step
from dmarl.log.mcap_io import CorruptRecording, TruncatedRecording, open_recording, recover
from dmarl.replay.doctor import diagnose

GOLDEN = Path(__file__).resolve().parent.parent / "recordings" / "golden" / "tiny_untrained_s3.mcap"
DATA = GOLDEN.read_bytes()


def _layout() -> dict[str, list[tuple[int, int]]]:
    """(offset, length) of the chunks, the attachment, the metadata and the summary of the golden."""
    with open(GOLDEN, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        f.seek(-(8 + 29), 2)
        footer_start = len(DATA) - 8 - 29
        summary_start = struct.unpack("<Q", DATA[footer_start + 9 : footer_start + 17])[0]
    return {
        "chunks": sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes),
        "attachment": [(a.offset, a.length) for a in summary.attachment_indexes],
        "metadata": [(m.offset, m.length) for m in summary.metadata_indexes],
        "summary": [(summary_start, footer_start - summary_start)],
    }


LAYOUT = _layout()


def _mutant(tmp_path: Path, data: bytes, name: str = "m.mcap") -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def _flip(at: int, data: bytes = DATA) -> bytes:
    b = bytearray(data)
    b[at] ^= 0x10
    return bytes(b)


def _mcap_validating_reader_accepts(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            for _ in NonSeekingReader(f, validate_crcs=True).iter_messages():
                pass
    except Exception:
        return False
    return True


def test_the_golden_is_complete_for_both_readers() -> None:
    rec = open_recording(GOLDEN)
    assert rec.state == "complete" and rec.problems == ()
    assert _mcap_validating_reader_accepts(GOLDEN)


@pytest.mark.parametrize("where", ["the stored CRC", "the compressed data"])
def test_a_chunk_that_fails_its_crc_is_damage(tmp_path: Path, where: str) -> None:
    offset, length = LAYOUT["chunks"][3]
    crc_at = offset + 9 + 8 + 8 + 8  # opcode, length, start and end times, uncompressed size
    path = _mutant(tmp_path, _flip(crc_at if where == "the stored CRC" else offset + length - 10))
    rec = open_recording(path)
    assert rec.state == "damaged" and not rec.data_whole
    want = "fails its CRC" if where == "the stored CRC" else "does not decompress"
    assert rec.problems[0].startswith(f"damaged record at byte {offset}: the chunk {want}")
    assert not _mcap_validating_reader_accepts(path)  # mcap's own reader refuses it too
    kept = list(rec.events())  # the chunks before it
    assert kept == list(open_recording(GOLDEN).events())[: len(kept)] and len(kept) > 0
    assert not diagnose(path).ok
    fixed = tmp_path / "fixed.mcap"
    recover(path, fixed)
    assert diagnose(fixed).ok


def test_a_damaged_attachment_is_left_out_and_the_events_kept(tmp_path: Path) -> None:
    offset, length = LAYOUT["attachment"][0]
    path = _mutant(tmp_path, _flip(offset + length // 2))
    rec = open_recording(path)
    assert (
        rec.state == "damaged"
        and rec.attachments == []
        and rec.damaged_attachments == ("policy.safetensors",)
    )
    assert rec.problems == (
        f"the attachment 'policy.safetensors' at byte {offset} fails its CRC: it is left out",
        "the data section fails its CRC too",
    )
    assert len(list(rec.events())) == len(list(open_recording(GOLDEN).events()))
    assert [p.check for p in diagnose(path).problems] == ["file", "file"]
    fixed = tmp_path / "fixed.mcap"
    recover(path, fixed)  # every event is kept; the lost checkpoint is named in the recovery record
    report = diagnose(fixed)
    assert report.ok and any("policy.safetensors of the source failed its CRC" in n for n in report.notes)
    assert (
        open_recording(fixed).other_metadata["dmarl.recovery"]["dropped_attachments"] == "policy.safetensors"
    )


def test_a_changed_metadata_byte_fails_the_data_section_crc(tmp_path: Path) -> None:
    offset, length = LAYOUT["metadata"][0]
    at = DATA.index(b"created_utc", offset, offset + length) + 30  # inside its value
    path = _mutant(tmp_path, _flip(at))
    rec = open_recording(path)
    assert rec.state == "damaged" and rec.data_whole  # every chunk passed its own CRC
    assert rec.problems[0].startswith("the data section fails its CRC")
    assert not _mcap_validating_reader_accepts(path)  # mcap checks the data-section CRC too
    fixed = tmp_path / "fixed.mcap"
    recover(path, fixed)
    assert diagnose(fixed).ok


def test_a_changed_chunk_index_fails_the_summary_crc(tmp_path: Path) -> None:
    """The mcap Python reader does not check the summary CRC; a TypeScript reader does."""
    offset, length = LAYOUT["summary"][0]
    summary = DATA[offset : offset + length]
    at = offset + summary.index(b"zstd") + 2  # the compression name inside a chunk index
    path = _mutant(tmp_path, _flip(at))
    rec = open_recording(path)
    assert rec.state == "damaged" and rec.problems == ("the summary fails its CRC",)
    assert diagnose(path).problems[0].message.startswith("the summary fails its CRC")
    assert len(list(rec.events())) == len(list(open_recording(GOLDEN).events()))


@pytest.mark.parametrize(
    ("name", "change", "needle"),
    [
        ("garbage after the end", lambda d: d + b"\x00junk", "5 bytes follow the closing magic"),
        ("no chunk CRC", None, "has no CRC"),
        ("a huge length field", None, "exceeds limit"),
        ("a longer length field", None, "length field says"),
        ("a huge uncompressed size", None, "claims 1099511627776 bytes once decompressed"),
        ("a duplicated range", lambda d: d[:5000] + d[4000:5000] + d[5000:], "damaged record at byte"),
    ],
)
def test_damage_is_named_and_never_called_a_crash(
    tmp_path: Path, name: str, change: object, needle: str
) -> None:
    offset, _ = LAYOUT["chunks"][2]
    if name == "no chunk CRC":
        crc_at = offset + 9 + 8 + 8 + 8  # opcode, length, start and end times, uncompressed size
        data = DATA[:crc_at] + bytes(4) + DATA[crc_at + 4 :]
    elif name == "a huge uncompressed size":
        size_at = offset + 9 + 8 + 8  # opcode, length, start and end times
        data = DATA[:size_at] + struct.pack("<Q", 2**40) + DATA[size_at + 8 :]
    elif name in ("a huge length field", "a longer length field"):
        (length,) = struct.unpack("<Q", DATA[offset + 1 : offset + 9])
        new = 2**40 if name == "a huge length field" else length + 100
        data = DATA[: offset + 1] + struct.pack("<Q", new) + DATA[offset + 9 :]
    else:
        data = change(DATA)  # type: ignore[operator]
    rec = open_recording(_mutant(tmp_path, data))
    assert rec.state == "damaged", rec.problems
    assert any(needle in p for p in rec.problems), rec.problems


@pytest.mark.parametrize("keep", [0.5, 0.9, 0.999])
def test_a_cut_file_is_incomplete_and_recovers_to_a_sound_one(tmp_path: Path, keep: float) -> None:
    path = _mutant(tmp_path, DATA[: int(len(DATA) * keep)])
    rec = open_recording(path)
    assert rec.state == "incomplete" and len(rec.problems) == 1
    assert "the file ends" in rec.problems[0]
    fixed = tmp_path / "fixed.mcap"
    report = recover(path, fixed)
    assert diagnose(fixed).ok and open_recording(fixed).complete
    events = list(open_recording(fixed).events())
    assert report.steps == sum(isinstance(e, Step) for e in events)
    assert report.captures == sum(isinstance(e, Capture) for e in events)
    assert _mcap_validating_reader_accepts(fixed)


@pytest.mark.parametrize(
    ("at", "record"),
    [(60, 54), (62, 54), (16, 8)],  # the metadata record's length and name; the header's length
)
def test_damage_near_the_start_of_a_full_length_file_is_not_a_mission_that_stopped(
    tmp_path: Path, at: int, record: int
) -> None:
    """Four bytes overwritten near the start of a closed recording read as a mission that
    stopped at once ("ends after 54 of 272469 bytes"): the file is full length and damaged."""
    path = _mutant(tmp_path, DATA[:at] + b"\xff" * 4 + DATA[at + 4 :])
    with pytest.raises(CorruptRecording) as info:
        open_recording(path)
    msg = str(info.value)
    assert msg.startswith(
        f"{path} is damaged at byte {record} (of {len(DATA)} bytes), before its dmarl metadata"
    )
    assert "nothing before the damage holds dmarl data" in msg and "another copy" in msg
    assert "stopped at once" not in msg and "ends after" not in msg and "\n" not in msg
    assert [p.message for p in diagnose(path).problems] == [msg]


@pytest.mark.parametrize(
    ("keep", "where"),
    [
        (5, "inside the MCAP magic"),
        (8, "right after the MCAP magic"),
        (20, "inside its first record"),
        (54, "right after its header"),
        (100, "inside the record at byte 54"),
    ],
)
def test_a_file_cut_before_its_metadata_is_a_mission_that_stopped_at_once(
    tmp_path: Path, keep: int, where: str
) -> None:
    """A file that really ends there says how long it is ("ends after 0 of 5 bytes" counted
    the whole records, not the file) and where it ends."""
    path = _mutant(tmp_path, DATA[:keep])
    with pytest.raises(TruncatedRecording) as info:
        open_recording(path)
    assert str(info.value) == (
        f"{path} ends after {keep} bytes, {where}, before any dmarl data (no metadata, no messages): "
        "the mission stopped at once; there is nothing to read or recover"
    )


def _chunk_claims(data: bytes, length: int, records: int) -> bytes:
    """The third chunk of ``data`` with its record length and its records' length changed."""
    offset, _ = LAYOUT["chunks"][2]
    (name_len,) = struct.unpack("<I", DATA[offset + 37 : offset + 41])  # after times, size, CRC
    records_at = offset + 41 + name_len
    b = bytearray(data)
    b[offset + 1 : offset + 9] = struct.pack("<Q", length)
    b[records_at : records_at + 8] = struct.pack("<Q", records)
    return bytes(b)


@pytest.mark.parametrize(
    ("length", "records", "closed"),
    [
        (2**40, 2**39, True),  # more than an MCAP record can hold
        (2**31, 2**32, True),  # the records run past the chunk's own end
        (2**31, 2**30, True),  # a consistent claim: but the file ends with the closing magic
        (2**40, 2**39, False),
        (2**31, 2**32, False),
    ],
)
def test_a_chunk_claiming_more_than_the_file_holds_is_damage_not_a_cut(
    tmp_path: Path, length: int, records: int, closed: bool
) -> None:
    """A damaged chunk length far before the end used to read as a cut ("the file ends inside
    a record that starts at byte 39454 (233015 bytes of it are there)") of a full-length file;
    recover still saves everything before it."""
    offset, _ = LAYOUT["chunks"][2]
    source = DATA if closed else DATA[: int(len(DATA) * 0.9)]  # a killed writer's file, damaged
    path = _mutant(tmp_path, _chunk_claims(source, length, records))
    rec = open_recording(path)
    assert rec.state == "damaged" and rec.problems[0].startswith(f"damaged record at byte {offset}: ")
    assert "the file ends" not in rec.problems[0]
    first = diagnose(path).problems[0].message
    assert first.endswith("`dmarl recover` writes a complete, closed copy of everything before the damage")
    fixed = tmp_path / "fixed.mcap"
    recover(path, fixed)
    assert diagnose(fixed).ok
    kept = list(rec.events())
    assert kept == list(open_recording(GOLDEN).events())[: len(kept)] and len(kept) > 0


@settings(max_examples=100, deadline=None)
@given(at=st.integers(8, len(DATA) - 4), new=st.binary(min_size=4, max_size=4))
def test_a_closed_file_with_changed_bytes_is_never_called_cut(
    tmp_path_factory: pytest.TempPathFactory, at: int, new: bytes
) -> None:
    path = _mutant(tmp_path_factory.mktemp("over"), DATA[:at] + new + DATA[at + 4 :])
    try:
        rec = open_recording(path)
    except TruncatedRecording as e:
        raise AssertionError(f"bytes {at}..{at + 3} changed and called a stopped mission: {e}") from None
    except RecordingError:
        return
    assert rec.state != "incomplete", rec.problems


@settings(max_examples=150, deadline=None)
@given(at=st.integers(0, len(DATA) - 1), bit=st.integers(0, 7))
def test_no_changed_byte_goes_unnoticed(tmp_path_factory: pytest.TempPathFactory, at: int, bit: int) -> None:
    b = bytearray(DATA)
    b[at] ^= 1 << bit
    path = _mutant(tmp_path_factory.mktemp("flip"), bytes(b))
    try:
        rec = open_recording(path)
    except CorruptRecording:
        return  # damaged before any event
    except Exception as e:  # any other refusal must still be one of ours
        assert type(e).__module__.startswith("dmarl"), repr(e)
        return
    assert rec.state != "complete", f"byte {at} changed and nothing noticed"
    assert not diagnose(rec).ok
