"""VecEVChargingEnv: many EVs stepped at once with numpy, same semantics as EVChargingEnv.

State is held as arrays of shape (num_envs,) and the observation buffer as
(num_envs, n + 6) float32 (n: the state's price window ``cfg.state_history_h``; plus the optional
features of EVChargingEnv); one ``step`` costs a fixed handful of vectorised numpy
operations whatever the number of EVs. Sessions come from a :class:`SessionBank`
(padded arrays of many sessions); a finished EV is reset at once to the next
session of the bank (same-step autoreset: its terminal observation is in
``info["final_obs"]``, rows flagged by ``info["_final_obs"]``).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from fedcharge.config import Config
from fedcharge.env.ev_env import (
    OBS_HOUR_COS,
    OBS_HOUR_SIN,
    OBS_HOURS_LEFT,
    OBS_HOURS_TO_ANXIOUS,
    OBS_SOC,
    OBS_SOC_ANXIETY,
    OBS_SOC_DEPARTURE,
    OBS_TIME_SCALE_H,
    normalised_price_profile,
    session_model_forecast,
)
from fedcharge.env.session import Session


class SessionBank:
    """Many sessions as padded arrays (arrival-relative times).

    Attributes (M sessions, n history hours, L = n + max T):
        duration_h (M,) int64: T = t_d - t_a
        anxious_rel_h (M,) int64: t_x - t_a
        soc_arrival, soc_departure, d2 (M,) float64
        prices_usd_per_mwh (M, L) float64, zero-padded after n + T
    """

    def __init__(self, sessions: Sequence[Session], history_h: int) -> None:
        if len(sessions) == 0:
            raise ValueError("SessionBank needs at least one session")
        n = history_h
        self.history_h = n
        self.sessions = list(sessions)
        m = len(sessions)
        self.duration_h = np.array([s.duration_h for s in sessions], dtype=np.int64)
        self.anxious_rel_h = np.array([s.anxious_h - s.arrival_h for s in sessions], dtype=np.int64)
        self.soc_arrival = np.array([s.soc_arrival for s in sessions], dtype=np.float64)
        self.soc_departure = np.array([s.soc_departure for s in sessions], dtype=np.float64)
        self.d2 = np.array([s.d2 for s in sessions], dtype=np.float64)
        width = n + int(self.duration_h.max()) + 1
        self.prices_usd_per_mwh = np.zeros((m, width), dtype=np.float64)
        for i, s in enumerate(sessions):
            if s.history_h < n:
                raise ValueError(f"session {i} carries {s.history_h} h of price history, need {n}")
            p = s.prices_usd_per_mwh[s.history_h - n :]
            self.prices_usd_per_mwh[i, : p.size] = p

    def __len__(self) -> int:
        return len(self.sessions)

    @property
    def arrival_hour_of_day(self) -> np.ndarray:
        """(M,) int64 local hour of t_a (needs every session's start_time)."""
        if not hasattr(self, "_hod"):
            self._hod = np.array([s.arrival_hour_of_day for s in self.sessions], dtype=np.int64)
        return self._hod


class VecEVChargingEnv(VectorEnv):
    """``num_envs`` EVs, each in its own session, stepped together.

    Args:
        num_envs: number of EVs.
        bank: sessions to play (a SessionBank built with the state's window ``cfg.state_history_h``,
            or sessions carrying at least that much history, which are cut to it); EV i starts on session ``i % len(bank)`` at reset
            (or on ``options["sessions"]``) and, when done, takes the next unplayed
            session of the bank (cycling).
        config, price_mean_usd_per_mwh, price_std_usd_per_mwh: as in EVChargingEnv.
        price_profile_usd_per_mwh: (2, 24) $/MWh, for ``observation.price_forecast_source: profile``.
        price_model: a :class:`~fedcharge.prices.model.PriceModel`, for the ``model`` forecast (every
            bank session needs a ``start_time``); the features are computed once per bank session.
        copy_obs: return a copy of the observation buffer (default) or the buffer itself.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int,
        bank: SessionBank | Sequence[Session],
        config: Config | None = None,
        price_mean_usd_per_mwh: float = 0.0,
        price_std_usd_per_mwh: float = 1.0,
        copy_obs: bool = True,
        price_profile_usd_per_mwh: np.ndarray | None = None,
        price_model: Any = None,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if price_std_usd_per_mwh <= 0:
            raise ValueError(f"price_std_usd_per_mwh must be > 0, got {price_std_usd_per_mwh}")
        cfg = config if config is not None else Config()
        self.config = cfg
        n = self.history_h = cfg.state_history_h
        self.bank = bank if isinstance(bank, SessionBank) else SessionBank(bank, n)
        if self.bank.history_h != n:
            raise ValueError(f"bank has history_h={self.bank.history_h}, config needs {n}")
        self.num_envs = num_envs
        b, r = cfg.battery, cfg.reward
        self.a_min, self.a_max, self.eta = float(b.a_min), float(b.a_max), float(b.efficiency)
        self._inv_eta = 1.0 / self.eta
        self.capacity_kwh = float(b.capacity_kwh)
        self.sigma_p, self.sigma_x, self.sigma_d = float(r.sigma_p), float(r.sigma_x), float(r.sigma_d)
        self.price_scale = float(r.price_scale)
        self.price_mean_usd_per_mwh = float(price_mean_usd_per_mwh)
        self.price_std_usd_per_mwh = float(price_std_usd_per_mwh)
        self.copy_obs = copy_obs

        self.hour_of_day = bool(cfg.observation.hour_of_day)
        self.forecast_h = K = int(cfg.observation.price_forecast_h)
        self._forecast_at = n + (OBS_HOUR_COS + 1 if self.hour_of_day else OBS_HOUR_SIN)
        dim = self._forecast_at + K
        self.single_observation_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self.single_action_space = spaces.Box(
            np.float32(self.a_min), np.float32(self.a_max), shape=(1,), dtype=np.float32
        )
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(num_envs, dim), dtype=np.float32)
        self.action_space = spaces.Box(
            np.float32(self.a_min), np.float32(self.a_max), shape=(num_envs, 1), dtype=np.float32
        )
        # normalised prices of the whole bank, float32 as in the single env
        self._norm_prices = (
            (self.bank.prices_usd_per_mwh - self.price_mean_usd_per_mwh) / self.price_std_usd_per_mwh
        ).astype(np.float32)
        self._obs = np.zeros((num_envs, dim), dtype=np.float32)
        self._obs_flat = self._obs.reshape(-1)
        self._rows = np.arange(num_envs)
        self.session_index = np.zeros(num_envs, dtype=np.int64)
        self._next_session = 0
        self._width = self.bank.prices_usd_per_mwh.shape[1]
        self._prices_flat = self.bank.prices_usd_per_mwh.reshape(-1)
        self._norm_flat = self._norm_prices.reshape(-1)
        # per-EV state and copies of the current session's constants (gathered at reset only)
        self._k = np.zeros(num_envs, dtype=np.int64)
        self._ptr = np.zeros(num_envs, dtype=np.int64)  # flat index of psi_t in the bank
        self._soc = np.zeros(num_envs, dtype=np.float64)
        self._T = np.ones(num_envs, dtype=np.int64)
        self._tx = np.zeros(num_envs, dtype=np.int64)
        self._socd = np.zeros(num_envs, dtype=np.float64)
        self._rate = np.zeros(num_envs, dtype=np.float64)  # -d2 / T
        self._scale = np.zeros(num_envs, dtype=np.float64)  # d1 / expm1(-d2)
        # work buffers
        self._tail = np.zeros((self._forecast_at - n, num_envs), dtype=np.float32)  # obs columns n .. before the forecast
        self._hour0 = np.zeros(num_envs, dtype=np.int64)
        self._bank_hour0 = self.bank.arrival_hour_of_day if self.hour_of_day else None
        # the forecast features of every bank session, flat: EV on session i at step k reads
        # _fc_flat[i * _fc_stride + k * _fc_step + _fc_offsets]
        if K and cfg.observation.price_forecast_source == "model":
            # per session a (T_max + 1, K) table: row k the forecast made at t_a + k; rows from T - 1
            # on repeat the last one (the terminal observation repeats it, as in the single env)
            if price_model is None:
                raise ValueError("observation.price_forecast_source 'model' needs price_model")
            rows = int(self.bank.duration_h.max()) + 1
            table = np.empty((len(self.bank), rows, K), dtype=np.float32)
            for i, s in enumerate(self.bank.sessions):
                f = session_model_forecast(s, price_model, K, self.price_mean_usd_per_mwh, self.price_std_usd_per_mwh)
                table[i, : f.shape[0]] = f
                table[i, f.shape[0] :] = f[-1]
            self._fc_flat = table.reshape(-1)
            self._fc_stride, self._fc_step = rows * K, K
            self._fc_offsets = np.arange(K)
        elif K:  # per bank session, the normalised profile of hours t_a .. t_a + T_max + K (float32)
            if price_profile_usd_per_mwh is None:
                raise ValueError("observation.price_forecast_h needs price_profile_usd_per_mwh")
            prof = normalised_price_profile(
                price_profile_usd_per_mwh, self.price_mean_usd_per_mwh, self.price_std_usd_per_mwh
            )
            width = int(self.bank.duration_h.max()) + K + 1
            self._fc_flat = np.stack(
                [s.forecast_profile(prof, width).astype(np.float32) for s in self.bank.sessions]
            ).reshape(-1)
            self._fc_stride, self._fc_step = width, 1
            self._fc_offsets = np.arange(1, K + 1)  # the profile of hours t+1 .. t+K
        self._w = np.zeros(num_envs, dtype=np.float64)
        self._wi = np.zeros(num_envs, dtype=np.int64)

    # ------------------------------------------------------------------ internals
    def _start(self, rows: np.ndarray, sessions: np.ndarray) -> None:
        """Put EVs ``rows`` at the arrival of bank sessions ``sessions``."""
        bk, n = self.bank, self.history_h
        self.session_index[rows] = sessions
        self._k[rows] = 0
        self._ptr[rows] = sessions * self._width + n
        self._soc[rows] = bk.soc_arrival[sessions]
        T = bk.duration_h[sessions]
        self._T[rows] = T
        self._tx[rows] = bk.anxious_rel_h[sessions]
        self._socd[rows] = bk.soc_departure[sessions]
        d2 = bk.d2[sessions]
        self._rate[rows] = -d2 / T
        self._scale[rows] = bk.soc_departure[sessions] / np.expm1(-d2)
        obs = self._obs
        obs[rows, : n + 1] = self._norm_prices[sessions, : n + 1]
        obs[rows, n + OBS_HOURS_LEFT] = T / OBS_TIME_SCALE_H
        obs[rows, n + OBS_HOURS_TO_ANXIOUS] = self._tx[rows] / OBS_TIME_SCALE_H
        obs[rows, n + OBS_SOC] = self._soc[rows]
        obs[rows, n + OBS_SOC_ANXIETY] = 0.0  # SoC_x(t_a) = d_1 * expm1(0) / expm1(-d_2) = 0, inside t_x or not
        obs[rows, n + OBS_SOC_DEPARTURE] = self._socd[rows]
        if self.hour_of_day:
            self._hour0[rows] = self._bank_hour0[sessions]
            angle = self._hour0[rows] % 24 * (2.0 * np.pi / 24.0)
            obs[rows, n + OBS_HOUR_SIN] = np.sin(angle)
            obs[rows, n + OBS_HOUR_COS] = np.cos(angle)
        if self.forecast_h:
            obs[rows, self._forecast_at :] = self._fc_flat[(sessions * self._fc_stride)[:, None] + self._fc_offsets]

    def _anxiety_soc_into(self, out: np.ndarray) -> np.ndarray:
        """SoC_x(t) of every EV at its current step into ``out`` (float64), before t_x included."""
        np.multiply(self._rate, self._k, out=out)
        np.expm1(out, out=out)
        out *= self._scale
        return out

    def _take_sessions(self, count: int) -> np.ndarray:
        idx = (self._next_session + np.arange(count)) % len(self.bank)
        self._next_session = int((self._next_session + count) % len(self.bank))
        return idx

    # ------------------------------------------------------------------ gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start every EV on a session: ``options["session_index"]`` (bank indices, shape
        (num_envs,)) or the first ``num_envs`` sessions of the bank, cycling."""
        super().reset(seed=seed)
        opts = options or {}
        if "session_index" in opts:
            idx = np.asarray(opts["session_index"], dtype=np.int64)
            if idx.shape != (self.num_envs,):
                raise ValueError(f"session_index must have shape ({self.num_envs},), got {idx.shape}")
            if idx.min() < 0 or idx.max() >= len(self.bank):
                raise ValueError("session_index out of the bank's range")
            self._next_session = int((idx.max() + 1) % len(self.bank))
        else:
            self._next_session = 0
            idx = self._take_sessions(self.num_envs)
        self._start(self._rows, idx)
        return (self._obs.copy() if self.copy_obs else self._obs), {}

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every EV one hour. ``actions``: shape (num_envs, 1) or (num_envs,).

        Same equations, in the same floating-point order, as ``EVChargingEnv.step``.
        """
        a_req = np.asarray(actions, dtype=np.float64)
        if a_req.shape == (self.num_envs, 1):
            a_req = a_req[:, 0]
        if a_req.shape != (self.num_envs,):
            raise ValueError(f"actions must have shape ({self.num_envs}, 1), got {np.shape(actions)}")
        if not np.isfinite(np.add.reduce(a_req)) and not np.all(np.isfinite(a_req)):
            bad = int(np.flatnonzero(~np.isfinite(a_req))[0])
            raise ValueError(f"actions must be finite; EV {bad} got {a_req[bad]}")
        n, soc, k, w = self.history_h, self._soc, self._k, self._w

        # projection: action box, then what the battery can take
        a = np.clip(a_req, self.a_min, self.a_max)
        np.maximum(a, np.multiply(soc, -self._inv_eta, out=w), out=a)
        np.subtract(1.0, soc, out=w)
        w *= self._inv_eta
        np.minimum(a, w, out=a)

        price = self._prices_flat.take(self._ptr)
        reward_price = price * self.price_scale
        reward_price *= -self.sigma_p
        reward_price *= a
        inside = k >= self._tx
        gap = self._anxiety_soc_into(w)
        gap -= soc
        np.maximum(gap, 0.0, out=gap)
        gap *= -self.sigma_x
        reward_anxiety = np.where(inside, gap, 0.0)

        soc_next = a * self.eta
        soc_next += soc
        np.clip(soc_next, 0.0, 1.0, out=soc_next)
        soc[:] = soc_next  # in place: soc_next is handed out in info, autoreset must not touch it
        k += 1
        self._ptr += 1
        terminated = k == self._T
        done_rows = np.flatnonzero(terminated)
        reward_departure = np.zeros(self.num_envs)
        if done_rows.size:
            gap_d = np.maximum(self._socd[done_rows] - soc_next[done_rows], 0.0)
            reward_departure[done_rows] = -self.sigma_d * gap_d
        reward = reward_price + reward_anxiety
        reward += reward_departure

        # observation: shift the price window by one hour (one flat memmove), then the tail
        obs = self._obs
        kept_window = obs[done_rows, : n + 1]  # terminal obs repeats the last window (a copy)
        self._obs_flat[:-1] = self._obs_flat[1:]
        tail, wi = self._tail, self._wi
        self._norm_flat.take(self._ptr, out=tail[0], mode="clip")
        np.subtract(self._T, k, out=wi)
        np.divide(wi, OBS_TIME_SCALE_H, out=tail[OBS_HOURS_LEFT])
        np.subtract(self._tx, k, out=wi)
        np.maximum(wi, 0, out=wi)
        np.divide(wi, OBS_TIME_SCALE_H, out=tail[OBS_HOURS_TO_ANXIOUS])
        tail[OBS_SOC] = soc
        socx = self._anxiety_soc_into(w)
        socx[k < self._tx] = 0.0
        tail[OBS_SOC_ANXIETY] = socx
        tail[OBS_SOC_DEPARTURE] = self._socd
        if self.hour_of_day:
            angle = (self._hour0 + k) % 24 * (2.0 * np.pi / 24.0)
            np.sin(angle, out=tail[OBS_HOUR_SIN], casting="same_kind")
            np.cos(angle, out=tail[OBS_HOUR_COS], casting="same_kind")
        obs[:, n : n + tail.shape[0]] = tail.T
        if self.forecast_h:
            idx = (self.session_index * self._fc_stride + k * self._fc_step)[:, None] + self._fc_offsets
            obs[:, self._forecast_at :] = self._fc_flat.take(idx)
        obs[done_rows, : n + 1] = kept_window

        energy_kwh = a * self.capacity_kwh
        info: dict[str, Any] = {
            "reward_price": reward_price,
            "reward_anxiety": reward_anxiety,
            "reward_departure": reward_departure,
            "soc": soc_next,
            "action_applied": a,
            "action_projected": a != a_req,
            "price_usd_per_mwh": price,
            "energy_kwh": energy_kwh,
            "cost_usd": price * energy_kwh / 1000.0,
            "session_index": self.session_index.copy(),
        }
        if done_rows.size:
            info["final_obs"] = obs[done_rows].copy()
            info["_final_obs"] = terminated.copy()
            self._start(done_rows, self._take_sessions(done_rows.size))
        out = obs.copy() if self.copy_obs else obs
        return out, reward, terminated, np.zeros(self.num_envs, dtype=bool), info
