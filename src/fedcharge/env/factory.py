"""Build environments and session samplers from the config."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from fedcharge.config import Config, ConfigError, config_from_dict, load_config
from fedcharge.env.ev_env import EVChargingEnv
from fedcharge.prices import PriceData, load_prices
from fedcharge.users import MixtureSampler, SessionSampler, Split


def make_sampler(cfg: Config, user_type: str | None = None, split: Split = "train",
                 prices: PriceData | None = None) -> SessionSampler | MixtureSampler:
    """Session sampler of one user type (``None``: all types of the config pooled) on ``split`` days.

    ``prices``: the run's price series (default: loaded from ``cfg.prices``). Training sessions are
    drawn on ``prices.train_synthetic_days`` synthetic days of the training-hours price model when the
    config asks for them, else on the series' training days.
    """
    prices = prices if prices is not None else load_prices(cfg.prices)
    if split == "train" and cfg.prices.train_synthetic_days:
        prices = prices.synthetic_training_prices(cfg.prices.train_synthetic_days, seed=cfg.prices.model_seed + 1)
    n = cfg.prices.history_h
    if user_type is not None:
        return SessionSampler(cfg.users.type_named(user_type), cfg.users, prices, split=split, history_h=n)
    return MixtureSampler(
        [SessionSampler(t, cfg.users, prices, split=split, history_h=n) for t in cfg.users.types]
    )


def as_config(config: Config | str | os.PathLike[str] | Mapping[str, Any] | None) -> Config:
    """``config`` as a :class:`Config`: a Config as it is, a YAML file's path (:func:`load_config`), a
    nested dict of settings (an overlay onto the default, :func:`config_from_dict`), ``None``: the
    default set-up; anything else is a :class:`ConfigError`."""
    if config is None:
        return Config()
    if isinstance(config, Config):
        return config
    if isinstance(config, (str, os.PathLike)):
        return load_config(config)
    if isinstance(config, Mapping):
        return config_from_dict(dict(config), "config=")
    raise ConfigError(f"config= must be a fedcharge Config, a YAML file's path or a dict of settings, "
                      f"not {type(config).__name__}")


def make_env(config: Config | str | os.PathLike[str] | Mapping[str, Any] | None = None, user_type: str | None = None,
             split: Split = "train", prices: PriceData | None = None, **env_kwargs: Any) -> EVChargingEnv:
    """An EVChargingEnv whose sessions come from ``user_type`` (None: pooled) on ``split`` days.

    ``config``: the set-up (:func:`as_config`: a Config, a YAML path or a dict; default: fedcharge's
    default set-up, what ``fedcharge train`` trains on).

    Observation scaling (and the state's price profile or forecast model) always comes from the
    training hours of the configured price series, also when the training sessions are drawn on
    synthetic days (``prices.train_synthetic_days``), so training and evaluation see one scale.
    ``prices``: the run's price series (default: loaded from ``cfg.prices``); whoever builds several
    envs loads it once and passes it. This is the entry point of
    ``gymnasium.make("fedcharge/EVCharging-v0", ...)``; ``env_kwargs`` (e.g. ``render_mode``) go to
    :class:`EVChargingEnv`.
    """
    cfg = as_config(config)
    prices = prices if prices is not None else load_prices(cfg.prices)
    sampler = make_sampler(cfg, user_type, split, prices)
    return EVChargingEnv(cfg, sampler, **{**state_price_inputs(cfg, prices, split), **env_kwargs})


def state_price_inputs(cfg: Config, prices: PriceData, split: Split = "eval") -> dict[str, Any]:
    """The price-derived inputs of :class:`EVChargingEnv`, all from the training hours of ``prices``:
    the observation scaling, and the profile or the fitted price model of the state's forecast
    (``observation.price_forecast_h`` / ``price_forecast_source``), else None. With day-ahead inputs
    and synthetic training days, the training split's model is that fit bound to the synthetic days'
    own inputs (the sessions' forecasts read the inputs of the day they are on)."""
    forecast = cfg.observation.price_forecast_h > 0
    model = forecast and cfg.observation.price_forecast_source == "model"
    source = prices
    if model and prices.day_ahead is not None and split == "train" and cfg.prices.train_synthetic_days:
        source = prices.synthetic_training_prices(cfg.prices.train_synthetic_days, seed=cfg.prices.model_seed + 1)
    return {
        "price_mean_usd_per_mwh": prices.train_mean_usd_per_mwh,
        "price_std_usd_per_mwh": prices.train_std_usd_per_mwh,
        "price_profile_usd_per_mwh": prices.train_profile_usd_per_mwh() if forecast and not model else None,
        "price_model": source.training_model() if model else None,
    }
