"""fedcharge.mdp: the one model of the step, worked out by hand, and its float / numpy / jax forms agreeing."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fedcharge.mdp import (
    REWARD_PARTS,
    ChargingMDP,
    ObservationLayout,
    RewardParts,
    anxiety_rate_scale,
    anxiety_soc,
    clip,
    cost_usd,
)
from helpers import paper_config
from synthetic import paper_anxiety_soc

MDP = ChargingMDP.from_config(paper_config())  # a in [-0.2, 0.2], eta 0.98, sigma 8 / 15 / 35, 0.1 ¢/kWh per $/MWh


def test_from_config_takes_every_number_of_the_config():
    cfg = paper_config()
    cfg.battery.efficiency, cfg.reward.sigma_d, cfg.battery.capacity_kwh = 0.9, 50.0, 75.0
    m = ChargingMDP.from_config(cfg)
    assert (m.a_min, m.a_max, m.efficiency, m.capacity_kwh) == (-0.2, 0.2, 0.9, 75.0)
    assert (m.sigma_p, m.sigma_x, m.sigma_d, m.price_scale) == (8.0, 15.0, 50.0, 0.1)


def test_projection_box_then_battery_by_hand():
    assert MDP.project(0.5, 0.3) == 0.2  # box
    assert MDP.project(-0.5, 0.3) == -0.2
    assert MDP.project(0.2, 0.9) == pytest.approx(0.1 / 0.98)  # only 0.1 of room: SoC' = 1
    assert MDP.project(-0.2, 0.05) == pytest.approx(-0.05 / 0.98)  # only 0.05 to give: SoC' = 0
    assert MDP.project(0.07, 0.5) == 0.07  # inside everything: untouched
    assert MDP.next_soc(0.9, MDP.project(0.2, 0.9)) == pytest.approx(1.0)
    assert MDP.next_soc(0.5, 0.1) == pytest.approx(0.598)


def test_reward_parts_by_hand():
    # psi = 50 $/MWh = 5 ¢/kWh; charging 0.1: -8 * 5 * 0.1 = -4
    assert MDP.reward_price(50.0, 0.1) == pytest.approx(-4.0)
    assert MDP.price_coefficient(50.0) == pytest.approx(-40.0)
    # anxiety: SoC_x 0.6, SoC 0.5 -> -15 * 0.1; outside the anxious time 0; SoC above the target 0
    assert MDP.reward_anxiety(0.6, 0.5, inside=True) == pytest.approx(-1.5)
    assert MDP.reward_anxiety(0.6, 0.5, inside=False) == 0.0
    assert MDP.reward_anxiety(0.4, 0.5, inside=True) == 0.0
    # departure: 0.9 wanted, 0.8 reached -> -35 * 0.1
    assert MDP.reward_departure(0.9, 0.8) == pytest.approx(-3.5)
    assert MDP.reward_departure(0.9, 0.95) == 0.0
    assert RewardParts(-4.0, -1.5, -3.5, -0.5).total == pytest.approx(-9.5)
    assert MDP.energy_kwh(0.1) == pytest.approx(6.0)
    assert cost_usd(50.0, 6.0) == pytest.approx(0.3)


def test_the_whole_step_in_the_order_of_the_equations():
    # SoC 0.9, asking 0.2 at 50 $/MWh on the last step, SoC_x 0.95 inside, SoC_d 0.99:
    # projected to 0.1 / 0.98, SoC' = 1.0, price -8 * 5 * 0.1 / 0.98, anxiety -15 * 0.05, departure 0
    a, soc_next, parts = MDP.step(0.2, 0.9, 50.0, 0.95, 0.99, inside=True, last=True)
    assert a == pytest.approx(0.1 / 0.98) and soc_next == pytest.approx(1.0)
    assert parts == pytest.approx((-4.0 / 0.98, -0.75, 0.0, 0.0))
    assert parts.total == pytest.approx(-4.0 / 0.98 - 0.75)
    # not the last step: no departure part even if SoC_d is missed
    assert MDP.step(-0.2, 0.5, 50.0, 0.0, 0.99, inside=False, last=False).reward == (pytest.approx(8.0), 0.0, 0.0, 0.0)
    assert MDP.step(0.0, 0.5, 50.0, 0.0, 0.9, last=True).reward.departure == pytest.approx(-14.0)
    assert REWARD_PARTS == ("reward_price", "reward_anxiety", "reward_departure", "reward_degradation")
    assert parts.named() == {"reward_price": parts.price, "reward_anxiety": parts.anxiety, "reward_departure": 0.0,
                             "reward_degradation": parts.degradation}
    assert parts.degradation == 0.0  # no wear: the paper's reward
    # the arrays and jax arrays with a 0/1 mask (the post-decision critic's) give the same step
    vec = MDP.step(np.array([0.2, 0.0]), np.array([0.9, 0.5]), np.array([50.0, 50.0]), np.array([0.95, 0.0]),
                   np.array([0.99, 0.9]), inside=np.array([True, False]), last=np.array([True, True]))
    assert vec.reward.departure[1] == pytest.approx(-14.0) and vec.reward.anxiety[0] == pytest.approx(-0.75)
    with jax.enable_x64(True):
        j = lambda x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
        ten = MDP.step(j([0.2, 0.0]), j([0.9, 0.5]), j([50.0, 50.0]), j([0.95, 0.0]), j([0.99, 0.9]),
                       last=j([1.0, 1.0]))
        assert isinstance(ten.reward.total, jax.Array)
        np.testing.assert_array_equal(np.asarray(ten.reward.total), vec.reward.total)


def test_anxiety_curve_is_paper_eq3():
    T, d1, d2 = 8, 0.9, 9.0
    rate, scale = anxiety_rate_scale(d1, d2, T)
    k = np.arange(T + 1)
    assert np.allclose(anxiety_soc(k, rate, scale), paper_anxiety_soc(k, 0, T, d1, d2), atol=1e-15)
    assert anxiety_soc(0, rate, scale) == 0.0
    assert anxiety_soc(T, rate, scale) == pytest.approx(d1)
    # many sessions at once (arrays of rate, scale) equal one at a time
    rates, scales = anxiety_rate_scale(np.array([d1, 0.85]), np.array([d2, 6.0]), np.array([T, 5]))
    assert anxiety_soc(np.array([3, 2]), rates, scales)[1] == anxiety_soc(2, *anxiety_rate_scale(0.85, 6.0, 5))


def test_float_numpy_and_jax_forms_agree_on_a_grid():
    """One formula, three number types: the same values (float64 exactly; float32 to rounding)."""
    rng = np.random.default_rng(0)
    soc = rng.uniform(0, 1, 500)
    act = rng.uniform(-0.5, 0.5, 500)
    price = rng.uniform(-20, 300, 500)
    socx = rng.uniform(0, 1, 500)
    inside = rng.uniform(size=500) < 0.5
    a_vec = MDP.project(act, soc)
    parts_vec = (MDP.reward_price(price, a_vec), MDP.reward_anxiety(socx, soc, inside),
                 MDP.reward_departure(0.9, MDP.next_soc(soc, a_vec)))
    for i in range(500):
        a = MDP.project(float(act[i]), float(soc[i]))
        assert a == a_vec[i]
        assert MDP.reward_price(float(price[i]), a) == parts_vec[0][i]
        assert MDP.reward_anxiety(float(socx[i]), float(soc[i]), bool(inside[i])) == parts_vec[1][i]
        assert MDP.reward_departure(0.9, MDP.next_soc(float(soc[i]), a)) == parts_vec[2][i]
    with jax.enable_x64(True):  # float64, as the numpy arrays: equal to the last bit
        t = lambda x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
        same = np.testing.assert_array_equal
        a_t = MDP.project(t(act), t(soc))
        same(np.asarray(a_t), a_vec)
        same(np.asarray(MDP.reward_price(t(price), a_t)), parts_vec[0])
        same(np.asarray(MDP.reward_anxiety(t(socx), t(soc), t(inside))), MDP.reward_anxiety(socx, soc, inside))
        same(np.asarray(MDP.next_soc(t(soc), a_t)), MDP.next_soc(soc, a_vec))
        same(np.asarray(MDP.reward_degradation(a_t)), MDP.reward_degradation(a_vec))


def test_clip_keeps_the_number_type():
    assert isinstance(clip(0.5, 0.0, 0.2), float)
    assert isinstance(clip(np.array([0.5]), 0.0, 0.2), np.ndarray)
    assert isinstance(clip(jnp.asarray([0.5]), 0.0, 0.2), jax.Array)
    assert isinstance(clip(np.float32(0.5), 0.0, 0.2), np.float32)


def test_observation_layout_offsets_and_dimension():
    lay = ObservationLayout(history_h=23)
    assert (lay.price_now, lay.hours_left, lay.hours_to_anxious, lay.soc, lay.soc_anxiety, lay.soc_departure) == (
        23, 24, 25, 26, 27, 28)
    assert lay.dim == 29 and lay.forecast_start == 29
    assert ObservationLayout(history_h=5, hour_of_day=True, forecast_h=4).dim == 5 + 8 + 4
    assert ObservationLayout(history_h=5, forecast_h=4).forecast_start == 11
    assert lay.hours_feature(6) == 0.25
    cfg = paper_config()
    cfg.observation.hour_of_day = True
    assert ObservationLayout.from_config(cfg).dim == 31
    assert math.isclose(ObservationLayout.from_config(cfg).time_scale_h, 24.0)


PHYS = ChargingMDP(a_min=-0.2, a_max=0.2, efficiency=0.95, capacity_kwh=60.0, sigma_p=8.0, sigma_x=15.0,
                   sigma_d=35.0, price_scale=0.1, discharge_efficiency=0.9, degradation_usd_per_mwh=50.0)


def test_a_physical_round_trip_and_wear_by_hand():
    """Charging stores eta * a, discharging takes a / eta_d out of the battery, so a cycle loses energy;
    wear costs sigma_p * (w * price_scale) per unit of |a| either way; the paper's model has neither."""
    assert PHYS.physical and not MDP.physical
    assert PHYS.next_soc(0.5, 0.1) == pytest.approx(0.595)  # + 0.95 * 0.1
    assert PHYS.next_soc(0.5, -0.1) == pytest.approx(0.5 - 0.1 / 0.9)
    assert PHYS.next_soc(PHYS.next_soc(0.5, 0.1), -0.1) < 0.5  # a cycle loses energy ...
    assert MDP.next_soc(MDP.next_soc(0.5, 0.1), -0.1) == pytest.approx(0.5)  # ... the paper's is free
    # what the battery can give at SoC 0.05: 0.05 of SoC is 0.045 at the charger
    assert PHYS.battery_bounds(0.05) == pytest.approx((-0.045, 0.95 / 0.95))
    assert PHYS.project(-0.2, 0.05) == pytest.approx(-0.045) and PHYS.next_soc(0.05, -0.045) == pytest.approx(0.0)
    # wear: 50 $/MWh -> -8 * 5 = -40 per unit of |a|
    assert PHYS.wear_coefficient == pytest.approx(-40.0)
    assert PHYS.reward_degradation(0.1) == pytest.approx(-4.0) == PHYS.reward_degradation(-0.1)
    a, soc_next, parts = PHYS.step(-0.1, 0.5, 50.0, 0.0, 0.9, inside=False, last=False)
    assert parts == pytest.approx((4.0, 0.0, 0.0, -4.0)) and parts.total == pytest.approx(0.0)
    assert soc_next == pytest.approx(0.5 - 0.1 / 0.9)
    # the config builds it; the paper's config has neither (the part is -0.0: the total is unchanged)
    cfg = paper_config()
    cfg.battery.efficiency, cfg.battery.discharge_efficiency, cfg.reward.degradation_usd_per_mwh = 0.95, 0.9, 50.0
    assert ChargingMDP.from_config(cfg) == PHYS
    assert MDP.step(-0.1, 0.5, 50.0, 0.0, 0.9).reward.total == MDP.reward_price(50.0, -0.1)


def test_the_physical_step_agrees_in_float_numpy_and_jax():
    rng = np.random.default_rng(2)
    soc, act, price = rng.uniform(0, 1, 300), rng.uniform(-0.4, 0.4, 300), rng.uniform(-50, 300, 300)
    vec = PHYS.step(act, soc, price, np.zeros(300), np.full(300, 0.9), last=np.ones(300, dtype=bool))
    with jax.enable_x64(True):
        ten = PHYS.step(jnp.asarray(act), jnp.asarray(soc), jnp.asarray(price), jnp.zeros(300, jnp.float64),
                        jnp.full((300,), 0.9, jnp.float64), last=jnp.ones(300, jnp.float64))
        ten = jax.tree.map(np.asarray, ten)
    for i in range(300):
        one = PHYS.step(float(act[i]), float(soc[i]), float(price[i]), 0.0, 0.9, last=True)
        assert one.action == vec.action[i] and one.soc_next == vec.soc_next[i]
        assert tuple(one.reward) == tuple(float(p[i]) for p in vec.reward)
    np.testing.assert_array_equal(ten.soc_next, vec.soc_next)
    np.testing.assert_array_equal(ten.reward.total, vec.reward.total)
