"""Training windows cut from the dataset's episodes, and the min-max normalizer (method.md §1.3-1.6).

Every episode (terminal row dropped) is front-padded with ``pad`` copies of its first state, then windows
of ``horizon`` frames are cut at every start that fits. With a temporal ``stride`` k a window keeps every
k-th state: a chunk of ``horizon`` frames then spans ``horizon * k`` environment steps, and the starts still
run over every environment step, so striding loses no training windows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

UNNORMALIZE_TOLERANCE = 1e-4


@dataclass(frozen=True)
class Normalizer:
    """Per-dimension min-max map to ``[-1, 1]``; stored in the model manifest."""

    low: tuple[float, ...]
    high: tuple[float, ...]

    @classmethod
    def fit(cls, values: np.ndarray) -> Normalizer:
        """Fit to all rows of ``values`` (rows, dim)."""
        values = np.asarray(values, dtype=np.float64).reshape(-1, np.shape(values)[-1])
        low, high = values.min(axis=0), values.max(axis=0)
        if np.any(high <= low):
            raise ValueError(f"normalizer: every dimension needs max > min, got min {low} and max {high}")
        return cls(tuple(float(v) for v in low), tuple(float(v) for v in high))

    @property
    def dim(self) -> int:
        return len(self.low)

    def _bounds(self, like: torch.Tensor | np.ndarray):
        if isinstance(like, torch.Tensor):
            low = torch.tensor(self.low, dtype=like.dtype, device=like.device)
            high = torch.tensor(self.high, dtype=like.dtype, device=like.device)
        else:
            low, high = np.asarray(self.low), np.asarray(self.high)
        return low, high

    def normalize(self, x):
        low, high = self._bounds(x)
        return 2.0 * (x - low) / (high - low) - 1.0

    def unnormalize(self, x):
        """Map back to world units. If any element lies outside ``[-1, 1]`` (beyond a 1e-4 tolerance) the
        whole array is clipped to ``[-1, 1]`` first, as the reference does."""
        low, high = self._bounds(x)
        if isinstance(x, torch.Tensor):
            if bool((x.abs() > 1.0 + UNNORMALIZE_TOLERANCE).any()):
                x = x.clamp(-1.0, 1.0)
        elif np.any(np.abs(x) > 1.0 + UNNORMALIZE_TOLERANCE):
            x = np.clip(x, -1.0, 1.0)
        return (x + 1.0) / 2.0 * (high - low) + low


@dataclass(frozen=True)
class WindowGeometry:
    """Chunk geometry in planner frames (after striding)."""

    horizon: int
    overlap: int
    stride: int = 1
    pad: int = 64

    def __post_init__(self) -> None:
        if self.horizon < 2 * self.overlap or self.overlap < 1:
            raise ValueError(
                f"chunk geometry: expected 1 <= overlap <= horizon / 2, got horizon {self.horizon}, "
                f"overlap {self.overlap}"
            )
        if self.stride < 1 or self.pad < 0:
            raise ValueError(f"chunk geometry: expected stride >= 1 and pad >= 0, got {self.stride}, {self.pad}")

    @property
    def step(self) -> int:
        """Frames between the starts of two neighbouring chunks (H - L)."""
        return self.horizon - self.overlap

    @property
    def span(self) -> int:
        """Environment steps covered by one window: the first to the last kept state, inclusive."""
        return (self.horizon - 1) * self.stride + 1

    def plan_length(self, num_chunks: int) -> int:
        """Frames of a plan merged from ``num_chunks`` chunks: ``(H - L) * n + L``."""
        return self.step * num_chunks + self.overlap


class TrajectoryWindows:
    """All training windows of a set of episodes, sampled as normalized (batch, horizon, dim) tensors."""

    def __init__(self, episodes: list[np.ndarray], geometry: WindowGeometry, normalizer: Normalizer):
        self.geometry = geometry
        self.normalizer = normalizer
        padded = [self._pad(np.asarray(ep, dtype=np.float32), geometry.pad) for ep in episodes]
        lengths = {len(p) for p in padded}
        if len(lengths) != 1:
            raise ValueError(f"episodes: expected equal lengths, got {sorted(lengths)}")
        (length,) = lengths
        self.starts_per_episode = length - geometry.span + 1
        if self.starts_per_episode < 1:
            raise ValueError(f"episodes: a window spans {geometry.span} steps but padded episodes have {length}")
        self.frames = torch.from_numpy(normalizer.normalize(np.stack(padded)).astype(np.float32))
        self._offsets = torch.arange(geometry.horizon) * geometry.stride

    @staticmethod
    def _pad(episode: np.ndarray, pad: int) -> np.ndarray:
        """Prepend ``pad`` copies of the first state (the reference's "PadBuf", ``pad_type='first'``)."""
        return np.concatenate([np.repeat(episode[:1], pad, axis=0), episode], axis=0)

    def __len__(self) -> int:
        return self.frames.shape[0] * self.starts_per_episode

    def window(self, index: torch.Tensor) -> torch.Tensor:
        """Windows by flat index (batch,) -> (batch, horizon, dim), normalized."""
        episode = index // self.starts_per_episode
        start = index % self.starts_per_episode
        times = start[:, None] + self._offsets[None, :]
        return self.frames[episode[:, None], times]

    def sample(self, batch_size: int, generator: torch.Generator) -> torch.Tensor:
        index = torch.randint(len(self), (batch_size,), generator=generator)
        return self.window(index)


class InverseDynamicsPairs:
    """(state_t, state_{t+k}) -> action_t examples, k the planner's stride (frames are k steps apart)."""

    def __init__(
        self,
        observations: list[np.ndarray],
        actions: list[np.ndarray],
        stride: int,
        state_normalizer: Normalizer,
    ):
        states, targets, labels = [], [], []
        for obs, act in zip(observations, actions, strict=True):
            if len(obs) <= stride:
                continue
            states.append(obs[:-stride])
            targets.append(obs[stride:])
            labels.append(act[: len(obs) - stride])
        if not states:
            raise ValueError(f"inverse dynamics: no episode is longer than the stride {stride}")
        self.inputs = torch.from_numpy(
            np.concatenate(
                [
                    state_normalizer.normalize(np.concatenate(states)),
                    state_normalizer.normalize(np.concatenate(targets)),
                ],
                axis=1,
            ).astype(np.float32)
        )
        self.actions = torch.from_numpy(np.clip(np.concatenate(labels), -1.0, 1.0).astype(np.float32))

    def __len__(self) -> int:
        return len(self.actions)

    def sample(self, batch_size: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        index = torch.randint(len(self), (batch_size,), generator=generator)
        return self.inputs[index], self.actions[index]


class LookaheadPairs:
    """(observation_t, state_{t+k}) -> action_t examples with k drawn per example: the inverse dynamics of an
    agent whose planned state leaves most of it out (the ant: xy of a 29-d observation), after the reference
    (method.md §5.5). ``sample`` draws a step t uniformly over every step that has a next one in its episode,
    then k uniformly from 1..``max_ahead``, clipped to the episode's last state, so a controller may aim the
    inverse dynamics at any planned state up to ``max_ahead`` env steps ahead."""

    def __init__(
        self,
        observations: list[np.ndarray],
        states: list[np.ndarray],
        actions: list[np.ndarray],
        max_ahead: int,
        observation_normalizer: Normalizer,
        state_normalizer: Normalizer,
    ):
        if max_ahead < 1:
            raise ValueError(f"max_ahead: expected at least 1, got {max_ahead}")
        kept = [i for i, obs in enumerate(observations) if len(obs) >= 2]
        if not kept:
            raise ValueError("inverse dynamics: no episode has two states")
        self.max_ahead = max_ahead
        self.observations = torch.from_numpy(
            observation_normalizer.normalize(np.concatenate([observations[i] for i in kept])).astype(np.float32)
        )
        self.states = torch.from_numpy(
            state_normalizer.normalize(np.concatenate([states[i] for i in kept])).astype(np.float32)
        )
        self.actions = torch.from_numpy(
            np.clip(np.concatenate([actions[i][: len(observations[i])] for i in kept]), -1.0, 1.0).astype(np.float32)
        )
        lengths = np.array([len(observations[i]) for i in kept])
        ends = np.cumsum(lengths)  # one past each episode's last row
        starts = ends - lengths
        # Rows that have a next state in their episode, and the last row of the episode each belongs to.
        self.rows = torch.from_numpy(np.concatenate([np.arange(s, e - 1) for s, e in zip(starts, ends, strict=True)]))
        self.last = torch.from_numpy(
            np.concatenate([np.full(n - 1, e - 1) for n, e in zip(lengths, ends, strict=True)])
        )

    def __len__(self) -> int:
        return len(self.rows)

    def sample(self, batch_size: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(inputs (batch, observation_dim + state_dim), actions (batch, action_dim)), normalized inputs."""
        pick = torch.randint(len(self.rows), (batch_size,), generator=generator)
        ahead = torch.randint(1, self.max_ahead + 1, (batch_size,), generator=generator)
        row = self.rows[pick]
        target = torch.minimum(row + ahead, self.last[pick])
        return torch.cat([self.observations[row], self.states[target]], dim=1), self.actions[row]
