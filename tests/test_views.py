"""The novelty check of known views (match tables) against the plain brute-force definition:
a descriptor is new when its Hamming distance to every descriptor stored before the picture
exceeds the threshold, and every new one is stored. Real ORB descriptors of the simulator and
adversarial sets (exactly-at-threshold bit flips, duplicates, empty pictures), mixed with
pictures of no known view, through stored and reloaded tables."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest

from dmarl.config import preset
from dmarl.features.novelty import DescriptorDatabase, hamming_pairs
from dmarl.features.views import Block, ViewIndex
from dmarl.world.store import ViewStore, digest
from dmarl.world.viewcache import ViewCache

U8 = np.ndarray


def distances(q: U8, db: U8) -> np.ndarray:
    """Full Hamming distance matrix, the plainest way."""
    bits = np.unpackbits(q[:, None, :] ^ db[None, :, :], axis=2)
    return bits.sum(axis=2)


class Reference:
    """The definition, literally: a list of stored descriptors and a full comparison."""

    def __init__(self, threshold: int) -> None:
        self.t = threshold
        self.stored = np.zeros((0, 32), np.uint8)

    def check_and_add(self, q: U8) -> np.ndarray:
        if len(self.stored) == 0 or len(q) == 0:
            new = np.ones(len(q), bool)
        else:
            new = distances(q, self.stored).min(axis=1) > self.t
        self.stored = np.concatenate([self.stored, q[new]])
        return new


def flip(d: U8, bits: int, rng: np.random.Generator) -> U8:
    """Each row with exactly ``bits`` distinct bits flipped."""
    out = d.copy()
    for row in out:
        for b in rng.choice(256, size=bits, replace=False):
            row[b // 8] ^= np.uint8(1 << (b % 8))
    return out


def adversarial_views(threshold: int, rng: np.random.Generator) -> list[U8]:
    """Views built to sit on the threshold: each shares rows with earlier views at distance
    T - 1, T, T + 1, repeats rows exactly, and holds duplicates within itself."""
    base = rng.integers(0, 256, (40, 32), dtype=np.uint8)
    views = [base]
    for k in range(7):
        full = [v for v in views if len(v)]
        src = full[int(rng.integers(len(full)))]
        pick = src[rng.integers(0, len(src), 24)]
        parts = [
            flip(pick[:6], threshold - 1, rng),
            flip(pick[6:12], threshold, rng),
            flip(pick[12:18], threshold + 1, rng),
            pick[18:21].copy(),  # exact repeats of stored rows
            rng.integers(0, 256, (6, 32), dtype=np.uint8),
        ]
        v = np.concatenate(parts)
        v = np.concatenate([v, v[:3]])  # duplicates inside one picture
        views.append(v[rng.permutation(len(v))])
        if k == 3:
            views.append(np.zeros((0, 32), np.uint8))  # a featureless picture
    return views


def run(
    views: list[U8], order: list[int | None], threshold: int, foreign: Mapping[int, U8], index: ViewIndex
) -> None:
    """Fly ``order`` (view numbers; None = the next picture of no known view) through a
    database with the index and through the reference; every mask must agree."""
    db = DescriptorDatabase(threshold, views=index)
    ref = Reference(threshold)
    ids = [index.register(digest({"view": i, "t": threshold}), v) for i, v in enumerate(views)]
    k = 0
    for v in order:
        if v is None:
            q, vid = foreign[k % len(foreign)], None
            k += 1
        else:
            q, vid = views[v], ids[v]
        assert np.array_equal(db.is_new(q, vid), db.is_new(q))  # tables == scan, before storing
        got = db.check_and_add(q, vid)
        want = ref.check_and_add(q)
        assert np.array_equal(got, want), (v, np.flatnonzero(got != want))
        assert len(db) == len(ref.stored)
        assert np.array_equal(
            np.sort(db.descriptors().view("V32").ravel()), np.sort(ref.stored.view("V32").ravel())
        )


@pytest.mark.parametrize("threshold", [0, 1, 40, 64, 255])
def test_adversarial_views_match_the_definition(threshold: int) -> None:
    rng = np.random.default_rng(threshold)
    t_eff = min(threshold, 250)
    views = adversarial_views(max(t_eff, 2), rng)
    t2 = max(t_eff, 2)
    # pictures of no known view that sit on the threshold of known views' descriptors
    foreign = {
        i: np.concatenate([flip(views[1 + i][:8], t2 - (i % 2), rng), views[2 + i][:3]]) for i in range(3)
    }
    order: list[int | None] = [int(rng.integers(len(views))) for _ in range(40)]
    for at in (5, 17, 30):  # pictures of no known view in between
        order.insert(at, None)
    run(views, order, threshold, foreign, ViewIndex(threshold))


def test_real_descriptors_of_the_simulator_match_the_definition() -> None:
    cfg = preset("tiny")
    cache = ViewCache(cfg, store=None)
    shots = [
        cache.shot(f, (r, c), v) for f in ("+x", "+y") for r in range(2) for c in range(3) for v in (0, 1)
    ]
    views = [s.descriptors for s in shots]
    rng = np.random.default_rng(4)
    for t in (cfg.reward.hamming_threshold, 64):
        order: list[int | None] = [int(rng.integers(len(views))) for _ in range(60)]
        order.insert(20, None)
        run(views, order, t, {0: flip(views[3][:50], t, rng)}, ViewIndex(t))


def test_runs_of_known_pictures_then_a_scan_see_every_stored_descriptor() -> None:
    """Known-view insertions reach the stored buffer only when something reads it: after a
    run of them, a picture of no known view, ``descriptors()`` and a copy all see them."""
    rng = np.random.default_rng(5)
    views = adversarial_views(40, rng)
    index = ViewIndex(40)
    ids = [index.register(digest({"view": i, "run": 1}), v) for i, v in enumerate(views)]
    db, ref = DescriptorDatabase(40, views=index), Reference(40)
    for i in (0, 2, 1, 3):
        assert np.array_equal(db.check_and_add(views[i], ids[i]), ref.check_and_add(views[i]))
    assert len(db) == len(ref.stored)
    twin = db.copy()
    stranger = np.concatenate([views[4][:5], rng.integers(0, 256, (5, 32), dtype=np.uint8)])
    want = ref.check_and_add(stranger)
    assert np.array_equal(db.check_and_add(stranger), want)
    assert np.array_equal(twin.check_and_add(stranger), want)
    for i in (5, 0):
        assert np.array_equal(db.check_and_add(views[i], ids[i]), ref.check_and_add(views[i]))
    got = np.sort(db.descriptors().view("V32").ravel())
    assert np.array_equal(got, np.sort(ref.stored.view("V32").ravel()))


def test_is_new_asks_without_storing_and_copies_are_independent() -> None:
    rng = np.random.default_rng(0)
    views = adversarial_views(40, rng)
    index = ViewIndex(40)
    ids = [index.register(str(i), v) for i, v in enumerate(views)]
    db = DescriptorDatabase(40, views=index)
    db.check_and_add(views[0], ids[0])
    before = len(db)
    mask = db.is_new(views[1], ids[1])
    assert len(db) == before
    snap = db.copy()
    assert np.array_equal(db.check_and_add(views[1], ids[1]), mask)
    assert np.array_equal(snap.is_new(views[1], ids[1]), mask) and len(snap) == before


def test_a_view_known_with_other_descriptors_takes_the_general_path() -> None:
    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, (30, 32), dtype=np.uint8)
    index = ViewIndex(40)
    vid = index.register("a", a)
    assert vid == 0 and index.register("a", a.copy()) == 0
    b = a.copy()
    b[0, 0] ^= 1
    assert index.register("a", b) is None and not index.holds(0, b)
    db, ref = DescriptorDatabase(40, views=index), Reference(40)
    db.check_and_add(a, vid)
    ref.check_and_add(a)
    c = rng.integers(0, 256, (30, 32), dtype=np.uint8)
    # other descriptors under a known id: judged by a scan, not by the tables of view 0
    assert np.array_equal(db.check_and_add(c, vid), ref.check_and_add(c))
    assert np.array_equal(db.check_and_add(b, vid), ref.check_and_add(b))
    with pytest.raises(Exception, match="threshold"):
        DescriptorDatabase(41, views=index)


def test_registered_descriptors_cannot_change_behind_the_index() -> None:
    """A view's descriptors are kept as given only when nothing can change them (read-only
    over ``bytes``, as shots are); any other array is copied, so changing it afterwards
    makes it another set of descriptors for that view."""
    rng = np.random.default_rng(2)
    a = rng.integers(0, 256, (30, 32), dtype=np.uint8)
    index = ViewIndex(40)
    vid = index.register("a", a)
    assert vid is not None
    a[0, 0] ^= 1  # the caller's array changes after registering it
    assert not index.holds(vid, a) and index.register("a", a) is None
    a.setflags(write=False)  # read-only, but its owner could make it writeable again
    assert index.register("b", a) is not None and index._desc[1] is not a
    frozen = np.frombuffer(a.tobytes(), np.uint8).reshape(30, 32)
    vid_c = index.register("c", frozen)
    assert vid_c is not None and index._desc[vid_c] is frozen and index.holds(vid_c, frozen)
    assert index.holds(vid_c, frozen.copy())  # equal bytes in another array: still this view
    shot = ViewCache(preset("tiny"), store=None).shot("+x", (0, 0))
    assert not shot.descriptors.flags.writeable and isinstance(shot.descriptors.base, bytes | np.ndarray)
    assert index.register("shot", shot.descriptors) is not None and index._desc[-1] is shot.descriptors


def test_hamming_pairs_lists_exactly_the_pairs_within_the_threshold() -> None:
    rng = np.random.default_rng(2)
    q = rng.integers(0, 256, (70, 32), dtype=np.uint8)
    db = np.concatenate(
        [flip(q[:30], 40, rng), flip(q[30:60], 41, rng), rng.integers(0, 256, (3000, 32), np.uint8)]
    )
    d = distances(q, db)
    for backend in ("faiss", "numpy"):
        rows, cols = hamming_pairs(q, db, 40, backend)  # type: ignore[arg-type]
        want = set(zip(*np.nonzero(d <= 40), strict=True))
        assert set(zip(rows.tolist(), cols.tolist(), strict=True)) == want and len(rows) == len(want)
    assert hamming_pairs(q[:0], db, 40)[0].size == 0


class MemoryBlocks:
    def __init__(self) -> None:
        self.kept: dict[tuple[str, int], dict[str, Block]] = {}

    def load_blocks(self, key: str, threshold: int) -> Mapping[str, Block]:
        return self.kept.get((key, threshold), {})

    def save_blocks(self, key: str, threshold: int, blocks: Mapping[str, Block]) -> None:
        self.kept[(key, threshold)] = dict(blocks)


def test_stored_tables_are_reused_and_bad_ones_ignored() -> None:
    rng = np.random.default_rng(3)
    views = adversarial_views(40, rng)
    order: list[int | None] = [int(rng.integers(len(views))) for _ in range(30)]
    store = MemoryBlocks()
    first = ViewIndex(40, store)
    run(views, order, 40, {}, first)
    assert first.computed > 0 and first.flush() > 0
    second = ViewIndex(40, store)
    run(views, order, 40, {}, second)
    assert second.computed == 0  # every table came from the store
    for key, blocks in store.kept.items():  # indices out of range: the block is not used
        store.kept[key] = {p: (r + 1000, c) for p, (r, c) in blocks.items()}
    third = ViewIndex(40, store)
    run(views, order, 40, {}, third)
    assert third.computed > 0


def test_a_flush_keeps_the_stored_tables_of_partners_not_met() -> None:
    """An index that meets only some of a mission's views (a verification of part of it)
    and computes a new table for one of them writes that view's entry back with the tables
    it was loaded with for the partners it never met."""
    rng = np.random.default_rng(4)
    views = adversarial_views(40, rng)[:4]
    keys = [f"v{i}" for i in range(4)]
    store = MemoryBlocks()
    mission = ViewIndex(40, store)
    ids = [mission.register(k, d) for k, d in zip(keys[:3], views[:3], strict=True)]
    for vid in ids:
        mission.ensure(vid, [p for p in ids if p != vid])
    mission.flush()
    assert set(store.kept[("v1", 40)]) == {"v0", "v2"}
    part = ViewIndex(40, store)
    b = part.register("v1", views[1])
    d = part.register("v3", views[3])
    part.ensure(b, [d])
    assert part.flush() == 2
    assert set(store.kept[("v1", 40)]) == {"v0", "v2", "v3"}
    for partner in ("v0", "v2"):  # the unmet partners' tables as the mission stored them
        r, c = store.kept[("v1", 40)][partner]
        want = mission.descriptors(int(partner[1]))
        got = np.nonzero(distances(views[1], want) <= 40)
        assert sorted(zip(r.tolist(), c.tolist(), strict=True)) == sorted(zip(*got, strict=True))


def test_tables_survive_the_view_store_across_processes(tmp_path: Path) -> None:
    cfg = preset("tiny")
    t = cfg.reward.hamming_threshold
    shots = [
        ViewCache(cfg, store=ViewStore(tmp_path)).shot(f, (r, c), 0)
        for f in ("+x", "+y")
        for r in range(2)
        for c in range(3)
    ]
    order: list[int | None] = [*range(len(shots)), 0, 5, 3]
    a = ViewCache(cfg, store=ViewStore(tmp_path)).novelty_index(t)
    run([s.descriptors for s in shots], order, t, {}, a)
    a.flush()

    def fly_with_store_keys(index: ViewIndex) -> None:  # as a mission registers its views
        db, ref = DescriptorDatabase(t, views=index), Reference(t)
        for v in order:
            assert v is not None
            vid = index.register(shots[v].key, shots[v].descriptors)
            got = db.check_and_add(shots[v].descriptors, vid)
            assert np.array_equal(got, ref.check_and_add(shots[v].descriptors))

    b = ViewCache(cfg, store=ViewStore(tmp_path)).novelty_index(t)
    fly_with_store_keys(b)
    assert b.computed > 0  # the first index used other keys
    b.flush()
    c = ViewCache(cfg, store=ViewStore(tmp_path)).novelty_index(t)
    fly_with_store_keys(c)
    assert c.computed == 0
