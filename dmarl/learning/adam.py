"""Adam without ``torch.optim``: the same update, bit for bit, minus a second of imports.

Role: creating the first ``torch.optim`` optimizer of a process imports ``torch._dynamo``
(about 1 s here, more than a whole 10,000-episode pretraining). :class:`Adam` performs
exactly the arithmetic of ``torch.optim.Adam``'s single-tensor path with its defaults (the
path a CPU run takes: betas 0.9 / 0.999, eps 1e-8, no weight decay, no amsgrad), in the
same order on the same dtypes, so the parameters it produces are identical
(tests/test_learning_pretrain.py holds them equal over many steps). It offers what
``dmarl.learning.reinforce.update`` calls: ``zero_grad(set_to_none=True)`` and ``step()``.
Imports: torch.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

BETA1, BETA2, EPS = 0.9, 0.999, 1e-8
"""torch.optim.Adam's defaults."""


class Adam:
    """``torch.optim.Adam(params, lr)`` with default betas, eps and no weight decay."""

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float) -> None:
        self.params = list(params)
        self.lr = float(lr)
        self._step = [torch.tensor(0.0, dtype=torch.float32) for _ in self.params]
        self._exp_avg = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self._exp_avg_sq = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            if set_to_none:
                p.grad = None
            elif p.grad is not None:
                p.grad.zero_()

    @torch.no_grad()  # type: ignore[misc, unused-ignore]  # untyped in some torch versions
    def step(self) -> None:
        for p, step_t, exp_avg, exp_avg_sq in zip(
            self.params, self._step, self._exp_avg, self._exp_avg_sq, strict=True
        ):
            grad = p.grad
            if grad is None:
                continue
            step_t += 1
            exp_avg.lerp_(grad, 1 - BETA1)
            exp_avg_sq.mul_(BETA2).addcmul_(grad, grad, value=1 - BETA2)
            step = step_t.item()
            bias_correction1 = 1 - BETA1**step
            bias_correction2 = 1 - BETA2**step
            step_size = self.lr / bias_correction1
            bias_correction2_sqrt = bias_correction2**0.5
            denom = (exp_avg_sq.sqrt() / bias_correction2_sqrt).add_(EPS)
            p.addcdiv_(exp_avg, denom, value=-step_size)
