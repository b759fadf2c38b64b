"""How fast can one SAC update be on this CPU? Figures, not a test.

    python benchmarks/update_floor.py                 # 1 torch thread, paper networks, batch 128
    python benchmarks/update_floor.py --updates 2000

Times, in ms per SAC update on the paper's networks (actor 4 x 128, twin critics 3 x 128, obs 29,
batch 128, plain critic Q(s, a)), side by side in one run:

1. ``matmul only``: the update's matrix products alone, at their exact shapes (per update: the
   target's actor and twin-critic forwards; the critics' forward and backward; the actor's
   forward, the critics' forward and their backward into the action, the actor's backward) and
   nothing else: a floor no implementation of this update on this CPU goes below.
2. ``hand-written``: the whole update (the same five steps as ``SACAgent._update_step``) with
   every gradient written out by hand and no autograd: preallocated nothing, but no graph, no
   autograd engine, no ``nn.Module`` calls; one fused Adam kernel per optimiser. Its gradients are
   checked against autograd's on one batch before it is timed.
3. ``fedcharge``: ``SACAgent.update`` (batch sampling included), as in train_throughput.py.
4. ``SB3``: Stable-Baselines3's ``SAC.train``, same networks (train_throughput.py's worker), with
   flush-denormal set (the like-for-like row) and without.

Then what 4x and 3x SB3 would need (ms per update) against rows 1 and 2.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import torch
import torch.nn.functional as F
from torch import Tensor

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_throughput import A_HIGH, A_LOW, OBS_DIM, _fill, _run_worker  # noqa: E402

B, GAMMA, TAU, LOG_STD = 128, 0.99, 0.005, (-20.0, 2.0)
SCALE, BIAS = (A_HIGH - A_LOW) / 2, (A_HIGH + A_LOW) / 2
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
relu_grad = torch.ops.aten.threshold_backward


class HandWrittenSAC:
    """The SAC update of fedcharge's learner (plain critic), gradients by hand. Weights taken from
    an :class:`~fedcharge.learner.SACAgent` (actor layers as (out, in), the critic stack as (2, in, out))."""

    def __init__(self, agent) -> None:
        a = agent.actor
        heads_w = torch.cat([a.mu.weight, a.log_std.weight]).detach().clone()
        heads_b = torch.cat([a.mu.bias, a.log_std.bias]).detach().clone()
        self.aw = [m.weight.detach().clone() for m in a._linears] + [heads_w]
        self.ab = [m.bias.detach().clone() for m in a._linears] + [heads_b]
        self.cw = [w.detach().clone() for w, _ in agent.critic._layers]
        self.cb = [b.detach().clone() for _, b in agent.critic._layers]
        self.tw, self.tb = [w.clone() for w in self.cw], [b.clone() for b in self.cb]
        self.log_alpha = agent.log_alpha.detach().clone()
        self.target_entropy = -1.0
        self.opt = {k: self._adam_state(ps) for k, ps in
                    (("actor", self.aw + self.ab), ("critic", self.cw + self.cb), ("alpha", [self.log_alpha]))}
        self.lr = {"actor": agent.cfg.lr_actor, "critic": agent.cfg.lr_critic, "alpha": agent.cfg.lr_alpha}

    @staticmethod
    def _adam_state(ps: list[Tensor]) -> SimpleNamespace:
        return SimpleNamespace(params=ps, m=[torch.zeros_like(p) for p in ps], v=[torch.zeros_like(p) for p in ps],
                               steps=[torch.zeros((), dtype=torch.float32) for _ in ps])

    def _adam(self, name: str, grads: list[Tensor]) -> None:
        s = self.opt[name]
        torch._foreach_add_(s.steps, 1)
        torch._fused_adam_(s.params, grads, s.m, s.v, [], s.steps, amsgrad=False, lr=self.lr[name], beta1=0.9,
                           beta2=0.999, weight_decay=0.0, eps=1e-8, maximize=False, grad_scale=None, found_inf=None)

    # ------------------------------------------------------------------ networks, forward and backward
    def actor_forward(self, obs: Tensor, noise: Tensor):
        hs, h = [obs], obs
        for w, b in zip(self.aw[:-1], self.ab[:-1]):
            h = torch.addmm(b, h, w.t()).relu_()
            hs.append(h)
        out = torch.addmm(self.ab[-1], h, self.aw[-1].t())
        mu, raw = out[:, :1], out[:, 1:]
        log_std = raw.clamp(*LOG_STD)
        std = log_std.exp()
        u = mu + std * noise
        t = torch.tanh(u)
        log_prob = -0.5 * noise.square() - log_std - _HALF_LOG_2PI - 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        return t * SCALE + BIAS, log_prob, (hs, raw, std, u, t, noise)

    def actor_backward(self, g_action: Tensor, g_log_prob: Tensor, cache) -> list[Tensor]:
        hs, raw, std, u, t, noise = cache
        g_u = g_action * SCALE * (1.0 - t * t) + g_log_prob * (2.0 - 4.0 * torch.sigmoid(-2.0 * u))
        g_ls = (g_u * std * noise - g_log_prob) * ((raw >= LOG_STD[0]) & (raw <= LOG_STD[1]))
        g = torch.cat([g_u, g_ls], dim=1)
        gw, gb = [None] * len(self.aw), [None] * len(self.ab)
        for li in range(len(self.aw) - 1, -1, -1):
            gw[li], gb[li] = g.t().mm(hs[li]), g.sum(0)
            if li > 0:
                g = relu_grad(g.mm(self.aw[li]), hs[li], 0)
        return gw + gb

    @staticmethod
    def critic_forward(x: Tensor, ws: list[Tensor], bs: list[Tensor]):
        h = x.unsqueeze(0).expand(2, -1, -1)
        hs = [h]
        for li, (w, b) in enumerate(zip(ws, bs)):
            h = torch.baddbmm(b, h, w)
            if li < len(ws) - 1:
                h = h.relu_()
                hs.append(h)
        return h, hs

    def critic_backward(self, g: Tensor, hs: list[Tensor], weights: bool) -> tuple[list[Tensor], Tensor | None]:
        gw, gb, gx = [None] * len(self.cw), [None] * len(self.cw), None
        for li in range(len(self.cw) - 1, -1, -1):
            if weights:
                gw[li], gb[li] = torch.bmm(hs[li].transpose(1, 2), g), g.sum(1, keepdim=True)
            if li > 0:
                g = relu_grad(torch.bmm(g, self.cw[li].transpose(1, 2)), hs[li], 0)
            elif not weights:
                gx = torch.bmm(g, self.cw[0].transpose(1, 2)).sum(0)
        return gw + gb, gx

    # ------------------------------------------------------------------ the update, in SACAgent's order
    def critic_grads(self, obs, action, reward, next_obs, done, noise_next):
        alpha = self.log_alpha.exp()
        next_action, next_log_prob, _ = self.actor_forward(next_obs, noise_next)
        q_next, _ = self.critic_forward(torch.cat([next_obs, next_action], 1), self.tw, self.tb)
        y = reward + GAMMA * (1.0 - done) * (q_next.amin(0) - alpha * next_log_prob)
        q, hs = self.critic_forward(torch.cat([obs, action], 1), self.cw, self.cb)
        err = q - y
        grads, _ = self.critic_backward(err * (2.0 / B), hs, weights=True)
        return err.square().mean(dim=(1, 2)).sum(), grads

    def actor_grads(self, obs, noise_now):
        alpha = self.log_alpha.exp()
        action, log_prob, cache = self.actor_forward(obs, noise_now)
        q, hs = self.critic_forward(torch.cat([obs, action], 1), self.cw, self.cb)
        q_min, which = q.min(0)
        g_q = torch.zeros_like(q).scatter_(0, which.unsqueeze(0), -1.0 / B)
        _, g_x = self.critic_backward(g_q, hs, weights=False)
        grads = self.actor_backward(g_x[:, OBS_DIM:], torch.full_like(log_prob, float(alpha) / B), cache)
        return (alpha * log_prob - q_min).mean(), log_prob, grads

    def update(self, obs, action, reward, next_obs, done, noise_next, noise_now) -> Tensor:
        critic_loss, g = self.critic_grads(obs, action, reward, next_obs, done, noise_next)
        self._adam("critic", g)
        actor_loss, log_prob, g = self.actor_grads(obs, noise_now)
        self._adam("actor", g)
        self._adam("alpha", [-(log_prob + self.target_entropy).mean().reshape(())])
        torch._foreach_lerp_(self.tw + self.tb, self.cw + self.cb, TAU)
        return torch.stack([critic_loss, actor_loss])

    # ------------------------------------------------------------------ gradient check against autograd
    def check_against_autograd(self, batch) -> float:
        """Largest relative difference between the hand-written gradients and autograd's on ``batch``."""
        obs, action, reward, next_obs, done, n1, n2 = batch
        _, g_critic = self.critic_grads(obs, action, reward, next_obs, done, n1)
        _, _, g_actor = self.actor_grads(obs, n2)
        leaf = lambda ts: [t.clone().requires_grad_(True) for t in ts]  # noqa: E731
        cw, cb, aw, ab = leaf(self.cw), leaf(self.cb), leaf(self.aw), leaf(self.ab)
        alpha = self.log_alpha.exp()

        def actor(x, noise):
            h = x
            for w, b in zip(aw[:-1], ab[:-1]):
                h = F.relu(F.linear(h, w, b))
            out = F.linear(h, aw[-1], ab[-1])
            mu, ls = out[:, :1], out[:, 1:].clamp(*LOG_STD)
            u = mu + ls.exp() * noise
            eps = (u - mu) * torch.exp(-ls)
            lp = -0.5 * eps.square() - ls - _HALF_LOG_2PI - 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
            return torch.tanh(u) * SCALE + BIAS, lp

        def critic(x, ws, bs):
            h = x.unsqueeze(0).expand(2, -1, -1)
            for li, (w, b) in enumerate(zip(ws, bs)):
                h = torch.baddbmm(b, h, w)
                h = F.relu(h) if li < len(ws) - 1 else h
            return h

        with torch.no_grad():
            na, nlp = actor(next_obs, n1)
            y = reward + GAMMA * (1.0 - done) * (critic(torch.cat([next_obs, na], 1), self.tw, self.tb).amin(0)
                                                 - alpha * nlp)
        loss_c = (critic(torch.cat([obs, action], 1), cw, cb) - y).square().mean(dim=(1, 2)).sum()
        ref_c = torch.autograd.grad(loss_c, cw + cb)
        a, lp = actor(obs, n2)
        loss_a = (alpha * lp - critic(torch.cat([obs, a], 1), cw, cb).amin(0)).mean()
        ref_a = torch.autograd.grad(loss_a, aw + ab)
        worst = 0.0
        for mine, ref in zip(list(g_critic) + list(g_actor), list(ref_c) + list(ref_a)):
            worst = max(worst, float((mine - ref).abs().max() / ref.abs().max().clamp_min(1e-12)))
        return worst


def _timed(fn, n: int, repeats: int) -> float:
    """Median ms per call of ``fn(i)`` over ``repeats`` runs of ``n`` calls."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(n):
            fn(i)
        out.append((time.perf_counter() - t0) / n * 1e3)
    return statistics.median(out)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--updates", type=int, default=1000, help="updates per timed repeat")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--warmup", type=int, default=1500)
    p.add_argument("--fill", type=int, default=10_000)
    p.add_argument("--no-sb3", action="store_true", help="skip the SB3 rows")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    from fedcharge.config import SACConfig
    from fedcharge.learner import SACAgent

    agent = SACAgent(OBS_DIM, A_LOW, A_HIGH, SACConfig(), seed=0)
    d = _fill(args.fill)
    agent.buffer.add_batch(d["obs"], d["action"], d["reward"], d["next_obs"], d["terminated"])
    agent.update(args.warmup)
    hand = HandWrittenSAC(agent)
    rows = agent.buffer.sample_rows(64, B)
    f = agent.buffer.split(rows)
    noise = torch.randn(64, 2, B, 1)
    batches = [(f["obs"][i], f["action"][i], f["reward"][i], f["next_obs"][i], f["terminated"][i],
                noise[i, 0], noise[i, 1]) for i in range(64)]
    err = hand.check_against_autograd(batches[0])
    print(f"== one SAC update, paper networks, batch {B}, 1 thread (ms per update, median of {args.repeats} x "
          f"{args.updates})")
    print(f"  hand-written gradients vs autograd: largest relative difference {err:.1e}")
    if err > 1e-4:
        raise SystemExit("the hand-written gradients do not match autograd's: its timing would mean nothing")
    for i in range(args.warmup // 3):
        hand.update(*batches[i % 64])

    # the update's matrix products alone, at their shapes (row 1)
    x_a, x_c = torch.randn(B, OBS_DIM), torch.randn(B, OBS_DIM + 1)
    h, h2, g1, g2 = torch.randn(B, 128), torch.randn(2, B, 128), torch.randn(B, 2), torch.randn(2, B, 1)
    aw, cw = hand.aw, hand.cw

    def matmuls(_: int) -> None:
        for _pass in range(2):  # actor forwards: s' (target) and s (actor loss)
            torch.addmm(hand.ab[0], x_a, aw[0].t())
            for li in (1, 2, 3):
                torch.addmm(hand.ab[li], h, aw[li].t())
            torch.addmm(hand.ab[4], h, aw[4].t())
        x2 = x_c.unsqueeze(0).expand(2, -1, -1)
        for _pass in range(3):  # critic forwards: target, critic loss, actor loss
            torch.baddbmm(hand.cb[0], x2, cw[0])
            for li in (1, 2):
                torch.baddbmm(hand.cb[li], h2, cw[li])
            torch.baddbmm(hand.cb[3], h2, cw[3])
        for li in (3, 2, 1, 0):  # critic backward, weights (critic loss)
            torch.bmm(h2.transpose(1, 2) if li else x2.transpose(1, 2), g2 if li == 3 else h2)
        for _pass in range(2):  # critic backward into the input: critic loss (layers 3..1), actor loss (3..0)
            torch.bmm(g2, cw[3].transpose(1, 2))
            for li in (2, 1):
                torch.bmm(h2, cw[li].transpose(1, 2))
        torch.bmm(h2, cw[0].transpose(1, 2))
        g1.t().mm(h)  # actor backward: heads, then the trunk
        g1.mm(aw[4])
        for li in (3, 2, 1):
            h.t().mm(h)
            h.mm(aw[li])
        h.t().mm(x_a)

    t_mm = _timed(matmuls, args.updates, args.repeats)
    t_hand = _timed(lambda i: hand.update(*batches[i % 64]), args.updates, args.repeats)
    t_fc = statistics.median([1e3 / r for r in [_rate(agent, args.updates) for _ in range(args.repeats)]])
    print(f"  1. matmul only        {t_mm:6.2f} ms")
    print(f"  2. hand-written       {t_hand:6.2f} ms   (no autograd, no modules)")
    print(f"  3. fedcharge          {t_fc:6.2f} ms   (SACAgent.update)")
    if args.no_sb3:
        return
    ns = argparse.Namespace(updates=args.updates // 2, repeats=args.repeats, warmup=args.warmup, fill=args.fill)
    sb3 = 1e3 / statistics.median(_run_worker("sb3", 1, ns))
    sb3_ftz = 1e3 / statistics.median(_run_worker("sb3-ftz", 1, ns))
    print(f"  4. SB3                {sb3:6.2f} ms   (with flush-denormal: {sb3_ftz:.2f} ms)")
    print(f"  4x SB3 needs <= {sb3 / 4:.2f} ms, 3x SB3 with flush-denormal <= {sb3_ftz / 3:.2f} ms per update")
    for name, t in (("matmul only", t_mm), ("hand-written", t_hand), ("fedcharge", t_fc)):
        print(f"  {name:<13} = {sb3 / t:.2f}x SB3, {sb3_ftz / t:.2f}x SB3 with flush-denormal")


def _rate(agent, n: int) -> float:
    t0 = time.perf_counter()
    agent.update(n)
    return n / (time.perf_counter() - t0)


if __name__ == "__main__":
    main()
