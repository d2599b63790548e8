"""The model directory format, ``models/<name>/<version>/``: safetensors weights, a JSON manifest, a card.

Nothing here ever unpickles: weights are safetensors, everything else JSON validated by pydantic. Loading
checks that the directory holds exactly the files the manifest lists, that each file's sha256 matches,
and that every tensor has the shape the manifest's architecture implies; any failure raises
``ModelLoadError`` naming the file.
"""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from compdiffuser.architectures import architecture
from compdiffuser.envs import LEGACY_ENV, get_env, registered
from compdiffuser.networks import DenoiserConfig, InverseDynamics, InverseDynamicsConfig, MonolithicConfig

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
PLANNER_WEIGHTS = "planner.safetensors"
INVDYN_WEIGHTS = "invdyn.safetensors"
CARD = "card.md"


class ModelLoadError(RuntimeError):
    """A model directory cannot be served; the message names the file and what is wrong with it."""


class GeometryInfo(BaseModel):
    model_config = ConfigDict(extra="forbid")

    horizon: int = Field(ge=2, description="frames per chunk")
    overlap: int = Field(ge=1, description="frames shared by neighbouring chunks")
    stride: int = Field(ge=1, description="environment steps between planner frames")
    pad: int = Field(ge=0, description="copies of the first state prepended to each training episode")


class DiffusionInfo(BaseModel):
    model_config = ConfigDict(extra="forbid")

    steps: int = 512
    schedule: Literal["cosine"] = "cosine"
    prediction: Literal["x0"] = "x0"


class NormalizerInfo(BaseModel):
    model_config = ConfigDict(extra="forbid")

    low: list[float]
    high: list[float]


class PlanningDefaults(BaseModel):
    """Defaults and caps a Planner applies to ``plan`` arguments."""

    model_config = ConfigDict(extra="forbid")

    default_mode: str = "autoregressive"
    default_num_chunks: int = Field(3, ge=1)
    max_num_chunks: int = Field(16, ge=1)
    num_candidates: int = Field(10, ge=1)
    max_candidates: int = Field(64, ge=1)
    denoise_steps: int = Field(20, ge=1)
    guidance_weight: float = 2.0
    blend_beta: float = 2.0
    obstacle_guidance: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="map-aware planning (compdiffuser.obstacles): weight of the push of every step's x0 estimate "
        "out of the maze's walls, with wall-violation-first candidate ranking; 0 = off (the reference method)",
    )
    obstacle_margin: float = Field(0.7, ge=0.0, description="clearance from walls, world units (the agent radius)")
    input_margin: float = Field(0.1, ge=0.0, description="allowed excess beyond the data range, as a fraction of it")
    route: Literal["off", "segments", "direct"] = Field(
        "off",
        description="planning over the model's route graph (compdiffuser.routes; needs routes.safetensors): 'off' = "
        "plain composition (the method as published), 'segments' = waypoints along the graph's route with composed "
        "chunks between them, 'direct' = the route itself, no diffusion (the ablation)",
    )
    route_segment_chunks: int = Field(1, ge=1, description="default chunks per segment between two waypoints")
    route_spacing: float = Field(
        70.0, gt=0.0, description="route cost (env steps) between waypoints, per chunk of a segment"
    )
    route_speed: float = Field(0.15, gt=0.0, description="route plans are re-timed to this speed (units per env step)")
    act_aim: float | None = Field(
        None,
        gt=0.0,
        description="how far along a plan (units of path length) a closed-loop controller aims the inverse "
        "dynamics' target, where it takes one ahead (invdyn.max_ahead); unset: the controller's default",
    )


def check_aim(planning: PlanningDefaults, invdyn: InverseDynamicsConfig, max_ahead_field: str) -> None:
    """``planning.act_aim`` only where the inverse dynamics takes a target ahead (its ``max_ahead``, named
    ``max_ahead_field`` in the error: a manifest's and a training config's differ)."""
    if planning.act_aim is not None and invdyn.max_ahead is None:
        raise ValueError(
            f"planning.act_aim: only for an inverse dynamics that takes a target ahead ({max_ahead_field}), "
            f"got {planning.act_aim} with max_ahead unset"
        )


class DataInfo(BaseModel):
    """The dataset a model was trained on, and how its planned state is read from an observation. What a
    manifest must say beyond the common fields is its env family's to check (``compdiffuser.envs``)."""

    model_config = ConfigDict(extra="forbid")

    env: Annotated[str, AfterValidator(registered)] = Field(
        LEGACY_ENV, description="the env family (compdiffuser.envs), e.g. pointmaze or cube-single"
    )
    maze: str | None = None
    kind: str
    seed: int
    episodes: int
    observation_dim: int | None = Field(None, ge=1, description="None: the state is the whole observation")
    state_fields: list[str] | None = None
    state_indices: list[int] | None = Field(None, description="observation indices of the planned state, in order")

    @model_validator(mode="after")
    def _consistent(self) -> DataInfo:
        get_env(self.env).check_data(self)
        return self

    def state_of(self, observation) -> np.ndarray:
        """The planned state from an observation of the env (the observation itself for a point maze)."""
        return get_env(self.env).state_of(self, observation)


class Manifest(BaseModel):
    """Schema of ``manifest.json``."""

    model_config = ConfigDict(extra="forbid")

    format_version: Literal[1] = FORMAT_VERSION
    name: str
    version: str
    architecture: Literal["chunk", "monolithic"]
    state_dim: int = Field(ge=1)
    action_dim: int = Field(ge=1)
    geometry: GeometryInfo
    diffusion: DiffusionInfo = DiffusionInfo()
    denoiser: dict
    invdyn: InverseDynamicsConfig
    normalizer: NormalizerInfo
    observation_normalizer: NormalizerInfo | None = Field(
        None, description="the inverse dynamics' input normalizer where it observes the env's whole observation"
    )
    planning: PlanningDefaults
    data: DataInfo
    parameters: dict[str, int]
    training: dict
    training_steps: dict[str, int]
    code_commit: str
    files: dict[str, str] = Field(description="sha256 of every other file in the directory")

    @model_validator(mode="after")
    def _state_dims_agree(self) -> Manifest:
        if len(self.normalizer.low) != self.state_dim or len(self.normalizer.high) != self.state_dim:
            raise ValueError(
                f"normalizer: expected {self.state_dim} bounds per side (state_dim), got {len(self.normalizer.low)} "
                f"low and {len(self.normalizer.high)} high"
            )
        observes = self.invdyn.observes == "observation"
        if observes != (self.observation_normalizer is not None) or (
            observes and len(self.observation_normalizer.low) != self.data.observation_dim
        ):
            raise ValueError(
                f"observation_normalizer: expected {self.data.observation_dim if observes else 'none'} bounds per "
                f"side where invdyn.observes is {self.invdyn.observes!r}, got {self.observation_normalizer}"
            )
        check_aim(self.planning, self.invdyn, "invdyn.max_ahead")
        if self.data.state_indices is not None and len(self.data.state_indices) != self.state_dim:
            raise ValueError(
                f"data.state_indices: expected {self.state_dim} indices (state_dim), got {len(self.data.state_indices)}"
            )
        return self

    def denoiser_config(self) -> DenoiserConfig | MonolithicConfig:
        return architecture(self.architecture).config_type.model_validate(self.denoiser)


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def code_commit(repo: Path | None = None) -> str:
    """``git describe``-style commit of the code that produced a model ("unknown" outside a checkout)."""
    cwd = repo or Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=cwd,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("-dirty" if dirty else "")


def optimizer_tensors(optimizer: torch.optim.Optimizer, prefix: str) -> tuple[dict[str, torch.Tensor], list]:
    """An optimizer's state as flat ``prefix.<param>.<slot>`` tensors (a checkpoint's) and its param groups."""
    state = optimizer.state_dict()
    tensors = {}
    for index, slots in state["state"].items():
        for key, value in slots.items():
            tensors[f"{prefix}.{index}.{key}"] = torch.as_tensor(value).to("cpu", copy=True)
    return tensors, state["param_groups"]


def restore_optimizer(optimizer: torch.optim.Optimizer, tensors: dict, prefix: str, groups: list) -> None:
    """Load what ``optimizer_tensors`` saved under ``prefix`` back into ``optimizer``."""
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, value in tensors.items():
        if name.startswith(prefix + "."):
            index, key = name[len(prefix) + 1 :].split(".", 1)
            state.setdefault(int(index), {})[key] = value
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def save_weights(path: Path, module: torch.nn.Module) -> None:
    save_file({k: v.detach().contiguous().cpu() for k, v in module.state_dict().items()}, str(path))


def write_model_dir(
    directory: Path,
    manifest_fields: dict,
    planner: torch.nn.Module,
    invdyn: torch.nn.Module,
    card: str,
    extra_files: dict[str, str] | None = None,
) -> Manifest:
    """Write weights, card, any extra text files (e.g. the training config) and a manifest with every
    file's hash; returns the validated manifest."""
    directory.mkdir(parents=True, exist_ok=True)
    save_weights(directory / PLANNER_WEIGHTS, planner)
    save_weights(directory / INVDYN_WEIGHTS, invdyn)
    texts = {CARD: card, **(extra_files or {})}
    for name, text in texts.items():
        (directory / name).write_text(text)
    files = {name: sha256_file(directory / name) for name in (PLANNER_WEIGHTS, INVDYN_WEIGHTS, *texts)}
    manifest = Manifest.model_validate({**manifest_fields, "files": files})
    (directory / MANIFEST).write_text(manifest.model_dump_json(indent=2) + "\n")
    return manifest


def read_manifest(directory: Path) -> Manifest:
    path = directory / MANIFEST
    if not path.is_file():
        raise ModelLoadError(f"{path}: no manifest.json; not a model directory")
    try:
        return Manifest.model_validate_json(path.read_text())
    except ValidationError as error:
        raise ModelLoadError(f"{path}: manifest does not match format {FORMAT_VERSION}: {error}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ModelLoadError(f"{path}: unreadable manifest: {error}") from None


COMPILED_DIR = "compiled"
"""Machine-specific ahead-of-time builds of the trunks, with their own record and hashes
(``compdiffuser.compiled``): the one directory ``verify_files`` lets through besides the listed files."""


def verify_files(directory: Path, manifest: Manifest) -> None:
    """Exactly the listed files are present (besides a ``compiled/`` directory, which
    ``compdiffuser.compiled`` checks itself) and each one's sha256 matches the manifest."""
    present = {p.name for p in directory.iterdir() if p.name != MANIFEST}
    builds = directory / COMPILED_DIR
    if builds.is_dir() and not builds.is_symlink():
        present.discard(COMPILED_DIR)
    unexpected = sorted(present - set(manifest.files))
    if unexpected:
        raise ModelLoadError(
            f"{directory / unexpected[0]}: file not listed in the manifest; only the safetensors and JSON "
            f"listed there (and compiled/ builds) are loaded, so remove it (unexpected: {unexpected})"
        )
    for name, expected in manifest.files.items():
        path = directory / name
        if not path.is_file():
            raise ModelLoadError(f"{path}: listed in the manifest but missing")
        actual = sha256_file(path)
        if actual != expected:
            raise ModelLoadError(f"{path}: sha256 mismatch, manifest says {expected}, file has {actual}")


def load_weights(path: Path, module: torch.nn.Module) -> None:
    """Load safetensors into ``module``, refusing missing, extra or mis-shaped tensors by name."""
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as error:
        raise ModelLoadError(f"{path}: not a readable safetensors file: {error}") from None
    expected = module.state_dict()
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise ModelLoadError(f"{path}: tensors do not match the architecture: missing {missing[:5]}, extra {extra[:5]}")
    for key, value in expected.items():
        if tuple(tensors[key].shape) != tuple(value.shape):
            raise ModelLoadError(
                f"{path}: tensor {key} has shape {tuple(tensors[key].shape)}, expected {tuple(value.shape)}"
            )
    module.load_state_dict(tensors, strict=True)


def load_networks(directory: Path) -> tuple[Manifest, torch.nn.Module, InverseDynamics]:
    """The verified manifest of the model version in ``directory`` and its denoiser and inverse dynamics with the
    stored weights, in eval mode. ``compdiffuser.loader.load_model`` builds on it (adding the route graph and the
    checks of the planning defaults), and ``Planner.load`` and ``compdiffuser.compiled.build`` load through that;
    a training run that starts from a shipped planner (``planner.init_from``) needs only the networks and calls
    it directly. Raises ``ModelLoadError`` naming the bad file."""
    if not directory.is_dir():
        raise ModelLoadError(f"{directory}: not a directory")
    manifest = read_manifest(directory)
    verify_files(directory, manifest)
    g = manifest.geometry
    try:
        denoiser = architecture(manifest.architecture).build(
            manifest.state_dim, g.horizon, g.overlap, manifest.denoiser_config()
        )
    except ValueError as error:
        raise ModelLoadError(f"{directory / MANIFEST}: invalid architecture: {error}") from None
    invdyn = InverseDynamics(
        manifest.state_dim, manifest.action_dim, manifest.invdyn, observation_dim=manifest.data.observation_dim
    )
    load_weights(directory / PLANNER_WEIGHTS, denoiser)
    load_weights(directory / INVDYN_WEIGHTS, invdyn)
    return manifest, denoiser.eval(), invdyn.eval()


def _version_key(version: str) -> tuple:
    """Natural order: v2 < v10; numbers compare as numbers, the rest as text."""
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", version))


def find_model_dirs(root: str | Path) -> dict[str, list[Path]]:
    """``{name: [version dirs, oldest first]}`` for every ``<root>/<name>/<version>/manifest.json``. Names
    and versions that start with a dot are skipped: that is where a version is staged while it is copied
    (``<name>/.v3.partial/``, then renamed to ``<name>/v3``; docs/RELIABILITY.md)."""
    root = Path(root)
    found: dict[str, list[Path]] = {}
    for manifest in sorted(root.glob(f"*/*/{MANIFEST}")):
        version, name = manifest.parent, manifest.parent.parent
        if version.name.startswith(".") or name.name.startswith("."):
            continue
        found.setdefault(name.name, []).append(version)
    return {name: sorted(dirs, key=lambda d: _version_key(d.name)) for name, dirs in sorted(found.items())}


def write_text_file(directory: Path, name: str, text: str) -> Manifest:
    """Write (or rewrite) a text file of a model directory — the card with new results, the training
    config — and record its hash in the manifest. Weights and the manifest itself are not text files."""
    manifest = read_manifest(directory)
    if name in (PLANNER_WEIGHTS, INVDYN_WEIGHTS, MANIFEST) or "/" in name or name.startswith("."):
        raise ValueError(
            f"{name}: expected a plain text file name other than {PLANNER_WEIGHTS}, {INVDYN_WEIGHTS}, {MANIFEST}"
        )
    (directory / name).write_text(text)
    manifest.files[name] = sha256_file(directory / name)
    (directory / MANIFEST).write_text(manifest.model_dump_json(indent=2) + "\n")
    return manifest
