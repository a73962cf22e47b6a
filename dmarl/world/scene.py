"""The simulated object: axis-aligned textured boxes on a textured square ground.

Role: ``build_scene(cfg)`` turns a mission config into a ``Scene`` holding the boxes, their
textures (``dmarl.world.textures``, built on first use), the object's four faces and the
true surface used to score reconstructions. Pure geometry, no I/O.

Frames (world: metres, Z up, ground z = 0):
- The object's faces are the four vertical faces of the bounding box of all boxes, named by
  outward normal ``+x``, ``-x``, ``+y``, ``-y``. ``FaceFrame.right`` is the right of a
  viewer facing the face (``cross(-normal, up)``), ``up`` is +z.
- Every box face is textured with column direction ``right`` and row direction ``-up``
  of its own viewer (vertical faces as above; top faces: right = +x, up = +y; bottom faces:
  right = +x, up = -y; the ground like a top face), so no photo appears mirror-imaged
  unless the texture mapping mirrored it on purpose.
- The true surface is the exposed surface of the union of the boxes: faces (or parts)
  covered by another box or resting on the ground are excluded. It is stored exactly as a
  set of axis-aligned rectangles, which makes ``sample_surface`` and
  ``distance_to_surface`` exact.

Imports: numpy, dmarl.config, dmarl.errors, dmarl.world.textures.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from dmarl.config import FACES, MissionConfig, SceneConfig
from dmarl.errors import ConfigError
from dmarl.world.textures import BOX_FACES, SceneTextures, build_textures

F64 = npt.NDArray[np.float64]

MAX_SAMPLES = 20_000_000
"""``sample_surface`` refuses to return more points than this (memory guard)."""

_EPS = 1e-7


@dataclass(frozen=True)
class SurfaceAxes:
    normal: F64
    """Outward unit normal."""
    right: F64
    """Unit vector along texture columns (the viewer's right)."""
    down: F64
    """Unit vector along texture rows (the viewer's down)."""


def surface_axes(face: str) -> SurfaceAxes:
    """Axes of a box face (``+x`` .. ``-z``) or of the ground (``ground``)."""
    z = np.array([0.0, 0.0, 1.0])
    y = np.array([0.0, 1.0, 0.0])
    if face in ("+z", "ground"):
        normal, up = z, y
    elif face == "-z":
        normal, up = -z, -y
    elif face in BOX_FACES:
        normal, up = _normal(face), z
    else:
        raise ConfigError(f"unknown surface {face!r}: expected one of {', '.join(BOX_FACES)}, ground")
    right = np.cross(-normal, up)
    return SurfaceAxes(normal, right, -up)


def _normal(face: str) -> F64:
    axis = "xyz".index(face[1])
    n = np.zeros(3)
    n[axis] = 1.0 if face[0] == "+" else -1.0
    return n


def check_face(face: str) -> str:
    """``face`` if it is one of the object's faces, else a ConfigError."""
    if face not in FACES:
        raise ConfigError(f"unknown face {face!r}: expected one of {', '.join(FACES)}")
    return face


@dataclass(frozen=True)
class FaceFrame:
    face: str
    """Face name (``+x``, ``-x``, ``+y``, ``-y``)."""
    center: F64
    """Centre of the face rectangle, on the face plane, world metres."""
    normal: F64
    """Outward unit normal (horizontal)."""
    right: F64
    """Unit vector to the right of a viewer facing the face."""
    up: F64
    """+z."""
    width_m: float
    """Horizontal extent of the face, metres."""
    height_m: float
    """Vertical extent of the face (bounding box bottom to top), metres."""


@dataclass(frozen=True, eq=False)
class Scene:
    config: SceneConfig
    """The scene part of the mission config."""
    seed: int
    """Seed the textures were built from."""
    box_lo: F64
    """(B, 3) minimum corners of the boxes."""
    box_hi: F64
    """(B, 3) maximum corners of the boxes."""
    rect_lo: F64
    """(R, 3) minimum corners of the exposed-surface rectangles (flat along one axis)."""
    rect_hi: F64
    """(R, 3) maximum corners of the exposed-surface rectangles."""
    rect_axis: npt.NDArray[np.int64]
    """(R,) axis (0, 1, 2) each rectangle is flat along."""
    rect_label: npt.NDArray[np.str_]
    """(R,) object face of each rectangle: +x, -x, +y, -y, top, bottom or ground."""
    _textures: SceneTextures | None = field(default=None, repr=False)
    """The textures once built (``textures`` builds them on first use)."""

    @property
    def textures(self) -> SceneTextures:
        """Box-face and ground textures, built on first use (about 2 s for a preset's
        scene): geometry alone (poses, scoring, a view store that holds every render)
        never needs them."""
        if self._textures is None:
            object.__setattr__(self, "_textures", build_textures(self.config, self.seed))
        assert self._textures is not None
        return self._textures

    def with_textures(self, textures: SceneTextures) -> Scene:
        """The same scene with other textures."""
        return dataclasses.replace(self, _textures=textures)

    @property
    def bbox_lo(self) -> F64:
        return np.asarray(self.box_lo.min(axis=0))

    @property
    def bbox_hi(self) -> F64:
        return np.asarray(self.box_hi.max(axis=0))

    @property
    def ground_half_m(self) -> float:
        return float(self.config.ground_size_m) / 2

    def face_frame(self, face: str) -> FaceFrame:
        """Frame of one of the object's four faces (computed once per face; its arrays are
        read-only)."""
        cache: dict[str, FaceFrame] = self.__dict__.setdefault("_face_frames", {})
        frame = cache.get(face)
        if frame is None:
            frame = cache[face] = self._face_frame(face)
            for a in (frame.center, frame.normal, frame.right, frame.up):
                a.flags.writeable = False
        return frame

    def _face_frame(self, face: str) -> FaceFrame:
        check_face(face)
        lo, hi = self.bbox_lo, self.bbox_hi
        normal = _normal(face)
        axis = "xyz".index(face[1])
        center = (lo + hi) / 2
        center[axis] = hi[axis] if face[0] == "+" else lo[axis]
        up = np.array([0.0, 0.0, 1.0])
        right = np.cross(-normal, up)
        width = float(abs(right @ (hi - lo)))
        return FaceFrame(face, center, normal, right, up, width, float(hi[2] - lo[2]))

    def _rects(self, include_ground: bool) -> tuple[F64, F64, npt.NDArray[np.int64], npt.NDArray[np.str_]]:
        keep = np.ones(len(self.rect_label), dtype=bool) if include_ground else self.rect_label != "ground"
        return self.rect_lo[keep], self.rect_hi[keep], self.rect_axis[keep], self.rect_label[keep]

    def sample_surface(
        self, spacing_m: float, include_ground: bool = False
    ) -> tuple[F64, npt.NDArray[np.str_]]:
        """Points on the exposed surface about ``spacing_m`` apart (cell centres of a grid
        on each exposed rectangle, spacing at most ``spacing_m``), with the label of the
        object face each lies on (+x, -x, +y, -y, top, bottom, ground)."""
        if not spacing_m > 0:
            raise ConfigError(f"bad value for spacing_m: {spacing_m!r}; expected a positive number of metres")
        lo, hi, axis, label = self._rects(include_ground)
        ext = hi - lo
        counts = np.where(ext > 0, np.ceil(ext / spacing_m - 1e-9), 1).clip(min=1).astype(np.int64)
        total = int(counts.prod(axis=1).sum())
        if total > MAX_SAMPLES:
            raise ConfigError(
                f"sample_surface with spacing {spacing_m} m would make {total} points: "
                f"expected at most {MAX_SAMPLES}; use a larger spacing"
            )
        pts: list[F64] = []
        labs: list[npt.NDArray[np.str_]] = []
        for i in range(len(label)):
            n = counts[i]
            g = [lo[i, a] + (np.arange(n[a]) + 0.5) * ext[i, a] / n[a] for a in range(3)]
            g[axis[i]] = np.array([lo[i, axis[i]]])
            mesh = np.stack(np.meshgrid(*g, indexing="ij"), axis=-1).reshape(-1, 3)
            pts.append(mesh)
            labs.append(np.full(len(mesh), label[i]))
        return np.concatenate(pts), np.concatenate(labs)

    def distance_to_surface(self, points: npt.ArrayLike, include_ground: bool = False) -> F64:
        """Exact Euclidean distance of each point (M, 3) to the exposed surface of the
        union of boxes (plus the exposed ground square with ``include_ground``)."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ConfigError(f"bad points array of shape {p.shape}: expected (M, 3)")
        lo, hi, _, _ = self._rects(include_ground)
        out = np.empty(len(p))
        if len(p) == 0:
            return out
        # Points are bucketed in cubes; a cube only needs the rectangles that may be nearest
        # to some point of it: those whose distance to the cube is at most the smallest
        # farthest-corner distance of the cube to any rectangle (distances to a convex set
        # are convex, so the corners bound the whole cube). Exact; most cubes keep 1-3.
        cell = _DISTANCE_CELL_M
        while True:  # coarser cubes for widely spread points: a few thousand cubes at most
            key = np.floor(p / cell).astype(np.int64)
            order = np.lexsort((key[:, 2], key[:, 1], key[:, 0]))
            ks = key[order]
            starts = np.flatnonzero(np.r_[True, np.any(ks[1:] != ks[:-1], axis=1)])
            if len(starts) <= _DISTANCE_MAX_CELLS:
                break
            cell *= 2
        ends = np.r_[starts[1:], len(p)]
        corner = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.float64)
        for a, b in zip(starts, ends, strict=True):
            c_lo = ks[a] * cell
            corners = c_lo + corner * cell
            far = np.sqrt(_box_gap2(corners[:, None, :], lo[None], hi[None])).max(axis=0)  # (R,)
            near = np.sqrt(_box_gap2_boxes(c_lo, c_lo + cell, lo, hi))  # (R,)
            cand = np.flatnonzero(near <= far.min())
            q = p[order[a:b]]
            d2 = _box_gap2(q[:, None, :], lo[cand][None], hi[cand][None]).min(axis=1)
            out[order[a:b]] = np.sqrt(d2)
        return out

    def inside(self, points: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Whether each point (M, 3) lies inside or on some box."""
        p = np.asarray(points, dtype=np.float64)[:, None, :]
        out: npt.NDArray[np.bool_] = np.any(
            np.all((p >= self.box_lo[None]) & (p <= self.box_hi[None]), axis=2), axis=1
        )
        return out


_DISTANCE_CELL_M = 0.2
"""Smallest cube side of ``distance_to_surface``'s buckets (measured best for clouds of the
presets' objects)."""
_DISTANCE_MAX_CELLS = 4000
"""More cubes than this: ``distance_to_surface`` doubles their side."""


def _box_gap2(q: F64, lo: F64, hi: F64) -> F64:
    """Squared distance of points to axis-aligned boxes (broadcast over the last axis)."""
    d = np.maximum(np.maximum(lo - q, q - hi), 0.0)
    out: F64 = (d * d).sum(axis=-1)
    return out


def _box_gap2_boxes(a_lo: F64, a_hi: F64, lo: F64, hi: F64) -> F64:
    """Squared distance between one box and each of several boxes (R,)."""
    d = np.maximum(np.maximum(lo - a_hi, a_lo - hi), 0.0)
    out: F64 = (d * d).sum(axis=-1)
    return out


def sorted_unique(values: npt.ArrayLike) -> npt.NDArray[Any]:
    """``np.unique(values)`` (sorted, each value once), computed the way numpy does (an
    in-place sort, then a neighbour comparison) but without its first-call import of
    ``numpy.ma`` (10 ms of every command's start-up in numpy 2.4). The same bits for finite
    values; np.unique would merge NaNs into one, this keeps each (the scene's coordinates are
    finite: ``SceneConfig.validate`` refuses others)."""
    out = np.array(values).ravel()
    out.sort()
    keep = np.empty(out.shape, dtype=bool)
    keep[:1] = True
    np.not_equal(out[1:], out[:-1], out=keep[1:])
    return out[keep]


def _exposed_rects(
    lo: F64, hi: F64, ground_half: float
) -> tuple[F64, F64, npt.NDArray[np.int64], npt.NDArray[np.str_]]:
    """Split every box face (and the ground) along all box boundaries and keep the pieces
    whose outward side is free; inside one piece coverage is constant."""
    cuts = [sorted_unique(np.concatenate([lo[:, a], hi[:, a]])) for a in range(3)]
    rlo: list[F64] = []
    rhi: list[F64] = []
    raxis: list[int] = []
    rlab: list[str] = []
    seen: set[tuple[float, ...]] = set()

    def add(k: int, coord: float, flo: F64, fhi: F64, normal_sign: float, label: str) -> None:
        a, b = [x for x in range(3) if x != k]
        inner_a = cuts[a][(cuts[a] > flo[a]) & (cuts[a] < fhi[a])]
        ca = sorted_unique(np.concatenate([[flo[a], fhi[a]], inner_a]))
        inner_b = cuts[b][(cuts[b] > flo[b]) & (cuts[b] < fhi[b])]
        cb = sorted_unique(np.concatenate([[flo[b], fhi[b]], inner_b]))
        for a0, a1 in itertools.pairwise(ca):
            for b0, b1 in itertools.pairwise(cb):
                probe = np.zeros(3)
                probe[k] = coord + normal_sign * _EPS
                probe[a], probe[b] = (a0 + a1) / 2, (b0 + b1) / 2
                covered = bool(np.all((probe >= lo) & (probe <= hi), axis=1).any()) or probe[2] < 0
                key = (
                    k,
                    normal_sign,
                    round(coord, 9),
                    round(a0, 9),
                    round(a1, 9),
                    round(b0, 9),
                    round(b1, 9),
                )
                if covered or key in seen:
                    continue
                seen.add(key)
                r0, r1 = np.zeros(3), np.zeros(3)
                r0[k] = r1[k] = coord
                r0[a], r1[a], r0[b], r1[b] = a0, a1, b0, b1
                rlo.append(r0)
                rhi.append(r1)
                raxis.append(k)
                rlab.append(label)

    for i in range(len(lo)):
        for face in BOX_FACES:
            k = "xyz".index(face[1])
            sign = 1.0 if face[0] == "+" else -1.0
            coord = float(hi[i, k] if sign > 0 else lo[i, k])
            label = face if k < 2 else ("top" if sign > 0 else "bottom")
            add(k, coord, lo[i], hi[i], sign, label)
    g = ground_half
    add(2, 0.0, np.array([-g, -g, 0.0]), np.array([g, g, 0.0]), 1.0, "ground")
    return np.array(rlo), np.array(rhi), np.array(raxis, dtype=np.int64), np.array(rlab)


def build_scene(cfg: MissionConfig) -> Scene:
    """The scene of a mission; textures depend on ``cfg.scene`` and ``cfg.scene_seed`` only."""
    cfg.validate()
    sc = cfg.scene
    centers = np.array([b.center for b in sc.boxes], dtype=np.float64)
    sizes = np.array([b.size for b in sc.boxes], dtype=np.float64)
    lo, hi = centers - sizes / 2, centers + sizes / 2
    lo[:, 2] = np.maximum(lo[:, 2], 0.0)  # validate() allows -1e-9 rounding below z = 0
    rlo, rhi, raxis, rlab = _exposed_rects(lo, hi, sc.ground_size_m / 2)
    seed = cfg.scene_seed
    return Scene(sc, seed, lo, hi, rlo, rhi, raxis, rlab)
