"""Deterministic, non-repeating textures cut from the photographs bundled with scikit-image.

Role: turn a ``SceneConfig`` and a seed into one texture image per visible box face and one
for the ground. COLMAP places a picture one period wrong on a periodic texture, so nothing
here tiles: every photo is cut into a grid of disjoint landscape "pieces", each box face
gets its own piece, and a piece used a second time (only when a scene has more faces than
pieces) is mirrored, which changes every ORB/SIFT descriptor it yields. The ground is a
Voronoi mosaic of the remaining pieces (random rotation, scale and tint per tile) blended
with a seeded, non-periodic grain so that the wide ground still has fine detail.

Only photos whose files ship inside the scikit-image wheel are used (``skimage/data/*``);
each file is checked on disk and read from there with imageio (which is what scikit-image's
loader calls, through skimage.io), so pooch never downloads anything.
Photos with repeated structure (brick, coins, text, chessboard), near-blank or smooth ones
(cell, clock, retina, hubble_deep_field) and the right half of the motorcycle stereo pair
(the same scene as the left) are left out on purpose.

On purpose, and only where a scene asks for it (``BoxSpec.texture``, ``SceneConfig.
ground_texture``), a box can be a plain painted wall, or brickwork that repeats one brick
(features that repeat: only the first picture of it is new), and the ground smooth
concrete: scenes whose value is uneven (the ``patchy`` preset).

Imports: numpy, skimage.data (its folder only), imageio (photos only), dmarl.config,
dmarl.errors.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import numpy.typing as npt

from dmarl.config import SceneConfig
from dmarl.errors import DmarlError

U8 = npt.NDArray[np.uint8]
F32 = npt.NDArray[np.float32]

BOX_FACES: tuple[str, ...] = ("+x", "-x", "+y", "-y", "+z", "-z")
"""Faces of one box, named by outward normal; the index is ``2 * axis + (normal < 0)``."""

FLAT_GREY = 128
"""Grey level of every surface of a featureless scene."""

MAX_TEXTURE_SIDE = 4096
"""Largest side of one texture image, pixels (bounds memory for big faces)."""

MAX_GROUND_SIDE = 2048
"""Largest side of the ground texture, pixels. The unique photo content is finite (a few
megapixels), so a finer ground would only hold upsampled pixels."""

NEAR_GROUND_M = 2.0
"""Ground tiles are small (sharp) up to about this far beyond the object's footprint,
where the drones look, and grow beyond it."""

_SEED_TAG = 0x7E87
"""Domain tag mixed into the seed so texture randomness never aliases other streams."""


@dataclass(frozen=True)
class PhotoSource:
    name: str
    """Short name of the photo."""
    loader: str
    """Function of ``skimage.data`` that returns it (the same array ``load_photo`` reads)."""
    files: tuple[str, ...]
    """Files the loader reads from the ``skimage/data`` folder (all must be present)."""
    tier: int
    """1 = feature-rich photo for box faces; 2 = used on the ground only."""


PHOTO_SOURCES: tuple[PhotoSource, ...] = (
    PhotoSource("astronaut", "astronaut", ("astronaut.png",), 1),
    PhotoSource("coffee", "coffee", ("coffee.png",), 1),
    PhotoSource("chelsea", "chelsea", ("chelsea.png",), 1),
    PhotoSource("rocket", "rocket", ("rocket.jpg",), 1),
    PhotoSource("ihc", "immunohistochemistry", ("ihc.png",), 1),
    PhotoSource("camera", "camera", ("camera.png",), 2),
    PhotoSource(
        "motorcycle",
        "stereo_motorcycle",
        ("motorcycle_left.png", "motorcycle_right.png", "motorcycle_disp.npz"),
        1,
    ),
    PhotoSource("grass", "grass", ("grass.png",), 2),
    PhotoSource("gravel", "gravel", ("gravel.png",), 2),
    PhotoSource("moon", "moon", ("moon.png",), 2),
)
"""The photos used, in a fixed order (the seed shuffles their use, not this list)."""


@dataclass(frozen=True, eq=False)
class Texture:
    image: U8
    """(h, w, 3) RGB image; row 0 is the surface's top edge and column 0 its left edge as
    a viewer in front of the surface sees it."""
    origin: str
    """Where the pixels came from (photo, piece, transform), for docs and debugging."""


@dataclass(frozen=True, eq=False)
class SceneTextures:
    faces: Mapping[tuple[int, str], Texture]
    """Texture of each visible box face, keyed by (box index, box face in ``BOX_FACES``).
    Faces covered everywhere (e.g. bottoms resting on the ground) have none."""
    ground: Texture
    """The ground square; row 0 at y = +side/2, column 0 at x = -side/2."""
    face_px_per_m: float
    """Resolution of the box-face textures, pixels per metre."""
    ground_px_per_m: float
    """Resolution of the ground texture, pixels per metre."""


@dataclass(frozen=True)
class TextureSurface:
    key: tuple[int, str]
    """(box index, box face)."""
    width_m: float
    """Extent along the texture's columns (the viewer's right), metres."""
    height_m: float
    """Extent along the texture's rows (the viewer's down), metres."""


def box_face_extent_m(size: tuple[float, float, float], face: str) -> tuple[float, float]:
    """(width, height) of a box face in texture orientation: vertical faces are
    horizontal-edge x box-height; top and bottom faces are size_x x size_y."""
    sx, sy, sz = size
    if face in ("+x", "-x"):
        return sy, sz
    if face in ("+y", "-y"):
        return sx, sz
    return sx, sy


def _face_hidden(scene: SceneConfig, i: int, face: str, probes: int = 9) -> bool:
    """Whether box ``i``'s face is covered everywhere (by the ground or other boxes),
    judged on a probes x probes grid of points just outside the face."""
    c = np.array([b.center for b in scene.boxes], dtype=np.float64)
    h = np.array([b.size for b in scene.boxes], dtype=np.float64) / 2
    lo, hi = c - h, c + h
    k = "xyz".index(face[1])
    sign = 1.0 if face[0] == "+" else -1.0
    a, b = [x for x in range(3) if x != k]
    f = (np.arange(probes) + 0.5) / probes
    ga, gb = np.meshgrid(lo[i, a] + f * (hi[i, a] - lo[i, a]), lo[i, b] + f * (hi[i, b] - lo[i, b]))
    pts = np.zeros((ga.size, 3))
    pts[:, a], pts[:, b] = ga.ravel(), gb.ravel()
    pts[:, k] = (hi[i, k] if sign > 0 else lo[i, k]) + sign * 1e-6
    inside = np.any(np.all((pts[:, None] >= lo[None]) & (pts[:, None] <= hi[None]), axis=2), axis=1)
    return bool((inside | (pts[:, 2] < 0)).all())


def texture_surfaces(scene: SceneConfig) -> list[TextureSurface]:
    """The box faces that get a texture: all but those covered everywhere (bottoms on the
    ground or on another box, faces pressed against another box)."""
    out: list[TextureSurface] = []
    for i, box in enumerate(scene.boxes):
        for face in BOX_FACES:
            if _face_hidden(scene, i, face):
                continue
            w, h = box_face_extent_m(box.size, face)
            out.append(TextureSurface((i, face), w, h))
    return out


def available_photos() -> tuple[PhotoSource, ...]:
    """The sources whose files are present in the installed scikit-image."""
    import skimage.data

    folder = Path(skimage.data.__file__).parent
    return tuple(s for s in PHOTO_SOURCES if all((folder / f).is_file() for f in s.files))


@functools.cache
def load_photo(name: str) -> U8:
    """A bundled photo as read-only (h, w, 3) uint8 RGB (grey photos are replicated)."""
    sources = {s.name: s for s in available_photos()}
    if name not in sources:
        raise DmarlError(
            f"photo {name!r} is not available in the installed scikit-image: "
            f"expected one of {', '.join(sources) or '(none found)'}"
        )
    src = sources[name]
    # the file as scikit-image's own loader reads it (skimage.data.<loader>() is
    # skimage.io.imread of the file, which is imageio's; the same arrays, tested), without
    # the 0.2 s skimage.io takes to import
    import imageio.v3 as iio
    import skimage.data

    img = np.asarray(iio.imread(Path(skimage.data.__file__).parent / src.files[0]))
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = img[:, :, :3]
    out = np.ascontiguousarray(img, dtype=np.uint8)
    out.setflags(write=False)
    return out


# ----------------------------------------------------------------------------- pieces


@dataclass(frozen=True)
class _Piece:
    photo: str
    index: int
    count: int
    tier: int
    rows: tuple[int, int]
    cols: tuple[int, int]

    def pixels(self) -> U8:
        img = load_photo(self.photo)
        return img[self.rows[0] : self.rows[1], self.cols[0] : self.cols[1]]

    @property
    def shape(self) -> tuple[int, int]:
        return self.rows[1] - self.rows[0], self.cols[1] - self.cols[0]

    def label(self) -> str:
        return f"{self.photo} piece {self.index + 1}/{self.count}"


PIECE_PX = 90_000
"""About how many pixels one piece holds (a photo of 512 x 512 gives two)."""
PIECE_ASPECT = 1.6
"""Preferred width / height of a piece: most faces are landscape, so photos stay upright."""


def _pieces(sources: tuple[PhotoSource, ...]) -> list[_Piece]:
    """Cut every photo into a grid of disjoint landscape pieces."""
    out: list[_Piece] = []
    for src in sources:
        h, w = load_photo(src.name).shape[:2]
        target = max(1.0, h * w / PIECE_PX)

        def cost(g: tuple[int, int], h: int = h, w: int = w, target: float = target) -> float:
            aspect = (w / g[1]) / (h / g[0])
            return abs(math.log(aspect / PIECE_ASPECT)) + 0.5 * abs(math.log(g[0] * g[1] / target))

        nr, nc = min(((r, c) for r in range(1, 5) for c in range(1, 5)), key=cost)
        re = np.linspace(0, h, nr + 1).round().astype(int)
        ce = np.linspace(0, w, nc + 1).round().astype(int)
        for i in range(nr):
            for j in range(nc):
                rows, cols = (int(re[i]), int(re[i + 1])), (int(ce[j]), int(ce[j + 1]))
                out.append(_Piece(src.name, i * nc + j, nr * nc, src.tier, rows, cols))
    return out


# ----------------------------------------------------------------------------- resampling


def _box_blur(img: F32, ky: int, kx: int) -> F32:
    """Separable box filter (prefilter before shrinking, so textures do not alias)."""
    for axis, k in ((0, ky), (1, kx)):
        if k <= 1:
            continue
        pad = [(0, 0)] * img.ndim
        pad[axis] = (k // 2, k - 1 - k // 2)
        padded = np.pad(img, pad, mode="edge")
        c = np.cumsum(padded, axis=axis, dtype=np.float64)
        zero = np.zeros_like(np.take(c, [0], axis=axis))
        c = np.concatenate([zero, c], axis=axis)
        n = img.shape[axis]
        hi = np.take(c, np.arange(k, k + n), axis=axis)
        lo = np.take(c, np.arange(0, n), axis=axis)
        img = ((hi - lo) / k).astype(np.float32)
    return img


def _lerp_axis(img: F32, pos: npt.NDArray[np.floating[Any]], axis: int) -> F32:
    """Linear interpolation of ``img`` at fractional indices ``pos`` along ``axis``."""
    n = img.shape[axis]
    p = np.clip(pos, 0, n - 1)
    i0 = np.floor(p).astype(np.intp)
    i1 = np.minimum(i0 + 1, n - 1)
    f = (p - i0).astype(np.float32)
    shape = [1] * img.ndim
    shape[axis] = len(pos)
    f = f.reshape(shape)
    a = np.take(img, i0, axis=axis)
    b = np.take(img, i1, axis=axis)
    out: F32 = (a + (b - a) * f).astype(np.float32)
    return out


def _resample_window(
    src: F32, y0: float, x0: float, win_h: float, win_w: float, out_h: int, out_w: int
) -> F32:
    """Bilinear resampling of the window [y0, y0+win_h) x [x0, x0+win_w) of ``src`` to
    (out_h, out_w), box-prefiltered when it shrinks."""
    ky, kx = int(win_h / out_h), int(win_w / out_w)
    if ky > 1 or kx > 1:
        src = _box_blur(src, ky, kx)
    ys = y0 + (np.arange(out_h) + 0.5) * (win_h / out_h) - 0.5
    xs = x0 + (np.arange(out_w) + 0.5) * (win_w / out_w) - 0.5
    iy0, iy1 = int(max(0, np.floor(ys.min()))), int(min(src.shape[0], np.ceil(ys.max()) + 1))
    ix0, ix1 = int(max(0, np.floor(xs.min()))), int(min(src.shape[1], np.ceil(xs.max()) + 1))
    sub = src[iy0:iy1, ix0:ix1]
    return _lerp_axis(_lerp_axis(sub, ys - iy0, 0), xs - ix0, 1)


def _colour_jitter(img: F32, rng: np.random.Generator, grey_source: bool) -> F32:
    """Per-surface colour shift: channel gains (a tint for grey photos) and a brightness."""
    if grey_source:
        gains = rng.uniform(0.75, 1.1, size=3)
        gains *= 1.0 / max(float(gains.max()), 1e-6) * rng.uniform(0.85, 1.1)
    else:
        gains = rng.uniform(0.88, 1.12, size=3)
    offset = rng.uniform(-12.0, 12.0)
    return (img * gains.astype(np.float32) + np.float32(offset)).astype(np.float32)


def _to_u8(img: npt.NDArray[np.floating[Any]]) -> U8:
    out: U8 = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return out


def _is_grey(name: str) -> bool:
    img = load_photo(name)
    return bool(np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 1], img[..., 2]))


# ----------------------------------------------------------------------------- faces

TURN_GAIN = 1.5
"""A piece is turned 90 degrees for a face only if that needs this much less upsampling
(an upright photo looks more natural)."""


def _face_texture(
    piece: _Piece, mirrored: bool, surf: TextureSurface, px_per_m: float, rng: np.random.Generator
) -> Texture:
    out_w = int(np.clip(round(surf.width_m * px_per_m), 2, MAX_TEXTURE_SIDE))
    out_h = int(np.clip(round(surf.height_m * px_per_m), 2, MAX_TEXTURE_SIDE))
    src = piece.pixels().astype(np.float32)
    # Turn the strip to the orientation that needs the least upsampling for this face.
    ph, pw = src.shape[:2]
    turn = min(ph / out_h, pw / out_w) * TURN_GAIN < min(pw / out_h, ph / out_w)
    if turn:
        src = np.rot90(src, k=1 if rng.random() < 0.5 else 3)
        ph, pw = pw, ph
    aspect = out_w / out_h
    win_h, win_w = (ph, ph * aspect) if pw / ph > aspect else (pw / aspect, pw)
    zoom = rng.uniform(0.8, 1.0)
    win_h, win_w = win_h * zoom, win_w * zoom
    y0, x0 = rng.uniform(0, ph - win_h), rng.uniform(0, pw - win_w)
    img = _resample_window(src, y0, x0, win_h, win_w, out_h, out_w)
    # Only a second use is mirrored: first uses are disjoint already, and a mirror image
    # shares no ORB/SIFT descriptor with the original.
    flip = mirrored
    if flip:
        img = img[:, ::-1]
    img = _colour_jitter(img, rng, _is_grey(piece.photo))
    how = [piece.label()]
    if turn:
        how.append("turned 90")
    if flip:
        how.append("mirrored (second use)")
    return Texture(_to_u8(img), ", ".join(how))


def _assign_faces(
    surfaces: list[TextureSurface], pieces: list[_Piece], px_per_m: float, rng: np.random.Generator
) -> tuple[dict[tuple[int, str], tuple[_Piece, bool]], list[tuple[_Piece, bool]]]:
    """Give each face its own piece (largest faces first, tier-1 photos first); returns the
    assignment and the (piece, mirrored) pairs left for the ground."""
    unused: list[tuple[_Piece, bool]] = [(p, False) for p in pieces]
    order = sorted(surfaces, key=lambda s: -s.width_m * s.height_m)
    chosen: dict[tuple[int, str], tuple[_Piece, bool]] = {}
    round_no = 0
    for surf in order:
        if not unused:
            round_no += 1
            unused = [(p, round_no % 2 == 1) for p in pieces]
        best_tier = min(p.tier for p, _ in unused)
        cands = [i for i, (p, _) in enumerate(unused) if p.tier == best_tier]
        w_px, h_px = surf.width_m * px_per_m, surf.height_m * px_per_m

        def fit(
            i: int, w_px: float = w_px, h_px: float = h_px, pool: list[tuple[_Piece, bool]] = unused
        ) -> float:
            ph, pw = pool[i][0].shape
            return max(min(ph / h_px, pw / w_px), min(pw / h_px, ph / w_px) / TURN_GAIN)

        cands.sort(key=lambda i: -fit(i))
        pick = cands[int(rng.integers(0, min(3, len(cands))))]
        chosen[surf.key] = unused.pop(pick)
    return chosen, unused


# ----------------------------------------------------------------------------- ground


def _mosaic_seeds(rng: np.random.Generator, k: int, r0: float, res: int = 128, iterations: int = 4) -> F32:
    """k tile centres in the unit square, denser near the centre: density
    (1 + (r / r0)^2)^-1.5 with r0 in units of the side, spread by weighted Lloyd steps."""
    g = (np.arange(res, dtype=np.float32) + 0.5) / res
    gy, gx = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([gy.ravel(), gx.ravel()], axis=1)
    r2 = ((pts - 0.5) ** 2).sum(axis=1) / np.float32(r0 * r0)
    # q^1.5 as q * sqrt(q) in float64, rounded once to float32: only exactly rounded
    # operations, so every CPU gets the same bits (numpy's float32 power is AVX-512 code on
    # some CPUs and libm's powf on others, and their last bits differ: docs/world.md, "The
    # same pictures on every CPU")
    q = (np.float32(1.0) + r2).astype(np.float64)
    dens = np.float32(1.0) / (q * np.sqrt(q)).astype(np.float32)
    seeds = pts[rng.choice(len(pts), size=k, replace=False, p=dens / dens.sum())].copy()
    seeds += rng.uniform(-0.5 / res, 0.5 / res, size=seeds.shape).astype(np.float32)
    for _ in range(iterations):
        lab = np.argmin(((pts[:, None, :] - seeds[None]) ** 2).sum(-1), axis=1)
        for j in range(k):
            m = lab == j
            if m.any():
                w = dens[m]
                seeds[j] = (pts[m] * w[:, None]).sum(axis=0) / w.sum()
    out: F32 = seeds.astype(np.float32)
    return out


def _value_noise(rng: np.random.Generator, n: int, cell_px: float) -> F32:
    """Smooth non-periodic noise: a random lattice every ``cell_px`` pixels, interpolated."""
    m = int(np.ceil(n / cell_px)) + 2
    lattice = rng.standard_normal((m, m)).astype(np.float32)
    pos = (np.arange(n) + 0.5) / cell_px
    return _lerp_axis(_lerp_axis(lattice, pos, 0), pos, 1)


def _grain(rng: np.random.Generator, n: int) -> F32:
    """Multi-octave grain in about [-1, 1] (unit standard deviation before clipping)."""
    total = np.zeros((n, n), dtype=np.float32)
    for cell, amp in ((1.5, 0.7), (3.0, 0.8), (6.0, 0.6), (12.0, 0.4), (30.0, 0.3)):
        total += np.float32(amp) * _value_noise(rng, n, cell)
    total /= np.float32(max(float(total.std()), 1e-6))
    return np.clip(total, -2.5, 2.5) / np.float32(2.5)


def _ground_side(cfg: SceneConfig, px_per_m: float) -> int:
    """The ground texture's side in pixels."""
    return int(np.clip(round(cfg.ground_size_m * px_per_m), 8, MAX_GROUND_SIDE))


def _ground_texture(
    cfg: SceneConfig, tiles: list[tuple[_Piece, bool]], px_per_m: float, rng: np.random.Generator
) -> Texture:
    n = _ground_side(cfg, px_per_m)
    k = len(tiles)
    c = np.array([bx.center for bx in cfg.boxes])
    h = np.array([bx.size for bx in cfg.boxes]) / 2
    reach = float(np.abs(np.concatenate([c - h, c + h])[:, :2]).max()) + NEAR_GROUND_M
    seeds = _mosaic_seeds(rng, k, reach / cfg.ground_size_m) * n
    ys = np.arange(n, dtype=np.float32) + 0.5
    xs = np.arange(n, dtype=np.float32) + 0.5
    labels = np.empty((n, n), dtype=np.int16)
    dist = np.empty((n, n), dtype=np.float32)
    step = max(1, 2_000_000 // (n * k))
    for r0 in range(0, n, step):
        yy = ys[r0 : r0 + step, None, None]
        d2 = (yy - seeds[None, None, :, 0]) ** 2 + (xs[None, :, None] - seeds[None, None, :, 1]) ** 2
        lab = np.argmin(d2, axis=2)
        labels[r0 : r0 + step] = lab
        dist[r0 : r0 + step] = np.sqrt(np.take_along_axis(d2, lab[..., None], axis=2)[..., 0])
    out = np.empty((n, n, 3), dtype=np.float32)
    flat_out = out.reshape(-1, 3)
    # each tile's pixels in row-major order (what np.nonzero(labels == j) gives), from one
    # stable sort instead of a pass over the whole ground per tile
    order = np.argsort(labels.ravel(), kind="stable")
    ends = np.cumsum(np.bincount(labels.ravel(), minlength=k))
    origins: list[str] = []
    for j, (piece, mirrored) in enumerate(tiles):
        flat = order[(ends[j - 1] if j else 0) : ends[j]]
        if len(flat) == 0:
            continue
        rr, cc = flat // n, flat % n
        src = piece.pixels().astype(np.float32)
        if mirrored:
            src = src[:, ::-1]
        src = _colour_jitter(src, rng, _is_grey(piece.photo))
        ph, pw = src.shape[:2]
        radius = float(dist.ravel()[flat].max()) + 1.0
        scale = (min(ph, pw) / 2 - 1.5) / radius  # source pixels per ground pixel
        theta = rng.uniform(0, 2 * np.pi)
        cos_t, sin_t = math.cos(theta), math.sin(theta)  # libm, not numpy's CPU-specific kernels
        dy, dx = rr + 0.5 - seeds[j, 0], cc + 0.5 - seeds[j, 1]
        sy = (ph / 2 - 0.5) + scale * (cos_t * dy - sin_t * dx)
        sx = (pw / 2 - 0.5) + scale * (sin_t * dy + cos_t * dx)
        if scale > 1.5:  # shrinking the piece: prefilter against aliasing
            kk = int(scale)
            src = _box_blur(src, kk, kk)
        y0 = np.clip(np.floor(sy).astype(np.intp), 0, ph - 2)
        x0 = np.clip(np.floor(sx).astype(np.intp), 0, pw - 2)
        fy = np.clip(sy - y0, 0, 1).astype(np.float32)[:, None]
        fx = np.clip(sx - x0, 0, 1).astype(np.float32)[:, None]
        # the four neighbours by flat index (np.take: faster than indexing by row and column)
        rows = np.ascontiguousarray(src).reshape(-1, 3)
        i00 = y0 * pw + x0
        a, b = np.take(rows, i00, axis=0), np.take(rows, i00 + 1, axis=0)
        top = a + (b - a) * fx
        a, b = np.take(rows, i00 + pw, axis=0), np.take(rows, i00 + pw + 1, axis=0)
        bot = a + (b - a) * fx
        flat_out[flat] = top + (bot - top) * fy
        origins.append(piece.label() + (" mirrored" if mirrored else ""))
    grain = _grain(rng, n)
    out *= (1.0 + GRAIN_AMPLITUDE * grain)[:, :, None]
    return Texture(_to_u8(out), "mosaic of " + "; ".join(origins) + " x seeded grain")


# ----------------------------------------------------------------------------- plain and bricks

PLAIN_GREY = 172
"""Grey level of a plain wall."""

BRICK_M = (0.24, 0.09)
"""A brick's visible (width, height), metres, with ``MORTAR_M`` of mortar around it."""

MORTAR_M = 0.012


def _smooth_shade(h: int, w: int) -> F32:
    """A gentle vertical gradient (weathering), too smooth to hold a corner."""
    return np.linspace(0.94, 1.04, h, dtype=np.float32)[:, None] * np.ones((1, w), np.float32)


def _plain_texture(surf: TextureSurface, px_per_m: float) -> Texture:
    h = int(np.clip(round(surf.height_m * px_per_m), 2, MAX_TEXTURE_SIDE))
    w = int(np.clip(round(surf.width_m * px_per_m), 2, MAX_TEXTURE_SIDE))
    img = (PLAIN_GREY * _smooth_shade(h, w))[:, :, None] * np.array([1.0, 0.98, 0.94], np.float32)
    return Texture(_to_u8(img), "plain painted wall")


def _brick_texture(surf: TextureSurface, px_per_m: float) -> Texture:
    """Running-bond brickwork: every brick the same, so its features repeat across the wall."""
    h = int(np.clip(round(surf.height_m * px_per_m), 2, MAX_TEXTURE_SIDE))
    w = int(np.clip(round(surf.width_m * px_per_m), 2, MAX_TEXTURE_SIDE))
    bw, bh = BRICK_M[0] + MORTAR_M, BRICK_M[1] + MORTAR_M
    y = (np.arange(h, dtype=np.float32) + 0.5) / px_per_m
    x = (np.arange(w, dtype=np.float32) + 0.5) / px_per_m
    course = np.floor(y / bh)
    shift = (course % 2) * (bw / 2)
    u = np.mod(x[None, :] + shift[:, None], bw)
    v = np.mod(y, bh)[:, None] * np.ones((1, w), np.float32)
    mortar = (u < MORTAR_M) | (v < MORTAR_M)
    brick = np.array([150.0, 72.0, 52.0], np.float32)
    joint = np.array([205.0, 200.0, 190.0], np.float32)
    img = np.where(mortar[:, :, None], joint, brick) * _smooth_shade(h, w)[:, :, None]
    return Texture(_to_u8(img), "running-bond bricks (one brick repeated)")


def _concrete(n: int, seed: int) -> Texture:
    """Smooth concrete: low-frequency value noise only (no corners for a detector)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed % 2**64, _SEED_TAG, 1]))
    shade = 1.0 + 0.04 * _value_noise(rng, n, n / 3.0)
    img = (150.0 * shade)[:, :, None] * np.array([1.0, 1.0, 0.97], np.float32)
    return Texture(_to_u8(img), "plain concrete")


# ----------------------------------------------------------------------------- public


GRAIN_AMPLITUDE = 0.2
"""Relative strength of the ground's fine grain (multiplies the mosaic by 1 +- this)."""

MIN_GROUND_TILES = 12
"""The ground mosaic has at least this many tiles; when the pieces left after the box faces
are fewer, mirrored second uses of face pieces fill it up (a mirror image shares no
ORB/SIFT descriptor with the original)."""


@functools.lru_cache(maxsize=4)
def build_textures(scene: SceneConfig, seed: int) -> SceneTextures:
    """All textures of a scene, a pure function of (scene config, seed).

    Results are cached (the last few scenes): they are read-only, so sharing is safe, and a
    mission or test suite that rebuilds its scene does not redo the work."""
    surfaces = texture_surfaces(scene)
    face_px = float(scene.texture_px_per_m)
    ground_px = float(min(face_px / 2, MAX_GROUND_SIDE / scene.ground_size_m))
    if scene.featureless:
        flat = np.full((2, 2, 3), FLAT_GREY, dtype=np.uint8)
        flat.setflags(write=False)
        tex = Texture(flat, "flat grey (featureless scene)")
        return SceneTextures(MappingProxyType({s.key: tex for s in surfaces}), tex, face_px, ground_px)
    sources = available_photos()
    if not any(s.tier == 1 for s in sources):
        folder = "skimage/data"
        raise DmarlError(
            f"no bundled photos found in the installed scikit-image ({folder}): expected "
            f"files such as {', '.join(s.files[0] for s in PHOTO_SOURCES[:4])}"
        )
    rng = np.random.default_rng(np.random.SeedSequence([seed % 2**64, _SEED_TAG]))
    pieces = _pieces(sources)
    order = rng.permutation(len(pieces))
    pieces = [pieces[i] for i in order]
    chosen, left = _assign_faces(surfaces, pieces, face_px, rng)
    faces: dict[tuple[int, str], Texture] = {}
    for surf in surfaces:  # fixed order, so every face's rng draws are reproducible
        piece, mirrored = chosen[surf.key]
        faces[surf.key] = _face_texture(piece, mirrored, surf, face_px, rng)
    used = [chosen[s.key] for s in surfaces]
    while len(left) < MIN_GROUND_TILES:
        p, m = used[len(left) % len(used)]
        left.append((p, not m))
    # the mosaic is the rng's last draw: a plain ground skips it and changes no other texture
    ground = None if scene.ground_texture == "plain" else _ground_texture(scene, left, ground_px, rng)
    # Plain and brick surfaces replace photo ones after every draw above, so the photo
    # faces of a scene come out the same whatever its other boxes are covered with.
    for surf in surfaces:
        kind = scene.boxes[surf.key[0]].texture
        if kind != "photo":
            faces[surf.key] = (
                _plain_texture(surf, face_px) if kind == "plain" else _brick_texture(surf, face_px)
            )
    if ground is None:
        ground = _concrete(_ground_side(scene, ground_px), seed)
    for t in [*faces.values(), ground]:
        t.image.setflags(write=False)
    return SceneTextures(MappingProxyType(faces), ground, face_px, ground_px)
