"""The validated config: the model defaults (docs/model.md), the paper YAML, and clear errors on bad values."""

from __future__ import annotations

from pathlib import Path

import pytest

from fedcharge.config import Config, ConfigError, config_from_dict, load_config

REPO = Path(__file__).resolve().parents[1]


def test_defaults_are_the_model():
    c = Config()
    assert (c.battery.a_min, c.battery.a_max, c.battery.efficiency) == (-0.2, 0.2, 0.98)
    assert (c.reward.sigma_p, c.reward.sigma_x, c.reward.sigma_d, c.reward.price_scale) == (8, 15, 35, 0.1)
    assert c.prices.history_h == 23 and c.prices.region == "DLAP_PGAE-APND"
    assert [t.name for t in c.users.types] == ["standard", "early", "overtime"]
    early = c.users.type_named("early")
    assert early.home.arrival_mean_h == 16.8 and early.office.departure_std_h == 1.1
    assert early.soc_departure == (0.85, 0.90) and early.anxious_duration_h == (1.0, 2.0)
    assert c.users.d2_bounds == (6.0, 12.0) and c.users.initial_soc == (0.0, 0.95)
    s = c.sac
    assert (s.lr_actor, s.lr_critic, s.lr_alpha, s.batch_size, s.buffer_size, s.gamma, s.tau) == (
        1e-3, 1e-2, 1e-2, 128, 100_000, 0.99, 0.005,
    )
    assert s.actor_hidden == [128] * 4 and s.critic_hidden == [128] * 3
    assert c.federation.num_rounds == 250 and c.federation.agents == ["standard", "early", "overtime"]


def test_paper_yaml_equals_defaults():
    assert load_config(REPO / "configs" / "paper.yaml") == Config()


def test_quality_yaml_keeps_the_paper_model():
    """configs/quality.yaml validates and changes how agents learn and are scored, not the MDP."""
    q, paper = load_config(REPO / "configs" / "quality.yaml"), Config()
    assert (q.battery, q.users, q.reward) == (paper.battery, paper.users, paper.reward)
    assert q.evaluation.sessions_per_type == 1000 and paper.evaluation.sessions_per_type == 200
    assert q.evaluation.seed == paper.evaluation.seed


def test_yaml_roundtrip(tmp_path):
    c = config_from_dict({"reward": {"sigma_p": 4.0}, "federation": {"num_rounds": 7}})
    p = tmp_path / "c.yaml"
    p.write_text(c.to_yaml())
    assert load_config(p) == c


@pytest.mark.parametrize(
    "data, field, value, allowed",
    [
        ({"battery": {"a_min": 0.0}}, "battery.a_min", "0.0", "lt 0"),
        ({"battery": {"a_min": 0.1}}, "battery.a_min", "0.1", "lt 0"),
        ({"battery": {"a_max": 0.0}}, "battery.a_max", "0.0", "gt 0"),
        ({"battery": {"a_max": -0.1}}, "battery.a_max", "-0.1", "gt 0"),
        ({"battery": {"efficiency": 0.0}}, "battery.efficiency", "0.0", "gt 0"),
        ({"battery": {"efficiency": 1.2}}, "battery.efficiency", "1.2", "le 1"),
        ({"reward": {"sigma_p": -1}}, "reward.sigma_p", "-1", "ge 0"),
        ({"reward": {"sigma_d": -0.5}}, "reward.sigma_d", "-0.5", "ge 0"),
        ({"users": {"d2_std": -1}}, "users.d2_std", "-1", "ge 0"),
        ({"sac": {"gamma": 1.5}}, "sac.gamma", "1.5", "le 1"),
        ({"prices": {"train_synthetic_days": -5}}, "prices.train_synthetic_days", "-5", "ge 0"),
    ],
)
def test_out_of_range_names_field_value_range(data, field, value, allowed):
    with pytest.raises(ConfigError) as exc:
        config_from_dict(data)
    msg = str(exc.value)
    assert field in msg and value in msg and allowed in msg, msg


@pytest.mark.parametrize(
    "data, fragment",
    [
        ({"users": {"initial_soc": [0.0, 1.2]}}, "users.initial_soc"),
        ({"users": {"initial_soc": [-0.1, 0.5]}}, "users.initial_soc"),
        ({"users": {"d2_bounds": [12, 6]}}, "reversed"),
        ({"battery": {"capacity": 60}}, "battery.capacity = 60: unknown key"),
        ({"batery": {}}, "batery"),
        ({"federation": {"agents": ["standard", "nobody"]}}, "nobody"),
        ({"federation": {"mode": "solo"}}, "federation.mode"),
        ({"prices": {"source": "caiso"}}, "prices.path is not set"),
        ({"observation": {"price_forecast_source": "oracle"}}, "observation.price_forecast_source"),
    ],
)
def test_bad_values_rejected(data, fragment):
    with pytest.raises(ConfigError, match=None) as exc:
        config_from_dict(data)
    assert fragment in str(exc.value), str(exc.value)


def test_bad_soc_departure_range_of_a_user_type():
    types = Config().model_dump()["users"]["types"]
    types[0]["soc_departure"] = [0.9, 1.3]
    with pytest.raises(ConfigError) as exc:
        config_from_dict({"users": {"types": types}})
    assert "users.types.0.soc_departure" in str(exc.value) and "1.3" in str(exc.value)


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("battery: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    lst = tmp_path / "list.yaml"
    lst.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(lst)


def test_relative_price_path_resolved_against_yaml(tmp_path):
    (tmp_path / "sub").mkdir()
    p = tmp_path / "sub" / "c.yaml"
    p.write_text("prices: {source: caiso, path: ../prices.xlsx}\n")
    assert load_config(p).prices.path == (tmp_path / "prices.xlsx").resolve()


def test_min_nodes_and_round_timeout():
    fed = Config().federation  # the paper: every round needs every agent
    assert (fed.min_available_nodes, fed.min_train_nodes, fed.round_timeout_s) == (None, None, 3600.0)
    ok = config_from_dict({"federation": {"min_available_nodes": 2, "min_train_nodes": 2, "round_timeout_s": 60}})
    assert ok.federation.min_available_nodes == 2
    for data, fragment in [
        ({"min_available_nodes": 4}, "min_available_nodes = 4 > the 3 agents"),
        ({"min_train_nodes": 3, "min_available_nodes": 2}, "min_train_nodes = 3 > min_available_nodes = 2"),
        ({"min_train_nodes": 0}, "federation.min_train_nodes"),
        ({"round_timeout_s": 0}, "federation.round_timeout_s"),
    ]:
        with pytest.raises(ConfigError) as exc:
            config_from_dict({"federation": data})
        assert fragment in str(exc.value), str(exc.value)
