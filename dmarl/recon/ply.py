"""Binary PLY point clouds (x, y, z float32; red, green, blue uint8), written and read.

The format COLMAP's ``export_PLY`` and most viewers use; dmarl writes its own so that a
cloud merged from several free-pose models, aligned to the world, is one file.
Imports: numpy, dmarl.errors.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from dmarl.errors import ReconstructionError

_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def write_ply(path: Path, xyz: npt.ArrayLike, rgb: npt.ArrayLike) -> None:
    """Write points (N, 3) and colours (N, 3) uint8 as binary little-endian PLY."""
    p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
    if len(p) != len(c):
        raise ValueError(f"{len(p)} points but {len(c)} colours")
    rows = np.empty(len(p), dtype=_DTYPE)
    rows["x"], rows["y"], rows["z"] = p[:, 0], p[:, 1], p[:, 2]
    rows["red"], rows["green"], rows["blue"] = c[:, 0], c[:, 1], c[:, 2]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by dmarl\n"
        f"element vertex {len(p)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as f:
        f.write(header.encode("ascii"))
        f.write(rows.tobytes())
    tmp.replace(path)


def read_ply(path: Path) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8]]:
    """Points and colours of a PLY written by :func:`write_ply`."""
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ReconstructionError(f"{path} is not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ReconstructionError(f"{path}: expected a binary little-endian PLY")
    count = next((int(h.split()[2]) for h in header if h.startswith("element vertex")), 0)
    rows = np.frombuffer(data, dtype=_DTYPE, count=count, offset=end + len(b"end_header\n"))
    xyz = np.stack([rows["x"], rows["y"], rows["z"]], axis=1)
    rgb = np.stack([rows["red"], rows["green"], rows["blue"]], axis=1)
    return xyz, rgb
