"""The planner's inverse dynamics as actions: the plans' actions (``_plan_actions``), a controller's
``inverse_dynamics`` toward a plan's next state, and the Act RPC's closed-loop ``act`` in NumPy.

``ClosedLoopActions`` is a part of ``Planner`` (its base class), kept apart from planning: it reads the
planner's ``invdyn``, ``normalizer``, ``act_normalizer``, ``state_dim``, ``action_dim``, ``_numpy_invdyn``, and
``name`` and ``version`` (to label ``local_inverse_dynamics``) and nothing else. An inverse dynamics that observes
the env's whole observation (the ant's: its planned xy says nothing of its legs) acts only closed loop, from an
observation: its plans carry no actions and ``act``'s states are observations (``act_dim`` wide).
"""

from __future__ import annotations

import numpy as np
import torch

from compdiffuser.errors import PlanArgumentError
from compdiffuser_api.invdyn import LocalInverseDynamics


class ClosedLoopActions:
    """Actions from the inverse dynamics, for ``Planner``."""

    @property
    def act_dim(self) -> int:
        """The width of ``act``'s states: the planned state's, or the env observation's (``invdyn.observes``)."""
        return self.invdyn.input_dim

    @property
    def plans_actions(self) -> bool:
        """Whether plans carry open-loop actions (not where the inverse dynamics needs the whole observation)."""
        return self.invdyn.config.observes == "state"

    def _invdyn_actions(self, normalized_from: torch.Tensor, normalized_to: torch.Tensor) -> torch.Tensor:
        return self.invdyn(normalized_from, normalized_to).clamp(-1.0, 1.0)

    def _plan_actions(self, chosen) -> list[torch.Tensor]:
        """Each chosen plan's actions, the inverse dynamics on every consecutive frame pair of every plan in one
        call (plans may differ in length); (0, action_dim) each where plans carry none (``plans_actions``)."""
        if not self.plans_actions:
            return [torch.zeros(0, self.action_dim) for _ in chosen]
        normalized = [self.normalizer.normalize(c.trajectory) for c in chosen]
        pairs_from = torch.cat([t[:-1] for t in normalized])
        pairs_to = torch.cat([t[1:] for t in normalized])
        return list(self._invdyn_actions(pairs_from, pairs_to).split([len(t) - 1 for t in normalized]))

    @torch.inference_mode()
    def inverse_dynamics(self, states, next_states) -> np.ndarray:
        """The actions that take ``states`` to ``next_states`` ((N, state_dim) world units each), as the plans'
        actions are made: for a controller that acts from where it is toward the plan's next state. A model whose
        inverse dynamics observes the whole observation has no such actions (``act`` takes observations)."""
        if not self.plans_actions:
            raise PlanArgumentError("states", f"observations of {self.act_dim} numbers, through act", "planned states")
        pairs = [torch.as_tensor(np.asarray(x), dtype=torch.float32) for x in (states, next_states)]
        return self._invdyn_actions(*(self.normalizer.normalize(x) for x in pairs)).numpy()

    MAX_ACT_ROWS = 1024

    def act(self, states, targets) -> np.ndarray:
        """Closed-loop actions: the inverse dynamics from each observed state (rows, act_dim: the planned state, or
        the env's observation where the inverse dynamics observes it) toward its target (rows, state_dim), world
        units; a single state and target may be given as two 1-D sequences. Shapes and finiteness are checked
        (``PlanArgumentError`` naming ``states`` or ``targets``), the range is not: an arm observed outside the
        training data's range still gets an action (the network extrapolates there)."""
        rows = []
        for name, value, width in (("states", states, self.act_dim), ("targets", targets, self.state_dim)):
            try:
                array = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                raise PlanArgumentError(name, f"rows of {width} numbers", repr(value)) from None
            array = array[None] if array.ndim == 1 else array
            if array.ndim != 2 or array.shape[1] != width or not 1 <= len(array) <= self.MAX_ACT_ROWS:
                raise PlanArgumentError(
                    name,
                    f"shape (rows, {width}) with 1 <= rows <= {self.MAX_ACT_ROWS}",
                    f"shape {array.shape}",
                )
            if not np.all(np.isfinite(array)):
                raise PlanArgumentError(name, "finite values", array.tolist())
            rows.append(array)
        if len(rows[0]) != len(rows[1]):
            raise PlanArgumentError("targets", f"{len(rows[0])} rows (one per state)", f"{len(rows[1])} rows")
        if self._numpy_invdyn is None:
            self._numpy_invdyn = self.invdyn.to_numpy()
        raw = self._numpy_invdyn(self.act_normalizer.normalize(rows[0]), self.normalizer.normalize(rows[1]))
        return np.clip(raw, -1.0, 1.0).astype(np.float32)

    def local_inverse_dynamics(self) -> LocalInverseDynamics:
        """The inverse dynamics as NumPy weights and the bounds ``act`` normalizes with: what ``GetInverseDynamics``
        sends a controller that computes ``act``'s actions on its own thread, without PyTorch."""
        linears = [layer for layer in self.invdyn.net if isinstance(layer, torch.nn.Linear)]
        return LocalInverseDynamics(
            weights=tuple(layer.weight.detach().numpy().copy() for layer in linears),
            biases=tuple(layer.bias.detach().numpy().copy() for layer in linears),
            input_low=np.asarray(self.act_normalizer.low),
            input_high=np.asarray(self.act_normalizer.high),
            target_low=np.asarray(self.normalizer.low),
            target_high=np.asarray(self.normalizer.high),
            observes=self.invdyn.config.observes,
            max_ahead=self.invdyn.config.max_ahead,
            model=self.name,
            version=self.version,
        )
