"""tools/fuzz_recordings.py: damaged copies of a real recording, every command run on them as
a user runs it, and no traceback, hang or wrong verdict."""

from __future__ import annotations

import importlib.util
import json
import random
import subprocess
import sys
from pathlib import Path
from types import ModuleType

REPO = Path(__file__).resolve().parent.parent
TOOL = REPO / "tools" / "fuzz_recordings.py"
GOLDEN = REPO / "recordings" / "golden" / "tiny_sweep_s1.mcap"


def _tool() -> ModuleType:
    spec = importlib.util.spec_from_file_location("fuzz_recordings", TOOL)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_recordings"] = module
    spec.loader.exec_module(module)
    return module


def test_a_small_seeded_run_finds_nothing() -> None:
    proc = subprocess.run(
        [sys.executable, str(TOOL), "--count", "7", "--seed", "5", "--jobs", "2", "--slow-every", "7",
         "--corpus", str(GOLDEN), "--json"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    summary = json.loads(proc.stdout)
    assert summary["findings"] == 0, summary["finding_list"]
    assert proc.returncode == 0
    assert set(summary["mutations"]) == set(_tool().MUTATIONS)  # every kind of damage, once
    per = summary["mutants_per_command"]
    assert all(per[c] == 7 for c in ("doctor", "inspect", "replay --verify", "recover", "view --save"))
    assert per["reconstruct"] >= 1 and per["train-from-log"] >= 1
    assert set(summary["commands"]["doctor (recover output)"]) == {"0"}  # every recover output is sound
    assert set(summary["commands"]["replay --verify (recover output)"]) == {"0"}


def test_the_oracle_reports_what_it_is_meant_to() -> None:
    fz = _tool()
    f = fz.Fuzz(timeout_s=1.0, work=REPO)
    f.check("m", fz.Run("inspect", 1, "Traceback (most recent call last):\n  boom", 0.1), True)
    f.check("m", fz.Run("replay --verify", 0, "verify: OK", 0.1), False)
    f.check("m", fz.Run("view --save", None, "", 1.0), False)
    f.check("m", fz.Run("reconstruct", -9, "", 0.1), False)
    f.check("m", fz.Run("train-from-log", 2, "usage", 0.1), False)
    f.check("m", fz.Run("doctor", 1, "1 problem", 0.1), None)  # the doctor itself: no verdict to match
    f.check("m", fz.Run("replay --verify", 1, "error: m is damaged", 0.1), False)  # right verdict
    for stderr in ("error: m is damaged\nerror: and more\n", "error: m is damaged, a line\nwrapped\n"):
        f.check("m", fz.Run("recover", 1, stderr, 0.1, "", stderr), False)  # a refusal of two lines
    note = "note: m holds no step\nerror: m is damaged\n"  # a note before the refusal is fine
    f.check("m", fz.Run("recover", 1, note, 0.1, "", note), False)
    assert [(x.kind, x.command) for x in f.findings] == [
        ("traceback", "inspect"),
        ("verdict", "inspect"),
        ("verdict", "replay --verify"),
        ("hang", "view --save"),
        ("signal", "reconstruct"),
        ("exit", "train-from-log"),
        ("lines", "recover"),
        ("lines", "recover"),
    ]


def test_every_mutation_changes_the_file_as_it_says() -> None:
    fz = _tool()
    data = GOLDEN.read_bytes()
    for i, kind in enumerate(fz.MUTATIONS):
        got, what = fz.mutate(data, kind, random.Random(i))
        assert got != data, (kind, what)
    offsets = fz.record_offsets(data)
    assert offsets[0] == (8, 0x01, offsets[0][2]) and offsets[-1][1] == 0x02  # header ... footer
