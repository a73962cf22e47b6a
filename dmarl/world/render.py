"""A pure-numpy pinhole ray caster of the scene.

Role: ``Renderer(scene, camera).render(pose)`` gives the (H, W, 3) uint8 picture a pinhole
camera with the config's exact intrinsics (fx, fy, cx, cy) takes from ``pose``;
``dmarl.world.viewcache.ViewCache`` renders each (face, cell, jitter variant) once.

Conventions:
- ``pose`` is camera-to-world with OpenCV camera axes (X right, Y down, Z forward).
- Pixel coordinates follow COLMAP: the centre of the upper-left pixel is (0.5, 0.5), so the
  ray of pixel (row v, col u) goes through image point (u + 0.5, v + 0.5), and a world point
  that projects to (x, y) = (fx X/Z + cx, fy Y/Z + cy) lies in pixel (floor(y), floor(x)).
  COLMAP given ``PINHOLE fx,fy,cx,cy`` therefore sees exactly this camera. OpenCV keypoints
  use the other convention (upper-left pixel centre at (0, 0)): add 0.5 to an OpenCV
  keypoint to get COLMAP / ``project_points`` coordinates.
- Rays: slab test against every box and the ground plane z = 0 (inside the ground square),
  nearest hit wins; a camera inside a box sees nothing of that box. Textures are sampled
  bilinearly; each surface is shaded by a fixed half-Lambert factor of its normal so faces
  differ; misses show a sky gradient (or a haze colour below the horizon). A featureless
  scene is one flat grey everywhere, sky included, and unshaded: its pictures hold no
  feature at all.
- Supersampling (``supersample=s``) averages s x s rays per pixel placed symmetrically
  about the pixel centre, so the projection convention is unchanged.

Imports: numpy, dmarl.config, dmarl.core.geometry, dmarl.errors, dmarl.world.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from dmarl.config import CameraConfig
from dmarl.core.geometry import Pose
from dmarl.errors import ConfigError
from dmarl.world.scene import Scene, sorted_unique, surface_axes
from dmarl.world.textures import BOX_FACES, FLAT_GREY

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

LIGHT_DIR = np.array([0.45, 0.25, 0.86]) / np.linalg.norm([0.45, 0.25, 0.86])
"""Direction towards the light; with half-Lambert shading every face direction differs."""
SHADE_AMBIENT, SHADE_DIFFUSE = 0.6, 0.4
"""Shade factor = ambient + diffuse * (0.5 + 0.5 * n . light), in [0.6, 1.0]."""
SKY_HORIZON = np.array([205.0, 217.0, 230.0])
SKY_ZENITH = np.array([105.0, 145.0, 205.0])
HAZE = np.array([170.0, 174.0, 178.0])
"""Colour of rays that go below the horizon but miss the ground square."""


def project_points(camera: CameraConfig, pose: Pose, points: npt.ArrayLike) -> tuple[F64, F64]:
    """Image coordinates (N, 2) in COLMAP's convention and depth Z (N,) of world points."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pc = (p - pose.translation) @ pose.rotation
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([camera.fx * pc[:, 0] / z + camera.cx, camera.fy * pc[:, 1] / z + camera.cy], axis=1)
    return uv, z


def pixel_rays(camera: CameraConfig, supersample: int = 1) -> F64:
    """Camera-frame ray directions (H*s, W*s, 3) with Z = 1 (so ray parameter = depth)."""
    s = supersample
    sub = (np.arange(s) + 0.5) / s
    u = (np.arange(camera.width)[:, None] + sub[None, :]).ravel()
    v = (np.arange(camera.height)[:, None] + sub[None, :]).ravel()
    x = (u - camera.cx) / camera.fx
    y = (v - camera.cy) / camera.fy
    d = np.empty((len(v), len(u), 3))
    d[..., 0] = x[None, :]
    d[..., 1] = y[:, None]
    d[..., 2] = 1.0
    return d


@dataclass(frozen=True, eq=False)
class _Surface:
    """One textured rectangle: texel column = (p[col_axis] - col_origin) * col_scale - 0.5
    (the 0.5 puts texel centres at half-integers), the same for rows."""

    name: str
    col_axis: int
    col_origin: float
    col_scale: float
    row_axis: int
    row_origin: float
    row_scale: float
    texture: U8
    shade: float


@dataclass(frozen=True, eq=False)
class RayHits:
    depth: F64
    """(H, W) depth Z in the camera frame of the surface seen at each pixel centre (inf: none)."""
    surface: npt.NDArray[np.int32]
    """(H, W) id of the surface seen (-1: none); ``Renderer.surface_name`` names it."""
    points: F64
    """(H, W, 3) world point seen (nan: none)."""


class Renderer:
    """Ray caster of one scene with one camera's intrinsics."""

    def __init__(self, scene: Scene, camera: CameraConfig, *, supersample: int = 1, shading: bool = True):
        if supersample < 1:
            raise ConfigError(f"bad supersample {supersample}: expected an integer >= 1")
        camera.validate()
        self.scene = scene
        self.camera = camera
        self.supersample = supersample
        self.featureless = bool(scene.config.featureless)
        self.shading = shading and not self.featureless
        self._rays = pixel_rays(camera, supersample).reshape(-1, 3)
        self._rays_1 = self._rays if supersample == 1 else pixel_rays(camera, 1).reshape(-1, 3)
        self._build_surfaces()

    # -- surface table -------------------------------------------------------------------

    def _build_surfaces(self) -> None:
        sc = self.scene
        nb = len(sc.box_lo)
        self._surfaces: list[_Surface] = []
        self._ground_id = 6 * nb
        for sid in range(6 * nb + 1):
            face = "ground" if sid == self._ground_id else BOX_FACES[sid % 6]
            ax = surface_axes(face)
            if face == "ground":
                g = sc.ground_half_m
                lo, hi = np.array([-g, -g, 0.0]), np.array([g, g, 0.0])
                tex, name = sc.textures.ground.image, "ground"
            else:
                b = sid // 6
                lo, hi = sc.box_lo[b].copy(), sc.box_hi[b].copy()
                k = "xyz".index(face[1])
                lo[k] = hi[k] = hi[k] if face[0] == "+" else lo[k]
                t = sc.textures.faces.get((b, face))
                tex = t.image if t is not None else np.full((1, 1, 3), FLAT_GREY, dtype=np.uint8)
                name = f"box {b} {face}"
            if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8:
                got = f"{tex.dtype} {tex.shape}"
                raise ValueError(f"texture of {name} is {got}: want uint8 (height, width, 3)")
            # texel coordinates run from the top-left corner as the surface's viewer sees it
            origin = np.where((ax.right + ax.down) > 0, lo, hi)
            ac, ar = int(np.argmax(np.abs(ax.right))), int(np.argmax(np.abs(ax.down)))
            h_px, w_px = tex.shape[:2]
            w_m, h_m = abs(float(hi[ac] - lo[ac])), abs(float(hi[ar] - lo[ar]))
            shade = 1.0
            if self.shading:
                shade = SHADE_AMBIENT + SHADE_DIFFUSE * (0.5 + 0.5 * float(ax.normal @ LIGHT_DIR))
            self._surfaces.append(
                _Surface(
                    name=name,
                    col_axis=ac,
                    col_origin=float(origin[ac]),
                    col_scale=float(ax.right[ac]) * w_px / w_m,
                    row_axis=ar,
                    row_origin=float(origin[ar]),
                    row_scale=float(ax.down[ar]) * h_px / h_m,
                    texture=np.ascontiguousarray(tex),  # read by flat index in _shade_hits
                    shade=shade,
                )
            )

    def surface_name(self, sid: int) -> str:
        """'box <i> <face>' or 'ground' for a surface id of ``RayHits.surface``."""
        return "none" if sid < 0 else self._surfaces[sid].name

    # -- ray casting ---------------------------------------------------------------------

    def _cast(
        self, pose: Pose, rays_cam: F64, dtype: type[np.floating[Any]] = np.float64
    ) -> tuple[F64, npt.NDArray[np.floating[Any]], npt.NDArray[np.int32]]:
        """World directions (N, 3), hit parameters t (N,) (= depth; inf: none), surface ids.

        Slab test per axis on 1-D arrays: first against the bounding box of all boxes, then
        each box only for the rays that reach that bounding box."""
        o = pose.translation
        d = rays_cam @ pose.rotation.T
        n = len(d)
        comp = [np.ascontiguousarray(d[:, k], dtype=dtype) for k in range(3)]
        inv = []
        for c in comp:
            safe = np.where(c == 0, dtype(1e-30), c)
            inv.append(np.divide(dtype(1), safe, dtype=dtype))
        best = np.full(n, np.inf, dtype=dtype)
        sid = np.full(n, -1, dtype=np.int32)
        cand = self._slab(o, inv, self.scene.bbox_lo, self.scene.bbox_hi, None)[0]
        if len(cand):
            inv_c = [v[cand] for v in inv]
            best_c = np.full(len(cand), np.inf, dtype=dtype)
            sid_c = np.full(len(cand), -1, dtype=np.int32)
            for b in range(len(self.scene.box_lo)):
                idx, tnear, entered = self._slab(o, inv_c, self.scene.box_lo[b], self.scene.box_hi[b], best_c)
                best_c[idx] = tnear
                sid_c[idx] = 6 * b + entered
            best[cand] = best_c
            sid[cand] = sid_c
        if o[2] > 0:
            idx = np.nonzero(comp[2] < 0)[0]
            t = dtype(-o[2]) * inv[2][idx]
            px = dtype(o[0]) + t * comp[0][idx]
            py = dtype(o[1]) + t * comp[1][idx]
            g = dtype(self.scene.ground_half_m)
            ok = (np.abs(px) <= g) & (np.abs(py) <= g) & (t < best[idx])
            best[idx[ok]] = t[ok]
            sid[idx[ok]] = self._ground_id
        return d, best, sid

    @staticmethod
    def _slab(
        o: F64,
        inv: list[npt.NDArray[np.floating[Any]]],
        lo: F64,
        hi: F64,
        best: npt.NDArray[np.floating[Any]] | None,
    ) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.floating[Any]], npt.NDArray[np.int32]]:
        """Rays (indices) that enter the box in front of the camera (and before ``best``),
        their entry parameter and the entered face index (0..5 as in ``BOX_FACES``)."""
        dt = inv[0].dtype.type
        tnear = tfar = None
        face = None
        for k in range(3):
            t1 = (dt(lo[k]) - dt(o[k])) * inv[k]
            t2 = (dt(hi[k]) - dt(o[k])) * inv[k]
            near = np.minimum(t1, t2)
            far = np.maximum(t1, t2)
            # entering through the face whose normal opposes the ray: + face if inv < 0
            this = np.where(inv[k] < 0, 2 * k, 2 * k + 1).astype(np.int32)
            if tnear is None or tfar is None or face is None:
                tnear, tfar, face = near, far, this
            else:
                later = near > tnear
                face = np.where(later, this, face)
                tnear = np.maximum(tnear, near)
                tfar = np.minimum(tfar, far)
        assert tnear is not None and tfar is not None and face is not None
        hit = (tnear <= tfar) & (tnear > 0)
        if best is not None:
            hit &= tnear < best
        idx = np.nonzero(hit)[0]
        return idx, tnear[idx], face[idx]

    def raycast(self, pose: Pose) -> RayHits:
        """Depth, surface and world point seen through every pixel centre."""
        d, t, sid = self._cast(pose, self._rays_1, np.float64)
        h, w = self.camera.height, self.camera.width
        depth = np.asarray(t, dtype=np.float64)
        pts = np.full((len(d), 3), np.nan)
        hit = sid >= 0
        pts[hit] = pose.translation + depth[hit, None] * d[hit]
        return RayHits(depth.reshape(h, w), sid.reshape(h, w), pts.reshape(h, w, 3))

    def render(self, pose: Pose) -> U8:
        """The (H, W, 3) uint8 RGB picture taken from ``pose``."""
        h, w, s = self.camera.height, self.camera.width, self.supersample
        if self.featureless:
            return np.full((h, w, 3), FLAT_GREY, dtype=np.uint8)
        d, t, sid = self._cast(pose, self._rays, np.float32)
        out = np.empty((len(d), 3), dtype=np.float32)
        hit = np.nonzero(sid >= 0)[0]
        if len(hit):
            out[hit] = self._shade_hits(pose.translation, d[hit], t[hit], sid[hit])
        miss = np.nonzero(sid < 0)[0]
        if len(miss):
            out[miss] = self._sky(d[miss])
        if s > 1:
            out = out.reshape(h, s, w, s, 3).mean(axis=(1, 3), dtype=np.float32)
        return np.clip(np.rint(out), 0, 255).astype(np.uint8).reshape(h, w, 3)

    def _shade_hits(
        self, o: F64, d: F64, t: npt.NDArray[np.float32], sid: npt.NDArray[np.int32]
    ) -> npt.NDArray[np.float32]:
        """Bilinear texture colour (shaded) of each hit, surface by surface."""
        out = np.empty((len(sid), 3), dtype=np.float32)
        # each surface's hits in ray order (what np.nonzero(sid == s_id) gives), from one
        # stable sort instead of a pass over every hit per surface
        order = np.argsort(sid, kind="stable")
        ends = np.cumsum(np.bincount(sid, minlength=len(self._surfaces)))
        for s_id in sorted_unique(sid):
            m = order[(ends[s_id - 1] if s_id else 0) : ends[s_id]]
            surf = self._surfaces[int(s_id)]
            tm = t[m]
            pc = np.float32(o[surf.col_axis]) + tm * d[m, surf.col_axis].astype(np.float32)
            pr = np.float32(o[surf.row_axis]) + tm * d[m, surf.row_axis].astype(np.float32)
            tex = surf.texture
            h, w = tex.shape[:2]
            col = (pc - np.float32(surf.col_origin)) * np.float32(surf.col_scale) - np.float32(0.5)
            row = (pr - np.float32(surf.row_origin)) * np.float32(surf.row_scale) - np.float32(0.5)
            np.clip(col, 0, w - 1, out=col)
            np.clip(row, 0, h - 1, out=row)
            c0, r0 = col.astype(np.intp), row.astype(np.intp)
            c1, r1 = np.minimum(c0 + 1, w - 1), np.minimum(r0 + 1, h - 1)
            fc = (col - c0)[:, None]
            fr = (row - r0)[:, None]
            # the four texels by flat index (np.take: faster than indexing by row and column)
            texels = tex.reshape(-1, 3)
            top_row, bottom_row = r0 * w, r1 * w
            tl = np.take(texels, top_row + c0, axis=0).astype(np.float32)
            tr = np.take(texels, top_row + c1, axis=0).astype(np.float32)
            bl = np.take(texels, bottom_row + c0, axis=0).astype(np.float32)
            br = np.take(texels, bottom_row + c1, axis=0).astype(np.float32)
            top = tl + (tr - tl) * fc
            bot = bl + (br - bl) * fc
            out[m] = (top + (bot - top) * fr) * np.float32(surf.shade)
        return out

    @staticmethod
    def _sky(d: F64) -> npt.NDArray[np.float32]:
        dz = d[:, 2] / np.linalg.norm(d, axis=1)
        f = np.sqrt(np.clip(dz, 0.0, 1.0))[:, None]
        sky = SKY_HORIZON + (SKY_ZENITH - SKY_HORIZON) * f
        sky = np.where((dz < 0)[:, None], HAZE, sky)
        return sky.astype(np.float32)


def __getattr__(name: str) -> Any:
    """``ViewCache`` and ``jitter_rng`` moved to :mod:`dmarl.world.viewcache`; importing them
    from here keeps working."""
    if name in ("ViewCache", "jitter_rng"):
        from dmarl.world import viewcache

        return getattr(viewcache, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
