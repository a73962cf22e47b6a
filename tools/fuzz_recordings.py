"""Fuzz dmarl's recording commands with damaged copies of real recordings.

    .venv/bin/python tools/fuzz_recordings.py [--count N] [--seed S] [--json] [--jobs J]
        [--corpus FILE ...] [--timeout S] [--keep DIR]

Each mutant is a copy of a corpus recording (default: recordings/golden/*.mcap) changed one
way, the ways taken in turn: ``truncate`` (cut anywhere), ``bitflip`` (1-8 bits), ``zero``
(a range set to zero bytes), ``duplicate`` (a range copied somewhere else), ``garbage``
(random bytes appended), ``huge_length`` (a record's length field, or a chunk's inner
length field, set to a huge or a slightly wrong value) and ``truncate_garbage``.

As subprocesses of ``python -m dmarl`` with a time-out each: on every mutant ``doctor``,
``inspect``, ``replay --verify``, ``recover`` and ``view --save``; the two slow commands,
``reconstruct`` and ``train-from-log`` (torch alone takes seconds to import), on a subset:
every ``--slow-every``-th mutant (default 4) and every mutant the doctor accepts (those run
fully, once per distinct file content). On every ``recover`` output, ``doctor`` and
``replay --verify`` (with the re-rendering; once per distinct output: outputs holding the same
events of the same source are one). The summary says how many mutants each command ran on.

Findings (each listed with the mutant, the command and what happened):

- ``traceback``: a Python traceback in the output;
- ``hang``: the command ran past its time-out;
- ``signal``: the command died of a signal;
- ``exit``: an exit code other than 0 and 1;
- ``lines``: a refusal of more than one line (more than one ``error:`` line on stderr, or
  anything after it: a message wrapped or followed by a second one);
- ``verdict``: exit 0 on a mutant the doctor rejects, or ``inspect`` disagreeing with the
  doctor either way;
- ``recover``: a recover output the doctor rejects or ``replay --verify`` does not verify,
  or a recover that exits 0 without writing its output.

Prints a summary (``--json``: the same as JSON: mutants, per mutation, per command and
exit code, findings); exits 1 when there is any finding. ``--keep DIR`` keeps the mutants
that gave findings.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import random
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
GOLDEN_DIR = REPO / "recordings" / "golden"
MUTATIONS = ("truncate", "bitflip", "zero", "duplicate", "garbage", "huge_length", "truncate_garbage")
COMMANDS = ("doctor", "inspect", "replay --verify", "recover", "view --save", "reconstruct", "train-from-log")
MAGIC = b"\x89MCAP0\r\n"
CHUNK = 0x06


# ----------------------------------------------------------------------------- mutations


def record_offsets(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of the top-level records of an MCAP file, in order."""
    out, pos = [], len(MAGIC)
    while pos + 9 <= len(data):
        opcode, length = data[pos], struct.unpack("<Q", data[pos + 1 : pos + 9])[0]
        out.append((pos, opcode, length))
        if opcode == 0x02:  # footer
            break
        pos += 9 + length
    return out


def mutate(data: bytes, kind: str, rng: random.Random) -> tuple[bytes, str]:
    """A damaged copy of ``data`` and a short description of the damage."""
    n = len(data)
    if kind == "truncate":
        cut = rng.randrange(n)
        return data[:cut], f"cut at {cut}"
    if kind == "bitflip":
        b = bytearray(data)
        flips = [(rng.randrange(n), rng.randrange(8)) for _ in range(rng.randint(1, 8))]
        for at, bit in flips:
            b[at] ^= 1 << bit
        return bytes(b), "flipped " + ", ".join(f"{at}:{bit}" for at, bit in flips)
    if kind == "zero":
        at, size = rng.randrange(n), rng.choice((1, 4, 8, 64, 512, 4096))
        return data[:at] + bytes(min(size, n - at)) + data[at + size :], f"zeroed {size} at {at}"
    if kind == "duplicate":
        at, size, to = rng.randrange(n), rng.choice((1, 9, 100, 2000, 20000)), rng.randrange(n)
        return data[:to] + data[at : at + size] + data[to:], f"copied {size} from {at} to {to}"
    if kind == "garbage":
        extra = rng.randbytes(rng.choice((1, 8, 30, 300, 5000)))
        return data + extra, f"appended {len(extra)}"
    if kind == "huge_length":
        records = record_offsets(data)
        at, opcode, length = rng.choice(records)
        value = rng.choice(
            (2**64 - 1, 2**63, 2**40, 2**32 + 5, 3 * n, length + 1, length + 100, max(0, length - 1))
        )
        where = at + 1
        if opcode == CHUNK and rng.random() < 0.5 and at + 45 <= n:  # the chunk's own records length
            (comp_len,) = struct.unpack("<I", data[at + 9 + 28 : at + 9 + 32])
            where = at + 9 + 32 + comp_len
        if where + 8 > n:
            where = at + 1
        return data[:where] + struct.pack("<Q", value) + data[where + 8 :], f"length {value} at {where}"
    if kind == "truncate_garbage":
        cut = rng.randrange(n)
        extra = rng.randbytes(rng.choice((1, 9, 100, 3000)))
        return data[:cut] + extra, f"cut at {cut}, appended {len(extra)}"
    raise ValueError(f"unknown mutation {kind!r}: expected one of {', '.join(MUTATIONS)}")


# ----------------------------------------------------------------------------- running


@dataclass
class Run:
    command: str
    code: int | None
    """Exit code; None after a time-out; negative after a signal."""
    out: str
    """stdout and stderr."""
    seconds: float
    stdout: str = ""
    stderr: str = ""


def _one_error_line(stderr: str) -> bool:
    """Whether a refusal is one line: at most one ``error:`` line, and nothing after it (a
    message wrapped or followed by more)."""
    lines = stderr.rstrip().splitlines()
    errors = [i for i, x in enumerate(lines) if x.startswith("error:")]
    return not errors or (len(errors) == 1 and errors[0] == len(lines) - 1)


@dataclass
class Finding:
    mutant: str
    kind: str
    command: str
    detail: str

    def to_dict(self) -> dict[str, str]:
        return {"mutant": self.mutant, "kind": self.kind, "command": self.command, "detail": self.detail}


@dataclass
class Fuzz:
    timeout_s: float
    work: Path
    runs: Counter[tuple[str, str]] = field(default_factory=Counter)
    findings: list[Finding] = field(default_factory=list)
    _verified: dict[str, tuple[int | None, int | None]] = field(default_factory=dict)
    _accepted: dict[str, dict[str, Run]] = field(default_factory=dict)

    def dmarl(self, command: str, argv: list[str], cwd: Path, timeout_s: float | None = None) -> Run:
        """``python -m dmarl ARGV`` as a subprocess, counted under ``command``."""
        t0 = time.monotonic()
        try:
            proc = subprocess.run(
                [sys.executable, "-m", "dmarl", *argv],
                capture_output=True,
                text=True,
                cwd=cwd,
                timeout=timeout_s or self.timeout_s,
            )
            run = Run(
                command,
                proc.returncode,
                proc.stdout + proc.stderr,
                time.monotonic() - t0,
                proc.stdout,
                proc.stderr,
            )
        except subprocess.TimeoutExpired as e:
            out = (e.stdout or b"") + (e.stderr or b"")
            run = Run(
                command, None, out.decode(errors="replace") if isinstance(out, bytes) else out, e.timeout
            )
        self.count(run)
        return run

    def count(self, run: Run) -> None:
        self.runs[(run.command, "timeout" if run.code is None else str(run.code))] += 1

    def check(self, name: str, run: Run, accepted: bool | None) -> None:
        """Findings of one run (``accepted``: the doctor's verdict on its input)."""
        if "Traceback (most recent call last)" in run.out:
            self.findings.append(Finding(name, "traceback", run.command, _tail(run.out)))
        if not _one_error_line(run.stderr):
            self.findings.append(Finding(name, "lines", run.command, _tail(run.stderr)))
        if run.code is None:
            self.findings.append(Finding(name, "hang", run.command, f"no answer in {run.seconds:.0f} s"))
        elif run.code < 0:
            self.findings.append(
                Finding(name, "signal", run.command, f"signal {-run.code}: {_tail(run.out)}")
            )
        elif run.code not in (0, 1):
            self.findings.append(Finding(name, "exit", run.command, f"exit {run.code}: {_tail(run.out)}"))
        elif accepted is not None:
            wrong = (run.code == 0 and not accepted) or (
                run.command == "inspect" and run.code == 1 and accepted
            )
            if wrong:
                doctor = "accepts" if accepted else "rejects"
                self.findings.append(
                    Finding(name, "verdict", run.command, f"exit {run.code} on a file the doctor {doctor}")
                )

    def mutant(self, name: str, path: Path, slow: bool) -> str:
        """Run the commands on one mutant (the slow ones when ``slow`` or the doctor accepts it);
        its doctor verdict."""
        d, m = path.parent, str(path)
        doctor = self.dmarl("doctor", ["doctor", m, "--json", "--no-decode"], cwd=d)
        self.check(name, doctor, None)
        accepted = doctor.code == 0 if doctor.code in (0, 1) else None
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        runs = [
            self.dmarl("inspect", ["inspect", m, "--json"], cwd=d),
            self.dmarl("replay --verify", ["replay", m, "--verify"], cwd=d),
            self.dmarl("view --save", ["view", m, "--save", str(d / "m.rrd")], cwd=d),
        ]
        cached = self._accepted.get(digest) if accepted else None
        if cached is not None:  # these bytes ran fully before: their slow commands' outcome holds
            runs += [cached["reconstruct"], cached["train-from-log"]]
            for run in runs[-2:]:
                self.count(run)
        elif slow or accepted:
            slow_runs = [
                self.dmarl("reconstruct", ["reconstruct", m, "--out", str(d / "model")], cwd=d,
                           timeout_s=4 * self.timeout_s),
                self.dmarl("train-from-log", ["train-from-log", m, "--updates", "1", "--out",
                                              str(d / "p.safetensors")], cwd=d),
            ]  # fmt: skip
            runs += slow_runs
            if accepted:
                self._accepted[digest] = {r.command: r for r in slow_runs}
        for run in runs:
            self.check(name, run, accepted)
        self.recover(name, path)
        return "accepted" if accepted else "rejected" if accepted is not None else "unknown"

    def recover(self, name: str, path: Path) -> None:
        d, out = path.parent, path.with_name("recovered.mcap")
        run = self.dmarl("recover", ["recover", str(path), "--out", str(out), "--json"], cwd=d)
        self.check(name, run, None)
        if run.code != 0:
            return
        if not out.is_file():
            self.findings.append(Finding(name, "recover", "recover", "exit 0 but no output file"))
            return
        try:
            report = json.loads(run.stdout)
        except json.JSONDecodeError:
            report = {}
        source = name.split("_", 2)[-1]  # the corpus recording it came from
        key = json.dumps([source, report.get("events"), report.get("steps"), report.get("captures")])
        if key not in self._verified:
            checks = (
                self.dmarl("doctor (recover output)", ["doctor", str(out)], cwd=d),
                self.dmarl("replay --verify (recover output)", ["replay", str(out), "--verify"], cwd=d),
            )
            for r in checks:
                self.check(name, r, None)
            self._verified[key] = (checks[0].code, checks[1].code)
        doc_code, verify_code = self._verified[key]
        if doc_code != 0:
            self.findings.append(Finding(name, "recover", "doctor (recover output)", f"exit {doc_code}"))
        if verify_code != 0:
            self.findings.append(
                Finding(name, "recover", "replay --verify (recover output)", f"exit {verify_code}")
            )


def _tail(text: str, lines: int = 3) -> str:
    return " | ".join(text.strip().splitlines()[-lines:])[:400]


# ----------------------------------------------------------------------------- main


def fuzz(
    corpus: list[Path],
    count: int,
    seed: int,
    jobs: int = 1,
    timeout_s: float = 120.0,
    keep: Path | None = None,
    slow_every: int = 4,
) -> dict[str, Any]:
    """Make ``count`` mutants of the corpus and run the commands on them; the summary."""
    rng = random.Random(seed)
    sources = {p: p.read_bytes() for p in corpus}
    plan = []
    for i in range(count):
        src = rng.choice(corpus)
        kind = MUTATIONS[i % len(MUTATIONS)]
        data, what = mutate(sources[src], kind, random.Random(rng.getrandbits(64)))
        plan.append((f"{i:05d}_{kind}_{src.stem}", kind, what, data, i % max(1, slow_every) == 0))
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="dmarl_fuzz_") as tmp:
        f = Fuzz(timeout_s, Path(tmp))
        verdicts: Counter[str] = Counter()

        def one(item: tuple[str, str, str, bytes, bool]) -> str:
            name, _, _, data, slow = item
            d = Path(tmp) / name
            d.mkdir()
            path = d / f"{name}.mcap"
            path.write_bytes(data)
            before = len(f.findings)
            verdict = f.mutant(name, path, slow)
            if keep is not None and len(f.findings) > before:
                keep.mkdir(parents=True, exist_ok=True)
                shutil.copy(path, keep / path.name)
            shutil.rmtree(d, ignore_errors=True)
            return verdict

        with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
            for verdict in pool.map(one, plan):
                verdicts[verdict] += 1
    described = {name: what for name, _, what, _, _ in plan}
    by_command: dict[str, dict[str, int]] = {}
    for (command, code), n in sorted(f.runs.items()):
        by_command.setdefault(command, {})[code] = n
    return {
        "seed": seed,
        "mutants": count,
        "corpus": [str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p) for p in corpus],
        "mutations": dict(Counter(kind for _, kind, _, _, _ in plan)),
        "slow_every": slow_every,
        "mutants_per_command": {c: sum(n for (cmd, _), n in f.runs.items() if cmd == c) for c in COMMANDS},
        "doctor_verdicts": dict(verdicts),
        "commands": by_command,
        "runs": sum(f.runs.values()),
        "findings": len(f.findings),
        "findings_by_kind": dict(Counter(x.kind for x in f.findings)),
        "finding_list": [{**x.to_dict(), "damage": described.get(x.mutant, "")} for x in f.findings],
        "seconds": round(time.monotonic() - t0, 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=70, help="mutants to make and run (default 70)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the mutations")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON")
    ap.add_argument("--jobs", type=int, default=1, help="mutants run at once")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds per command (reconstruct: 4x)")
    ap.add_argument("--corpus", type=Path, nargs="+", help="recordings to mutate (default: the goldens)")
    ap.add_argument("--keep", type=Path, help="copy the mutants that gave findings here")
    ap.add_argument(
        "--slow-every", type=int, default=4,
        help="run reconstruct and train-from-log on every K-th mutant (and every one the doctor accepts)",
    )  # fmt: skip
    args = ap.parse_args()
    corpus = args.corpus or sorted(GOLDEN_DIR.glob("*.mcap"))
    if not corpus or args.count < 1:
        print("nothing to fuzz: give --count >= 1 and at least one recording", file=sys.stderr)
        return 2
    summary = fuzz(corpus, args.count, args.seed, args.jobs, args.timeout, args.keep, args.slow_every)
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
    else:
        kinds = ", ".join(f"{k} {v}" for k, v in summary["mutations"].items())
        print(
            f"{summary['mutants']} mutants ({kinds}), "
            f"{summary['runs']} command runs in {summary['seconds']} s; doctor: "
            + ", ".join(f"{k} {v}" for k, v in summary["doctor_verdicts"].items())
        )
        for command, codes in summary["commands"].items():
            print(f"  {command}: " + ", ".join(f"exit {c}: {n}" for c, n in codes.items()))
        per = summary["mutants_per_command"]
        print(
            f"  reconstruct and train-from-log ran on {per['reconstruct']} of {summary['mutants']} mutants "
            f"(every {summary['slow_every']}th, and every one the doctor accepts); the others on all"
        )
        print(f"findings: {summary['findings']}")
        for x in summary["finding_list"]:
            print(f"  {x['kind']}: {x['mutant']} ({x['damage']}): {x['command']}: {x['detail']}")
    return 1 if summary["findings"] else 0


if __name__ == "__main__":
    sys.exit(main())
