"""EVChargingEnv: one EV plug-in session as a Gymnasium environment (docs/model.md §2, §4).

An episode is one session, from arrival t_a to departure t_d, one step per hour.
At hour t the agent chooses a_t in [a_min, a_max] (fraction of capacity) and

    a_t      <- projection of a_t onto what the battery can take (SoC stays in [0, 1])
    r_price   = -sigma_p * psi_t * a_t                       (psi_t in ¢/kWh = $/MWh * price_scale)
    r_anxiety = -sigma_x * max(SoC_x(t) - SoC_t, 0)          if t >= t_x, else 0
    SoC_{t+1} = SoC_t + eta * a_t
    r_depart  = -sigma_d * max(SoC_d - SoC_{t_d}, 0)         on the last step (t + 1 = t_d), else 0
    r_t       = r_price + r_anxiety + r_depart

Observation (float32, dimension n + 6; n here is the state's price window, ``cfg.state_history_h``:
``prices.history_h`` by default (the paper), shorter with ``observation.price_history_h``):
    [0 .. n]  prices psi_{t-n} .. psi_t, normalised (p - mean) / std with training statistics
    [n + 1]   hours until departure / 24
    [n + 2]   hours until the anxious time / 24 (0 once inside it)
    [n + 3]   SoC_t
    [n + 4]   SoC_x(t) (0 before t_x)
    [n + 5]   SoC_d
    [n + 6], [n + 7]  sin, cos of 2 pi h / 24, h the local hour of day — only with
              ``observation.hour_of_day`` (not in the paper; off by default)
    then K values, with ``observation.price_forecast_h = K`` (not in the paper; 0 by default):
              a causal forecast of psi_{t+1} .. psi_{t+K}, normalised like the prices:
              ``price_forecast_source: profile`` the training-day mean price of that
              weekday/weekend hour; ``model`` the conditional mean of the price model fitted
              on the training hours, given the session's prices up to psi_t (its history
              included): the MPC reference's forecast
The terminal observation (at t_d, where no action is taken) repeats the last price
window (and, with the model forecast, the last forecast), since the price of hour t_d is
not part of the session.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import pandas as pd
from gymnasium import spaces

from fedcharge.config import Config
from fedcharge.env.session import Session


def normalised_price_profile(profile_usd_per_mwh: Any, mean_usd_per_mwh: float, std_usd_per_mwh: float) -> np.ndarray:
    """The price profile ``[weekend, hour]`` (shape (2, 24), $/MWh) on the observation's scale:
    (profile - mean) / std, float64. Shared by the single and the vectorised env."""
    profile = np.asarray(profile_usd_per_mwh, dtype=np.float64)
    if profile.shape != (2, 24):
        raise ValueError(f"price_profile_usd_per_mwh must have shape (2, 24), got {profile.shape}")
    if not np.all(np.isfinite(profile)):
        raise ValueError("price_profile_usd_per_mwh holds NaN or inf")
    return (profile - float(mean_usd_per_mwh)) / float(std_usd_per_mwh)


def session_model_forecast(session: Session, price_model: Any, horizon_h: int, mean_usd_per_mwh: float,
                           std_usd_per_mwh: float) -> np.ndarray:
    """The ``model`` forecast features of a session, shape (T, K) float32: row k is the price model's
    conditional mean of hours t+1 .. t+K given the session's prices up to psi_t (its whole history
    included), t = t_a + k, on the observation's scale (p - mean) / std. Shared by both envs."""
    if not session.start_time:
        raise ValueError("observation.price_forecast_source 'model' needs sessions with a start_time")
    n, T, K = session.history_h, session.duration_h, int(horizon_h)
    t_a = pd.Timestamp(session.start_time)
    tz = price_model.timezone
    t_a = t_a.tz_localize(tz) if t_a.tzinfo is None else t_a.tz_convert(tz)
    hours = pd.date_range(t_a - pd.Timedelta(hours=n), periods=n + T + K, freq="h")
    mean = price_model.rolling_conditional_mean(session.prices_usd_per_mwh, hours, n, T, K)
    return ((mean - mean_usd_per_mwh) / std_usd_per_mwh).astype(np.float32)


class SessionSource(Protocol):
    """Anything that draws sessions: ``sample(rng) -> Session``."""

    def sample(self, rng: np.random.Generator) -> Session: ...


OBS_TIME_SCALE_H = 24.0
#: offsets from psi_t (observation index n) of the time and SoC features (the module docstring's layout)
OBS_HOURS_LEFT, OBS_HOURS_TO_ANXIOUS, OBS_SOC, OBS_SOC_ANXIETY, OBS_SOC_DEPARTURE = 1, 2, 3, 4, 5
#: offsets of sin / cos of the hour of day (``observation.hour_of_day``); the forecast follows
OBS_HOUR_SIN, OBS_HOUR_COS = 6, 7


class EVChargingEnv(gym.Env):
    """Gymnasium environment of one EV's charging session.

    Args:
        config: the fedcharge config (battery, reward, the state's price window
            ``cfg.state_history_h``); defaults if None.
        sampler: draws a session at each ``reset`` (e.g. :class:`fedcharge.users.SessionSampler`).
            If None, the default sampler of the config (all user types pooled, training days).
        price_mean_usd_per_mwh, price_std_usd_per_mwh: observation scaling of prices;
            default: the training-set statistics of ``sampler.prices`` when it has them.
        render_mode: unused (no rendering); kept for the Gymnasium signature.
        price_profile_usd_per_mwh: (2, 24) $/MWh, weekday/weekend x hour, for the ``profile``
            forecast; default: the training-day profile of ``sampler.prices``.
        price_model: a :class:`~fedcharge.prices.model.PriceModel` for the ``model`` forecast;
            default: the one fitted on the training hours of ``sampler.prices``.

    ``reset(options={"session": Session})`` plays a given session instead of sampling one;
    the current session is ``env.unwrapped.session``.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        config: Config | None = None,
        sampler: SessionSource | None = None,
        price_mean_usd_per_mwh: float | None = None,
        price_std_usd_per_mwh: float | None = None,
        render_mode: str | None = None,
        price_profile_usd_per_mwh: np.ndarray | None = None,
        price_model: Any = None,
    ) -> None:
        self.config = cfg = config if config is not None else Config()
        if sampler is None:
            from fedcharge.env.factory import default_sampler

            sampler = default_sampler(cfg)
        self.sampler = sampler
        prices = getattr(sampler, "prices", None)
        if price_mean_usd_per_mwh is None:
            price_mean_usd_per_mwh = prices.train_mean_usd_per_mwh if prices is not None else 0.0
        if price_std_usd_per_mwh is None:
            price_std_usd_per_mwh = prices.train_std_usd_per_mwh if prices is not None else 1.0
        if not (math.isfinite(price_std_usd_per_mwh) and price_std_usd_per_mwh > 0):
            raise ValueError(f"price_std_usd_per_mwh must be > 0, got {price_std_usd_per_mwh}")
        self.price_mean_usd_per_mwh = float(price_mean_usd_per_mwh)
        self.price_std_usd_per_mwh = float(price_std_usd_per_mwh)
        self.history_h = n = cfg.state_history_h  # sessions may carry more history (read at an offset)
        b = cfg.battery
        self.a_min, self.a_max, self.eta = float(b.a_min), float(b.a_max), float(b.efficiency)
        self._inv_eta = 1.0 / self.eta
        self.capacity_kwh = float(b.capacity_kwh)
        r = cfg.reward
        self.sigma_p, self.sigma_x, self.sigma_d = float(r.sigma_p), float(r.sigma_x), float(r.sigma_d)
        self.price_scale = float(r.price_scale)

        self.hour_of_day = bool(cfg.observation.hour_of_day)
        self.forecast_h = K = int(cfg.observation.price_forecast_h)
        self._forecast_at = n + (OBS_HOUR_COS + 1 if self.hour_of_day else OBS_HOUR_SIN)
        dim = self._forecast_at + K
        self._profile_norm = None
        self.price_model = None
        if K and cfg.observation.price_forecast_source == "model":
            if price_model is None:
                if prices is None:
                    raise ValueError("observation.price_forecast_source 'model' needs price_model or a sampler with prices")
                from fedcharge.prices.forecast import training_model

                price_model = training_model(prices)
            self.price_model = price_model
        elif K:
            if price_profile_usd_per_mwh is None:
                if prices is None:
                    raise ValueError("observation.price_forecast_h needs price_profile_usd_per_mwh or a sampler with prices")
                price_profile_usd_per_mwh = prices.train_profile_usd_per_mwh()
            self._profile_norm = normalised_price_profile(
                price_profile_usd_per_mwh, self.price_mean_usd_per_mwh, self.price_std_usd_per_mwh
            )
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self.action_space = spaces.Box(
            np.float32(self.a_min), np.float32(self.a_max), shape=(1,), dtype=np.float32
        )
        self.render_mode = render_mode
        self.session: Session | None = None
        self._k = 0  # steps taken in this session: t = t_a + k
        self._soc = 0.0
        self._obs = np.zeros(dim, dtype=np.float32)
        self._hour0 = 0
        self._p0 = 0

    # ------------------------------------------------------------------ helpers
    def _anxiety_soc(self, k: int) -> float:
        """SoC_x at t = t_a + k (paper eq. 3), 0 before the anxious time."""
        s = self.session
        if s.arrival_h + k < s.anxious_h:
            return 0.0
        # = d_1 (exp(-d_2 k / T) - 1) / (exp(-d_2) - 1), factored as the vectorised env does it
        return self._anx_scale * math.expm1(self._anx_rate * k)

    def _write_time_features(self) -> None:
        s, n, k = self.session, self.history_h, self._k
        t = s.arrival_h + k
        self._obs[n + OBS_HOURS_LEFT] = (s.departure_h - t) / OBS_TIME_SCALE_H
        self._obs[n + OBS_HOURS_TO_ANXIOUS] = max(s.anxious_h - t, 0) / OBS_TIME_SCALE_H
        self._obs[n + OBS_SOC] = self._soc
        self._obs[n + OBS_SOC_ANXIETY] = self._anxiety_soc(k)
        self._obs[n + OBS_SOC_DEPARTURE] = s.soc_departure
        if self.hour_of_day:
            angle = (self._hour0 + k) % 24 * (2.0 * math.pi / 24.0)
            self._obs[n + OBS_HOUR_SIN] = math.sin(angle)
            self._obs[n + OBS_HOUR_COS] = math.cos(angle)
        if self.forecast_h:
            if self.price_model is None:  # the profile of hours t+1 .. t+K
                self._obs[self._forecast_at :] = self._forecast[k + 1 : k + 1 + self.forecast_h]
            else:  # the forecast made at t (the terminal observation repeats the last one)
                self._obs[self._forecast_at :] = self._forecast[min(k, s.duration_h - 1)]

    def _session_forecast(self, session: Session) -> np.ndarray:
        """The state's normalised price forecast for the session, float32.

        profile: shape (T + K + 1,), the profile of every hour t_a .. t_d + K;
        model: shape (T, K), row k the model's conditional mean of hours t+1 .. t+K given the
        session's prices up to psi_t (its whole history included), t = t_a + k.
        """
        K = self.forecast_h
        if self.price_model is None:
            return session.forecast_profile(self._profile_norm, session.duration_h + K + 1).astype(np.float32)
        return session_model_forecast(session, self.price_model, K, self.price_mean_usd_per_mwh, self.price_std_usd_per_mwh)

    def _price_window(self, k: int) -> np.ndarray:
        """Normalised prices psi_{t-n} .. psi_t of step k, shape (n + 1,), float32."""
        s, n = self.session, self.history_h
        raw = s.prices_usd_per_mwh[self._p0 + k : self._p0 + k + n + 1]
        return ((raw - self.price_mean_usd_per_mwh) / self.price_std_usd_per_mwh).astype(np.float32)

    def _validate_action(self, action: Any) -> float:
        arr = np.asarray(action, dtype=np.float64) if not isinstance(action, np.ndarray) else action
        if arr.shape not in ((1,), ()):
            raise ValueError(f"action must have shape (1,), got shape {arr.shape}")
        a = float(arr.reshape(()))
        if not math.isfinite(a):
            raise ValueError(f"action must be finite, got {a}")
        return a

    # ------------------------------------------------------------------ gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        session = (options or {}).get("session")
        if session is None:
            session = self.sampler.sample(self.np_random)
        elif not isinstance(session, Session):
            raise TypeError(f"options['session'] must be a fedcharge Session, got {type(session).__name__}")
        if session.history_h < self.history_h:
            raise ValueError(
                f"session carries {session.history_h} hours of price history; the state needs n={self.history_h}"
            )
        # a session may carry more history than the state's window: read its prices at an offset
        self._p0 = session.history_h - self.history_h  # index of psi_{t_a - n} in session.prices_usd_per_mwh
        self.session = session
        self._anx_rate, self._anx_scale = session.anxiety_rate_scale
        if self.hour_of_day:
            self._hour0 = session.arrival_hour_of_day
        if self.forecast_h:
            self._forecast = self._session_forecast(session)
        self._k = 0
        self._soc = float(session.soc_arrival)
        self._obs[: self.history_h + 1] = self._price_window(0)
        self._write_time_features()
        return self._obs.copy(), {"soc": self._soc, "session": session}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.session is None:
            raise RuntimeError("call reset() before step()")
        s, n, k = self.session, self.history_h, self._k
        if k >= s.duration_h:
            raise RuntimeError("episode is over (departure reached): call reset()")
        requested = self._validate_action(action)
        soc = self._soc

        # projection: action box, then what the battery can take (SoC stays in [0, 1])
        a = min(max(requested, self.a_min), self.a_max)
        a = min(max(a, -soc * self._inv_eta), (1.0 - soc) * self._inv_eta)

        price_usd_per_mwh = float(s.prices_usd_per_mwh[self._p0 + n + k])  # psi_t
        reward_price = -self.sigma_p * (price_usd_per_mwh * self.price_scale) * a
        soc_x = self._anxiety_soc(k)
        inside_anxious = s.arrival_h + k >= s.anxious_h
        reward_anxiety = -self.sigma_x * max(soc_x - soc, 0.0) if inside_anxious else 0.0

        soc_next = min(max(a * self.eta + soc, 0.0), 1.0)
        self._k = k = k + 1
        self._soc = soc_next
        terminated = k == s.duration_h
        reward_departure = -self.sigma_d * max(s.soc_departure - soc_next, 0.0) if terminated else 0.0
        reward = reward_price + reward_anxiety + reward_departure

        if not terminated:
            self._obs[: n + 1] = self._price_window(k)
        self._write_time_features()
        energy_kwh = a * self.capacity_kwh
        info = {
            "reward_price": reward_price,
            "reward_anxiety": reward_anxiety,
            "reward_departure": reward_departure,
            "soc": soc_next,
            "soc_before": soc,
            "action_requested": requested,
            "action_applied": a,
            "action_projected": a != requested,
            "price_usd_per_mwh": price_usd_per_mwh,
            "energy_kwh": energy_kwh,
            "cost_usd": price_usd_per_mwh * energy_kwh / 1000.0,
            "hour": s.arrival_h + k - 1,
        }
        return self._obs.copy(), reward, terminated, False, info
