"""The post-decision critic (``sac.critic: post_decision``, fedcharge.learner.post_decision)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from fedcharge.config import Config
from fedcharge.env import EVChargingEnv, Session
from fedcharge.learner import SACAgent, train_round
from fedcharge.learner.post_decision import PostDecisionModel
from helpers import paper_config, paper_sac
from synthetic import ListSampler


def sessions(n_hist: int) -> list[Session]:
    rng = np.random.default_rng(3)
    out = []
    # a full battery (charging is projected), an empty one (discharging is projected), an
    # anxious window from the start, and a short session that ends short of SoC_d
    for soc0, T, tx in [(0.97, 6, 3), (0.02, 5, 2), (0.4, 4, 0), (0.1, 2, 1)]:
        prices = rng.normal(30.0, 40.0, n_hist + T)
        out.append(Session(0, T, tx, soc0, 0.9, 9.0, prices))
    return out


def cfg_for(n_hist: int = 2) -> Config:
    cfg = paper_config()
    cfg.prices.history_h = n_hist
    cfg.observation.hour_of_day = False
    return cfg


@pytest.mark.parametrize("physical", [False, True])
@pytest.mark.parametrize("full_power_hours", [False, True])
def test_model_reproduces_the_env_step(physical, full_power_hours):
    """Reward, SoC' and 'last' computed from (obs, action) equal what EVChargingEnv.step gives,
    including the battery projection, the anxiety penalty and the departure penalty (and, with
    ``physical``, a physical round trip and battery wear). With ``observation.full_power_hours`` the
    post-decision state carries that feature at SoC' too: what the env observes at SoC' in the next step."""
    cfg = cfg_for(2)
    if physical:
        cfg.battery.efficiency, cfg.battery.discharge_efficiency = 0.95, 0.9
        cfg.reward.degradation_usd_per_mwh = 30.0
    cfg.observation.full_power_hours = full_power_hours
    ss = sessions(2)
    env = EVChargingEnv(cfg, ListSampler(ss), 25.0, 40.0)
    model = PostDecisionModel.for_env(env)
    assert (model.price_index, model.soc_index) == (2, 5)
    changed = [model.soc_index] + ([env.layout.full_power_hours_index] if full_power_hours else [])
    assert env.layout.dim == 8 + int(full_power_hours)
    rng = np.random.default_rng(0)
    checked = projected = anxious = departed = 0
    for s in ss:
        obs, _ = env.reset(options={"session": s})
        done = False
        while not done:
            a = np.array([rng.choice([-0.3, -0.2, 0.05, 0.2, 0.25])], dtype=np.float32)
            r, post, last = model(jnp.asarray(obs[None]), jnp.asarray(a[None]))
            nobs, reward, done, _, info = env.step(a)
            assert float(r[0, 0]) == pytest.approx(reward, abs=1e-4)
            assert float(post[0, model.soc_index]) == pytest.approx(info["soc"], abs=1e-6)
            np.testing.assert_array_equal(np.delete(np.asarray(post[0]), changed), np.delete(obs, changed))
            if full_power_hours:  # the next observation's, at the same SoC'
                j = env.layout.full_power_hours_index
                assert float(post[0, j]) == pytest.approx(float(nobs[j]), abs=1e-5)
            assert bool(last[0, 0]) == done
            checked += 1
            projected += info["action_projected"] and abs(a[0]) <= 0.2
            anxious += info["reward_anxiety"] < 0
            departed += info["reward_departure"] < 0
            obs = nobs
    assert checked == 17 and projected > 0 and anxious > 0 and departed > 0


def post_agent(n_hist: int = 2, seed: int = 0) -> tuple[SACAgent, EVChargingEnv]:
    cfg = cfg_for(n_hist)
    env = EVChargingEnv(cfg, ListSampler(sessions(n_hist)), 25.0, 40.0)
    sac = paper_sac(critic="post_decision", learning_starts=16, batch_size=16, obs_transform="symlog")
    agent = SACAgent(env.observation_space.shape[0], -0.2, 0.2, sac, seed=seed,
                     post_decision=PostDecisionModel.for_env(env))
    return agent, env


def test_q_is_reward_plus_w_of_the_post_decision_state_and_w_is_masked_at_departure():
    agent, env = post_agent()
    model = agent.post_decision
    obs = []
    for s in sessions(2):
        o, _ = env.reset(options={"session": s})
        done = False
        while not done:
            obs.append(o)
            o, _, done, _, _ = env.step(np.array([0.0], dtype=np.float32))
    from fedcharge.learner.networks import twin_critic
    from fedcharge.learner.update import obs_in

    obs_np = np.stack(obs).astype(np.float32)
    act = np.full((len(obs), 1), 0.1, np.float32)
    q = agent.q_values(obs_np, act)
    r, post, last = (np.asarray(x) for x in model(jnp.asarray(obs_np), jnp.asarray(act)))
    w = np.asarray(twin_critic(agent.state.critic, obs_in(jnp.asarray(post), agent.spec, agent.hyper)))
    assert q.shape == (2, len(obs), 1)
    is_last = last[:, 0] == 1.0
    assert int(is_last.sum()) == 4  # one departure step per session
    # nothing follows t_d
    np.testing.assert_allclose(q[:, is_last], np.broadcast_to(r[is_last], (2, 4, 1)), rtol=1e-6)
    np.testing.assert_allclose(q[:, ~is_last], (r + w)[:, ~is_last], rtol=1e-5, atol=1e-6)
    assert not np.allclose(w[0], w[1])  # two critics
    # the networks see no action: actions the battery projects to the same one have the same Q
    full = obs_np[:1].copy()
    full[0, model.soc_index] = 0.97
    q1 = agent.q_values(full, np.array([[0.1]], np.float32))
    q2 = agent.q_values(full, np.array([[0.2]], np.float32))
    np.testing.assert_array_equal(q1, q2)  # (1 - 0.97) / 0.98 < 0.1: both charge to SoC 1


def test_post_decision_agent_trains_saves_and_loads(tmp_path):
    agent, env = post_agent(seed=1)
    rng = np.random.default_rng(0)
    stats = [train_round(agent, env, 4, rng) for _ in range(4)]
    assert stats[-1]["updates"] > 0 and np.isfinite(stats[-1]["critic_loss"])
    w = agent.get_weights()
    assert w["critic1.net.0.weight"].shape == (128, agent.obs_dim)  # W_k: the post-decision state only
    agent.save(tmp_path / "a.npz")
    back = SACAgent.load(tmp_path / "a.npz")
    assert back.post_decision == agent.post_decision
    obs, _ = env.reset(options={"session": sessions(2)[0]})
    a = np.array([[0.05]], np.float32)
    np.testing.assert_array_equal(back.q_values(obs[None], a), agent.q_values(obs[None], a))


def test_post_decision_needs_the_env_model():
    with pytest.raises(ValueError, match="needs the env's PostDecisionModel"):
        SACAgent(8, -0.2, 0.2, paper_sac(critic="post_decision"))
    agent, _ = post_agent()
    with pytest.raises(ValueError, match="reward_scale = 1"):
        SACAgent(agent.obs_dim, -0.2, 0.2, paper_sac(critic="post_decision", reward_scale=0.1),
                 post_decision=agent.post_decision)
    with pytest.raises(TypeError, match="needs an EVChargingEnv"):
        PostDecisionModel.for_env(object())


def test_new_agent_builds_the_model_from_the_config():
    """What the Flower client builds: the model matches the config's env (state window, scaling)."""
    from fedcharge.agent_setup import RunResources

    cfg = paper_config()
    cfg.sac.critic = "post_decision"
    cfg.observation.price_history_h = 0
    run = RunResources(cfg)
    agent = run.new_agent(seed=0, index=0)
    env = run.env("standard")
    assert agent.post_decision == PostDecisionModel.for_env(env)
    assert agent.post_decision.price_index == 0 and agent.post_decision.soc_index == 3
