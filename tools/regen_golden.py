"""Regenerate the golden recordings in recordings/golden/ and their normalised JSON dumps.

    .venv/bin/python tools/regen_golden.py [--only NAME] [--check]

Flies every mission of ``dmarl.replay.golden.GOLDENS`` (tiny preset, 2 drones), writes
``<name>.mcap`` and ``<name>.json``, then proves each new file with ``dmarl replay --verify``
and ``dmarl doctor``. Run it after any change upstream of the recordings (renderer, ORB,
novelty threshold, policies, reward, event schema) and commit the result. ``--check`` only
compares a fresh flight of each golden with its committed dump and exits 1 on a difference.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dmarl.log.mcap_io import open_recording
from dmarl.replay import golden
from dmarl.replay.doctor import diagnose
from dmarl.replay.replayer import replay

GOLDEN_DIR = Path(__file__).resolve().parent.parent / "recordings" / "golden"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", help="regenerate only this golden")
    ap.add_argument(
        "--check", action="store_true", help="compare fresh flights with the committed dumps only"
    )
    ap.add_argument("--dir", type=Path, default=GOLDEN_DIR, help="where the goldens live")
    args = ap.parse_args()
    specs = [s for s in golden.GOLDENS if args.only in (None, s.name)]
    if not specs:
        print(f"no golden named {args.only!r}: expected one of {', '.join(s.name for s in golden.GOLDENS)}")
        return 2
    failed = 0
    for spec in specs:
        if args.check:
            want = golden.load_dump(args.dir / f"{spec.name}.json")["events"]
            got = [golden.ev.event_to_dict(e) for e in golden.fly(spec)]
            diff = golden.first_difference(
                golden.without_versions(want), golden.without_versions(got), golden.FLOWN_AGAIN_TOLERANCE
            )
            print(f"{spec.name}: {'same' if diff is None else 'DIFFERS: ' + diff}")
            failed += diff is not None
            continue
        path, dump_path = golden.record(spec, args.dir)
        rec = open_recording(path)
        res = replay(rec, verify=True)
        assert res.verify is not None
        doc = diagnose(path)
        status = "verified" if res.verify.ok and doc.ok else f"FAILED: {res.verify.first or doc.problems[0]}"
        failed += not (res.verify.ok and doc.ok)
        print(
            f"{path.name}: {path.stat().st_size / 1024:.0f} KB, {dump_path.name}: "
            f"{dump_path.stat().st_size / 1024:.0f} KB, {res.events} events, {status}"
        )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
