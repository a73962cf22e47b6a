"""The view store: an on-disk cache of pure results (renders, features, match tables).

Role: a rendered picture, its ORB features and JPEG bytes, the match tables between views
and a rebuild's SIFT of a picture (``dmarl.recon.known``) are pure functions of their
inputs (scene config with its resolved seed, camera, grid, face, cell, jitter variant,
feature settings; a picture's bytes). :class:`ViewStore` keeps each result
in one file named by the SHA-256 of a canonical JSON of exactly those inputs plus a code
fingerprint (:func:`code_fingerprint`: this format's version, the source of every module the
results run through, the versions of numpy, scikit-image and OpenCV, and the machine class,
:func:`machine_class`), so any change of input or code addresses a different entry and
nothing stale is ever read.

Where and how much (docs/world.md, "View store"):
- folder: ``$DMARL_CACHE_DIR``, else ``$XDG_CACHE_HOME/dmarl``, else ``~/.cache/dmarl``;
  entries live under ``<folder>/v<FORMAT>/<kind>/<digest>.bin`` (``v2`` today);
- size bound ``$DMARL_CACHE_MAX_MB`` (default 2048): when the entries outgrow it, the
  least recently used (oldest modification time; a read refreshes it) are deleted until
  they take 80 % of the bound;
- ``DMARL_CACHE=off`` switches the store off (everything is computed, nothing is kept).

Entry format (no pickle): ``MAGIC`` (8 bytes), the header length (4 bytes, little
endian), a JSON header (kind, digest, and per array its name, dtype, shape, offset, size),
the arrays' raw bytes, and the CRC-32 of everything before it (4 bytes, little endian; it
catches the damage a disk or a cut write does, at six times SHA-256's speed here: the view
store is a cache of this machine's own results, not a defence against tampering; format 1
used SHA-256). An entry whose checksum, magic, header or sizes do not match is *corrupt*:
it is never used, the caller recomputes it and the new result replaces it. Writes go to a
temporary file in the same folder, then ``os.replace`` renames it into place, so
concurrent processes only ever see whole entries (two processes computing one entry write
the same bytes; the last rename wins). A folder found unusable when the store is opened
raises :class:`~dmarl.errors.CacheError` naming the fix; a write it cannot take later (a
full disk) raises nothing: the entry is not kept, and ``write_failure`` says why.

Imports: numpy, stdlib (hashlib, json, os, zlib; importlib.metadata only where a version is not
in a dist-info folder), dmarl.errors.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import os
import re
import sys
import tempfile
import time
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from dmarl.errors import CacheError

FORMAT = 2
"""Version of the entry format and of the key layout; part of every key."""
MAGIC = b"DMARLVS2"
DEFAULT_MAX_MB = 2048
"""Default bound of the store's size (the house preset's 400 views take about 400 MB)."""
EVICT_TO = 0.8
"""Eviction deletes the oldest entries until the store takes this share of its bound."""
STALE_TMP_S = 3600.0
"""A temporary file older than this was left by a killed process and is deleted."""

_ENV_DIR, _ENV_MAX, _ENV_SWITCH = "DMARL_CACHE_DIR", "DMARL_CACHE_MAX_MB", "DMARL_CACHE"
_OFF = ("off", "0", "false", "no")
_ON = ("on", "1", "true", "yes", "")
_DTYPES = ("uint8", "int16", "int32", "int64", "float32", "float64", "bool")

_FINGERPRINT_SOURCES = (
    "config.py",
    "core/geometry.py",
    "features/cv.py",
    "features/novelty.py",
    "features/views.py",
    "world/render.py",
    "world/scene.py",
    "world/store.py",
    "world/textures.py",
    "world/viewcache.py",
    "world/viewpoints.py",
)
_DISTRIBUTIONS = (
    ("numpy",),
    ("scikit-image",),
    ("imageio",),  # reads the texture photos (dmarl/world/textures.py) ...
    ("pillow",),  # ... with Pillow's decoders (a JPEG's pixels may differ between versions)
    ("opencv-python-headless", "opencv-contrib-python-headless", "opencv-python", "opencv-contrib-python"),
)

Arrays = dict[str, npt.NDArray[Any]]


def digest(key: Mapping[str, Any]) -> str:
    """SHA-256 (hex) of the canonical JSON of ``key`` (sorted keys, no spaces)."""
    text = json.dumps(key, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


_FINGERPRINT: list[str] = []


def code_fingerprint() -> str:
    """Hash of this format's version, the source of the modules that compute the stored
    results and the versions of the libraries they call (computed once per process)."""
    if not _FINGERPRINT:
        h = hashlib.sha256(f"format {FORMAT}\n".encode())
        pkg = Path(__file__).resolve().parent.parent
        for rel in _FINGERPRINT_SOURCES:
            path = pkg / rel
            h.update(rel.encode() + b"\n")
            h.update(path.read_bytes() if path.is_file() else b"(missing)")
        for names in _DISTRIBUTIONS:
            h.update(f"\n{names[0]} {_version(names)}".encode())
        h.update(f"\nmachine {machine_class()}".encode())
        _FINGERPRINT.append(h.hexdigest())
    return _FINGERPRINT[0]


def machine_class() -> str:
    """What of the machine the stored bits depend on: the architecture and, on x86-64,
    whether the CPU has AVX2 and FMA (OpenCV's AVX2 ORB, built with fused multiply-adds,
    rounds a sample position differently from its SSE one once in ten thousand descriptors,
    and glibc's libm takes FMA variants; the rest of the pixel path gives the same bits on
    every CPU: docs/world.md, "The same pictures on every CPU"), with any vector levels
    switched off by ``OPENCV_CPU_DISABLE``. A store folder shared between machines of
    different classes keeps their entries apart. Read from numpy's CPU table (OpenCV is not
    imported for it): an OpenCV built without AVX2 on an AVX2 CPU is not told apart."""
    uname = getattr(os, "uname", None)
    if uname is not None:
        arch = uname().machine
    else:  # Windows
        import platform

        arch = platform.machine()
    parts = [arch.lower()]
    features = _cpu_features()
    if features.get("AVX2") and features.get("FMA3"):
        parts.append("avx2+fma")
    disabled = os.environ.get("OPENCV_CPU_DISABLE", "").strip()
    if disabled:
        parts.append(f"opencv-without:{disabled}")
    return " ".join(parts)


def _cpu_features() -> Mapping[str, bool]:
    """numpy's table of the CPU's vector extensions ({} where numpy has none)."""
    for where in ("numpy._core._multiarray_umath", "numpy.core._multiarray_umath"):  # numpy 2, 1.x
        with contextlib.suppress(ImportError, AttributeError):
            found: Mapping[str, bool] = importlib.import_module(where).__cpu_features__
            return found
    return {}


_DISPATCH_LEVELS = (
    "SSE41",
    "SSE42",
    "AVX",
    "FMA3",
    "AVX2",
    "AVX512F",
    "AVX512_SKX",
    "AVX512_CLX",
    "AVX512_CNL",
    "AVX512_ICL",
    "AVX512_SPR",
    "NEON",
    "ASIMD",
    "ASIMDHP",
    "SVE",
)


def dispatch_levels() -> str:
    """Every vector level the CPU offers that OpenCV's kernels may dispatch on, with any
    switched off by ``OPENCV_CPU_DISABLE``: finer than :func:`machine_class`, for results
    (a rebuild's SIFT) whose bits differ between OpenCV's SSE, AVX2 and AVX-512 paths
    (measured: ``OPENCV_CPU_DISABLE=AVX2`` changes SIFT here, 8,464 keypoints against 8,463
    on three paper-boxes pictures)."""
    features = _cpu_features()
    levels = [name.lower() for name in _DISPATCH_LEVELS if features.get(name)]
    disabled = os.environ.get("OPENCV_CPU_DISABLE", "").strip()
    return " ".join([*levels, *([f"opencv-without:{disabled}"] if disabled else [])])


def _version(names: tuple[str, ...]) -> str:
    """The installed version of the first of ``names`` that is installed, as
    ``importlib.metadata.version`` gives it; "absent" if none is."""
    for name in names:
        found = _dist_info_version(name)
        if found is _NOT_INSTALLED:
            continue
        if found is None:  # a place only importlib reads (a zip, an egg, a custom finder)
            from importlib import metadata

            try:
                found = metadata.version(name)
            except metadata.PackageNotFoundError:
                continue
        return str(found)
    return "absent"


_NOT_INSTALLED = object()
"""Every place on sys.path was read and none holds the distribution."""


def _dist_info_version(name: str) -> str | object | None:
    """The version ``importlib.metadata.version(name)`` gives, found the way it finds it (the
    first matching ``*.dist-info`` or ``*.egg-info`` entry along ``sys.path``, each folder in
    ``os.listdir`` order), read from that folder's METADATA; ``_NOT_INSTALLED`` when every
    folder on ``sys.path`` was read and holds none; None wherever importlib would look at
    something this does not read (a zip, an egg, an egg-info, another finder of
    distributions on ``sys.meta_path``, metadata it cannot parse): the caller then asks
    importlib. Importing importlib.metadata costs 15 ms of every command that opens the view
    store; this reads only what it would."""
    if any(hasattr(f, "find_distributions") and not _is_path_finder(f) for f in sys.meta_path):
        return None
    want = _normalized(name)
    for entry in sys.path:
        root = entry or "."
        try:
            children = os.listdir(root)
        except OSError:
            if os.path.exists(root):  # a zip file on sys.path: importlib reads inside it
                return None
            continue
        if os.path.basename(root).lower().endswith(".egg"):
            return None
        for child in children:
            low = child.lower()
            if not low.endswith((".dist-info", ".egg-info")):
                continue
            if _normalized(low.rpartition(".")[0].partition("-")[0]) != want:
                continue
            if low.endswith(".egg-info"):
                return None
            return _metadata_version(os.path.join(root, child))
    return _NOT_INSTALLED


def _is_path_finder(finder: object) -> bool:
    from importlib.machinery import PathFinder

    return finder is PathFinder


def _metadata_version(folder: str) -> str | None:
    """The ``Version`` header of a dist-info folder's METADATA (PKG-INFO if it has none)."""
    for file in ("METADATA", "PKG-INFO"):
        try:
            with open(os.path.join(folder, file), encoding="utf-8") as f:
                for line in f:
                    if line.lower().startswith("version:"):
                        return line.split(":", 1)[1].strip()
                    if not line.strip():  # the end of the headers
                        break
            return None
        except FileNotFoundError:
            continue
        except (OSError, UnicodeDecodeError):
            return None
    return None


def _normalized(name: str) -> str:
    return re.sub(r"[-_.]+", "_", name).lower()


def default_root() -> Path:
    """The store's folder: $DMARL_CACHE_DIR, $XDG_CACHE_HOME/dmarl or ~/.cache/dmarl."""
    explicit = os.environ.get(_ENV_DIR, "").strip()
    if explicit:
        try:
            return Path(explicit).expanduser()
        except RuntimeError:  # ~name of no user here, or ~ with no home to expand to
            raise CacheError(
                f"bad {_ENV_DIR}={explicit!r}: its ~ names no home folder here; give the folder's full path"
            ) from None
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    return (Path(xdg) if xdg else Path.home() / ".cache") / "dmarl"


def enabled() -> bool:
    """False when ``DMARL_CACHE`` says off; a value that is neither on nor off is refused."""
    raw = os.environ.get(_ENV_SWITCH, "").strip().lower()
    if raw in _OFF:
        return False
    if raw in _ON:
        return True
    raise CacheError(f"bad {_ENV_SWITCH}={raw!r}: expected on or off")


def max_bytes_from_env() -> int:
    raw = os.environ.get(_ENV_MAX, "").strip()
    if not raw:
        return DEFAULT_MAX_MB * 2**20
    try:
        mb = int(raw)
    except ValueError:
        mb = 0
    if mb < 1:
        raise CacheError(f"bad {_ENV_MAX}={raw!r}: expected the store's bound in MB, an integer >= 1")
    return mb * 2**20


@dataclass
class StoreStats:
    """What one store object did (for ``dmarl cache info``, tests and benchmarks)."""

    hits: int = 0
    misses: int = 0
    corrupt: int = 0
    """Entries found damaged (bad checksum, truncated, wrong header) or unreadable (a folder
    in their place, another user's file) and not used."""
    writes: int = 0
    unwritable: int = 0
    """Entries not stored: something that cannot be replaced holds their place, or the folder
    could not take them (a full disk, a read-only folder: ``ViewStore.write_failure``)."""
    evicted: int = 0


@dataclass(frozen=True)
class StoreInfo:
    root: str
    max_bytes: int
    entries: dict[str, int] = field(default_factory=dict)
    """Entries per kind."""
    bytes: dict[str, int] = field(default_factory=dict)
    """Bytes per kind."""
    corrupt: int | None = None
    """Entries that failed their checksum (only when verified)."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "root": self.root,
            "max_bytes": self.max_bytes,
            "entries": dict(self.entries),
            "bytes": dict(self.bytes),
            "total_entries": sum(self.entries.values()),
            "total_bytes": sum(self.bytes.values()),
            "corrupt": self.corrupt,
        }


class ViewStore:
    """Checksummed entries of named arrays in a folder, addressed by ``(kind, digest)``."""

    def __init__(self, root: Path, max_bytes: int = DEFAULT_MAX_MB * 2**20, create: bool = True) -> None:
        """``create`` False (``dmarl cache info`` and ``clear``): a folder that does not exist
        yet is not made, and reads as an empty store."""
        if max_bytes < 1:
            raise CacheError(f"bad store bound {max_bytes} bytes: expected >= 1")
        self.root = Path(root)
        self.base = self.root / f"v{FORMAT}"
        self.max_bytes = int(max_bytes)
        self.stats = StoreStats()
        self._written_since_scan = 0
        self._scanned = False
        self._touched: set[Path] = set()
        self.write_failure: str | None = None
        """Why an entry could not be written (the first such write; ``put``), else None."""
        if not create and not os.path.lexists(self.base):
            # nothing to read yet (no folder, or one without this format's entries: nothing
            # is made in it); but say so now if the folder could not be made either (a
            # mission would find the store unusable, and `cache info` used to call it on)
            above = next((a for a in (self.root, *self.root.parents) if os.path.lexists(a)), None)
            if above is not None and not above.is_dir():
                raise CacheError(self._unusable(f"{above} is a file, not a folder"))
            if above is not None and not os.access(above, os.W_OK | os.X_OK):
                raise CacheError(self._unusable(f"{above} is not writable"))
            return
        try:
            self.base.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise CacheError(self._unusable(e.strerror or str(e))) from None
        if not os.access(self.base, os.W_OK | os.X_OK):
            raise CacheError(self._unusable("not writable"))

    def _unusable(self, why: str) -> str:
        return (
            f"view store folder {self.root} is unusable ({why}): set {_ENV_DIR} to a writable "
            f"folder, or {_ENV_SWITCH}=off to run without the store"
        )

    @staticmethod
    def from_env() -> ViewStore | None:
        """The store the environment asks for, or None when ``DMARL_CACHE=off``."""
        if not enabled():
            return None
        return ViewStore(default_root(), max_bytes_from_env())

    # ------------------------------------------------------------------ entries

    def path(self, kind: str, key: str) -> Path:
        if not kind.isidentifier() or len(key) != 64 or any(c not in "0123456789abcdef" for c in key):
            raise ValueError(f"bad store address {kind!r}/{key!r}")
        return self.base / kind / f"{key}.bin"

    def get(self, kind: str, key: str) -> Arrays | None:
        """The arrays stored under ``(kind, key)``, read-only; None when absent or corrupt."""
        path = self.path(kind, key)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            self.stats.misses += 1
            return None
        except OSError:  # a folder in its place, another user's file, a bad sector: never
            self.stats.corrupt += 1  # trusted, recomputed (the store only saves time)
            self.stats.misses += 1
            return None
        arrays = decode(data, kind, key)
        if arrays is None:
            self.stats.corrupt += 1
            self.stats.misses += 1
            # gone, so that it is written afresh where it is computed again (a view's match
            # tables may come back from its partners' entries instead, and then never were)
            with contextlib.suppress(OSError):
                path.unlink(missing_ok=True)
            return None
        self.stats.hits += 1
        if path not in self._touched:  # least recently used = oldest mtime: a read refreshes it
            self._touched.add(path)
            with contextlib.suppress(OSError):  # evicted by another process meanwhile: harmless
                os.utime(path)
        return arrays

    def put(self, kind: str, key: str, arrays: Mapping[str, npt.ArrayLike]) -> bool:
        """Store ``arrays`` under ``(kind, key)`` (temporary file + atomic rename); whether it
        was stored. A write the folder cannot take (a full disk, a quota, a folder made
        read-only meanwhile) is no error: the store only saves time, so the entry is not kept
        (a miss next time, nothing half-written left), ``write_failure`` says why, and this
        store writes nothing more (a full disk stays full; its last blocks are the
        recording's). Only a bad address or array raises."""
        path = self.path(kind, key)
        data = encode(kind, key, arrays)
        if self.write_failure is not None:
            self.stats.unwritable += 1
            return False
        tmp = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=path.parent)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
        except OSError as e:  # the folder cannot take a file: nothing more is written to it
            _discard(tmp)
            self.stats.unwritable += 1
            self.write_failure = (
                f"view store folder {self.root} cannot take entries (writing {path.name}: "
                f"{e.strerror or e}); they are computed again next time"
            )
            return False
        except BaseException:
            _discard(tmp)
            raise
        try:
            os.replace(tmp, path)
        except OSError:  # only this entry's place is taken (a folder, another user's file)
            _discard(tmp)
            self.stats.unwritable += 1
            return False
        except BaseException:
            _discard(tmp)
            raise
        self.stats.writes += 1
        self._touched.add(path)
        self._written_since_scan += len(data)
        if not self._scanned or self._written_since_scan > self.max_bytes // 20:
            self.evict()
        return True

    # ------------------------------------------------------------------ housekeeping

    def _files(self) -> Iterator[tuple[str, os.DirEntry[str]]]:
        """Every entry file (and temporary file) of the store: ``v<N>/<kind>/<64 hex>.bin``
        and ``v<N>/<kind>/.tmp-*``, nothing else, so that a store pointed at a folder that
        holds other files (a home folder, a project) never counts or deletes them. A folder
        this process may not list (another user's, in a shared store) is passed over: its
        entries are not this process's to count or evict."""
        for version in _listing(self.root):
            if not _VERSION_DIR.fullmatch(version.name) or not version.is_dir(follow_symlinks=False):
                continue
            for kind in _listing(version.path):
                if not kind.name.isidentifier() or not kind.is_dir(follow_symlinks=False):
                    continue
                for entry in _listing(kind.path):
                    if _ENTRY_FILE.fullmatch(entry.name) and entry.is_file(follow_symlinks=False):
                        yield kind.name, entry

    def evict(self) -> int:
        """Delete the least recently used entries while the store exceeds its bound (and
        temporary files left by killed processes); returns how many entries went."""
        self._scanned, self._written_since_scan = True, 0
        now = time.time()
        files: list[tuple[float, int, str]] = []
        total = 0
        for _, entry in self._files():
            try:
                st = entry.stat()
            except OSError:
                continue
            if entry.name.startswith(".tmp-"):
                if now - st.st_mtime > STALE_TMP_S:
                    with contextlib.suppress(OSError):  # not ours to delete: left alone
                        Path(entry.path).unlink(missing_ok=True)
                continue
            files.append((st.st_mtime, st.st_size, entry.path))
            total += st.st_size
        gone = 0
        if total > self.max_bytes:
            files.sort()
            for _, size, p in files:
                if total <= EVICT_TO * self.max_bytes:
                    break
                try:
                    Path(p).unlink(missing_ok=True)
                except OSError:  # another user's entry in a shared folder: left alone
                    continue
                total -= size
                gone += 1
        self.stats.evicted += gone
        return gone

    def info(self, verify: bool = False) -> StoreInfo:
        """Entries and bytes per kind; with ``verify`` every checksum is checked too."""
        entries: dict[str, int] = {}
        sizes: dict[str, int] = {}
        corrupt = 0
        for kind, entry in self._files():
            if entry.name.startswith(".tmp-"):
                continue
            try:  # an entry another process evicts meanwhile is not counted
                size = entry.stat().st_size
                data = Path(entry.path).read_bytes() if verify else b""
            except OSError:
                continue
            entries[kind] = entries.get(kind, 0) + 1
            sizes[kind] = sizes.get(kind, 0) + size
            if verify and decode(data, kind, entry.name.removesuffix(".bin")) is None:
                corrupt += 1
        return StoreInfo(str(self.root), self.max_bytes, entries, sizes, corrupt if verify else None)

    def clear(self) -> int:
        """Delete every entry (of every format version) this process may delete; returns
        how many (another user's entries in a shared folder stay). A temporary file goes
        only when stale, as in ``evict``: a younger one is another process's write in
        flight, whose rename would fail (and stop its mission) if it went."""
        n = 0
        now = time.time()
        for _, entry in list(self._files()):
            tmp = entry.name.startswith(".tmp-")
            try:
                if tmp and now - entry.stat().st_mtime <= STALE_TMP_S:
                    continue
                Path(entry.path).unlink(missing_ok=True)
            except OSError:
                continue
            n += 0 if tmp else 1
        return n


_VERSION_DIR = re.compile(r"v[0-9]+")
_ENTRY_FILE = re.compile(r"[0-9a-f]{64}\.bin|\.tmp-[A-Za-z0-9_]+")
"""The names the store writes (``path`` and ``put``'s temporary files): all it ever touches."""


def _discard(tmp: str | None) -> None:
    """Remove a temporary file ``put`` made (if any); one that cannot go is left to eviction."""
    if tmp is not None:
        with contextlib.suppress(OSError):
            Path(tmp).unlink(missing_ok=True)


def _listing(folder: str | Path) -> list[os.DirEntry[str]]:
    try:
        with os.scandir(folder) as it:
            return list(it)
    except OSError:  # gone meanwhile, or not ours to read
        return []


# ----------------------------------------------------------------------------- format


def encode(kind: str, key: str, arrays: Mapping[str, npt.ArrayLike]) -> bytes:
    """One entry's bytes (see the module doc)."""
    table = []
    chunks = []
    offset = 0
    for name, value in arrays.items():
        a = np.ascontiguousarray(value)
        if a.dtype.name not in _DTYPES:
            raise ValueError(f"store entries hold {', '.join(_DTYPES)} arrays, not {a.dtype}")
        raw = a.tobytes()
        table.append([name, a.dtype.name, list(a.shape), offset, len(raw)])
        chunks.append(raw)
        offset += len(raw)
    header = json.dumps({"kind": kind, "key": key, "arrays": table}, separators=(",", ":")).encode()
    body = b"".join([MAGIC, len(header).to_bytes(4, "little"), header, *chunks])
    return body + zlib.crc32(body).to_bytes(4, "little")


def decode(data: bytes, kind: str, key: str) -> Arrays | None:
    """The arrays of an entry, or None when it is not a whole, intact entry of (kind, key)."""
    if len(data) < len(MAGIC) + 4 + 4 or not data.startswith(MAGIC):
        return None
    body = memoryview(data)[:-4]
    if zlib.crc32(body) != int.from_bytes(data[-4:], "little"):
        return None
    n = int.from_bytes(data[8:12], "little")
    start = 12 + n
    try:
        header = json.loads(bytes(body[12:start]))
        if header.get("kind") != kind or header.get("key") != key:
            return None
        out: Arrays = {}
        for name, dtype, shape, offset, size in header["arrays"]:
            if dtype not in _DTYPES or offset < 0 or start + offset + size > len(body):
                return None
            a = np.frombuffer(
                data, dtype=np.dtype(dtype), count=size // np.dtype(dtype).itemsize, offset=start + offset
            )
            out[str(name)] = a.reshape(shape)
    except (ValueError, TypeError, KeyError):
        return None
    return out
