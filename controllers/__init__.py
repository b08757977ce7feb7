"""Time-optimal planning, backstepping tracking control and closed-loop validation, and the
toolkit's main job (:func:`run_pipeline`).

The public API (the rest is in the topic modules)::

    traj = controllers.plan(params, regime=1)                 # -> Trajectory
    val = controllers.validate(model, plant, fmu=path)        # -> ValidationResult
    res = controllers.run_pipeline("data", "out")             # -> PipelineResult

Names are imported on first use, so ``import controllers`` stays cheap.
"""

from __future__ import annotations

from dsd_fmu.lazy import lazy_exports

__all__ = [
    "plan",
    "plan_move",
    "Trajectory",
    "PlanningError",
    "Backstepping",
    "PDFeedForward",
    "validate",
    "ValidationResult",
    "write_validation",
    "run_pipeline",
    "PipelineResult",
    "Campaign",
    "build_controller",
    "build_system",
]

_HOME = {
    "plan": "planner",
    "plan_move": "planner",
    "PlanningError": "planner",
    "Trajectory": "trajectory",
    "Backstepping": "backstepping",
    "PDFeedForward": "pid",
    "validate": "validation",
    "ValidationResult": "validation",
    "write_validation": "validation",
    "run_pipeline": "pipeline",
    "PipelineResult": "pipeline",
    "Campaign": "campaign",
    "build_controller": "fmu",
    "build_system": "ssp",
}


__getattr__, __dir__ = lazy_exports(__name__, _HOME, __all__)
