"""The one validated configuration of fedcharge (docs/model.md).

Every number of the model is a field here, and the fields' defaults are fedcharge's default set-up:
``Config()`` is exactly what ``fedcharge train`` runs without ``--config`` (the paper's model with a
learning set-up that trains in minutes). A YAML file is an overlay: it holds only what it changes
(``configs/paper.yaml`` is the paper's set-up)::

    cfg = load_config("configs/paper.yaml")
    cfg.sac.critic                # 'q' (the default set-up: 'post_decision')
    cfg.reward.sigma_p            # 8.0

Unknown keys and out-of-range values raise :class:`ConfigError`, whose message
names the field, the offending value and the allowed range. Numbers are strict: a boolean or a
string is not a number (``batch_size: true`` is refused, not read as 1), an integer field refuses
a float, and every float must be finite (no NaN or infinity anywhere). A YAML file must be a
non-empty mapping without duplicate keys.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import re
import zoneinfo
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator


class ConfigError(ValueError):
    """A configuration value is missing, unknown or out of range."""


#: a number field refuses booleans and strings (``true`` is not 1, ``"5"`` is not 5); an integer
#: field refuses floats; ``allow_inf_nan=False`` on every model keeps the floats finite
Int = Annotated[int, Field(strict=True)]
Float = Annotated[float, Field(strict=True)]
Bool = Annotated[bool, Field(strict=True)]
#: a layer width
Width = Annotated[int, Field(strict=True, ge=1)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False, allow_inf_nan=False)


# --------------------------------------------------------------------------- battery
class BatteryConfig(_Model):
    """EV battery and charger (docs/model.md §2). SoC and actions are fractions of capacity."""

    capacity_kwh: Float = Field(60.0, gt=0, description="battery capacity, kWh (reporting only)")
    a_min: Float = Field(-0.2, lt=0, ge=-1, description="largest discharge per hour, fraction of capacity (< 0)")
    a_max: Float = Field(0.2, gt=0, le=1, description="largest charge per hour, fraction of capacity (> 0)")
    efficiency: Float = Field(0.98, gt=0, le=1, description="eta in SoC' = SoC + eta * a, in (0, 1]")
    discharge_efficiency: Float | None = Field(
        None, gt=0, le=1, description="eta_d: a physical round trip, charging SoC' = SoC + eta * a, discharging "
        "SoC' = SoC + a / eta_d, so a charge-discharge cycle loses energy; None: the paper's SoC' = SoC + eta * a "
        "both ways (a cycle is free)")
    driving_consumption_per_h: Float = Field(
        0.05, ge=0, le=1, description="SoC consumed per hour of driving (fraction of capacity)"
    )


# --------------------------------------------------------------------------- users
class PlaceTimes(_Model):
    """Normal arrival/departure time distributions at one place, hours of the day.

    A departure mean below the arrival mean (home: arrive 18.8, leave 9.1) means
    the next day.
    """

    arrival_mean_h: Float = Field(ge=0, lt=48)
    arrival_std_h: Float = Field(ge=0, le=12)
    departure_mean_h: Float = Field(ge=0, lt=48)
    departure_std_h: Float = Field(ge=0, le=12)


def _range_validator(lo_bound: float, hi_bound: float) -> Callable[[tuple[float, float]], tuple[float, float]]:
    def check(v: tuple[float, float]) -> tuple[float, float]:
        lo, hi = v
        if not (lo_bound <= lo <= hi <= hi_bound):
            raise ValueError(
                f"range {list(v)} must satisfy {lo_bound} <= low <= high <= {hi_bound}"
            )
        return v

    return check


def _increasing_validator(label: str) -> Callable[[tuple[float, float]], tuple[float, float]]:
    """A ``[low, high]`` pair's check: ``low < high`` (the message names the pair as ``label``)."""
    def check(v: tuple[float, float]) -> tuple[float, float]:
        if not v[0] < v[1]:
            raise ValueError(f"{label} {list(v)} must satisfy low < high")
        return v

    return check


class UserTypeConfig(_Model):
    """One EV user type (docs/model.md §3 table)."""

    name: str = Field(min_length=1)
    home: PlaceTimes
    office: PlaceTimes
    public: PlaceTimes
    soc_departure: tuple[Float, Float] = Field(description="SoC_d = d_1 ~ U[low, high], in [0, 1]")
    anxious_duration_h: tuple[Float, Float] = Field(description="anxious duration ~ U[low, high], hours")

    _soc = field_validator("soc_departure")(_range_validator(0.0, 1.0))
    _anx = field_validator("anxious_duration_h")(_range_validator(0.0, 48.0))

    def place(self, name: str) -> PlaceTimes:
        place: PlaceTimes = getattr(self, name)
        return place


def _pt(am: float, asd: float, dm: float, dsd: float) -> PlaceTimes:
    return PlaceTimes(arrival_mean_h=am, arrival_std_h=asd, departure_mean_h=dm, departure_std_h=dsd)


def default_user_types() -> list[UserTypeConfig]:
    """The three user types of docs/model.md §3 (home / office / public)."""
    return [
        UserTypeConfig(
            name="standard",
            home=_pt(18.8, 1.6, 9.1, 1.3),
            office=_pt(9.8, 1.9, 18.4, 1.1),
            public=_pt(11.6, 1.6, 15.6, 1.7),
            soc_departure=(0.85, 0.95),
            anxious_duration_h=(1.0, 4.0),
        ),
        UserTypeConfig(
            name="early",
            home=_pt(16.8, 1.6, 7.2, 1.2),
            office=_pt(9.0, 1.9, 15.4, 1.1),
            public=_pt(11.6, 1.6, 15.6, 1.7),
            soc_departure=(0.85, 0.90),
            anxious_duration_h=(1.0, 2.0),
        ),
        UserTypeConfig(
            name="overtime",
            home=_pt(22.5, 1.6, 10.8, 1.2),
            office=_pt(11.6, 1.5, 21.4, 1.8),
            public=_pt(11.6, 1.6, 15.6, 1.7),
            soc_departure=(0.90, 0.95),
            anxious_duration_h=(2.0, 4.0),
        ),
    ]


class UsersConfig(_Model):
    """User types and the session distribution shared by all of them (docs/model.md §3)."""

    types: list[UserTypeConfig] = Field(default_factory=default_user_types, min_length=1)
    d2_mean: Float = 9.0
    d2_std: Float = Field(1.0, ge=0)
    d2_bounds: tuple[Float, Float] = (6.0, 12.0)
    initial_soc: tuple[Float, Float] = (0.0, 0.95)
    min_session_h: Int = Field(2, ge=1, le=47)

    _init = field_validator("initial_soc")(_range_validator(0.0, 1.0))

    @field_validator("d2_bounds")
    @classmethod
    def _d2(cls, v: tuple[float, float]) -> tuple[float, float]:
        lo, hi = v
        if lo > hi:
            raise ValueError(f"d2_bounds {list(v)} reversed: need low <= high")
        if lo <= 0:
            raise ValueError(f"d2_bounds {list(v)} must be > 0 (the anxiety curve needs d_2 != 0)")
        return v

    @model_validator(mode="after")
    def _d2_mean_inside(self) -> "UsersConfig":
        lo, hi = self.d2_bounds
        if not lo <= self.d2_mean <= hi:
            raise ValueError(f"users.d2_mean={self.d2_mean} outside users.d2_bounds {list(self.d2_bounds)}: d_2 is "
                             "clipped to the bounds, so most sessions would sit on one bound")
        return self

    @model_validator(mode="after")
    def _unique_names(self) -> "UsersConfig":
        names = [t.name for t in self.types]
        if len(set(names)) != len(names):
            raise ValueError(f"user type names must be unique, got {names}")
        return self

    def type_named(self, name: str) -> UserTypeConfig:
        for t in self.types:
            if t.name == name:
                return t
        raise ConfigError(f"unknown user type {name!r}; known: {[t.name for t in self.types]}")


# --------------------------------------------------------------------------- reward
class RewardConfig(_Model):
    """Reward sensitivities (docs/model.md §4). Price in the reward is in ¢/kWh = $/MWh * price_scale."""

    sigma_p: Float = Field(8.0, ge=0, description="price sensitivity")
    sigma_x: Float = Field(15.0, ge=0, description="anxiety sensitivity")
    sigma_d: Float = Field(35.0, ge=0, description="departure-target sensitivity")
    price_scale: Float = Field(0.1, gt=0, description="$/MWh -> reward price units (0.1: ¢/kWh)")
    degradation_usd_per_mwh: Float = Field(
        0.0, ge=0, description="battery wear per MWh the charger moves either way, $/MWh: the reward part "
        "-sigma_p * (cost * price_scale) * |a_t|, priced like energy; 0: the paper's reward (no wear)")


# --------------------------------------------------------------------------- prices
class DayAheadConfig(_Model):
    """Day-ahead inputs known before each operating day (docs/model.md §1; ``fedcharge.prices.day_ahead``).

    Each set path adds one input. With any, the forecast of the MPC reference and of the state's
    ``observation.price_forecast_source: model`` is the price model conditioned on them, and
    synthetic training days carry inputs drawn from the training days.
    """

    demand_forecast_path: Path | None = Field(
        None, description="EIA-930 CSV with CAISO's day-ahead demand forecast ('forecast demand (MW)', "
        "UTC hour ending)")
    price_proxy_path: Path | None = Field(
        None, description="an hourly day-ahead price series (StorageVET layout, Pacific standard time): a labelled "
        "proxy for the day-ahead price, not the price series itself")

    @model_validator(mode="after")
    def _one_input(self) -> "DayAheadConfig":
        if self.demand_forecast_path is None and self.price_proxy_path is None:
            raise ValueError("prices.day_ahead needs demand_forecast_path or price_proxy_path (or leave it out)")
        return self


class PricesConfig(_Model):
    """Where prices come from and how they are split (docs/model.md §1).

    ``source: model`` (offline default) generates hourly prices from the fitted
    price model (parameters shipped with the package, or ``model_params``);
    ``source: caiso`` reads a CAISO Load Settlement Price Report workbook or an
    OASIS LMP CSV at ``path``.
    """

    source: Literal["model", "caiso"] = "model"
    path: Path | None = None
    region: str = "DLAP_PGAE-APND"
    model_params: Path | None = Field(None, description="JSON of fitted price-model parameters")
    model_start: str = Field("2017-01-01", description="first day generated by the price model")
    model_days: Int = Field(170, ge=2, le=3660, description="days generated by the price model")
    model_seed: Int = Field(2017, ge=0, description="seed of the price model's generated days")
    history_h: Int = Field(23, ge=0, le=167, description="n: past hours of prices in the state")
    train_last_day_of_month: Int = Field(20, ge=1, le=30, description="days 1..this of each month train")
    fill_gaps_max_h: Int = Field(
        0, ge=0, le=24, description="interpolate gaps of at most this many hours (reported); 0: a gap is an error"
    )
    timezone: str = Field(
        "America/Los_Angeles",
        description="IANA zone of the market (local days, hours, DST); a price CSV whose times carry no "
        "UTC offset is refused, not read in a guessed zone",
    )
    train_synthetic_days: Int = Field(
        1000,
        ge=0,
        le=20_000,
        description="0 (the paper): training sessions on the series' training days. N > 0 (default 1,000): training "
        "sessions on N days generated by the price model fitted on the training hours only (seed "
        "model_seed + 1); evaluation stays on the real evaluation days",
    )

    plausible_usd_per_mwh: tuple[Float, Float] = Field(
        (-10_000.0, 20_000.0), description="[low, high] $/MWh: a price outside is refused with its hour and "
        "file (a unit mix-up or a corrupt cell). Wider than any market's limits (CAISO's bid cap is $1,000/MWh, "
        "FERC Order 831 allows verified bids to $2,000/MWh, ERCOT's offer cap is $5,000/MWh)")

    day_ahead: DayAheadConfig | None = Field(
        None, description="day-ahead inputs (real prices only: source caiso); None: none (the paper)")

    _plausible = field_validator("plausible_usd_per_mwh")(_increasing_validator("range"))

    @field_validator("timezone")
    @classmethod
    def _zone(cls, v: str) -> str:
        try:
            zoneinfo.ZoneInfo(v)
        except (zoneinfo.ZoneInfoNotFoundError, ValueError):
            raise ValueError(f"unknown time zone {v!r} (an IANA name such as America/Los_Angeles)") from None
        return v

    @field_validator("model_start")
    @classmethod
    def _date(cls, v: str) -> str:
        try:
            _dt.date.fromisoformat(v)
        except ValueError:
            raise ValueError(f"model_start {v!r} is not a date YYYY-MM-DD") from None
        return v

    @field_validator("region")
    @classmethod
    def _region(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("region must not be empty")
        return v

    @model_validator(mode="after")
    def _path_needed(self) -> "PricesConfig":
        if self.source == "caiso" and self.path is None:
            raise ValueError("prices.source is 'caiso' but prices.path is not set")
        if self.day_ahead is not None and self.source != "caiso":
            raise ValueError("prices.day_ahead needs prices.source: caiso (the inputs are real days; the price "
                             "model's generated days have none)")
        if self.source == "model" and self.path is not None:
            raise ValueError(f"prices.path {str(self.path)!r} is set but prices.source is 'model': the file would "
                             "be ignored (set source: caiso to read it, or drop path)")
        return self


# --------------------------------------------------------------------------- observation
class ObservationConfig(_Model):
    """The state's features beyond SoC, time and the current price (docs/model.md §4). The paper's state is
    n + 6 (``price_history_h: None``, no forecast, no hour of day; configs/paper.yaml); the default is a
    shorter price window with a 12-hour causal forecast and the hour of day."""

    price_history_h: Int | None = Field(
        0,
        ge=0,
        description="past hours of prices in the state, psi_{t-m} .. psi_t (at most prices.history_h); "
        "None: prices.history_h, the paper's n. Sessions still carry prices.history_h hours of "
        "history (the MPC forecaster reads them); only the state's window is shorter. Default 0: psi_t alone "
        "(the forecast carries what is ahead)",
    )

    hour_of_day: Bool = Field(
        True,
        description="append sin/cos of the local hour of day (from the session's start_time): state + 2",
    )
    price_forecast_h: Int = Field(
        12,
        ge=0,
        le=48,
        description="append a causal forecast of the next K hours' prices (see price_forecast_source), "
        "normalised like the prices: state + K; 0 = off (the paper); default 12",
    )
    price_forecast_source: Literal["profile", "model"] = Field(
        "model",
        description="profile: the training-day mean price by weekday/weekend and hour; model: the "
        "conditional mean of the price model fitted on the training hours, given the prices seen so "
        "far (the MPC reference's forecast; default)",
    )
    charge_rate: Bool = Field(
        False,
        description="append battery.a_max, the SoC one hour of full-power charging adds (an EV's own in a "
        "fleet with varied batteries, fleet.capacity_kwh / charger_kw): state + 1",
    )
    full_power_hours: Bool = Field(
        False,
        description="append the hours of charging at a_max still needed to reach SoC_d, max(SoC_d - SoC_t, 0) / "
        "(efficiency * a_max), / 24 like the other hours: against the hours until departure, the session's "
        "slack in the EV's own terms whatever its battery and charger: state + 1",
    )


# --------------------------------------------------------------------------- SAC
class SACConfig(_Model):
    """Soft Actor-Critic hyper-parameters (docs/model.md §5)."""

    actor_hidden: list[Width] = Field(default_factory=lambda: [128, 128, 128, 128], min_length=1,
                                      description="actor hidden layer widths (each >= 1)")
    critic_hidden: list[Width] = Field(default_factory=lambda: [128, 128, 128], min_length=1,
                                       description="critic hidden layer widths (each >= 1)")
    lr_actor: Float = Field(1e-3, gt=0, lt=1)
    lr_critic: Float = Field(1e-3, gt=0, lt=1, description="critics' Adam step size (the paper: 1e-2)")
    lr_alpha: Float = Field(1e-2, gt=0, lt=1)
    batch_size: Int = Field(256, ge=1, description="transitions per gradient step (<= buffer_size; the paper: 128)")
    buffer_size: Int = Field(100_000, ge=1, description="replay buffer capacity (>= batch_size and learning_starts)")
    gamma: Float = Field(0.99, ge=0, le=1)
    tau: Float = Field(0.01, gt=0, le=1, description="Polyak factor zeta of the target critics (the paper: 0.005)")
    initial_alpha: Float = Field(1.0, gt=0)
    target_entropy: Float | None = Field(
        -3.0, description="the temperature's entropy target on the normalised-action scale; None: -dim(A) = -1 (the "
        "paper); the default -3 makes the behaviour policy more deterministic")
    learning_starts: Int = Field(2000, ge=0,
                                 description="transitions in the buffer before updates start (the paper: 128)")
    updates_per_step: Float = Field(0.5, gt=0,
                                    description="gradient steps per environment step collected (the paper: 1)")
    log_std_bounds: tuple[Float, Float] = Field(
        (-20.0, 2.0), description="[low, high] clamp of the actor's log sigma; low < high"
    )
    reward_scale: Float = Field(
        1.0, gt=0, description="learner-side: rewards are multiplied by this in the SAC update (1: paper)"
    )
    obs_transform: Literal["none", "symlog", "clip"] = Field(
        "symlog",
        description="learner-side observation squashing before the networks: none (paper), "
        "symlog (sign(x) log(1 + |x|), tames price z-scores of ~20 at price spikes; default), clip (to +-obs_clip)",
    )
    obs_clip: Float = Field(5.0, gt=0, description="bound used by obs_transform=clip")
    critic_loss: Literal["mse", "huber"] = Field(
        "huber",
        description="critic regression loss: mse (paper) or huber (quadratic within huber_delta of the "
        "target, linear beyond: a $900/MWh price spike moves the critics like a large error, not a squared one)",
    )
    huber_delta: Float = Field(5.0, gt=0, description="the Huber loss's quadratic-to-linear point (reward units)")
    critic: Literal["q", "post_decision"] = Field(
        "post_decision",
        description="q (paper): networks Q_k(s, a); post_decision: Q_k(s, a) = r(s, a) + W_k(post-decision "
        "state), the step's reward and SoC' computed exactly from the observation and the battery "
        "(fedcharge.learner.post_decision), the networks learning only what follows",
    )
    device: str = Field("cpu", description="JAX device: cpu, cuda or cuda:N (cuda needs jax[cuda12])")
    num_threads: Int | None = Field(
        1, ge=1, description="XLA CPU compute threads per training process (None: one per core); 1 is fastest "
        "with one agent per core"
    )
    compile_cache: str = Field(
        "user", min_length=1,
        description="JAX's persistent compilation cache: user (~/.cache/fedcharge/jax), run (DIR/jax-cache), "
        "off, or a folder; a process that finds the update compiled there does not compile it again",
    )

    @field_validator("device")
    @classmethod
    def _device(cls, v: str) -> str:
        if not re.fullmatch(r"cpu|cuda(:\d+)?", v):
            raise ValueError(f"unknown device {v!r}: use cpu, cuda or cuda:N")
        return v

    _log_std = field_validator("log_std_bounds")(_increasing_validator("log_std_bounds"))

    @model_validator(mode="after")
    def _buffer_fits(self) -> "SACConfig":
        if self.buffer_size < self.batch_size:
            raise ValueError(
                f"sac.buffer_size={self.buffer_size} < sac.batch_size={self.batch_size}: the buffer never "
                "holds one batch, so not one gradient update would run"
            )
        if self.buffer_size < self.learning_starts:
            raise ValueError(
                f"sac.buffer_size={self.buffer_size} < sac.learning_starts={self.learning_starts}: the buffer "
                "never holds enough transitions to start, so not one gradient update would run"
            )
        return self


class HybridConfig(_Model):
    """The ``hybrid`` controller: the MPC with a learned value of the SoC after the step (docs/model.md §9).

    Each round, besides SAC's episodes, every agent replays ``sessions_per_round`` of its own training sessions
    with the hybrid (the MPC's LP plus the federation's current correction) to sample what a unit of SoC after each
    step was worth, and fits the correction network to its samples; the network is averaged with the actor and
    critics. ``fedcharge evaluate --controllers hybrid``, ``simulate-week`` and ``serve`` then run it.
    """

    enabled: bool = Field(True, description="train the hybrid's SoC-value correction beside the policy (default on; "
                          "off: the policy alone, 1.2-2.3x faster to train)")
    sessions_per_round: Int = Field(
        15, ge=1, description="training sessions per agent per round replayed for samples (each ~0.1 s of LPs)")
    soc_step: Float = Field(0.05, gt=0, le=0.5,
                            description="the SoC move (fraction of capacity, each side) whose value is sampled")
    hidden: list[Width] = Field(default_factory=lambda: [64, 64], min_length=1,
                                description="the correction network's hidden layer widths")
    soc_segments: Int = Field(0, ge=0, le=16, description="0: w read at the MPC's SoC after the step, one slope "
                              "(two LPs a step); N: w over the SoCs the step can reach, N concave segments (one LP "
                              "a step; 4: shares level with 0 on the real CAISO days, half the LPs)")
    learning_rate: Float = Field(1e-3, gt=0, lt=1, description="AdamW step size of the correction network")
    weight_decay: Float = Field(1e-4, ge=0, lt=1, description="AdamW weight decay")
    batch_size: Int = Field(256, ge=1, description="samples per gradient step")
    buffer_size: Int = Field(50_000, ge=1, description="samples an agent keeps (the oldest go first)")
    updates_per_round: Int = Field(100, ge=0, description="gradient steps per agent per round")
    huber_delta: Float = Field(5.0, gt=0,
                               description="the Huber loss's quadratic-to-linear point (reward per unit of SoC)")

    @model_validator(mode="after")
    def _buffer_fits(self) -> "HybridConfig":
        if self.buffer_size < self.batch_size:
            raise ValueError(f"hybrid.buffer_size={self.buffer_size} < hybrid.batch_size={self.batch_size}: the "
                             "buffer never holds one batch, so the correction would never be fitted")
        return self


# --------------------------------------------------------------------------- federation
#: a round metric a client sends only where ``federation.share_metrics`` names it (each tells a trip
#: attribute); the schema of the names is :mod:`fedcharge.metrics` (its ``OPT_IN_METRICS``)
SharedMetric = Literal["reward_anxiety", "reward_departure", "steps", "train-time", "state-time", "num-examples"]
#: the opt-in parts of the reward: the reward and its price part are always sent, so sharing all
#: but one of them would reveal that one as the difference
OPT_IN_REWARD_PARTS = ("reward_anxiety", "reward_departure")


class DPConfig(_Model):
    """Differential privacy of the global model, with Flower's own mechanisms (docs/model.md §6):
    each client clips its update (its weights minus the global ones it started from) to
    ``clipping_norm`` (Flower's ``fixedclipping_mod``), the server adds Gaussian noise of std
    ``noise_multiplier * clipping_norm / sampled clients`` to their mean
    (``DifferentialPrivacyClientSideFixedClipping``), and Flower's RDP accountant adds up (epsilon, delta)
    over the rounds (client-level, add-or-remove-one neighbours; credit for the sampling only under
    ``federation.sampling: poisson``, where the mean is over the expected cohort)."""

    enabled: Bool = False
    noise_multiplier: Float = Field(1.0, gt=0,
                                    description="sigma: noise std in units of clipping_norm / sampled clients")
    clipping_norm: Float = Field(1.0, gt=0, description="L2 bound of a client's update (all actor and critic weights)")
    delta: Float = Field(1e-5, gt=0, lt=1, description="the delta epsilon is reported at (below 1 / fleet size)")
    max_epsilon: Float | None = Field(
        None, gt=0, description="stop the run before a round would spend more than this epsilon (None: no limit)")


class SecAggConfig(_Model):
    """Secure aggregation with Flower's SecAgg+ (docs/model.md §6): each sampled client masks its
    weights so that the server can unmask only the sum of a round's clients, never one client's.
    Each weight is clipped to +-``clipping_range`` and quantised to ``quantization_range`` levels
    (the mean's error is at most 2 * clipping_range / quantization_range a weight)."""

    enabled: Bool = False
    num_shares: Float = Field(
        1.0, gt=0, description="clients each client's secret is split among: a share of the round's clients (<= 1; "
        "1: all, a round's cost grows with the square of its clients) or a count (an odd whole number >= 3: a "
        "neighbourhood of that size, all where a round has no more clients; the cost grows linearly)")
    reconstruction_threshold: Float = Field(
        0.67, gt=0, le=1, description="share of those shares needed to unmask a client that dropped out")
    clipping_range: Float = Field(8.0, gt=0, description="weights must lie within +-this (a client refuses others)")
    quantization_range: Int = Field(2**22, ge=2**8, le=2**28, description="integer levels a weight is quantised to")

    @model_validator(mode="after")
    def _shares(self) -> SecAggConfig:
        n = self.num_shares
        if n > 1 and (n != int(n) or n < 3 or int(n) % 2 == 0):
            raise ValueError(f"num_shares = {n:g}: a share of the round's clients (at most 1) or an odd whole number "
                             "of clients (at least 3; SecAgg+ splits a secret among the client and its neighbours on "
                             "either side)")
        return self

    def flower_num_shares(self, clients: int) -> int | float:
        """``num_shares`` as Flower's SecAggPlusWorkflow reads it for a round of ``clients``: a float is a
        proportion of them, an int a count (a count not below ``clients``: all of them, 1.0)."""
        if self.num_shares <= 1:
            return float(self.num_shares)
        return int(self.num_shares) if int(self.num_shares) < clients else 1.0


class FederationConfig(_Model):
    """Horizontal FRL on Flower (docs/model.md §6, paper Algorithm 1)."""

    mode: Literal["federated", "local", "centralized"] = "federated"
    agents: list[str] = Field(
        default_factory=lambda: ["standard", "early", "overtime"],
        min_length=1,
        description="user type of each agent (one agent per entry)",
    )
    num_rounds: Int = Field(80, ge=1, description="Flower rounds (the paper: 250)")
    episodes_per_round: Int = Field(40, ge=1, description="sessions each agent trains on per round (the paper: 1)")
    weighting: Literal["equal", "samples"] = "equal"
    eval_every: Int = Field(10, ge=0, description="evaluate the global model every K rounds (0: never)")
    fraction_train: Float = Field(
        1.0, gt=0, le=1, description="share of the connected nodes Flower's FedAvg samples to train each round "
        "(at least min_train_nodes); 1: every node (the paper)")
    sampling: Literal["fixed", "poisson"] = Field(
        "fixed", description="how a round's nodes are drawn: fixed: Flower's FedAvg, int(nodes * fraction_train) "
        "of the connected nodes without replacement (the DP accountant takes no credit for it); poisson: each "
        "connected node on its own with probability fraction_train, a cohort of random size (the accountant "
        "credits the sampling; under DP the mean is taken over the expected cohort: docs/model.md §6)")
    initial_model: Path | None = Field(
        None, description="the global model round 1 starts from: a run directory (the global model of its last "
        "completed round) or a checkpoint .npz (checkpoints/global_round_XXXX.npz); a relative path is "
        "taken from the current directory. Its networks must have this run's shapes (the same state "
        "features and widths). None: fresh networks (seeded by federation.seed)")
    dp: DPConfig = Field(default_factory=DPConfig)
    secagg: SecAggConfig = Field(default_factory=SecAggConfig)
    # Flower's FedAvg tolerance of missing nodes (docs/deployment.md "A node that fails or disappears")
    min_available_nodes: Int | None = Field(
        None, ge=1, description="nodes that must be connected before a round starts (None: all agents)")
    min_train_nodes: Int | None = Field(
        None, ge=1, description="nodes asked to train in a round, at least (None: all agents; 1 where "
        "fraction_train < 1)")
    round_timeout_s: Float = Field(
        3600.0, gt=0, description="seconds a round waits for replies; a node silent that long fails the round")
    eval_sessions: Int = Field(20, ge=1, description="sessions per agent in the in-training evaluation")
    seed: Int = Field(0, ge=0, description="seed of the agents' networks and sessions")
    client_num_cpus: Float = Field(0.6, gt=0, description="CPUs Ray reserves for each client running (simulation)")
    client_num_gpus: Float = Field(0.0, ge=0, description="GPUs Ray reserves for each client running (simulation; "
                                   "0: the learner on the CPU)")
    ray_address: str | None = Field(
        None, min_length=1, description="the Ray cluster the simulation runs its clients on ('auto' or HOST:PORT of "
        "its head; `ray start --head` prints it). None: the RAY_ADDRESS environment variable where it is set, "
        "else a private Ray instance on this machine, stopped when the run ends")
    # privacy of the round metrics (docs/model.md §6)
    share_metrics: list[SharedMetric] = Field(
        default_factory=list,
        description="round metrics a client also sends beyond the default ones (reward, reward_price, "
        "critic_loss, actor_loss, alpha + agent-index, round, weight), each revealing a trip attribute: "
        "steps and num-examples: the plugged-in hours; reward_departure: the SoC missing at departure; "
        "reward_anxiety: the SoC short near departure (share it with reward_departure or not at all: "
        "reward - reward_price - one part is the other); train-time / state-time: grow with the session "
        "length. [] (default): none of them leaves the node",
    )

    @field_validator("share_metrics")
    @classmethod
    def _share(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError(f"duplicate entries in {v}")
        hidden = [p for p in OPT_IN_REWARD_PARTS if p not in v]
        if len(hidden) == 1:  # the reward and its price part are sent: the part left out is the difference
            shown = next(p for p in OPT_IN_REWARD_PARTS if p != hidden[0])
            raise ValueError(
                f"{shown} without {hidden[0]}: reward - reward_price - {shown} = {hidden[0]}, so the "
                f"server would learn it anyway; share both or neither"
            )
        return v

    @model_validator(mode="after")
    def _weighting_shared(self) -> "FederationConfig":
        if self.weighting == "samples" and "num-examples" not in self.share_metrics:
            raise ValueError(
                "weighting 'samples' averages by 'num-examples', which stays on the node: add "
                "'num-examples' to federation.share_metrics (it reveals each user's plugged-in hours) "
                "or use weighting 'equal'"
            )
        return self

    @model_validator(mode="after")
    def _min_nodes(self) -> "FederationConfig":
        if (self.min_available_nodes is not None and self.min_train_nodes is not None
                and self.min_train_nodes > self.min_available_nodes):
            raise ValueError(f"min_train_nodes = {self.min_train_nodes} > min_available_nodes = "
                             f"{self.min_available_nodes}")
        return self


# --------------------------------------------------------------------------- evaluation
class EvaluationConfig(_Model):
    """Evaluation sessions and reference controllers (docs/model.md §8)."""

    sessions_per_type: Int = Field(200, ge=1)
    sessions_per_client: Int = Field(
        20, ge=1, description="sessions per EV of a fleet with personal variation (each EV on its own habits "
        "and battery; the per-type figures pool the EVs of the type)")
    seed: Int = Field(12345, ge=0, description="seed of the evaluation sessions")
    threshold_low_quantile: Float = Field(0.3, ge=0, le=1)
    threshold_high_quantile: Float = Field(0.7, ge=0, le=1)
    mpc_persistence_weight: Float = Field(
        0.0,
        ge=0,
        le=1,
        description="MPC forecast = (1 - w) * price-model conditional mean + w * the same hour's price a "
        "day earlier (two days where a day earlier is still unknown); 0: the price model alone",
    )
    smpc_scenarios: Int = Field(
        20, ge=1, le=500, description="price scenarios per hour of the scenario MPC reference (controller smpc)"
    )
    week_seed: Int = Field(7, ge=0, description="seed of the simulated week's itineraries")

    @model_validator(mode="after")
    def _quantiles(self) -> "EvaluationConfig":
        if self.threshold_low_quantile > self.threshold_high_quantile:
            raise ValueError(
                f"threshold_low_quantile {self.threshold_low_quantile} > "
                f"threshold_high_quantile {self.threshold_high_quantile}"
            )
        return self


# --------------------------------------------------------------------------- fleet
class FleetConfig(_Model):
    """A fleet of EVs, one federated client each (docs/model.md §3, "A fleet"): EV i has the user type
    ``federation.agents[i % len(agents)]`` and its own habits and battery, drawn from the distributions
    below (seeded by ``seed`` and i). The defaults are the paper's: one EV per ``federation.agents``
    entry, every EV exactly its user type with the ``battery`` section's battery."""

    size: Int | None = Field(None, ge=1, le=100_000,
                             description="EVs in the fleet, N (None: one per federation.agents entry)")
    seed: Int = Field(0, ge=0, description="seed of the EVs' personal variation (EV i draws from [seed, i])")
    arrival_shift_std_h: Float = Field(
        0.0, ge=0, le=6, description="std of an EV's shift of its user type's arrival means (every place), h")
    departure_shift_std_h: Float = Field(
        0.0, ge=0, le=6, description="std of an EV's shift of its user type's departure means (every place), h")
    soc_departure_shift_std: Float = Field(
        0.0, ge=0, le=0.2, description="std of an EV's shift of its SoC_d range (both ends, kept in [0, 1])")
    capacity_kwh: tuple[Float, Float] | None = Field(
        None, description="an EV's battery capacity ~ U[low, high], kWh (None: battery.capacity_kwh)")
    charger_kw: tuple[Float, Float] | None = Field(
        None, description="an EV's charger power ~ U[low, high], kW: a_max = kW / capacity per hour, a_min = "
        "a_max * battery.a_min / battery.a_max (None: battery.a_max * capacity)")

    @field_validator("capacity_kwh", "charger_kw")
    @classmethod
    def _positive_range(cls, v: tuple[float, float] | None) -> tuple[float, float] | None:
        if v is not None and not 0 < v[0] <= v[1]:
            raise ValueError(f"range {list(v)} must satisfy 0 < low <= high")
        return v

    @property
    def varies(self) -> bool:
        """Whether the EVs differ from their user types (any personal variation configured)."""
        return bool(self.arrival_shift_std_h or self.departure_shift_std_h or self.soc_departure_shift_std
                    or self.capacity_kwh is not None or self.charger_kw is not None)


# --------------------------------------------------------------------------- pretraining
class PretrainConfig(_Model):
    """A policy learned first on simulated EVs, then fine-tuned by the run's own federation (docs/model.md §6):
    ``evs`` EVs drawn from the fleet's distributions (its user types and ``fleet.*`` variation) with another
    seed, so no EV of the fleet contributes; each is a client trained every round, without DP. The run's
    round 1 starts from the pretraining's last global model (kept in RUN_DIR/pretrain)."""

    rounds: Int = Field(0, ge=0, description="rounds of pretraining (0: none, the run starts from fresh networks)")
    evs: Int = Field(10, ge=1, le=1000, description="simulated EVs, each a client trained every round")
    fleet_seed: Int = Field(1_000_003, ge=0, description="their variation is drawn from [fleet_seed, i] (must differ "
                            "from fleet.seed: the fleet's own EVs)")
    episodes_per_round: Int | None = Field(None, ge=1, description="sessions each simulated EV trains on per round "
                                           "(None: federation.episodes_per_round)")


# --------------------------------------------------------------------------- root
class Config(_Model):
    """The whole fedcharge configuration."""

    battery: BatteryConfig = Field(default_factory=BatteryConfig)
    users: UsersConfig = Field(default_factory=UsersConfig)
    reward: RewardConfig = Field(default_factory=RewardConfig)
    prices: PricesConfig = Field(default_factory=PricesConfig)
    observation: ObservationConfig = Field(default_factory=ObservationConfig)
    sac: SACConfig = Field(default_factory=SACConfig)
    hybrid: HybridConfig = Field(default_factory=HybridConfig)
    federation: FederationConfig = Field(default_factory=FederationConfig)
    evaluation: EvaluationConfig = Field(default_factory=EvaluationConfig)
    fleet: FleetConfig = Field(default_factory=FleetConfig)
    pretrain: PretrainConfig = Field(default_factory=PretrainConfig)

    @property
    def fleet_size(self) -> int:
        """N: the EVs of the fleet (``fleet.size``, default one per ``federation.agents`` entry)."""
        return int(self.fleet.size if self.fleet.size is not None else len(self.federation.agents))

    @property
    def num_nodes(self) -> int:
        """Federation nodes: one per EV of the fleet, or one for ``centralized`` (the pooled agent)."""
        return 1 if self.federation.mode == "centralized" else self.fleet_size

    @property
    def min_train_nodes(self) -> int:
        """Nodes Flower's FedAvg asks to train in a round at least: ``federation.min_train_nodes``, by
        default all nodes where ``fraction_train`` is 1, else 1 (never more than the nodes)."""
        fed, n = self.federation, self.num_nodes
        return min(fed.min_train_nodes or (n if fed.fraction_train == 1.0 else 1), n)

    @property
    def min_available_nodes(self) -> int:
        """Nodes that must be connected before a round starts: ``federation.min_available_nodes``, by
        default all nodes (never more than the nodes)."""
        return min(self.federation.min_available_nodes or self.num_nodes, self.num_nodes)

    @property
    def clients_per_round(self) -> int:
        """Nodes FedAvg samples each round with every node connected: max(int(nodes * fraction_train),
        :attr:`min_train_nodes`)."""
        return min(max(int(self.num_nodes * self.federation.fraction_train), self.min_train_nodes), self.num_nodes)

    @model_validator(mode="after")
    def _fleet_fits(self) -> "Config":
        n, fed = self.fleet_size, self.federation
        for name in ("min_available_nodes", "min_train_nodes"):
            v = getattr(fed, name)
            if v is not None and v > n:
                raise ValueError(f"federation.{name} = {v} > the {n} agents (fleet.size, default one per "
                                 "federation.agents entry)")
        needs = {"dp": ("averages no client updates", "Flower's accountant requires equal client weights"),
                 "secagg": ("sums no client models",
                            "a client's weight would be sent in the clear and cost quantisation precision")}
        for name, (no_sum, why_equal) in needs.items():
            if getattr(fed, name).enabled and fed.mode != "federated":
                raise ValueError(f"federation.{name} needs mode 'federated' (a '{fed.mode}' run {no_sum})")
            if getattr(fed, name).enabled and fed.weighting != "equal":
                raise ValueError(f"federation.{name} needs weighting 'equal' ({why_equal})")
        if fed.dp.enabled and fed.dp.delta >= 1.0 / n:
            raise ValueError(f"federation.dp.delta = {fed.dp.delta:g} >= 1 / {n} EVs: with delta that large "
                             "one user's data may leak outright; take delta below 1 / fleet size")
        if fed.sampling == "poisson":
            if fed.min_train_nodes is not None:
                raise ValueError("federation.min_train_nodes with sampling 'poisson': a Poisson round's size is "
                                 "random (each EV with probability fraction_train); leave min_train_nodes out")
            expected = self.num_nodes * fed.fraction_train
            if fed.dp.enabled and abs(expected - round(expected)) > 1e-9:
                raise ValueError(f"federation.fraction_train = {fed.fraction_train:g} of {self.num_nodes} nodes "
                                 f"expects {expected:g} EVs a round: under DP with sampling 'poisson' the noise and "
                                 "the accountant are sized for a whole expected cohort; take fraction_train = k / "
                                 "fleet size")
        if fed.secagg.enabled and self.clients_per_round < 3:
            raise ValueError(f"federation.secagg needs at least 3 clients a round (this run samples "
                             f"{self.clients_per_round}): the sum of two tells each of them the other's model")
        if self.pretrain.rounds > 0:
            if fed.initial_model is not None:
                raise ValueError("pretrain.rounds > 0 and federation.initial_model are both set: the run would start "
                                 "from two models (set one)")
            if self.pretrain.fleet_seed == self.fleet.seed:
                raise ValueError(f"pretrain.fleet_seed = {self.pretrain.fleet_seed} is fleet.seed: the simulated EVs "
                                 "would be the fleet's own; take another seed")
            if fed.mode != "federated":
                raise ValueError(f"pretrain needs mode 'federated' (a '{fed.mode}' run has no global model to start)")
        if fed.mode == "centralized" and self.fleet.varies:
            raise ValueError("federation.mode 'centralized' pools the sessions of the user types; a fleet's "
                             "personal variation (fleet.*_std, capacity_kwh, charger_kw) needs 'federated' or 'local'")
        if self.fleet.charger_kw is not None:
            lo_cap = self.fleet.capacity_kwh[0] if self.fleet.capacity_kwh else self.battery.capacity_kwh
            if self.fleet.charger_kw[1] / lo_cap > 1.0:
                raise ValueError(f"fleet.charger_kw up to {self.fleet.charger_kw[1]} kW on a {lo_cap} kWh battery "
                                 "charges more than the whole battery in an hour (a_max > 1)")
        if self.hybrid.enabled and self.fleet.varies:
            raise ValueError("hybrid.enabled with a fleet whose EVs differ (fleet.*_std, capacity_kwh, charger_kw): "
                             "the hybrid is not played EV by EV there; set hybrid.enabled: false")
        return self

    @model_validator(mode="after")
    def _agents_known(self) -> "Config":
        known = [t.name for t in self.users.types]
        for a in self.federation.agents:
            if a not in known:
                raise ValueError(f"federation.agents: unknown user type {a!r}; known: {known}")
        return self

    @model_validator(mode="after")
    def _state_window_fits(self) -> "Config":
        m = self.observation.price_history_h
        if m is not None and m > self.prices.history_h:
            raise ValueError(
                f"observation.price_history_h={m} must be <= prices.history_h={self.prices.history_h} "
                "(the state's price window is cut from the history a session carries)"
            )
        return self

    @property
    def state_history_h(self) -> int:
        """m: past hours of prices in the state (``observation.price_history_h``, default the paper's n)."""
        m = self.observation.price_history_h
        return int(self.prices.history_h if m is None else m)

    def to_yaml(self) -> str:
        text: str = yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)
        return text


class _StrictLoader(yaml.SafeLoader):  # type: ignore[misc]  # PyYAML has no stubs here: SafeLoader is Any
    """``yaml.SafeLoader`` that refuses a duplicate key (safe_load keeps the last one silently) and
    reads ``1e-3`` as a float (YAML 1.2; PyYAML's 1.1 rules make it the string ``"1e-3"``)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                first = seen.get(key)
            except TypeError:  # an unhashable key: the base class reports it
                continue
            if first is not None:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r} (first on line {first})", key_node.start_mark)
            seen[key] = key_node.start_mark.line + 1
        mapping: dict[Any, Any] = super().construct_mapping(node, deep=deep)
        return mapping


_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _key_lines(text: str) -> dict[tuple[str | int, ...], int]:
    """The line (1-based) of every key and list item of a YAML text, by its path (``("sac", "batch_size")``,
    ``("users", "types", 0)``); ``{}`` where the text does not compose."""
    try:
        root = yaml.compose(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError:
        return {}
    out: dict[tuple[str | int, ...], int] = {}

    def walk(node: yaml.Node, path: tuple[str | int, ...]) -> None:
        if isinstance(node, yaml.MappingNode):
            for key, value in node.value:
                here = (*path, str(key.value))
                out[here] = key.start_mark.line + 1
                walk(value, here)
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                out[(*path, i)] = item.start_mark.line + 1
                walk(item, (*path, i))

    if root is not None:
        walk(root, ())
    return out


def _format_errors(err: ValidationError, source: str, key_lines: dict[tuple[str | int, ...], int] | None = None
                   ) -> str:
    lines = [f"invalid configuration ({source}):"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        path = tuple(e["loc"])
        while path and path not in (key_lines or {}):  # the deepest key the file itself names
            path = path[:-1]
        where = f"line {key_lines[path]}: " if key_lines and path else ""
        val = e.get("input")
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        ctx = e.get("ctx") or {}
        bound = ", ".join(f"{k} {v}" for k, v in ctx.items() if k in ("gt", "ge", "lt", "le"))
        allowed = f" (allowed: {bound})" if bound else ""
        if isinstance(val, dict) and e["type"] == "value_error":  # a rule across the section's fields
            lines.append(f"  {where}{loc}: {msg}")
            continue
        shown = repr(val) if not isinstance(val, dict) else "{...}"
        lines.append(f"  {where}{loc} = {shown}: {msg}{allowed}")
    return "\n".join(lines)


def config_from_dict(data: dict[str, Any] | None, source: str = "<dict>",
                     key_lines: dict[tuple[str | int, ...], int] | None = None) -> Config:
    """Validate a (possibly partial) nested dict, an overlay onto the default set-up, into a :class:`Config`.
    ``key_lines``: where each key sits in the file it came from (an error then names its line)."""
    try:
        return Config.model_validate(data or {})
    except ValidationError as err:
        raise ConfigError(_format_errors(err, source, key_lines)) from None


def load_config(path: str | os.PathLike[str] | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Load a YAML config overlay onto fedcharge's default set-up (``None``: the default itself,
    ``Config()``), apply nested ``overrides``, validate.

    A file holds only what it changes: each section it names is merged key by key into the
    default's (a list, such as ``users.types``, is replaced whole). Relative paths inside the file
    (``prices.path``, ``prices.model_params``, the ``prices.day_ahead`` paths) are resolved against
    the YAML file's folder.
    """
    if path is None:
        return config_from_dict(overrides or {}, "--rounds/--mode" if overrides else "the default set-up")
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file not found: {p}")
    try:
        text = p.read_text()
        loaded = yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML: {exc}") from None
    if loaded is None:
        raise ConfigError(f"{p}: the file is empty (no configuration in it); leave out --config for "
                          "fedcharge's default set-up")
    if not isinstance(loaded, dict):
        raise ConfigError(f"{p}: top level must be a mapping, got {type(loaded).__name__}")
    data: dict[str, Any] = loaded
    prices = data.get("prices")
    if isinstance(prices, dict):
        day_ahead = prices.get("day_ahead")
        sections = [(prices, ("path", "model_params"))]
        if isinstance(day_ahead, dict):
            sections.append((day_ahead, ("demand_forecast_path", "price_proxy_path")))
        for section, keys in sections:
            for key in keys:
                v = section.get(key)
                if isinstance(v, str) and v and not Path(v).is_absolute():
                    section[key] = str((p.parent / v).resolve())
    if overrides:
        data = _deep_merge(data, overrides)
    return config_from_dict(data, str(p), _key_lines(text))


def pretrain_config(cfg: Config) -> Config:
    """The run that pretrains ``cfg``'s policy (``cfg.pretrain``): the same model, state and learner, a fleet of
    ``pretrain.evs`` EVs drawn with ``pretrain.fleet_seed`` from the fleet's distributions, every EV trained every
    round, without DP or SecAgg+ (their settings at the defaults), no evaluation during training: a private config
    and its non-private twin pretrain the same run."""
    p, data = cfg.pretrain, cfg.model_dump()
    fed = data["federation"]
    fed.update(num_rounds=p.rounds, fraction_train=1.0, sampling="fixed", min_available_nodes=None,
               min_train_nodes=None, initial_model=None, eval_every=0,
               episodes_per_round=p.episodes_per_round or cfg.federation.episodes_per_round,
               dp=DPConfig().model_dump(), secagg=SecAggConfig().model_dump())
    data["fleet"].update(size=p.evs, seed=p.fleet_seed)
    data["pretrain"] = PretrainConfig().model_dump()
    return Config.model_validate(data)


def flat_settings(cfg: Config) -> dict[str, Any]:
    """Every setting of ``cfg`` by its dotted key (``sac.batch_size``), JSON-valued; a list (``users.types``,
    ``sac.actor_hidden``) is one setting."""
    out: dict[str, Any] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict) and value:
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        else:
            out[prefix] = value

    walk("", cfg.model_dump(mode="json"))
    return out


def config_digest(cfg: Config) -> str:
    """SHA-256 of every setting of ``cfg`` (its canonical JSON): two configs with the same settings, however
    their files are written, have the same digest."""
    return settings_digest(cfg.model_dump(mode="json"))


def settings_digest(settings: dict[str, Any]) -> str:
    """SHA-256 of a config's settings as JSON data (``Config.model_dump(mode="json")``, or run.json's record of
    them): the digest :func:`config_digest` gives the config they were dumped from."""
    text = json.dumps(settings, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def changed_settings(cfg: Config, base: Config) -> dict[str, tuple[Any, Any]]:
    """``{dotted key: (base's value, cfg's value)}`` of every setting where ``cfg`` differs from ``base``."""
    mine, theirs = flat_settings(cfg), flat_settings(base)
    return {k: (theirs.get(k), v) for k, v in mine.items() if theirs.get(k, object()) != v} | {
        k: (v, None) for k, v in theirs.items() if k not in mine}


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out
