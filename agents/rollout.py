"""Rollouts and the A3C loss: K environments stepped together behind one batched forward pass.

A worker of agents.train owns an EnvGroup. With one env (the default, the paper's A3C) a rollout stops
at the episode's end, as the reference does; with several, the envs act in lockstep through one
batched forward and backward (the network's per-call overhead dominates at batch 1: 4.5 ms a sample
against 1.4 at 8, bench/train_throughput.py), and a rollout runs on across episode ends, each row
resetting its own LSTM state.

An episode cut by the step limit is not a terminal state (Gymnasium's terminated vs truncated): its
return is bootstrapped from the critic's value of the last observation. Checkpoints trained before
2026-12-23 valued every cut episode 0 there (README, "Checkpoints").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .aion_policy import gated_logits


@dataclass
class Batch:
    """T steps of K envs. ``cont[t, k]`` is 0 where step t ended env k's episode; ``end_value`` is then
    its bootstrap (0 after a terminal state, the critic's value of the last observation after a cut);
    ``boot`` values the state after the last step."""

    logp: torch.Tensor
    value: torch.Tensor
    entropy: torch.Tensor
    reward: torch.Tensor
    cont: torch.Tensor
    end_value: torch.Tensor
    boot: torch.Tensor
    episodes: list[tuple[float, int, dict]] = field(default_factory=list)
    """(return, length, last info) of each episode that ended in this rollout, unscaled."""

    @property
    def steps(self) -> int:
        return int(self.reward.numel())


def a3c_loss(b: Batch, gamma: float, gae_tau: float, entropy_coef: float, value_coef: float) -> torch.Tensor:
    """policy + value_coef * value - entropy_coef * entropy, summed over the batch, with GAE
    (docs/reference.md section 3); returns and advantages never cross an episode's end."""
    R = b.boot
    gae = torch.zeros_like(b.boot)
    next_v = b.boot
    policy_loss = torch.zeros(())
    value_loss = torch.zeros(())
    for t in reversed(range(b.reward.shape[0])):
        c = b.cont[t]
        R = b.reward[t] + gamma * (c * R + (1 - c) * b.end_value[t])
        value_loss = value_loss + 0.5 * (R - b.value[t]).pow(2).sum()
        nv = c * next_v + (1 - c) * b.end_value[t]
        delta = b.reward[t] + gamma * nv - b.value[t].detach()
        gae = delta + gamma * gae_tau * c * gae
        policy_loss = policy_loss - (b.logp[t] * gae).sum() - entropy_coef * b.entropy[t].sum()
        next_v = b.value[t].detach()
    return policy_loss + value_coef * value_loss


def stack_obs(obs: list[dict], keys: tuple[str, ...]) -> dict[str, torch.Tensor]:
    """Observations (numpy dicts) -> one batch, row k from env k."""
    return {k: torch.from_numpy(np.stack([o[k] for o in obs])) for k in keys if k in obs[0]}


class EnvGroup:
    """K envs with their running episodes: observation, LSTM state, previous action, return so far."""

    def __init__(self, envs: list[Any], keys: tuple[str, ...], n_actions: int, state: tuple[torch.Tensor, torch.Tensor],
                 seeds: list[int], on_reset: Callable[[dict], None] = lambda info: None) -> None:
        self.envs, self.keys, self.n_actions, self.on_reset = envs, keys, n_actions, on_reset
        self.obs = []
        for env, seed in zip(envs, seeds, strict=True):
            o, info = env.reset(seed=seed)
            on_reset(info)
            self.obs.append(o)
        k = len(envs)
        self.state = state
        self.prev_a = torch.full((k,), n_actions)
        self.ret = [0.0] * k
        self.length = [0] * k

    def detach(self) -> None:
        self.state = (self.state[0].detach(), self.state[1].detach())

    def rollout(self, net: Any, steps: int, reward_scale: float = 1.0, done_gate: bool = False) -> Batch:
        """Act ``steps`` times in every env (one env: until its episode ends, if sooner)."""
        cols: dict[str, list[torch.Tensor]] = {k: [] for k in ("logp", "value", "entropy", "reward", "cont", "end_value")}
        episodes: list[tuple[float, int, dict]] = []
        k_envs = len(self.envs)
        for _ in range(steps):
            logits, value, self.state = net(stack_obs(self.obs, self.keys), self.prev_a, self.state)
            if done_gate:  # the masked policy is the one that acts and learns
                logits = torch.cat([gated_logits(logits[i:i + 1], o.get("f_bbox"), True) for i, o in enumerate(self.obs)])
            dist = torch.distributions.Categorical(logits=logits)
            a = dist.sample()
            rewards, cont, terminal = [], [], []
            for i, env in enumerate(self.envs):
                self.obs[i], r, term, trunc, info = env.step(int(a[i]))
                rewards.append(float(r))
                self.ret[i] += float(r)
                self.length[i] += 1
                cont.append(0.0 if term or trunc else 1.0)
                terminal.append(term)
                if term or trunc:
                    episodes.append((self.ret[i], self.length[i], info))
            self.prev_a = a.detach().clone()  # reset rows are written in place below; a stays as sampled
            end_value = torch.zeros(k_envs)
            if any(c == 0 and not t for c, t in zip(cont, terminal, strict=True)):
                with torch.no_grad():  # a cut episode: the critic values where it stopped, before the reset
                    v = net(stack_obs(self.obs, self.keys), self.prev_a, self.state)[1]
                end_value = torch.tensor([0.0 if t or c else float(v[i]) for i, (c, t) in enumerate(zip(cont, terminal, strict=True))])
            cols["logp"].append(dist.log_prob(a))
            cols["value"].append(value)
            cols["entropy"].append(dist.entropy())
            cols["reward"].append(reward_scale * torch.tensor(rewards))
            cols["cont"].append(torch.tensor(cont))
            cols["end_value"].append(end_value)
            if min(cont) == 0:
                self._reset_ended(cont)
                if k_envs == 1:
                    break
        if k_envs == 1 and cols["cont"][-1].item() == 0:
            boot = torch.zeros(1)  # the episode ended: a3c_loss bootstraps from end_value, never from boot
        else:
            with torch.no_grad():
                boot = net(stack_obs(self.obs, self.keys), self.prev_a, self.state)[1]
        return Batch(**{k: torch.stack(v) for k, v in cols.items()}, boot=boot, episodes=episodes)

    def _reset_ended(self, cont: list[float]) -> None:
        keep = torch.tensor(cont).unsqueeze(1)
        self.state = (self.state[0] * keep, self.state[1] * keep)  # a new episode starts from the zero state
        for i, c in enumerate(cont):
            if c == 0:
                self.obs[i], info = self.envs[i].reset()
                self.on_reset(info)
                self.prev_a[i] = self.n_actions
                self.ret[i], self.length[i] = 0.0, 0
