"""What-if rewards: a recording's returns under another reward config, without flying again.

The drones fly the logged path (same actions, same pictures, same descriptors); only the
reward changes: :class:`~dmarl.replay.fold.MissionFold` refolds the events under the other
:class:`~dmarl.config.RewardConfig` (a new ``hamming_threshold`` also rebuilds the descriptor
database with it). ``illegal_rule`` cannot be changed this way: under 'terminate' an illegal
move ends the drone's episode, so the flight itself would differ.

A what-if file is TOML holding either a ``[reward]`` table or the reward keys at the top
level; keys it leaves out keep the recording's values. Imports: stdlib, dmarl.config,
dmarl.errors, dmarl.replay.fold.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dmarl.config import MissionConfig, RewardConfig, from_dict, read_toml, to_dict
from dmarl.errors import ConfigError
from dmarl.replay.fold import EpisodeTotals


def parse_reward_config(
    data: dict[str, Any], cfg: MissionConfig, source: str = "reward config"
) -> RewardConfig:
    """The recording's reward config with the keys of ``data`` (a TOML/JSON table) applied."""
    table = data.get("reward", data) if isinstance(data.get("reward"), dict) else data
    if table is not data:
        others = sorted(k for k in data if k != "reward")
    else:  # reward keys at the top level: a table there is another section ([grid]), no reward key
        others = sorted(f"[{k}]" for k, v in data.items() if isinstance(v, dict))
    if others:
        raise ConfigError(
            f"{source}: a what-if changes only the reward; found other keys {', '.join(others)} "
            "(expected a [reward] table or reward keys only)"
        )
    try:
        other = from_dict({"reward": table}, base=cfg).reward
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None
    if other.illegal_rule != cfg.reward.illegal_rule:
        raise ConfigError(
            f"{source}: reward.illegal_rule {other.illegal_rule!r} differs from the recording's "
            f"{cfg.reward.illegal_rule!r}; that changes the flight, not only its rewards: "
            "fly the mission again"
        )
    return other


def load_reward_config(path: Path, cfg: MissionConfig) -> RewardConfig:
    """Read a what-if reward config file (see module doc)."""
    data = read_toml(path, "reward config")
    return parse_reward_config(data, cfg, str(path))


def reward_changes(base: RewardConfig, other: RewardConfig) -> dict[str, tuple[Any, Any]]:
    """Field -> (recording's value, what-if value) of every reward field that differs."""
    a, b = to_dict(base), to_dict(other)
    return {k: (a[k], b[k]) for k in a if a[k] != b[k]}


@dataclass(frozen=True)
class WhatIfRow:
    episode: int
    drone: str
    logged: float
    """Return from the logged rewards."""
    what_if: float
    """Return under the other reward config."""
    new_features: int
    """New descriptors under the other config's threshold."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "episode": self.episode,
            "drone": self.drone,
            "return_logged": self.logged,
            "return_what_if": self.what_if,
            "new_features_what_if": self.new_features,
        }


def what_if_rows(episodes: list[EpisodeTotals]) -> list[WhatIfRow]:
    """Side-by-side returns of a what-if fold's episodes."""
    return [
        WhatIfRow(e.episode, d, t.return_logged, t.return_recomputed, t.new_features)
        for e in episodes
        for d, t in e.drones.items()
    ]
