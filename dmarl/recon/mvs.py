"""CPU densification with known poses: depth refinement around the sparse model.

Dense patch-match stereo needs CUDA; this is the CPU stand-in for known-pose models. For
each reference picture:

1. **prior**: the sparse points the picture observes are projected into it and
   triangulated (Delaunay, in the image); inverse depth is interpolated linearly inside each
   triangle, which is exact on planes (1/z is affine in the pixel coordinates of a plane).
   Triangles with a long edge (they likely span a depth jump) give no prior.
2. **search**: on a lattice of every ``stride``-th pixel, depths ``prior + k * step`` for
   ``k = -K..K`` are scored by normalised cross-correlation of a ``window`` x ``window``
   lattice patch against each neighbour picture (bilinear samples along the ray's
   projection); a depth's score is the mean over the neighbours.
3. **keep** the best depth where its score exceeds ``min_ncc``, the patch has texture,
   the best offset is not at the search's end (the prior was too far off) and at least two
   neighbours saw it; a parabola through the scores refines it.

Points from every reference are merged on a voxel grid (``voxel_m``). Pure numpy/scipy,
no I/O: pictures come in as arrays. The search of step 2 runs in a numba kernel
(``_mvs_kernels.py``, compiled on first use) where numba imports, else in numpy; the two
agree to rounding (tested). Imports: numpy, scipy (ndimage, spatial), dmarl.core.geometry;
numba through ``_mvs_kernels`` (on first use).
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage
from scipy.spatial import Delaunay, QhullError

from dmarl.core.geometry import Pose

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class DensifyOptions:
    stride: int = 4
    """Lattice step, pixels (4 = one pixel in 16; measured against 3 in docs/reconstruct.md:
    a higher F-score at 2 cm in half the time, the 20-pixel window matching more reliably)."""
    window: int = 5
    """NCC window on the lattice (5 at stride 4 spans 20 pixels)."""
    step_m: float = 0.005
    """Depth step of the search."""
    half_range: int = 4
    """K: depths prior +- K steps are tried."""
    neighbors: int = 3
    """Neighbour pictures per reference (nearest centres looking the same way)."""
    max_angle_deg: float = 40.0
    """Neighbours' optical axes within this angle of the reference's."""
    min_baseline_m: float = 0.2
    """Neighbours at least this far away (no baseline, no depth)."""
    min_ncc: float = 0.75
    """Mean NCC a depth must reach to be kept."""
    min_std: float = 4.0
    """Grey-level standard deviation a patch needs (0..255): flat patches are skipped."""
    max_edge_px: float = 40.0
    """Prior triangles with a longer edge are not used."""
    voxel_m: float = 0.008
    """Merge grid of the output points."""

    def __post_init__(self) -> None:
        if self.stride < 1 or self.window < 1 or self.window % 2 == 0 or self.half_range < 1:
            raise ValueError(
                f"bad densifier settings: stride {self.stride}, window {self.window}, half_range "
                f"{self.half_range} (expected stride >= 1, an odd window, half_range >= 1)"
            )


def neighbours(poses: Sequence[Pose], opts: DensifyOptions) -> list[list[int]]:
    """For each picture, the nearest pictures that look the same way with some baseline."""
    c = np.array([p.translation for p in poses])
    a = np.array([p.rotation[:, 2] for p in poses])
    d = np.linalg.norm(c[:, None] - c[None], axis=2)
    cos = a @ a.T
    ok = (cos >= np.cos(np.radians(opts.max_angle_deg))) & (d >= opts.min_baseline_m)
    np.fill_diagonal(ok, False)
    out = []
    for i in range(len(poses)):
        cand = np.nonzero(ok[i])[0]
        out.append([int(j) for j in cand[np.argsort(d[i, cand], kind="stable")][: opts.neighbors]])
    return out


def prior_inverse_depth(
    uv: F64,
    inv_z: F64,
    rows: npt.NDArray[np.int64],
    cols: npt.NDArray[np.int64],
    max_edge: float,
    compiled: bool = False,
) -> F64:
    """Inverse depth on the lattice ``rows`` x ``cols`` (pixel centres at +0.5), linear
    inside a Delaunay triangulation of ``uv``; NaN outside it and in long-edged triangles.

    The triangles are rasterised onto the lattice directly (each short triangle covers a
    small box of lattice points), which stays fast whatever the point layout; ``compiled``
    rasterises in the numba kernel (the same values).
    """
    out = np.full((len(rows), len(cols)), np.nan)
    if len(uv) < 3:
        return out
    try:
        tri = Delaunay(uv)
    except QhullError:
        return out
    simp: npt.NDArray[np.int64] = np.asarray(tri.simplices, dtype=np.int64)
    p = uv[simp]  # (T, 3, 2)
    edge = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2).max(1)
    good = edge <= max_edge
    simp, p = simp[good], p[good]
    if len(simp) == 0:
        return out
    c0, cstep = float(cols[0]) + 0.5, float(cols[1] - cols[0]) if len(cols) > 1 else 1.0
    r0, rstep = float(rows[0]) + 0.5, float(rows[1] - rows[0]) if len(rows) > 1 else 1.0
    lo = p.min(1)
    hi = p.max(1)
    j0 = np.ceil((lo[:, 0] - c0) / cstep).astype(np.int64)
    j1 = np.floor((hi[:, 0] - c0) / cstep).astype(np.int64)
    i0 = np.ceil((lo[:, 1] - r0) / rstep).astype(np.int64)
    i1 = np.floor((hi[:, 1] - r0) / rstep).astype(np.int64)
    box = int(max((j1 - j0).max(initial=0), (i1 - i0).max(initial=0))) + 1
    grid_j, grid_i = np.meshgrid(np.arange(box), np.arange(box))
    dj, di = grid_j.ravel(), grid_i.ravel()
    # barycentric frame of each triangle: x = p0 + [p1 - p0, p2 - p0] @ (b1, b2)
    m = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], axis=2)  # (T, 2, 2)
    det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    ok = np.abs(det) > 1e-12
    inv = np.zeros_like(m)
    inv[ok, 0, 0] = m[ok, 1, 1] / det[ok]
    inv[ok, 1, 1] = m[ok, 0, 0] / det[ok]
    inv[ok, 0, 1] = -m[ok, 0, 1] / det[ok]
    inv[ok, 1, 0] = -m[ok, 1, 0] / det[ok]
    vals = inv_z[simp]  # (T, 3)
    if compiled:
        _kernels().rasterise(
            np.ascontiguousarray(p),
            np.ascontiguousarray(vals),
            inv,
            ok,
            j0,
            j1,
            i0,
            i1,
            c0,
            cstep,
            r0,
            rstep,
            out,
        )
        return out
    chunk = max(1, 2_000_000 // (box * box))
    for a in range(0, len(simp), chunk):
        sl = slice(a, a + chunk)
        jj = j0[sl, None] + dj[None]
        ii = i0[sl, None] + di[None]
        inside = (jj <= j1[sl, None]) & (ii <= i1[sl, None]) & (jj >= 0) & (ii >= 0)
        inside &= (jj < len(cols)) & (ii < len(rows)) & ok[sl, None]
        qx = c0 + jj * cstep - p[sl, 0, 0][:, None]
        qy = r0 + ii * rstep - p[sl, 0, 1][:, None]
        b1 = inv[sl, 0, 0][:, None] * qx + inv[sl, 0, 1][:, None] * qy
        b2 = inv[sl, 1, 0][:, None] * qx + inv[sl, 1, 1][:, None] * qy
        b0 = 1.0 - b1 - b2
        inside &= (b0 >= -1e-9) & (b1 >= -1e-9) & (b2 >= -1e-9)
        v = b0 * vals[sl, 0][:, None] + b1 * vals[sl, 1][:, None] + b2 * vals[sl, 2][:, None]
        out[ii[inside], jj[inside]] = v[inside]
    return out


def _bilinear(img: F32, x: F64, y: F64) -> F64:
    """Sample ``img`` at pixel-index coordinates; NaN outside."""
    h, w = img.shape
    x0 = np.floor(x)
    y0 = np.floor(y)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 < w - 1) & (y0 < h - 1)
    xi = np.where(inside, x0, 0).astype(np.int64)
    yi = np.where(inside, y0, 0).astype(np.int64)
    fx = np.where(inside, x - x0, 0.0)
    fy = np.where(inside, y - y0, 0.0)
    v = (
        img[yi, xi] * (1 - fx) * (1 - fy)
        + img[yi, xi + 1] * fx * (1 - fy)
        + img[yi + 1, xi] * (1 - fx) * fy
        + img[yi + 1, xi + 1] * fx * fy
    )
    return np.where(inside, v, np.nan)


def _box(a: F64, w: int) -> F64:
    out: F64 = ndimage.uniform_filter(a, size=w, mode="nearest")
    return out


_KERNEL: list[Any] = []


def kernel_available() -> bool:
    """Whether the compiled depth search can run (numba imports)."""
    from dmarl.features import mih

    return mih.available()


def _kernels() -> Any:
    if not _KERNEL:
        _KERNEL.append(importlib.import_module("dmarl.recon._mvs_kernels"))
    return _KERNEL[0]


def densify_one(
    ref: int,
    grays: Sequence[F32],
    rgb_ref: U8,
    poses: Sequence[Pose],
    k: F64,
    observed_xyz: F64,
    nbrs: Sequence[int],
    opts: DensifyOptions,
    stack: F32 | None = None,
) -> tuple[F64, U8]:
    """Dense points (world) and colours from one reference picture. With ``stack`` (the
    grays as one (pictures, h, w) array) the search runs in the compiled kernel."""
    if len(nbrs) < 2 or len(observed_xyz) < 3:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8)
    h, w = grays[ref].shape
    s = opts.stride
    rows = np.arange(s // 2, h, s)
    cols = np.arange(s // 2, w, s)
    cc, rr = np.meshgrid(cols, rows)
    u = cc + 0.5  # COLMAP / renderer convention: pixel (r, c) has centre (c + 0.5, r + 0.5)
    v = rr + 0.5
    cam = poses[ref].inverse()
    pc = observed_xyz @ cam.rotation.T + cam.translation
    front = pc[:, 2] > 1e-3
    pc = pc[front]
    puv = np.stack([k[0, 0] * pc[:, 0] / pc[:, 2] + k[0, 2], k[1, 1] * pc[:, 1] / pc[:, 2] + k[1, 2]], axis=1)
    inv0 = prior_inverse_depth(puv, 1.0 / pc[:, 2], rows, cols, opts.max_edge_px, stack is not None)
    have = np.isfinite(inv0) & (inv0 > 0)
    if not have.any():
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8)
    d0 = np.where(have, 1.0 / np.where(have, inv0, 1.0), np.nan)
    ref_img = grays[ref][rr, cc].astype(np.float64)
    win = opts.window
    mr = _box(ref_img, win)
    vr = _box(ref_img * ref_img, win) - mr * mr
    textured = vr > opts.min_std**2
    have &= textured
    # ray of each lattice pixel in the world: X(d) = C + d * ray
    ray_cam = np.stack(
        [(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u, dtype=np.float64)], -1
    )
    ray = ray_cam @ poses[ref].rotation.T
    centre = poses[ref].translation
    offsets = np.arange(-opts.half_range, opts.half_range + 1) * opts.step_m
    scores = np.full((len(offsets), *u.shape), np.nan)
    seen_by = np.zeros((len(offsets), *u.shape), dtype=np.int64)
    if stack is not None:
        inv_n = [poses[n].inverse() for n in nbrs]
        a_all = np.stack([k @ (cn.rotation @ centre + cn.translation) for cn in inv_n])
        b_all = np.ascontiguousarray(np.stack([(ray @ cn.rotation.T) @ k.T for cn in inv_n]))
        _kernels().score_depths(
            stack,
            np.asarray(nbrs, dtype=np.int64),
            a_all,
            b_all,
            np.ascontiguousarray(d0),
            np.ascontiguousarray(have),
            np.ascontiguousarray(ref_img),
            np.ascontiguousarray(mr),
            np.ascontiguousarray(vr),
            offsets,
            win,
            scores,
            seen_by,
        )
    for n in nbrs if stack is None else ():
        cn = poses[n].inverse()
        # projection of X(d) into n is (a + d b) / (a2 + d b2): affine numerator and denominator
        a = k @ (cn.rotation @ centre + cn.translation)
        b = (ray @ cn.rotation.T) @ k.T
        for i, off in enumerate(offsets):
            d = d0 + off
            den = a[2] + d * b[..., 2]
            with np.errstate(invalid="ignore", divide="ignore"):
                xn = (a[0] + d * b[..., 0]) / den - 0.5
                yn = (a[1] + d * b[..., 1]) / den - 0.5
            ok = have & (den > 1e-6)
            samp = _bilinear(grays[n], np.where(ok, xn, -10.0), np.where(ok, yn, -10.0))
            valid = np.isfinite(samp)
            samp0 = np.where(valid, samp, 0.0)
            mn = _box(samp0, win)
            vn = _box(samp0 * samp0, win) - mn * mn
            cov = _box(samp0 * ref_img, win) - mn * mr
            full = _box(valid.astype(np.float64), win) > 0.999
            with np.errstate(invalid="ignore", divide="ignore"):
                ncc = cov / np.sqrt(np.maximum(vr * vn, 1e-12))
            good = full & ok & (vn > 1.0)
            cur = scores[i]
            scores[i] = np.where(good, np.where(np.isnan(cur), 0.0, cur) + ncc, cur)
            seen_by[i] += good
    with np.errstate(invalid="ignore"):
        mean = np.where(seen_by >= 2, scores / np.maximum(seen_by, 1), -np.inf)
    best = np.argmax(mean, axis=0)
    best_score = np.take_along_axis(mean, best[None], axis=0)[0]
    keep = have & (best_score >= opts.min_ncc) & (best > 0) & (best < len(offsets) - 1)
    iy, ix = np.nonzero(keep)
    kb = best[iy, ix]
    s_m = mean[kb - 1, iy, ix]
    s_0 = mean[kb, iy, ix]
    s_p = mean[kb + 1, iy, ix]
    denom = s_m - 2 * s_0 + s_p
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(np.isfinite(denom) & (denom < 0), 0.5 * (s_m - s_p) / denom, 0.0)
    frac = np.clip(np.nan_to_num(frac), -0.5, 0.5)
    depth = d0[iy, ix] + offsets[kb] + frac * opts.step_m
    xyz = centre + depth[:, None] * ray[iy, ix]
    rgb = rgb_ref[rr[iy, ix], cc[iy, ix]]
    return xyz, np.asarray(rgb, dtype=np.uint8)


def densify(
    grays: Sequence[F32],
    rgbs: Sequence[U8],
    poses: Sequence[Pose],
    k: F64,
    sparse_xyz: F64,
    tracks: Sequence[npt.NDArray[np.int64]],
    opts: DensifyOptions | None = None,
    threads: int = 1,
    compiled: bool | None = None,
) -> tuple[F64, U8]:
    """Dense points and colours from every picture (see the module doc); ``compiled``:
    the depth search in the numba kernel (None: where numba imports) or in numpy."""
    o = opts or DensifyOptions()
    use_kernel = kernel_available() if compiled is None else compiled
    stack = np.ascontiguousarray(np.stack(grays), dtype=np.float32) if use_kernel and len(grays) else None
    observed: list[list[int]] = [[] for _ in poses]
    for p, t in enumerate(tracks):
        for i in t:
            observed[int(i)].append(p)
    nb = neighbours(poses, o)

    def one(r: int) -> tuple[F64, U8]:
        idx = np.array(observed[r], dtype=np.int64)
        return densify_one(r, grays, rgbs[r], poses, k, sparse_xyz[idx], nb[r], o, stack)

    # numpy and scipy.ndimage release the GIL in their loops: threads share the work
    with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
        parts = list(pool.map(one, range(len(poses))))
    xyzs = [x for x, _ in parts]
    cols = [c for _, c in parts]
    xyz = np.concatenate(xyzs) if xyzs else np.zeros((0, 3))
    rgb = np.concatenate(cols) if cols else np.zeros((0, 3), dtype=np.uint8)
    return merge_voxels(xyz, rgb, o.voxel_m)


def merge_voxels(xyz: F64, rgb: U8, voxel_m: float) -> tuple[F64, U8]:
    """One point per occupied voxel: the mean position and colour of its points."""
    if len(xyz) == 0:
        return xyz, rgb
    key = np.floor(xyz / voxel_m).astype(np.int64)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    out = np.zeros((len(counts), 3))
    np.add.at(out, inv, xyz)
    col = np.zeros((len(counts), 3))
    np.add.at(col, inv, rgb.astype(np.float64))
    return out / counts[:, None], np.round(col / counts[:, None]).astype(np.uint8)
