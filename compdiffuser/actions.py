"""The planner's inverse dynamics as actions: the plans' actions (``_invdyn_actions``), a controller's
``inverse_dynamics`` toward a plan's next state, and the Act RPC's closed-loop ``act`` in NumPy.

``ClosedLoopActions`` is a part of ``Planner`` (its base class), kept apart from planning: it reads the
planner's ``invdyn``, ``normalizer``, ``state_dim`` and ``_numpy_invdyn`` and nothing else.
"""

from __future__ import annotations

import numpy as np
import torch

from compdiffuser.errors import PlanArgumentError


class ClosedLoopActions:
    """Actions from the inverse dynamics, for ``Planner``."""

    def _invdyn_actions(self, normalized_from: torch.Tensor, normalized_to: torch.Tensor) -> torch.Tensor:
        return self.invdyn(normalized_from, normalized_to).clamp(-1.0, 1.0)

    @torch.inference_mode()
    def inverse_dynamics(self, states, next_states) -> np.ndarray:
        """The actions that take ``states`` to ``next_states`` ((N, state_dim) world units each), as the plans'
        actions are made: for a controller that acts from where it is toward the plan's next state."""
        pairs = [torch.as_tensor(np.asarray(x), dtype=torch.float32) for x in (states, next_states)]
        return self._invdyn_actions(*(self.normalizer.normalize(x) for x in pairs)).numpy()

    MAX_ACT_ROWS = 1024

    def act(self, states, targets) -> np.ndarray:
        """Closed-loop actions: the inverse dynamics from each observed state (rows, state_dim) toward its target
        (rows, state_dim), world units; a single state and target may be given as two 1-D sequences. Shapes and
        finiteness are checked (``PlanArgumentError`` naming ``states`` or ``targets``), the range is not: an arm
        observed outside the training data's range still gets an action (the network extrapolates there)."""
        rows = []
        for name, value in (("states", states), ("targets", targets)):
            try:
                array = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                raise PlanArgumentError(name, f"rows of {self.state_dim} numbers", repr(value)) from None
            array = array[None] if array.ndim == 1 else array
            if array.ndim != 2 or array.shape[1] != self.state_dim or not 1 <= len(array) <= self.MAX_ACT_ROWS:
                raise PlanArgumentError(
                    name,
                    f"shape (rows, {self.state_dim}) with 1 <= rows <= {self.MAX_ACT_ROWS}",
                    f"shape {array.shape}",
                )
            if not np.all(np.isfinite(array)):
                raise PlanArgumentError(name, "finite values", array.tolist())
            rows.append(array)
        if len(rows[0]) != len(rows[1]):
            raise PlanArgumentError("targets", f"{len(rows[0])} rows (one per state)", f"{len(rows[1])} rows")
        if self._numpy_invdyn is None:
            self._numpy_invdyn = self.invdyn.to_numpy()
        raw = self._numpy_invdyn(*(self.normalizer.normalize(r) for r in rows))
        return np.clip(raw, -1.0, 1.0).astype(np.float32)
