"""CompDiffuser: long-horizon plans composed from a diffusion model of short trajectory chunks.

The public entry point is ``Planner`` (``compdiffuser.planner``); the modules, in data-flow order, are
``mazes`` → ``data`` → ``windows`` → ``networks`` → ``diffusion`` → ``compose`` → ``train`` →
``checkpoint`` → ``planner``. What differs between environments (the env, its tasks and dataset, its planned
state, route graph, walls, episode runner and figures) is asked of the env's family in ``compdiffuser.envs``
(``get_env(manifest.data.env)``), never decided by comparing its name. ``compdiffuser.types`` (modes, options,
results) needs only numpy, and importing this package imports nothing else until a name is used: a client of
the service that uses ``PlanResult`` or ``PlanOptions`` never loads PyTorch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

_EXPORTS = {
    "ModelLoadError": "compdiffuser.checkpoint",
    "PlanArgumentError": "compdiffuser.errors",
    "Planner": "compdiffuser.planner",
    "PlanResult": "compdiffuser.types",
    "PlanOptions": "compdiffuser.types",
    "Mode": "compdiffuser.types",
    "Route": "compdiffuser.types",
}
__all__ = ["Mode", "ModelLoadError", "PlanArgumentError", "PlanOptions", "PlanResult", "Planner", "Route"]

if TYPE_CHECKING:
    from compdiffuser.checkpoint import ModelLoadError
    from compdiffuser.errors import PlanArgumentError
    from compdiffuser.planner import Planner
    from compdiffuser.types import Mode, PlanOptions, PlanResult, Route


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'compdiffuser' has no attribute {name!r}")
