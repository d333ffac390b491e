"""MQL's networks (Fakoor et al. 2020): TD3's actor and twin critic, each reading the task
through its own one-layer GRU over the recent history (docs/design.md, "The MQL base").

A history is `[B, H, A + 1 + O]`: the previous H steps' (action, reward, observation), the
observation being the one the action was taken in, oldest first, zeros before the episode
began. Only the GRU's final hidden state is used (the context).
The networks are initialised on the CPU from the seeded global generator and then moved
to `run.device` (`Nets.to`), so CPU runs keep their numbers.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import nn


def mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class HistoryContext(nn.Module):
    """A one-layer GRU from a zero state over the history; its final state is the context."""

    def __init__(self, input_dim: int, hidden: int) -> None:
        super().__init__()
        self.hidden = int(hidden)
        self.gru = nn.GRU(input_dim, self.hidden, num_layers=1, batch_first=True)

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        h0 = history.new_zeros((1, history.shape[0], self.hidden))
        _, h = self.gru(history, h0)
        return h.squeeze(0)


class Actor(nn.Module):
    """Deterministic policy tanh(MLP([s, context])) in [-1, 1]."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int], ctx: int) -> None:
        super().__init__()
        self.context = HistoryContext(action_dim + 1 + obs_dim, ctx)
        self.net = mlp([obs_dim + ctx, *hidden, action_dim])

    def forward(self, obs: torch.Tensor, history: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(torch.cat([obs, self.context(history)], -1)))


class TwinCritic(nn.Module):
    """Q1, Q2 on [s, a, context], one GRU for both heads."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int], ctx: int) -> None:
        super().__init__()
        self.context = HistoryContext(action_dim + 1 + obs_dim, ctx)
        self.q1 = mlp([obs_dim + action_dim + ctx, *hidden, 1])
        self.q2 = mlp([obs_dim + action_dim + ctx, *hidden, 1])

    def forward(
        self, obs: torch.Tensor, action: torch.Tensor, history: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, action, self.context(history)], -1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)

    def first(self, obs: torch.Tensor, action: torch.Tensor, history: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, action, self.context(history)], -1)
        return self.q1(x).squeeze(-1)


@dataclass
class Nets:
    """Actor, critic and their target copies (TD3)."""

    actor: Actor
    critic: TwinCritic
    actor_target: Actor
    critic_target: TwinCritic

    @staticmethod
    def build(obs_dim: int, action_dim: int, hidden: list[int], ctx: int) -> Nets:
        actor = Actor(obs_dim, action_dim, hidden, ctx)
        critic = TwinCritic(obs_dim, action_dim, hidden, ctx)
        return Nets(actor, critic, copy.deepcopy(actor), copy.deepcopy(critic))

    def copy(self) -> Nets:
        """Independent copies (adaptation changes these, never the meta-trained ones)."""
        return Nets(
            copy.deepcopy(self.actor),
            copy.deepcopy(self.critic),
            copy.deepcopy(self.actor_target),
            copy.deepcopy(self.critic_target),
        )

    def modules(self) -> tuple[nn.Module, nn.Module, nn.Module, nn.Module]:
        return (self.actor, self.critic, self.actor_target, self.critic_target)

    def to(self, device: torch.device | str) -> Nets:
        """All four networks moved to `device` in place (before any optimiser holds them)."""
        for m in self.modules():
            m.to(device)
        return self

    @property
    def device(self) -> torch.device:
        return next(self.actor.parameters()).device

    def state_dict(self) -> dict[str, dict[str, torch.Tensor]]:
        names = ("actor", "critic", "actor_target", "critic_target")
        return {n: m.state_dict() for n, m in zip(names, self.modules(), strict=True)}

    def load_state_dict(self, state: dict[str, dict[str, torch.Tensor]]) -> None:
        names = ("actor", "critic", "actor_target", "critic_target")
        for n, m in zip(names, self.modules(), strict=True):
            m.load_state_dict(state[n])
