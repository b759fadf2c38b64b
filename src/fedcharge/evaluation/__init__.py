"""Evaluation: reference controllers, the perfect-foresight LP, metrics, the one-week simulation."""

from fedcharge.evaluation.controllers import (
    REFERENCE_CONTROLLERS,
    CallableController,
    Controller,
    MPCController,
    OPTIONAL_CONTROLLERS,
    StochasticMPCController,
    ModelForecaster,
    OptimalController,
    PolicyController,
    StepContext,
    ThresholdController,
    UncontrolledController,
    fit_forecast_model,
    make_reference_controller,
)
from fedcharge.evaluation.evaluate import (
    EvaluationResult,
    evaluate_controllers,
    evaluate_run,
    play_session,
    print_table,
    share_of_savings,
    summarize,
)
from fedcharge.evaluation.lp import LPSolution, SessionLP, solve_session
from fedcharge.evaluation.sessions import evaluation_sessions

__all__ = [
    "REFERENCE_CONTROLLERS",
    "CallableController",
    "Controller",
    "EvaluationResult",
    "LPSolution",
    "MPCController",
    "OPTIONAL_CONTROLLERS",
    "StochasticMPCController",
    "ModelForecaster",
    "OptimalController",
    "PolicyController",
    "SessionLP",
    "StepContext",
    "ThresholdController",
    "UncontrolledController",
    "evaluate_controllers",
    "evaluate_run",
    "evaluation_sessions",
    "fit_forecast_model",
    "make_reference_controller",
    "play_session",
    "print_table",
    "share_of_savings",
    "solve_session",
    "summarize",
]
