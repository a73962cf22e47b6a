"""The shared policy network (the paper's: fully connected, softmax over 4 actions).

All drones share one set of parameters; the input is the encoded observation of
``dmarl.core.grid.encode_observation`` (one-hot cell + normalised visit counts).
Initialisation draws from an explicit ``torch.Generator`` when one is given (the same
distribution as ``torch.nn.Linear``'s default), so a seeded run never touches torch's
global RNG. Imports: torch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from dmarl.core.grid import N_ACTIONS


class PolicyNetwork(nn.Module):
    """Fully connected layers with tanh, then a softmax over the actions."""

    def __init__(
        self,
        obs_dim: int,
        hidden: Sequence[int] = (64,),
        n_actions: int = N_ACTIONS,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.hidden = tuple(int(h) for h in hidden)
        self.n_actions = n_actions
        layers: list[nn.Module] = []
        width = obs_dim
        for h in self.hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        layers.append(nn.Linear(width, n_actions))
        self.body = nn.Sequential(*layers)
        if generator is not None:
            self.reset_parameters(generator)

    def reset_parameters(self, generator: torch.Generator) -> None:
        """Re-draw every weight and bias as ``nn.Linear`` does (U(-1/sqrt(fan_in), +)),
        from ``generator``."""
        with torch.no_grad():
            for layer in self.body:
                if isinstance(layer, nn.Linear):
                    bound = 1.0 / math.sqrt(layer.in_features)
                    nn.init.uniform_(layer.weight, -bound, bound, generator=generator)
                    nn.init.uniform_(layer.bias, -bound, bound, generator=generator)

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.body(obs)
        return out

    def log_probs(self, obs: torch.Tensor) -> torch.Tensor:
        """Log action probabilities, shape (..., n_actions)."""
        return torch.log_softmax(self.logits(obs), dim=-1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Action probabilities, shape (..., n_actions)."""
        return torch.softmax(self.logits(obs), dim=-1)
