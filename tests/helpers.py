"""Test helpers that the package does not need: the paper's set-up, a controller from a function,
one critic of the twin network, a fresh fit of the training-hours price model."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from fedcharge.config import Config, SACConfig, load_config
from fedcharge.evaluation.controllers import StepContext
from fedcharge.prices.data import Forecaster, PriceData

REPO = Path(__file__).resolve().parents[1]
PAPER_YAML = REPO / "configs" / "paper.yaml"
#: what configs/paper.yaml changes from the default set-up, as a nested dict
PAPER: dict[str, Any] = yaml.safe_load(PAPER_YAML.read_text())


def paper_config() -> Config:
    """The paper's set-up (configs/paper.yaml over the default), a fresh object each call."""
    return load_config(PAPER_YAML)


def paper_sac(**overrides: Any) -> SACConfig:
    """The paper's SAC settings (configs/paper.yaml), with ``overrides``."""
    return SACConfig(**{**PAPER["sac"], **overrides})


class CallableController:
    """``fn(obs, ctx) -> action`` as a causal controller."""

    causal = True

    def __init__(self, config: Config, fn: Callable[[np.ndarray, StepContext], float], name: str = "callable") -> None:
        self.config, self.fn, self.name = config, fn, name

    def begin(self, session: Any) -> None:
        pass

    def act(self, obs: np.ndarray, ctx: StepContext) -> float:
        return float(self.fn(obs, ctx))


def critic(agent: Any, k: int, target: bool = False) -> Callable[[Any, Any], Any]:
    """Critic ``k`` (0 or 1) of ``agent``'s twin network (or of its target): ``(obs, action) -> Q (B, 1)``."""
    twin = agent.critic_target if target else agent.critic
    return lambda obs, action: twin(obs, action)[k]


def fit_training_model(prices: PriceData) -> Forecaster:
    """A fresh fit of the price model on the training hours of ``prices`` only (not the memoised one)."""
    return PriceData(prices.series, prices.region, prices.train_last_day_of_month, prices.day_ahead).training_model()


def paper_config_from(data: dict[str, Any] | None, source: str = "<dict>") -> Config:
    """``data`` (nested settings) over the paper's set-up, validated like a config file."""
    from fedcharge.config import config_from_dict

    def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
        out = dict(base)
        for k, v in over.items():
            out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
        return out

    return config_from_dict(merge(PAPER, data or {}), source)


def tiny_cfg(**fed: Any) -> Config:
    """The paper set-up made tiny for federation tests (45 price days, batch 8, 2 rounds, an evaluation each
    round of 2 sessions); ``fed``: federation settings over it."""
    cfg = paper_config()
    cfg.prices.model_days = 45  # Jan 1 – Feb 14: training days 1..20 of each month, evaluation the rest
    cfg.sac.learning_starts = 8
    cfg.sac.batch_size = 8
    cfg.sac.buffer_size = 2000
    cfg.federation.num_rounds = 2
    cfg.federation.eval_every = 1
    cfg.federation.eval_sessions = 2
    for k, v in fed.items():
        setattr(cfg.federation, k, v)
    return cfg
