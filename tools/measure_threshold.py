"""Measure ORB Hamming distances of true correspondences vs non-matching descriptors.

Why: the novelty reward calls a descriptor "new" when its Hamming distance to every stored
descriptor exceeds ``reward.hamming_threshold``. Too low a threshold and a revisited point
looks new (revisits earn reward); too high and an unseen point looks already seen (fresh
pictures earn too little). This script prints both distributions so the threshold can be
chosen on purpose (docs/features.md records the numbers and the choice).

Method: real photographs from scikit-image are taken as the texture of a plane 3 m in front
of a camera (fx = 0.9 * width, optical axis at ``--tilt-deg`` to the plane normal, as the
paper's camera pitched 45 degrees down at a vertical face). A second view is synthesised by
the plane-induced homography H = K (R + t n^T / d) K^-1 of a known camera motion:

- ``revisit``: the same cell again, with the simulator's pose jitter (2 cm, 0.5 degrees);
- ``neighbour``: the adjacent cell (0.5 m along the face, left/right or up/down) plus jitter.

ORB runs on both views (dmarl.features.cv.extract_orb). A keypoint of view 1 and one of view 2
are a true correspondence when H maps the first within 2.5 px of the second and their sizes
agree within a factor 1.5 (the closest such pair is kept). Against each view-1 descriptor that
has a true correspondence the script reports

- ``true``: distance to its correspondence (the revisit must find it: want <= T);
- ``same-picture non-match``: nearest view-2 descriptor more than 8 px from its true location
  (a database of one picture, ~500 descriptors);
- ``unrelated @ M``: nearest of M descriptors from other photographs (warped views of every
  other photo), M = 10k and 100k, the size of a mission database (want > T).

For each threshold T the contrast ``P(true <= T) - P(non-match <= T)`` is the difference
between the novelty share of a fresh picture and that of a revisit (Youden's J): the reward's
power to tell them apart. Run: ``.venv/bin/python tools/measure_threshold.py`` (about a
minute on 2 cores).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
import skimage.data

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))  # run from a checkout
from dmarl.features.cv import bf_min_distances, extract_orb

U8 = npt.NDArray[np.uint8]
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

STANDOFF_M = 3.0
"""Distance from the camera to the face along the optical axis (the paper's setting)."""
CELL_M = 0.5
"""Grid cell size: a neighbouring viewpoint is this far along the face."""
JITTER_M = 0.02
JITTER_DEG = 0.5
"""The simulator's default per-visit pose error (config.scene.pose_jitter_*)."""
MATCH_PX = 2.5
"""A keypoint reprojected within this many pixels of another (and of similar size) is the
same scene point."""
EXCLUDE_PX = 8.0
"""View-2 keypoints this close to the true location are not counted as non-matching."""
UPRIGHT = False
THRESHOLDS = (24, 32, 36, 40, 44, 48, 52, 56, 64, 72, 80)

PHOTO_NAMES = (
    "astronaut", "camera", "chelsea", "coffee", "rocket", "brick", "grass", "gravel", "moon",
    "coins", "clock", "immunohistochemistry", "page", "text", "cell", "retina", "stereo_motorcycle",
)  # fmt: skip


def photos() -> Iterator[tuple[str, U8]]:
    """The scikit-image photographs shipped with the package, RGB uint8, longest side <= 640."""
    for name in PHOTO_NAMES:
        img = getattr(skimage.data, name)()
        if isinstance(img, tuple):  # stereo_motorcycle: (left, right, disparity)
            img = img[0]
        img = np.asarray(img)
        if img.dtype == bool:
            img = img.astype(np.uint8) * 255
        if img.ndim == 2:
            img = np.stack([img] * 3, axis=-1)
        img = np.ascontiguousarray(img[..., :3], dtype=np.uint8)
        scale = 640 / max(img.shape[:2])
        if scale < 1:
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        yield name, img


def _rot(rx: float, ry: float, rz: float) -> F64:
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    r_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    r_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    out: F64 = r_z @ r_y @ r_x
    return out


def view_homography(shape: tuple[int, ...], rng: np.random.Generator, regime: str, tilt_deg: float) -> F64:
    """Homography from view 1 to view 2 of a textured plane under a known camera motion."""
    h, w = shape[:2]
    f = 0.9 * w
    k = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    th = np.deg2rad(tilt_deg)
    n = np.array([0.0, np.sin(th), np.cos(th)])  # plane normal in camera-1 frame
    d = STANDOFF_M * np.cos(th)  # plane n.X = d meets the optical axis at STANDOFF_M
    along = [np.array([1.0, 0.0, 0.0]), np.array([0.0, np.cos(th), -np.sin(th)])]  # in-plane axes
    c = rng.normal(0.0, JITTER_M, 3)  # camera-2 centre in camera-1 frame
    if regime == "neighbour":
        c = c + CELL_M * rng.choice([-1.0, 1.0]) * along[int(rng.integers(2))]
    rot = _rot(*np.deg2rad(rng.normal(0.0, JITTER_DEG, 3)))
    t = -rot @ c
    hom: F64 = k @ (rot + np.outer(t, n) / d) @ np.linalg.inv(k)
    out: F64 = hom / hom[2, 2]
    return out


def project(hom: F64, xy: F64) -> F64:
    p = np.c_[xy, np.ones(len(xy))] @ hom.T
    out: F64 = p[:, :2] / p[:, 2:3]
    return out


def hamming(a: U8, b: U8) -> I64:
    """Row-wise Hamming distance of two (N, 32) uint8 arrays."""
    out: I64 = np.unpackbits(a ^ b, axis=1).sum(axis=1, dtype=np.int64)
    return out


@dataclass
class PairStats:
    true: list[int]
    same_picture: list[int]
    queries: list[U8]


def correspondences(img: U8, hom: F64, n_features: int) -> tuple[I64, I64, U8]:
    """(true distances, nearest same-picture non-match distances, view-1 descriptors used)."""
    h, w = img.shape[:2]
    img2 = np.asarray(cv2.warpPerspective(img, hom, (w, h), flags=cv2.INTER_LINEAR), dtype=np.uint8)
    k1, d1 = extract_orb(img, n_features, upright=UPRIGHT)
    k2, d2 = extract_orb(img2, n_features, upright=UPRIGHT)
    empty = np.zeros(0, np.int64)
    if len(k1) == 0 or len(k2) == 0:
        return empty, empty, d1[:0]
    p = project(hom, k1[:, :2].astype(np.float64))
    margin = 20.0
    inside = (p[:, 0] > margin) & (p[:, 0] < w - margin) & (p[:, 1] > margin) & (p[:, 1] < h - margin)
    dist = np.linalg.norm(p[:, None, :] - k2[None, :, :2], axis=2)  # (N1, N2) pixels
    size_ratio = k2[None, :, 2] / k1[:, None, 2]
    ok = (dist < MATCH_PX) & (size_ratio < 1.5) & (size_ratio > 1 / 1.5) & inside[:, None]
    has = ok.any(axis=1)
    best = np.where(ok, dist, np.inf).argmin(axis=1)
    idx = np.flatnonzero(has)
    true = hamming(d1[idx], d2[best[idx]])
    all_d = np.unpackbits(d1[idx, None, :] ^ d2[None, :, :], axis=2).sum(axis=2)
    all_d[dist[idx] < EXCLUDE_PX] = 10**6
    return true, all_d.min(axis=1).astype(np.int64), d1[idx]


def unrelated_database(exclude: str, size: int, rng: np.random.Generator, n_features: int) -> U8:
    """``size`` ORB descriptors from warped views of every photo but ``exclude``."""
    chunks: list[U8] = []
    total = 0
    others = [(n, im) for n, im in photos() if n != exclude]
    while total < size:
        for _, im in others:
            hom = view_homography(im.shape, rng, "neighbour", float(rng.uniform(0, 45)))
            scale = float(rng.uniform(0.6, 1.0))
            warped = cv2.warpPerspective(im, hom, (im.shape[1], im.shape[0]))
            small = cv2.resize(warped, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            _, d = extract_orb(np.asarray(small, dtype=np.uint8), n_features * 2, upright=UPRIGHT)
            chunks.append(d)
            total += len(d)
    return np.concatenate(chunks)[:size]


def quantiles(x: I64) -> str:
    q = np.percentile(x, [10, 25, 50, 75, 90])
    return "  ".join(f"p{p}={v:5.1f}" for p, v in zip((10, 25, 50, 75, 90), q, strict=True))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-features", type=int, default=500)
    ap.add_argument("--views", type=int, default=3, help="second views per photo and regime")
    ap.add_argument("--tilt-deg", type=float, default=45.0)
    ap.add_argument("--db-sizes", type=int, nargs="*", default=[10_000, 100_000])
    ap.add_argument("--upright", action="store_true")
    args = ap.parse_args(argv)
    global UPRIGHT
    UPRIGHT = args.upright
    rng = np.random.default_rng(args.seed)
    say: Callable[[str], None] = print

    kind = "upright ORB (angle 0)" if args.upright else "ORB"
    say(f"{kind} n_features={args.n_features}, plane at {STANDOFF_M} m, tilt {args.tilt_deg} deg, "
        f"{args.views} views per photo and regime, seed {args.seed}")  # fmt: skip
    results: dict[str, tuple[I64, I64]] = {}
    query_by_photo: dict[str, list[U8]] = {}
    for regime in ("revisit", "neighbour"):
        trues, sames = [], []
        for name, img in photos():
            for _ in range(args.views):
                hom = view_homography(img.shape, rng, regime, args.tilt_deg)
                t, s, q = correspondences(img, hom, args.n_features)
                trues.append(t)
                sames.append(s)
                if regime == "neighbour":
                    query_by_photo.setdefault(name, []).append(q)
        results[regime] = (np.concatenate(trues), np.concatenate(sames))

    unrelated: dict[int, I64] = {}
    for size in args.db_sizes:
        mins = []
        for name, qs in query_by_photo.items():
            q = np.concatenate(qs)
            sub = q[rng.choice(len(q), size=min(len(q), 300), replace=False)]
            db = unrelated_database(name, size, rng, args.n_features)
            mins.append(bf_min_distances(sub, db))
        unrelated[size] = np.concatenate(mins)

    say("\ndistributions (Hamming bits of 256):")
    for regime, (t, _) in results.items():
        say(f"  {regime:9s} true correspondence  n={len(t):5d}  {quantiles(t)}")
    t, s = results["neighbour"]
    say(f"  same-picture non-match (M~{args.n_features})  n={len(s):5d}  {quantiles(s)}")
    for size, u in unrelated.items():
        say(f"  unrelated non-match @ M={size:<7d}     n={len(u):5d}  {quantiles(u)}")

    say("\nP(distance <= T): true correspondences should be found (high), non-matches not (low);")
    say("sep@M = P(revisit true <= T) * (1 - P(unrelated@M <= T)): novelty share of a fresh picture")
    say("minus that of a revisit (the reward's contrast), larger is better")
    cols = [("revisit", results["revisit"][0]), ("neighbour", results["neighbour"][0])]
    cols += [("same-pic", results["neighbour"][1])]
    cols += [(f"unrel@{m // 1000}k", u) for m, u in unrelated.items()]
    say(
        "   T "
        + "".join(f"{c:>11s}" for c, _ in cols)
        + "".join(f"{f'sep@{m // 1000}k':>10s}" for m in unrelated)
    )
    best: dict[int, tuple[float, int]] = {}
    for th in THRESHOLDS:
        row = [float(np.mean(x <= th)) for _, x in cols]
        seps = [float(np.mean(results["revisit"][0] <= th) * np.mean(u > th)) for u in unrelated.values()]
        for m, sep in zip(unrelated, seps, strict=True):
            best[m] = max(best.get(m, (-1.0, 0)), (sep, th))
        say(f"  {th:3d}" + "".join(f"{v:11.3f}" for v in row) + "".join(f"{v:10.3f}" for v in seps))
    for m, (sep, th) in best.items():
        say(f"best threshold for a database of {m}: T = {th} (sep {sep:.3f})")


if __name__ == "__main__":
    main()
