"""The SAC update (docs/model.md §5) as pure JAX functions, compiled once into one XLA program.

One gradient step (:func:`sac_step`) reads top to bottom in CleanRL's order (the paper's Algorithm 1
lists the temperature and the actor before the critics; docs/model.md §5):

1. critic target  y = r + gamma (1 - done) (min_k Qbar_k(s', a') - alpha log pi(a'|s')),  a' ~ pi(.|s')
2. critic loss    sum_k MSE(Q_k(s, a), y)  (or Huber, ``critic_loss: huber``) -> critic Adam step
3. actor loss     mean(alpha log pi(a~|s) - min_k Q_k(s, a~)),  a~ ~ pi(.|s) -> actor Adam step
4. temperature    -mean(log_alpha (log pi(a~|s) + target_entropy)), log pi held fixed -> alpha Adam step
5. Polyak         Qbar <- Qbar + tau (Q - Qbar)

With ``sac.critic: post_decision`` every Q_k above is r(s, a) + (1 - last) W_k(post(s, a)): the
step's reward and post-decision state are computed exactly (:mod:`fedcharge.learner.post_decision`,
the MDP's own formulas) and the networks W_k learn only what follows; the five steps are the same.

:func:`update_many` runs ``n`` such steps inside one compiled loop (``jax.lax.fori_loop``): each
step splits the state's PRNG key, draws its batch indices (uniform over the buffer's filled rows)
and its policy noise from it, and gathers the rows from the buffer's storage. Everything an update
needs is in :class:`TrainState` (networks, targets, temperature, the three Adam states, the key),
so the same state fed the same buffer gives the same result bit for bit, however the steps are
split between calls. What shapes the program (:class:`UpdateSpec`: sizes, the critic's and the
loss's kind) is a static argument; every number (:class:`Hyper`: learning rates, gamma, tau, the
action box, the MDP's constants of the post-decision critic) is an argument like the state, so one
compilation serves every agent of a fleet whatever its battery and charger, per process (and none
at all with the persistent compilation cache, :mod:`fedcharge.learner.runtime`).
"""

from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from fedcharge.learner.networks import ActorSpec, Critics, Params, actor_mean_action, actor_sample, twin_critic
from fedcharge.learner.post_decision import PostDecisionBatch, PostDecisionModel, Prepared, replace_columns

ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8


class UpdateSpec(NamedTuple):
    """What shapes the compiled program (hashable; a static argument)."""

    obs_dim: int
    batch_size: int
    obs_transform: str  #: none | symlog | clip
    critic_loss: str  #: mse | huber
    soc_index: int | None  #: the post-decision critic's column of SoC_t; None: the plain critic Q_k(s, a)


class Hyper(NamedTuple):
    """The update's numbers (a pytree: traced, so agents that differ only in these share one program)."""

    actor: ActorSpec
    gamma: float
    tau: float
    target_entropy: float
    lr_actor: float
    lr_critic: float
    lr_alpha: float
    reward_scale: float
    obs_clip: float
    huber_delta: float
    post_decision: PostDecisionModel | None  #: the known part of the step (None: the plain critic)


class TrainState(NamedTuple):
    """Everything the update changes: a pytree of jax arrays."""

    actor: Params
    critic: Critics
    critic_target: Critics
    log_alpha: jax.Array  #: () float32
    actor_opt: Any  #: optax Adam state of the actor
    critic_opt: Any
    alpha_opt: Any
    key: jax.Array  #: (2,) uint32 PRNG key of the batch indices and the policy noise


class Batch(NamedTuple):
    """A batch of transitions as the update reads them (raw observations; shapes (B, .))."""

    obs: jax.Array  #: (B, D)
    action: jax.Array  #: (B, 1) the action sent
    reward: jax.Array  #: (B, 1)
    next_obs: jax.Array  #: (B, D)
    terminated: jax.Array  #: (B, 1) 1.0 where the EV departed


def adam(lr: float) -> optax.GradientTransformation:
    """Adam with betas (0.9, 0.999), eps 1e-8 (PyTorch's defaults, as SAC uses them)."""
    return optax.adam(lr, b1=ADAM_BETAS[0], b2=ADAM_BETAS[1], eps=ADAM_EPS)


@jax.jit
def init_opt_states(actor: Params, critic: Critics, log_alpha: jax.Array) -> tuple[Any, Any, Any]:
    """Fresh Adam states of the actor, the critics and the temperature (zero moments and counts:
    the learning rate is not part of a state)."""
    return adam(0.0).init(actor), adam(0.0).init(critic), adam(0.0).init(log_alpha)


# ---------------------------------------------------------------------------- inputs
def transform_obs(obs: jax.Array, kind: str, clip: float) -> jax.Array:
    """The observation the networks see (``sac.obs_transform`` ``kind``: none, the paper's identity;
    symlog, sign(x) log(1 + |x|); clip, to +-``clip``). Stateless, so an agent rebuilt from the
    config applies the same transform; the buffer keeps raw observations."""
    if kind == "symlog":
        return jnp.sign(obs) * jnp.log1p(jnp.abs(obs))
    if kind == "clip":
        return jnp.clip(obs, -clip, clip)
    return obs


def obs_in(obs: jax.Array, spec: UpdateSpec, hp: Hyper) -> jax.Array:
    """:func:`transform_obs` with the agent's settings."""
    return transform_obs(obs, spec.obs_transform, hp.obs_clip)


def q_values(critic: Critics, o_in: jax.Array, action: jax.Array, spec: UpdateSpec, hp: Hyper,
             prepared: Prepared | None = None, stepped: tuple[jax.Array, jax.Array] | None = None) -> jax.Array:
    """Q_k(s, a) of every critic member, (K, B, 1); ``o_in`` (B, D) is the transformed observation
    (:func:`obs_in`), ``action`` (B, 1).

    Plain critic (``sac.critic: q``, the paper): the network of (s || a). ``post_decision``:
    r(s, a) + (1 - last) W_k(post(s, a)) with ``prepared`` the action-independent part of the
    step (:meth:`PostDecisionModel.prepare` of the raw observation) and ``stepped`` (reward, SoC')
    the step itself when already computed.
    """
    model, i = hp.post_decision, spec.soc_index
    if model is None or i is None:
        return twin_critic(critic, jnp.concatenate([o_in, action], axis=-1))
    assert prepared is not None, "the post-decision critic needs the prepared step"
    reward, soc_next = stepped if stepped is not None else model.step(prepared, action)
    # the post-decision state: SoC_t (and what the state derives from it) at SoC_{t+1}
    post = {j: obs_in(col, spec, hp) for j, col in model.post_columns(prepared, soc_next).items()}
    post_in = replace_columns(o_in, post)
    return reward[None] + (1.0 - prepared.last)[None] * twin_critic(critic, post_in)


def regression_loss(q: jax.Array, y: jax.Array, spec: UpdateSpec, hp: Hyper) -> jax.Array:
    """Elementwise critic loss, q (K, B, 1) against y (B, 1): (q - y)^2 (mse), or Huber with delta
    d of e = q - y: e^2 / 2 for |e| <= d, d (|e| - d / 2) beyond."""
    if spec.critic_loss == "huber":
        return optax.huber_loss(q, jnp.broadcast_to(y, q.shape), delta=hp.huber_delta)
    return jnp.square(q - y)


# ---------------------------------------------------------------------------- one gradient step
def sac_step(state: TrainState, batch: Batch, noise_next: jax.Array, noise_now: jax.Array, spec: UpdateSpec,
             hp: Hyper, post: PostDecisionBatch | None = None) -> tuple[TrainState, jax.Array]:
    """One SAC gradient step on a batch, in the order of the module docstring.

    ``noise_next`` / ``noise_now`` (B, 1): eps ~ N(0, 1) of a' ~ pi(.|s') and of a~ ~ pi(.|s);
    ``post``: the post-decision critic's known part of the batch's steps. Returns the new state and
    ``[critic_loss, actor_loss, alpha, entropy]`` (4,), entropy = -mean log pi(a~|s).
    """
    o, no = obs_in(batch.obs, spec, hp), obs_in(batch.next_obs, spec, hp)
    reward = batch.reward * hp.reward_scale
    alpha = jnp.exp(state.log_alpha)
    now, nxt, stored = (post.now, post.next, post.stored) if post is not None else (None, None, None)

    # (1) critic target, no gradient
    next_action, next_log_prob = actor_sample(state.actor, no, noise_next, hp.actor)
    q_next = jnp.min(q_values(state.critic_target, no, next_action, spec, hp, nxt), axis=0)  # min_k Qbar_k
    y = jax.lax.stop_gradient(reward + hp.gamma * (1.0 - batch.terminated) * (q_next - alpha * next_log_prob))

    # (2) critic loss: MSE(Q1, y) + MSE(Q2, y)  (Huber instead of MSE with critic_loss=huber)
    def critic_loss_fn(critic: Critics) -> jax.Array:
        q = q_values(critic, o, batch.action, spec, hp, now, stored)  # (K, B, 1)
        return jnp.sum(jnp.mean(regression_loss(q, y, spec, hp), axis=(1, 2)))

    critic_loss, critic_grads = jax.value_and_grad(critic_loss_fn)(state.critic)
    updates, critic_opt = adam(hp.lr_critic).update(critic_grads, state.critic_opt)
    critic = optax.apply_updates(state.critic, updates)

    # (3) actor loss against the critics just updated, gradient into the actor's parameters only
    def actor_loss_fn(actor: Params) -> tuple[jax.Array, jax.Array]:
        new_action, log_prob = actor_sample(actor, o, noise_now, hp.actor)
        q_pi = jnp.min(q_values(critic, o, new_action, spec, hp, now), axis=0)
        return jnp.mean(alpha * log_prob - q_pi), log_prob

    (actor_loss, log_prob), actor_grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(state.actor)
    updates, actor_opt = adam(hp.lr_actor).update(actor_grads, state.actor_opt)
    actor = optax.apply_updates(state.actor, updates)

    # (4) temperature
    log_prob = jax.lax.stop_gradient(log_prob)
    alpha_grad = jax.grad(lambda la: -jnp.mean(la * (log_prob + hp.target_entropy)))(state.log_alpha)
    updates, alpha_opt = adam(hp.lr_alpha).update(alpha_grad, state.alpha_opt)
    log_alpha = optax.apply_updates(state.log_alpha, updates)

    # (5) Polyak averaging of the target critics
    critic_target = jax.tree.map(lambda t, c: t + hp.tau * (c - t), state.critic_target, critic)

    new = TrainState(actor, critic, critic_target, log_alpha, actor_opt, critic_opt, alpha_opt, state.key)
    return new, jnp.stack([critic_loss, actor_loss, alpha, -jnp.mean(log_prob)])


# ---------------------------------------------------------------------------- many steps, compiled
def draw_batch(key: jax.Array, data: jax.Array, size: jax.Array, spec: UpdateSpec
               ) -> tuple[Batch, jax.Array, jax.Array]:
    """A batch drawn uniformly with replacement from the first ``size`` rows of the buffer's
    storage ``data`` (capacity, 2 D + 3), and the step's policy noise, all from ``key``."""
    k_idx, k_noise = jax.random.split(key)
    rows = data[jax.random.randint(k_idx, (spec.batch_size,), 0, size)]
    d = spec.obs_dim
    batch = Batch(rows[:, :d], rows[:, d:d + 1], rows[:, d + 1:d + 2], rows[:, d + 2:2 * d + 2], rows[:, 2 * d + 2:])
    noise = jax.random.normal(k_noise, (2, spec.batch_size, 1))
    return batch, noise[0], noise[1]


@partial(jax.jit, static_argnames=("spec",), donate_argnames=("state",))
def update_many(state: TrainState, hp: Hyper, data: jax.Array, size: jax.Array, n: jax.Array, spec: UpdateSpec
                ) -> tuple[TrainState, jax.Array]:
    """``n`` gradient steps (a traced count: one program for any n) on batches of the buffer's
    storage ``data`` (its first ``size`` rows). Returns the new state and the sums over the steps
    of ``[critic_loss, actor_loss, alpha, entropy]``."""

    def body(_: Any, carry: tuple[TrainState, jax.Array]) -> tuple[TrainState, jax.Array]:
        st, total = carry
        key, k_step = jax.random.split(st.key)
        batch, noise_next, noise_now = draw_batch(k_step, data, size, spec)
        post = (PostDecisionBatch.for_batches(hp.post_decision, batch.obs, batch.action, batch.next_obs)
                if hp.post_decision is not None else None)
        st, stats = sac_step(st._replace(key=key), batch, noise_next, noise_now, spec, hp, post)
        return st, total + stats

    return jax.lax.fori_loop(0, n, body, (state, jnp.zeros(4, jnp.float32)))


# ---------------------------------------------------------------------------- acting
@partial(jax.jit, static_argnames=("obs_transform",))
def act_sample(actor: Params, key: jax.Array, obs: jax.Array, spec: ActorSpec, obs_transform: str, obs_clip: float
               ) -> tuple[jax.Array, jax.Array]:
    """A stochastic action for each raw observation (B, D) -> (B, 1), and the next acting key."""
    key, k = jax.random.split(key)
    o = transform_obs(obs, obs_transform, obs_clip)
    action, _ = actor_sample(actor, o, jax.random.normal(k, (obs.shape[0], 1)), spec)
    return action, key


@partial(jax.jit, static_argnames=("obs_transform",))
def act_mean(actor: Params, obs: jax.Array, spec: ActorSpec, obs_transform: str, obs_clip: float) -> jax.Array:
    """The deterministic action (the squashed mean) for each raw observation, (B, D) -> (B, 1)."""
    return actor_mean_action(actor, transform_obs(obs, obs_transform, obs_clip), spec)


@partial(jax.jit, static_argnames=("obs_transform",))
def act_mean_rows(actor: Params, obs: jax.Array, specs: ActorSpec, obs_transform: str, obs_clip: float) -> jax.Array:
    """:func:`act_mean` of each row on its own, in one compiled call: (B, D) -> (B,), ``specs`` the rows' action
    boxes (an ActorSpec of (B,) arrays). Row i is bit for bit what :func:`act_mean` gives it alone, which a batch's
    matrix products are not (XLA's kernels round by batch size)."""
    def one(row: tuple[jax.Array, ActorSpec]) -> jax.Array:
        o, spec = row
        return act_mean(actor, o[None, :], spec, obs_transform, obs_clip)[0, 0]

    return jax.lax.map(one, (obs, specs))

