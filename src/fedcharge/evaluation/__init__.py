"""Evaluation: reference controllers, the perfect-foresight LP, metrics, the one-week simulation."""

from fedcharge.evaluation.controllers import (
    OPTIONAL_CONTROLLERS,
    REFERENCE_CONTROLLERS,
    Controller,
    MPCController,
    OptimalController,
    PolicyController,
    StepContext,
    StochasticMPCController,
    ThresholdController,
    UncontrolledController,
    make_reference_controller,
)
from fedcharge.evaluation.play import play_controllers, play_session
from fedcharge.evaluation.runs import evaluate_run
from fedcharge.evaluation.scoring import EvaluationResult, share_of_savings, summarize
from fedcharge.evaluation.sessions import evaluation_sessions
from fedcharge.evaluation.tables import print_table
from fedcharge.planning import LPSolution, ModelForecaster, SessionLP, fit_forecast_model, solve_session

__all__ = [
    "REFERENCE_CONTROLLERS",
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
    "play_controllers",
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
