"""Soft actor-critic (Haarnoja et al., 2018) with the settings OGBench trains its locomotion experts with.

One ``SAC`` object holds a tanh-squashed Gaussian actor with state-dependent std, an ensemble of two critics
with their Polyak-averaged targets, a learned temperature, and one Adam over all of them. ``update(batch)``
is one gradient step on all three losses, each computed at the parameters from before the step (the
critic's target from the target critics, the actor's Q from the critics held constant, the temperature's
entropy from the actor's samples), then the targets' Polyak step. Settings and their sources:
``docs/ANTMAZE.md`` and ``SACConfig``.

Shapes: observations ``(batch, obs_dim)``, actions ``(batch, action_dim)`` in ``[-1, 1]``, rewards and masks
``(batch,)`` (mask 0 where the episode terminated, 1 where it went on or was only cut off by the time limit).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import asdict, dataclass
from itertools import pairwise

import torch
from torch import nn
from torch.nn import functional as F

LOG_2 = math.log(2.0)


@dataclass(frozen=True)
class SACConfig:
    """OGBench's SAC settings for its ``online-ant-xy`` expert: ``impls/agents/sac.py``'s ``get_config``, which
    ``data_gen_scripts/commands.sh`` does not override for the ant (docs/ANTMAZE.md has the sources)."""

    hidden: tuple[int, ...] = (256, 256)
    critics: int = 2
    batch_size: int = 256
    lr: float = 1e-4
    discount: float = 0.99
    tau: float = 0.005
    target_entropy_per_action_dim: float = -0.5  # target entropy = this * |A|
    init_temperature: float = 1.0
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    final_layer_scale: float = 0.01  # the actor's last layer starts this much smaller than Xavier
    backup_entropy: bool = True  # OGBench's: the critic's target is r + γ·m·(min Q' − α·log π(a'|s'))
    # Not a learning setting: bfloat16 autocast of the matmuls (docs/ANTMAZE.md, "Speed").
    bf16: bool = False

    def as_dict(self) -> dict:
        out = asdict(self)
        out["hidden"] = list(self.hidden)
        return out

    @classmethod
    def from_dict(cls, values: dict) -> SACConfig:
        values = dict(values)
        values["hidden"] = tuple(values["hidden"])
        return cls(**values)


def _full_precision():
    """Leaves any bfloat16 autocast of the caller for a block (the small output layers)."""
    return torch.autocast("cpu", enabled=False)


def _xavier(fan_in: int, fan_out: int, members: int | None = None) -> nn.Parameter:
    """Xavier-uniform weights laid out ``(in, out)`` (``x @ w``), one such matrix per ensemble member."""
    shape = (fan_in, fan_out) if members is None else (members, fan_in, fan_out)
    bound = math.sqrt(6.0 / (fan_in + fan_out))
    return nn.Parameter(torch.empty(shape).uniform_(-bound, bound))


class SquashedGaussianActor(nn.Module):
    """``obs -> (mean, log_std)`` of a Gaussian whose samples are squashed by tanh into the action box."""

    def __init__(self, obs_dim: int, action_dim: int, config: SACConfig):
        super().__init__()
        dims = [obs_dim, *config.hidden]
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in pairwise(dims))
        self.head = nn.Linear(dims[-1], 2 * action_dim)
        for layer in self.hidden:
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)
        nn.init.xavier_uniform_(self.head.weight, gain=config.final_layer_scale)
        nn.init.zeros_(self.head.bias)
        self.action_dim = action_dim
        self.log_std_range = (config.log_std_min, config.log_std_max)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = obs
        for layer in self.hidden:
            x = F.gelu(layer(x), approximate="tanh")
        with _full_precision():  # the head's outputs set the action and its log-probability: keep them fp32
            mean, log_std = self.head(x.float()).split(self.action_dim, dim=-1)
        return mean, log_std.clamp(*self.log_std_range)

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised squashed sample and its log-probability: ``(batch, action_dim)``, ``(batch,)``."""
        mean, log_std = self(obs)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        pre = mean + log_std.exp() * noise
        gaussian = -0.5 * noise.square() - log_std - 0.5 * math.log(2 * math.pi)
        # log |d tanh(u)/du| = log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|
        log_det = 2.0 * (LOG_2 - pre - F.softplus(-2.0 * pre))
        return torch.tanh(pre), (gaussian - log_det).sum(-1)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, generator: torch.Generator | None = None, deterministic: bool = False):
        """Actions for acting in the env: the squashed mean at temperature 0, else a sample."""
        if deterministic:
            return torch.tanh(self(obs)[0])
        return self.sample(obs, generator)[0]


class CriticEnsemble(nn.Module):
    """``(obs, action) -> Q`` for ``members`` independent MLPs, run as one batched matmul per layer.

    The first layer of every member reads the same input, so it is one ``(batch, in) @ (in, members * width)``
    product; the others are ``bmm`` over the members. ``weights()`` / ``forward(..., weights=)`` let a caller
    evaluate the critics with their parameters held constant (the actor's loss) or with the targets'.
    """

    def __init__(self, obs_dim: int, action_dim: int, config: SACConfig):
        super().__init__()
        m = config.critics
        dims = [obs_dim + action_dim, *config.hidden, 1]
        self.members = m
        self.first = _xavier(dims[0], dims[1] * m)  # member-major columns
        self.first_bias = nn.Parameter(torch.zeros(dims[1] * m))
        self.rest = nn.ParameterList(_xavier(a, b, members=m) for a, b in pairwise(dims[1:]))
        self.rest_bias = nn.ParameterList(nn.Parameter(torch.zeros(m, 1, b)) for b in dims[2:])

    def weights(self) -> list[torch.Tensor]:
        return [self.first, self.first_bias, *self.rest, *self.rest_bias]

    def forward(self, obs: torch.Tensor, action: torch.Tensor, weights: list[torch.Tensor] | None = None):
        """Q of every member: ``(members, batch)``."""
        first, first_bias, *others = self.weights() if weights is None else weights
        layers, biases = others[: len(others) // 2], others[len(others) // 2 :]
        x = torch.addmm(first_bias, torch.cat([obs, action], dim=-1), first)
        x = x.view(x.shape[0], self.members, -1).transpose(0, 1)  # (members, batch, width)
        for w, b in zip(layers[:-1], biases[:-1], strict=True):
            x = torch.baddbmm(b, F.gelu(x, approximate="tanh"), w)
        with _full_precision():  # Q in bf16 would round to 1/8 at |Q| ~ 20, above a step's reward differences
            return torch.baddbmm(biases[-1], F.gelu(x.float(), approximate="tanh"), layers[-1]).squeeze(-1)


class SAC(nn.Module):
    """Actor, critics, target critics, temperature, and their one optimizer."""

    def __init__(self, obs_dim: int, action_dim: int, config: SACConfig | None = None, seed: int = 0):
        super().__init__()
        self.config = config = config or SACConfig()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.actor = SquashedGaussianActor(obs_dim, action_dim, config)
            self.critic = CriticEnsemble(obs_dim, action_dim, config)
        self.target_critic = CriticEnsemble(obs_dim, action_dim, config).requires_grad_(False)
        self.target_critic.load_state_dict(self.critic.state_dict())
        self.log_temperature = nn.Parameter(torch.tensor(math.log(config.init_temperature)))
        self.target_entropy = config.target_entropy_per_action_dim * action_dim
        self.optimizer = torch.optim.Adam(
            [*self.actor.parameters(), *self.critic.parameters(), self.log_temperature], lr=config.lr, foreach=True
        )
        self.obs_dim, self.action_dim = obs_dim, action_dim

    def _autocast(self):
        if self.config.bf16:
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def losses(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None) -> dict[str, torch.Tensor]:
        """The critic, actor and temperature losses at the current parameters (their sum is what is stepped)."""
        cfg = self.config
        obs, action = batch["observations"], batch["actions"]
        temperature = self.log_temperature.exp()
        with self._autocast():
            with torch.no_grad():
                next_action, next_log_prob = self.actor.sample(batch["next_observations"], generator)
                next_q = self.target_critic(batch["next_observations"], next_action).min(0).values
                if cfg.backup_entropy:
                    next_q = next_q - temperature * next_log_prob
                target = batch["rewards"] + cfg.discount * batch["masks"] * next_q
            critic_loss = (self.critic(obs, action) - target).square().mean()

            new_action, log_prob = self.actor.sample(obs, generator)
            frozen = [w.detach() for w in self.critic.weights()]
            q = self.critic(obs, new_action, weights=frozen).min(0).values
            actor_loss = (temperature.detach() * log_prob - q).mean()
        entropy = -log_prob.detach().mean()
        temperature_loss = temperature * (entropy - self.target_entropy)
        return {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "temperature_loss": temperature_loss,
            "entropy": entropy,
            "q": q.detach().mean(),
        }

    def update(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None) -> dict[str, float]:
        """One gradient step on all three losses, then the target critics' Polyak step."""
        losses = self.losses(batch, generator)
        self.optimizer.zero_grad(set_to_none=True)
        (losses["critic_loss"] + losses["actor_loss"] + losses["temperature_loss"]).backward()
        self.optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(self.target_critic.weights(), self.critic.weights(), self.config.tau)
        with torch.no_grad():
            return {k: float(v) for k, v in losses.items()} | {"temperature": float(self.log_temperature.exp())}
