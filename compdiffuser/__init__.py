"""CompDiffuser: long-horizon plans composed from a diffusion model of short trajectory chunks.

The public entry point is ``Planner`` (``compdiffuser.planner``); the modules, in data-flow order, are
``mazes`` → ``data`` → ``windows`` → ``networks`` → ``diffusion`` → ``compose`` → ``train`` →
``checkpoint`` → ``planner``.
"""

from compdiffuser.checkpoint import ModelLoadError
from compdiffuser.planner import PlanArgumentError, Planner, PlanResult

__all__ = ["ModelLoadError", "PlanArgumentError", "PlanResult", "Planner"]
