"""Planning: the session LP (HiGHS), the planners' causal price forecasts and the hybrid's learned SoC value.

Below the environment and the learner in the import layers (it needs only the model, sessions and prices), so a
client's training can plan as the evaluation's MPC does.
"""

from fedcharge.planning.forecast import ModelForecaster, fit_forecast_model, persistence_forecast
from fedcharge.planning.lp import FirstStep, LPSolution, SessionLP, solve_session

__all__ = ["FirstStep", "LPSolution", "ModelForecaster", "SessionLP", "fit_forecast_model", "persistence_forecast",
           "solve_session"]
