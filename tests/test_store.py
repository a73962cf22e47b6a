"""The view store: entries are checksummed, damaged ones recomputed, writes atomic, the
folder bounded; a second mission of a scene renders and extracts nothing, and recordings,
goldens and verification come out byte for byte the same with the store on, warm, or off."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from dmarl.config import preset
from dmarl.errors import CacheError
from dmarl.features import cv
from dmarl.learning.policies import load_policy
from dmarl.log.mcap_io import RecordingWriter, open_recording
from dmarl.mission import Mission, recording_metadata
from dmarl.replay import golden
from dmarl.replay.replayer import replay
from dmarl.world import render
from dmarl.world.store import MAGIC, ViewStore, decode, digest, encode
from dmarl.world.viewcache import ViewCache

KEY = digest({"test": 1})


def test_entries_round_trip_and_damage_is_never_trusted() -> None:
    arrays = {"a": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.zeros((0, 32), np.uint8)}
    data = encode("view", KEY, arrays)
    assert data.startswith(MAGIC)
    back = decode(data, "view", KEY)
    assert back is not None and set(back) == {"a", "b"}
    assert np.array_equal(back["a"], arrays["a"]) and back["a"].dtype == np.float32
    assert back["b"].shape == (0, 32) and not back["a"].flags.writeable
    assert decode(data[:-1], "view", KEY) is None  # truncated
    assert decode(data[: len(data) // 2], "view", KEY) is None
    flipped = bytearray(data)
    flipped[len(MAGIC) + 40] ^= 1
    assert decode(bytes(flipped), "view", KEY) is None  # one bit anywhere
    assert decode(data, "shot", KEY) is None  # an entry renamed into another address
    assert decode(data, "view", digest({"test": 2})) is None
    assert decode(b"", "view", KEY) is None
    with pytest.raises(ValueError, match="store entries hold"):
        encode("view", KEY, {"x": np.array(["text"])})


def test_a_corrupt_entry_is_recomputed_and_replaced(tmp_path: Path) -> None:
    cfg = preset("tiny")
    store = ViewStore(tmp_path)
    first = ViewCache(cfg, store=store)
    img, pose = first.get("+x", (0, 1), 2)
    shot = first.shot("+x", (0, 1), 2)
    entries = sorted(tmp_path.rglob("*.bin"))
    assert {p.parent.name for p in entries} == {"view", "shot"}
    for p in entries:  # damage every entry: cut one, flip a byte in the other
        raw = bytearray(p.read_bytes())
        if p.parent.name == "view":
            p.write_bytes(bytes(raw[:-100]))
        else:
            raw[200] ^= 0xFF
            p.write_bytes(bytes(raw))
    again = ViewCache(cfg, store=ViewStore(tmp_path))
    img2, pose2 = again.get("+x", (0, 1), 2)
    shot2 = again.shot("+x", (0, 1), 2)
    assert again.store is not None and again.store.stats.corrupt == 2
    assert again.renders == 1 and again.extractions == 1
    assert np.array_equal(img, img2) and pose == pose2
    assert shot2.jpeg == shot.jpeg and np.array_equal(shot2.descriptors, shot.descriptors)
    third = ViewCache(cfg, store=ViewStore(tmp_path))  # the replacements are whole entries
    third.get("+x", (0, 1), 2)
    third.shot("+x", (0, 1), 2)
    assert third.renders == 0 and third.extractions == 0
    assert third.store is not None and third.store.stats.corrupt == 0


def test_a_corrupt_entry_is_deleted_by_the_read_that_finds_it(tmp_path: Path) -> None:
    """Also one nothing computes again (a view's match tables that its partners' entries
    hold): `cache info --verify` must not report it corrupt forever."""
    store = ViewStore(tmp_path)
    key = digest({"view": "a"})
    store.put("blocks", key, {"rows": np.arange(10, dtype=np.int32)})
    path = store.path("blocks", key)
    raw = bytearray(path.read_bytes())
    raw[30] ^= 0x55
    path.write_bytes(bytes(raw))
    assert store.info(verify=True).corrupt == 1
    assert store.get("blocks", key) is None and store.stats.corrupt == 1
    assert not path.exists() and store.info(verify=True).corrupt == 0


def test_a_second_cache_renders_and_extracts_nothing_and_gives_the_same_values(tmp_path: Path) -> None:
    cfg = preset("tiny")
    a = ViewCache(cfg, store=ViewStore(tmp_path))
    b = ViewCache(cfg, store=ViewStore(tmp_path))
    off = ViewCache(cfg, store=None)
    for face, cell, variant in (("+x", (1, 2), 0), ("+y", (0, 0), 3)):
        sa = a.shot(face, cell, variant)
        sb, so = b.shot(face, cell, variant), off.shot(face, cell, variant)
        img_b, _ = b.get(face, cell, variant)
        img_o, _ = off.get(face, cell, variant)
        assert np.array_equal(img_b, img_o)
        kps, desc = cv.extract_orb(img_o, cfg.episode.n_features)
        assert sa.key == sb.key == so.key
        for s in (sa, sb, so):
            assert np.array_equal(s.keypoints, kps) and np.array_equal(s.descriptors, desc)
            assert s.jpeg == cv.encode_jpeg(img_o, cfg.camera.jpeg_quality) and s.pose == so.pose
    assert b.renders == 0 and b.extractions == 0 and off.renders == 2
    assert b._scene is None  # answered from the store: the scene was never even built


def test_keys_follow_exactly_the_inputs(tmp_path: Path) -> None:
    cfg = preset("tiny")
    base = ViewCache(cfg, store=ViewStore(tmp_path))
    k = base.shot("+x", (0, 0), 1).key

    def key_of(c: object) -> str:
        return ViewCache(c, store=ViewStore(tmp_path))._shot_digest(("+x", 0, 0, 1))  # type: ignore[arg-type]

    assert key_of(cfg.replace(seed=cfg.seed + 7)) != k  # the scene seed follows the mission seed
    pinned = cfg.replace(scene=cfg.scene.__class__(**{**cfg.scene.__dict__, "seed": cfg.seed}))
    assert key_of(pinned) == k  # ... and an explicit scene.seed with the same value is the same scene
    assert key_of(pinned.replace(seed=cfg.seed + 7)) == k  # a new mission seed, the same scene
    assert key_of(cfg.replace(episode=cfg.episode.__class__(max_steps=3, n_features=100))) != k
    assert key_of(cfg.replace(episode=cfg.episode.__class__(max_steps=3))) == key_of(
        cfg.replace(episode=cfg.episode.__class__(max_steps=4))
    )
    other_q = cfg.replace(camera=cfg.camera.__class__(**{**cfg.camera.__dict__, "jpeg_quality": 50}))
    assert key_of(other_q) != k
    assert ViewCache(other_q, store=None)._view_digest(("+x", 0, 0, 1)) == base._view_digest(("+x", 0, 0, 1))


def test_a_scene_or_renderer_not_built_from_the_config_turns_the_store_off(tmp_path: Path) -> None:
    from dmarl.world.scene import build_scene

    cfg = preset("tiny")
    other = build_scene(cfg.replace(seed=99))
    assert ViewCache(cfg, other, store=ViewStore(tmp_path)).store is None
    fine = build_scene(cfg)
    assert ViewCache(cfg, fine, store=ViewStore(tmp_path)).store is not None
    big = render.Renderer(fine, cfg.camera, supersample=2)
    cache = ViewCache(cfg, fine, big, store=ViewStore(tmp_path))
    assert cache.store is not None and cache._view_digest(("+x", 0, 0, 0)) != ViewCache(
        cfg, fine, store=None
    )._view_digest(("+x", 0, 0, 0))


def test_the_store_stays_within_its_bound_oldest_first(tmp_path: Path) -> None:
    store = ViewStore(tmp_path, max_bytes=10_000)
    keys = [digest({"n": i}) for i in range(12)]
    for i, k in enumerate(keys):
        store.put("view", k, {"x": np.full(1000, i, np.uint8)})
        p = store.path("view", k)
        os.utime(p, (time.time() - 1000 + i, time.time() - 1000 + i))
    store.evict()
    kept = [k for k in keys if store.path("view", k).exists()]
    assert kept == keys[-len(kept) :] and 0 < len(kept) < len(keys)
    assert sum(store.path("view", k).stat().st_size for k in kept) <= 8_000
    info = store.info(verify=True)
    assert info.entries == {"view": len(kept)} and info.corrupt == 0
    assert store.clear() == len(kept) and store.info().entries == {}


def test_a_store_in_a_folder_of_other_files_never_counts_or_deletes_them(tmp_path: Path) -> None:
    """DMARL_CACHE_DIR pointed at a home folder: its venv, videos and notes are not the
    store's, even where their folder names look like its (a v-folder, a kind folder)."""
    foreign = [
        tmp_path / "venv" / "bin" / "python",
        tmp_path / "videos" / "trip" / "clip.mp4",
        tmp_path / "v2" / "notes" / "todo.txt",
        tmp_path / "v2" / "view" / "holiday.bin",
        tmp_path / "v2" / "view" / ("ab" * 32 + ".bin.bak"),
        tmp_path / "v2" / "my-photos" / ("cd" * 32 + ".bin"),
        tmp_path / "v2x" / "view" / ("ef" * 32 + ".bin"),
    ]
    for f in foreign:
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_bytes(b"x" * 4000)
        os.utime(f, (time.time() - 10**8, time.time() - 10**8))  # the oldest files, and over the bound
    store = ViewStore(tmp_path, max_bytes=3000)
    store.put("view", digest({"n": 1}), {"x": np.zeros(100, np.uint8)})
    store.evict()
    assert store.info().entries == {"view": 1}
    assert store.clear() == 1
    assert all(f.exists() and f.stat().st_size == 4000 for f in foreign)


def test_looking_at_a_store_that_does_not_exist_makes_no_folder(tmp_path: Path) -> None:
    missing = tmp_path / "typo" / "deeper"
    store = ViewStore(missing, create=False)  # as `dmarl cache info` and `clear` open it
    assert store.info(verify=True).entries == {} and store.clear() == 0
    assert not (tmp_path / "typo").exists()
    empty = tmp_path / "empty"  # an existing folder gains nothing either (it gained v2/)
    empty.mkdir()
    store = ViewStore(empty, create=False)
    assert store.info(verify=True).entries == {} and store.clear() == 0
    assert list(empty.iterdir()) == []


def test_looking_at_a_store_that_could_not_be_made_says_it_is_unusable(tmp_path: Path) -> None:
    (tmp_path / "a_file").write_text("not a folder")
    with pytest.raises(CacheError, match=r"a_file is a file, not a folder\): set DMARL_CACHE_DIR"):
        ViewStore(tmp_path / "a_file" / "store", create=False)  # `cache info` called it "on"
    with pytest.raises(CacheError, match="Not a directory"):
        ViewStore(tmp_path / "a_file" / "store")  # as a mission finds it


def test_stale_temporary_files_go_and_concurrent_writers_leave_whole_entries(tmp_path: Path) -> None:
    store = ViewStore(tmp_path)
    stale = tmp_path / "v1" / "view" / ".tmp-dead"
    stale.parent.mkdir(parents=True, exist_ok=True)
    stale.write_bytes(b"half an entry")
    os.utime(stale, (time.time() - 7200, time.time() - 7200))
    store.evict()
    assert not stale.exists()
    code = (
        "import sys, numpy as np; from pathlib import Path; from dmarl.world.store import ViewStore, digest\n"
        "s = ViewStore(Path(sys.argv[1]))\n"
        "for r in range(30):\n"
        "    for i in range(8):\n"
        "        k = digest({'n': i}); s.put('view', k, {'x': np.full(20000 + i, i, np.uint8)})\n"
        "        got = s.get('view', k); assert got is not None and got['x'].size == 20000 + i\n"
        "assert s.stats.corrupt == 0\n"
    )
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path)]) for _ in range(2)]
    assert [p.wait(timeout=120) for p in procs] == [0, 0]
    assert store.info(verify=True).corrupt == 0
    assert store.info().entries.get("view") == 8  # the writers' entries are where the store reads them
    assert not list(tmp_path.rglob(".tmp-*"))  # no writer left a temporary file, in any format's folder


def test_clear_leaves_the_writes_in_flight_of_other_processes_alone(tmp_path: Path) -> None:
    """`dmarl cache clear` during a `dmarl fly` deleted the flight's temporary file between
    its write and its rename, and the flight stopped: "view store folder ... is unusable"."""
    store = ViewStore(tmp_path)
    folder = tmp_path / "v1" / "view"
    folder.mkdir(parents=True, exist_ok=True)
    young, stale = folder / ".tmp-writing", folder / ".tmp-dead"
    young.write_bytes(b"an entry being written")
    stale.write_bytes(b"half an entry")
    os.utime(stale, (time.time() - 7200, time.time() - 7200))
    store.put("view", KEY, {"x": np.zeros(10, np.uint8)})
    assert store.clear() == 1
    assert young.exists() and not stale.exists() and not store.path("view", KEY).exists()
    young.unlink()
    code = (
        "import sys, numpy as np; from pathlib import Path; from dmarl.world.store import ViewStore, digest\n"
        "s = ViewStore(Path(sys.argv[1]))\n"
        "for r in range(400):\n"
        "    s.put('view', digest({'n': r}), {'x': np.full(200000, r % 256, np.uint8)})\n"
    )
    writer = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)])
    while writer.poll() is None:
        store.clear()
    assert writer.returncode == 0


def test_bad_settings_and_unusable_folders_say_what_to_do(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(CacheError, match=r"unusable.*DMARL_CACHE=off"):
        ViewStore(blocker / "store")
    monkeypatch.setenv("DMARL_CACHE", "perhaps")
    with pytest.raises(CacheError, match="expected on or off"):
        ViewStore.from_env()
    monkeypatch.setenv("DMARL_CACHE", "off")
    assert ViewStore.from_env() is None and ViewCache(preset("tiny")).store is None
    monkeypatch.setenv("DMARL_CACHE", "on")
    monkeypatch.setenv("DMARL_CACHE_MAX_MB", "lots")
    with pytest.raises(CacheError, match="DMARL_CACHE_MAX_MB"):
        ViewStore.from_env()


def _fly(path: Path, name: str, seed: int, episodes: int) -> None:
    cfg = preset("tiny").replace(seed=seed)
    policy = load_policy(name, cfg, seed=seed)
    attachments = [] if policy.checkpoint is None else [("policy.safetensors", "x", policy.checkpoint)]
    meta = {**recording_metadata(cfg, policy), "created_utc": CREATED}  # the one volatile value, pinned
    with RecordingWriter(path, meta, attachments, fsync=False) as w:
        Mission(cfg, policy, sink=w).run(episodes)


CREATED = "2026-01-01T00:00:00Z"


def _bytes(path: Path) -> bytes:
    """The file's bytes (its creation time is pinned, so the data section's CRC is too)."""
    return path.read_bytes()


def test_recordings_goldens_and_verification_are_the_same_with_the_store_cold_warm_and_off(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("DMARL_CACHE_DIR", str(tmp_path / "store"))
    for spec in golden.GOLDENS:
        paths = {}
        for run in ("cold", "warm", "off"):
            if run == "off":
                monkeypatch.setenv("DMARL_CACHE", "off")
            if run == "warm":  # nothing may be rendered or extracted on a second flight
                monkeypatch.setattr(render.Renderer, "render", _forbidden)
                monkeypatch.setattr(cv, "extract_orb", _forbidden)
            paths[run] = tmp_path / f"{spec.name}_{run}.mcap"
            _fly(paths[run], spec.policy, spec.seed, spec.episodes)
            if run == "warm":
                result = replay(open_recording(paths[run]), verify=True)
                assert result.verify is not None and result.verify.ok, result.verify.first
                assert result.verify.checked["renders"] > 0
                monkeypatch.undo()
                monkeypatch.setenv("DMARL_CACHE_DIR", str(tmp_path / "store"))
            monkeypatch.delenv("DMARL_CACHE", raising=False)
        assert _bytes(paths["cold"]) == _bytes(paths["warm"]) == _bytes(paths["off"]), spec.name
        want = golden.load_dump(Path(__file__).parent.parent / "recordings" / "golden" / f"{spec.name}.json")
        got = golden.dump(open_recording(paths["warm"]))
        diff = golden.first_difference(
            golden.without_versions(want["events"]),
            golden.without_versions(got["events"]),
            golden.FLOWN_AGAIN_TOLERANCE,
        )
        assert diff is None and len(want["events"]) == len(got["events"]), (spec.name, diff)


def test_a_verification_keeps_the_views_match_tables_for_the_next(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A recording verified where nothing flew its scene before (a colleague's, a golden,
    or after an upgrade): a verification stores the views and their match tables, and the
    next one reads them back instead of comparing descriptors again. A store that cannot
    take the tables (a full disk) does not change the verification's answer."""
    from dmarl.features import views
    from dmarl.features.novelty import DescriptorDatabase
    from dmarl.world import viewcache

    rec = tmp_path / "r.mcap"
    monkeypatch.setenv("DMARL_CACHE", "off")
    _fly(rec, "sweep", 0, 1)
    monkeypatch.delenv("DMARL_CACHE")
    monkeypatch.setenv("DMARL_CACHE_DIR", str(tmp_path / "store"))
    store = ViewStore.from_env()
    assert store is not None

    def disk_full(*args: object, **kwargs: object) -> None:
        raise CacheError("cannot write the view store: no space left on device")

    with monkeypatch.context() as m:
        m.setattr(viewcache._StoreBlocks, "save_blocks", disk_full)
        full = replay(open_recording(rec), verify=True)
    assert full.verify is not None and full.verify.ok, full.verify.first
    assert set(store.info().entries) == {"view", "shot"}
    first = replay(open_recording(rec), verify=True)
    assert first.verify is not None and first.verify.ok, first.verify.first
    assert set(store.info().entries) == {"view", "shot", "blocks"}
    monkeypatch.setattr(views, "hamming_pairs", _forbidden)
    monkeypatch.setattr(render.Renderer, "render", _forbidden)
    monkeypatch.setattr(DescriptorDatabase, "_scan_rows", _forbidden)  # the tables, not a scan, answer
    second = replay(open_recording(rec), verify=True)
    assert second.verify is not None and second.verify.ok
    reports = [r.verify.to_dict() for r in (full, first, second)]
    # what was verified is the same; how many views had to be computed again is not
    assert [r["checked"].pop("computed") for r in reports] == [12, 0, 0]
    assert reports[0] == reports[1] == reports[2]


def _forbidden(*args: object, **kwargs: object) -> None:
    raise AssertionError("rendered or extracted although the view store holds the view")


def _dmarl(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "dmarl", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **env},
        timeout=300,
    )


def test_cache_commands_and_bad_settings_from_the_command_line(tmp_path: Path) -> None:
    store = tmp_path / "store"
    env = {"DMARL_CACHE_DIR": str(store)}
    fly = _dmarl(
        env, "fly", "--preset", "tiny", "--policy", "sweep", "--out", str(tmp_path / "a.mcap"), "--json"
    )
    assert fly.returncode == 0, fly.stderr
    checked = _dmarl(env, "cache", "info", "--verify", "--json")
    info = json.loads(checked.stdout)
    assert checked.returncode == 0 and info["corrupt"] == 0, checked.stderr
    assert info["root"] == str(store) and info["enabled"]
    assert set(info["entries"]) == {"view", "shot", "blocks"} and info["total_bytes"] > 0
    # a damaged entry: --verify says so and exits 1 (it exited 0, as for a sound store)
    entry = sorted(store.rglob("*.bin"))[0]
    data = bytearray(entry.read_bytes())
    data[len(data) // 2] ^= 0xFF
    entry.write_bytes(bytes(data))
    damaged = _dmarl(env, "cache", "info", "--verify", "--json")
    assert damaged.returncode == 1 and json.loads(damaged.stdout)["corrupt"] == 1, damaged.stderr
    text = _dmarl(env, "cache", "info", "--verify")
    assert text.returncode == 1 and "checksums: 1 corrupt (never used" in text.stdout, text.stdout
    assert "Traceback" not in text.stderr
    assert _dmarl(env, "cache", "info").returncode == 0  # no --verify, no verdict
    cleared = _dmarl(env, "cache", "clear")
    assert cleared.returncode == 0 and f"removed {info['total_entries']} entries" in cleared.stdout
    assert json.loads(_dmarl(env, "cache", "info", "--json").stdout)["total_entries"] == 0
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    for bad, says in (
        ({"DMARL_CACHE_DIR": str(blocker / "store")}, "unusable"),
        ({"DMARL_CACHE": "sometimes"}, "expected on or off"),
        ({"DMARL_CACHE_MAX_MB": "-3"}, "DMARL_CACHE_MAX_MB"),
    ):
        r = _dmarl({**env, **bad}, "fly", "--preset", "tiny", "--out", str(tmp_path / "b.mcap"))
        lines = [line for line in r.stderr.splitlines() if line.strip()]
        assert r.returncode == 1 and len(lines) == 1 and lines[0].startswith("error: "), r.stderr
        assert says in lines[0]


def test_training_and_evaluation_of_a_stored_scene_render_and_extract_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from dmarl.learning import rollouts
    from dmarl.learning.evaluate import evaluate
    from dmarl.learning.reinforce import ReinforceConfig
    from dmarl.learning.simtrain import SimTrainConfig, train_in_sim

    monkeypatch.setenv("DMARL_CACHE_DIR", str(tmp_path / "store"))
    cfg = preset("tiny")
    tc = SimTrainConfig(updates=1, reinforce=ReinforceConfig(batch_episodes=4), seed=2)

    def both() -> tuple[list[float], dict[str, object]]:
        rollouts._ENVS.clear()  # a new process: nothing in memory
        curves = train_in_sim(cfg, tc).curves.return_mean
        rollouts._ENVS.clear()
        return list(curves), evaluate(cfg, "sweep", None, 3, seed=5).to_dict()

    first = both()
    monkeypatch.setattr(render.Renderer, "render", _forbidden)
    monkeypatch.setattr(cv, "extract_orb", _forbidden)
    assert both() == first
    rollouts._ENVS.clear()


def test_library_versions_in_the_fingerprint_are_the_ones_importlib_reads(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The fingerprint reads versions from dist-info folders itself (importing
    importlib.metadata would cost every command 15 ms): the same answers as importlib, first
    place on sys.path first, each folder in listdir order, and importlib's own answer
    wherever it would read something the fast path does not (a zip, an egg-info)."""
    import zipfile
    from importlib import metadata

    from dmarl.world import store

    def same(name: str) -> str:
        want = metadata.version(name)
        assert store._version((name,)) == want, name
        return want

    for names in (*store._DISTRIBUTIONS, ("faiss-cpu",), ("typing_extensions",)):
        assert isinstance(store._dist_info_version(names[0]), str), names
        same(names[0])
    assert store._version(("no-such-distribution-here",)) == "absent"
    assert store._dist_info_version("no-such-distribution-here") is store._NOT_INSTALLED

    def shadow(where: Path, folder: str, version: str, file: str = "METADATA") -> None:
        (where / folder).mkdir(parents=True)
        (where / folder / file).write_text(f"Metadata-Version: 2.1\nName: x\nversion: {version}\n\nbody\n")

    # a dist-info folder earlier on sys.path wins (any case of the suffix and of the name)
    first = tmp_path / "first"
    shadow(first, "Scikit_Image-0.1.DIST-INFO", "0.1rc2")
    monkeypatch.syspath_prepend(str(first))
    assert same("scikit-image") == "0.1rc2"
    # an egg-info earlier still: importlib reads it, so the fingerprint asks importlib
    egg = tmp_path / "egg"
    shadow(egg, "scikit_image-0.0.5-py3.11.egg-info", "0.0.5", "PKG-INFO")
    monkeypatch.syspath_prepend(str(egg))
    assert store._dist_info_version("scikit-image") is None
    assert same("scikit-image") == "0.0.5"
    # a zip on sys.path: importlib reads inside it
    archive = tmp_path / "lib.zip"
    with zipfile.ZipFile(archive, "w") as z:
        z.writestr("scikit_image-0.0.1.dist-info/METADATA", "Name: scikit-image\nVersion: 0.0.1\n")
    monkeypatch.syspath_prepend(str(archive))
    assert store._dist_info_version("scikit-image") is None
    assert same("scikit-image") == "0.0.1"
    # two dist-info folders of one name in one place: the first in listdir order, as importlib
    both = tmp_path / "both"
    shadow(both, "faiss_cpu-1.9.dist-info", "1.9")
    shadow(both, "faiss_cpu-1.10.dist-info", "1.10")
    monkeypatch.syspath_prepend(str(both))
    assert same("faiss-cpu") in ("1.9", "1.10")


def test_the_fingerprint_keeps_machine_classes_apart(monkeypatch: pytest.MonkeyPatch) -> None:
    """A store folder shared between an AVX2 machine and one whose OpenCV runs other
    kernels (no AVX2, or some switched off) must not hand one's ORB descriptors to the
    other: the machine class is part of every key."""
    from dmarl.world import store

    monkeypatch.delenv("OPENCV_CPU_DISABLE", raising=False)
    usual = store.machine_class()
    assert usual.split()[0] == os.uname().machine.lower()
    monkeypatch.setenv("OPENCV_CPU_DISABLE", "AVX2")
    assert store.machine_class() == usual + " opencv-without:AVX2"
    monkeypatch.setattr(store, "_FINGERPRINT", [])
    without = store.code_fingerprint()
    monkeypatch.delenv("OPENCV_CPU_DISABLE")
    monkeypatch.setattr(store, "_FINGERPRINT", [])
    assert store.code_fingerprint() != without


def test_folders_not_ours_to_list_or_delete_are_passed_over(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A shared store folder may hold another user's kinds and entries: eviction, info and
    clear leave them alone instead of failing (a rebuild or a flight must not end on them)."""
    import os as _os

    store = ViewStore(tmp_path, max_bytes=10_000)
    for i in range(3):
        store.put("view", f"{i:064x}", {"a": np.zeros(1000, np.uint8)})
    theirs = store.base / "shot"
    theirs.mkdir()
    real_scandir, real_unlink = _os.scandir, Path.unlink

    def scandir(path: object) -> object:
        if Path(str(path)) == theirs:
            raise PermissionError(13, "Permission denied", str(path))
        return real_scandir(path)  # type: ignore[arg-type]

    def unlink(self: Path, missing_ok: bool = False) -> None:
        if self.name.startswith(f"{0:064x}"):
            raise PermissionError(13, "Permission denied", str(self))
        real_unlink(self, missing_ok=missing_ok)

    monkeypatch.setattr(_os, "scandir", scandir)
    monkeypatch.setattr(Path, "unlink", unlink)
    assert store.info().entries == {"view": 3}
    for i in range(3, 12):  # past the bound: evicts what it may
        store.put("view", f"{i:064x}", {"a": np.zeros(1000, np.uint8)})
    assert store.get("view", f"{0:064x}") is not None  # not ours to delete: still there
    before = store.info().entries["view"]
    assert store.stats.evicted > 0 and before < 12
    assert store.clear() == before - 1
    assert store.info().entries == {"view": 1}


def test_dmarl_fly_writes_the_same_bytes_with_the_store_off_cold_and_warm(tmp_path: Path) -> None:
    """From the command line, as a user checks it: SOURCE_DATE_EPOCH pins the one field that
    would differ (the creation time)."""
    env = {**os.environ, "SOURCE_DATE_EPOCH": "1700000000", "DMARL_CACHE_DIR": str(tmp_path / "store")}
    runs = {"off": {"DMARL_CACHE": "off"}, "cold": {}, "warm": {}}
    for name, extra in runs.items():
        subprocess.run(
            [
                sys.executable,
                "-m",
                "dmarl",
                "fly",
                "--preset",
                "tiny",
                "--seed",
                "3",
                "--out",
                str(tmp_path / f"{name}.mcap"),
            ],
            env={**env, **extra},
            check=True,
            capture_output=True,
            timeout=300,
        )
    data = {name: (tmp_path / f"{name}.mcap").read_bytes() for name in runs}
    assert data["off"] == data["cold"] == data["warm"]
    assert open_recording(tmp_path / "off.mcap").metadata["created_utc"] == "2023-11-14T22:13:20Z"
    bad = subprocess.run(
        [sys.executable, "-m", "dmarl", "fly", "--preset", "tiny", "--out", str(tmp_path / "bad.mcap")],
        env={**env, "SOURCE_DATE_EPOCH": "yesterday"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 1 and bad.stderr.startswith("error: bad SOURCE_DATE_EPOCH='yesterday'")
    assert not (tmp_path / "bad.mcap").exists()


def test_a_store_write_on_a_full_disk_keeps_nothing_and_raises_nothing(
    tmp_path: Path, full_disk_under: Callable[[Path], None]
) -> None:
    """A write the store's folder could not take (ENOSPC) raised CacheError "view store
    folder ... is unusable" from inside whatever computed the entry. The entry is not kept
    (nothing half-written is left), the store says why once and writes nothing more."""
    store = ViewStore(tmp_path)
    assert store.put("view", KEY, {"x": np.zeros(10, np.uint8)}) and store.write_failure is None
    full_disk_under(tmp_path)
    other = digest({"test": 2})
    assert not store.put("shot", other, {"x": np.ones(100_000, np.uint8)})
    why = store.write_failure
    assert why is not None and why.startswith(f"view store folder {tmp_path} cannot take entries (writing ")
    assert f"{other}.bin: No space left on device)" in why, why
    assert not store.put("shot", digest({"test": 3}), {"x": np.ones(10, np.uint8)})  # not tried again
    assert store.stats.unwritable == 2 and store.stats.writes == 1
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == [f"{KEY}.bin"]
    assert store.get("shot", other) is None and store.get("view", KEY) is not None  # reads go on
    with pytest.raises(ValueError, match="bad store address"):
        store.put("view", "not a digest", {"x": np.zeros(1, np.uint8)})


def test_a_full_disk_under_the_store_costs_its_entries_never_a_flight(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, full_disk_under: Callable[[Path], None]
) -> None:
    """`dmarl fly` with the view store's disk full stopped at the first picture: "view store
    folder ... is unusable (writing ....bin: No space left on device) ...; every drone landed;
    ... (0 episode(s), 0 steps, 0 pictures)" (and verification, training and evaluation
    the same way). The store only saves time: the flight and its recording are byte for
    byte those of DMARL_CACHE=off, with one note saying why nothing was kept, and so are
    a verification, a training run and an evaluation."""
    from typer.testing import CliRunner

    from dmarl.cli import app
    from dmarl.learning import rollouts
    from dmarl.learning.evaluate import evaluate
    from dmarl.learning.reinforce import ReinforceConfig
    from dmarl.learning.simtrain import SimTrainConfig, train_in_sim

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    fly = ["fly", "--preset", "tiny", "--policy", "random", "--seed", "4", "--json", "--out"]
    tc = SimTrainConfig(updates=1, reinforce=ReinforceConfig(batch_episodes=2), seed=2)

    def run(out: Path) -> tuple[dict[str, object], str, list[object]]:
        r = CliRunner().invoke(app, [*fly, str(out)])
        assert r.exit_code == 0, (r.output, r.exception)
        summary = json.loads(r.stdout)
        summary.pop("wall_s"), summary.pop("recording")
        rollouts._ENVS.clear()  # a new process: nothing in memory
        trained = list(train_in_sim(preset("tiny"), tc).curves.return_mean)
        rollouts._ENVS.clear()
        return summary, r.stderr, [trained, evaluate(preset("tiny"), "sweep", None, 2, seed=5).to_dict()]

    monkeypatch.setenv("DMARL_CACHE", "off")
    off = run(tmp_path / "off.mcap")
    monkeypatch.delenv("DMARL_CACHE")
    store = tmp_path / "store"
    monkeypatch.setenv("DMARL_CACHE_DIR", str(store))
    full_disk_under(store)
    full = run(tmp_path / "full.mcap")
    rollouts._ENVS.clear()
    assert (tmp_path / "full.mcap").read_bytes() == (tmp_path / "off.mcap").read_bytes()
    assert (full[0], full[2]) == (off[0], off[2])
    notes = full[1].splitlines()
    assert len(notes) == 1 and notes[0].startswith(f"note: view store folder {store} cannot take entries")
    assert "No space left on device" in notes[0] and not off[1], (notes, off[1])
    verified = replay(open_recording(tmp_path / "full.mcap"), verify=True)
    assert verified.verify is not None and verified.verify.ok, verified.verify.first
    assert [p for p in store.rglob("*") if p.is_file()] == []  # no entry, no temporary file


def test_an_entry_that_cannot_be_read_or_replaced_is_recomputed_and_the_flight_goes_on(
    tmp_path: Path,
) -> None:
    """A folder in an entry's place (or another user's unreadable file in a shared store)
    stopped a flight partway: "cannot read view store entry". The store only saves time: such
    an entry is computed as if absent, and left as it is."""
    cfg = preset("tiny")
    ViewCache(cfg, store=ViewStore(tmp_path)).shot("+x", (0, 1), 2)
    (entry,) = [p for p in tmp_path.rglob("*.bin") if p.parent.name == "shot"]
    want = decode(entry.read_bytes(), "shot", entry.stem)
    entry.unlink()
    entry.mkdir()
    again = ViewCache(cfg, store=ViewStore(tmp_path))
    shot = again.shot("+x", (0, 1), 2)
    assert again.extractions == 1 and again.store is not None
    assert again.store.stats.corrupt == 1 and again.store.stats.unwritable == 1
    assert want is not None and np.array_equal(shot.descriptors, want["descriptors"])
    assert entry.is_dir() and not [p for p in entry.parent.iterdir() if p.name.startswith(".tmp-")]
    env = {**os.environ, "DMARL_CACHE_DIR": str(tmp_path)}
    out = tmp_path / "f.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "dmarl", "fly", "--preset", "tiny", "--out", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    doctor = subprocess.run(
        [sys.executable, "-m", "dmarl", "doctor", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert doctor.returncode == 0, doctor.stdout
