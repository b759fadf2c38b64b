"""EVChargingEnv: one EV plug-in session as a Gymnasium environment (docs/model.md §2, §4).

An episode is one session, from arrival t_a to departure t_d, one step per hour. At hour t the
agent chooses a_t in [a_min, a_max] (fraction of capacity); the step is the MDP of
:mod:`fedcharge.mdp` (projection, price / anxiety / departure reward, SoC update), and the
observation follows its :class:`~fedcharge.mdp.ObservationLayout`: the normalised prices
psi_{t-n} .. psi_t (n = ``cfg.state_history_h``: ``prices.history_h`` by default, the paper;
shorter with ``observation.price_history_h``), hours until departure and until the anxious time,
SoC_t, SoC_x(t), SoC_d, then optionally sin / cos of the local hour of day
(``observation.hour_of_day``) and K forecast prices (``observation.price_forecast_h``, not in the
paper): ``price_forecast_source: profile`` the training-day mean price of that weekday/weekend
hour; ``model`` the conditional mean of the price model fitted on the training hours, given the
session's prices up to psi_t (the MPC reference's forecast).

The terminal observation (at t_d, where no action is taken) repeats the last price window (and,
with the model forecast, the last forecast), since the price of hour t_d is not part of the session.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import pandas as pd
from gymnasium import spaces

from fedcharge.config import Config
from fedcharge.mdp import ChargingMDP, ObservationLayout, anxiety_soc, cost_usd
from fedcharge.prices.data import Forecaster
from fedcharge.session import Session


def normalised_price_profile(profile_usd_per_mwh: Any, mean_usd_per_mwh: float, std_usd_per_mwh: float) -> np.ndarray:
    """The price profile ``[weekend, hour]`` (shape (2, 24), $/MWh) on the observation's scale:
    (profile - mean) / std, float64."""
    profile = np.asarray(profile_usd_per_mwh, dtype=np.float64)
    if profile.shape != (2, 24):
        raise ValueError(f"price_profile_usd_per_mwh must have shape (2, 24), got {profile.shape}")
    if not np.all(np.isfinite(profile)):
        raise ValueError("price_profile_usd_per_mwh holds NaN or inf")
    return (profile - float(mean_usd_per_mwh)) / float(std_usd_per_mwh)


def session_model_forecast(session: Session, price_model: Forecaster, horizon_h: int, mean_usd_per_mwh: float,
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
    forecast: np.ndarray = ((mean - mean_usd_per_mwh) / std_usd_per_mwh).astype(np.float32)
    return forecast


class SessionSource(Protocol):
    """Anything that draws sessions: ``sample(rng) -> Session``."""

    def sample(self, rng: np.random.Generator) -> Session: ...


class EVChargingEnv(gym.Env):
    """Gymnasium environment of one EV's charging session.

    Args:
        config: the fedcharge config (battery, reward, the state's price window
            ``cfg.state_history_h``); defaults if None.
        sampler: draws a session at each ``reset`` (e.g. :class:`fedcharge.users.SessionSampler`;
            :func:`fedcharge.env.make_env` and ``gymnasium.make`` build the config's).
        price_mean_usd_per_mwh, price_std_usd_per_mwh: observation scaling of prices;
            default: the training-set statistics of ``sampler.prices`` when it has them.
        render_mode: ``None`` only (the environment renders nothing; another mode is refused).
        price_profile_usd_per_mwh: (2, 24) $/MWh, weekday/weekend x hour, for the ``profile``
            forecast; default: the training-day profile of ``sampler.prices``.
        price_model: the training-hours price model (:meth:`PriceData.training_model`) for the ``model`` forecast;
            default: the one fitted on the training hours of ``sampler.prices``.

    Attributes: ``mdp`` (:class:`~fedcharge.mdp.ChargingMDP`, the step's arithmetic), ``layout``
    (:class:`~fedcharge.mdp.ObservationLayout`). ``reset(options={"session": Session})`` plays a
    given session instead of sampling one; the current session is ``env.unwrapped.session``.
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
        price_model: Forecaster | None = None,
    ) -> None:
        self.config = cfg = config if config is not None else Config()
        if sampler is None:
            raise ValueError("EVChargingEnv needs a session sampler: build the env with fedcharge.env.make_env(cfg) "
                             "or gymnasium.make('fedcharge/EVCharging-v0'), or pass sampler=")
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
        self.mdp = mdp = ChargingMDP.from_config(cfg)
        self.layout = layout = ObservationLayout.from_config(cfg)
        self.history_h = layout.history_h  # sessions may carry more history (read at an offset)

        K = layout.forecast_h
        self._profile_norm: np.ndarray | None = None
        self.price_model: Forecaster | None = None
        if K and cfg.observation.price_forecast_source == "model":
            if price_model is None:
                if prices is None:
                    raise ValueError("observation.price_forecast_source 'model' needs price_model or a sampler "
                                     "with prices")
                price_model = prices.training_model()
            self.price_model = price_model
        elif K:
            if price_profile_usd_per_mwh is None:
                if prices is None:
                    raise ValueError("observation.price_forecast_h needs price_profile_usd_per_mwh or a sampler "
                                     "with prices")
                price_profile_usd_per_mwh = prices.train_profile_usd_per_mwh()
            self._profile_norm = normalised_price_profile(
                price_profile_usd_per_mwh, self.price_mean_usd_per_mwh, self.price_std_usd_per_mwh
            )
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(layout.dim,), dtype=np.float32)
        self.action_space = spaces.Box(np.float32(mdp.a_min), np.float32(mdp.a_max), shape=(1,), dtype=np.float32)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: EVChargingEnv renders nothing (render_modes: "
                             f"{self.metadata['render_modes']}); leave render_mode out")
        self.render_mode = render_mode
        self.session: Session | None = None
        self._k = 0  # steps taken in this session: t = t_a + k
        self._soc = 0.0
        self._obs = np.zeros(layout.dim, dtype=np.float32)
        self._hour0 = 0
        self._p0 = 0
        self._anx_rate = self._anx_scale = 0.0
        self._forecast = np.zeros((0,), dtype=np.float32)

    # ------------------------------------------------------------------ helpers
    def _anxiety_soc(self, k: int) -> float:
        """SoC_x at t = t_a + k (paper eq. 3), 0 before the anxious time."""
        s = self.session
        assert s is not None
        if s.arrival_h + k < s.anxious_h:
            return 0.0
        return float(anxiety_soc(k, self._anx_rate, self._anx_scale))

    def _write_time_features(self) -> None:
        s, lay, k, obs = self.session, self.layout, self._k, self._obs
        assert s is not None
        t = s.arrival_h + k
        obs[lay.hours_left] = lay.hours_feature(s.departure_h - t)
        obs[lay.hours_to_anxious] = lay.hours_feature(max(s.anxious_h - t, 0))
        for i, value in lay.soc_columns(self.mdp, self._soc, s.soc_departure).items():
            obs[i] = value
        obs[lay.soc_anxiety] = self._anxiety_soc(k)
        obs[lay.soc_departure] = s.soc_departure
        if lay.hour_of_day:
            angle = (self._hour0 + k) % 24 * (2.0 * math.pi / 24.0)
            obs[lay.price_now + lay.HOUR_SIN] = math.sin(angle)
            obs[lay.price_now + lay.HOUR_COS] = math.cos(angle)
        if lay.forecast_h:
            if self.price_model is None:  # the profile of hours t+1 .. t+K
                obs[lay.forecast_start : lay.forecast_end] = self._forecast[k + 1 : k + 1 + lay.forecast_h]
            else:  # the forecast made at t (the terminal observation repeats the last one)
                obs[lay.forecast_start : lay.forecast_end] = self._forecast[min(k, s.duration_h - 1)]
        if lay.charge_rate:
            obs[lay.charge_rate_index] = self.mdp.a_max

    def _session_forecast(self, session: Session) -> np.ndarray:
        """The state's normalised price forecast for the session, float32.

        profile: shape (T + K + 1,), the profile of every hour t_a .. t_d + K;
        model: shape (T, K), row k the model's conditional mean of hours t+1 .. t+K given the
        session's prices up to psi_t (its whole history included), t = t_a + k.
        """
        K = self.layout.forecast_h
        if self.price_model is None:
            assert self._profile_norm is not None
            return session.forecast_profile(self._profile_norm, session.duration_h + K + 1).astype(np.float32)
        return session_model_forecast(session, self.price_model, K, self.price_mean_usd_per_mwh,
                                      self.price_std_usd_per_mwh)

    def _price_window(self, k: int) -> np.ndarray:
        """Normalised prices psi_{t-n} .. psi_t of step k, shape (n + 1,), float32."""
        s, n = self.session, self.history_h
        assert s is not None
        raw = s.prices_usd_per_mwh[self._p0 + k : self._p0 + k + n + 1]
        window: np.ndarray = ((raw - self.price_mean_usd_per_mwh) / self.price_std_usd_per_mwh).astype(np.float32)
        return window

    def _validate_action(self, action: Any) -> float:
        if action is None:
            raise ValueError("action is None: step() takes an array of shape (1,), the charge (> 0) or discharge "
                             "(< 0) this hour as a fraction of the battery's capacity")
        try:
            arr = np.asarray(action, dtype=np.float64) if not isinstance(action, np.ndarray) else action
        except (TypeError, ValueError):
            raise ValueError(f"action must be a number array of shape (1,), got {action!r}") from None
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
        if self.layout.hour_of_day:
            self._hour0 = session.arrival_hour_of_day
        if self.layout.forecast_h:
            self._forecast = self._session_forecast(session)
        self._k = 0
        self._soc = float(session.soc_arrival)
        self._obs[: self.history_h + 1] = self._price_window(0)
        self._write_time_features()
        return self._obs.copy(), {"soc": self._soc, "session": session}

    @property
    def soc(self) -> float:
        """The SoC the current step starts from (fraction of capacity)."""
        return self._soc

    def set_soc(self, soc: float) -> np.ndarray:
        """Replace the SoC of the current step with a measured one (real-time control: a charger's reading of the
        battery) and return the observation built from it; the step's hour, prices and anxiety curve stay the
        session's. The next :meth:`step` starts from ``soc``."""
        if self.session is None:
            raise RuntimeError("call reset() before set_soc()")
        if not (isinstance(soc, (int, float)) and 0.0 <= soc <= 1.0):
            raise ValueError(f"soc must be a fraction of capacity in [0, 1], got {soc!r}")
        self._soc = float(soc)
        self._write_time_features()
        return self._obs.copy()

    def reprice(self, session: Session) -> np.ndarray:
        """Go on with the current session on ``session``, the same session with its prices revised (real-time
        control: a price feed that adds hours and revises them): the current step's price window and forecast
        are built again from them; the SoC and the step reached stay. Returns the observation."""
        if self.session is None:
            raise RuntimeError("call reset() before reprice()")
        same = ("arrival_h", "departure_h", "anxious_h", "history_h", "soc_departure")
        if any(getattr(session, a) != getattr(self.session, a) for a in same):
            raise ValueError(f"reprice() takes the same session with other prices ({', '.join(same)} unchanged)")
        self.session = session
        if self.layout.forecast_h:
            self._forecast = self._session_forecast(self.session)
        if self._k < self.session.duration_h:
            self._obs[: self.history_h + 1] = self._price_window(self._k)
        self._write_time_features()
        return self._obs.copy()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.session is None:
            raise RuntimeError("call reset() before step()")
        s, n, k, mdp = self.session, self.history_h, self._k, self.mdp
        if k >= s.duration_h:
            raise RuntimeError("episode is over (departure reached): call reset()")
        requested = self._validate_action(action)
        soc = self._soc

        price_usd_per_mwh = float(s.prices_usd_per_mwh[self._p0 + n + k])  # psi_t
        terminated = k + 1 == s.duration_h
        a, soc_next, parts = mdp.step(requested, soc, price_usd_per_mwh, self._anxiety_soc(k), s.soc_departure,
                                      inside=s.arrival_h + k >= s.anxious_h, last=terminated)
        reward = parts.total
        self._k = k = k + 1
        self._soc = soc_next

        if not terminated:
            self._obs[: n + 1] = self._price_window(k)
        self._write_time_features()
        energy_kwh = mdp.energy_kwh(a)
        info = {
            **parts.named(),
            "soc": soc_next,
            "soc_before": soc,
            "action_requested": requested,
            "action_applied": a,
            "action_projected": a != requested,
            "price_usd_per_mwh": price_usd_per_mwh,
            "energy_kwh": energy_kwh,
            "cost_usd": cost_usd(price_usd_per_mwh, energy_kwh),
            "hour": s.arrival_h + k - 1,
        }
        return self._obs.copy(), reward, terminated, False, info
