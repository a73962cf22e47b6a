"""The real commands, run as a user runs them (subprocesses of ``python -m dmarl``)."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import LONG_FLIGHT

from dmarl.log import events as ev
from dmarl.log.mcap_io import RecordingWriter, open_recording


def dmarl(
    *args: str,
    cwd: Path | None = None,
    check: bool = True,
    max_memory: int | None = None,
    env: dict[str, str] | None = None,
) -> subprocess.CompletedProcess[str]:
    """``python -m dmarl ARGS``; ``max_memory`` bounds its address space (a command that
    should refuse a huge job fails fast instead of filling a shared machine if it does not)."""

    def bound() -> None:
        import resource

        assert max_memory is not None
        resource.setrlimit(resource.RLIMIT_AS, (max_memory, max_memory))

    proc = subprocess.run(
        [sys.executable, "-m", "dmarl", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
        preexec_fn=bound if max_memory is not None else None,
        env=env,
    )
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def test_help_does_not_import_heavy_libraries() -> None:
    code = (
        "import sys, dmarl.cli; heavy = [m for m in ('torch', 'cv2', 'mcap', 'rerun', 'pycolmap', 'pyparrot',"
        " 'skimage', 'faiss', 'matplotlib') if m in sys.modules]; print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    assert "fly" in dmarl("--help").stdout


def test_fly_tiny_then_inspect(tmp_path: Path) -> None:
    rec = tmp_path / "tiny.mcap"
    out = dmarl("fly", "--preset", "tiny", "--out", str(rec), "--seed", "3", "--policy", "random").stdout
    assert "pictures" in out and str(rec) in out and "coverage" in out
    info = json.loads(dmarl("inspect", str(rec), "--json").stdout)
    for key in ("steps", "pictures", "drones", "episodes"):
        assert key in info
    assert info["episodes"] == 1 and info["drones"] == ["drone_0", "drone_1"] and info["complete"]
    steps = [e for e in open_recording(rec).events() if isinstance(e, ev.Step)]
    assert info["steps"] == len(steps) > 0
    assert info["pictures"] == 2 + sum(s.picture for s in steps)


def test_fly_writes_under_recordings_by_default(tmp_path: Path) -> None:
    out = json.loads(dmarl("fly", "--preset", "tiny", "--policy", "sweep", "--json", cwd=tmp_path).stdout)
    path = tmp_path / out["recording"]
    assert path.parent.name == "recordings" and path.suffix == ".mcap" and path.is_file()
    assert out["steps"] == 2 * 5 and all(
        c == 1.0 for c in out["coverage"].values()
    )  # sweep covers 2x3 in 5 moves


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["fly", "--preset", "castle"], "unknown preset 'castle'"),
        (["fly", "--config", "nope.toml"], "nope.toml not found"),
        (["fly", "--preset", "tiny", "--policy", "nonsense"], "unknown policy 'nonsense'"),
        (
            ["fly", "--preset", "tiny", "--policy", "/missing/file"],
            "policy checkpoint /missing/file not found",
        ),
        (["fly", "--preset", "tiny", "--policy", "gone.safetensors"], "gone.safetensors not found"),
        (["inspect", "missing.mcap"], "not found"),
    ],
)
def test_bad_input_gives_one_clear_line_and_exit_1(tmp_path: Path, args: list[str], needle: str) -> None:
    proc = dmarl(*args, cwd=tmp_path, check=False)
    assert proc.returncode == 1
    assert needle in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_bad_files_and_values_as_a_careless_user_gives_them(tmp_path: Path) -> None:
    (tmp_path / "picture.toml").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    (tmp_path / "negative.toml").write_text('preset = "tiny"\nseed = -5\n')
    (tmp_path / "far.toml").write_text('preset = "tiny"\n[camera]\nstandoff_m = inf\n')
    victim = tmp_path / "victim.mcap"
    victim.write_bytes(b"a recording that must survive")
    cases = [
        (["fly", "--config", "picture.toml"], "picture.toml is not a text file (not UTF-8)"),
        (["fly", "--config", ""], "--config is empty: give a mission TOML file's path"),
        (["train", "--config", "", "--updates", "1"], "--config is empty: give a mission TOML file's path"),
        (["fly", "--config", "."], "config file . is a folder, not a file: give the TOML file's path"),
        (
            ["fly", "--config", "negative.toml"],
            "bad value for seed: expected an integer 0 .. 9223372036854775807",
        ),
        (["fly", "--preset", "tiny", "--seed", str(2**64)], "bad value for seed"),
        (["fly", "--config", "far.toml"], "bad value for camera.standoff_m: inf; expected a finite number"),
        (["evaluate", "--preset", "tiny", "--heatmap", "victim.mcap"], "victim.mcap does not end in .png"),
    ]
    from dmarl.commands.common import available_memory_bytes

    if available_memory_bytes() is not None:  # where the free memory is known (Linux)
        cases.append((["pretrain", "--grid", "300x300", "--episodes", "10"], "about 1.2 TB per update"))
    if Path("/dev/zero").exists():  # a settings file was read whole: until the memory was full
        golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_sweep_s1.mcap"
        too_much = "/dev/zero holds more than 16 MB: it is not a"
        cases += [
            (["fly", "--config", "/dev/zero"], too_much),
            (["replay", str(golden), "--reward-config", "/dev/zero"], too_much),
            (["serve", "--token-file", "/dev/zero", "--preset", "tiny", "--wait-s", "1"], too_much),
            (["agent", "--server", "127.0.0.1:1", "--drone", "d", "--token-file", "/dev/zero"], too_much),
        ]
        # the check after pretraining: a numpy MemoryError traceback once the pretraining was done
        eval_args = ["pretrain", "--grid", "2x3", "--episodes", "10", "--eval-episodes", str(10**14)]
        cases.append((eval_args, "holds about 78.2 PB, more than"))
    for args, needle in cases:
        proc = dmarl(*args, cwd=tmp_path, check=False, max_memory=8 * 2**30)
        assert proc.returncode == 1, (args, proc.stderr)
        assert needle in proc.stderr and "Traceback" not in proc.stderr, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1, (args, proc.stderr)
    assert victim.read_bytes() == b"a recording that must survive"
    assert not (tmp_path / "recordings").exists()  # no flight started, nothing half-written
    ranges = [
        ["pretrain", "--seed", "-1"], ["evaluate", "--seed", "-1"], ["evaluate", "--threads", "0"],
        ["evaluate", "--episodes", "0"], ["pretrain", "--episodes", "0"],
        ["pretrain", "--eval-episodes", "0"], ["train", "--updates", "0"], ["train", "--workers", "0"],
        ["train-from-log", "x.mcap", "--updates", "0"],
        ["train-from-log", "x.mcap", "--fresh-rollouts", "-1"],
        ["reconstruct", "x.mcap", "--threads", "0"], ["reconstruct", ".", "--all", "--jobs", "0"],
        ["fly", "--episodes", "0"],
    ]  # fmt: skip
    for args in ranges:  # the README: a value out of its option's range is a usage error, exit 2
        proc = dmarl(*args, cwd=tmp_path, check=False)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, (args, proc.stderr)
        assert "is not in the range" in proc.stderr, (args, proc.stderr)


HUGE = str(10**12)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["evaluate", "--preset", "tiny", "--episodes", HUGE, "--no-heatmap"], "fewer --episodes"),
        (
            ["train", "--preset", "tiny", "--batch-episodes", HUGE, "--out", "a.safetensors"],
            "--batch-episodes",
        ),
        (
            ["train-from-log", "GOLDEN", "--fresh-rollouts", HUGE, "--out", "a.safetensors"],
            "--fresh-rollouts",
        ),
    ],
)
def test_a_batch_too_large_for_the_memory_is_refused_before_it_is_built(
    tmp_path: Path, args: list[str], needle: str
) -> None:
    # the task list of 10**12 episodes filled the memory before the first one flew, the bar at
    # 0 and nothing said (a shared machine's memory, until the kernel killed the command)
    from dmarl.commands.common import available_memory_bytes

    if available_memory_bytes() is None:
        pytest.skip("the free memory is not known here")
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_sweep_s1.mcap"
    args = [str(golden) if a == "GOLDEN" else a for a in args]
    proc = dmarl(*args, cwd=tmp_path, check=False, max_memory=8 * 2**30)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "mission episodes at once, holding at least" in proc.stderr and needle in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not any(tmp_path.iterdir())  # nothing written


def test_more_workers_than_cpus_run_one_a_cpu_and_say_so(tmp_path: Path) -> None:
    # --workers 32 on two cores started 32 spawned workers (10.8 s against 0.67 s with one): a
    # local engine runs one a CPU, with the same results, and says so in one note line
    from dmarl.parallel import usable_cpus

    cpus = usable_cpus()
    args = ["evaluate", "--preset", "tiny", "--episodes", str(cpus + 1), "--json", "--no-heatmap"]
    one = dmarl(*args, cwd=tmp_path)
    many = dmarl(*args, "--workers", "100000", cwd=tmp_path)
    assert json.loads(many.stdout) == json.loads(one.stdout)
    note = [line for line in many.stderr.splitlines() if line.startswith("note: --workers")]
    assert note == [
        f"note: --workers 100000: running {cpus} worker process{'es' if cpus != 1 else ''}, one for each "
        "CPU here (more would only add their start-up; the results are the same)"
    ], many.stderr
    assert "note: --workers" not in one.stderr


def test_bad_config_value_names_key_and_allowed_values(tmp_path: Path) -> None:
    (tmp_path / "m.toml").write_text('preset = "tiny"\n[reward]\nexisting = "all"\n')
    proc = dmarl("fly", "--config", "m.toml", cwd=tmp_path, check=False)
    assert proc.returncode == 1 and "reward.existing" in proc.stderr and "picture, database" in proc.stderr


def test_corrupt_files_are_refused_cleanly(tmp_path: Path) -> None:
    (tmp_path / "junk.mcap").write_bytes(b"this is not mcap at all" * 10)
    proc = dmarl("inspect", "junk.mcap", cwd=tmp_path, check=False)
    assert proc.returncode == 1 and proc.stderr.splitlines() == [
        "error: junk.mcap is not an MCAP file (it starts with b'this is ', expected b'\\x89MCAP0\\r\\n'): "
        "give a .mcap recording written by dmarl"
    ]
    (tmp_path / "bad.safetensors").write_bytes(b"\x00" * 64)
    proc = dmarl("fly", "--preset", "tiny", "--policy", "bad.safetensors", cwd=tmp_path, check=False)
    assert proc.returncode == 1 and len(proc.stderr.splitlines()) == 1, proc.stderr
    assert proc.stderr.startswith("error: bad.safetensors is not a dmarl policy checkpoint"), proc.stderr
    assert not (tmp_path / "recordings").exists()  # nothing half-written


def test_sigkill_loses_at_most_the_step_in_flight(
    tmp_path: Path, long_flight: Callable[..., subprocess.Popen[str]]
) -> None:
    rec = tmp_path / "killed.mcap"
    proc = long_flight(rec, 400_000, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert rec.stat().st_size >= 400_000, "the mission did not get far enough to test a crash"

    inspected = dmarl("inspect", str(rec), "--json", check=False)
    assert inspected.returncode == 1  # the same verdict as the doctor's
    info = json.loads(inspected.stdout)
    assert info["state"] == "incomplete" and not info["sound"]
    fixed = tmp_path / "fixed.mcap"
    assert "recovered" in dmarl("recover", str(rec), "--out", str(fixed)).stdout
    assert dmarl("doctor", str(fixed)).returncode == 0  # what the README promises: a complete file
    assert dmarl("replay", str(fixed), "--verify", "--no-render").returncode == 0
    kept = list(open_recording(fixed).events())
    assert isinstance(kept[-1], ev.MissionEnd) and kept[-1].status == "killed"
    closing = kept[-2]
    assert isinstance(closing, ev.EpisodeEnd)
    # The kill usually lands inside an episode, which recover closes as killed; now and then
    # it lands between an episode's end and the next one's start: nothing is open then, and
    # the last episode keeps its own, natural end.
    between_episodes = closing.reason == ""
    assert between_episodes or closing.reason == "killed"
    survived = kept[:-1] if between_episodes else kept[:-2]

    # The same config and seed flown to completion: what survived is an exact prefix of it.
    full_rec = tmp_path / "full.mcap"
    n_eps = max(e.episode for e in kept if isinstance(e, ev.EpisodeStart)) + 1
    dmarl(*LONG_FLIGHT[:-2], "--episodes", str(n_eps), "--out", str(full_rec))
    full = [ev.event_to_dict(e) for e in open_recording(full_rec).events()]
    got = [ev.event_to_dict(e) for e in survived]
    assert got == full[: len(got)]
    # what was kept ends on a whole mission step: every drone's move of the last kept step
    steps_full = [(e["episode"], e["step"]) for e in full if e["type"] == "Step"]
    steps_kept = [(e["episode"], e["step"]) for e in got if e["type"] == "Step"]
    assert len(steps_kept) > 20
    assert steps_kept.count(steps_kept[-1]) == steps_full.count(steps_kept[-1])
    assert between_episodes or closing.lengths == tuple(  # closed at the step each drone had reached
        max(
            (
                e["step"]
                for e in got
                if e["type"] == "Step" and e["drone"] == d and e["episode"] == closing.episode
            ),
            default=0,
        )
        for d in closing.drones
    )


def test_usage_errors_and_failed_checks_exit_non_zero_without_a_traceback(tmp_path: Path) -> None:
    proc = dmarl("fly", "--bogus", check=False)
    assert proc.returncode == 2 and "No such option" in proc.stderr and "Traceback" not in proc.stderr
    proc = dmarl("inspect", check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    (tmp_path / "x.mcap").write_text("hello, not a recording")
    proc = dmarl("doctor", str(tmp_path / "x.mcap"), check=False)
    assert proc.returncode == 1 and "1 problem" in proc.stdout


def test_doctor_on_a_path_it_cannot_open_says_so_in_one_line(tmp_path: Path) -> None:
    """A missing file got a report ("0 steps, 0 pictures, 0 episodes, 0 channels", the problem,
    "1 problem(s)") on stdout, where every other command says one line; a file that opens keeps
    its report, whatever is wrong in it."""
    cases = [
        (tmp_path / "nope.mcap", f"error: recording {tmp_path / 'nope.mcap'} not found: check the path"),
        (tmp_path, f"error: {tmp_path} is not a file: give the path of a .mcap recording"),
    ]
    if os.geteuid() != 0:  # root reads any file
        locked = tmp_path / "locked.mcap"
        locked.write_bytes(b"x")
        locked.chmod(0)
        cases.append((locked, f"error: cannot read {locked}: Permission denied; check its permissions"))
    for path, line in cases:
        for json_flag in ([], ["--json"]):
            proc = dmarl("doctor", str(path), *json_flag, check=False)
            assert proc.returncode == 1, proc.stderr
            assert (proc.stdout, proc.stderr.splitlines()) == ("", [line]), (path, json_flag)
    (tmp_path / "empty.mcap").write_bytes(b"")
    proc = dmarl("doctor", str(tmp_path / "empty.mcap"), check=False)
    assert proc.returncode == 1 and "is empty (0 bytes)" in proc.stdout and proc.stderr == ""


def test_counts_of_one_are_said_in_the_singular(tmp_path: Path) -> None:
    """A mission of one drone and one step printed `1 drones (drone_0)`, `1 steps and rewards,
    1 action probabilities`, `1 episodes x 1 drones` and `1 problem(s)`."""
    (tmp_path / "one.toml").write_text(
        'preset = "tiny"\n[episode]\nmax_steps = 1\n[[drones]]\nname = "drone_0"\nface = "+x"\n'
    )
    rec = tmp_path / "one.mcap"
    fly = dmarl("fly", "--config", "one.toml", "--policy", "sweep", "--out", str(rec), cwd=tmp_path).stdout
    assert fly.startswith("dmarl fly tiny: 1 drone (drone_0), policy sweep\n"), fly
    verify = dmarl("replay", str(rec), "--verify").stdout.splitlines()[-1]
    said = "verify: OK - 1 step and rewards, 1 action probability, 2 pictures (2 views: "
    assert verify.startswith(said), verify
    doctor = dmarl("doctor", str(rec)).stdout
    assert doctor.startswith(f"dmarl doctor {rec}: 1 step, 2 pictures, 1 episode, "), doctor
    args = ["evaluate", "--config", "one.toml", "--policy", "sweep", "--episodes", "1", "--no-heatmap"]
    assert "sweep on tiny: 1 episode x 1 drone, seed 0" in dmarl(*args, cwd=tmp_path).stdout
    fixed = dmarl("recover", str(rec), "--out", str(tmp_path / "r.mcap")).stdout
    assert fixed.startswith("recovered 1 step and 2 pictures into "), fixed
    (tmp_path / "x.mcap").write_text("hello, not a recording")
    proc = dmarl("doctor", str(tmp_path / "x.mcap"), check=False)
    assert proc.returncode == 1 and proc.stdout.endswith("\n1 problem\n"), proc.stdout


def test_outputs_that_cannot_be_written_are_refused_in_one_line_before_the_work(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("x")  # a folder cannot be made inside a file
    cases = [
        ("evaluate", "--preset", "tiny", "--episodes", "2", "--heatmap", str(blocker / "h.png")),
        ("evaluate", "--preset", "tiny", "--episodes", "2", "--heatmap", str(tmp_path)),
        ("pretrain", "--grid", "2x3", "--episodes", "50", "--out", str(blocker / "p.safetensors")),
        ("train", "--preset", "tiny", "--updates", "1", "--out", str(blocker / "t.safetensors")),
    ]
    for args in cases:
        proc = dmarl(*args, cwd=tmp_path, check=False)
        assert proc.returncode == 1, (args, proc.stderr)
        assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert proc.stderr.startswith("error: ") and (
            "cannot write" in proc.stderr or "is a folder" in proc.stderr
        )
        assert not (tmp_path / "runs").exists()  # refused before anything was flown or trained
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_an_os_error_no_command_names_is_still_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import dmarl.cli as cli

    def app() -> None:
        raise FileNotFoundError(2, "No such file or directory", "/nowhere/x.mcap")

    monkeypatch.setattr(cli, "app", app)
    with pytest.raises(SystemExit) as exit_:
        cli.main()
    err = capsys.readouterr().err
    assert exit_.value.code == 1 and err.startswith("error: /nowhere/x.mcap: No such file or directory;")
    assert len(err.strip().splitlines()) == 1


def test_view_without_a_display_says_what_to_do_instead_of_hanging(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(var, raising=False)
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_sweep_s1.mcap"
    # replay --rate streams to the viewer too; it has no --save, and its line sent users to one
    for args in (["view", str(golden)], ["replay", str(golden), "--rate", "0"]):
        proc = dmarl(*args, check=False)
        assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
        assert proc.stderr.strip().splitlines() == [
            "error: no display to open the Rerun viewer on (DISPLAY is not set): write the review "
            f"with `dmarl view {golden} --save FILE.rrd` and open it with `rerun FILE.rrd` on a "
            "machine with a screen"
        ], proc.stderr


def test_real_drones_fly_one_episode_per_mission(tmp_path: Path) -> None:
    (tmp_path / "real.toml").write_text(
        'preset = "tiny"\n[[drones]]\nname = "drone_0"\nface = "+x"\nlink = "bebop"\n'
    )
    proc = dmarl("fly", "--config", "real.toml", "--episodes", "2", cwd=tmp_path, check=False)
    assert proc.returncode == 1 and "one episode per mission" in proc.stderr
    assert not (tmp_path / "recordings").exists()  # refused before anything connected or was written


def test_verify_of_a_recording_cut_before_any_step_is_not_reported_ok(tmp_path: Path) -> None:
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_sweep_s1.mcap"
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(golden.read_bytes()[:20_000])  # metadata and attachments, no whole step
    proc = dmarl("replay", str(cut), "--verify", check=False)
    assert proc.returncode == 1 and proc.stderr.startswith(f"error: {cut} is incomplete")
    assert "verify: OK" not in proc.stdout and len(proc.stderr.strip().splitlines()) == 1
    # the advice matches what recover can do: nothing here, so it says to fly again
    assert "has nothing to save: fly the mission again" in proc.stderr
    assert "writes a complete, closed copy" not in proc.stderr
    assert (
        "nothing to recover"
        in dmarl("recover", str(cut), "--out", str(tmp_path / "x.mcap"), check=False).stderr
    )
    later = tmp_path / "later.mcap"
    later.write_bytes(golden.read_bytes()[: golden.stat().st_size * 3 // 4])  # whole steps survive
    proc = dmarl("replay", str(later), "--verify", check=False)
    assert proc.returncode == 1 and "`dmarl recover` writes a complete, closed copy" in proc.stderr
    # one line, counting the doctor's other problems (an episode never closed, no MissionEnd)
    assert len(proc.stderr.splitlines()) == 1 and " (and 2 more problems); `dmarl doctor " in proc.stderr
    assert dmarl("doctor", str(later), check=False).stdout.rstrip().endswith("\n3 problems")
    assert dmarl("recover", str(later), "--out", str(tmp_path / "fixed.mcap")).returncode == 0
    # a sound recording of a mission that never flew a step: nothing to verify, never "OK"
    rec = open_recording(golden)
    start = next(iter(rec.events()))
    empty = tmp_path / "empty.mcap"
    with RecordingWriter(empty, rec.metadata, rec.attachments, fsync=False) as w:
        w.write(start)
        w.write(ev.MissionEnd(start.t_ns, "link_lost", 0, 0, 0))
        w.flush_step()
    assert dmarl("doctor", str(empty)).returncode == 0
    proc = dmarl("replay", str(empty), "--verify", check=False)
    assert proc.returncode == 1 and "nothing to verify" in proc.stderr and "verify: OK" not in proc.stdout


@pytest.mark.parametrize("keep", [0.5, 0.98])
def test_every_command_gives_a_cut_recording_the_same_verdict(tmp_path: Path, keep: float) -> None:
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_untrained_s3.mcap"
    cut = tmp_path / "cut.mcap"
    data = golden.read_bytes()
    cut.write_bytes(data[: int(len(data) * keep)])
    doctor = dmarl("doctor", str(cut), check=False)
    found = [x.strip().removeprefix("problem ") for x in doctor.stdout.splitlines() if "  problem " in x]
    assert doctor.returncode == 1 and found[0].startswith("file: the file ends inside a record"), (
        doctor.stdout
    )
    verdict = found[0]  # the doctor's first problem: what every other command says, in one line
    inspect = dmarl("inspect", str(cut), check=False)
    assert inspect.returncode == 1 and f"\nnot sound: {verdict}" in inspect.stdout, inspect.stdout
    for args in (
        ["replay", str(cut), "--verify"],
        ["view", str(cut), "--save", str(tmp_path / "cut.rrd")],
        ["reconstruct", str(cut)],
        ["train-from-log", str(cut), "--updates", "1", "--out", str(tmp_path / "p.safetensors")],
    ):
        proc = dmarl(*args, check=False)
        assert proc.returncode == 1, (args, proc.stdout, proc.stderr)
        assert len(proc.stderr.splitlines()) == 1, (args, proc.stderr)
        assert proc.stderr.startswith(f"error: {cut} is incomplete: {verdict}"), (args, proc.stderr)
    assert not (tmp_path / "cut.rrd").exists() and not (tmp_path / "p.safetensors").exists()


def test_a_chunk_failing_its_crc_is_not_called_complete(tmp_path: Path) -> None:
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_random_s2.mcap"
    data = bytearray(golden.read_bytes())
    data[len(data) // 2] ^= 0x04  # inside a chunk
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    proc = dmarl("inspect", str(bad), check=False)
    assert proc.returncode == 1 and "DAMAGED" in proc.stdout and "not sound" in proc.stdout
    assert dmarl("doctor", str(bad), check=False).returncode == 1


@pytest.mark.parametrize("name", ["", "  "])
def test_an_empty_preset_is_refused_as_an_unknown_one_by_every_command(tmp_path: Path, name: str) -> None:
    """`fly --preset ""` flew paper-boxes and exited 0 (an empty name was taken as none), and
    a recording world or train-from-log took the recording's own task instead."""
    golden = str(Path(__file__).parent.parent / "recordings" / "golden" / "tiny_random_s2.mcap")
    token = tmp_path / "token"
    token.write_text("a-token-of-at-least-16-characters\n")
    commands = [
        ["fly", "--out", "o.mcap"],
        ["fly", "--link", f"replay:{golden}", "--out", "o.mcap"],
        ["train", "--updates", "1", "--out", "t.safetensors"],
        ["train-from-log", golden, "--updates", "1", "--out", "t.safetensors"],
        ["evaluate", "--episodes", "1", "--no-heatmap"],
        ["evaluate", "--link", f"replay:{golden}", "--episodes", "1", "--no-heatmap"],
        ["serve", "--token-file", str(token), "--wait-s", "1", "--out", "o.mcap"],
        ["emulate", "airsim", "--print-settings"],
    ]
    for args in commands:
        proc = dmarl(*args, "--preset", name, cwd=tmp_path, check=False)
        assert proc.returncode == 1, (args, proc.stdout, proc.stderr)
        assert proc.stderr.splitlines() == [
            f"error: unknown preset {name!r}: expected one of paper-boxes, patchy, house, tiny, "
            "paper-boxes-real"
        ], args
        assert proc.stdout == "", args
    assert [p.name for p in tmp_path.iterdir()] == ["token"]


def test_fly_help_names_the_default_preset() -> None:
    text = " ".join(dmarl("fly", "--help").stdout.replace("│", " ").split())
    assert "Mission preset: paper-boxes (the default), patchy, house, tiny, paper-boxes-real." in text


@pytest.mark.parametrize(
    "args",
    [
        ["train", "--preset", "tiny", "--updates", "1", "--batch-episodes", "2"],
        ["train-from-log", str(Path(__file__).parent.parent / "recordings" / "golden" / "tiny_sweep_s1.mcap"),
         "--updates", "1"],
    ],
)  # fmt: skip
def test_init_none_trains_from_scratch(tmp_path: Path, args: list[str]) -> None:
    proc = dmarl(*args, "--init", "none", "--out", str(tmp_path / "p.safetensors"), cwd=tmp_path)
    assert "scratch" in " ".join(proc.stdout.replace("│", " ").split())
    assert (tmp_path / "p.safetensors").is_file()


def _json_outputs(tmp_path: Path) -> dict[str, str]:
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_sweep_s1.mcap"
    return {
        "inspect": dmarl("inspect", str(golden), "--json").stdout,
        "doctor": dmarl("doctor", str(golden), "--json").stdout,
        "replay": dmarl("replay", str(golden), "--json").stdout,
        "recover": dmarl("recover", str(golden), "--out", str(tmp_path / "r.mcap"), "--json").stdout,
        "fly": dmarl("fly", "--preset", "tiny", "--policy", "sweep", "--json", cwd=tmp_path).stdout,
        "evaluate": dmarl(
            "evaluate", "--policy", "sweep", "--preset", "tiny", "--episodes", "1", "--json",
            "--heatmap", str(tmp_path / "h.png"),
        ).stdout,
    }  # fmt: skip


def test_every_json_output_has_one_style(tmp_path: Path) -> None:
    for name, out in _json_outputs(tmp_path).items():
        data = json.loads(out)
        assert out == json.dumps(data, indent=2, sort_keys=True) + "\n", name  # nothing before, one style


def test_tables_are_not_cut_at_80_columns(tmp_path: Path) -> None:
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_random_s2.mcap"
    out = dmarl("replay", str(golden)).stdout  # not a terminal: rich would use 80 columns
    assert "…" not in out and "drone_1" in out and "coverage" in out
    inspected = dmarl("inspect", str(golden)).stdout
    assert "…" not in inspected and "/drone_1/calibration" in inspected


def test_progress_reaches_a_log(tmp_path: Path) -> None:
    env = {**os.environ, "DMARL_PROGRESS_EVERY_S": "0.05"}
    proc = subprocess.run(
        [sys.executable, "-m", "dmarl", "pretrain", "--grid", "2x3", "--episodes", "3000", "--out",
         str(tmp_path / "p.safetensors")],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    lines = [x for x in proc.stderr.splitlines() if x.startswith("pretraining 2x3: ")]
    assert lines and lines[-1].startswith("pretraining 2x3: 3000/3000 (")  # the last one says it is done


def test_a_table_never_cuts_a_long_value(capsys: pytest.CaptureFixture[str]) -> None:
    from dmarl.commands.common import print_table

    path = "runs/" + "offline_policy_" * 8 + "3x3.safetensors"
    print_table(
        "trained", [("checkpoint", path), ("mean importance weight (first -> last)", "1.000 -> 0.98")]
    )
    out = capsys.readouterr().out
    assert path in out and "…" not in out


def test_the_example_mission_file_flies_and_passes_the_doctor(tmp_path: Path) -> None:
    example = Path(__file__).parent.parent / "docs" / "examples" / "mission.toml"
    rec = tmp_path / "example.mcap"
    out = json.loads(
        dmarl("fly", "--config", str(example), "--policy", "sweep", "--out", str(rec), "--json").stdout
    )
    assert out["drones"] == ["drone_0", "drone_1"] and out["steps"] > 0
    assert dmarl("doctor", str(rec)).returncode == 0
    start = next(iter(open_recording(rec).events()))
    assert isinstance(start, ev.MissionStart) and json.loads(start.config_json)["grid"]["cols"] == 4


@pytest.mark.parametrize("damage", ["a channel id flipped in the summary", "a duplicated byte range"])
def test_the_damage_that_made_inspect_crash_is_one_verdict(tmp_path: Path, damage: str) -> None:
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_untrained_s3.mcap"
    data = bytearray(golden.read_bytes())
    if damage == "a channel id flipped in the summary":  # was a KeyError in the summary lookup
        footer = len(data) - 8 - 29
        (summary_start,) = struct.unpack("<Q", data[footer + 9 : footer + 17])
        at = data.index(b"/dmarl/mission_end", summary_start) - 2 - 4  # back over the schema id and length
        data[at - 2] ^= 0x40  # the channel id
    else:  # a range copied into the metadata record, so a string length lands in binary data
        data[60:60] = data[5000:5100]
    path = tmp_path / "bad.mcap"
    path.write_bytes(bytes(data))
    doctor = dmarl("doctor", str(path), check=False)
    found = [
        x.strip().removeprefix("problem file: ") for x in doctor.stdout.splitlines() if "  problem " in x
    ]
    assert doctor.returncode == 1 and len(found) == 1 and doctor.stdout.rstrip().endswith("\n1 problem")
    inspect = dmarl("inspect", str(path), check=False)
    # the same verdict, one line: on stderr when nothing could be read, else under the summary
    said = inspect.stderr.splitlines() or [
        x for x in inspect.stdout.splitlines() if x.startswith("not sound: ")
    ]
    assert inspect.returncode == 1 and len(said) == 1 and found[0] in said[0], (
        inspect.stdout,
        inspect.stderr,
    )


@pytest.mark.parametrize("value", ["abc", "0", "-5", "nan"])
def test_a_bad_progress_interval_is_refused_before_anything_starts(tmp_path: Path, value: str) -> None:
    out = tmp_path / "x.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "dmarl", "fly", "--preset", "tiny", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "DMARL_PROGRESS_EVERY_S": value},
    )
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"error: bad DMARL_PROGRESS_EVERY_S={value!r}: expected a positive number of seconds"
    ]
    assert not out.exists()


def _every_command_name() -> list[str]:
    from dmarl import cli

    names = [cli._command_name(c) for c in cli.app.registered_commands]
    names += [cli._group_name(g) for g in cli.app.registered_groups]
    assert None not in names
    return [n for n in names if n is not None]


@pytest.mark.parametrize("tail", [["--help"], ["--no-such-option"], []])
def test_a_command_run_alone_behaves_as_in_the_whole_app(tail: list[str]) -> None:
    """``main`` hands typer only the command named (a faster start): its help, its usage
    errors and their exit codes must be the whole app's."""
    from typer.testing import CliRunner

    from dmarl import cli

    names = _every_command_name()
    assert {"fly", "replay", "train-from-log", "cache"} <= set(names)
    runner = CliRunner()
    for name in names:
        args = [name, *tail]
        one = cli.app_for(args)
        assert one is not cli.app
        assert len(one.registered_commands) + len(one.registered_groups) == 1
        if tail == [] and name not in ("cache",):
            continue  # a command without its arguments would start work (or need a file)
        whole = runner.invoke(cli.app, args, env={"COLUMNS": "100"})
        alone = runner.invoke(one, args, env={"COLUMNS": "100"})
        assert (alone.exit_code, alone.output) == (whole.exit_code, whole.output), name
    for sub in (["cache", "info", "--help"], ["cache", "clear", "--help"], ["cache", "nope"]):
        whole = runner.invoke(cli.app, sub, env={"COLUMNS": "100"})
        alone = runner.invoke(cli.app_for(sub), sub, env={"COLUMNS": "100"})
        assert (alone.exit_code, alone.output) == (whole.exit_code, whole.output), sub


def test_the_whole_app_answers_what_names_no_one_command() -> None:
    from dmarl import cli

    for args in ([], ["--help"], ["--version"], ["no-such-command"], ["--version", "fly"]):
        assert cli.app_for(args) is cli.app
    assert "No such command" in dmarl("no-such-command", check=False).stderr
    help_text = dmarl("replay", "--help").stdout
    assert "Usage:" in help_text and "replay" in help_text and "--no-render" in help_text


def test_verifying_a_recording_loads_only_what_reading_needs(tmp_path: Path) -> None:
    """`dmarl replay --verify` starts in a fraction of a second: it does not load the
    recorder (mcap's writer reads package metadata on import), importlib.metadata, numpy.ma
    (np.unique's first call), faiss, torch or OpenCV for a simulated recording whose views
    are in the view store, nor the standard library's modules that only other commands use
    (tomllib, socket, importlib.resources, concurrent.futures: 26 ms together here)."""
    rec = tmp_path / "r.mcap"
    dmarl("fly", "--preset", "tiny", "--out", str(rec))
    code = (
        "import sys; sys.argv = ['dmarl', 'replay', sys.argv[1], '--verify', '--json']\n"
        "import dmarl.cli\n"
        "try:\n    dmarl.cli._main()\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
        "mods = ('mcap.writer', 'importlib.metadata', 'numpy.ma', 'faiss', 'torch', 'cv2',"
        " 'dmarl.log.recover', 'tomllib', 'socket', 'importlib.resources', 'concurrent.futures')\n"
        "print('loaded:', [m for m in mods if m in sys.modules], file=sys.stderr)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code, str(rec)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert '"ok": true' in proc.stdout
    assert "loaded: []" in proc.stderr, proc.stderr


def test_an_empty_config_file_flies_with_a_note(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dmarl import config as cfgmod
    from dmarl.commands.fly import load_config

    empty = tmp_path / "empty.toml"
    empty.write_text("# nothing set yet\n")
    assert load_config(None, empty, None) == cfgmod.preset("paper-boxes")
    assert "empty.toml sets nothing; using the defaults of preset paper-boxes" in capsys.readouterr().err
    (tmp_path / "tiny.toml").write_text('preset = "tiny"\n')
    assert load_config(None, tmp_path / "tiny.toml", None) == cfgmod.preset("tiny")
    assert capsys.readouterr().err == ""


def test_a_bad_drone_name_is_one_line_and_leaves_no_recording(tmp_path: Path) -> None:
    (tmp_path / "m.toml").write_text('preset = "tiny"\n[[drones]]\nname = "a/b"\nface = "+x"\n')
    out = tmp_path / "x.mcap"
    proc = dmarl("fly", "--config", str(tmp_path / "m.toml"), "--out", str(out), check=False)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "error: bad value for drones[].name: 'a/b'; expected letters, digits, '_', '-' or '.' (not starting"
        " with '-' or '.'), and not 'dmarl': it prefixes the drone's topics in the recording"
    ]
    assert not out.exists()


def test_a_dependency_missing_from_the_environment_is_one_line(tmp_path: Path) -> None:
    # an environment made before a dependency was added (threadpoolctl, for pretraining):
    # the command names the package and the fix instead of printing a traceback
    blocked = tmp_path / "blocked"
    blocked.mkdir()
    (blocked / "threadpoolctl.py").write_text(
        "raise ModuleNotFoundError(\"No module named 'threadpoolctl'\", name='threadpoolctl')\n"
    )
    out = tmp_path / "pre.safetensors"
    path = f"{blocked}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"
    proc = dmarl(
        "pretrain",
        "--episodes",
        "100",
        "--out",
        str(out),
        check=False,
        env={**os.environ, "PYTHONPATH": path},
    )
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "'threadpoolctl'" in lines[0] and "pip install" in lines[0]


def test_paths_that_look_like_markup_print_as_typed(tmp_path: Path) -> None:
    # a folder "x[" holding "y]" makes the path read x[/y]/..., a closing tag to rich; [bold]
    # and :smile: would be eaten or turned into an emoji if the commands printed markup
    folder = tmp_path / "x[" / "y]"
    folder.mkdir(parents=True)
    rec = folder / "run[bold] :smile: [2].mcap"
    shown = str(rec)
    outputs = {
        "fly": dmarl("fly", "--preset", "tiny", "--out", shown, "--seed", "1").stdout,
        "inspect": dmarl("inspect", shown).stdout,
        "doctor": dmarl("doctor", shown).stdout,
        "replay": dmarl("replay", shown, "--verify").stdout,
    }
    for name, out in outputs.items():
        assert shown in out, (name, out)
    assert "verify: OK" in outputs["replay"]
    cut = folder / "cut [red].mcap"
    cut.write_bytes(rec.read_bytes()[: rec.stat().st_size // 2])
    proc = dmarl("doctor", str(cut), check=False)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr and str(cut) in proc.stdout


def test_table_cells_and_styled_text_are_never_read_as_markup(capsys: pytest.CaptureFixture[str]) -> None:
    from dmarl.commands.common import print_table, styled, text_console

    print_table("runs [bold]x[/]", [("checkpoint", "runs/a[/b]:smile:.safetensors")])
    text_console().print(styled(("verify: OK", "green"), " - [red]kept[/red] :x:"))
    out = capsys.readouterr().out
    assert "runs [bold]x[/]" in out and "runs/a[/b]:smile:.safetensors" in out
    assert "verify: OK - [red]kept[/red] :x:" in out


def test_a_tilde_the_shell_left_as_typed_means_the_home_folder(tmp_path: Path) -> None:
    home, work = tmp_path / "home", tmp_path / "work"
    home.mkdir()
    work.mkdir()
    env = {**os.environ, "HOME": str(home)}
    # the shell expands no ~ after "--out=" or "replay:": dmarl does, instead of writing into
    # a folder named "~" under the current one
    dmarl("fly", "--preset", "tiny", "--seed", "1", "--out=~/t.mcap", cwd=work, env=env)
    assert (home / "t.mcap").is_file() and not (work / "~").exists()
    out = dmarl(
        "evaluate", "--policy", "sweep", "--link", "replay:~/t.mcap", "--episodes", "1", "--json",
        cwd=work, env=env,
    ).stdout  # fmt: skip
    assert json.loads(out)["episodes"] == 1
    for var, args in (
        ("DMARL_CACHE_DIR", ["cache", "info"]),
        ("DMARL_CACHE_DIR", ["fly", "--preset", "tiny"]),
    ):
        proc = dmarl(*args, cwd=work, env={**env, var: "~no_such_user_dmarl/x"}, check=False)
        assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
        assert proc.stderr.strip().splitlines() == [
            "error: bad DMARL_CACHE_DIR='~no_such_user_dmarl/x': its ~ names no home folder here;"
            " give the folder's full path"
        ]


def test_only_a_leading_tilde_of_an_option_value_is_expanded() -> None:
    from dmarl.cli import expand_option_tilde

    home = os.path.expanduser("~")
    assert expand_option_tilde("--out=~/r.mcap") == f"--out={home}/r.mcap"
    assert expand_option_tilde("--out=~") == f"--out={home}"
    for arg in (
        "--out=a/~/r.mcap",
        "-o=~/r",
        "~/r.mcap",
        "--out",
        "--name=x~",
        "--out=~no_such_user_dmarl/r",
    ):
        assert expand_option_tilde(arg) == arg


def test_recover_onto_a_full_disk_names_its_destination_and_keeps_the_source(tmp_path: Path) -> None:
    """A write that failed mid-way named recover's working file ("r.mcap.1726.part: File too
    large"), a name the user never gave; the file size limit stands in for a full disk."""
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_sweep_s1.mcap"
    src = tmp_path / "src.mcap"
    src.write_bytes(golden.read_bytes())

    def small_files() -> None:
        import resource

        resource.setrlimit(resource.RLIMIT_FSIZE, (src.stat().st_size // 3,) * 2)

    proc = subprocess.run(
        [sys.executable, "-m", "dmarl", "recover", "src.mcap", "--out", "fixed.mcap"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
        preexec_fn=small_files,
    )
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stderr.startswith("error: cannot write the recovered recording fixed.mcap: File too large; ")
    assert proc.stderr.endswith(
        "; nothing was written and src.mcap is untouched (the file outgrew this shell's file size "
        "limit (ulimit -f): raise it and recover again)\n"
    ), proc.stderr
    assert ".part" not in proc.stderr, proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src.mcap"]  # no half-written file left
    assert src.read_bytes() == golden.read_bytes()


def test_recover_makes_the_folder_of_its_out_as_fly_does(tmp_path: Path) -> None:
    rec = tmp_path / "r.mcap"
    dmarl("fly", "--preset", "tiny", "--seed", "1", "--out", str(rec))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(rec.read_bytes()[: rec.stat().st_size * 2 // 3])
    out = tmp_path / "new" / "deeper" / "fixed.mcap"
    proc = dmarl("recover", str(cut), "--out", str(out))
    assert f"`dmarl doctor` accepts {out}" in proc.stdout and open_recording(out).complete
    nowhere = tmp_path / "no" / "f.mcap"
    gone = dmarl("recover", str(tmp_path / "gone.mcap"), "--out", str(nowhere), check=False)
    assert gone.returncode == 1 and "gone.mcap not found" in gone.stderr
    (tmp_path / "text.mcap").write_text("not a recording")
    (tmp_path / "early.mcap").write_bytes(rec.read_bytes()[:1000])  # cut before any step
    for source in ("text.mcap", "early.mcap"):
        refused = dmarl("recover", str(tmp_path / source), "--out", str(nowhere), check=False)
        assert refused.returncode == 1 and refused.stderr.count("\n") == 1, refused.stderr
    assert not (tmp_path / "no").exists()  # a source with nothing to recover makes no folder
    refused = dmarl("view", str(cut), "--save", str(nowhere.with_suffix(".rrd")), check=False)
    assert refused.returncode == 1 and "is incomplete" in refused.stderr
    assert not (tmp_path / "no").exists()  # nor does a view of a recording it refuses


def test_a_default_name_taken_meanwhile_moves_on_and_an_out_that_exists_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # two `dmarl fly` started in the same second both chose recordings/<time>_tiny.mcap, and
    # the one that opened it second was refused
    import dmarl.commands.fly as fly
    from dmarl.config import preset
    from dmarl.errors import RecordingExists
    from dmarl.learning.policies import load_policy
    from dmarl.mission import recording_metadata

    cfg = preset("tiny")
    meta = recording_metadata(cfg, load_policy("sweep", cfg))
    taken = tmp_path / "recordings" / "20261225T000000Z_tiny.mcap"
    taken.parent.mkdir()
    taken.write_bytes(b"another flight's recording")
    names = iter([taken, taken.with_name("20261225T000000Z_tiny_1.mcap")])  # as chosen, then after it
    monkeypatch.setattr(fly, "default_recording_path", lambda preset_name: next(names))
    with fly.new_recording(None, "tiny", meta, ()) as writer:
        assert writer.path.name == "20261225T000000Z_tiny_1.mcap"
    assert taken.read_bytes() == b"another flight's recording"
    with pytest.raises(RecordingExists, match="already exists"):
        fly.new_recording(taken, "tiny", meta, ())
    assert taken.read_bytes() == b"another flight's recording"


def test_evaluate_without_a_heatmap_writes_nothing(tmp_path: Path) -> None:
    args = ["evaluate", "--policy", "sweep", "--preset", "tiny", "--episodes", "2"]
    out = json.loads(dmarl(*args, "--no-heatmap", "--json", cwd=tmp_path).stdout)
    assert out["heatmap"] is None and out["episodes"] == 2 and out["coverage_heatmaps"]
    assert list(tmp_path.iterdir()) == []  # a read-only folder can be evaluated in
    both = dmarl(*args, "--no-heatmap", "--heatmap", "h.png", cwd=tmp_path, check=False)
    assert both.returncode == 1
    assert both.stderr.strip() == "error: give --heatmap FILE.png or --no-heatmap, not both"


LONG = "c" * 240


@pytest.mark.parametrize(
    ("args", "name"),
    [
        # the checkpoint's name fits (252 bytes), its temporary's (256) did not: the
        # training ran to its end, then was lost in "File name too long"
        (["pretrain", "--grid", "2x3", "--episodes", "200", "--eval-episodes", "10"], LONG + ".safetensors"),
        (["train", "--preset", "tiny", "--init", "none", "--updates", "1"], LONG + ".safetensors"),
        (["evaluate", "--policy", "sweep", "--preset", "tiny", "--heatmap"], LONG + "h" * 12 + ".png"),
        # its copy in the making, NAME.PID.part, is longer than NAME: "File name too long"
        (
            ["recover", str(Path(__file__).parents[1] / "recordings/golden/tiny_sweep_s1.mcap")],
            LONG + "r" * 5 + ".mcap",
        ),
    ],
)
def test_an_output_name_too_long_for_its_folder_is_refused_before_any_work(
    tmp_path: Path, args: list[str], name: str
) -> None:
    option = [] if args[-1] == "--heatmap" else ["--out"]
    proc = dmarl(*args, *option, str(tmp_path / name), check=False)
    assert proc.returncode == 1, proc.stderr
    line = proc.stderr.strip()
    assert "\n" not in line and line.startswith("error: cannot write ") and "choose a shorter name" in line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "args",
    [
        ["pretrain", "--grid", "2x3", "--episodes", "200", "--eval-episodes", "10"],
        ["train", "--preset", "tiny", "--init", "none", "--updates", "1"],
    ],
)
def test_an_out_without_suffix_whose_checkpoint_is_a_folder_is_refused_before_any_work(
    tmp_path: Path, args: list[str]
) -> None:
    """--out run writes run.safetensors; with a folder of that name the check passed (run
    itself is free), the training ran, and the save failed: "run.safetensors.tmp: Is a directory"."""
    (tmp_path / "run.safetensors").mkdir()
    proc = dmarl(*args, "--out", str(tmp_path / "run"), check=False)
    assert proc.returncode == 1, proc.stderr
    folder = tmp_path / "run.safetensors"
    assert proc.stderr.splitlines() == [
        f"error: --out {folder} is a folder: give the checkpoint's name, such as "
        f"{folder / 'policy.safetensors'}"
    ]
    assert [p.name for p in tmp_path.iterdir()] == ["run.safetensors"]


GOLDEN_TINY = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_random_s2.mcap"


@pytest.mark.parametrize(
    "args",
    [
        ["pretrain", "--grid", "2x3", "--episodes", "200", "--eval-episodes", "10"],
        ["train", "--preset", "tiny", "--init", "none", "--updates", "1"],
        ["train-from-log", str(GOLDEN_TINY), "--init", "none", "--updates", "1"],
    ],
)
@pytest.mark.parametrize("name", ["p.txt", "tt.pt"])
def test_a_checkpoint_out_with_another_suffix_is_refused_before_any_work(
    tmp_path: Path, args: list[str], name: str
) -> None:
    """--out p.txt trained, then wrote p.txt.safetensors, p.txt.curves.json and p.txt.png, as
    --out tt.pt wrote tt.pt.safetensors; fly --out x.txt has always been refused."""
    out = tmp_path / name
    proc = dmarl(*args, "--out", str(out), check=False)
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.splitlines() == [
        f"error: checkpoint {out} does not end in .safetensors: give a .safetensors file name"
    ]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "args",
    [
        ["pretrain", "--grid", "2x3", "--episodes", "200", "--eval-episodes", "10"],
        ["train", "--preset", "tiny", "--init", "none", "--updates", "1"],
        ["train-from-log", str(GOLDEN_TINY), "--init", "none", "--updates", "1"],
    ],
)
def test_a_checkpoint_out_naming_a_folder_is_refused_and_one_in_place_is_said_to_be_replaced(
    tmp_path: Path, args: list[str]
) -> None:
    """--out runs, an existing folder, wrote runs.safetensors, runs.png and runs.curves.json
    beside it, not in it; a second run onto the same --out replaced the first's checkpoint
    without a word (recordings are never overwritten, checkpoints are)."""
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "q.safetensors").mkdir()  # --out runs/q names this folder too
    for out in ("runs", "runs/q", "runs/q.safetensors"):
        proc = dmarl(*args, "--out", out, cwd=tmp_path, check=False)
        assert proc.returncode == 1, proc.stderr
        folder = out if out == "runs" else "runs/q.safetensors"
        assert proc.stderr.splitlines() == [
            f"error: --out {folder} is a folder: give the checkpoint's name, such as "
            f"{folder}/policy.safetensors"
        ]
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["q.safetensors"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs"]
    ckpt = tmp_path / "runs" / "p.safetensors"
    ckpt.write_bytes(b"an earlier run's checkpoint")
    before = ckpt.stat().st_ino
    again = dmarl(*args, "--out", "runs/p", cwd=tmp_path)
    note = "note: runs/p.safetensors exists: a finished training replaces it, its curves and their picture"
    assert again.stderr.count(note) == 1, again.stderr  # said once, before the work
    assert ckpt.stat().st_ino != before and ckpt.read_bytes() != b"an earlier run's checkpoint"


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc, which takes no new file")
def test_an_output_in_a_folder_that_takes_no_file_is_refused_naming_it_before_any_work(
    tmp_path: Path,
) -> None:
    """/proc is a folder that root may write to, by its permissions, and that creates no file:
    the check passed, the work ran, and its end said `/proc/p.safetensors.13415.tmp: No such
    file or directory` (the temporary file's name), `cannot create recording
    /proc/h.mcap.25166.part` (recover's) or, for fly, came after the scene was built."""
    tiny = ["--preset", "tiny", "--init", "none", "--updates", "1"]
    cases = [
        (["pretrain", "--grid", "2x3", "--episodes", "200", "--eval-episodes", "10", "--out"], "checkpoint"),
        (["train", *tiny, "--out"], "checkpoint"),
        (["train-from-log", str(GOLDEN_TINY), "--init", "none", "--updates", "1", "--out"], "checkpoint"),
        (["fly", "--preset", "tiny", "--policy", "sweep", "--out"], "recording"),
        (["recover", str(GOLDEN_TINY), "--out"], "recovered recording"),
        (["evaluate", "--preset", "tiny", "--policy", "sweep", "--episodes", "1", "--heatmap"], "heatmap"),
        (["view", str(GOLDEN_TINY), "--save"], "Rerun file"),
    ]
    suffix = {"checkpoint": ".safetensors", "heatmap": ".png", "Rerun file": ".rrd"}
    for args, what in cases:
        out = f"/proc/dmarl-test{suffix.get(what, '.mcap')}"
        proc = dmarl(*args, out, cwd=tmp_path, check=False)
        assert proc.returncode == 1, (args, proc.stderr)
        lines = proc.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: cannot write {what} {out}: "), (args, lines)
        assert lines[0].endswith("; choose another path"), lines
    proc = dmarl("reconstruct", str(GOLDEN_TINY), "--out", "/proc/dmarl-test", check=False)
    assert proc.returncode == 1 and proc.stderr.splitlines() == [
        "error: cannot write the model folder /proc/dmarl-test/tiny_random_s2.colmap: No such file or "
        "directory; give --out another folder"
    ]
    assert list(tmp_path.iterdir()) == []


def test_an_output_under_a_file_is_refused_naming_the_file_before_any_work(tmp_path: Path) -> None:
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_random_s2.mcap"
    (tmp_path / "f").write_text("a file")
    for args, what in (
        (["view", str(golden), "--save", str(tmp_path / "f" / "x.rrd")], "Rerun file"),
        (
            ["evaluate", "--policy", "sweep", "--preset", "tiny", "--heatmap", str(tmp_path / "f" / "h.png")],
            "heatmap",
        ),
    ):
        proc = dmarl(*args, check=False)
        assert proc.returncode == 1, proc.stderr
        why = f"{tmp_path / 'f'} is a file, not a folder; choose another path"
        # one line: rerun never started, nothing was flown
        assert proc.stderr.splitlines() == [f"error: cannot write {what} {args[-1]}: {why}"]


def test_pretrain_takes_init_as_train_does_and_keeps_a_checkpoint_s_widths(tmp_path: Path) -> None:
    """`--init none` and `--init default` mean what they mean to `train`; `--hidden` is a new
    network's, and one that contradicts the --init checkpoint is refused, not ignored."""
    base = ["pretrain", "--grid", "3x3", "--episodes", "100", "--eval-episodes", "5"]
    dmarl(*base, "--init", "none", "--out", str(tmp_path / "new.safetensors"))
    dmarl(*base, "--init", "default", "--out", str(tmp_path / "on.safetensors"))
    from dmarl.learning import checkpoint as ck

    init = ck.load(tmp_path / "on.safetensors").train_config["init"]
    assert init.endswith("policy_3x3.safetensors"), init
    assert "init" not in ck.load(tmp_path / "new.safetensors").train_config
    proc = dmarl(
        *base, "--init", "default", "--hidden", "128", "--out", str(tmp_path / "x.safetensors"), check=False
    )
    assert proc.returncode == 1 and "--hidden 128 differs" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "x.safetensors").exists()


def test_an_out_ending_in_a_slash_is_refused_not_written_as_a_file_of_that_name(tmp_path: Path) -> None:
    # Path drops the slash: `--out recordings/` wrote a recording named recordings, and every
    # later flight's default path (recordings/<utc>_<preset>.mcap) ran into that file
    fixed = tmp_path / "rec.mcap"
    dmarl("fly", "--preset", "tiny", "--policy", "sweep", "--out", str(fixed))
    folder = str(tmp_path / "out") + "/"
    cases = [
        ["fly", "--preset", "tiny", "--policy", "sweep", "--out", folder],
        ["recover", str(fixed), "--out", folder],
        ["pretrain", "--grid", "2x3", "--episodes", "10", "--eval-episodes", "5", "--out", folder],
        ["train", "--preset", "tiny", "--updates", "1", "--out", folder],
        ["train-from-log", str(fixed), "--updates", "1", "--out", folder],
        ["serve", "--token-file", str(fixed), "--preset", "tiny", "--out", folder],
    ]
    for args in cases:
        proc = dmarl(*args, cwd=tmp_path, check=False)
        assert proc.returncode == 1 and proc.stderr.strip().splitlines() == [
            f"error: --out {folder} ends in '/', so it names a folder: give a file name in it ({folder}NAME)"
        ], (args, proc.stderr)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.mcap"]


def test_an_empty_policy_or_init_and_a_folder_as_checkpoint_are_one_line(tmp_path: Path) -> None:
    (tmp_path / "ckpt.safetensors").mkdir()
    cases = [
        (["evaluate", "--policy", "", "--episodes", "1", "--no-heatmap"], "--policy is empty"),
        (
            ["train", "--preset", "tiny", "--init", "", "--out", str(tmp_path / "t.safetensors")],
            "--init is empty",
        ),
        (["pretrain", "--init", "", "--out", str(tmp_path / "p.safetensors")], "--init is empty"),
        (["pretrain", "--hidden", "", "--out", str(tmp_path / "h.safetensors")], "bad hidden sizes ''"),
        (  # it asked torch for a 4 TB layer: a traceback
            ["pretrain", "--hidden", "1000000,1000000", "--out", str(tmp_path / "h.safetensors")],
            "bad hidden sizes '1000000,1000000': expected widths up to 4096",
        ),
        (["evaluate", "--policy", str(tmp_path / "ckpt.safetensors"), "--no-heatmap"], "is a folder"),
    ]
    for args, said in cases:
        proc = dmarl(*args, check=False)
        assert proc.returncode == 1 and said in proc.stderr and "Traceback" not in proc.stderr, (
            args,
            proc.stderr,
        )


def test_a_checkpoint_whose_grid_does_not_fit_its_network_is_refused_before_flying(tmp_path: Path) -> None:
    """A 2x3 network whose metadata was changed to say 3x3 passed every check of the grid and
    flew: `dmarl evaluate` and `dmarl fly` ended in a numpy traceback (matmul: size 18 is
    different from 12)."""
    shipped = Path(__file__).parents[1] / "dmarl" / "data" / "policy_2x3.safetensors"
    data = shipped.read_bytes()
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + n])
    header["__metadata__"].update(grid="3x3", train_config="{}")
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    forged = tmp_path / "forged.safetensors"
    forged.write_bytes(len(text).to_bytes(8, "little") + text + data[8 + n :])
    line = (
        f"error: {forged}: its network takes observations of size 12, but the 3x3 grid its metadata "
        "names gives 18 (the file was damaged or changed after dmarl wrote it): give a checkpoint "
        "that dmarl pretrain, train or train-from-log wrote"
    )
    for args in (
        ["evaluate", "--preset", "paper-boxes", "--policy", str(forged), "--episodes", "1", "--no-heatmap"],
        ["fly", "--preset", "paper-boxes", "--policy", str(forged), "--out", str(tmp_path / "f.mcap")],
        ["train", "--preset", "paper-boxes", "--init", str(forged), "--updates", "1", "--out", "t"],
    ):
        proc = dmarl(*args, cwd=tmp_path, check=False)
        assert proc.returncode == 1, (args, proc.stderr)
        assert proc.stderr.splitlines() == [line], args
    assert [p.name for p in tmp_path.iterdir()] == ["forged.safetensors"]


def test_a_policy_trained_with_another_max_visit_is_refused_by_train_and_fly(tmp_path: Path) -> None:
    """dmarl train now writes the mission's reward (its visit scale) into the checkpoint;
    a mission with another reward.max_visit refuses it in one line, before any work, and
    --policy default flies sweep there and says why."""
    from dmarl.learning.weights import parse_metadata, visit_scale

    ckpt = tmp_path / "t.safetensors"
    dmarl("train", "--preset", "tiny", "--init", "none", "--updates", "1", "--out", str(ckpt))
    assert visit_scale(parse_metadata(ckpt.read_bytes(), str(ckpt)).train_config) == 10
    toml = tmp_path / "m.toml"
    toml.write_text('preset = "tiny"\n[reward]\nmax_visit = 4\n')
    for args in (
        ["train", "--config", str(toml), "--init", str(ckpt), "--updates", "1", "--out", str(tmp_path / "u")],
        ["fly", "--config", str(toml), "--policy", str(ckpt), "--out", str(tmp_path / "f.mcap")],
    ):
        proc = dmarl(*args, check=False)
        assert proc.returncode == 1, proc.stderr
        assert proc.stderr.splitlines() == [
            f"error: {ckpt} was trained with reward.max_visit 10 but the mission's is 4: its visit counts "
            "would mean something else to it; set reward.max_visit = 10 in the mission's config, or "
            "train a policy with this one"
        ]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["m.toml", *(p.name for p in tmp_path.glob("t.*"))]
    )
    proc = dmarl("fly", "--config", str(toml), "--out", str(tmp_path / "s.mcap"))
    assert "this mission's is 4: flying 'sweep'" in proc.stderr


def test_no_fly_cells_that_wall_off_part_of_the_face_are_refused_before_take_off(tmp_path: Path) -> None:
    """Such a mission used to fly: the walled-off cells were never photographed, coverage
    never completed, and every episode ran to its step limit."""
    toml = tmp_path / "m.toml"
    toml.write_text('preset = "tiny"\n[[drones]]\nname = "a"\nno_fly = [[0, 1], [1, 1]]\n')
    proc = dmarl("fly", "--config", str(toml), "--out", str(tmp_path / "f.mcap"), check=False)
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.splitlines() == [
        "error: drones[a].no_fly walls off 2 cells from its start [1, 0]: [0, 2], [1, 2]; no move "
        "reaches them, so they are never photographed: free a path to them, or list them in no_fly too"
    ]
    assert [p.name for p in tmp_path.iterdir()] == ["m.toml"]
    toml.write_text('preset = "tiny"\n[[drones]]\nname = "a"\nno_fly = [[0, 1], [1, 1], [0, 2], [1, 2]]\n')
    dmarl("fly", "--config", str(toml), "--out", str(tmp_path / "f.mcap"))
    assert (tmp_path / "f.mcap").is_file()


def test_evaluate_says_why_default_evaluates_the_sweep(tmp_path: Path) -> None:
    toml = tmp_path / "m.toml"
    toml.write_text('preset = "tiny"\n[reward]\nmax_visit = 4\n')
    proc = dmarl("evaluate", "--config", str(toml), "--episodes", "2", "--no-heatmap", "--json")
    assert json.loads(proc.stdout)["policy"] == "sweep"
    assert proc.stderr.splitlines() == [
        "note: the trained policy shipped for a 2x3 grid was trained with reward.max_visit 10, this "
        "mission's is 4: evaluating 'sweep'"
    ]


def test_a_recording_name_without_mcap_or_an_empty_out_is_refused_before_any_work(tmp_path: Path) -> None:
    """fly --out x.txt wrote a recording that reconstruct --all and train-from-log DIR, which
    look for *.mcap, then passed over; --out '' said '. already exists'."""
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_random_s2.mcap"
    for args, line in (
        (
            ["fly", "--preset", "tiny", "--out", str(tmp_path / "x.txt")],
            f"error: recording {tmp_path / 'x.txt'} does not end in .mcap: give a .mcap file name",
        ),
        (
            ["recover", str(golden), "--out", str(tmp_path / "r")],
            f"error: recovered recording {tmp_path / 'r'} does not end in .mcap: give a .mcap file name",
        ),
        (["fly", "--preset", "tiny", "--out", ""], "error: --out is empty: give a file name"),
    ):
        proc = dmarl(*args, check=False, cwd=tmp_path)
        assert proc.returncode == 1, proc.stderr
        assert proc.stderr.splitlines() == [line]
    assert list(tmp_path.iterdir()) == []


def test_a_task_config_beside_a_recording_world_is_not_refused_for_its_drones_no_fly(tmp_path: Path) -> None:
    """With --link replay:FILE the world, drones included, comes from the recording and the
    config sets only the task: its drones' no-fly cells are never flown, so they cannot wall
    anything off (the mission config a recording was flown with was refused there)."""
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_sweep_s1.mcap"
    toml = tmp_path / "m.toml"
    toml.write_text('preset = "tiny"\n[[drones]]\nname = "a"\nno_fly = [[0, 1], [1, 1]]\n')
    link = f"replay:{golden}"
    evaluated = dmarl(
        "evaluate", "--config", str(toml), "--link", link, "--policy", "sweep", "--episodes", "1",
        "--no-heatmap", "--json", check=False,
    )  # fmt: skip
    assert evaluated.returncode == 0, evaluated.stderr
    out = tmp_path / "f.mcap"
    flown = dmarl(
        "fly", "--config", str(toml), "--link", link, "--policy", "sweep", "--out", str(out), check=False
    )
    assert flown.returncode == 0, flown.stderr
    assert out.is_file()
    logged = dmarl(
        "train-from-log", str(golden), "--config", str(toml), "--updates", "1",
        "--out", str(tmp_path / "p.safetensors"), check=False,
    )  # fmt: skip
    assert logged.returncode == 0, logged.stderr


def test_sizes_are_given_in_the_unit_people_read() -> None:
    """A huge --eval-episodes was refused as needing 'about 1536000000.0 GB'."""
    from dmarl.commands.common import human_size

    assert [human_size(n) for n in (0, 1023, 2_281_342, 1.5e12, 1.5e18, 1e30)] == [
        "0 B",
        "1023 B",
        "2.2 MB",
        "1.4 TB",
        "1.3 EB",
        "867361737988.4 EB",
    ]


def _fly_onto_a_full_disk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, synced: int) -> tuple[Path, str]:
    """`dmarl fly --preset tiny` whose disk is full after ``synced`` fsyncs: the recording
    and the one line the command ended with (fsync is put back afterwards)."""
    import errno

    from typer.testing import CliRunner

    from dmarl.cli import app
    from dmarl.errors import RecordingError

    real_fsync, calls = os.fsync, [0]

    def fsync(fd: int) -> None:
        calls[0] += 1
        if calls[0] > synced:
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    rec = tmp_path / "full.mcap"
    with monkeypatch.context() as m:
        m.setattr(os, "fsync", fsync)
        r = CliRunner().invoke(app, ["fly", "--preset", "tiny", "--seed", "1", "--out", str(rec)])
    assert r.exit_code == 1 and isinstance(r.exception, RecordingError), r.output
    return rec, str(r.exception)


def test_a_full_disk_during_a_flight_names_the_recording_and_what_saves_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A disk that filled up during `dmarl fly` said only "No space left on device; check
    the path, its permissions and free space": no file named, the open recording not
    mentioned (`dmarl recover` closes it)."""
    # the recording's header and first steps are on disk, then it is full
    rec, message = _fly_onto_a_full_disk(tmp_path, monkeypatch, 4)
    assert message.startswith(f"cannot write recording {rec}: No space left on device; every drone landed;")
    assert f"`dmarl recover {rec} --out FIXED.mcap`" in message
    assert rec.is_file()  # what was written stays


@pytest.mark.parametrize("synced", [0, 1])
def test_a_disk_full_before_the_first_step_does_not_send_the_user_to_recover(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, synced: int
) -> None:
    """A disk full at the recording's first writes said `dmarl recover REC` writes a closed
    copy, and recover then said "nothing to recover: REC holds no MissionStart event"."""
    from typer.testing import CliRunner

    from dmarl.cli import app

    rec, message = _fly_onto_a_full_disk(tmp_path, monkeypatch, synced)
    assert message.startswith(f"cannot write recording {rec}: No space left on device;"), message
    assert "recover" not in message.replace("nothing `dmarl recover` could save", ""), message
    said = f"it holds no step yet (nothing `dmarl recover` could save): free some space, remove {rec}"
    assert said in message, message
    r = CliRunner().invoke(app, ["recover", str(rec), "--out", str(tmp_path / "fixed.mcap")])
    assert r.exit_code != 0 and "nothing to recover" in str(r.exception) + r.output  # as the line said


def test_train_from_log_names_every_recording_it_refuses(tmp_path: Path) -> None:
    # a folder with several bad recordings named only the first: fixing it met the next
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_sweep_s1.mcap"
    logs = tmp_path / "logs"
    logs.mkdir()
    data = golden.read_bytes()
    (logs / "a_good.mcap").write_bytes(data)
    (logs / "b_empty.mcap").write_bytes(b"")
    (logs / "c_cut.mcap").write_bytes(data[: len(data) // 2])
    out = tmp_path / "policy.safetensors"
    proc = dmarl("train-from-log", str(logs), "--updates", "1", "--out", str(out), cwd=tmp_path, check=False)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 3 and lines[0].startswith(f"error: {logs / 'b_empty.mcap'}"), proc.stderr
    assert lines[1].startswith(f"error: {logs / 'c_cut.mcap'} is incomplete"), proc.stderr
    assert lines[2] == (
        "error: 2 of 3 recordings are not sound (each named above): leave them out (each line says "
        "whether `dmarl recover` can save it)"
    )
    one = dmarl("train-from-log", str(logs / "c_cut.mcap"), "--updates", "1", cwd=tmp_path, check=False)
    assert one.returncode == 1 and len(one.stderr.strip().splitlines()) == 1, one.stderr  # one: its own line
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["logs"]


def test_a_note_is_one_line_also_in_a_log(tmp_path: Path) -> None:
    # notes were wrapped at 80 columns when stderr was no terminal (a log, a pipe, grep)
    cfg = tmp_path / "mv.toml"
    cfg.write_text('preset = "tiny"\n[reward]\nmax_visit = 4\n')
    proc = dmarl("fly", "--config", str(cfg), "--out", str(tmp_path / "r.mcap"), cwd=tmp_path)
    notes = [line for line in proc.stderr.splitlines() if "was trained with reward.max_visit" in line]
    assert len(notes) == 1 and notes[0].endswith(": flying 'sweep'"), proc.stderr
    assert len(notes[0]) > 80  # it would have been wrapped


def test_a_step_range_that_selects_nothing_is_said_to_be_the_range_not_the_recording(tmp_path: Path) -> None:
    # `replay --verify --start 50` said the recording "holds no steps or pictures"
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_sweep_s1.mcap"
    said = (
        f"--start 50 selects no step of {golden} (its 1 episode numbers steps from 0, the start picture, "
        "to at most 5)"
    )
    proc = dmarl("replay", str(golden), "--verify", "--start", "50", check=False)
    assert proc.returncode == 1 and proc.stderr.strip().splitlines() == [
        f"error: {said}: nothing to verify; choose steps within that range"
    ], proc.stderr
    shown = dmarl("replay", str(golden), "--start", "50", "--json")
    assert f"note: {said}: only the episodes' totals are shown" in shown.stderr
    assert json.loads(shown.stdout)["episodes"]  # the totals are still there
    ok = dmarl("replay", str(golden), "--verify", "--start", "5")
    assert "note:" not in ok.stderr and "verify: OK" not in ok.stderr


def test_verify_says_which_views_it_rendered_and_which_it_read_back(tmp_path: Path) -> None:
    # the line read "N views rendered again or read back from the view store" whatever it did,
    # and with --no-render it still counted the pictures among what "reproduce"
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_sweep_s1.mcap"
    env = {**os.environ, "DMARL_CACHE_DIR": str(tmp_path / "store")}
    first = dmarl("replay", str(golden), "--verify", env=env).stdout
    again = dmarl("replay", str(golden), "--verify", env=env).stdout
    assert "12 pictures (12 views: 12 rendered and described again, 0 read back from the view store)" in first
    assert "12 pictures (12 views: 0 rendered and described again, 12 read back from the view store)" in again
    checked = json.loads(dmarl("replay", str(golden), "--verify", "--json", env=env).stdout)["verify"][
        "checked"
    ]
    assert checked["renders"] == 12 and checked["computed"] == 0
    bare = dmarl("replay", str(golden), "--verify", "--no-render", env=env).stdout
    assert "not checked: pictures: not re-rendered (--no-render)" in bare
    assert "verify: OK - 10 steps and rewards, 10 action probabilities reproduce" in bare


def test_a_step_limit_too_short_to_cover_the_grid_is_said_before_the_flight(tmp_path: Path) -> None:
    # a grid made larger without raising max_steps covered 69 % and said nothing
    from dmarl.commands.fly import too_few_steps
    from dmarl.config import PRESETS, preset

    assert all(too_few_steps(preset(name)) is None for name in PRESETS)  # the presets can cover
    cfg = tmp_path / "big.toml"
    cfg.write_text('preset = "tiny"\n[grid]\nrows = 4\ncols = 4\n')
    proc = dmarl("fly", "--config", str(cfg), "--out", str(tmp_path / "r.mcap"), "--json", cwd=tmp_path)
    notes = [line for line in proc.stderr.splitlines() if "episode.max_steps" in line]
    assert notes == [
        "note: episode.max_steps 10 is fewer than the 15 moves drone_0 needs to visit all 16 cells of "
        "its 4x4 grid: coverage stays below 100 % (raise episode.max_steps to 15 or more)"
    ], proc.stderr
    assert json.loads(proc.stdout)["status"] == "completed"


@pytest.mark.parametrize("where", ["link", "store"])
def test_a_full_disk_that_is_not_the_recordings_is_not_said_to_be(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, where: str
) -> None:
    """Any ENOSPC met during `dmarl fly` was said as "cannot write recording REC: No space
    left on device; ... the recording holds what was written before and is not closed: free
    some space, then `dmarl recover REC`", also one of a drone link or of the view store's
    folder, after which the recording was closed and complete. Only the recording's own
    file is said to be the recording's."""
    import errno

    from typer.testing import CliRunner

    from dmarl.cli import app
    from dmarl.drones.sim import SimLink
    from dmarl.errors import DmarlError, RecordingError
    from dmarl.world.store import ViewStore

    calls = [0]

    def full(*args: object, **kwargs: object) -> object:
        calls[0] += 1
        raise OSError(errno.ENOSPC, "No space left on device")

    def capture(self: SimLink, rng: object) -> object:
        if calls[0] >= 3:  # the start pictures and a first move's go through
            full()
        calls[0] += 1
        return real_capture(self, rng)  # type: ignore[arg-type]

    real_capture = SimLink.capture
    monkeypatch.setenv("DMARL_CACHE_DIR", str(tmp_path / "store"))  # a cold store: it writes
    if where == "link":
        monkeypatch.setattr(SimLink, "capture", capture)
    else:  # an OSError the store let through (it raises none for a write it cannot make)
        monkeypatch.setattr(ViewStore, "put", full)
    rec = tmp_path / "r.mcap"
    r = CliRunner().invoke(app, ["fly", "--preset", "tiny", "--seed", "1", "--out", str(rec)])
    assert r.exit_code == 1 and isinstance(r.exception, DmarlError), r.output
    assert not isinstance(r.exception, RecordingError), r.exception
    message = str(r.exception)
    assert message.startswith("No space left on device; every drone landed; "), message
    assert f"{rec} is closed and complete" in message and "nothing to recover" in message, message
    assert open_recording(rec).state == "complete"
    faults = [e for e in open_recording(rec).events() if isinstance(e, ev.Fault)]
    assert [f.message for f in faults] == ["OSError: [Errno 28] No space left on device"], faults
