"""A model's inverse dynamics in NumPy alone, for a controller that would rather act on its own thread than call
the service's ``Act`` every step (``PlannerClient.inverse_dynamics()`` fetches it once).

The network is the service's: an MLP with exact GELU activations on [normalized input, normalized target] whose
output is the action, clipped to [-1, 1]. ``input`` is what the model's inverse dynamics observes (the planned
state, or the env's whole observation for the ant) and ``target`` the planned state to move toward. Only NumPy
is needed: GELU's ``erf`` is computed here (``erf``) to within 2e-7, so actions agree with ``Act``'s to float32
rounding (tested).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# erfc(z) = t exp(-z² + P(t)), t = 1 / (1 + z/2), with P a Chebyshev fit (the erfcc of Press et al., Numerical
# Recipes): fractional error below 1.2e-7 for every z >= 0.
_ERFC_COEFFICIENTS = (
    -1.26551223,
    1.00002368,
    0.37409196,
    0.09678418,
    -0.18628806,
    0.27886807,
    -1.13520398,
    1.48851587,
    -0.82215223,
    0.17087277,
)


def erf(x: np.ndarray) -> np.ndarray:
    """The error function, elementwise, to within about 1.2e-7 (NumPy only)."""
    x = np.asarray(x, dtype=np.float64)
    z = np.abs(x)
    t = 1.0 / (1.0 + 0.5 * z)
    poly = np.zeros_like(z)
    for c in reversed(_ERFC_COEFFICIENTS):
        poly = poly * t + c
    erfc = t * np.exp(-z * z + poly)
    return np.where(x >= 0, 1.0 - erfc, erfc - 1.0)


def gelu(x: np.ndarray) -> np.ndarray:
    """Exact GELU, x Φ(x), as ``torch.nn.GELU()`` computes it."""
    return 0.5 * x * (1.0 + erf(x / np.sqrt(2.0)))


@dataclass(frozen=True)
class LocalInverseDynamics:
    """Weights (out, in) and biases (out,) of each layer, and the min-max bounds of the input and the target.
    ``model`` and ``version`` say whose weights these are, so that a controller can tell when a reload served
    a newer version (``GetModel``) and fetch again."""

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    input_low: np.ndarray
    input_high: np.ndarray
    target_low: np.ndarray
    target_high: np.ndarray
    observes: str  # "state" or "observation": what a row of ``act``'s first argument is
    max_ahead: int | None  # targets up to this many env steps ahead (None: one planner frame)
    model: str = ""
    version: str = ""
    # The layers in float64, converted once: a product of float32 weights with float64 rows converts the whole
    # weight matrix on every call, which cost 8x the network itself (bench.plan_latency, Act section).
    _layers: tuple[tuple[np.ndarray, np.ndarray], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        """Refuse layers that do not chain (from a corrupted message, say) here rather than at the first ``act``."""
        width = self.input_dim + self.target_dim
        if not self.weights or len(self.weights) != len(self.biases):
            raise ValueError(
                f"layers: expected as many biases as weights (at least one), got {len(self.weights)} "
                f"weights and {len(self.biases)} biases"
            )
        for index, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            if weight.ndim != 2 or weight.shape[1] != width or bias.shape != weight.shape[:1]:
                raise ValueError(
                    f"layer {index}: expected weights (out, {width}) and biases (out,), got {weight.shape} and "
                    f"{bias.shape}"
                )
            width = weight.shape[0]
        for side in ("input", "target"):
            low, high = getattr(self, f"{side}_low"), getattr(self, f"{side}_high")
            if np.shape(low) != np.shape(high) or not np.all(np.greater(high, low)):
                raise ValueError(f"{side}_low, {side}_high: expected equal lengths and high > low, got {low}, {high}")
        layers = tuple(
            (np.asarray(weight, dtype=np.float64).T, np.asarray(bias, dtype=np.float64))
            for weight, bias in zip(self.weights, self.biases, strict=True)
        )
        object.__setattr__(self, "_layers", layers)

    @property
    def action_dim(self) -> int:
        return len(self.biases[-1])

    @property
    def input_dim(self) -> int:
        return len(self.input_low)

    @property
    def target_dim(self) -> int:
        return len(self.target_low)

    def act(self, states, targets) -> np.ndarray:
        """Actions (rows, action_dim) in [-1, 1] from ``states`` (rows, input_dim) toward ``targets`` (rows,
        target_dim), world units; one state and one target may be given as two 1-D sequences."""
        states, targets = (np.atleast_2d(np.asarray(x, dtype=np.float64)) for x in (states, targets))
        for name, array, width in (("states", states, self.input_dim), ("targets", targets, self.target_dim)):
            if array.ndim != 2 or array.shape[1] != width:
                raise ValueError(f"{name}: expected shape (rows, {width}), got {array.shape}")
        if len(states) != len(targets):
            raise ValueError(f"targets: expected {len(states)} rows (one per state), got {len(targets)}")
        inputs = _normalize(states, self.input_low, self.input_high)
        x = np.concatenate([inputs, _normalize(targets, self.target_low, self.target_high)], axis=1)
        for weight_t, bias in self._layers[:-1]:
            x = gelu(x @ weight_t + bias)
        weight_t, bias = self._layers[-1]
        return np.clip(x @ weight_t + bias, -1.0, 1.0).astype(np.float32)


def _normalize(x: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    return 2.0 * (x - low) / (high - low) - 1.0
