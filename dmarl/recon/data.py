"""Plain data of the reconstruction pipeline: its inputs, options and results.

Nothing here touches a file or a library beyond numpy; :mod:`dmarl.recon.pipeline` turns
these into COLMAP runs (through :mod:`dmarl.recon.colmap`, the only pycolmap importer) and
:mod:`dmarl.recon.scoring` scores the result. Imports: numpy, dmarl.core.geometry.

Conventions: poses are :class:`~dmarl.core.geometry.Pose` (camera-to-world, OpenCV camera
frame: X right, Y down, Z forward, metres); COLMAP's ``cam_from_world`` is its inverse.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from dmarl.core.geometry import Pose

PoseMode = Literal["known", "free", "prior"]
"""``known``: triangulate with the recorded camera poses into one metric model (COLMAP's
point triangulator); ``free``: structure from motion recovers the poses itself; ``prior``:
the recorded poses are only priors (a real drone logs where it was sent, not where it was):
they choose the pairs, incremental SfM recovers the poses from the pictures, and the model
is aligned to the priors by the similarity that best fits both their camera centres and
their orientations."""
PairMode = Literal["exhaustive", "spatial", "sequential", "overlap"]
"""Which picture pairs are matched: every pair, nearest recorded positions, neighbours in
capture order (per drone), or the pairs whose recorded views overlap (known poses and
viewing distances, :mod:`dmarl.recon.guided`)."""
DenseMode = Literal["auto", "cuda", "cpu", "off"]
"""Dense stage: see ``ReconOptions.dense``."""
Mapper = Literal["incremental", "global"]
Extractor = Literal["opencv", "colmap"]
Verify = Literal["poses", "ransac"]
"""How matches of known-pose pictures are verified: by the poses, or by RANSAC."""
"""SIFT implementation of a rebuild: OpenCV's (``dmarl.features.cv``) or COLMAP's."""
"""Free-pose mapper: COLMAP's incremental SfM or GLOMAP-style global SfM."""

POSE_MODES: tuple[PoseMode, ...] = ("known", "free", "prior")
PAIR_MODES: tuple[PairMode, ...] = ("exhaustive", "spatial", "sequential", "overlap")
MAPPERS: tuple[Mapper, ...] = ("incremental", "global")
EXTRACTORS: tuple[Extractor, ...] = ("opencv", "colmap")
VERIFIES: tuple[Verify, ...] = ("poses", "ransac")
Matcher = Literal["guided", "colmap"]
"""How known-pose pictures are matched: nearest neighbours among the pairs the poses allow
(``guided``), or COLMAP's nearest neighbours over every keypoint, then filtered (``colmap``)."""
MATCHERS: tuple[Matcher, ...] = ("guided", "colmap")
DENSE_MODES: tuple[DenseMode, ...] = ("auto", "cuda", "cpu", "off")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics shared by every picture (COLMAP model PINHOLE, one camera)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def colmap_params(self) -> str:
        """COLMAP's ``camera_params`` string for PINHOLE: ``"fx,fy,cx,cy"``."""
        return f"{self.fx!r},{self.fy!r},{self.cx!r},{self.cy!r}"


@dataclass(frozen=True)
class ImageInput:
    """One picture to reconstruct from.

    Exactly one of ``jpeg`` (encoded bytes, written to disk as they are) and ``rgb``
    (``uint8`` (H, W, 3)) is set. ``pose`` is the recorded camera-to-world pose, or None
    where the picture has none (then only ``--poses free`` can use it).
    """

    name: str
    """File name inside the model's ``images/`` folder (unique, with extension)."""
    jpeg: bytes | None = None
    rgb: npt.NDArray[np.uint8] | None = None
    pose: Pose | None = None
    face: str = ""
    """Face of the object the picture looks at (``+x`` ...), '' when unknown."""
    cell: tuple[int, int] = (-1, -1)
    """Grid cell (row, col) the picture was taken from, (-1, -1) when unknown."""
    drone: str = ""
    """Agent id of the drone that took it (sequential pairing goes per drone)."""
    t_ns: int = 0
    """Capture time (sequential pairing orders by it)."""
    depth_m: float | None = None
    """Expected distance to the surface along the optical axis, metres, when known (a
    mission's standoff and camera tilt give it); overlap pairing needs it."""
    variant: int = 0
    """Jitter variant of a simulated picture (the recorded one; 0 for real pictures)."""
    pose_is_prior: bool = False
    """The pose is where the drone was sent (a real link, or a simulator that logs the
    commanded pose), not a measurement of where the picture was taken: the automatic pose
    mode then refines it (``prior``)."""

    def __post_init__(self) -> None:
        if (self.jpeg is None) == (self.rgb is None):
            raise ValueError(f"ImageInput {self.name!r}: give exactly one of jpeg and rgb")


@dataclass(frozen=True)
class ReconOptions:
    """How to rebuild a model. ``None`` in ``poses`` / ``pairs`` = pick for the input."""

    poses: PoseMode | None = None
    pairs: PairMode | None = None
    mapper: Mapper = "incremental"
    """Free-pose mapper (ignored with known poses)."""
    spatial_neighbors: int = 12
    """Spatial pairing: each picture is matched with this many nearest recorded positions."""
    spatial_max_angle_deg: float = 100.0
    """Spatial pairing: skip pairs whose optical axes differ by more than this (they
    cannot share features)."""
    sequential_overlap: int = 8
    """Sequential pairing: each picture is matched with this many following pictures of
    the same drone."""
    min_overlap: float = 0.3
    """Overlap pairing: pair two pictures when at least this share of either's view (at
    its expected viewing distance) lies in the other's, seen from directions at most
    ``overlap_max_angle_deg`` apart; each picture keeps its ``overlap_neighbors`` best."""
    overlap_neighbors: int = 6
    """Overlap pairing: partners each picture keeps at most (pairs grow linearly; 6 measured
    against 8 on paper-boxes: the same F-score at 2 cm, 15 % less CPU)."""
    overlap_max_angle_deg: float = 40.0
    """Overlap pairing: surface seen from directions further apart than this does not count
    (SIFT matches little across larger viewpoint changes)."""
    verify: Verify = "poses"
    """Known poses: verify matches by the recorded poses (``poses``: the epipolar band and
    cheirality, no model to fit) or by COLMAP's RANSAC (``ransac``, as free poses do)."""
    matcher: Matcher = "guided"
    """Known poses verified by the poses: ``guided`` seeks each keypoint's nearest neighbour
    only among the keypoints the poses allow with it (``dmarl.recon.guided.guided_matches``,
    COLMAP's ratio test and cross-check among those; numba); ``colmap`` runs COLMAP's matcher
    over every keypoint and keeps what the poses allow (also used when numba is missing)."""
    epipolar_px: float = 4.0
    """Known poses: a match is kept when both points lie within this many pixels of each
    other's epipolar line (and the rays meet in front of both cameras); RANSAC is skipped."""
    prior_position_sigma_m: float = 0.03
    """Prior poses: how far (per axis, metres) a logged position may be from the true one;
    with ``prior_rotation_sigma_deg`` it weighs the camera centres against the camera
    orientations when the model is aligned to the priors (only the ratio matters)."""
    prior_rotation_sigma_deg: float = 1.0
    """Prior poses: how far (per axis, degrees) a logged orientation may be from the true one."""
    extractor: Extractor = "opencv"
    """SIFT implementation: ``opencv`` (several times cheaper on a CPU, measured in
    docs/reconstruct.md) or ``colmap`` (COLMAP's own extractor)."""
    sift_contrast: float = 0.03
    """OpenCV SIFT contrast threshold (lower finds more, weaker features; 0.03 measured in
    docs/reconstruct.md: 0.04 loses F-score, 0.02 costs twice the matching)."""
    max_features: int = 8192
    """SIFT features per picture (at most)."""
    peak_threshold: float = 0.0067
    """SIFT detection threshold (COLMAP's default 0.0067; lower finds more, weaker features)."""
    two_view_tracks: bool = True
    """Keep points seen by only two pictures (COLMAP drops them by default; on paper-boxes
    keeping them raised completeness at 2 cm from 0.33 to 0.40 at the same precision)."""
    point_refinements: int = 0
    """Known poses: rounds of bundle adjustment of the triangulated points (the poses stay
    fixed; COLMAP's ``ba_global_max_refinements``, 5 by default; COLMAP's final filter of
    points runs only inside those rounds). 0 measured on paper-boxes: the same F-score at
    2 cm (0.839 against 0.836) for less than half the mapping time (docs/reconstruct.md)."""
    num_threads: int = -1
    """Threads for COLMAP (-1 = all cores)."""
    densify_stride: int = 4
    """CPU densifier: lattice step in pixels (``dmarl.recon.mvs.DensifyOptions.stride``)."""
    dense: DenseMode = "auto"
    """Dense stage: ``auto`` = patch-match stereo where pycolmap has CUDA, else the CPU
    densifier for a model in the world frame (known poses, or free poses aligned to the
    recorded ones; otherwise sparse only); ``cuda``, ``cpu`` or ``off``."""
    seed: int = 0
    """Seed of COLMAP's RANSAC and mapper (free-pose runs are then repeatable)."""
    verbose: bool = False
    """Let COLMAP's own log through to stderr."""


@dataclass
class ModelStats:
    """Summary of one COLMAP model."""

    registered: int
    points: int
    mean_reprojection_error_px: float
    mean_track_length: float
    observations: int


@dataclass
class SparseModel:
    """What the pipeline reads back from a COLMAP model (numpy only)."""

    stats: ModelStats
    xyz: npt.NDArray[np.float64]
    """Points (N, 3), world metres (known poses) or the model's own frame (free)."""
    rgb: npt.NDArray[np.uint8]
    """Point colours (N, 3)."""
    error_px: npt.NDArray[np.float64]
    """Mean reprojection error of each point (N,)."""
    track_images: list[npt.NDArray[np.int64]]
    """Indices (into the input pictures) of the pictures that see each point."""
    registered: npt.NDArray[np.int64]
    """Indices of the input pictures this model registered."""
    centers: npt.NDArray[np.float64]
    """Camera centres of the registered pictures (len(registered), 3), model frame."""
    rotations: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3, 3)))
    """Camera-to-world rotations of the registered pictures (len(registered), 3, 3), model frame."""


@dataclass
class ReconResult:
    """Everything a reconstruction run produced (paths, counts, timings, choices)."""

    out_dir: str
    model_dir: str
    ply: str
    pictures: int
    registered: int
    points: int
    mean_reprojection_error_px: float
    mean_track_length: float
    poses: PoseMode
    pairs: PairMode
    mapper: Mapper | None
    choice_reason: str
    num_pairs: int
    verified_pairs: int
    models: int
    model_sizes: list[int]
    connected: bool
    seconds: dict[str, float]
    dense: str
    """What the dense stage did: cuda, cpu, sparse-only or off."""
    dense_points: int = 0
    cloud_points: int = 0
    """Points in the PLY (sparse + dense)."""
    notes: list[str] = field(default_factory=list)
    xyz: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    """The PLY's points (sparse + dense) in world metres (free-pose models aligned to the
    recorded positions when the pictures hold poses), for scoring and viewing."""
    registered_index: npt.NDArray[np.int64] = field(
        default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False
    )
    centers: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    """Camera centres of the registered pictures, in the frame of ``xyz``."""
    aligned: bool = True
    """Whether ``xyz`` is in the world frame (always for known poses)."""
    sift_from_store: int = 0
    """Pictures whose SIFT was read back from the view store instead of extracted."""
    cpu_seconds: dict[str, float] = field(default_factory=dict)
    """Process CPU seconds per stage (all threads; wall ``seconds`` suffer on a busy machine)."""
    center_errors: list[dict[str, Any]] = field(default_factory=list)
    """Free poses: camera-centre error of each model after similarity alignment to the
    recorded centres (see :func:`dmarl.recon.scoring.center_error`)."""
    rotations: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3, 3)), repr=False)
    """Camera-to-world rotations of the registered pictures (as ``centers``), in the frame of
    ``xyz``."""
    camera_index: npt.NDArray[np.int64] = field(
        default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False
    )
    """Input picture of each row of ``centers`` / ``rotations``."""

    def summary(self) -> dict[str, Any]:
        """JSON-friendly summary (no arrays)."""
        return {
            "pictures": self.pictures,
            "registered": self.registered,
            "points": self.points,
            "mean_reprojection_error_px": round(self.mean_reprojection_error_px, 4),
            "mean_track_length": round(self.mean_track_length, 3),
            "poses": self.poses,
            "pairs": self.pairs,
            "mapper": self.mapper,
            "choice": self.choice_reason,
            "pairs_matched": self.num_pairs,
            "pairs_verified": self.verified_pairs,
            "models": self.models,
            "model_sizes": self.model_sizes,
            "connected": self.connected,
            "aligned": self.aligned,
            "center_error": self.center_errors,
            "seconds": {k: round(v, 3) for k, v in self.seconds.items()},
            "cpu_seconds": {k: round(v, 3) for k, v in self.cpu_seconds.items()},
            "sift_from_store": self.sift_from_store,
            "dense": self.dense,
            "dense_points": self.dense_points,
            "cloud_points": self.cloud_points,
            "model_dir": self.model_dir,
            "ply": self.ply,
            "notes": self.notes,
        }
