"""Oracles that `dmarl replay --verify` checks a recording against, beyond the fold.

The fold (:mod:`dmarl.replay.fold`) recomputes the rewards and every derived field from the
logged descriptors. This module adds the checks that need more than the events:

- :class:`PolicyOracle`: the behaviour policy's action probabilities, recomputed from each
  step's logged observation. A network policy is rebuilt from the checkpoint attached to the
  recording (whose SHA-256 must match the metadata's ``policy_sha256``), with both forward
  passes a mission may have flown it with (float64 numpy, float32 torch: whichever
  reproduces the logged probabilities; torch is imported only when needed); the built-in
  policies (random, sweep, greedy) are rebuilt from their name. The log-probability of the
  logged action is recomputed from those probabilities; for a deterministic policy the
  logged action must be the one it picks.
- :class:`RenderOracle`: for a simulated drone, the picture is rendered again (or read back
  from the view store) from the recorded face, cell and jitter variant, and its JPEG bytes,
  ORB keypoints and descriptors are compared exactly with the logged ones, its pose to
  :data:`POSE_TOLERANCE`.

Every check answers a list of :class:`~dmarl.replay.fold.Divergence`; none raises on a
mismatch. Imports: numpy, dmarl (torch lazily through dmarl.learning for network policies,
cv2 only through dmarl.features.cv, the renderer through dmarl.world).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dmarl.config import MissionConfig
from dmarl.core import grid
from dmarl.errors import DmarlError
from dmarl.log import events as ev
from dmarl.replay.fold import Divergence, short
from dmarl.words import counted

if TYPE_CHECKING:
    from dmarl.core.policy import Policy
    from dmarl.world.viewcache import ViewCache

POLICY_ATTACHMENT = "policy.safetensors"
"""Name of the attachment that holds the policy checkpoint."""
NETWORK_TOLERANCE = 2e-6
"""Largest difference allowed between a logged and a recomputed network probability. On the
machine that flew the mission the two are bit-identical; another CPU's vectorised float32
kernels round differently (measured: 8e-9 between the Intel and the AMD AVX-512 machines of
this project on the goldens; a float32 pass is up to 8e-7 from the float64 one in a
probability over random observations of each shipped network, so two float32 passes may
differ by twice that), which this absorbs. Another checkpoint differs by orders of
magnitude more."""
LOGP_TOLERANCE = 2e-5
"""The same for the logged action's log-probability: float32's error in a small
probability is relative, up to 7.3e-6 in its log from the float64 pass on the shipped
networks (measured), so two float32 passes may differ by twice that. A step counts as
reproduced only when one pass matches both its probabilities and its log-probability."""
POSE_TOLERANCE = 1e-9
"""Largest difference allowed between a logged and a recomputed pose's entries (metres for
the position; the rotation matrix's entries): a nanometre, far below any physical meaning and
far above the last-bit differences of another CPU's BLAS and vectorised trigonometry (a few
1e-16)."""
BUILTIN_POLICIES = ("random", "sweep", "greedy")


def same_pose(a: Any, b: Any) -> bool:
    """Whether two poses agree to :data:`POSE_TOLERANCE` in every entry (shapes equal)."""
    ra, rb = np.asarray(a.rotation, dtype=np.float64), np.asarray(b.rotation, dtype=np.float64)
    ta, tb = np.asarray(a.translation, dtype=np.float64), np.asarray(b.translation, dtype=np.float64)
    if ra.shape != rb.shape or ta.shape != tb.shape:
        return False
    return bool(np.all(np.abs(ra - rb) <= POSE_TOLERANCE) and np.all(np.abs(ta - tb) <= POSE_TOLERANCE))


def _div(e: ev.Step | ev.Capture, name: str, logged: Any, got: Any) -> Divergence:
    return Divergence(e.episode, e.step, e.drone, name, short(logged), short(got), type(e).__name__)


class PolicyOracle:
    """Recomputes the behaviour policy's probabilities for logged steps."""

    def __init__(
        self, policy: Policy, network: bool, alternatives: Sequence[Callable[[], Policy]] = ()
    ) -> None:
        self.policy = policy
        self.network = network
        self.tolerance = NETWORK_TOLERANCE if network else 0.0
        self.logp_tolerance = LOGP_TOLERANCE if network else 0.0
        self._scratch = np.random.default_rng(0)  # only feeds act()'s sampling; its action is unused
        self._alternatives = list(alternatives)
        """Other implementations of the same policy, built on first need (a network's
        float32 torch forward pass next to its float64 numpy one)."""
        self._candidates: list[Policy] = [policy]
        self._starts: dict[str, grid.Cell] = {}

    @staticmethod
    def from_recording(
        cfg: MissionConfig, metadata: Mapping[str, str], attachments: Sequence[tuple[str, str, bytes]]
    ) -> tuple[PolicyOracle | None, str | None, list[Divergence]]:
        """(oracle, why there is none, problems with the attached checkpoint)."""
        name = metadata.get("policy", "")
        blobs = [data for n, _, data in attachments if n == POLICY_ATTACHMENT]
        problems: list[Divergence] = []
        if blobs:
            data = blobs[0]
            want = metadata.get("policy_sha256", "")
            got = hashlib.sha256(data).hexdigest()
            if want != got:  # checked before the checkpoint is used: never run a network we cannot trust
                problems.append(Divergence(-1, -1, "", "policy_sha256", want or "''", got, "metadata"))
                return (
                    None,
                    f"the attached {POLICY_ATTACHMENT} does not have the recorded hash: not used",
                    problems,
                )
            from dmarl.learning.policies import NetworkPolicy
            from dmarl.learning.weights import check_grid, read_weights

            source = f"attachment {POLICY_ATTACHMENT}"
            try:
                weights = read_weights(data, source, finite=False)  # what it computed, NaN or not
                check_grid(weights.meta.grid, cfg.grid.rows, cfg.grid.cols, source)
            except DmarlError as e:
                problems.append(
                    Divergence(-1, -1, "", "policy checkpoint", POLICY_ATTACHMENT, str(e), "attachment")
                )
                return None, f"the attached checkpoint does not load: {e}", problems

            def torch_policy() -> Policy:
                from dmarl.learning import checkpoint as ck

                return NetworkPolicy(ck.from_bytes(data, source, finite=False), name)

            oracle = PolicyOracle(NetworkPolicy(weights, name), network=True, alternatives=[torch_policy])
            return oracle, None, problems
        if name in BUILTIN_POLICIES:
            from dmarl.learning.policies import load_policy

            return PolicyOracle(load_policy(name, cfg, seed=cfg.seed), network=False), None, problems
        return (
            None,
            f"policy {name!r} has no checkpoint attached: action probabilities not recomputed",
            problems,
        )

    def reset(self, starts: dict[str, grid.Cell]) -> None:
        self._starts = dict(starts)
        for p in self._candidates:
            p.reset(starts)

    def _same_probs(self, s: ev.Step, probs: tuple[float, ...]) -> bool:
        return len(s.action_probs) == len(probs) and all(
            abs(a - b) <= self.tolerance for a, b in zip(s.action_probs, probs, strict=False)
        )

    def _same_logp(self, s: ev.Step, probs: tuple[float, ...]) -> bool:
        logp = _logp(s, probs)
        return logp is None or abs(s.logp - logp) <= self.logp_tolerance

    def check(self, s: ev.Step) -> list[Divergence]:
        """Divergences of one logged step. The implementation that reproduced the last step
        is tried first; another (built when first needed) only when it does not reproduce
        it: both the probabilities and the logged action's log-probability (the float64
        pass can be within the tolerance of a float32 recording's probabilities while its
        log-probability of a small one is not)."""
        obs = np.asarray(s.observation, dtype=np.float32)
        legal = tuple(s.legal_mask)
        first = None
        probs_only = None  # the first implementation whose probabilities (not log-probability) agree
        choice = None
        for k in range(len(self._candidates) + len(self._alternatives)):
            if k == len(self._candidates):
                alt = self._alternatives.pop(0)()
                alt.reset(self._starts)
                self._candidates.append(alt)
            try:
                got = self._candidates[k].act(s.drone, obs, legal, self._scratch)
            except (DmarlError, ValueError, RuntimeError) as e:  # a network giving no probabilities
                return [_div(s, "action_probs", s.action_probs, f"no probabilities: {type(e).__name__}: {e}")]
            first = first if first is not None else got
            if self._same_probs(s, got.probs):
                if self._same_logp(s, got.probs):
                    choice = got
                    self._candidates.insert(0, self._candidates.pop(k))
                    break
                probs_only = probs_only if probs_only is not None else got
        out: list[Divergence] = []
        if choice is None:
            if probs_only is not None:
                return [_div(s, "logp", s.logp, _logp(s, probs_only.probs))]
            assert first is not None
            out.append(_div(s, "action_probs", s.action_probs, first.probs))
            return out
        if max(choice.probs) == 1.0 and s.action != choice.action:
            out.append(_div(s, "action", s.action, choice.action))
        return out


def _logp(s: ev.Step, probs: tuple[float, ...]) -> float | None:
    """The log-probability of the logged action under ``probs`` (None for an action out of range)."""
    if 0 <= s.action < len(probs):
        return math.log(max(probs[s.action], 1e-300))
    return None


@dataclass
class _Render:
    jpeg: bytes
    pose: Any
    keypoints: np.ndarray[Any, Any]
    descriptors: np.ndarray[Any, Any]


class RenderOracle:
    """Re-renders simulated pictures and re-extracts their features (through the view cache:
    a view the view store already holds is read back, not rendered again; the store's keys
    name the code that computed each entry, so a stored entry is what a render would give)."""

    def __init__(self, cfg: MissionConfig, views: ViewCache | None = None) -> None:
        if views is None:
            from dmarl.world.viewcache import ViewCache

            views = ViewCache(cfg)
        self.cfg = cfg
        self.views = views
        self.faces = {d.name: d.face for d in cfg.drones}
        self._cache: dict[tuple[str, int, int, int], _Render] = {}
        self.rendered = 0
        """Distinct views reproduced (rendered, or read back from the view store)."""

    def _render(self, face: str, row: int, col: int, variant: int) -> _Render:
        key = (face, row, col, variant)
        found = self._cache.get(key)
        if found is None:
            shot = self.views.shot(face, (row, col), variant)
            found = _Render(shot.jpeg, shot.pose, shot.keypoints, shot.descriptors)
            self._cache[key] = found
            self.rendered += 1
        return found

    def check(self, c: ev.Capture) -> list[Divergence]:
        out: list[Divergence] = []
        face = self.faces.get(c.drone)
        if face is None:
            return [_div(c, "drone", c.drone, "a configured drone")]
        if c.face != face:
            out.append(_div(c, "face", c.face, face))
        cam = self.cfg.camera
        for name, want in (("width", cam.width), ("height", cam.height)):
            if getattr(c, name) != want:
                out.append(_div(c, name, getattr(c, name), want))
        for name, fwant in (("fx", cam.fx), ("fy", cam.fy), ("cx", cam.cx), ("cy", cam.cy)):
            if getattr(c, name) != fwant:
                out.append(_div(c, name, getattr(c, name), fwant))
        if not (grid.inside((c.row, c.col), self.cfg.grid.rows, self.cfg.grid.cols)):
            out.append(
                _div(
                    c, "cell", (c.row, c.col), f"a cell of the {self.cfg.grid.rows}x{self.cfg.grid.cols} grid"
                )
            )
            return out
        try:
            r = self._render(face, c.row, c.col, c.variant)
        except DmarlError as e:
            out.append(_div(c, "variant", c.variant, str(e)))
            return out
        logged = self.views.logged_pose(face, (c.row, c.col), c.variant)
        if not same_pose(c.pose, logged):
            out.append(_div(c, "pose", c.pose.translation, logged.translation))
        if c.jpeg != r.jpeg:
            out.append(
                _div(c, "jpeg", counted(len(c.jpeg), "byte"), f"{counted(len(r.jpeg), 'byte')}, different")
            )
        if c.keypoints.shape != r.keypoints.shape or not np.array_equal(c.keypoints, r.keypoints):
            out.append(_div(c, "keypoints", c.keypoints, r.keypoints))
        if c.descriptors.shape != r.descriptors.shape or not np.array_equal(c.descriptors, r.descriptors):
            out.append(
                _div(c, "descriptors", counted(c.n, "descriptor"), f"{len(r.descriptors)}, not all equal")
            )
        return out


class SourceOracle:
    """For a flight against a recording served back (link 'replay'): every picture must be
    the source recording's own take of that face, cell and take index, bit for bit."""

    def __init__(self, views: Any) -> None:
        self.views = views
        self.checked = 0

    @staticmethod
    def from_metadata(metadata: Mapping[str, str]) -> tuple[SourceOracle | None, str | None]:
        """(oracle, why there is none)."""
        from pathlib import Path

        from dmarl.replay.views import file_sha256, read_views

        source = metadata.get("replay_source", "")
        if not source:
            return None, "flown against a recording that its metadata does not name: pictures not checked"
        path = Path(source)
        if not path.is_file():
            return None, f"source recording {source} not found: pictures not checked against it"
        if file_sha256(path) != metadata.get("replay_source_sha256", ""):
            return None, f"source recording {source} has changed since the flight: pictures not checked"
        return SourceOracle(read_views(path)), None

    def check(self, c: ev.Capture) -> list[Divergence]:
        takes = self.views.takes.get((c.face, (c.row, c.col)), [])
        if not 0 <= c.variant < len(takes):
            return [
                _div(
                    c, "variant", c.variant, f"one of the source's {counted(len(takes), 'take')} of this cell"
                )
            ]
        t = takes[c.variant]
        self.checked += 1
        out: list[Divergence] = []
        if c.jpeg != t.jpeg:
            out.append(
                _div(c, "jpeg", counted(len(c.jpeg), "byte"), f"{counted(len(t.jpeg), 'byte')}, different")
            )
        if not (  # copied from the source, not recomputed: bit for bit
            np.array_equal(c.pose.rotation, t.pose.rotation)
            and np.array_equal(c.pose.translation, t.pose.translation)
        ):
            out.append(_div(c, "pose", c.pose.translation, t.pose.translation))
        if not np.array_equal(c.keypoints, t.keypoints):
            out.append(_div(c, "keypoints", c.keypoints, t.keypoints))
        if not np.array_equal(c.descriptors, t.descriptors):
            out.append(
                _div(c, "descriptors", counted(c.n, "descriptor"), f"{len(t.descriptors)}, not all equal")
            )
        return out
