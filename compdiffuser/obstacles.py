"""Map-aware planning: a clearance field of a maze's walls, used to steer and rank sampled plans.

CompDiffuser's planner learns the walls only from where the data went. When the map is known (every
OGBench maze is), two cheap uses of it help a small model a lot:

- **obstacle guidance**: after every denoising step's x0 estimate, frames closer than ``margin`` to a wall
  (or inside one) are pushed out along the field's gradient, ``p <- p + w (margin - s(p)) grad s / |grad s|``;
  the DDIM step then continues from the corrected estimate, so later steps denoise around the walls
  instead of through them. It is a projection-style constraint step of the kind used for collision
  avoidance in diffusion motion planners, applied in x0 space like the reference's clamp.
- **map-aware ranking**: candidates are ordered by how many of their (densified) frames violate the
  clearance first, and by the reference's junction inconsistency second.

Neither is part of the reference method; a planner uses them only when asked (``obstacle_guidance > 0``).

``s(p)`` is the signed distance to the walls in world units (positive in free space, negative inside a
wall block), precomputed on a grid and interpolated bilinearly.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from compdiffuser.mazes import MAZE_UNIT, MazeSpec, cell_to_xy

AGENT_RADIUS = 0.7  # OGBench's point agent is a sphere of this radius (method.md §9.1)


def _box_distance(points: np.ndarray, centres: np.ndarray, half: float) -> np.ndarray:
    """Euclidean distance of points (P, 2) to the nearest of axis-aligned squares (K, 2); 0 inside one."""
    best = np.full(len(points), np.inf)
    for centre in centres:
        gap = np.maximum(np.abs(points - centre) - half, 0.0)
        best = np.minimum(best, np.hypot(gap[:, 0], gap[:, 1]))
    return best


class ClearanceField:
    """Signed distance to a maze's walls on a grid of ``resolution`` world units, with its gradient."""

    def __init__(self, maze: MazeSpec, resolution: float = 0.125):
        half = MAZE_UNIT / 2
        height, width = maze.grid.shape
        low = cell_to_xy((0, 0)) - half
        high = cell_to_xy((height - 1, width - 1)) + half
        xs = np.arange(low[0], high[0] + 1e-9, resolution)
        ys = np.arange(low[1], high[1] + 1e-9, resolution)
        gx, gy = np.meshgrid(xs, ys)  # (len(ys), len(xs)): rows follow y
        points = np.stack([gx.ravel(), gy.ravel()], axis=1)
        walls = np.array([cell_to_xy(c) for c in maze.wall_cells()])
        free = np.array([cell_to_xy(c) for c in maze.free_cells])
        signed = _box_distance(points, walls, half) - _box_distance(points, free, half)
        signed = signed.reshape(gx.shape)
        grad_y, grad_x = np.gradient(signed, resolution)
        self.low = torch.tensor(low, dtype=torch.float32)
        self.high = torch.tensor([xs[-1], ys[-1]], dtype=torch.float32)
        # (1, 3, rows, cols): signed distance and its x, y derivatives, for one grid_sample call
        self.grid = torch.tensor(np.stack([signed, grad_x, grad_y])[None], dtype=torch.float32)

    def sample(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Signed distance (...,) and its gradient (..., 2) at world points xy (..., 2)."""
        flat = xy.reshape(1, -1, 1, 2).float()
        unit = 2.0 * (flat - self.low) / (self.high - self.low) - 1.0  # grid_sample's [-1, 1] coordinates
        values = F.grid_sample(self.grid, unit, mode="bilinear", padding_mode="border", align_corners=True)
        values = values[0, :, :, 0].T.reshape(*xy.shape[:-1], 3)  # (..., [s, ds/dx, ds/dy])
        return values[..., 0], values[..., 1:]

    def project(self, xy: torch.Tensor, margin: float = AGENT_RADIUS, weight: float = 1.0, iterations: int = 2):
        """Push points (..., 2) with clearance below ``margin`` out by ``weight`` times their shortfall."""
        out = xy.float()
        for _ in range(iterations):
            signed, grad = self.sample(out)
            shortfall = (margin - signed).clamp(min=0.0)
            direction = grad / grad.norm(dim=-1, keepdim=True).clamp(min=1e-6)
            out = out + weight * shortfall[..., None] * direction
        return out.to(xy.dtype)

    def violations(self, trajectories: torch.Tensor, margin: float = AGENT_RADIUS, substeps: int = 4):
        """Frames closer than ``margin`` to a wall, per trajectory (..., frames, 2) -> (...,) counts.

        Each segment is checked at ``substeps`` points, so a jump across a wall between two frames that
        both lie clear of it still counts.
        """
        a, b = trajectories[..., :-1, :], trajectories[..., 1:, :]
        fractions = torch.arange(substeps, dtype=trajectories.dtype) / substeps
        dense = a[..., None, :] + fractions[:, None] * (b - a)[..., None, :]  # (..., frames-1, substeps, 2)
        signed, _ = self.sample(dense)
        ends, _ = self.sample(trajectories[..., -1:, :])
        return (signed < margin).flatten(-2).sum(-1) + (ends < margin).sum(-1)
