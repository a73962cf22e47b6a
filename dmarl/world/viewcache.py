"""Known views of a simulated mission: each picture rendered, described and encoded once.

Role: ``ViewCache(cfg)`` answers every (face, cell, jitter variant) of the mission's scene
with its picture and pose (``get``) and with its *shot* (``shot``): pose, ORB keypoints and
descriptors (``cfg.episode.n_features``) and JPEG bytes (``cfg.camera.jpeg_quality``), the
very values ``dmarl.features.cv`` computes from the picture. Each is kept in memory and, when
a view store is in use (:mod:`dmarl.world.store`, on unless ``DMARL_CACHE=off``), on disk,
so a second mission, training run, evaluation or verification of the same scene renders
nothing and extracts nothing. ``novelty_index(threshold)`` gives the match tables of the
views for the novelty check (:mod:`dmarl.features.views`), kept in the same store.

Variant 0 is the exact viewpoint pose; variants 1 .. ``scene.jitter_variants - 1`` are
jittered with ``scene.pose_jitter_m`` / ``pose_jitter_deg`` from a generator derived from
(scene seed, face, row, col, variant), so a revisit can show a slightly different picture
while the mission stays a function of its seed. With no jitter every variant is variant 0.

Store keys hold exactly what a result depends on: the scene config with its resolved seed
(``cfg.scene_seed``), the camera (without ``jpeg_quality`` for pictures), the grid (it
places the viewpoints), face, cell, variant, the renderer's supersampling and shading, the
feature settings (method ``orb``, ``n_features``) and JPEG quality for shots, and the store's
code fingerprint. A scene or renderer handed in that was not built from ``cfg`` the usual
way (another scene config or seed, another camera) turns the store off for this cache.

Imports: numpy, dmarl.config, dmarl.core.geometry, dmarl.errors, dmarl.world,
dmarl.features (cv2 only through dmarl.features.cv, on the first picture actually described).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from dmarl.config import FACES, MissionConfig, to_dict
from dmarl.core.geometry import Pose
from dmarl.errors import ConfigError
from dmarl.features.views import Block, ViewIndex
from dmarl.world.render import Renderer
from dmarl.world.scene import Scene, build_scene, check_face
from dmarl.world.store import ViewStore, code_fingerprint, digest
from dmarl.world.viewpoints import jittered_pose, viewpoint_pose

U8 = npt.NDArray[np.uint8]
F32 = npt.NDArray[np.float32]
ViewKey = tuple[str, int, int, int]

_JITTER_TAG = 0x717E
"""Domain tag of the per-viewpoint jitter streams."""
FEATURE_METHOD = "orb"
"""The feature method of shots (``dmarl.features.cv.extract_orb``, as the mission uses)."""


def jitter_rng(seed: int, face: str, cell: tuple[int, int], variant: int) -> np.random.Generator:
    """The deterministic generator of one (face, cell, variant)'s pose error."""
    ss = np.random.SeedSequence([seed % 2**64, _JITTER_TAG, FACES.index(face), cell[0], cell[1], variant])
    return np.random.default_rng(ss)


@dataclass(frozen=True)
class Shot:
    """What a mission records of one known view (everything but the pixels)."""

    key: str
    """The view store digest of this shot's inputs: its identity as a known view."""
    pose: Pose
    keypoints: F32
    """(N, 4) float32: x, y, size, angle_deg (``dmarl.features.cv.extract_orb``)."""
    descriptors: U8
    """(N, 32) uint8."""
    jpeg: bytes
    """The picture encoded at ``camera.jpeg_quality`` (``dmarl.features.cv.encode_jpeg``)."""


class _DefaultStore:
    pass


DEFAULT_STORE: Any = _DefaultStore()
"""``ViewCache(store=...)`` default: the store the environment asks for (``ViewStore.from_env``)."""


class ViewCache:
    """Renders and shots of every (face, row, col, variant), each made once (see module doc).

    Cached pictures are read-only. ``max_items`` bounds the pictures held in memory (least
    recently used are dropped and come back identically when asked again); None = no bound.
    ``store``: a :class:`~dmarl.world.store.ViewStore`, None for none, or the default.
    """

    def __init__(
        self,
        cfg: MissionConfig,
        scene: Scene | None = None,
        renderer: Renderer | None = None,
        *,
        max_items: int | None = 512,
        store: ViewStore | None = DEFAULT_STORE,
    ):
        if max_items is not None and max_items < 1:
            raise ConfigError(f"bad max_items {max_items}: expected None or an integer >= 1")
        self.cfg = cfg
        self._scene = scene if scene is not None else (renderer.scene if renderer is not None else None)
        self._renderer = renderer
        self.max_items = max_items
        self.store: ViewStore | None = ViewStore.from_env() if store is DEFAULT_STORE else store
        if not self._usual(self._scene, renderer):
            self.store = None
        self._images: OrderedDict[ViewKey, tuple[U8, Pose]] = OrderedDict()
        self._shots: dict[ViewKey, Shot] = {}
        self._keys: dict[ViewKey, str] = {}
        self._poses: dict[ViewKey, Pose] = {}
        self._indexes: dict[int, ViewIndex] = {}
        self.hits = 0
        """Number of ``get`` calls answered from memory."""
        self.misses = 0
        """Number of ``get`` calls not answered from memory (loaded from the store or rendered)."""
        self.renders = 0
        """Pictures this cache rendered."""
        self.extractions = 0
        """Shots this cache computed (features extracted and JPEG encoded)."""

    def _usual(self, scene: Scene | None, renderer: Renderer | None) -> bool:
        """Whether a handed-in scene / renderer is what ``cfg`` alone would build."""
        if scene is not None and (scene.config != self.cfg.scene or scene.seed != self.cfg.scene_seed):
            return False
        return renderer is None or (renderer.scene is scene and renderer.camera == self.cfg.camera)

    @property
    def scene(self) -> Scene:
        """The scene (built on first need: a cache answered by the store never builds it)."""
        if self._scene is None:
            self._scene = build_scene(self.cfg)
        return self._scene

    @property
    def renderer(self) -> Renderer:
        if self._renderer is None:
            self._renderer = Renderer(self.scene, self.cfg.camera)
        return self._renderer

    # ------------------------------------------------------------------ keys

    def _key(self, face: str, cell: tuple[int, int], variant: int) -> ViewKey:
        check_face(face)
        n = self.cfg.scene.jitter_variants
        if not 0 <= variant < n:
            raise ConfigError(f"bad jitter variant {variant}: expected 0 <= variant < {n}")
        sc = self.cfg.scene
        if sc.pose_jitter_m == 0 and sc.pose_jitter_deg == 0:
            variant = 0
        return face, int(cell[0]), int(cell[1]), variant

    def _view_digest(self, key: ViewKey) -> str:
        cfg = self.cfg
        scene = {**to_dict(cfg.scene), "seed": cfg.scene_seed}
        camera = {k: v for k, v in to_dict(cfg.camera).items() if k != "jpeg_quality"}
        sup, shading = (
            (1, True) if self._renderer is None else (self._renderer.supersample, self._renderer.shading)
        )
        return digest(
            {
                "kind": "view",
                "code": code_fingerprint(),
                "scene": scene,
                "camera": camera,
                "grid": to_dict(cfg.grid),
                "face": key[0],
                "cell": [key[1], key[2]],
                "variant": key[3],
                "renderer": {"supersample": sup, "shading": shading},
            }
        )

    def _shot_digest(self, key: ViewKey) -> str:
        found = self._keys.get(key)
        if found is None:
            found = digest(
                {
                    "kind": "shot",
                    "view": self._view_digest(key),
                    "method": FEATURE_METHOD,
                    "n_features": self.cfg.episode.n_features,
                    "jpeg_quality": self.cfg.camera.jpeg_quality,
                }
            )
            self._keys[key] = found
        return found

    # ------------------------------------------------------------------ pictures

    def pose(self, face: str, cell: tuple[int, int], variant: int = 0) -> Pose:
        """The pose of a variant (no rendering)."""
        key = self._key(face, cell, variant)
        found = self._poses.get(key)
        if found is None:
            face, row, col, variant = key
            found = viewpoint_pose(self.cfg, self.scene, face, (row, col))
            if variant != 0:
                rng = jitter_rng(self.cfg.scene_seed, face, (row, col), variant)
                sc = self.cfg.scene
                found = jittered_pose(found, rng, sc.pose_jitter_m, sc.pose_jitter_deg)
            found.rotation.setflags(write=False)
            found.translation.setflags(write=False)
            self._poses[key] = found  # a pure function of the key: computed once per cache
        return found

    def logged_pose(self, face: str, cell: tuple[int, int], variant: int = 0) -> Pose:
        """The pose a simulated drone logs for a variant's picture: the true (rendered) pose,
        or with ``scene.log_commanded_pose`` the commanded viewpoint (variant 0's pose)."""
        return self.pose(face, cell, 0 if self.cfg.scene.log_commanded_pose else variant)

    def get(self, face: str, cell: tuple[int, int], variant: int = 0) -> tuple[U8, Pose]:
        """(picture, pose) of viewpoint ``cell`` of ``face``, jitter ``variant``."""
        key = self._key(face, cell, variant)
        found = self._images.get(key)
        if found is not None:
            self.hits += 1
            self._images.move_to_end(key)
            return found
        self.misses += 1
        found = self._load_view(key)
        if found is None:
            pose = self.pose(face, cell, key[3])
            img = self.renderer.render(pose)
            img.setflags(write=False)
            self.renders += 1
            found = (img, pose)
            if self.store is not None:
                self.store.put("view", self._view_digest(key), _pose_arrays(pose) | {"image": img})
        self._images[key] = found
        if self.max_items is not None and len(self._images) > self.max_items:
            self._images.popitem(last=False)
        return found

    def _load_view(self, key: ViewKey) -> tuple[U8, Pose] | None:
        if self.store is None:
            return None
        a = self.store.get("view", self._view_digest(key))
        h, w = self.cfg.camera.height, self.cfg.camera.width
        if a is None or not _fits(a, {"image": ((h, w, 3), np.uint8)}):
            return None
        pose = _pose_of(a)
        return (a["image"], pose) if pose is not None else None

    def shot(self, face: str, cell: tuple[int, int], variant: int = 0) -> Shot:
        """Pose, features and JPEG bytes of a view (from memory, the store, or computed)."""
        key = self._key(face, cell, variant)
        found = self._shots.get(key)
        if found is not None:
            return found
        sid = self._shot_digest(key)
        found = self._load_shot(key, sid)
        if found is None:
            from dmarl.features import cv

            img, pose = self.get(face, cell, key[3])
            kps, desc = cv.extract_orb(img, self.cfg.episode.n_features)
            jpeg = cv.encode_jpeg(img, self.cfg.camera.jpeg_quality)
            self.extractions += 1
            found = Shot(sid, pose, _readonly(kps), _immutable(desc), jpeg)
            if self.store is not None:
                arrays: dict[str, npt.NDArray[Any]] = _pose_arrays(pose) | {
                    "keypoints": kps,
                    "descriptors": desc,
                    "jpeg": np.frombuffer(jpeg, dtype=np.uint8),
                }
                self.store.put("shot", sid, arrays)
        self._shots[key] = found
        return found

    def _load_shot(self, key: ViewKey, sid: str) -> Shot | None:
        if self.store is None:
            return None
        a = self.store.get("shot", sid)
        if a is None:
            return None
        n = a["keypoints"].shape[0] if "keypoints" in a else -1
        shapes = {"keypoints": ((n, 4), np.float32), "descriptors": ((n, 32), np.uint8)}
        pose = _pose_of(a)
        if pose is None or not _fits(a, shapes) or "jpeg" not in a or a["jpeg"].dtype != np.uint8:
            return None
        return Shot(sid, pose, a["keypoints"], a["descriptors"], a["jpeg"].tobytes())

    def __len__(self) -> int:
        return len(self._images)

    # ------------------------------------------------------------------ novelty

    def novelty_index(self, threshold: int) -> ViewIndex:
        """The match tables of these views at ``threshold`` (one index per threshold,
        its blocks kept in the store)."""
        index = self._indexes.get(threshold)
        if index is None:
            blocks = _StoreBlocks(self.store) if self.store is not None else None
            index = ViewIndex(threshold, blocks)
            self._indexes[threshold] = index
        return index

    def flush(self) -> None:
        """Write the match blocks computed since the last flush to the store."""
        for index in self._indexes.values():
            index.flush()


class _StoreBlocks:
    """The view store as the ``BlockStore`` of a view index: one entry per view and threshold."""

    def __init__(self, store: ViewStore) -> None:
        self.store = store

    @staticmethod
    def _digest(key: str, threshold: int) -> str:
        return digest({"kind": "blocks", "shot": key, "threshold": threshold})

    def load_blocks(self, key: str, threshold: int) -> Mapping[str, Block]:
        a = self.store.get("blocks", self._digest(key, threshold))
        if a is None or not {"partners", "counts", "rows", "cols"} <= set(a):
            return {}
        partners, counts, rows, cols = a["partners"], a["counts"], a["rows"], a["cols"]
        if (
            partners.ndim != 2
            or partners.shape[1:] != (32,)
            or counts.shape != (partners.shape[0],)
            or rows.shape != cols.shape
            or int(counts.sum()) != rows.shape[0]
            or (counts.size and counts.min() < 0)
        ):
            return {}
        ends = np.cumsum(counts)
        out: dict[str, Block] = {}
        for k in range(partners.shape[0]):
            lo, hi = int(ends[k] - counts[k]), int(ends[k])
            out[partners[k].tobytes().hex()] = (rows[lo:hi], cols[lo:hi])
        return out

    def save_blocks(self, key: str, threshold: int, blocks: Mapping[str, Block]) -> None:
        names = sorted(blocks)
        partners = np.array([np.frombuffer(bytes.fromhex(n), np.uint8) for n in names], np.uint8).reshape(
            -1, 32
        )
        counts = np.array([blocks[n][0].shape[0] for n in names], dtype=np.int64)
        rows = np.concatenate([blocks[n][0] for n in names]) if names else np.zeros(0, np.int32)
        cols = np.concatenate([blocks[n][1] for n in names]) if names else np.zeros(0, np.int32)
        self.store.put(
            "blocks",
            self._digest(key, threshold),
            {
                "partners": partners,
                "counts": counts,
                "rows": rows.astype(np.int32),
                "cols": cols.astype(np.int32),
            },
        )


def _pose_arrays(pose: Pose) -> dict[str, npt.NDArray[Any]]:
    return {"rotation": pose.rotation, "translation": pose.translation}


def _pose_of(a: Mapping[str, npt.NDArray[Any]]) -> Pose | None:
    if not _fits(a, {"rotation": ((3, 3), np.float64), "translation": ((3,), np.float64)}):
        return None
    return Pose(a["rotation"], a["translation"])


def _fits(a: Mapping[str, npt.NDArray[Any]], want: Mapping[str, tuple[tuple[int, ...], Any]]) -> bool:
    return all(k in a and a[k].shape == shape and a[k].dtype == dtype for k, (shape, dtype) in want.items())


def _immutable(a: npt.NDArray[Any]) -> Any:
    """A read-only copy of ``a`` over ``bytes`` (nothing can change it; the novelty index
    then keeps it as given, like a shot loaded from the store)."""
    b = np.ascontiguousarray(a)
    return np.frombuffer(b.tobytes(), dtype=b.dtype).reshape(b.shape)


def _readonly(a: npt.NDArray[Any]) -> Any:
    a.setflags(write=False)
    return a
