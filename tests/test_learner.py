"""Tests of the SAC learner (fedcharge.learner, docs/model.md §5).

Most tests use a tiny gymnasium env of their own (:class:`ToyEnv`) or synthetic transitions;
the last one trains on a real :class:`fedcharge.env.EVChargingEnv` session with a cheap night
and an expensive evening.
"""

from __future__ import annotations

import io
import json
import math
import os
import zipfile

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from fedcharge.config import SACConfig
from fedcharge.learner import ConfigMismatchError, LegacyStateError, ReplayBuffer, SACAgent, run_episodes, train_round
from fedcharge.learner.networks import (
    ActorSpec,
    actor_sample,
    critic_member_to_flat,
    init_actor,
    init_twin_critic,
    squashed_gaussian_log_prob,
    twin_critic,
)
from fedcharge.learner.update import act_sample
from helpers import paper_config, paper_sac

D = 6
LOW, HIGH = -0.2, 0.2


class ToyEnv(gym.Env):
    """Episodes of 5 steps; obs (D,) random; reward = -1000 (a - 0.1)^2 split into two 'parts'."""

    def __init__(self, length: int = 5) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (D,), np.float32)
        self.action_space = gym.spaces.Box(np.float32(LOW), np.float32(HIGH), (1,), np.float32)
        self.length = length

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k = 0
        return self.np_random.normal(size=D).astype(np.float32), {}

    def step(self, action):
        a = float(np.asarray(action).reshape(()))
        assert LOW <= a <= HIGH
        self.k += 1
        r_price = -1000.0 * (a - 0.1) ** 2
        r_dep = -1.0 if self.k == self.length else 0.0
        obs = self.np_random.normal(size=D).astype(np.float32)
        info = {"reward_price": r_price, "reward_anxiety": 0.0, "reward_departure": r_dep, "action_applied": a}
        return obs, r_price + r_dep, self.k == self.length, False, info


def synthetic(n: int, seed: int = 0, d: int = D) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.normal(size=(n, d)).astype(np.float32),
        "action": rng.uniform(LOW, HIGH, size=(n, 1)).astype(np.float32),
        "reward": rng.normal(size=n).astype(np.float32),
        "next_obs": rng.normal(size=(n, d)).astype(np.float32),
        "terminated": (rng.random(n) < 0.2).astype(np.float32),
    }


def filled_agent(seed: int = 0, n: int = 512, cfg: SACConfig | None = None, data_seed: int = 0) -> SACAgent:
    agent = SACAgent(D, LOW, HIGH, cfg or paper_sac(), seed=seed)
    t = synthetic(n, data_seed)
    agent.buffer.add_batch(t["obs"], t["action"], t["reward"], t["next_obs"], t["terminated"])
    return agent


def all_state_tensors(agent: SACAgent) -> dict[str, np.ndarray]:
    """Every learnable/learned number of the agent's state, by its path in the pytree: weights,
    targets, log_alpha, the Adam moments and step counts, the update key; and the acting key."""
    out = {jax.tree_util.keystr(path): np.asarray(leaf)
           for path, leaf in jax.tree_util.tree_leaves_with_path(agent.state)}
    out["act_key"] = np.asarray(agent.act_key)
    return out


def mlp_numpy(flat: dict[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    """One critic in the exchanged (PyTorch) layout, evaluated with numpy: net.0 ... net.2L, ReLU between."""
    n = len([k for k in flat if k.endswith(".weight")])
    for li in range(n):
        x = x @ flat[f"net.{2 * li}.weight"].T + flat[f"net.{2 * li}.bias"]
        if li < n - 1:
            x = np.maximum(x, 0.0)
    return x


def assert_same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# ----------------------------------------------------------------------------- buffer
def test_buffer_ring_sample_and_state_roundtrip():
    buf = ReplayBuffer(obs_dim=3, capacity=5)
    for i in range(3):
        buf.add(np.full(3, i), [i / 10], float(i), np.full(3, i + 0.5), i == 2)
    assert len(buf) == 3
    sd = buf.state_dict()
    assert sd["obs"].shape == (3, 3) and sd["reward"].shape == (3,)  # only the filled part
    # batch wraps the ring: 3 + 4 = 7 > 5 -> the oldest two are overwritten
    buf.add_batch(np.arange(12).reshape(4, 3) + 100, np.zeros((4, 1)), np.arange(4) + 10.0, np.zeros((4, 3)),
                  np.ones(4))
    assert len(buf) == 5
    sd = buf.state_dict()
    np.testing.assert_array_equal(sd["reward"], [12.0, 13.0, 2.0, 10.0, 11.0])  # storage order
    assert sd["pos"] == 2
    np.testing.assert_array_equal(np.roll(sd["reward"], -sd["pos"]), [2.0, 10.0, 11.0, 12.0, 13.0])  # oldest first
    np.testing.assert_array_equal(sd["terminated"], [1, 1, 1, 1, 1])
    b = buf.sample(64, np.random.default_rng(0))
    assert b["obs"].shape == (64, 3) and b["action"].shape == (64, 1) and b["reward"].shape == (64, 1)
    assert b["next_obs"].shape == (64, 3) and b["terminated"].shape == (64, 1)
    assert all(t.dtype == np.float32 for t in b.values())
    assert set(b["reward"].flatten().tolist()) == {2.0, 10.0, 11.0, 12.0, 13.0}
    # rows stay consistent: obs of reward 10 is [100, 101, 102]
    np.testing.assert_array_equal(b["obs"][b["reward"][:, 0] == 10.0][0], [100, 101, 102])
    # what the compiled update indexes: the whole storage, rows in storage order
    rows = np.asarray(buf.device_rows())
    assert rows.shape == (5, 3 + 1 + 1 + 3 + 1)
    np.testing.assert_array_equal(rows[:, 4], [12.0, 13.0, 2.0, 10.0, 11.0])
    other = ReplayBuffer(obs_dim=3, capacity=5)
    other.load_state_dict(buf.state_dict())
    assert len(other) == 5
    other.add(np.zeros(3), [0.0], 99.0, np.zeros(3), False)  # overwrites the oldest (reward 2)
    buf.add(np.zeros(3), [0.0], 99.0, np.zeros(3), False)
    np.testing.assert_array_equal(np.roll(other.state_dict()["reward"], -3), [10.0, 11.0, 12.0, 13.0, 99.0])
    np.testing.assert_array_equal(np.asarray(other.device_rows()), np.asarray(buf.device_rows()))
    with pytest.raises(ValueError):
        ReplayBuffer(obs_dim=4, capacity=5).load_state_dict(sd)


def test_the_device_copy_of_the_buffer_follows_every_write():
    """device_rows keeps its copy up to date block by block: after writes of any size, across the ring's
    wrap, a reload and a full overwrite, it equals the storage; a later copy of 10 new rows moves the
    blocks they fall in only."""
    from fedcharge.learner import buffer as B

    rng = np.random.default_rng(5)
    cap = 3 * B.SYNC_BLOCK_ROWS + 40  # a last block shorter than the others
    buf = ReplayBuffer(obs_dim=3, capacity=cap)
    writes = [1, 17, 300, 255, 256, 90, 1, 500, cap + 7]  # past the capacity: wraps, then overwrites it all
    for n in writes:
        o = rng.normal(size=(n, 3)).astype(np.float32)
        buf.add_batch(o, rng.normal(size=(n, 1)), rng.normal(size=n), o + 1, rng.random(n) < 0.1)
        np.testing.assert_array_equal(np.asarray(buf.device_rows()), buf._data)
    buf.add(np.ones(3), [0.5], 1.0, np.ones(3), True)
    other = ReplayBuffer(obs_dim=3, capacity=cap)
    other.device_rows()
    other.load_state_dict(buf.state_dict())
    np.testing.assert_array_equal(np.asarray(other.device_rows())[: len(other)], buf._data[: len(buf)])
    calls = []
    spanned = len({((buf._pos + i) % cap) // B.SYNC_BLOCK_ROWS for i in range(10)})
    real = B._write_block
    B._write_block = lambda *a: calls.append(a[2]) or real(*a)  # type: ignore[assignment]
    try:
        buf.add_batch(np.zeros((10, 3)), np.zeros((10, 1)), np.zeros(10), np.zeros((10, 3)), np.zeros(10))
        np.testing.assert_array_equal(np.asarray(buf.device_rows()), buf._data)
    finally:
        B._write_block = real
    assert len(calls) == spanned <= 2


# ----------------------------------------------------------------------------- networks
def test_actions_within_bounds_including_extreme_obs():
    for low, high in ((LOW, HIGH), (-0.05, 0.3)):
        agent = SACAgent(D, low, high, paper_sac(), seed=3)
        actor = agent.state.actor  # make the policy extreme: huge mean, huge std
        actor = {**actor, "mu": {**actor["mu"], "b": jnp.full((1,), 1e3)},
                 "log_std": {**actor["log_std"], "b": jnp.full((1,), 50.0)}}
        agent.state = agent.state._replace(actor=actor)
        obs = np.concatenate([
            np.zeros((1, D)), np.full((1, D), 1e30), np.full((1, D), -1e30),
            np.random.default_rng(0).normal(scale=1e4, size=(500, D)),
        ]).astype(np.float32)
        for det in (False, True):
            a = agent.act(obs, deterministic=det)
            assert a.shape == (obs.shape[0], 1) and a.dtype == np.float32
            assert np.all(np.isfinite(a)) and a.min() >= np.float32(low) and a.max() <= np.float32(high)
        one = agent.act(obs[1])
        assert one.shape == (1,) and low <= one[0] <= high


def test_log_prob_correction_matches_closed_form_and_integrates_to_one():
    low, high = -0.05, 0.3
    spec = ActorSpec.of(low, high, (-20.0, 2.0))
    scale, bias = spec.action_scale, spec.action_bias
    actor = jax.tree.map(jnp.asarray, init_actor(np.random.default_rng(0), D, (128, 128)))
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.normal(size=(256, D)), jnp.float32)
    noise = jnp.asarray(np.clip(rng.normal(size=(256, 1)), -2.5, 2.5), jnp.float32)
    action, log_prob_norm = actor_sample(actor, obs, noise, spec)  # the density of the normalised action
    from fedcharge.learner.networks import actor_dist

    mu, log_std = (np.asarray(x, np.float64) for x in actor_dist(actor, obs, spec))
    y = (np.asarray(action, np.float64) - bias) / scale
    u = mu + np.exp(log_std) * np.asarray(noise, np.float64)
    # change of variables y = tanh(u): p_y(y) = N(u; mu, std) / (1 - y^2)
    expected = norm.logpdf(u, mu, np.exp(log_std)) - np.log(1 - np.tanh(u) ** 2)
    np.testing.assert_allclose(np.asarray(log_prob_norm), expected, rtol=0, atol=2e-4)
    np.testing.assert_allclose(y, np.tanh(u), atol=2e-6)
    # numerically: the density of a = scale * tanh(u) + bias over [low, high] integrates to 1
    for m, s in ((0.0, 0.0), (1.0, -0.7), (-0.3, 0.2)):  # little mass beyond |u| > 6
        a = np.linspace(low, high, 200_001)[1:-1, None]
        uu = jnp.asarray(np.arctanh((a - bias) / scale), jnp.float32)
        lp = squashed_gaussian_log_prob(uu, jnp.full_like(uu, m), jnp.full_like(uu, s), scale)
        integral = float(np.trapezoid(np.exp(np.asarray(lp, np.float64))[:, 0], a[:, 0]))
        assert integral == pytest.approx(1.0, abs=2e-3), (m, s, integral)


def test_twin_critic_is_two_independent_networks():
    """Member k of the stacked critic equals a plain network of its exchanged weights, in values,
    and the gradient of member k's loss never reaches the other member."""
    twin = jax.tree.map(jnp.asarray, init_twin_critic(np.random.default_rng(0), D + 1, (128, 128, 128)))
    rng = np.random.default_rng(0)
    x = rng.normal(size=(64, D + 1)).astype(np.float32)
    y = rng.normal(size=(64, 1)).astype(np.float32)
    out = np.asarray(twin_critic(twin, jnp.asarray(x)))
    assert out.shape == (2, 64, 1)
    for k in (0, 1):
        np.testing.assert_allclose(out[k], mlp_numpy(critic_member_to_flat(twin, k), x), rtol=1e-4, atol=1e-5)
    assert not np.allclose(out[0], out[1])  # initialised independently
    grads = jax.grad(lambda p: jnp.mean(jnp.square(twin_critic(p, jnp.asarray(x))[0] - y)))(twin)
    for layer0, layer1 in zip(*grads):
        assert np.any(np.asarray(layer0["w"]) != 0) and np.all(np.asarray(layer1["w"]) == 0)
        assert np.all(np.asarray(layer1["b"]) == 0)


# ----------------------------------------------------------------------------- federation weights
def test_get_weights_keys_shapes_and_set_weights_leaves_local_state():
    agent = filled_agent(seed=0)
    agent.update(20)
    w = agent.get_weights()
    prefixes = {k.split(".", 1)[0] for k in w}
    assert prefixes == {"actor", "critic1", "critic2"}
    assert all(isinstance(v, np.ndarray) and v.dtype == np.float32 for v in w.values())
    assert w["critic1.net.0.weight"].shape == (128, D + 1) and w["critic2.net.6.weight"].shape == (1, 128)
    assert w["actor.trunk.0.weight"].shape == (128, D) and w["actor.mu.weight"].shape == (1, 128)
    assert sum(k.startswith("actor.trunk.") and k.endswith(".weight") for k in w) == 4
    assert sum(k.startswith("critic1.") and k.endswith(".weight") for k in w) == 4
    # copies, not views
    w["actor.mu.bias"][:] = 123.0
    assert agent.get_weights()["actor.mu.bias"][0] != 123.0

    # the exported critic1 is exactly what the agent's first critic computes
    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(8, D)).astype(np.float32), np.zeros((8, 1), np.float32)
    flat1 = {k[len("critic1."):]: v for k, v in w.items() if k.startswith("critic1.")}
    np.testing.assert_allclose(mlp_numpy(flat1, np.concatenate([obs, act], 1)), agent.q_values(obs, act)[0],
                               rtol=1e-4, atol=1e-5)

    other = filled_agent(seed=7)
    other.update(20)
    before = all_state_tensors(other)
    src = agent.get_weights()
    other.set_weights(src)
    after = all_state_tensors(other)
    exchanged = [k for k in after if k.startswith((".actor[", ".critic["))]
    assert len(exchanged) == 12 + 16  # the actor's 12 arrays, each critic's 8
    for k in after:
        if k not in exchanged:  # targets, log_alpha, optimiser moments, keys: untouched
            np.testing.assert_array_equal(after[k], before[k], err_msg=k)
    np.testing.assert_array_equal(other.get_weights()["critic2.net.4.weight"], src["critic2.net.4.weight"])
    for k, v in other.get_weights().items():
        np.testing.assert_array_equal(v, src[k], err_msg=k)
    obs_np = np.random.default_rng(1).normal(size=(10, D)).astype(np.float32)
    np.testing.assert_array_equal(other.act(obs_np, True), agent.act(obs_np, True))
    other.sync_targets()
    act_np = obs_np[:, :1]
    np.testing.assert_array_equal(other.q_values(obs_np, act_np, target=True), other.q_values(obs_np, act_np))
    other.set_weights(src)  # set_weights itself never touches the (now synced) targets: still equal

    bad = dict(src)
    bad["critic2.net.2.weight"] = np.zeros((128, 127), np.float32)
    with pytest.raises(ValueError, match="shape"):
        other.set_weights(bad)
    np.testing.assert_array_equal(other.get_weights()["critic2.net.2.weight"], src["critic2.net.2.weight"])
    missing = {k: v for k, v in src.items() if k != "actor.log_std.bias"}
    with pytest.raises(ValueError, match="missing"):
        other.set_weights(missing)
    with pytest.raises(ValueError, match="unexpected"):
        other.set_weights({**src, "critic1_target.net.0.weight": src["critic1.net.0.weight"]})


# ----------------------------------------------------------------------------- determinism, persistence
def test_seeded_training_is_deterministic():
    a, b, c = filled_agent(seed=5), filled_agent(seed=5), filled_agent(seed=6)
    for agent in (a, b, c):
        agent.update(150)
    assert_same(all_state_tensors(a), all_state_tensors(b))
    np.testing.assert_array_equal(a.act(np.ones(D, np.float32)), b.act(np.ones(D, np.float32)))
    assert not np.array_equal(a.get_weights()["actor.mu.weight"], c.get_weights()["actor.mu.weight"])


def test_run_and_train_round_deterministic_in_env():
    out = []
    for _ in range(2):
        agent = SACAgent(D, LOW, HIGH, paper_sac(learning_starts=10, batch_size=16), seed=2)
        env = ToyEnv()
        rng = np.random.default_rng(11)
        rounds = [train_round(agent, env, 3, rng) for _ in range(3)]
        out.append((rounds, all_state_tensors(agent)))
    assert out[0][0] == out[1][0]
    assert_same(out[0][1], out[1][1])


def test_save_load_roundtrip_acts_and_continues_identically(tmp_path):
    agent = filled_agent(seed=4, n=300)
    agent.update(40)
    agent.act(np.zeros(D, np.float32))  # advance the acting key
    path = tmp_path / "agent.npz"
    agent.save(path)
    loaded = SACAgent.load(path)
    assert len(loaded.buffer) == 300 and loaded.num_updates == 40
    assert loaded.cfg == agent.cfg and loaded.seed == agent.seed
    assert_same(all_state_tensors(agent), all_state_tensors(loaded))
    obs = np.random.default_rng(3).normal(size=(16, D)).astype(np.float32)
    np.testing.assert_array_equal(agent.act(obs), loaded.act(obs))  # stochastic: same RNG state
    np.testing.assert_array_equal(agent.act(obs, True), loaded.act(obs, True))
    la, lb = agent.update(30), loaded.update(30)
    assert la == lb
    assert_same(all_state_tensors(agent), all_state_tensors(loaded))
    # state_dict holds the buffer's filled part only, not its capacity
    sd = agent.state_dict()
    assert sd["buffer"]["obs"].shape == (300, D)


def test_a_state_file_packs_the_leaves_one_array_per_dtype(tmp_path):
    """Deeper networks add leaves, not members: a state file holds header, acting key, one array per dtype
    of the state's leaves and the buffer's five fields; a header whose layout disagrees with them is refused."""
    members, leaves = [], []
    for hidden in ([8], [8, 8, 8, 8]):
        agent = filled_agent(seed=7, n=40, cfg=paper_sac(actor_hidden=hidden, critic_hidden=hidden))
        path = tmp_path / f"agent_{len(hidden)}.npz"
        agent.save(path)
        with zipfile.ZipFile(path) as z:
            members.append(sorted(z.namelist()))
        leaves.append(len(jax.tree.leaves(agent.state)))
        assert_same(all_state_tensors(agent), all_state_tensors(SACAgent.load(path)))
    assert leaves[1] > leaves[0] + 20 and members[0] == members[1]
    assert {"header.npy", "act_key.npy", "state_float32.npy", "buffer_obs.npy"} <= set(members[0])
    assert len(members[0]) <= 10
    # a header listing one leaf fewer than the file holds
    with np.load(tmp_path / "agent_1.npz") as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(bytes(arrays["header"]).decode())
    header["state_layout"] = header["state_layout"][1:]
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(tmp_path / "lying.npz", **arrays)
    with pytest.raises(ValueError, match="float32 leaves"):
        SACAgent.load(tmp_path / "lying.npz")


def test_load_checks_the_state_against_the_runs_config_and_uses_it(tmp_path):
    """A restored agent uses the run's SAC config object; a state saved with another one is refused."""
    cfg = paper_sac(lr_actor=3e-4, batch_size=32)
    agent = filled_agent(seed=5, n=64, cfg=cfg)
    path = tmp_path / "agent.npz"
    agent.save(path)
    run_cfg = paper_sac(lr_actor=3e-4, batch_size=32)  # equal, but another object
    back = SACAgent.load(path, config=run_cfg)
    assert back.cfg is run_cfg and back.batch_size == 32
    assert float(back.hyper.lr_actor) == pytest.approx(3e-4)
    assert_same(all_state_tensors(agent), all_state_tensors(back))
    with pytest.raises(ConfigMismatchError) as err:
        SACAgent.load(path, config=paper_sac(lr_actor=1e-3, batch_size=32, gamma=0.9))
    msg = str(err.value)
    assert "sac.lr_actor: saved 0.0003, run 0.001" in msg and "sac.gamma" in msg and "batch_size" not in msg
    assert "agent.npz" in msg


def test_dims_rebuild_the_same_networks_without_an_env():
    agent = filled_agent(seed=6, n=16, cfg=paper_sac(actor_hidden=[32, 16], critic_hidden=[24, 24]))
    dims = agent.dims()
    assert dims["obs_dim"] == D and (dims["action_low"], dims["action_high"]) == (LOW, HIGH)
    assert dims["sac"]["actor_hidden"] == [32, 16] and dims["sac"]["critic"] == "q" and dims["post_decision"] is None
    back = SACAgent.from_dims(json.loads(json.dumps(dims)))
    assert back.weight_shapes() == agent.weight_shapes()
    back.set_weights(agent.get_weights())
    obs = np.random.default_rng(1).normal(size=(8, D)).astype(np.float32)
    np.testing.assert_array_equal(back.act(obs, True), agent.act(obs, True))


# ----------------------------------------------------------------------------- learning
def test_update_is_noop_before_learning_starts():
    cfg = paper_sac(batch_size=64, learning_starts=200)
    agent = filled_agent(n=150, cfg=cfg)
    before = agent.get_weights()
    assert agent.update(10) == {}
    assert agent.num_updates == 0
    assert_same(before, agent.get_weights())


def test_critic_loss_falls_on_fixed_batch():
    cfg = paper_sac(batch_size=128, buffer_size=128)
    agent = filled_agent(n=128, cfg=cfg, seed=1)  # the buffer is exactly one fixed batch
    first = agent.update(5)["critic_loss"]
    for _ in range(4):
        last = agent.update(50)["critic_loss"]
    assert last < 0.3 * first, (first, last)

    # all transitions terminal: the target is y = r exactly, a plain regression that must fit
    t = synthetic(128, seed=3)
    t["terminated"][:] = 1.0
    agent = SACAgent(D, LOW, HIGH, cfg, seed=1)
    agent.buffer.add_batch(t["obs"], t["action"], t["reward"], t["next_obs"], t["terminated"])
    rew = t["reward"][None, :, None]

    def mse() -> float:
        return float(np.mean(np.square(agent.q_values(t["obs"], t["action"]) - rew)))

    start = mse()
    agent.update(200)
    assert mse() < 0.1 * start, (start, mse())


@pytest.mark.parametrize("kind, reward", [("mse", 0.0), ("mse", 50.0), ("huber", 0.0), ("huber", 50.0)])
def test_critic_loss_kinds_match_hand_formula(kind, reward):
    """One terminal transition, replicated: y = r, and the reported loss (taken before the step)
    is sum_k l(Q_k(s, a) - r) with l(e) = e^2 (mse) or Huber(delta=2): e^2/2 inside, 2(|e| - 1) beyond."""
    cfg = paper_sac(batch_size=16, learning_starts=0, critic_loss=kind, huber_delta=2.0)
    agent = SACAgent(D, LOW, HIGH, cfg, seed=4)
    t = synthetic(1, seed=5)
    rep = {k: np.repeat(v, 16, axis=0) for k, v in t.items()}
    rep["reward"][:] = reward
    rep["terminated"][:] = 1.0
    agent.buffer.add_batch(rep["obs"], rep["action"], rep["reward"], rep["next_obs"], rep["terminated"])
    q = agent.q_values(t["obs"], t["action"])[:, 0, 0].tolist()
    errs = [qk - reward for qk in q]
    if kind == "mse":
        expected = sum(e * e for e in errs)
    else:
        expected = sum(0.5 * e * e if abs(e) <= 2.0 else 2.0 * (abs(e) - 1.0) for e in errs)
    if reward == 50.0:
        assert all(abs(e) > 2.0 for e in errs)  # the linear branch is the one tested
    else:
        assert all(abs(e) < 2.0 for e in errs)
    assert agent.update(1)["critic_loss"] == pytest.approx(expected, rel=1e-5)


def test_huber_config_validated():
    with pytest.raises(ValueError):
        paper_sac(critic_loss="l1")
    with pytest.raises(ValueError):
        paper_sac(huber_delta=0.0)


@pytest.mark.parametrize("target_entropy, direction", [(-6.0, -1), (4.0, +1)])
def test_alpha_moves_toward_target_entropy(target_entropy, direction):
    agent = filled_agent(cfg=paper_sac(target_entropy=target_entropy), seed=2)
    stats = agent.update(1)
    entropy = stats["entropy"]
    assert (entropy - target_entropy) * direction < 0  # entropy on the other side of the target
    alphas = [agent.alpha]
    for _ in range(4):
        agent.update(10)
        alphas.append(agent.alpha)
    steps = np.diff([1.0, *alphas])
    if direction < 0:  # entropy above target -> alpha decreases
        assert np.all(steps < 0), alphas
    else:  # entropy below target -> alpha increases
        assert np.all(steps > 0), alphas


def test_run_episodes_stores_sent_action_and_sums_parts():
    agent = SACAgent(D, LOW, HIGH, paper_sac(), seed=0)
    env = ToyEnv(length=5)
    stats = run_episodes(agent, env, 3, np.random.default_rng(0))
    assert len(stats) == 3 and all(s.steps == 5 and s.terminated for s in stats)
    assert len(agent.buffer) == 15
    for s in stats:
        assert s.reward == pytest.approx(s.reward_price + s.reward_anxiety + s.reward_departure)
        assert s.reward_departure == -1.0
    sd = agent.buffer.state_dict()
    np.testing.assert_array_equal(sd["terminated"], np.tile([0, 0, 0, 0, 1], 3))
    assert np.all((sd["action"] >= LOW) & (sd["action"] <= HIGH))
    # rewards stored are -100 (a - 0.1)^2 (+ -1 on the last step) of the stored action
    np.testing.assert_allclose(sd["reward"], -1000 * (sd["action"][:, 0] - 0.1) ** 2 - sd["terminated"], rtol=1e-5)
    # next_obs of step k is obs of step k+1 within an episode
    np.testing.assert_array_equal(sd["next_obs"][:4], sd["obs"][1:5])
    n = len(agent.buffer)
    run_episodes(agent, env, 2, np.random.default_rng(0), deterministic=True, store=False)
    assert len(agent.buffer) == n

    r = train_round(SACAgent(D, LOW, HIGH, paper_sac(), seed=0), env, 2, np.random.default_rng(0))
    assert set(r) >= {"reward", "reward_price", "reward_anxiety", "reward_departure", "steps", "critic_loss",
                      "actor_loss", "alpha", "num_examples"}
    assert r["steps"] == 5 and r["num_examples"] == 10 and r["updates"] == 0  # below learning_starts
    assert r["critic_loss"] == 0.0 and r["alpha"] == 1.0


def test_learns_toy_target_action():
    """Short training on ToyEnv (reward -1000 (a - 0.1)^2): the deterministic action approaches 0.1."""
    agent = SACAgent(D, LOW, HIGH, paper_sac(learning_starts=64, batch_size=64), seed=0)
    env, rng = ToyEnv(), np.random.default_rng(0)
    for _ in range(25):
        train_round(agent, env, 4, rng)
    a = agent.act(np.random.default_rng(1).normal(size=(50, D)).astype(np.float32), deterministic=True)
    assert abs(float(a.mean()) - 0.1) < 0.04, float(a.mean())


# ----------------------------------------------------------------------------- the real environment
@pytest.mark.parametrize("critic", ["q", "post_decision"])
def test_policy_charges_more_in_cheap_night_than_expensive_evening(critic):
    """One home plug-in from 18:00 to 08:00, evening $120/MWh, night $15/MWh: after a short budget
    the trained (deterministic) policy charges more in the cheap hours than in the expensive ones
    (the paper's critic, and the post-decision one)."""
    from fedcharge.env import EVChargingEnv, Session
    from fedcharge.learner.post_decision import PostDecisionModel

    cfg = paper_config()
    n = cfg.prices.history_h
    hours = np.arange(18 - n, 18 + 14) % 24  # history + session, hour of day
    prices = np.where((hours >= 17) & (hours < 23), 120.0, 15.0)  # expensive 17-23, cheap otherwise
    session = Session(arrival_h=18, departure_h=32, anxious_h=30, soc_arrival=0.3, soc_departure=0.9,
                      d2=9.0, prices_usd_per_mwh=prices)

    class One:
        prices = None

        def sample(self, rng):
            return session

    env = EVChargingEnv(cfg, One(), price_mean_usd_per_mwh=40.0, price_std_usd_per_mwh=40.0)
    obs_dim = env.observation_space.shape[0]
    cfg.sac.critic = critic
    agent = SACAgent(obs_dim, cfg.battery.a_min, cfg.battery.a_max, cfg.sac, seed=0,
                     post_decision=PostDecisionModel.for_env(env))
    rng = np.random.default_rng(0)
    for _ in range(30):  # 60 sessions, 840 steps and updates
        train_round(agent, env, 2, rng)

    obs, _ = env.reset(options={"session": session})
    applied, price = [], []
    done = False
    while not done:
        obs, _r, done, _tr, info = env.step(agent.act(obs, deterministic=True))
        applied.append(info["action_applied"])
        price.append(info["price_usd_per_mwh"])
    applied, price = np.array(applied), np.array(price)
    cheap, dear = applied[price < 50].mean(), applied[price > 50].mean()
    assert cheap > dear + 0.05, (applied.round(3), price)
    assert math.isfinite(cheap)


# ----------------------------------------------------------------------------- the compiled update
def test_steps_split_between_calls_equal_one_call():
    """The update's key is part of the state: 30 + 20 gradient steps give exactly the 50 of one call."""
    a, b = filled_agent(seed=8), filled_agent(seed=8)
    a.update(30)
    a.update(20)
    b.update(50)
    assert a.num_updates == b.num_updates == 50
    assert_same(all_state_tensors(a), all_state_tensors(b))


def test_acting_samples_the_same_action_as_the_training_forward():
    """The acting program (no log-probability) gives the action of the update's forward for the same noise."""
    agent = SACAgent(D, LOW, HIGH, paper_sac(actor_hidden=[16, 16]), seed=3)
    obs = np.random.default_rng(3).normal(size=(64, D)).astype(np.float32)
    hp = agent.hyper
    key = agent.act_key
    sent, _ = act_sample(agent.state.actor, key, obs, hp.actor, agent.spec.obs_transform, hp.obs_clip)
    noise = jax.random.normal(jax.random.split(key)[1], (64, 1))
    forward, _ = actor_sample(agent.state.actor, jnp.asarray(obs), noise, hp.actor)
    np.testing.assert_allclose(np.asarray(sent), np.asarray(forward), rtol=0, atol=1e-7)
    np.testing.assert_allclose(agent.act(obs), np.clip(np.asarray(forward), LOW, HIGH), rtol=0, atol=1e-7)


def test_a_state_of_the_pytorch_learner_is_one_clear_error(tmp_path):
    """fedcharge 0.1 saved agents with torch.save (a zip holding data.pkl): refused, saying what wrote it."""
    old = tmp_path / "agent_0_r0003.pt"
    with zipfile.ZipFile(old, "w") as z:
        z.writestr("agent_0_r0003/data.pkl", b"\x80\x02}q\x00.")
        z.writestr("agent_0_r0003/version", b"3\n")
    with pytest.raises(LegacyStateError, match="fedcharge 0.1's PyTorch learner"):
        SACAgent.load(old)
    with pytest.raises(ValueError, match="not a fedcharge agent state"):
        SACAgent.load(io.BytesIO(b"not a zip"))


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs Linux and two CPUs to tell one compute thread from several")
def test_one_compute_thread_per_process_as_num_threads_says():
    """``sac.num_threads: 1``: XLA's CPU pool of a fresh process has one compute thread (None: one per CPU),
    and the process may still run on every CPU it had."""
    import subprocess
    import sys

    code = ("import os, sys; from fedcharge.learner.runtime import start, compute_threads; "
            "start(None if sys.argv[1] == 'none' else int(sys.argv[1])); import jax.numpy as jnp; "
            "(jnp.ones((64, 64)) @ jnp.ones((64, 64))).block_until_ready(); "
            "print(compute_threads(), len(os.sched_getaffinity(0)))")
    cpus = len(os.sched_getaffinity(0))
    for n, want in (("1", 1), ("none", cpus)):
        out = subprocess.run([sys.executable, "-c", code, n], capture_output=True, text=True, check=True).stdout
        assert out.split() == [str(want), str(cpus)], (n, out)


def test_act_rows_is_each_agents_own_deterministic_action_bit_for_bit():
    """Three agents with the same actor weights and different action boxes (a fleet's EVs under one global model):
    act_rows gives, in one call, exactly what each agent's own act(obs, deterministic=True) gives its row, also
    at the boxes' edges."""
    cfg = paper_sac()
    agents = [SACAgent(7, lo, hi, cfg, seed=3) for lo, hi in ((-0.2, 0.2), (-0.1, 0.25), (-0.07, 0.07))]
    for a in agents[1:]:
        a.set_weights(agents[0].get_weights())
    obs = np.random.default_rng(0).normal(scale=3.0, size=(3, 7)).astype(np.float32)
    obs[2] *= 50.0  # far out: the squashed mean sits at the box's edge
    got = agents[0].act_rows(obs, agents)
    want = np.array([a.act(o, deterministic=True)[0] for a, o in zip(agents, obs)], dtype=np.float32)
    assert got.dtype == np.float32 and np.array_equal(got, want), (got, want)
    assert -0.07 <= got[2] <= 0.07 and got[0] != got[1]
    with pytest.raises(ValueError, match=r"obs must have shape \(3, 7\)"):
        agents[0].act_rows(obs[:2], agents)
