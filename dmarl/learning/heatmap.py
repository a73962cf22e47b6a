"""Coverage heatmaps as pictures: one panel per face, the share of episodes in which each
cell was visited (row 0 at the top, col 0 at the left as the drone sees the face), its value
written in the cell (a no-fly cell, which no episode may enter, light grey and marked so), a
colour bar, and a title.

Drawn with numpy and OpenCV's text (``dmarl.features.cv``) rather than matplotlib: an
``evaluate`` is a second or two of flying, and importing matplotlib alone took longer than
that on the project's machines (docs/features.md). ``heatmap_image`` is pure (it returns
the RGB array); ``write_heatmaps`` writes the PNG.

Imports: os, numpy, dmarl.features.cv.
"""

from __future__ import annotations

import os
from collections.abc import Collection, Mapping
from pathlib import Path

import numpy as np
import numpy.typing as npt

from dmarl.features import cv

U8 = npt.NDArray[np.uint8]
BLACK = (0, 0, 0)
GREY = (110, 110, 110)
WHITE = (255, 255, 255)
NO_FLY = (215, 215, 215)


def _text(
    img: U8, text: str, x: int, y: int, scale: float, rgb: tuple[int, int, int], anchor: str = "c"
) -> None:
    """``text`` centred on (x, y) (anchor 'c'), or with its left ('l') or right ('r') end at x,
    vertically centred on y."""
    w, h, _ = cv.text_size(text, scale)
    left = x - w // 2 if anchor == "c" else (x if anchor == "l" else x - w)
    cv.put_text(img, text, (left, y + h // 2), scale, rgb)


def heatmap_image(
    heatmaps: Mapping[str, npt.NDArray[np.float64]],
    title: str,
    no_fly: Mapping[str, Collection[tuple[int, int]]] | None = None,
) -> U8:
    """The RGB picture (H, W, 3) of the heatmaps (face -> (rows, cols) shares in [0, 1]);
    ``no_fly`` (face -> cells) are drawn as such, not as cells no episode reached."""
    faces = list(heatmaps.items()) or [("-", np.zeros((1, 1)))]
    rows = max(h.shape[0] for _, h in faces)
    cols = max(h.shape[1] for _, h in faces)
    cell = int(np.clip(300 // max(rows, cols), 24, 64))
    scale = 0.45 if cell >= 40 else 0.33
    margin, top, bottom, gap = 46, 62, 46, 36
    bar_w, bar_gap, bar_label = 16, 22, 64
    pw, ph = cols * cell, rows * cell
    content = len(faces) * pw + (len(faces) - 1) * gap + bar_gap + bar_w + bar_label
    margin += max(0, cv.text_size(title, 0.5)[0] + 24 - margin - content) // 2  # a long title fits
    width = max(margin + content, cv.text_size(title, 0.5)[0] + 24)
    height = top + ph + bottom
    img = np.full((height, width, 3), 255, np.uint8)
    _text(img, title, width // 2, 16, 0.5, BLACK)
    for k, (face, h) in enumerate(faces):
        h = np.asarray(h, dtype=np.float64)
        x0 = margin + k * (pw + gap)
        y0 = top
        colours = cv.viridis(h)
        blocked = (no_fly or {}).get(face, ())
        for (r, c), v in np.ndenumerate(h):
            centre = (x0 + c * cell + cell // 2, y0 + r * cell + cell // 2)
            block = img[y0 + r * cell : y0 + (r + 1) * cell, x0 + c * cell : x0 + (c + 1) * cell]
            if (r, c) in blocked:
                block[:] = NO_FLY
                label = "no-fly" if cv.text_size("no-fly", scale)[0] <= cell - 4 else "-"
                _text(img, label, *centre, scale, BLACK)
                continue
            block[:] = colours[r, c]
            shade = WHITE if v < 0.6 else BLACK  # as matplotlib's viridis plots do
            _text(img, f"{v:.2f}", *centre, scale, shade)
        img[y0 - 1, x0 - 1 : x0 + h.shape[1] * cell + 1] = GREY
        img[y0 + h.shape[0] * cell, x0 - 1 : x0 + h.shape[1] * cell + 1] = GREY
        img[y0 - 1 : y0 + h.shape[0] * cell + 1, x0 - 1] = GREY
        img[y0 - 1 : y0 + h.shape[0] * cell + 1, x0 + h.shape[1] * cell] = GREY
        _text(img, f"face {face}", x0 + h.shape[1] * cell // 2, top - 16, 0.5, BLACK)
        for c in range(h.shape[1]):
            _text(img, str(c), x0 + c * cell + cell // 2, y0 + h.shape[0] * cell + 12, 0.4, BLACK)
        for r in range(h.shape[0]):
            _text(img, str(r), x0 - 6, y0 + r * cell + cell // 2, 0.4, BLACK, anchor="r")
        _text(img, "col", x0 + h.shape[1] * cell // 2, y0 + h.shape[0] * cell + 32, 0.4, BLACK)
        if k == 0:
            _text(img, "row", x0 - 26, y0 - 10, 0.4, BLACK)
    bx = margin + len(faces) * pw + (len(faces) - 1) * gap + bar_gap
    ramp = cv.viridis(np.linspace(1.0, 0.0, ph))
    img[top : top + ph, bx : bx + bar_w] = ramp[:, None, :]
    for tick in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = top + round((1.0 - tick) * (ph - 1))
        img[y, bx + bar_w : bx + bar_w + 4] = BLACK
        _text(img, f"{tick:.2f}", bx + bar_w + 7, y, 0.38, BLACK, anchor="l")
    _text(img, "share of episodes", bx + bar_w // 2 + 20, top + ph + 14, 0.38, BLACK)
    _text(img, "visited", bx + bar_w // 2 + 20, top + ph + 30, 0.38, BLACK)
    return img


def temporary_path(path: Path) -> Path:
    """Where ``write_heatmaps`` writes the picture before renaming it to ``path`` (the name
    carries the process id: two evaluations writing one heatmap never share it)."""
    return path.with_name(f"{path.stem}.{os.getpid()}.tmp.png")


def write_heatmaps(
    heatmaps: Mapping[str, npt.NDArray[np.float64]],
    path: Path,
    title: str,
    no_fly: Mapping[str, Collection[tuple[int, int]]] | None = None,
) -> Path:
    """Write ``heatmap_image`` as a PNG at ``path`` (its folder created); returns ``path``.
    The picture goes to a temporary file renamed into place, so a write that fails (a full
    disk) leaves the previous heatmap whole; its OSError names ``path``."""
    data = cv.encode_png(heatmap_image(heatmaps, title, no_fly))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise OSError(e.errno, e.strerror or str(e), str(path)) from None
    return path
