"""Networks: the chunk denoiser with its two overlap encoders, the monolithic baseline, inverse dynamics.

Shapes follow the sampler's convention, time-major ``(batch, horizon, state_dim)``; the 1-D convolutions run
channels-first internally. Layer structure and widths follow method.md §2; ``DenoiserConfig.reference()``
rebuilds the reference's 92.9M-parameter network, and the tests pin its parameter count.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from itertools import pairwise
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from scipy.special import erf
from torch import nn

from compdiffuser.runtime import SHORTCUTS

GROUPS = 8


class SinusoidalEmbedding(nn.Module):
    """``[sin(t f), cos(t f)]`` with ``f_i = exp(-ln(10000) i / (d/2 - 1))``, sine half first."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2 or dim < 4:
            raise ValueError(f"embedding dim: expected an even number >= 4, got {dim}")
        half = dim // 2
        frequencies = torch.exp(-math.log(10000.0) * torch.arange(half) / (half - 1))
        self.register_buffer("frequencies", frequencies, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        angles = t.float()[:, None] * self.frequencies[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class FourierFeatures(nn.Module):
    """Per-frame input encoding ``[x, sin(2^k pi x), cos(2^k pi x)]`` for octaves k = 0..K-1, per state dim.

    The denoiser has to learn where the walls are as a function of absolute position, a piecewise-constant
    map with one cell every few hundredths of the normalized range in the larger mazes. Raw coordinates make
    that a very high-frequency function of two input channels; sinusoids of the coordinates at octave
    frequencies (Tancik et al., 2020, "Fourier features let networks learn high frequency functions") turn it
    into a nearly linear read-out. ``octaves = 0`` is the identity (the reference's raw input).
    """

    def __init__(self, state_dim: int, octaves: int):
        super().__init__()
        self.octaves = octaves
        self.out_dim = state_dim * (1 + 2 * octaves)
        self.register_buffer("frequencies", math.pi * 2.0 ** torch.arange(octaves), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (batch, horizon, state_dim) -> (batch, horizon, state_dim * (1 + 2 octaves))."""
        if not self.octaves:
            return x
        angles = (x[..., None] * self.frequencies).flatten(-2)
        return torch.cat([x, angles.sin(), angles.cos()], dim=-1)


MISH_MIN_ELEMENTS = 4096
"""Below this size PyTorch's single kernel beats our five small ones (``python -m bench.denoiser_parts``)."""


class Mish(nn.Module):
    """Mish, ``x tanh(softplus(x))``, evaluated without gradients as ``x s (2 - s) / (1 + (1 - s)^2)`` with
    ``s = sigmoid(x)``: the same function (tanh(log u) = (u^2 - 1)/(u^2 + 1) with u = 1 + e^x = 1/(1 - s)),
    within 1e-6 of ``F.mish`` in float32 over all inputs, written as one sigmoid and a few in-place
    passes. PyTorch's CPU Mish kernel is 8-9x slower than its SiLU; on tensors of a few thousand
    elements and more this form is 2-2.5x faster than it (``python -m bench.plan_latency`` times whole plans
    with both). Smaller tensors (the conditioning MLPs), and training, where autograd needs the intermediate
    values, use ``F.mish``, as do bfloat16 inputs. Traced for a compiled trunk (``compdiffuser.compiled``), it is
    the same formula out of place (``mish_fusable_form``, at every size), which inductor fuses into the loop of
    the GroupNorm before it with one exponential per element; ``F.mish`` lowers to three transcendental
    functions there, which made a compiled U-Net call 1.29-1.60x slower (``python -m bench.compiled_graphs``).
    No parameters, so checkpoints are unaffected.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.requires_grad and torch.is_grad_enabled():  # training: autograd keeps what F.mish needs
            return F.mish(x)
        if torch.compiler.is_compiling():  # traced for a compiled trunk; no size test (it would constrain shapes)
            return TRACED_MISH(x) if x.dtype == torch.float32 else F.mish(x)
        if (
            not SHORTCUTS.mish
            or x.dtype != torch.float32  # bfloat16 would round at every one of the five passes
            or x.numel() < MISH_MIN_ELEMENTS
        ):
            return F.mish(x)
        return mish_sigmoid_form(x)


def mish_fusable_form(x: torch.Tensor) -> torch.Tensor:
    """``mish_sigmoid_form``'s formula out of place (x n / (2 - n), n = s (2 - s); the same function, rounded
    in another order), for a compiler to fuse into one loop: one exponential per element where ``F.mish``
    lowers to three (exp, log1p, tanh)."""
    s = torch.sigmoid(x)
    n = s * (2.0 - s)
    return x * n / (2.0 - n)


TRACED_MISH = mish_fusable_form
"""What a compiled trunk's graph computes Mish with (``compdiffuser.compiled.GRAPH_REVISION`` 2); ``traced_mish``
swaps it for one export (``bench.compiled_graphs`` builds revision 1's graph, ``F.mish``, beside it)."""


@contextlib.contextmanager
def traced_mish(fn: Callable[[torch.Tensor], torch.Tensor]):
    """Trace ``Mish`` as ``fn`` inside the block (an export for a compiled trunk), then as before."""
    global TRACED_MISH
    saved, TRACED_MISH = TRACED_MISH, fn
    try:
        yield
    finally:
        TRACED_MISH = saved


def mish_sigmoid_form(x: torch.Tensor) -> torch.Tensor:
    """``Mish``'s inference formula at any size: ``x s (2 - s) / (1 + (1 - s)^2)``, s = sigmoid(x).

    With n = s (2 - s) the denominator is 2 - n, so six passes over two buffers do it; n keeps its relative
    precision where s is tiny (very negative x) and 2 - n lies in [1, 2], so nothing cancels."""
    s = torch.sigmoid(x)
    buffer = torch.sub(2.0, s)
    numerator = s.mul_(buffer)
    denominator = torch.sub(2.0, numerator, out=buffer)
    return numerator.div_(denominator).mul_(x)


class _LaidOutWeight:
    """A 1-D convolution's weight as the 1 × k 2-D kernel the channels-last layout convolves with.

    Where autograd may need it (training) it is a view of the parameter, so gradients flow; elsewhere it is
    a channels-last copy made once and reused until the parameter changes (a load, an optimiser step, a move
    to another device), which saves oneDNN reordering the weight on every call (``aten::copy_``, 8-9 % of a
    30-row forward in ``python -m bench.denoiser_parts``'s layout section at ca1a29c, before this copy)."""

    def __init__(self):
        self.key: tuple | None = None
        self.weight: torch.Tensor | None = None

    def __call__(self, weight: torch.Tensor) -> torch.Tensor:
        if weight.requires_grad and torch.is_grad_enabled():
            return weight.unsqueeze(2)
        if torch.compiler.is_compiling():  # traced for a compiled trunk: the layout is part of the graph
            return weight.unsqueeze(2).contiguous(memory_format=torch.channels_last)
        key = (weight.data_ptr(), weight._version, weight.device, weight.dtype)
        if key != self.key:
            with torch.inference_mode(False), torch.no_grad():  # a normal tensor, usable in any mode later
                self.weight = weight.detach().unsqueeze(2).contiguous(memory_format=torch.channels_last)
            self.key = key
        return self.weight


class _TakesTrunkLayout:
    """What ``Conv1d`` and ``ConvTranspose1d`` add to the torch modules (the same parameters, so checkpoints
    are unchanged): a (batch, channels, length) input goes through the module as ever; the trunks'
    channels-last (batch, channels, 1, length) input through the 2-D operation of a 1 × k kernel."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._laid_out = _LaidOutWeight()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 3:
            return super().forward(x)
        return self._forward_2d(x, self._laid_out(self.weight))


class Conv1d(_TakesTrunkLayout, nn.Conv1d):
    def _forward_2d(self, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        stride, padding, dilation = (1, self.stride[0]), (0, self.padding[0]), (1, self.dilation[0])
        return F.conv2d(x, weight, self.bias, stride, padding, dilation, self.groups)


class ConvTranspose1d(_TakesTrunkLayout, nn.ConvTranspose1d):
    def _forward_2d(self, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        stride, padding = (1, self.stride[0]), (0, self.padding[0])
        output_padding, dilation = (0, self.output_padding[0]), (1, self.dilation[0])
        return F.conv_transpose2d(x, weight, self.bias, stride, padding, output_padding, self.groups, dilation)


def to_trunk_layout(h: torch.Tensor) -> torch.Tensor:
    """(batch, channels, length) activations in the layout the trunk computes in: unchanged, or (with the
    ``channels_last`` shortcut) (batch, channels, 1, length) in channels-last memory."""
    if not SHORTCUTS.channels_last:
        return h
    return h.unsqueeze(2).contiguous(memory_format=torch.channels_last)


def from_trunk_layout(h: torch.Tensor) -> torch.Tensor:
    """Back to (batch, channels, length)."""
    return h.squeeze(2) if h.dim() == 4 else h


class ConvNormMish(nn.Sequential):
    """Conv1d (same padding) -> GroupNorm(8) -> Mish."""

    def __init__(self, cin: int, cout: int, kernel: int):
        super().__init__(Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(GROUPS, cout), Mish())


class ConditionedResBlock(nn.Module):
    """Two conv blocks; the conditioning vector, through a two-layer MLP, is added after the first."""

    def __init__(self, cin: int, cout: int, cond_dim: int, cond_hidden: int, kernel: int = 5):
        super().__init__()
        self.block1 = ConvNormMish(cin, cout, kernel)
        self.block2 = ConvNormMish(cout, cout, kernel)
        self.cond = nn.Sequential(nn.Linear(cond_dim, cond_hidden), Mish(), nn.Linear(cond_hidden, cout))
        self.residual = Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = self.cond(cond)
        h = self.block1(x) + c.view(*c.shape, *(1,) * (x.dim() - 2))  # over the length (and the layout's 1)
        return self.block2(h) + self.residual(x)


def _downsample(channels: int) -> nn.Module:
    return Conv1d(channels, channels, 3, stride=2, padding=1)


def _upsample(channels: int) -> nn.Module:
    return ConvTranspose1d(channels, channels, 4, stride=2, padding=1)


class Trunk(nn.Module):
    """A convolution trunk that may run ahead-of-time compiled: ``compiled`` (set by
    ``compdiffuser.compiled.attach``; not a submodule, so not in the state dict) takes the calls it applies to,
    ``eager_forward`` the rest."""

    compiled = None

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if self.compiled is not None and self.compiled.applies(inputs):
            return self.compiled(*inputs)
        return self.eager_forward(*inputs)


class TemporalUNet(Trunk):
    """1-D U-Net trunk (diffuser's temporal U-Net layout), conditioned by one vector shared by all blocks.

    The first level's skip is computed but never used, as in the reference; lengths must be multiples of
    ``2 ** (levels - 1)``.
    """

    def __init__(
        self,
        state_dim: int,
        base_dim: int,
        dim_mults: tuple[int, ...],
        cond_dim: int,
        kernel: int = 5,
        input_octaves: int = 0,
    ):
        super().__init__()
        self.features = FourierFeatures(state_dim, input_octaves)
        channels = [self.features.out_dim, *[base_dim * m for m in dim_mults]]
        pairs = list(pairwise(channels))
        hidden = 2 * cond_dim
        self.downs = nn.ModuleList()
        for level, (cin, cout) in enumerate(pairs):
            last = level == len(pairs) - 1
            self.downs.append(
                nn.ModuleList(
                    [
                        ConditionedResBlock(cin, cout, cond_dim, hidden, kernel),
                        ConditionedResBlock(cout, cout, cond_dim, hidden, kernel),
                        nn.Identity() if last else _downsample(cout),
                    ]
                )
            )
        width = channels[-1]
        self.mid = nn.ModuleList([ConditionedResBlock(width, width, cond_dim, hidden, kernel) for _ in range(2)])
        self.ups = nn.ModuleList()
        for cin, cout in reversed(pairs[1:]):
            self.ups.append(
                nn.ModuleList(
                    [
                        ConditionedResBlock(2 * cout, cin, cond_dim, hidden, kernel),
                        ConditionedResBlock(cin, cin, cond_dim, hidden, kernel),
                        _upsample(cin),
                    ]
                )
            )
        self.final = nn.Sequential(
            ConvNormMish(base_dim * dim_mults[0], base_dim * dim_mults[0], kernel),
            Conv1d(base_dim * dim_mults[0], state_dim, 1),
        )
        self.length_multiple = 2 ** (len(pairs) - 1)

    def eager_forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x: (batch, horizon, state_dim), cond: (batch, cond_dim) -> (batch, horizon, state_dim)."""
        if x.shape[1] % self.length_multiple:
            raise ValueError(f"horizon: expected a multiple of {self.length_multiple}, got {x.shape[1]}")
        h = to_trunk_layout(self.features(x).transpose(1, 2))
        skips = []
        for first, second, down in self.downs:
            h = second(first(h, cond), cond)
            skips.append(h)
            h = down(h)
        for block in self.mid:
            h = block(h, cond)
        for first, second, up in self.ups:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(second(first(h, cond), cond))
        return from_trunk_layout(self.final(h)).transpose(1, 2)


def _time_mlp(embed_dim: int, hidden: int, out_dim: int, depth: int) -> nn.Sequential:
    layers: list[nn.Module] = [SinusoidalEmbedding(embed_dim), nn.Linear(embed_dim, hidden), Mish()]
    for _ in range(depth - 2):
        layers += [nn.Linear(hidden, hidden), Mish()]
    layers.append(nn.Linear(hidden, out_dim))
    return nn.Sequential(*layers)


class OverlapEncoder(Trunk):
    """Encodes a neighbour's noisy overlap (batch, overlap, state_dim) and its noise level into a vector."""

    def __init__(
        self,
        state_dim: int,
        overlap: int,
        base_dim: int,
        dim_mults: tuple[int, ...],
        time_dim: int,
        out_dim: int,
        mlp_dims: tuple[int, ...],
        kernel: int = 5,
        input_octaves: int = 0,
    ):
        super().__init__()
        self.out_dim = out_dim
        self.time = _time_mlp(time_dim, 4 * time_dim, time_dim, depth=2)
        self.features = FourierFeatures(state_dim, input_octaves)
        channels = [self.features.out_dim, *[base_dim * m for m in dim_mults]]
        pairs = list(pairwise(channels))
        self.levels = nn.ModuleList()
        length = overlap
        for level, (cin, cout) in enumerate(pairs):
            last = level == len(pairs) - 1
            self.levels.append(
                nn.ModuleList(
                    [
                        ConditionedResBlock(cin, cout, time_dim, 2 * time_dim, kernel),
                        ConditionedResBlock(cout, cout, time_dim, 2 * time_dim, kernel),
                        nn.Identity() if last else _downsample(cout),
                    ]
                )
            )
            if not last:
                length = (length - 1) // 2 + 1
        width = channels[-1]
        self.mid = nn.ModuleList([ConditionedResBlock(width, width, time_dim, 2 * time_dim, kernel) for _ in range(2)])
        self.mid_out = nn.Sequential(ConvNormMish(width, width, 3), Conv1d(width, width, 1))
        dims = [width * length, *mlp_dims, out_dim]
        head: list[nn.Module] = []
        for i, (din, dout) in enumerate(pairwise(dims)):
            head.append(nn.Linear(din, dout))
            if i < len(dims) - 2:
                head.append(Mish())
        self.head = nn.Sequential(*head)

    def eager_forward(self, overlap: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """overlap: (batch, overlap, state_dim), t: (batch,) -> (batch, out_dim)."""
        temb = self.time(t)
        h = to_trunk_layout(self.features(overlap).transpose(1, 2))
        for first, second, down in self.levels:
            h = down(second(first(h, temb), temb))
        for block in self.mid:
            h = block(h, temb)
        h = from_trunk_layout(self.mid_out(h))
        return self.head(h.transpose(1, 2).flatten(1))  # time-major flattening


class DenoiserConfig(BaseModel):
    """Widths of the chunk denoiser. Defaults are the reference sizes of method.md §2."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    base_dim: int = Field(128, ge=8)
    dim_mults: tuple[int, ...] = (1, 2, 4, 8)
    kernel: int = Field(5, ge=1)
    time_dim: int = Field(96, ge=4)
    overlap_feature_dim: int = Field(256, ge=1)
    token_dim: int = Field(32, ge=0)
    encoder_base_dim: int = Field(32, ge=8)
    encoder_dim_mults: tuple[int, ...] = (1, 2, 3, 4)
    encoder_time_dim: int = Field(32, ge=4)
    encoder_mlp_dims: tuple[int, ...] = (1280, 512)
    input_octaves: int = Field(
        0,
        ge=0,
        le=12,
        description="Fourier-feature octaves of the position inputs (chunk and overlaps); 0 = raw coordinates as "
        "in the reference",
    )

    @classmethod
    def reference(cls) -> DenoiserConfig:
        return cls()


@dataclass
class ChunkConditions:
    """Per-row conditioning of one denoiser call (method.md §2.1).

    ``start_overlap`` / ``end_overlap``: (batch, overlap, state_dim) noisy neighbour frames, their noise
    labels ``start_t`` / ``end_t`` (batch,), and ``use_start`` / ``use_end`` (batch,) bool saying which rows
    are conditioned on them. ``start_inpainted`` / ``end_inpainted`` (batch,) bool flag rows whose first /
    last frame was overwritten with the clean start / goal.
    """

    start_overlap: torch.Tensor
    start_t: torch.Tensor
    use_start: torch.Tensor
    end_overlap: torch.Tensor
    end_t: torch.Tensor
    use_end: torch.Tensor
    start_inpainted: torch.Tensor
    end_inpainted: torch.Tensor

    def __post_init__(self) -> None:
        if bool((self.use_start & self.start_inpainted).any()) or bool((self.use_end & self.end_inpainted).any()):
            raise ValueError("conditions: a side cannot be both overlap-conditioned and inpainted")

    @classmethod
    def cat(cls, parts: list[ChunkConditions]) -> ChunkConditions:
        return cls(*(torch.cat([getattr(p, f) for p in parts]) for f in cls.__dataclass_fields__))

    def rows(self, index: slice) -> ChunkConditions:
        """The conditions of some rows (a data-parallel rank's share of a batch)."""
        return ChunkConditions(*(getattr(self, f)[index] for f in self.__dataclass_fields__))

    def to(self, device: torch.device) -> ChunkConditions:
        """The same conditions on ``device`` (the tensors themselves where they are there already)."""
        return ChunkConditions(*(getattr(self, f).to(device) for f in self.__dataclass_fields__))

    def without_overlaps(self) -> ChunkConditions:
        """The classifier-free-guidance "unconditional" branch: overlap features off, inpainting kept."""
        off = torch.zeros_like(self.use_start)
        return ChunkConditions(
            self.start_overlap,
            self.start_t,
            off,
            self.end_overlap,
            self.end_t,
            off,
            self.start_inpainted,
            self.end_inpainted,
        )


def _overlap_features(encoder: OverlapEncoder, overlap: torch.Tensor, t: torch.Tensor, use: torch.Tensor):
    """(batch, out_dim) features of the rows with ``use``, zeros for the others.

    With gradients (training) the encoder runs on every row and the unused rows are zeroed, as the reference
    does. Without, it runs only on the rows that use it, which gives the same result (every layer works per
    row) without the wasted work: in GSC no row uses an overlap, in a guided batch half of them do not.
    """
    if SHORTCUTS.skip_unused_encoders and not torch.is_grad_enabled():
        rows = use.nonzero().squeeze(1)
        if rows.numel() < use.numel():
            if not rows.numel():
                return overlap.new_zeros(use.shape[0], encoder.out_dim)
            features = encoder(overlap[rows], t[rows])
            out = features.new_zeros(use.shape[0], features.shape[1])
            out[rows] = features
            return out
    return encoder(overlap, t) * use[:, None]


class ChunkDenoiser(nn.Module):
    """Predicts the clean chunk x0 from a noisy chunk, its step t and the neighbours' noisy overlaps.

    Conditioning vector = [time embedding, start-overlap features, end-overlap features, start token,
    end token]; the tokens are constant (not learned) ones/zeros flags for inpainted endpoints.
    """

    kind = "chunk"

    def __init__(self, state_dim: int, horizon: int, overlap: int, config: DenoiserConfig):
        super().__init__()
        self.state_dim, self.horizon, self.overlap, self.config = state_dim, horizon, overlap, config
        c = config
        self.time = _time_mlp(c.time_dim, 2 * c.time_dim, c.time_dim, depth=3)

        def encoder() -> OverlapEncoder:
            return OverlapEncoder(
                state_dim,
                overlap,
                c.encoder_base_dim,
                c.encoder_dim_mults,
                c.encoder_time_dim,
                c.overlap_feature_dim,
                c.encoder_mlp_dims,
                c.kernel,
                c.input_octaves,
            )

        self.start_encoder = encoder()
        self.end_encoder = encoder()
        self.register_buffer("token_on", torch.ones(c.token_dim), persistent=False)
        cond_dim = c.time_dim + 2 * c.overlap_feature_dim + 2 * c.token_dim
        self.unet = TemporalUNet(state_dim, c.base_dim, c.dim_mults, cond_dim, c.kernel, c.input_octaves)
        if horizon % self.unet.length_multiple:
            raise ValueError(f"horizon: expected a multiple of {self.unet.length_multiple}, got {horizon}")

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: ChunkConditions) -> torch.Tensor:
        """x: (batch, horizon, state_dim) noisy chunk, t: (batch,) -> x0 prediction of the same shape."""
        start = _overlap_features(self.start_encoder, cond.start_overlap, cond.start_t, cond.use_start)
        end = _overlap_features(self.end_encoder, cond.end_overlap, cond.end_t, cond.use_end)
        start_token = cond.start_inpainted[:, None] * self.token_on[None, :]
        end_token = cond.end_inpainted[:, None] * self.token_on[None, :]
        vector = torch.cat([self.time(t), start, end, start_token, end_token], dim=-1)
        return self.unet(x, vector)


class MonolithicConfig(BaseModel):
    """The Decision-Diffuser baseline trunk (method.md §6.1): time embedding only, no overlap encoders."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    base_dim: int = Field(128, ge=8)
    dim_mults: tuple[int, ...] = (1, 2, 4, 8)
    kernel: int = Field(5, ge=1)
    time_dim: int = Field(96, ge=4)


class MonolithicDenoiser(nn.Module):
    """x0 predictor conditioned on t only; start and goal enter by inpainting frames 0 and -1."""

    kind = "monolithic"

    def __init__(self, state_dim: int, horizon: int, config: MonolithicConfig):
        super().__init__()
        self.state_dim, self.horizon, self.config = state_dim, horizon, config
        self.time = _time_mlp(config.time_dim, 2 * config.time_dim, config.time_dim, depth=3)
        self.unet = TemporalUNet(state_dim, config.base_dim, config.dim_mults, config.time_dim, config.kernel)
        if horizon % self.unet.length_multiple:
            raise ValueError(f"horizon: expected a multiple of {self.unet.length_multiple}, got {horizon}")

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.unet(x, self.time(t))


class InverseDynamicsConfig(BaseModel):
    """The inverse dynamics' MLP and what it is asked. ``observes``: what it sees of where the agent is, the
    planned state (a point mass, the cube: what the plan holds is all that moves) or the env's whole observation
    (the ant: the planned xy says nothing about its legs, so the MLP gets the 29-d observation, as the
    reference's ant does, method.md §5.5). ``max_ahead``: None, the target is the planned state exactly one
    planner frame later; N, the target is the planned state k env steps later, k drawn uniformly from 1..N in
    training (the reference's ant: 11), so a controller may aim it anywhere in that range."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    hidden_dim: int = Field(512, ge=1)
    hidden_layers: int = Field(3, ge=1)
    observes: Literal["state", "observation"] = "state"
    max_ahead: int | None = Field(None, ge=1)


class InverseDynamics(nn.Module):
    """MLP (normalized state or observation, normalized target state) -> action in [-1, 1]
    (``InverseDynamicsConfig`` says which input and which target)."""

    def __init__(
        self, state_dim: int, action_dim: int, config: InverseDynamicsConfig, observation_dim: int | None = None
    ):
        super().__init__()
        if config.observes == "observation" and observation_dim is None:
            raise ValueError("invdyn.observes: 'observation' needs the observation_dim of the env, got none")
        self.state_dim, self.action_dim, self.config = state_dim, action_dim, config
        self.input_dim = observation_dim if config.observes == "observation" else state_dim
        layers: list[nn.Module] = []
        width = self.input_dim + state_dim
        for _ in range(config.hidden_layers):
            layers += [nn.Linear(width, config.hidden_dim), nn.GELU()]
            width = config.hidden_dim
        head = nn.Linear(width, action_dim)
        bound = math.sqrt(0.01 / ((width + action_dim) / 2))
        nn.init.uniform_(head.weight, -bound, bound)
        nn.init.zeros_(head.bias)
        self.net = nn.Sequential(*layers, head)

    def forward(self, state: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:
        """state: (..., input_dim), next_state: (..., state_dim), normalized -> (..., action_dim) raw; callers clip
        to [-1, 1]."""
        return self.net(torch.cat([state, next_state], dim=-1))

    def to_numpy(self) -> NumpyInverseDynamics:
        """A frozen float64 NumPy copy of this network (see ``NumpyInverseDynamics``)."""
        return NumpyInverseDynamics(self)


class NumpyInverseDynamics:
    """The same MLP as an ``InverseDynamics`` in float64 NumPy, frozen at copy time: a few hundred
    microseconds per call on the caller's thread, so that a controller's closed-loop action never waits behind
    a plan on the service's one PyTorch thread. Agrees with ``forward`` to float32 rounding (tested)."""

    def __init__(self, module: InverseDynamics):
        linears = [m for m in module.net if isinstance(m, nn.Linear)]
        self.layers = [
            (m.weight.detach().double().numpy().copy(), m.bias.detach().double().numpy().copy()) for m in linears
        ]

    def __call__(self, state: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        """state, next_state: (..., state_dim) normalized -> (..., action_dim) raw, float64; callers clip."""
        x = np.concatenate([state, next_state], axis=-1)
        for weight, bias in self.layers[:-1]:
            x = x @ weight.T + bias
            x = 0.5 * x * (1.0 + erf(x / np.sqrt(2.0)))  # exact GELU, as nn.GELU()
        weight, bias = self.layers[-1]
        return x @ weight.T + bias


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
