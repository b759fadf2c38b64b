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
    assert s.actor_hidden == [128] * 4 and s.critic_hidden == [128] * 3
    assert c.federation.agents == ["standard", "early", "overtime"]


def test_config_is_what_train_runs_without_a_config():
    """One default: Config(), load_config() and the environment gymnasium.make builds are the same set-up."""
    import gymnasium as gym

    import fedcharge  # noqa: F401  (registers the env)

    assert load_config() == Config()
    env = gym.make("fedcharge/EVCharging-v0")
    assert env.unwrapped.config == Config()
    assert env.observation_space.shape == (1 + 5 + 2 + 12,)  # psi_t, the five features, hour of day, forecast
    s = Config().sac
    assert (s.critic, s.critic_loss, s.obs_transform, s.batch_size, s.updates_per_step) == (
        "post_decision", "huber", "symlog", 256, 0.5)


def test_gym_make_takes_a_config_a_path_or_a_dict():
    import gymnasium as gym

    import fedcharge  # noqa: F401

    paper = load_config(REPO / "configs" / "paper.yaml")
    for given in (paper, REPO / "configs" / "paper.yaml", str(REPO / "configs" / "paper.yaml")):
        env = gym.make("fedcharge/EVCharging-v0", config=given)
        assert env.unwrapped.config == paper and env.observation_space.shape == (23 + 6,)
    env = gym.make("fedcharge/EVCharging-v0", config={"observation": {"hour_of_day": False}})
    assert env.observation_space.shape == (1 + 5 + 12,)
    with pytest.raises(ConfigError, match="config= must be a fedcharge Config, a YAML file's path or a dict"):
        gym.make("fedcharge/EVCharging-v0", config=3)
    with pytest.raises(ConfigError, match="sac.batch_size"):
        gym.make("fedcharge/EVCharging-v0", config={"sac": {"batch_size": 0}})


def test_paper_yaml_is_the_paper_setup():
    """configs/paper.yaml: the paper's learning set-up (docs/model.md §5, §6) over the same model."""
    p, d = load_config(REPO / "configs" / "paper.yaml"), Config()
    assert (p.battery, p.users, p.reward) == (d.battery, d.users, d.reward)
    s = p.sac
    assert (s.lr_actor, s.lr_critic, s.lr_alpha, s.batch_size, s.buffer_size, s.gamma, s.tau) == (
        1e-3, 1e-2, 1e-2, 128, 100_000, 0.99, 0.005,
    )
    assert (s.critic, s.critic_loss, s.obs_transform, s.target_entropy, s.learning_starts, s.updates_per_step) == (
        "q", "mse", "none", None, 128, 1.0)
    assert p.state_history_h == 23 and p.observation.price_forecast_h == 0 and not p.observation.hour_of_day
    assert p.prices.train_synthetic_days == 0
    assert (p.federation.num_rounds, p.federation.episodes_per_round) == (250, 1)


@pytest.mark.parametrize("name, max_settings", [("paper", 45), ("quality", 45), ("fleet", 45), ("fleet-private", 45)])
def test_shipped_configs_are_overlays_with_a_comment_per_setting(name, max_settings):
    """A shipped config holds only what it changes from the default (every setting it names differs from
    the default, or belongs to a section that does), each with a comment."""
    import yaml

    from fedcharge.config import changed_settings, flat_settings

    path = REPO / "configs" / f"{name}.yaml"
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    settings = [ln for ln in lines if not ln.rstrip().endswith(":")]  # "key: value" lines, not section heads
    assert len(settings) <= max_settings
    cfg = load_config(path)
    changed = changed_settings(cfg, Config())
    named = flat_settings(config_from_dict(yaml.safe_load(path.read_text())))  # resolves like the file
    data = yaml.safe_load(path.read_text())

    def keys(d, prefix=""):
        for k, v in d.items():
            yield from (keys(v, f"{prefix}{k}.") if isinstance(v, dict) else [f"{prefix}{k}"])

    given = list(keys(data))
    assert given and set(given) <= set(named)
    # every key the file gives changes the default (or is a sub-setting of a section the file changes)
    sections_changed = {k.rsplit(".", 1)[0] for k in changed}
    for k in given:
        assert k in changed or k.rsplit(".", 1)[0] in sections_changed, f"{name}.yaml: {k} repeats the default"
    for ln in settings:  # a comment on the line or on the line above
        i = path.read_text().splitlines().index(ln)
        above = path.read_text().splitlines()[i - 1].strip()
        assert "#" in ln or above.startswith("#") or "#" in above, f"{name}.yaml: no comment on {ln.strip()!r}"


def test_config_show_prints_the_resolved_config_and_its_diff():
    from typer.testing import CliRunner

    from fedcharge.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["config", "show"])
    assert r.exit_code == 0, r.output
    import yaml

    assert config_from_dict(yaml.safe_load(r.output)) == Config()
    r = runner.invoke(app, ["config", "show", "-c", str(REPO / "configs" / "paper.yaml")])
    assert config_from_dict(yaml.safe_load(r.output)) == load_config(REPO / "configs" / "paper.yaml")
    r = runner.invoke(app, ["config", "show", "-c", str(REPO / "configs" / "quality.yaml"), "--diff"])
    assert r.exit_code == 0, r.output
    assert "1 settings differ" in r.output and "evaluation.sessions_per_type: 1000   # default 200" in r.output
    r = runner.invoke(app, ["config", "show", "--diff"])
    assert "no setting differs" in r.output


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


# ----------------------------------------------------------------------------- configurations that trained wrong
@pytest.mark.parametrize(
    "data, fragment",
    [
        ({"sac": {"buffer_size": 64}}, "sac.buffer_size=64 < sac.batch_size=256: the buffer never holds one batch"),
        ({"hybrid": {"buffer_size": 100}}, "hybrid.buffer_size=100 < hybrid.batch_size=256: the buffer never holds"),
        ({"hybrid": {"soc_step": 0.7}}, "hybrid.soc_step = 0.7: Input should be less than or equal to 0.5"),
        ({"sac": {"buffer_size": 200, "batch_size": 8, "learning_starts": 500}}, "sac.learning_starts=500"),
        ({"sac": {"actor_hidden": [128, 0]}}, "sac.actor_hidden.1 = 0: Input should be greater than or equal to 1"),
        ({"sac": {"critic_hidden": [-4]}}, "sac.critic_hidden.0 = -4"),
        ({"sac": {"log_std_bounds": [2.0, -20.0]}},
         "sac.log_std_bounds = [2.0, -20.0]: log_std_bounds [2.0, -20.0] must satisfy low < high"),
        ({"sac": {"log_std_bounds": [1.0, 1.0]}}, "low < high"),
        ({"sac": {"log_std_bounds": [-20.0]}}, "sac.log_std_bounds.1"),
        ({"battery": {"capacity_kwh": float("inf")}}, "battery.capacity_kwh = inf: Input should be a finite number"),
        ({"reward": {"sigma_p": float("nan")}}, "reward.sigma_p = nan: Input should be a finite number"),
        ({"sac": {"target_entropy": float("-inf")}}, "sac.target_entropy = -inf: Input should be a finite number"),
        ({"users": {"d2_bounds": [6.0, float("inf")]}}, "users.d2_bounds.1 = inf"),
        ({"sac": {"batch_size": True}}, "sac.batch_size = True: Input should be a valid integer"),
        ({"sac": {"batch_size": "128"}}, "sac.batch_size = '128': Input should be a valid integer"),
        ({"sac": {"batch_size": 12.5}}, "sac.batch_size = 12.5"),
        ({"reward": {"sigma_p": False}}, "reward.sigma_p = False: Input should be a valid number"),
        ({"federation": {"num_rounds": True}}, "federation.num_rounds = True"),
        ({"observation": {"hour_of_day": 1}}, "observation.hour_of_day = 1: Input should be a valid boolean"),
        ({"observation": {"hour_of_day": "yes"}}, "observation.hour_of_day = 'yes'"),
        ({"sac": {"device": "gpu"}}, "sac.device = 'gpu': unknown device 'gpu': use cpu, cuda or cuda:N"),
        ({"sac": {"device": "cuda:x"}}, "unknown device 'cuda:x'"),
        ({"sac": {"device": "mps"}}, "unknown device 'mps'"),
        ({"prices": {"timezone": "America/Los_Angles"}}, "prices.timezone = 'America/Los_Angles': unknown time zone"),
        ({"prices": {"timezone": ""}}, "unknown time zone ''"),
        ({"prices": {"model_start": "2017-13-01"}}, "model_start '2017-13-01' is not a date YYYY-MM-DD"),
        ({"prices": {"region": " "}}, "prices.region = ' ': region must not be empty"),
        ({"prices": {"path": "x.xlsx"}}, "is set but prices.source is 'model': the file would be ignored"),
        ({"users": {"d2_mean": 20.0}}, "users.d2_mean=20.0 outside users.d2_bounds [6.0, 12.0]"),
        ({"evaluation": {"threshold_low_quantile": 0.8}}, "threshold_low_quantile 0.8 > threshold_high_quantile 0.7"),
    ],
)
def test_configurations_that_would_train_wrong_are_refused(data, fragment):
    with pytest.raises(ConfigError) as exc:
        config_from_dict(data, "x.yaml")
    msg = str(exc.value)
    assert msg.startswith("invalid configuration (x.yaml):") and fragment in msg, msg


@pytest.mark.parametrize("device", ["cpu", "cuda", "cuda:0", "cuda:12"])
def test_known_devices_pass(device):
    assert config_from_dict({"sac": {"device": device}}).sac.device == device


def test_an_empty_yaml_file_is_refused_not_taken_as_the_defaults(tmp_path):
    for text in ("", "\n# nothing here\n"):
        p = tmp_path / "c.yaml"
        p.write_text(text)
        with pytest.raises(ConfigError, match="c.yaml: the file is empty"):
            load_config(p)


def test_a_duplicate_yaml_key_is_refused_not_the_last_kept(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("sac:\n  batch_size: 64\n  lr_actor: 1.0e-3\n  batch_size: 8\n")
    with pytest.raises(ConfigError, match=r"duplicate key 'batch_size' \(first on line 2\)"):
        load_config(p)
    p.write_text("sac: {batch_size: 64}\nfederation: {num_rounds: 3}\nsac: {batch_size: 8}\n")
    with pytest.raises(ConfigError, match="duplicate key 'sac'"):
        load_config(p)


def test_yaml_exponent_floats_are_numbers(tmp_path):
    """PyYAML reads ``1e-3`` as a string; strict floats would refuse it, so the loader reads it as YAML 1.2 does."""
    p = tmp_path / "c.yaml"
    p.write_text("sac: {lr_actor: 1e-3, lr_critic: 5E-4, tau: 1.0e-2}\n")
    s = load_config(p).sac
    assert (s.lr_actor, s.lr_critic, s.tau) == (1e-3, 5e-4, 1e-2)


def test_ints_still_pass_as_floats_and_tuples_from_lists():
    c = config_from_dict({"reward": {"sigma_p": 8}, "users": {"d2_bounds": [6, 12]}})
    assert c.reward.sigma_p == 8.0 and c.users.d2_bounds == (6.0, 12.0)


def test_assignment_is_validated_too():
    c = Config()
    with pytest.raises(Exception, match="finite number"):
        c.battery.capacity_kwh = float("inf")
    with pytest.raises(Exception, match="valid integer"):
        c.sac.batch_size = True  # type: ignore[assignment]


# ----------------------------------------------------------------------------- the metrics a client shares
def test_share_metrics_default_keeps_trip_attributes_on_the_node():
    from fedcharge import metrics as M

    f = Config().federation
    assert f.share_metrics == []
    assert set(M.shared_keys(f.share_metrics)) == {"reward", "reward_price", "reward_degradation", "critic_loss",
                                                   "actor_loss", "alpha", "weight", "agent-index", "round"}
    assert set(M.OPT_IN_METRICS) == {"steps", "num-examples", "reward_departure", "reward_anxiety", "train-time",
                                     "state-time"}


@pytest.mark.parametrize(
    "fed, fragment",
    [
        ({"weighting": "samples"},
         "federation: weighting 'samples' averages by 'num-examples', which stays on the node"),
        ({"weighting": "samples", "share_metrics": ["steps"]}, "add 'num-examples' to federation.share_metrics"),
        ({"share_metrics": ["reward_anxiety"]}, "reward_anxiety without reward_departure: reward - reward_price - "
                                                "reward_anxiety = reward_departure"),
        ({"share_metrics": ["reward_departure"]}, "reward_departure without reward_anxiety"),
        ({"share_metrics": ["steps", "steps"]}, "duplicate entries"),
        ({"share_metrics": ["critic_loss"]}, "federation.share_metrics.0 = 'critic_loss': Input should be"),
        ({"share_metrics": "steps"}, "federation.share_metrics = 'steps': Input should be a valid list"),
    ],
)
def test_share_metrics_is_validated(fed, fragment):
    with pytest.raises(ConfigError) as exc:
        config_from_dict({"federation": fed})
    assert fragment in str(exc.value), str(exc.value)


def test_samples_weighting_with_num_examples_shared_passes():
    f = config_from_dict({"federation": {"weighting": "samples", "share_metrics": ["num-examples"]}}).federation
    assert f.weighting == "samples" and f.share_metrics == ["num-examples"]


def test_a_bad_config_is_one_clear_error_through_the_cli(tmp_path):
    from typer.testing import CliRunner

    from fedcharge.cli import app

    p = tmp_path / "c.yaml"
    p.write_text("sac: {batch_size: 256, buffer_size: 100}\n")
    r = CliRunner().invoke(app, ["train", "-c", str(p), "--out", str(tmp_path / "run")])
    out = " ".join(r.output.split())
    assert r.exit_code == 2 and "error: invalid configuration" in out
    assert "sac.buffer_size=100 < sac.batch_size=256" in out
    assert "Traceback" not in r.output and not (tmp_path / "run").exists()

def test_min_nodes_and_round_timeout():
    fed = Config().federation  # every round needs every agent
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


def test_the_default_setup_is_the_paper_model_with_a_faster_learning_setup():
    """Config() (fedcharge train without --config): the paper's battery, users and reward, the quality
    set-up's learner and state, a smaller budget."""
    d, paper = Config(), load_config(REPO / "configs" / "paper.yaml")
    assert (d.battery, d.users, d.reward) == (paper.battery, paper.users, paper.reward)
    assert d.observation.price_forecast_h == 12 and d.prices.train_synthetic_days == 1000
    assert d.sac.critic == "post_decision" and (d.sac.batch_size, d.sac.updates_per_step) == (256, 0.5)
    assert d.sac.actor_hidden == paper.sac.actor_hidden and d.sac.critic_hidden == paper.sac.critic_hidden
    assert d.federation.num_rounds * d.federation.episodes_per_round > (
        10 * paper.federation.num_rounds * paper.federation.episodes_per_round)  # more sessions per agent ...
    assert d.federation.num_rounds < paper.federation.num_rounds  # ... in fewer Flower rounds
    assert d.evaluation.sessions_per_type == 200


def test_quality_yaml_is_the_default_setup_scored_on_1000_sessions():
    d, q = load_config().model_dump(), load_config(REPO / "configs" / "quality.yaml").model_dump()
    assert q["evaluation"]["sessions_per_type"] == 1000
    q["evaluation"]["sessions_per_type"] = d["evaluation"]["sessions_per_type"]
    assert q == d


def test_the_default_learns_the_hybrid_and_the_paper_and_the_fleets_do_not():
    """The default set-up (and so the main job and configs/quality.yaml) learns the hybrid beside the policy; the
    paper's set-up is the policy alone, and a fleet whose EVs differ cannot play it, so its configs turn it off."""
    assert load_config().hybrid.enabled and load_config(REPO / "configs" / "quality.yaml").hybrid.enabled
    for name in ("paper.yaml", "fleet.yaml", "fleet-private.yaml"):
        assert not load_config(REPO / "configs" / name).hybrid.enabled, name
    with pytest.raises(ConfigError, match="hybrid.enabled with a fleet whose EVs differ"):
        load_config(None, overrides={"fleet": {"size": 6, "capacity_kwh": [40.0, 90.0]}})
    assert load_config(None, overrides={"fleet": {"size": 6}}).hybrid.enabled  # EVs alike: each plays it


def test_fleet_yaml_is_the_default_setup_as_a_pretrained_fleet():
    """configs/fleet.yaml: 100 EVs with personal variation, 10 sampled a round, the state that does not depend on
    the battery's size, a pretraining on simulated EVs of another seed than the fleet's; no DP, no SecAgg+
    (the private fleet is configs/fleet-private.yaml); otherwise the default set-up's model."""
    f, d = load_config(REPO / "configs" / "fleet.yaml"), load_config()
    assert f.fleet_size == 100 and f.fleet.varies and f.observation.charge_rate and f.observation.full_power_hours
    assert int(f.fleet_size * f.federation.fraction_train) == 10 and f.federation.min_available_nodes == 10
    assert f.pretrain.rounds > 0 and f.pretrain.fleet_seed != f.fleet.seed
    assert not f.federation.dp.enabled and not f.federation.secagg.enabled
    for section in ("battery", "users", "reward", "prices"):
        assert getattr(f, section) == getattr(d, section), section


def test_fleet_private_yaml_spends_at_most_its_stated_budget_under_the_sampling_it_does():
    """configs/fleet-private.yaml: configs/fleet.yaml's fleet and pretraining, then client-level DP under Poisson
    sampling and SecAgg+: its whole run spends epsilon <= max_epsilon <= 8 at delta <= 1e-5 < 1 / fleet size
    (the accountant of its sampling, dp-accounting's RDP through Flower), which the run's budget check enforces."""
    from fedcharge.federation.privacy import epsilon_after

    f, p = load_config(REPO / "configs" / "fleet.yaml"), load_config(REPO / "configs" / "fleet-private.yaml")
    dp = p.federation.dp
    assert p.fleet == f.fleet and p.pretrain == f.pretrain and p.observation == f.observation
    assert dp.enabled and p.federation.sampling == "poisson" and p.federation.secagg.enabled
    assert dp.delta <= 1e-5 < 1 / p.fleet_size and dp.max_epsilon is not None and dp.max_epsilon <= 8
    assert epsilon_after(p, p.federation.num_rounds) <= dp.max_epsilon


def test_an_overlays_bad_value_and_unknown_key_are_refused_by_name_and_line(tmp_path):
    p = tmp_path / "overlay.yaml"
    p.write_text("# a comment\nsac:\n  critic: q\n  batch_size: 0\nfederation:\n  agents: [standard]\n  bogus: 3\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = str(exc.value)
    assert msg.startswith(f"invalid configuration ({p}):")
    assert "  line 4: sac.batch_size = 0: Input should be greater than or equal to 1 (allowed: ge 1)" in msg
    assert "  line 7: federation.bogus = 3: unknown key" in msg
    p.write_text("evaluation:\n  seed: 1\nsac:\n  buffer_size: 100\n")  # a rule across the section: its line
    with pytest.raises(ConfigError, match=r"line 3: sac: sac.buffer_size=100 < sac.batch_size=256"):
        load_config(p)
