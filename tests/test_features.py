"""Tests of dmarl.features: ORB extraction, codecs, and the exact novelty database.

The novelty database is held to the brute-force answer of cv2.BFMatcher (through
``bf_min_distances``) on random descriptors, on planted near-duplicates at exactly the
threshold and one bit either side, on real ORB descriptors of warped photographs, and through
growth; every backend and thread count must agree.
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt
import pytest
import skimage.data

from dmarl.errors import ConfigError, RecordingError
from dmarl.features import cv
from dmarl.features.novelty import DescriptorDatabase, faiss_available

U8 = npt.NDArray[np.uint8]

BACKENDS = [
    "numpy",
    pytest.param("faiss", marks=pytest.mark.skipif(not faiss_available(), reason="no faiss")),
]


def photo(name: str) -> U8:
    """An RGB photograph shipped with scikit-image (skimage.data is untyped)."""
    return np.asarray(getattr(skimage.data, name)(), dtype=np.uint8)


def random_desc(rng: np.random.Generator, n: int) -> U8:
    return rng.integers(0, 256, (n, 32), dtype=np.uint8)


def flip_bits(desc: U8, k: int, rng: np.random.Generator) -> U8:
    """Each row with exactly k distinct bits flipped (Hamming distance k to the original)."""
    out = desc.copy()
    for row in out:
        bits = rng.choice(256, size=k, replace=False)
        np.bitwise_xor.at(row, bits // 8, (1 << (bits % 8)).astype(np.uint8))
    return out


def reference_new(q: U8, db: U8, threshold: int) -> npt.NDArray[np.bool_]:
    return cv.bf_min_distances(q, db) > threshold


@pytest.fixture(scope="module")
def photo_descriptors() -> tuple[U8, U8]:
    """Real ORB descriptors: (a photo and two other photos, a warped view of the photo)."""
    img = photo("astronaut")
    h, w = img.shape[:2]
    hom = np.array([[1.0, 0.03, 12.0], [-0.02, 1.01, 5.0], [2e-5, 1e-5, 1.0]])
    warped = np.asarray(cv2.warpPerspective(img, hom, (w, h)), dtype=np.uint8)
    _, d_db = cv.extract_orb(img, 1500)
    extra = [cv.extract_orb(im, 1500)[1] for im in (photo("coffee"), photo("chelsea"))]
    _, d_q = cv.extract_orb(warped, 500)
    return np.concatenate([d_db, *extra]), d_q


# ----------------------------------------------------------------------------- ORB


def test_orb_on_a_photo_gives_at_most_n_features_256_bit_descriptors() -> None:
    img = photo("astronaut")
    for n in (16, 500):
        kp, desc = cv.extract_orb(img, n)
        assert 0 < len(desc) <= n
        assert desc.shape == (len(desc), 32) and desc.dtype == np.uint8
        assert kp.shape == (len(desc), 4) and kp.dtype == np.float32
        h, w = img.shape[:2]
        assert np.all((kp[:, 0] >= 0) & (kp[:, 0] < w) & (kp[:, 1] >= 0) & (kp[:, 1] < h))
        assert np.all((kp[:, 3] >= 0) & (kp[:, 3] < 360)) and np.all(kp[:, 2] > 0)


def test_orb_is_deterministic() -> None:
    img = photo("coffee")
    a = cv.extract_orb(img, 500)
    b = cv.extract_orb(img.copy(), 500)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_orb_takes_rgb_not_bgr() -> None:
    # a pattern visible only in the red channel: RGB->gray weights red 0.299 and blue 0.114,
    # so reading the picture as BGR would change the keypoints
    rng = np.random.default_rng(3)
    img = np.zeros((240, 320, 3), np.uint8)
    img[..., 0] = (rng.random((240, 320)) > 0.5) * 255
    kp, _ = cv.extract_orb(img, 200)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    expected = cv2.ORB.create(nfeatures=200).detect(gray, None)
    assert sorted((k.pt[0], k.pt[1]) for k in expected) == sorted((x, y) for x, y in kp[:, :2].tolist())


@pytest.mark.parametrize("image", [np.full((120, 160, 3), 128, np.uint8), np.zeros((10, 10, 3), np.uint8)])
def test_featureless_image_gives_empty_arrays(image: U8) -> None:
    for upright in (False, True):
        kp, desc = cv.extract_orb(image, 500, upright=upright)
        assert kp.shape == (0, 4) and kp.dtype == np.float32
        assert desc.shape == (0, 32) and desc.dtype == np.uint8


def test_upright_orb_has_zero_angles_and_same_keypoints() -> None:
    img = photo("chelsea")
    kp, _ = cv.extract_orb(img, 300)
    kp_up, desc_up = cv.extract_orb(img, 300, upright=True)
    assert np.all(kp_up[:, 3] == 0)
    assert desc_up.shape == (len(kp_up), 32)
    assert {tuple(p) for p in kp_up[:, :2].tolist()} <= {tuple(p) for p in kp[:, :2].tolist()}


def test_extract_rejects_bad_images() -> None:
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        cv.extract_orb(np.zeros((10, 10), np.uint8), 100)
    with pytest.raises(ValueError, match="uint8"):
        cv.extract_orb(np.zeros((10, 10, 3), np.float32), 100)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_features"):
        cv.extract_orb(np.zeros((10, 10, 3), np.uint8), 0)


def test_feature_methods() -> None:
    img = photo("astronaut")
    assert {"orb", "orb-upright"} <= set(cv.available_methods())
    np.testing.assert_array_equal(cv.extract_features(img, 100, "orb")[1], cv.extract_orb(img, 100)[1])
    up = cv.extract_features(img, 100, "orb-upright")[1]
    np.testing.assert_array_equal(up, cv.extract_orb(img, 100, upright=True)[1])
    if "brief" in cv.available_methods():  # pragma: no cover - only with opencv-contrib
        _, desc = cv.extract_features(img, 100, "brief")
        assert desc.shape[1] == 32 and len(desc) <= 100
    else:
        with pytest.raises(ConfigError, match="opencv-contrib"):
            cv.extract_features(img, 100, "brief")
    with pytest.raises(ConfigError, match="unknown feature method"):
        cv.extract_features(img, 100, "sift")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- codecs


def test_jpeg_round_trip_is_close_to_the_original() -> None:
    img = photo("astronaut")
    data = cv.encode_jpeg(img, 90)
    assert data[:3] == b"\xff\xd8\xff"
    back = cv.decode_jpeg(data)
    assert back.shape == img.shape and back.dtype == np.uint8
    assert np.abs(back.astype(np.int16) - img).mean() < 4.0
    assert len(cv.encode_jpeg(img, 30)) < len(data)


def test_png_round_trip_is_exact_and_keeps_rgb_order() -> None:
    img = np.zeros((8, 12, 3), np.uint8)
    img[..., 0] = 255  # pure red
    img[2, 3] = (1, 2, 3)
    data = cv.encode_png(img)
    np.testing.assert_array_equal(cv.decode_png(data), img)
    # an independent reader (OpenCV, BGR) sees red in its last channel: the file holds true red
    bgr = np.asarray(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR))
    assert tuple(bgr[0, 0]) == (0, 0, 255) and tuple(bgr[2, 3]) == (3, 2, 1)
    red_jpeg = cv.decode_jpeg(cv.encode_jpeg(img, 95))
    assert red_jpeg[0, 0, 0] > 240 and red_jpeg[0, 0, 2] < 15


@pytest.mark.parametrize("data", [b"", b"not an image", b"\xff\xd8\xff" + b"\x00" * 64 + b"\xff\xd9"])
def test_undecodable_jpeg_raises_recording_error(data: bytes) -> None:
    with pytest.raises(RecordingError):
        cv.decode_jpeg(data)


def test_truncated_or_mislabelled_pictures_raise_recording_error() -> None:
    img = photo("chelsea")
    jpeg, png = cv.encode_jpeg(img, 80), cv.encode_png(img)
    with pytest.raises(RecordingError, match="truncated"):
        cv.decode_jpeg(jpeg[: len(jpeg) // 2])
    with pytest.raises(RecordingError, match="truncated"):
        cv.decode_png(png[: len(png) // 2])
    with pytest.raises(RecordingError, match="not JPEG"):
        cv.decode_jpeg(png)
    with pytest.raises(RecordingError, match="not PNG"):
        cv.decode_png(jpeg)
    with pytest.raises(RecordingError):
        cv.decode_png(png[:40] + bytes(200) + png[-12:])


# ----------------------------------------------------------------------------- BF baseline


def test_bf_min_distances_matches_bit_counting() -> None:
    rng = np.random.default_rng(0)
    q, db = random_desc(rng, 40), random_desc(rng, 300)
    full = np.unpackbits(q[:, None, :] ^ db[None, :, :], axis=2).sum(axis=2)
    np.testing.assert_array_equal(cv.bf_min_distances(q, db), full.min(axis=1))
    assert cv.bf_min_distances(q[:0], db).shape == (0,)
    np.testing.assert_array_equal(cv.bf_min_distances(q, db[:0]), np.full(40, 257))


# ----------------------------------------------------------------------------- novelty


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("threshold", [0, 40, 64])
def test_novelty_equals_brute_force_on_random_descriptors(backend: str, threshold: int) -> None:
    rng = np.random.default_rng(threshold)
    db_desc = random_desc(rng, 9000)  # several blocks of either backend: the probe runs
    q = random_desc(rng, 300)
    q[:100] = flip_bits(db_desc[rng.choice(9000, 100)], threshold, rng)  # witnesses at the threshold
    ref = reference_new(q, db_desc, threshold)
    # the planted rows are the nearest, at the threshold itself (not new); the random rest are new
    assert (cv.bf_min_distances(q[:100], db_desc) == threshold).all() and ref[100:].all()
    db = DescriptorDatabase(threshold, backend=backend)  # type: ignore[arg-type]
    db.add(db_desc)
    np.testing.assert_array_equal(db.is_new(q), ref)


def flip_high_bits(desc: U8, k: int, rng: np.random.Generator) -> U8:
    """Each row with exactly k of its last 192 bits flipped."""
    out = desc.copy()
    for row in out:
        bits = 64 + rng.choice(192, size=k, replace=False)
        np.bitwise_xor.at(row, bits // 8, (1 << (bits % 8)).astype(np.uint8))
    return out


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("threshold", [0, 40, 64, 100, 128, 160, 191])
def test_novelty_equals_brute_force_at_high_thresholds(backend: str, threshold: int) -> None:
    """Against 9,000 uniform random rows every query is within about 90 bits of one, so at
    a threshold of 100 or 128 all are "seen" and a database that called everything seen
    passed. Here the stored rows are random in their first 64 bits and zero in the other
    192: a query that differs from a stored row by k of those bits is k from it and farther
    from every other, so each threshold gets queries exactly at it (seen), one bit past it
    (new), and random rows (either, as brute force says). Zero bits are adversarial for the
    multi-index too: every row falls in the same bucket of most of its tables."""
    rng = np.random.default_rng(1000 + threshold)
    db_desc = random_desc(rng, 9000)
    db_desc[:, 8:] = 0
    src = db_desc[rng.choice(9000, 200, replace=False)]
    q = np.concatenate(
        [
            flip_high_bits(src[:100], threshold, rng),
            flip_high_bits(src[100:], threshold + 1, rng),
            random_desc(rng, 100),
        ]
    )
    d = cv.bf_min_distances(q, db_desc)
    assert (d[:100] == threshold).all() and (d[100:200] == threshold + 1).all()
    ref = d > threshold
    assert not ref[:100].any() and ref[100:200].all()
    db = DescriptorDatabase(threshold, backend=backend)  # type: ignore[arg-type]
    db.add(db_desc)
    np.testing.assert_array_equal(db.is_new(q), ref)


@pytest.mark.parametrize("backend", BACKENDS)
def test_near_duplicates_at_threshold_and_one_bit_either_side(backend: str) -> None:
    rng = np.random.default_rng(1)
    threshold = 64
    stored = random_desc(rng, 5000)
    db = DescriptorDatabase(threshold, backend=backend)  # type: ignore[arg-type]
    db.add(stored)
    picks = rng.choice(len(stored), 60, replace=False)
    for k, expect_new in ((threshold - 1, False), (threshold, False), (threshold + 1, True)):
        q = flip_bits(stored[picks], k, rng)
        assert np.all(cv.bf_min_distances(q, stored) == k)  # the planted one is the nearest
        assert np.all(db.is_new(q) == expect_new), f"{k} flipped bits"
    assert not db.is_new(stored[picks]).any()  # exact duplicates are never new


@pytest.mark.parametrize("backend", BACKENDS)
def test_threshold_zero_and_255(backend: str) -> None:
    rng = np.random.default_rng(2)
    x = random_desc(rng, 1)
    q = np.concatenate([x, flip_bits(x, 1, rng), flip_bits(x, 255, rng), ~x])  # 0, 1, 255, 256 bits
    db0 = DescriptorDatabase(0, backend=backend)  # type: ignore[arg-type]
    db0.add(x)
    np.testing.assert_array_equal(db0.is_new(q), [False, True, True, True])
    db255 = DescriptorDatabase(255, backend=backend)  # type: ignore[arg-type]
    db255.add(x)
    np.testing.assert_array_equal(db255.is_new(q), [False, False, False, True])


@pytest.mark.parametrize("backend", BACKENDS)
def test_novelty_equals_brute_force_on_real_orb(photo_descriptors: tuple[U8, U8], backend: str) -> None:
    stored, q = photo_descriptors
    for threshold in (24, 40, 64):
        db = DescriptorDatabase(threshold, backend=backend)  # type: ignore[arg-type]
        db.add(stored)
        ref = reference_new(q, stored, threshold)
        assert 0 < ref.sum() < len(q)  # a warped view: part seen, part new
        np.testing.assert_array_equal(db.is_new(q), ref)


def test_empty_database_calls_everything_new_and_empty_queries_are_fine() -> None:
    rng = np.random.default_rng(3)
    db = DescriptorDatabase(64)
    q = random_desc(rng, 10)
    assert db.is_new(q).all() and db.is_new(q).shape == (10,)
    assert db.is_new(q[:0]).shape == (0,)
    assert db.check_and_add(q[:0]).shape == (0,)
    assert len(db) == 0 and db.descriptors().shape == (0, 32)


@pytest.mark.parametrize("backend", BACKENDS)
def test_many_inserts_grow_the_database(backend: str) -> None:
    rng = np.random.default_rng(4)
    db = DescriptorDatabase(50, backend=backend)  # type: ignore[arg-type]
    chunks = [random_desc(rng, int(n)) for n in rng.integers(0, 700, 40)]
    for c in chunks:
        db.add(c)
    everything = np.concatenate(chunks)
    assert len(db) == len(everything)
    np.testing.assert_array_equal(db.descriptors(), everything)
    q = np.concatenate(
        [random_desc(rng, 200), flip_bits(everything[rng.choice(len(everything), 100)], 50, rng)]
    )
    np.testing.assert_array_equal(db.is_new(q), reference_new(q, everything, 50))


def test_check_and_add_judges_against_the_database_before_the_picture() -> None:
    rng = np.random.default_rng(5)
    db = DescriptorDatabase(64)
    first = random_desc(rng, 50)
    assert db.check_and_add(first).all() and len(db) == 50
    # a picture with two copies of one new descriptor, a near copy of a stored one, fresh ones
    fresh = random_desc(rng, 5)
    picture = np.concatenate([fresh[:1], fresh[:1], flip_bits(first[:3], 10, rng), fresh[1:]])
    mask = db.check_and_add(picture)
    np.testing.assert_array_equal(mask, [True, True, False, False, False, True, True, True, True])
    assert len(db) == 50 + 6  # both copies of the within-picture duplicate are inserted
    np.testing.assert_array_equal(db.descriptors()[50:], picture[mask])
    assert not db.check_and_add(picture).any()  # the same picture again brings nothing new
    assert len(db) == 56


def test_results_do_not_depend_on_threads_or_backend(photo_descriptors: tuple[U8, U8]) -> None:
    stored, q = photo_descriptors
    answers = []
    for backend in ("numpy", "faiss") if faiss_available() else ("numpy",):
        for threads in (1, 2, 3):
            db = DescriptorDatabase(40, backend=backend, threads=threads)  # type: ignore[arg-type]
            db.add(stored)
            answers.append(db.is_new(q))
    for a in answers[1:]:
        np.testing.assert_array_equal(a, answers[0])


def test_copy_is_independent_and_descriptors_are_read_only() -> None:
    rng = np.random.default_rng(6)
    db = DescriptorDatabase(30)
    db.add(random_desc(rng, 20))
    twin = db.copy()
    twin.add(random_desc(rng, 5))
    assert len(db) == 20 and len(twin) == 25
    assert twin.threshold == db.threshold and twin.backend == db.backend
    view = db.descriptors()
    with pytest.raises(ValueError):
        view[0, 0] = 1
    np.testing.assert_array_equal(twin.descriptors()[:20], view)


def test_bad_arguments_are_reported() -> None:
    for bad in (-1, 256):
        with pytest.raises(ConfigError, match="hamming_threshold"):
            DescriptorDatabase(bad)
    with pytest.raises(ConfigError, match="backend"):
        DescriptorDatabase(64, backend="gpu")  # type: ignore[arg-type]
    db = DescriptorDatabase(64)
    with pytest.raises(ValueError, match=r"\(N, 32\)"):
        db.is_new(np.zeros((3, 16), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        db.add(np.zeros((3, 32), np.int64))  # type: ignore[arg-type]


def test_own_threads_only_turns_opencv_threads_off_and_restores_them() -> None:
    before = cv2.getNumThreads()
    with cv.own_threads_only():
        assert cv2.getNumThreads() == 1
        with cv.own_threads_only():
            assert cv2.getNumThreads() == 1
        assert cv2.getNumThreads() == 1  # the outer section still runs
    assert cv2.getNumThreads() == before


_WARM_UP = """
import numpy as np
from dmarl.features import mih, novelty
db = novelty.DescriptorDatabase(40)
# the Xeon's scan price, so that 9000 rows get an index on any machine (faiss scans 10x
# faster on an AMD EPYC, where the measured price would keep them scanned): the warm-up then
# measures the index's own prices, as on a machine whose scan is slow
novelty._SCAN_NS[db.backend] = mih.XEON.scan_row_ns
db.warm_up().join(300)
assert (db.backend, 40) in novelty._COSTS and mih._KERNELS, "nothing measured or loaded"
def measured_again(*a, **k):
    raise AssertionError("the database measured its machine again")
novelty._measure_index = novelty._measure_scan = measured_again
rng = np.random.default_rng(0)
rows = rng.integers(0, 256, (9000, 32), dtype=np.uint8)
db.add(rows)
q = np.concatenate([rows[:5], rng.integers(0, 256, (5, 32), dtype=np.uint8)])
print(db.is_new(q).tolist())
assert db._indexes, "no multi-index past 8192 rows"
"""


def test_the_warm_up_measures_and_loads_what_the_8192nd_row_needs() -> None:
    """A flight of real drones warms the database up before take-off: the picture that takes
    it past 8192 rows then measures nothing and loads nothing (about 0.5 s it spent there)."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _WARM_UP], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str([False] * 5 + [True] * 5)


def test_a_failing_warm_up_is_silent(
    monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    from dmarl.features import novelty

    def broken(*args: object) -> float:
        raise RuntimeError("no calibration here")

    monkeypatch.setattr(novelty, "scan_row_ns", broken)
    thread = DescriptorDatabase(40).warm_up()
    assert thread is not None
    thread.join(60)
    assert not thread.is_alive() and capfd.readouterr().err == ""
    assert DescriptorDatabase(40, multi_index=False).warm_up() is None  # nothing to load


def test_a_mission_warms_the_database_up_only_for_pictures_no_known_view_answers(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from dmarl.config import preset
    from dmarl.env import MissionEnv, sim_links

    started: list[int] = []
    monkeypatch.setattr(DescriptorDatabase, "warm_up", lambda self: started.append(1))
    cfg = preset("tiny")
    MissionEnv(cfg)  # the simulator: every picture is a known view, looked up in its match tables
    assert started == []
    links = sim_links(cfg)
    for link in links:  # links that know no views, as a real drone's
        link.novelty_index = lambda threshold: None  # type: ignore[attr-defined, method-assign]
    MissionEnv(cfg, links=links)
    assert started == [1]
