"""The multi-index (dmarl.features.mih) and the database's use of it, held to brute force."""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt
import pytest
import skimage.data

from dmarl.features import cv, mih, novelty
from dmarl.features.novelty import DescriptorDatabase

U8 = npt.NDArray[np.uint8]

pytestmark = pytest.mark.skipif(not mih.available(), reason="numba is not importable")


def random_desc(rng: np.random.Generator, n: int) -> U8:
    return rng.integers(0, 256, (n, 32), dtype=np.uint8)


def flip(desc: U8, bits: npt.NDArray[np.int64]) -> U8:
    """``desc`` with the given bit positions flipped (bit 0 = the high bit of byte 0, the
    big-endian order of the index's substrings)."""
    out = desc.copy()
    for b in bits:
        out[..., b // 8] ^= np.uint8(0x80 >> (b % 8))
    return out


def spread_flips(p: mih.Plan, k: int, rng: np.random.Generator) -> npt.NDArray[np.int64]:
    """``k`` bit positions spread over the substrings as evenly as possible: every substring
    gets ``r + 1`` flips where it can (so that it misses its own probes) before any gets
    more: the case the pigeonhole bound is tight for."""
    per = np.zeros(p.substrings, np.int64)
    left = k
    for level in range(1, p.key_bits + 1):
        for h in rng.permutation(p.substrings):
            if left and per[h] < level:
                per[h] += 1
                left -= 1
    bits = [
        h * p.key_bits + b for h in range(p.substrings) for b in rng.choice(p.key_bits, per[h], replace=False)
    ]
    tail = np.arange(p.substrings * p.key_bits, 256)  # bits no substring hashes
    extra = rng.choice(tail, min(left, tail.size), replace=False) if left else np.zeros(0, np.int64)
    return np.array(bits + list(extra), np.int64)


def brute_seen(q: U8, db: U8, threshold: int) -> npt.NDArray[np.bool_]:
    return cv.bf_min_distances(q, db) <= threshold


def real_descriptors() -> U8:
    """ORB descriptors of scikit-image photographs and warped views of them (about 12k)."""
    out = []
    for name in ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry"):
        img = np.asarray(getattr(skimage.data, name)(), dtype=np.uint8)
        h, w = img.shape[:2]
        for shear in (0.0, 0.04):
            hom = np.array([[1.0, shear, 7.0], [-shear / 2, 1.0, 3.0], [1e-5, 0.0, 1.0]])
            out.append(cv.extract_orb(np.asarray(cv2.warpPerspective(img, hom, (w, h)), np.uint8), 1500)[1])
    return np.concatenate(out)


# ----------------------------------------------------------------------------- plans


@pytest.mark.parametrize("n", [1000, 8192, 100_000, 1_000_000])
def test_every_plan_is_exact_by_the_pigeonhole_bound(n: int) -> None:
    for threshold in range(256):
        p = mih.plan(threshold, n)
        if p is None:
            continue
        assert p.substrings * (p.radius + 1) > threshold
        assert p.substrings * p.key_bits <= 256
    assert mih.plan(40, 100_000) is not None  # the default threshold is hashed at scale
    assert mih.plan(200, 100_000) is None  # and a threshold this large is not


def test_plans_follow_the_machines_costs() -> None:
    """Where probes are dear or the scan is cheap the database scans; where the scan is dear
    it hashes; either plan is exact."""
    amd = mih.Costs(probe_ns=12.0, candidate_ns=6.0, scan_row_ns=0.3)  # measured on an AMD EPYC (AVX-512)
    assert mih.plan(40, 100_000, amd) is None  # not predicted 3x cheaper than its popcount scan at 100k
    assert mih.plan(40, 100_000, mih.Costs(probe_ns=500.0)) is None
    assert mih.plan(40, 1_000_000, amd) is not None  # a million rows are hashed even there
    assert mih.plan(40, 20_000, mih.Costs(scan_row_ns=40.0)) is not None


def test_the_measured_costs_are_positive_and_measured_once() -> None:
    costs = novelty.machine_costs("numpy", 40)
    assert costs is novelty.machine_costs("numpy", 40)  # cached for the process
    assert costs.scan_row_ns == novelty.scan_row_ns("numpy")
    for v in (costs.probe_ns, costs.candidate_ns, costs.scan_row_ns):
        assert 0 < v < 1e6
    assert novelty.machine_costs("numpy", 200).probe_ns == mih.XEON.probe_ns  # no plan hashes T = 200


def test_a_plan_that_is_not_exact_is_refused() -> None:
    with pytest.raises(ValueError, match="not exact"):
        mih.Plan(40, 13, 18, 2)  # 13 x 3 = 39 <= 40
    with pytest.raises(ValueError, match="256 bits"):
        mih.Plan(40, 14, 19, 2)
    with pytest.raises(ValueError, match="key_bits"):
        mih.Plan(99, 50, 5, 1)  # fewer than 64 buckets a table


def test_flip_masks_are_every_mask_within_the_radius() -> None:
    masks = mih.flip_masks(12, 2)
    assert masks.size == len(set(masks.tolist())) == 1 + 12 + 66
    assert masks[0] == 0 and all(bin(int(m)).count("1") <= 2 for m in masks)


# ----------------------------------------------------------------------------- the index


PLANS = [mih.Plan(40, 14, 18, 2), mih.Plan(40, 21, 12, 1), mih.Plan(20, 11, 20, 1), mih.Plan(0, 1, 16, 0)]


@pytest.mark.parametrize("p", PLANS, ids=str)
def test_index_equals_brute_force_at_the_threshold_with_flips_spread_over_the_substrings(p: mih.Plan) -> None:
    rng = np.random.default_rng(p.substrings)
    stored = random_desc(rng, 6000)
    index = mih.MultiIndex(stored, p)
    picks = rng.choice(len(stored), 80, replace=False)
    for k in sorted({max(0, p.threshold - 1), p.threshold, p.threshold + 1}):
        q = np.stack([flip(stored[i], spread_flips(p, k, rng)) for i in picks])
        assert np.all(cv.bf_min_distances(q, stored) == k)  # the planted one is the nearest
        seen, settled = index.seen(q)
        assert settled.all()
        np.testing.assert_array_equal(seen, np.full(len(q), k <= p.threshold), err_msg=f"{k} flipped bits")
    q = random_desc(rng, 300)
    seen, _ = index.seen(q)
    np.testing.assert_array_equal(seen, brute_seen(q, stored, p.threshold))


def test_index_equals_brute_force_on_real_orb_descriptors() -> None:
    rng = np.random.default_rng(7)
    real = real_descriptors()
    stored, rest = real[: len(real) * 2 // 3], real[len(real) * 2 // 3 :]
    q = np.concatenate([rest, flip(stored[rng.choice(len(stored), 200)], rng.choice(256, 30, replace=False))])
    for threshold in (24, 40, 60):
        p = mih.plan(threshold, 100_000) or mih.Plan(threshold, 16, 16, 3)  # 16 x 4 > 60: exact, if slow
        seen, settled = mih.MultiIndex(stored, p).seen(q)
        assert settled.all()
        ref = brute_seen(q, stored, threshold)
        assert 0 < ref.sum() < len(q)
        np.testing.assert_array_equal(seen, ref)


def test_crowded_buckets_stop_early_and_are_left_unsettled() -> None:
    rng = np.random.default_rng(8)
    base = random_desc(rng, 1)
    # 3000 rows that share the first 200 bits: every table but the last holds them in one bucket
    crowd = np.repeat(base, 3000, axis=0)
    crowd[:, 25:] = rng.integers(0, 256, (3000, 7), dtype=np.uint8)
    stored = np.concatenate([crowd, random_desc(rng, 3000)])
    p = mih.Plan(40, 14, 18, 2)
    q = np.concatenate([flip(base, np.arange(200 - 60, 200)), random_desc(rng, 20)])
    q[0, 25:] = rng.integers(0, 256, 7, dtype=np.uint8)  # no crowd row is within 40 of it
    seen, settled = mih.MultiIndex(stored, p).seen(q, max_candidates=500)
    assert not settled[0] and not seen[0]
    assert settled[1:].all()
    np.testing.assert_array_equal(seen[1:], brute_seen(q[1:], stored, 40))


def reference_seen(
    q: U8, stored: U8, p: mih.Plan, max_candidates: int
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_], npt.NDArray[np.int64]]:
    """The index's contract, written out plainly: the probed buckets in order (table by table,
    flip masks by number of ones), every row of each bucket compared in full, stopping after
    a witness or after the bucket that takes the rows compared over ``max_candidates``.
    Also returns the rows each query compared."""

    def key(row: U8, h: int) -> int:
        return int.from_bytes(row.tobytes(), "big") >> (256 - (h + 1) * p.key_bits) & ((1 << p.key_bits) - 1)

    buckets: list[dict[int, list[int]]] = [{} for _ in range(p.substrings)]
    for i, row in enumerate(stored):
        for h in range(p.substrings):
            buckets[h].setdefault(key(row, h), []).append(i)
    dist = np.unpackbits(q[:, None, :] ^ stored[None, :, :], axis=2).sum(axis=2)
    seen = np.zeros(len(q), bool)
    settled = np.ones(len(q), bool)
    totals = np.zeros(len(q), np.int64)
    for i, row in enumerate(q):
        total = 0
        done = False
        for h in range(p.substrings):
            for mask in mih.flip_masks(p.key_bits, p.radius):
                rows = buckets[h].get(key(row, h) ^ int(mask), [])
                total += len(rows)
                if (dist[i, rows] <= p.threshold).any():
                    seen[i] = done = True
                elif total > max_candidates:
                    settled[i] = False
                    done = True
                if done:
                    break
            if done:
                break
        totals[i] = total
    return seen, settled, totals


@pytest.mark.parametrize("max_candidates", [1, 40, 300, 5000])
def test_seen_and_settled_are_the_plain_probe_order_on_a_skewed_database(max_candidates: int) -> None:
    """The kernel gathers a table's occupied buckets and their offsets before comparing any
    candidate: the answers, ``settled`` among them, are those of one plain pass in order."""
    rng = np.random.default_rng(21)
    p = mih.Plan(40, 14, 18, 2)
    base = random_desc(rng, 3)
    crowd = np.repeat(base, 300, axis=0)  # three crowds, each sharing its first 152 bits
    crowd[:, 19:] = rng.integers(0, 256, (900, 13), dtype=np.uint8)
    stored = np.concatenate([crowd, random_desc(rng, 1500)])
    near = flip(stored[rng.integers(0, stored.shape[0], 20)], spread_flips(p, 30, rng))
    q = np.concatenate([near, flip(base, np.arange(150, 190)), random_desc(rng, 10)])
    seen, settled = mih.MultiIndex(stored, p).seen(q, max_candidates=max_candidates)
    ref_seen, ref_settled, _ = reference_seen(q, stored, p, max_candidates)
    np.testing.assert_array_equal(seen, ref_seen)
    np.testing.assert_array_equal(settled, ref_settled)
    assert (~settled).any() == (max_candidates <= 300)  # not vacuous: the crowds stop the small bounds


def test_a_query_that_compares_exactly_the_bound_is_settled() -> None:
    """``max_candidates`` is the most rows a query may compare: one that compares exactly that
    many without a witness is settled, one row fewer leaves it unsettled."""
    rng = np.random.default_rng(22)
    p = mih.Plan(40, 14, 18, 2)
    base = random_desc(rng, 1)
    crowd = np.repeat(base, 200, axis=0)
    crowd[:, 19:] = rng.integers(0, 256, (200, 13), dtype=np.uint8)
    stored = np.concatenate([crowd, random_desc(rng, 2000)])
    q = np.concatenate([flip(base, np.arange(150, 190)), random_desc(rng, 6)])
    index = mih.MultiIndex(stored, p)
    seen, _, totals = reference_seen(q, stored, p, 10**9)
    lonely = [i for i in range(len(q)) if not seen[i] and totals[i] > 0]
    assert len(lonely) >= 3
    for i in lonely:
        s, st = index.seen(q[i : i + 1], max_candidates=int(totals[i]))
        assert st[0] and not s[0]
        s, st = index.seen(q[i : i + 1], max_candidates=int(totals[i]) - 1)
        assert not st[0] and not s[0]


def test_empty_queries_and_an_empty_index() -> None:
    p = mih.Plan(40, 14, 18, 2)
    rng = np.random.default_rng(9)
    seen, settled = mih.MultiIndex(random_desc(rng, 0), p).seen(random_desc(rng, 5))
    assert not seen.any() and settled.all()
    seen, _ = mih.MultiIndex(random_desc(rng, 50), p).seen(random_desc(rng, 0))
    assert seen.shape == (0,)


# ----------------------------------------------------------------------------- the database


def _xeon_prices(monkeypatch: pytest.MonkeyPatch) -> None:
    """Prices and races as on the Xeon, where the index pays from about 9k rows: a contested
    plan's race is won by the index (a clock whose every interval is longer than the one
    before: the index is timed first)."""
    monkeypatch.setattr(novelty, "scan_row_ns", lambda backend: mih.XEON.scan_row_ns)
    monkeypatch.setattr(novelty, "machine_costs", lambda backend, threshold: mih.XEON)
    calls = iter(range(1 << 30))
    monkeypatch.setattr(novelty, "_clock", lambda: float(next(calls)) ** 2)


def test_database_with_the_index_equals_brute_force_while_it_grows(monkeypatch: pytest.MonkeyPatch) -> None:
    """Pictures added one by one across index rebuilds (the rows since the last build are
    scanned), checked at every step with and without the index, against brute force."""
    # priced as on the Xeon, where the index pays from 8192 rows (a machine whose scan is
    # fast would scan everything here and leave the index untested)
    _xeon_prices(monkeypatch)
    rng = np.random.default_rng(10)
    threshold = 40
    with_index = DescriptorDatabase(threshold)
    without = DescriptorDatabase(threshold, multi_index=False)
    stored = np.zeros((0, 32), np.uint8)
    for step in range(30):
        pic = random_desc(rng, 500)
        if len(stored):
            pic[:200] = flip(
                stored[rng.choice(len(stored), 200)], rng.choice(256, 35 + step % 10, replace=False)
            )
            # exact duplicates (a re-render): of rows anywhere, and of the latest (the index's tail)
            pic[200:230] = stored[rng.choice(len(stored), 30)]
            pic[230:240] = stored[-10:]
        ref = ~brute_seen(pic, stored, threshold) if len(stored) else np.ones(len(pic), bool)
        a, b = with_index.check_and_add(pic), without.check_and_add(pic)
        np.testing.assert_array_equal(a, ref, err_msg=f"picture {step}")
        np.testing.assert_array_equal(b, ref)
        stored = np.concatenate([stored, pic[ref]])
    assert len(with_index) == len(stored) > 8192
    assert with_index._indexes and not with_index._scan_won  # the index was used (and rebuilt)
    twin = with_index.copy()
    twin.add(random_desc(rng, 5000))
    q = random_desc(rng, 100)
    np.testing.assert_array_equal(with_index.is_new(q), ~brute_seen(q, stored, threshold))


def test_without_numba_the_database_scans_and_gives_the_same_answers(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    _xeon_prices(monkeypatch)  # where the index would be used, were numba there
    monkeypatch.setitem(sys.modules, "numba", None)  # import numba now raises ImportError
    monkeypatch.setattr(mih, "_AVAILABLE", [])
    assert not mih.available()
    rng = np.random.default_rng(11)
    stored = random_desc(rng, 20_000)
    q = np.concatenate([random_desc(rng, 100), flip(stored[:100], rng.choice(256, 40, replace=False))])
    db = DescriptorDatabase(40)
    db.add(stored)
    np.testing.assert_array_equal(db.is_new(q), ~brute_seen(q, stored, 40))
    assert not db._indexes  # no index was built: everything was scanned


@pytest.mark.parametrize("scan_wins", [False, True])
def test_a_contested_plan_is_raced_on_one_batch_and_the_faster_way_kept(
    monkeypatch: pytest.MonkeyPatch, scan_wins: bool
) -> None:
    """Where the measured prices predict the index cheaper than the scan, but not by the
    margin, the first batch is answered both ways and the faster one is kept until the next
    rebuild point; every answer is the brute-force one either way."""
    costs = mih.Costs(scan_row_ns=2.0)  # the index predicted 1-3x cheaper at 20k rows
    monkeypatch.setattr(novelty, "scan_row_ns", lambda backend: costs.scan_row_ns)
    monkeypatch.setattr(novelty, "machine_costs", lambda backend, threshold: costs)
    assert mih.plan(40, 20_000, costs) is None and mih.plan(40, 20_000, costs, margin=1.0) is not None
    ticks: list[float] = []

    def clock() -> float:
        assert ticks, "the clock was read outside a race"
        return ticks.pop(0)

    def race(index_s: float, scan_s: float) -> None:
        ticks[:] = [0.0, index_s, index_s + scan_s]

    monkeypatch.setattr(novelty, "_clock", clock)
    built, looked_up = [], []
    real_init, real_seen = mih.MultiIndex.__init__, mih.MultiIndex.seen
    monkeypatch.setattr(mih.MultiIndex, "__init__", lambda s, *a: (built.append(1), real_init(s, *a))[1])
    monkeypatch.setattr(mih.MultiIndex, "seen", lambda s, *a: (looked_up.append(1), real_seen(s, *a))[1])
    rng = np.random.default_rng(12)
    stored = random_desc(rng, 20_000)

    def queries() -> U8:
        near = flip(stored[rng.choice(len(stored), 100)], rng.choice(256, 38, replace=False))
        return np.concatenate([near, random_desc(rng, 100), stored[-5:]])

    db = DescriptorDatabase(40)
    db.add(stored)
    few = stored[:10]  # too few queries to decide: the index answers, the race waits
    np.testing.assert_array_equal(db.is_new(few), np.zeros(10, bool))
    assert len(built) == 1 and looked_up and db._racing == {"stored"}
    twin = db.copy()  # a copy made while the race is pending races on its own
    tail = random_desc(rng, 500)  # stored after the build: the index's tail, scanned
    db.add(tail)
    stored = np.concatenate([stored, tail])
    race(1.0, 0.5 if scan_wins else 2.0)
    q = queries()
    np.testing.assert_array_equal(db.is_new(q), ~brute_seen(q, stored, 40))
    assert not ticks and len(built) == 1  # raced: both ways timed
    if scan_wins:  # remembered at the raced index's size, not the rows stored by then
        assert not db._indexes and db._scan_won == {"stored": 20_000}
    else:
        assert db._indexes["stored"].size == 20_000 and not db._scan_won
    race(1.0, 2.0)
    q = queries()
    np.testing.assert_array_equal(twin.is_new(q), ~brute_seen(q, stored[:20_000], 40))
    assert not ticks and "stored" in twin._indexes and not twin._racing
    looked_up.clear()
    q = queries()
    np.testing.assert_array_equal(db.copy().is_new(q), ~brute_seen(q, stored, 40))
    np.testing.assert_array_equal(db.is_new(q), ~brute_seen(q, stored, 40))
    assert len(built) == 1 and bool(looked_up) != scan_wins  # the winner answered, no clock read
    more = random_desc(rng, 3597)  # past the rebuild point (4096 rows after 20k): built and raced again
    db.add(more)
    stored = np.concatenate([stored, more])
    race(2.0, 1.0)
    q = queries()
    np.testing.assert_array_equal(db.is_new(q), ~brute_seen(q, stored, 40))
    assert not ticks and len(built) == 2 and not db._indexes and db._scan_won == {"stored": 24_097}


def test_a_stale_index_is_not_kept_where_no_plan_is_worth_one_any_more(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    costs = [mih.XEON]
    monkeypatch.setattr(novelty, "scan_row_ns", lambda backend: costs[0].scan_row_ns)
    monkeypatch.setattr(novelty, "machine_costs", lambda backend, threshold: costs[0])
    rng = np.random.default_rng(14)
    stored = random_desc(rng, 20_000)
    db = DescriptorDatabase(40)
    db.add(stored)
    db.is_new(stored[:10])
    assert db._indexes  # the Xeon's prices: an index, outright
    costs[0] = mih.Costs(scan_row_ns=0.01)  # a scan nothing beats
    more = random_desc(rng, 4097)  # past the rebuild point
    db.add(more)
    q = np.concatenate([random_desc(rng, 100), more[-50:]])
    np.testing.assert_array_equal(db.is_new(q), ~brute_seen(q, np.concatenate([stored, more]), 40))
    assert not db._indexes and not db._racing  # the old index is not kept (up to 450 MB)


def test_a_race_on_the_known_views_foreign_rows_waits_for_64_open_queries(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """With known views, only a picture's queries the match tables leave open reach the
    foreign rows' index: a race needs 64 of those, not 64 queries."""
    from dmarl.features.views import ViewIndex

    costs = mih.Costs(scan_row_ns=2.0)
    monkeypatch.setattr(novelty, "scan_row_ns", lambda backend: costs.scan_row_ns)
    monkeypatch.setattr(novelty, "machine_costs", lambda backend, threshold: costs)
    ticks: list[float] = []

    def clock() -> float:
        assert ticks, "the clock was read outside a race"
        return ticks.pop(0)

    monkeypatch.setattr(novelty, "_clock", clock)
    rng = np.random.default_rng(13)
    foreign = random_desc(rng, 20_000)
    views = ViewIndex(40)
    db = DescriptorDatabase(40, views=views)
    db.add(foreign)
    first = random_desc(rng, 40)
    v0 = views.register("a", first)
    db.check_and_add(first, v0)  # 40 open queries: the index is built, its race waits
    assert db._racing == {"foreign"}
    # a picture that sees the first view's rows again: 50 left open for the foreign rows
    pic = np.concatenate([first, random_desc(rng, 50)])
    v1 = views.register("b", pic)
    np.testing.assert_array_equal(db.is_new(pic, v1), ~brute_seen(pic, np.concatenate([foreign, first]), 40))
    assert db._racing == {"foreign"} and not ticks  # 50 open: answered by the index, no race
    pic = random_desc(rng, 100)
    v2 = views.register("c", pic)
    ticks[:] = [0.0, 1.0, 1.5]
    np.testing.assert_array_equal(db.is_new(pic, v2), ~brute_seen(pic, np.concatenate([foreign, first]), 40))
    assert not ticks and not db._racing and "foreign" not in db._indexes
