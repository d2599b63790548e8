"""Typed training configuration, read from a TOML file committed beside the model it produces."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

from compdiffuser.architectures import architecture
from compdiffuser.checkpoint import PlanningDefaults, check_aim
from compdiffuser.envs import LEGACY_ENV, get_env, registered
from compdiffuser.networks import DenoiserConfig, InverseDynamicsConfig, MonolithicConfig


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DataConfig(_Strict):
    """Which OGBench dataset, and (for manipulation) which observation fields make up the planned state. What a
    config must say beyond the common fields is its env family's to check (``compdiffuser.envs``)."""

    env: Annotated[str, AfterValidator(registered)] = Field(
        LEGACY_ENV, description="the env family (compdiffuser.envs), e.g. pointmaze or cube-single"
    )
    maze: Literal["medium", "large", "giant"] | None = Field(None, description="maze envs only")
    kind: Literal["stitch", "navigate", "play"] | None = Field(None, description="default: the env family's")
    seed: int = 0
    episodes: int | None = Field(None, ge=1, description="default: OGBench's count for the kind")
    path: Path | None = Field(None, description="dataset .npz; generated there when missing")
    state: list[str] | None = Field(
        None,
        description="cube-single: the observation fields planned, in order (compdiffuser.cube.OBSERVATION_LAYOUT); "
        "a point maze plans its whole 2-D observation",
    )

    @model_validator(mode="after")
    def _fits_the_env(self) -> DataConfig:
        get_env(self.env).check_config(self)
        return self

    def state_indices(self) -> list[int] | None:
        """Observation indices of the planned state; None where the state is the whole observation."""
        return None if self.state is None else get_env(self.env).state_indices(self.state)


class GeometryConfig(_Strict):
    """Chunk geometry in planner frames; the reference is horizon 160, overlap 56, stride 1."""

    horizon: int = Field(160, ge=2)
    overlap: int = Field(56, ge=1)
    stride: int = Field(1, ge=1)
    pad: int = Field(64, ge=0, description="environment steps of first-state padding per episode")


class PhaseConfig(_Strict):
    """Adam settings and bookkeeping of one training phase."""

    steps: int = Field(ge=1)
    batch_size: int = Field(128, ge=1)
    learning_rate: float = Field(2e-4, gt=0)
    checkpoint_every: int = Field(1000, ge=1)
    log_every: int = Field(100, ge=1)
    decay_from: int | None = Field(
        None,
        ge=0,
        description="the step from which the learning rate falls along a half cosine to final_learning_rate at "
        "the last step; unset: constant",
    )
    final_learning_rate: float = Field(0.0, ge=0)

    @model_validator(mode="after")
    def _decay_within_steps(self) -> PhaseConfig:
        if self.decay_from is not None and self.decay_from >= self.steps:
            raise ValueError(f"decay_from: expected a step below steps ({self.steps}), got {self.decay_from}")
        if self.decay_from is not None and self.final_learning_rate > self.learning_rate:
            raise ValueError(
                f"final_learning_rate: expected at most learning_rate ({self.learning_rate}), "
                f"got {self.final_learning_rate}"
            )
        return self

    def learning_rate_at(self, step: int) -> float:
        """The learning rate of the update that takes the phase from ``step`` to ``step + 1``."""
        if self.decay_from is None or step < self.decay_from:
            return self.learning_rate
        done = min((step - self.decay_from) / (self.steps - self.decay_from), 1.0)
        return self.final_learning_rate + (self.learning_rate - self.final_learning_rate) * 0.5 * (
            1.0 + math.cos(math.pi * done)
        )


class OptimConfig(PhaseConfig):
    """The planner phase: the reference's Adam 2e-4, batch 128, EMA 0.995 every 10 steps."""

    ema_decay: float = Field(0.995, ge=0, lt=1)
    ema_every: int = Field(10, ge=1)
    ema_start: int = Field(2000, ge=0, description="before this step the EMA is reset to the model")
    init_from: Path | None = Field(
        None, description="a model directory whose planner weights start this run (same network and geometry)"
    )


class InverseDynamicsTraining(PhaseConfig):
    """The inverse-dynamics phase (plain weights, no EMA)."""

    network: InverseDynamicsConfig = InverseDynamicsConfig()
    steps: int = Field(5000, ge=0, description="0 only with init_from: its inverse dynamics taken as is")
    batch_size: int = Field(1024, ge=1)
    learning_rate: float = Field(1e-4, gt=0)
    init_from: Path | None = Field(
        None,
        description="a model directory whose inverse dynamics starts this run (same network, the same data's "
        "normalizers): a baseline that differs from that model only in its planner",
    )

    @model_validator(mode="after")
    def _steps_or_source(self) -> InverseDynamicsTraining:
        if self.steps == 0 and self.init_from is None:
            raise ValueError(
                "invdyn.steps: expected at least 1, or 0 with invdyn.init_from (a trained one taken as is)"
            )
        return self


class TrainConfig(_Strict):
    name: str = Field(pattern=r"^[a-z0-9][a-z0-9._-]*$")
    version: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
    architecture: Literal["chunk", "monolithic"] = "chunk"
    seed: int = 0
    threads: int | None = Field(None, ge=1, description="torch threads; default: the CPUs this process may use")
    data: DataConfig
    geometry: GeometryConfig = GeometryConfig()
    denoiser: DenoiserConfig = DenoiserConfig()
    monolithic: MonolithicConfig = MonolithicConfig()
    planner: OptimConfig
    invdyn: InverseDynamicsTraining = InverseDynamicsTraining()
    planning: PlanningDefaults = PlanningDefaults()

    @model_validator(mode="after")
    def _geometry_fits(self) -> TrainConfig:
        if self.geometry.horizon < 2 * self.geometry.overlap:
            raise ValueError("geometry: overlap must be at most half the horizon")
        mults = architecture(self.architecture).config_of(self).dim_mults
        multiple = 2 ** (len(mults) - 1)
        if self.geometry.horizon % multiple:
            raise ValueError(f"geometry.horizon: expected a multiple of {multiple}, got {self.geometry.horizon}")
        return self

    @model_validator(mode="after")
    def _aim_needs_a_target_ahead(self) -> TrainConfig:
        check_aim(self.planning, self.invdyn.network, "invdyn.network.max_ahead")
        return self


def load_config(path: str | Path) -> TrainConfig:
    """Read and validate a TOML training config; errors name the file and the field."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise ValueError(f"{path}: cannot read config: {error}") from None
    try:
        return TrainConfig.model_validate(raw)
    except ValidationError as error:
        raise ValueError(f"{path}: invalid config: {error}") from None
