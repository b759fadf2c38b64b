"""VecEVChargingEnv: many EVs stepped at once with numpy, same semantics as EVChargingEnv.

State is held as arrays of shape (num_envs,) and the observation buffer as
(num_envs, dim) float32 (the :class:`~fedcharge.mdp.ObservationLayout` of EVChargingEnv); the step
is the same :class:`~fedcharge.mdp.ChargingMDP` arithmetic on arrays, so one ``step`` costs a fixed
handful of vectorised numpy operations whatever the number of EVs. Sessions come from a :class:`SessionBank`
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
from fedcharge.env.ev_env import normalised_price_profile, session_model_forecast
from fedcharge.mdp import (
    ChargingMDP,
    ObservationLayout,
    anxiety_rate_scale,
    anxiety_soc,
    cost_usd,
)
from fedcharge.prices.data import Forecaster
from fedcharge.session import Session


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
        price_model: Forecaster | None = None,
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
        self.mdp = mdp = ChargingMDP.from_config(cfg)
        self.layout = layout = ObservationLayout.from_config(cfg)
        self.price_mean_usd_per_mwh = float(price_mean_usd_per_mwh)
        self.price_std_usd_per_mwh = float(price_std_usd_per_mwh)
        self.copy_obs = copy_obs

        K, dim = layout.forecast_h, layout.dim
        self.single_observation_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self.single_action_space = spaces.Box(np.float32(mdp.a_min), np.float32(mdp.a_max), shape=(1,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(num_envs, dim), dtype=np.float32)
        self.action_space = spaces.Box(np.float32(mdp.a_min), np.float32(mdp.a_max), shape=(num_envs, 1), dtype=np.float32)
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
        self._tail = np.zeros((layout.forecast_start - n, num_envs), dtype=np.float32)  # obs columns n .. before the forecast
        self._hour0 = np.zeros(num_envs, dtype=np.int64)
        self._bank_hour0 = self.bank.arrival_hour_of_day if layout.hour_of_day else None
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
        self._rate[rows], self._scale[rows] = anxiety_rate_scale(bk.soc_departure[sessions], bk.d2[sessions], T)
        obs, lay = self._obs, self.layout
        obs[rows, : n + 1] = self._norm_prices[sessions, : n + 1]
        obs[rows, lay.hours_left] = lay.hours_feature(T)
        obs[rows, lay.hours_to_anxious] = lay.hours_feature(self._tx[rows])
        obs[rows, lay.soc] = self._soc[rows]
        obs[rows, lay.soc_anxiety] = 0.0  # SoC_x(t_a) = d_1 * expm1(0) / expm1(-d_2) = 0, inside t_x or not
        obs[rows, lay.soc_departure] = self._socd[rows]
        if lay.hour_of_day:
            assert self._bank_hour0 is not None
            self._hour0[rows] = self._bank_hour0[sessions]
            angle = self._hour0[rows] % 24 * (2.0 * np.pi / 24.0)
            obs[rows, n + lay.HOUR_SIN] = np.sin(angle)
            obs[rows, n + lay.HOUR_COS] = np.cos(angle)
        if lay.forecast_h:
            obs[rows, lay.forecast_start : lay.forecast_end] = self._fc_flat[(sessions * self._fc_stride)[:, None]
                                                                             + self._fc_offsets]
        if lay.charge_rate:
            obs[rows, lay.charge_rate_index] = self.mdp.a_max

    def _anxiety_soc(self) -> np.ndarray:
        """SoC_x(t) of every EV at its current step (float64, (num_envs,)), before t_x included."""
        return anxiety_soc(self._k, self._rate, self._scale)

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
        n, soc, k, mdp, lay = self.history_h, self._soc, self._k, self.mdp, self.layout

        price = self._prices_flat.take(self._ptr)
        terminated = k + 1 == self._T
        a, soc_next, parts = mdp.step(a_req, soc, price, self._anxiety_soc(), self._socd, inside=k >= self._tx,
                                      last=terminated)
        reward = parts.total
        soc[:] = soc_next  # in place: soc_next is handed out in info, autoreset must not touch it
        k += 1
        self._ptr += 1
        done_rows = np.flatnonzero(terminated)

        # observation: shift the price window by one hour (one flat memmove), then the tail
        obs = self._obs
        kept_window = obs[done_rows, : n + 1]  # terminal obs repeats the last window (a copy)
        self._obs_flat[:-1] = self._obs_flat[1:]
        tail = self._tail  # row j: observation column n + j
        self._norm_flat.take(self._ptr, out=tail[0], mode="clip")
        tail[lay.HOURS_LEFT] = lay.hours_feature(self._T - k)
        tail[lay.HOURS_TO_ANXIOUS] = lay.hours_feature(np.maximum(self._tx - k, 0))
        tail[lay.SOC] = soc
        tail[lay.SOC_ANXIETY] = np.where(k < self._tx, 0.0, self._anxiety_soc())
        tail[lay.SOC_DEPARTURE] = self._socd
        if lay.hour_of_day:
            angle = (self._hour0 + k) % 24 * (2.0 * np.pi / 24.0)
            np.sin(angle, out=tail[lay.HOUR_SIN], casting="same_kind")
            np.cos(angle, out=tail[lay.HOUR_COS], casting="same_kind")
        obs[:, n : n + tail.shape[0]] = tail.T
        if lay.forecast_h:
            idx = (self.session_index * self._fc_stride + k * self._fc_step)[:, None] + self._fc_offsets
            obs[:, lay.forecast_start : lay.forecast_end] = self._fc_flat.take(idx)
        if lay.charge_rate:  # the one-step shift above moved it
            obs[:, lay.charge_rate_index] = mdp.a_max
        obs[done_rows, : n + 1] = kept_window

        energy_kwh = mdp.energy_kwh(a)
        info: dict[str, Any] = {
            **parts.named(),
            "soc": soc_next,
            "action_applied": a,
            "action_projected": a != a_req,
            "price_usd_per_mwh": price,
            "energy_kwh": energy_kwh,
            "cost_usd": cost_usd(price, energy_kwh),
            "session_index": self.session_index.copy(),
        }
        if done_rows.size:
            info["final_obs"] = obs[done_rows].copy()
            info["_final_obs"] = terminated.copy()
            self._start(done_rows, self._take_sessions(done_rows.size))
        out = obs.copy() if self.copy_obs else obs
        return out, reward, terminated, np.zeros(self.num_envs, dtype=bool), info
