"""Build environments and session samplers from the config."""

from __future__ import annotations

from fedcharge.config import Config
from fedcharge.env.ev_env import EVChargingEnv


def make_sampler(cfg: Config, user_type: str | None = None, split: str = "train"):
    """Session sampler of one user type (``None``: all types of the config pooled)."""
    from fedcharge.prices import load_prices
    from fedcharge.users import MixtureSampler, SessionSampler

    prices = load_prices(cfg.prices)
    if split == "train" and cfg.prices.train_synthetic_days:
        from fedcharge.prices.forecast import synthetic_training_prices

        prices = synthetic_training_prices(prices, cfg.prices.train_synthetic_days, seed=cfg.prices.model_seed + 1)
    n = cfg.prices.history_h
    if user_type is not None:
        return SessionSampler(cfg.users.type_named(user_type), cfg.users, prices, split=split, history_h=n)
    return MixtureSampler(
        [SessionSampler(t, cfg.users, prices, split=split, history_h=n) for t in cfg.users.types]
    )


def default_sampler(cfg: Config):
    """All user types pooled, on training days: what ``gymnasium.make`` gets with no sampler."""
    return make_sampler(cfg, None, "train")


def make_env(cfg: Config | None = None, user_type: str | None = None, split: str = "train") -> EVChargingEnv:
    """An EVChargingEnv whose sessions come from ``user_type`` (None: pooled) on ``split`` days.

    Observation scaling (and the state's price profile or forecast model) always comes from the
    training hours of the configured price series, also when the training sessions are drawn on
    synthetic days (``prices.train_synthetic_days``), so training and evaluation see one scale.
    """
    from fedcharge.prices import load_prices

    cfg = cfg if cfg is not None else Config()
    sampler = make_sampler(cfg, user_type, split)
    return EVChargingEnv(cfg, sampler, **state_price_inputs(cfg, load_prices(cfg.prices)))


def state_price_inputs(cfg: Config, prices) -> dict:
    """The price-derived inputs of :class:`EVChargingEnv`, all from the training hours of ``prices``
    (a PriceData): the observation scaling, and the profile or the fitted price model of the
    state's forecast (``observation.price_forecast_h`` / ``price_forecast_source``), else None."""
    forecast = cfg.observation.price_forecast_h > 0
    model = forecast and cfg.observation.price_forecast_source == "model"
    price_model = None
    if model:
        from fedcharge.prices.forecast import training_model

        price_model = training_model(prices)
    return {
        "price_mean_usd_per_mwh": prices.train_mean_usd_per_mwh,
        "price_std_usd_per_mwh": prices.train_std_usd_per_mwh,
        "price_profile_usd_per_mwh": prices.train_profile_usd_per_mwh() if forecast and not model else None,
        "price_model": price_model,
    }
