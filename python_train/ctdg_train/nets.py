"""The building blocks every model here shares: a ReLU MLP trunk and the statistics that
standardise its inputs and targets (kept as buffers in each model, so exported graphs take and
return raw values, contract §2)."""

from __future__ import annotations

import torch
from torch import nn


def mlp(width: int, hidden) -> tuple[nn.Sequential, int]:
    """Linear + ReLU layers of the `hidden` widths from `width` inputs, and the last width
    (the head that follows is the caller's)."""
    layers = []
    for h in hidden:
        layers += [nn.Linear(width, h), nn.ReLU()]
        width = h
    return nn.Sequential(*layers), width


def mean_std(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-column mean and std over the first dimension; a constant column keeps std 1, so
    standardising it leaves it at 0 instead of dividing by 0."""
    std = x.std(0)
    return x.mean(0), torch.where(std > 1e-6, std, torch.ones_like(std))


class StateStandardiser(nn.Module):
    """The state standardisation of a policy's network (d3qn.QNetwork, td3's): buffers
    `state_mean` and `state_std` [N_S, D], fitted to the training states and folded into the
    exported graph's first layer (export.fold_standardisation)."""

    def __init__(self, stack_len: int, state_dim: int):
        super().__init__()
        self.register_buffer("state_mean", torch.zeros(stack_len, state_dim))
        self.register_buffer("state_std", torch.ones(stack_len, state_dim))

    def fit_normalisation(self, state: torch.Tensor) -> None:
        """Per-frame, per-dimension statistics of the training states; a constant column keeps std 1."""
        mean, std = mean_std(state)
        self.state_mean.copy_(mean)
        self.state_std.copy_(std)

    def standardised(self, state: torch.Tensor) -> torch.Tensor:
        """Raw states [B, N_S, D] -> standardised, flattened [B, N_S * D]."""
        return ((state - self.state_mean) / self.state_std).flatten(1)
