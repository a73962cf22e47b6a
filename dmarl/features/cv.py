"""OpenCV edge of dmarl: binary feature extraction, image codecs, brute-force matching.

This is the only module of the package that imports ``cv2`` (ruff's ``banned-api`` keeps it
so). Everything here takes and returns numpy arrays; images are RGB ``uint8`` (H, W, 3)
everywhere in dmarl, and the RGB <-> BGR swap OpenCV needs happens only inside this module.

- :func:`extract_orb`: ORB = oriented FAST keypoints + rotated BRIEF descriptors, 256 bits
  (32 bytes) each, the BRIEF family the paper's novelty reward uses; ``upright=True`` keeps
  every descriptor at angle 0 (method ``orb-upright``).
- :func:`extract_sift`: SIFT (float, 128-D), for rebuilds (:mod:`dmarl.recon`), where it is
  several times cheaper than COLMAP's CPU extractor;
- :func:`extract_brief`: plain (unrotated) BRIEF-32 on the same keypoints; needs
  ``opencv-contrib-python-headless`` (``cv2.xfeatures2d``), which is optional: see
  :func:`available_methods` and :func:`extract_features`.
- :func:`encode_jpeg` / :func:`decode_jpeg`, :func:`encode_png` / :func:`decode_png`:
  picture codecs for recordings; undecodable bytes raise :class:`~dmarl.errors.RecordingError`.
- :func:`bf_min_distances`: ``cv2.BFMatcher(NORM_HAMMING)`` nearest distances, the baseline
  that :mod:`dmarl.features.novelty` is tested and benchmarked against.
- :func:`viridis`, :func:`put_text`, :func:`text_size`: the colour map and text of the
  coverage heatmaps (:mod:`dmarl.learning.heatmap`), drawn without matplotlib's import.

Imports: numpy, cv2, dmarl.errors.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator, Sequence
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt

from dmarl.errors import ConfigError, RecordingError

U8 = npt.NDArray[np.uint8]
F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]

FeatureMethod = Literal["orb", "orb-upright", "brief"]

DESCRIPTOR_BYTES = 32
"""Bytes per descriptor: 256-bit ORB / BRIEF-32."""
DESCRIPTOR_BITS = 8 * DESCRIPTOR_BYTES

NO_MATCH_DISTANCE = DESCRIPTOR_BITS + 1
"""What :func:`bf_min_distances` reports against an empty database: more than any distance."""

_JPEG_SOI = b"\xff\xd8\xff"
_JPEG_EOI = b"\xff\xd9"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"


# ----------------------------------------------------------------------------- features


def available_methods() -> tuple[FeatureMethod, ...]:
    """Feature methods this OpenCV build offers: ``orb``, ``orb-upright``; ``brief`` with contrib."""
    xf = getattr(cv2, "xfeatures2d", None)
    if xf is not None and hasattr(xf, "BriefDescriptorExtractor_create"):
        return ("orb", "orb-upright", "brief")
    return ("orb", "orb-upright")


def extract_features(image_rgb: U8, n_features: int, method: FeatureMethod = "orb") -> tuple[F32, U8]:
    """Keypoints and 256-bit descriptors of a picture by the named method (see module doc)."""
    if method == "orb":
        return extract_orb(image_rgb, n_features)
    if method == "orb-upright":
        return extract_orb(image_rgb, n_features, upright=True)
    if method == "brief":
        return extract_brief(image_rgb, n_features)
    raise ConfigError(f"unknown feature method {method!r}: expected one of {', '.join(available_methods())}")


def extract_orb(image_rgb: U8, n_features: int, *, upright: bool = False) -> tuple[F32, U8]:
    """ORB keypoints and descriptors of an RGB picture.

    Returns ``(keypoints, descriptors)``: keypoints float32 (N, 4) with columns x, y (pixels,
    origin at the top-left pixel's centre as OpenCV), size (pixels) and angle (degrees,
    0..360, OpenCV's convention); descriptors uint8 (N, 32), one 256-bit ORB descriptor per
    row. ``N <= n_features``, strongest keypoints first (by FAST/Harris response, ties kept in
    OpenCV's order). A featureless picture gives N = 0 with the same shapes. The result is a
    deterministic function of the pixels, ``n_features`` and ``upright``.

    ``upright=True`` skips ORB's orientation step: the same keypoints, each described at angle
    0 (ORB's learned BRIEF pattern, unrotated). For cameras that keep their heading, as the
    drones do, that removes orientation noise: a revisit's true correspondences move from a
    median of 40 to 24 bits (docs/features.md).
    """
    gray = _to_gray(image_rgb)
    orb = cv2.ORB.create(nfeatures=_check_n_features(n_features))
    if not upright:
        kps, desc = orb.detectAndCompute(gray, None)
        return _pack(kps, desc, n_features)
    kps = [
        cv2.KeyPoint(k.pt[0], k.pt[1], k.size, 0.0, k.response, k.octave, k.class_id)
        for k in orb.detect(gray, None)
    ]
    kps, desc = orb.compute(gray, kps)
    return _pack(kps, desc, n_features)


def extract_brief(image_rgb: U8, n_features: int) -> tuple[F32, U8]:
    """Plain BRIEF-32 (256-bit, not rotated) descriptors on ORB's keypoints.

    Same output as :func:`extract_orb`. Needs ``cv2.xfeatures2d`` (opencv-contrib); without it
    raises :class:`~dmarl.errors.ConfigError`. Plain BRIEF is not rotation invariant; the
    drones keep a fixed heading, which is where the paper used it.
    """
    if "brief" not in available_methods():
        raise ConfigError(
            "feature method 'brief' needs cv2.xfeatures2d (opencv-contrib-python-headless, which"
            " replaces opencv-python-headless); this OpenCV build offers: " + ", ".join(available_methods())
        )
    gray = _to_gray(image_rgb)
    detector = cv2.ORB.create(nfeatures=_check_n_features(n_features))
    kps = detector.detect(gray, None)
    brief = cv2.xfeatures2d.BriefDescriptorExtractor_create(DESCRIPTOR_BYTES)  # type: ignore[attr-defined]
    kps, desc = brief.compute(gray, kps)
    return _pack(kps, desc, n_features)


def extract_sift(image_rgb: U8, max_features: int = 0, contrast_threshold: float = 0.04) -> tuple[F32, F32]:
    """SIFT keypoints and descriptors of an RGB picture (OpenCV's implementation).

    Returns keypoints float32 (N, 4) as :func:`extract_orb` (x, y in OpenCV's pixel
    convention, size, angle in degrees) and descriptors float32 (N, 128) as OpenCV gives
    them (L2-normalised, clipped, scaled by 512). ``max_features`` 0 keeps every keypoint;
    ``contrast_threshold`` is OpenCV's (lower finds more, weaker features). Deterministic.
    Releases the GIL: pictures can be described on worker threads.
    """
    gray = _to_gray(image_rgb)
    if max_features < 0 or not contrast_threshold > 0:
        raise ValueError(f"bad SIFT settings: max_features {max_features}, contrast {contrast_threshold}")
    sift = cv2.SIFT.create(nfeatures=int(max_features), contrastThreshold=float(contrast_threshold))
    kps, desc = sift.detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 4), np.float32), np.zeros((0, 128), np.float32)
    keypoints = np.array([(k.pt[0], k.pt[1], k.size, k.angle) for k in kps], dtype=np.float32).reshape(-1, 4)
    return keypoints, np.ascontiguousarray(desc, dtype=np.float32).reshape(-1, 128)


_THREADS_LOCK = threading.Lock()
_THREADS_STATE = {"sections": 0, "saved": 0}
"""Open ``own_threads_only`` sections, and OpenCV's thread count before the first."""


@contextlib.contextmanager
def own_threads_only() -> Iterator[None]:
    """OpenCV's own worker threads off while the caller runs OpenCV on threads of its own
    (both at once oversubscribe the cores: measured on 18 pictures' SIFT on 2 threads,
    3.2 s wall and 6.2 s CPU instead of 4.2 s and 8.1 s). Nests; restores the setting. The
    setting is the process's: OpenCV work on other threads meanwhile runs on one thread."""
    with _THREADS_LOCK:
        if _THREADS_STATE["sections"] == 0:
            _THREADS_STATE["saved"] = cv2.getNumThreads()
            cv2.setNumThreads(1)
        _THREADS_STATE["sections"] += 1
    try:
        yield
    finally:
        with _THREADS_LOCK:
            _THREADS_STATE["sections"] -= 1
            if _THREADS_STATE["sections"] == 0:
                cv2.setNumThreads(_THREADS_STATE["saved"])


def _check_n_features(n_features: int) -> int:
    if isinstance(n_features, bool) or not isinstance(n_features, int | np.integer) or n_features < 1:
        raise ValueError(f"n_features must be a positive integer, got {n_features!r}")
    return int(n_features)


def _to_gray(image_rgb: U8) -> U8:
    img = np.asarray(image_rgb)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an RGB uint8 image of shape (H, W, 3), got {img.dtype} {img.shape}")
    return np.asarray(cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY), dtype=np.uint8)


def _pack(kps: Sequence[cv2.KeyPoint], desc: object, n_features: int) -> tuple[F32, U8]:
    """Keypoint table and descriptors, strongest first, at most ``n_features``."""
    if desc is None or len(kps) == 0:
        return np.zeros((0, 4), np.float32), np.zeros((0, DESCRIPTOR_BYTES), np.uint8)
    keypoints = np.array([(k.pt[0], k.pt[1], k.size, k.angle) for k in kps], dtype=np.float32).reshape(-1, 4)
    descriptors = np.ascontiguousarray(desc, dtype=np.uint8).reshape(-1, DESCRIPTOR_BYTES)
    order = np.argsort(-np.array([k.response for k in kps], dtype=np.float64), kind="stable")[:n_features]
    return np.ascontiguousarray(keypoints[order]), np.ascontiguousarray(descriptors[order])


# ----------------------------------------------------------------------------- codecs


def encode_jpeg(image_rgb: U8, quality: int) -> bytes:
    """JPEG bytes of an RGB uint8 picture at ``quality`` (1..100)."""
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"JPEG quality must be 1..100, got {quality}")
    return _encode(image_rgb, ".jpg", [cv2.IMWRITE_JPEG_QUALITY, int(quality)])


def decode_jpeg(data: bytes) -> U8:
    """RGB uint8 (H, W, 3) picture from JPEG bytes; anything else raises RecordingError."""
    raw = bytes(data)
    if not raw.startswith(_JPEG_SOI):
        raise RecordingError(f"picture is not JPEG: expected bytes starting FF D8 FF, found {_head(raw)}")
    if not raw.rstrip(b"\x00").endswith(_JPEG_EOI):
        raise RecordingError(f"JPEG picture of {len(raw)} bytes is truncated: no end-of-image marker FF D9")
    return _decode(raw, "JPEG")


def encode_png(image_rgb: U8) -> bytes:
    """Lossless PNG bytes of an RGB uint8 picture."""
    return _encode(image_rgb, ".png", [])


def viridis(values: npt.ArrayLike) -> U8:
    """RGB uint8 colours of values in [0, 1] (clipped) on OpenCV's viridis map, shape (..., 3)."""
    v = np.clip(np.nan_to_num(np.asarray(values, dtype=np.float64)), 0.0, 1.0)
    idx = np.round(v * 255).astype(np.uint8)
    bgr = cv2.applyColorMap(idx.reshape(-1, 1), cv2.COLORMAP_VIRIDIS).reshape(*v.shape, 3)
    return np.ascontiguousarray(bgr[..., ::-1])


def text_size(text: str, scale: float, thickness: int = 1) -> tuple[int, int, int]:
    """(width, height above the baseline, depth below it) in pixels of ``text`` drawn by
    :func:`put_text`."""
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    return int(w), int(h), int(base)


def put_text(
    image_rgb: U8,
    text: str,
    org: tuple[int, int],
    scale: float,
    rgb: tuple[int, int, int],
    thickness: int = 1,
) -> None:
    """Draw ``text`` in place, its baseline's left end at ``org`` = (x, y), antialiased."""
    colour = (int(rgb[0]), int(rgb[1]), int(rgb[2]))  # drawing is per channel: RGB in, RGB out
    font, aa = cv2.FONT_HERSHEY_SIMPLEX, cv2.LINE_AA
    cv2.putText(image_rgb, text, (int(org[0]), int(org[1])), font, scale, colour, thickness, aa)


def decode_png(data: bytes) -> U8:
    """RGB uint8 (H, W, 3) picture from PNG bytes; anything else raises RecordingError."""
    raw = bytes(data)
    if not raw.startswith(_PNG_SIGNATURE):
        raise RecordingError(
            f"picture is not PNG: expected the PNG signature 89 50 4E 47, found {_head(raw)}"
        )
    if not raw.endswith(_PNG_IEND):
        raise RecordingError(f"PNG picture of {len(raw)} bytes is truncated: no IEND chunk at its end")
    return _decode(raw, "PNG")


def _head(raw: bytes) -> str:
    return f"bytes {raw[:8].hex(' ').upper()}" if raw else "no bytes"


def _encode(image_rgb: U8, ext: str, params: list[int]) -> bytes:
    img = np.asarray(image_rgb)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an RGB uint8 image of shape (H, W, 3), got {img.dtype} {img.shape}")
    bgr = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(ext, bgr, params)
    if not ok:  # pragma: no cover - OpenCV fails only on impossible inputs rejected above
        raise ValueError(f"OpenCV could not encode a {img.shape} image as {ext}")
    return bytes(np.asarray(buf).tobytes())


def _decode(raw: bytes, kind: str) -> U8:
    try:
        bgr = cv2.imdecode(np.frombuffer(raw, dtype=np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as e:
        raise RecordingError(f"{kind} picture of {len(raw)} bytes cannot be decoded: {e.msg}") from None
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3:
        raise RecordingError(f"{kind} picture of {len(raw)} bytes cannot be decoded (corrupt data)")
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)


# ----------------------------------------------------------------------------- matching


def bf_min_distances(query: U8, db: U8) -> I64:
    """Hamming distance from each query descriptor to its nearest database descriptor.

    ``cv2.BFMatcher(cv2.NORM_HAMMING)`` with k = 1: the brute-force reference. ``query`` is
    uint8 (N, 32), ``db`` uint8 (M, 32); returns int64 (N,). Against an empty database every
    distance is :data:`NO_MATCH_DISTANCE` (257), so ``> threshold`` calls every query new.
    """
    q = _check_descriptors(query, "query")
    d = _check_descriptors(db, "db")
    out = np.full(len(q), NO_MATCH_DISTANCE, dtype=np.int64)
    if len(q) == 0 or len(d) == 0:
        return out
    matches = cv2.BFMatcher(cv2.NORM_HAMMING).match(q, d)
    for m in matches:
        out[m.queryIdx] = round(m.distance)
    return out


def _check_descriptors(desc: U8, name: str) -> U8:
    a = np.asarray(desc)
    if a.dtype != np.uint8 or a.ndim != 2 or a.shape[1] != DESCRIPTOR_BYTES:
        raise ValueError(f"{name}: expected uint8 descriptors of shape (N, 32), got {a.dtype} {a.shape}")
    return np.ascontiguousarray(a)
