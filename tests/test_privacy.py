"""Poisson client sampling and the accountant that credits it (federation.sampling: poisson, federation.dp)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from fedcharge.config import ConfigError
from fedcharge.federation.privacy import epsilon_after, new_accountant, privacy_event
from fedcharge.federation.sampling import fixed_denominator, poisson_sample, too_few
from fedcharge.rundir import RunDir
from helpers import paper_config_from


def test_poisson_sampling_asks_each_ev_with_probability_q_independently_and_reproducibly():
    """Over 4,000 rounds of 100 EVs at q = 0.1: every EV is asked in 10 % of the rounds (binomial 4-sigma band),
    a round's size has the binomial mean and variance (N q, N q (1 - q)), two EVs join independently, and a
    round's draw depends only on the seed and the round (a resumed run draws the same)."""
    nodes, q, rounds = list(range(1000, 1100)), 0.1, 4000
    picks = np.zeros((rounds, len(nodes)), dtype=bool)
    for r in range(rounds):
        s = poisson_sample(reversed(nodes), q, seed=7, server_round=r + 1)  # the order nodes are listed in: no matter
        picks[r, [n - 1000 for n in s]] = True
    freq = picks.mean(axis=0)
    band = 4 * np.sqrt(q * (1 - q) / rounds)
    assert np.all(np.abs(freq - q) < band), (freq.min(), freq.max())
    sizes = picks.sum(axis=1)
    assert sizes.mean() == pytest.approx(100 * q, abs=0.1)
    assert sizes.var() == pytest.approx(100 * q * (1 - q), rel=0.1)
    both = (picks[:, 0] & picks[:, 1]).mean()
    assert both == pytest.approx(q * q, abs=4 * np.sqrt(q * q / rounds))
    assert poisson_sample(nodes, q, 7, 12) == poisson_sample(nodes[::-1], q, 7, 12)
    assert poisson_sample(nodes, q, 7, 12) != poisson_sample(nodes, q, 7, 13)
    assert poisson_sample(nodes, q, 7, 12) != poisson_sample(nodes, q, 8, 12)
    assert too_few([], 1) and too_few([1, 2], 3) and not too_few([1, 2, 3], 3)


def test_the_fixed_denominator_mean_is_the_start_plus_the_updates_summed_over_the_expected_cohort():
    rng = np.random.default_rng(0)
    start = [rng.normal(size=(4, 3)).astype(np.float32), rng.normal(size=5).astype(np.float32)]
    clients = [[s + rng.normal(size=s.shape).astype(np.float32) for s in start] for _ in range(4)]
    mean = [np.mean([c[j] for c in clients], axis=0) for j in range(2)]
    got = fixed_denominator(mean, start, replies=4, expected=10)
    for j in range(2):
        want = start[j] + sum(c[j] - start[j] for c in clients) / 10
        assert got[j].dtype == np.float32 and np.allclose(got[j], want, atol=1e-6)
    assert all(np.allclose(g, m) for g, m in zip(fixed_denominator(mean, start, 10, 10), mean))


def _cfg(sampling: str, sigma: float, fraction: float = 0.1, size: int = 100, rounds: int = 80):
    return paper_config_from({"fleet": {"size": size}, "federation": {
        "sampling": sampling, "fraction_train": fraction, "num_rounds": rounds,
        "dp": {"enabled": True, "noise_multiplier": sigma, "clipping_norm": 0.05, "delta": 1e-5}}})


@pytest.mark.parametrize("sigma, eps_rdp", [(4.0, 0.96), (2.0, 2.3), (1.0, 7.2)])
def test_the_accountant_credits_poisson_sampling_and_agrees_with_dp_accountings_pld(sigma, eps_rdp):
    """100 EVs, q = 0.1, 80 rounds, delta 1e-5: Flower's RDP accountant under Poisson sampling gives
    epsilon 0.96 / 2.3 / 7.2 at sigma 4 / 2 / 1; dp-accounting's PLD accountant, the tighter bound, on the same
    sampled Gaussian mechanism lands below it and within 25 %; without credit for the sampling (Flower's fixed
    cohort) sigma 4 spends 12.3; at q = 1 the Poisson account is exactly the unamplified one."""
    import dp_accounting
    from dp_accounting.pld import pld_privacy_accountant

    eps = epsilon_after(_cfg("poisson", sigma), 80)
    assert eps == pytest.approx(eps_rdp, abs=0.05)
    pld = pld_privacy_accountant.PLDAccountant()
    pld.compose(dp_accounting.PoissonSampledDpEvent(0.1, dp_accounting.GaussianDpEvent(sigma)), 80)
    eps_pld = pld.get_epsilon(1e-5)
    assert 0.75 * eps < eps_pld <= eps * 1.001, (eps_pld, eps)
    rdp = dp_accounting.rdp.RdpAccountant()  # the RDP backend itself, without Flower's wrapper
    rdp.compose(dp_accounting.PoissonSampledDpEvent(0.1, dp_accounting.GaussianDpEvent(sigma)), 80)
    assert rdp.get_epsilon(1e-5) == pytest.approx(eps, rel=1e-9)
    if sigma == 4.0:
        assert epsilon_after(_cfg("fixed", sigma), 80) == pytest.approx(12.3, abs=0.05)
    full_p, full_f = _cfg("poisson", sigma, fraction=1.0), _cfg("fixed", sigma, fraction=1.0)
    assert epsilon_after(full_p, 80) == pytest.approx(epsilon_after(full_f, 80), rel=1e-9)
    acc = new_accountant(_cfg("poisson", sigma))
    assert privacy_event(_cfg("poisson", sigma)).sample_size == 10 and acc.config.sampling_method.value == "poisson"


@pytest.mark.parametrize("data, fragment", [
    ({"fleet": {"size": 12}, "federation": {"sampling": "poisson", "fraction_train": 0.25, "min_train_nodes": 2}},
     "a Poisson round's size is random"),
    ({"fleet": {"size": 12}, "federation": {"sampling": "poisson", "fraction_train": 0.3, "dp": {"enabled": True}}},
     "expects 3.6 EVs a round"),
    ({"federation": {"sampling": "uniform"}}, "sampling"),
])
def test_poisson_settings_that_cannot_work_are_refused(data, fragment):
    with pytest.raises(ConfigError) as exc:
        paper_config_from(data)
    assert fragment in str(exc.value), str(exc.value)


def _fleet(rounds: int, sampling: str = "poisson", secagg: bool = False, size: int = 12, fraction: float = 0.25):
    return paper_config_from({
        "fleet": {"size": size, "capacity_kwh": [40.0, 100.0], "charger_kw": [7.2, 11.5]},
        "observation": {"charge_rate": True}, "prices": {"model_days": 45},
        "sac": {"learning_starts": 8, "batch_size": 8, "buffer_size": 2000},
        "federation": {"num_rounds": rounds, "eval_every": 0, "fraction_train": fraction, "sampling": sampling,
                       "dp": {"enabled": True, "noise_multiplier": 0.5, "clipping_norm": 0.4},
                       "secagg": {"enabled": secagg}},
    })


def _rows(path):
    with path.open() as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_a_poisson_sampled_private_fleet_releases_the_fixed_denominator_mean_plus_noise(tmp_path):
    """12 EVs, each asked with probability 0.25 a round (3 expected), DP sigma 0.5, C 0.4: the rounds ask the
    EVs poisson_sample draws for them; a round's released model is the global one plus the sum of its EVs'
    clipped updates over 3 (not over the EVs that came) plus Gaussian noise of std sigma C / 3; epsilon is the
    Poisson-credited account's, in rounds.csv and run.json, with the accountant, q, sigma, C and rounds."""
    from fedcharge.launch.training import train

    cfg, out = _fleet(4), tmp_path / "fleet"
    info = train(cfg, out, progress=False)
    assert info["status"] == "completed" and info["rounds_completed"] == 4 and info["failures_count"] == 0
    rounds = _rows(out / "rounds.csv")
    sizes = [len(r["agents"].split()) for r in rounds]
    # the draw's size depends on the seed and the round only (not on the node ids Flower gave the EVs)
    assert sizes == [len(poisson_sample(range(12), 0.25, cfg.federation.seed, k)) for k in range(1, 5)]
    assert len(set(sizes)) > 1  # a cohort of random size
    eps = [epsilon_after(cfg, k + 1) for k in range(4)]
    assert [float(r["epsilon"]) for r in rounds] == pytest.approx(eps, rel=1e-6)
    run = json.loads((out / "run.json").read_text())["privacy"]
    assert (run["sampling"], run["sampling_probability"], run["expected_clients_per_round"], run["rounds"]) == (
        "poisson", 0.25, 3, 4)
    assert run["noise_multiplier"] == 0.5 and run["clipping_norm"] == 0.4 and "RDP" in run["accountant"]
    assert run["spent"]["epsilon"] == pytest.approx(eps[-1], rel=1e-6) and run["spent"]["releases"] == 4
    assert eps[-1] < epsilon_after(_fleet(4, "fixed"), 4)  # the sampling's credit

    rd, flat = RunDir(out), lambda w: np.concatenate([w[k].ravel() for k in sorted(w)])
    r = max(k for k in range(2, 5) if sizes[k - 1] > 0)  # the last round that trained (not the first)
    g0, g1 = flat(rd.load_weights("global", round=r - 1)), flat(rd.load_weights("global", round=r))
    agents = sorted(map(int, rounds[r - 1]["agents"].split()))
    ups = [flat(rd.load_weights(a)) for a in agents if _last_round(rounds, a) == r]
    assert len(ups) == len(agents)  # each uploaded in that round and not since
    noise = g1 - (g0 + sum(u - g0 for u in ups) / 3)
    assert noise.std() == pytest.approx(0.5 * 0.4 / 3, rel=0.03) and abs(noise.mean()) < 0.01 * 0.5 * 0.4


@pytest.mark.slow
def test_under_poisson_sampling_an_ev_that_fails_its_round_counts_as_one_not_sampled(tmp_path):
    """6 EVs, each asked with probability 1, DP sigma 0.5, C 0.4, no SecAgg+ (Flower's Message API; the SecAgg+
    path: tests/test_deployment.py): EV 2 raises in round 2. Flower's DP wrapper would skip the round; under
    Poisson sampling it is released: round 1's model plus the other five EVs' clipped updates summed over the
    expected cohort 6, plus noise of std sigma C / 6, and accounted."""
    from faults import failing_client_app
    from fedcharge.launch.training import train

    cfg, out = _fleet(2, size=6, fraction=1.0), tmp_path / "fleet"
    info = train(cfg, out, progress=False, client_app=failing_client_app([(2, 2)]))
    assert info["status"] == "completed" and [(f["round"], f["agent"]) for f in info["failures"]] == [(2, 2)]
    rounds = _rows(out / "rounds.csv")
    assert [(r["ok"], r["failed"], r["aggregated"], r["agents"]) for r in rounds] == [
        ("6", "0", "1", "0 1 2 3 4 5"), ("5", "1", "1", "0 1 3 4 5")]
    assert info["privacy"]["spent"]["releases"] == 2
    rd, flat = RunDir(out), lambda w: np.concatenate([w[k].ravel() for k in sorted(w)])
    g1, g2 = flat(rd.load_weights("global", round=1)), flat(rd.load_weights("global", round=2))
    noise = g2 - (g1 + sum(flat(rd.load_weights(a)) - g1 for a in (0, 1, 3, 4, 5)) / 6)
    assert noise.std() == pytest.approx(0.5 * 0.4 / 6, rel=0.03) and abs(noise.mean()) < 0.01 * 0.5 * 0.4


def _last_round(rounds, agent: int) -> int:
    return max(int(r["round"]) for r in rounds if str(agent) in r["agents"].split())


@pytest.mark.slow
def test_under_secagg_a_poisson_round_too_small_to_unmask_asks_none_and_still_counts(tmp_path):
    """6 EVs under SecAgg+ and DP, each asked with probability 0.5 (3 expected): round 1 draws 2 EVs, too few
    for SecAgg+ (3): it asks none, keeps the global model and counts as a release; rounds 2 and 3 draw 5 and 3
    and train them; epsilon after 3 rounds is the Poisson account's of 3 releases."""
    from fedcharge.launch.training import train

    cfg = _fleet(3, secagg=True, size=6, fraction=0.5)
    draws = [len(poisson_sample(range(6), 0.5, cfg.federation.seed, k)) for k in (1, 2, 3)]
    assert draws == [2, 5, 3]  # the seed's draws this test is about
    info = train(cfg, tmp_path / "sa", progress=False)
    assert info["status"] == "completed" and info["rounds_completed"] == 3 and info["failures_count"] == 0
    rows = _rows(tmp_path / "sa" / "rounds.csv")
    assert [(r["ok"], r["failed"], r["aggregated"], len(r["agents"].split())) for r in rows] == [
        ("0", "0", "0", 0), ("5", "0", "1", 5), ("3", "0", "1", 3)]
    assert [float(r["epsilon"]) for r in rows] == pytest.approx([epsilon_after(cfg, k) for k in (1, 2, 3)], rel=1e-6)
    rd = RunDir(tmp_path / "sa")
    g0, g1 = rd.load_weights("global", round=0), rd.load_weights("global", round=1)
    assert all(np.array_equal(g0[k], g1[k]) for k in g0)
    assert info["privacy"]["spent"]["releases"] == 3


def test_train_warns_of_dp_noise_above_the_measured_working_point_and_of_dp_on_fresh_networks(tmp_path,
                                                                                               monkeypatch):
    """configs/fleet-private.yaml's noise adds up to sigma C sqrt(R) / m = 0.01 sqrt(20) / 10 = 0.0045 a weight,
    the working point measured to keep the savings: no warning. sigma 4 (0.018) and no pretraining get one line
    each from `fedcharge train`, before it trains; the start line states the epsilon the run will spend."""
    from typer.testing import CliRunner

    import fedcharge.launch.training as training
    from fedcharge.cli import app
    from fedcharge.config import load_config
    from fedcharge.federation.privacy import KEPT_NOISE_STD_PER_WEIGHT, noise_warnings, run_noise_std_per_weight
    from helpers import REPO

    private = load_config(REPO / "configs" / "fleet-private.yaml")
    assert run_noise_std_per_weight(private) == pytest.approx(0.01 * 20 ** 0.5 / 10)
    assert run_noise_std_per_weight(private) <= KEPT_NOISE_STD_PER_WEIGHT and noise_warnings(private) == []
    loud = tmp_path / "loud.yaml"
    loud.write_text((REPO / "configs" / "fleet-private.yaml").read_text().replace(
        "noise_multiplier: 1.0", "noise_multiplier: 4.0").replace("rounds: 40 ", "rounds: 0 "))
    warned = noise_warnings(load_config(loud))
    assert len(warned) == 2 and "std of 0.0179 a weight" in warned[0] and "fresh networks" in warned[1]
    monkeypatch.setattr(training, "train", lambda *a, **k: {"rounds_completed": 0, "runtime_wall_s": 0.0})
    r = CliRunner().invoke(app, ["train", "-c", str(loud), "--out", str(tmp_path / "run")])
    out = " ".join(r.output.split())
    assert r.exit_code == 0, r.output
    assert out.count("warning:") == 2 and "above 0.0045, the most measured to keep a fleet's savings" in out
    assert "epsilon 4.22 at delta 1e-05 after 20 rounds, Poisson-sampled" not in out  # sigma 4: less
    assert f"epsilon {epsilon_after(load_config(loud), 20):.2f} at delta 1e-05 after 20 rounds, Poisson-sampled" in out
