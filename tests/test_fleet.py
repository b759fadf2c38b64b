"""A fleet of EVs: personal variation, each EV's own model, Flower's sampling and DP with its accountant."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fedcharge.agent_setup import RunResources, num_agents
from fedcharge.config import Config, ConfigError
from fedcharge.fleet import draw_ev, ev_config, ev_user_type, fleet
from fedcharge.rundir import RunDir
from helpers import paper_config, paper_config_from

VARIED = {"size": 12, "seed": 3, "arrival_shift_std_h": 0.8, "departure_shift_std_h": 0.6,
          "soc_departure_shift_std": 0.03, "capacity_kwh": [40.0, 90.0], "charger_kw": [7.0, 11.0]}


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_the_default_fleet_is_the_papers_three_agents_unchanged():
    cfg = paper_config()
    assert cfg.fleet_size == 3 and num_agents(cfg) == 3 and not cfg.fleet.varies
    assert [ev_user_type(cfg, i) for i in range(3)] == ["standard", "early", "overtime"]
    assert all(ev_config(cfg, i) is cfg for i in range(3))  # the same object: nothing changes
    with pytest.raises(ValueError, match="EV index 3 out of range"):
        ev_config(cfg, 3)


def test_each_ev_differs_from_its_type_and_is_drawn_the_same_every_time():
    cfg = paper_config_from({"fleet": VARIED})
    evs = fleet(cfg)
    assert [e.user_type for e in evs] == ["standard", "early", "overtime"] * 4
    assert evs == fleet(paper_config_from({"fleet": VARIED}))  # seeded: the same in every process
    assert fleet(paper_config_from({"fleet": VARIED | {"seed": 4}})) != evs
    caps = np.array([e.capacity_kwh for e in evs])
    kws = np.array([e.charger_kw for e in evs])
    assert np.all((caps >= 40) & (caps <= 90)) and np.all((kws >= 7) & (kws <= 11))
    assert len(set(np.round(caps, 6))) == 12  # no two alike
    shifts = np.array([e.arrival_shift_h for e in evs])
    assert 0.2 < shifts.std() < 2.0 and len(set(shifts)) == 12
    # the EV's config: its type's means shifted, its battery; the other types untouched
    base = paper_config()
    for i in (0, 4):
        e, c = draw_ev(cfg, i), ev_config(cfg, i)
        j = [t.name for t in c.users.types].index(e.user_type)
        for place in ("home", "office", "public"):
            assert c.users.types[j].place(place).arrival_mean_h == pytest.approx(
                base.users.types[j].place(place).arrival_mean_h + e.arrival_shift_h)
            assert c.users.types[j].place(place).departure_mean_h == pytest.approx(
                base.users.types[j].place(place).departure_mean_h + e.departure_shift_h)
        assert ([t for k, t in enumerate(c.users.types) if k != j]
                == [t for k, t in enumerate(base.users.types) if k != j])
        lo, hi = c.users.types[j].soc_departure
        b_lo, b_hi = base.users.types[j].soc_departure
        assert (lo, hi) == pytest.approx((b_lo + e.soc_departure_shift, b_hi + e.soc_departure_shift))
        assert c.battery.capacity_kwh == e.capacity_kwh
        assert c.battery.a_max == pytest.approx(e.charger_kw / e.capacity_kwh)
        assert c.battery.a_min == pytest.approx(-c.battery.a_max)  # the battery section's discharge ratio (-0.2/0.2)


def test_an_evs_env_and_agent_are_its_own():
    """The env's MDP, the action box and the post-decision critic's battery are the EV's; the state's
    charge-rate feature tells the shared policy which battery it drives."""
    data = {"fleet": VARIED, "observation": {"charge_rate": True}, "prices": {"model_days": 45},
            "sac": {"critic": "post_decision"}}
    run = RunResources(paper_config_from(data))
    for i in (1, 2):
        ev_cfg = ev_config(run.cfg, i)
        env = run.agent_env(i)
        assert env.mdp.a_max == pytest.approx(ev_cfg.battery.a_max) and env.config is not run.cfg
        obs, _ = env.reset(seed=0)
        assert obs[env.layout.charge_rate_index] == np.float32(ev_cfg.battery.a_max)
        agent = run.new_agent(seed=0, index=i)
        # a symmetric box [-a_max, a_max]
        assert float(agent.hyper.actor.action_scale) == pytest.approx(ev_cfg.battery.a_max)
        assert agent.post_decision.mdp.a_max == pytest.approx(ev_cfg.battery.a_max)
        assert run.agent_env(i) is env  # kept for the next round


@pytest.mark.parametrize("data, fragment", [
    ({"fleet": {"size": 4}, "federation": {"min_available_nodes": 5}}, "min_available_nodes = 5 > the 4 agents"),
    ({"fleet": {"capacity_kwh": [50, 40]}}, "0 < low <= high"),
    ({"fleet": {"charger_kw": [7, 70]}}, "a_max > 1"),
    ({"fleet": VARIED, "federation": {"mode": "centralized"}}, "centralized"),
    ({"federation": {"dp": {"enabled": True}, "mode": "local"}}, "dp needs mode 'federated'"),
    ({"federation": {"dp": {"enabled": True}, "weighting": "samples", "share_metrics": ["num-examples"]}},
     "weighting 'equal'"),
    ({"fleet": {"size": 10}, "federation": {"dp": {"enabled": True, "delta": 0.2}}}, "below 1 / fleet size"),
    ({"federation": {"fraction_train": 0}}, "fraction_train"),
    ({"federation": {"secagg": {"enabled": True}, "mode": "local"}}, "secagg needs mode 'federated'"),
    ({"federation": {"secagg": {"enabled": True}, "weighting": "samples", "share_metrics": ["num-examples"]}},
     "secagg needs weighting 'equal'"),
    ({"fleet": {"size": 10}, "federation": {"secagg": {"enabled": True}, "fraction_train": 0.2}},
     "at least 3 clients a round (this run samples 2)"),
    ({"federation": {"secagg": {"enabled": True, "quantization_range": 16}}}, "quantization_range"),
])
def test_bad_fleet_and_privacy_settings_are_refused(data, fragment):
    with pytest.raises(ConfigError, match="") as exc:
        paper_config_from(data)
    assert fragment in str(exc.value), str(exc.value)


def _fleet_cfg(rounds: int, **dp) -> Config:
    cfg = paper_config_from({
        "fleet": VARIED, "observation": {"charge_rate": True},
        "prices": {"model_days": 45},
        "sac": {"learning_starts": 8, "batch_size": 8, "buffer_size": 2000},
        # two sessions a round: an EV sampled for the first time holds a batch (8 transitions) and takes gradient
        # steps in its round, also where one session of its is shorter than 8 hours (~30 % are)
        "federation": {"num_rounds": rounds, "eval_every": 0, "fraction_train": 0.25, "episodes_per_round": 2,
                       "dp": {"enabled": bool(dp), **dp}},
    })
    return cfg


@pytest.mark.slow
def test_a_sampled_fleet_with_dp_clips_every_update_adds_the_noise_and_accounts_for_it(tmp_path):
    """12 EVs, Flower samples 3 a round; each upload is within the clipping norm of the global model it
    started from; the released model is their mean plus Gaussian noise of std sigma C / 3; epsilon is
    Flower's RDP accountant's after each round (recomputed here) and lands in rounds.csv and run.json;
    an EV not sampled is not a failure; --resume counts the earlier releases."""
    from flwr.serverapp import GaussianPrivacyEvent, NeighboringRelation, PrivacyConfig, RdpAccountant, SamplingMethod

    from fedcharge.launch.training import train

    sigma, clip = 0.5, 0.4
    out = tmp_path / "fleet"
    info = train(_fleet_cfg(2, noise_multiplier=sigma, clipping_norm=clip), out, progress=False)
    assert info["status"] == "completed" and info["rounds_completed"] == 2 and info["failures_count"] == 0
    rounds = _rows(out / "rounds.csv")
    sampled = [set(map(int, r["agents"].split())) for r in rounds]
    assert [len(s) for s in sampled] == [3, 3] and all(r["aggregated"] == "1" for r in rounds)
    metrics = _rows(out / "metrics.csv")
    assert ({(int(r["round"]), int(r["agent"])) for r in metrics}
            == {(i + 1, a) for i, s in enumerate(sampled) for a in s})

    acc = RdpAccountant(PrivacyConfig(target_delta=1e-5, population_size=12, neighboring_relation=NeighboringRelation
                                      .ADD_OR_REMOVE_ONE, sampling_method=SamplingMethod.NO_AMPLIFICATION))
    eps = []
    for _ in rounds:
        acc.compose(GaussianPrivacyEvent(noise_multiplier=sigma, sample_size=3, population_size=12))
        eps.append(acc.get_privacy_spent().epsilon)
    assert [float(r["epsilon"]) for r in rounds] == pytest.approx(eps, rel=1e-6) and eps[1] > eps[0] > 0
    run = json.loads((out / "run.json").read_text())
    assert run["privacy"]["spent"]["epsilon"] == pytest.approx(eps[1], rel=1e-6)
    assert run["privacy"]["spent"]["releases"] == 2 and run["fleet_size"] == 12

    # round 2: the uploads of its agents (agent_<i>_latest.npz) against the global model of round 1
    rd = RunDir(out)
    g1, g2 = rd.load_weights("global", round=1), rd.load_weights("global", round=2)
    ups = [rd.load_weights(a) for a in sorted(sampled[1])]
    flat = lambda w: np.concatenate([w[k].ravel() for k in sorted(w)])  # noqa: E731
    norms = [np.linalg.norm(flat(u) - flat(g1)) for u in ups]
    assert max(norms) <= clip * (1 + 1e-5) and max(norms) > 0.99 * clip  # clipped, and an agent did move
    assert all(n == 0 or n > 0.99 * clip for n in norms)  # moved and clipped, or no gradient step yet
    noise = flat(g2) - np.mean([flat(u) for u in ups], axis=0)
    assert noise.std() == pytest.approx(sigma * clip / 3, rel=0.03) and abs(noise.mean()) < 0.01 * sigma * clip

    info = train(_fleet_cfg(3, noise_multiplier=sigma, clipping_norm=clip), out, progress=False, resume=True)
    acc.compose(GaussianPrivacyEvent(noise_multiplier=sigma, sample_size=3, population_size=12))
    assert info["rounds_completed"] == 3
    assert info["privacy"]["spent"]["epsilon"] == pytest.approx(acc.get_privacy_spent().epsilon, rel=1e-6)


def test_the_dp_mod_clips_with_flowers_mod_and_passes_a_zero_update():
    """Under DP Flower's fixedclipping_mod clips the reply's update to the norm the server sent; a reply
    equal to the global weights (no gradient step yet) goes unchanged instead of failing in Flower's
    clip (a division by the update's norm); without DP the reply is untouched."""
    import time

    from flwr.app import ArrayRecord, ConfigRecord, Context, Message, Metadata, RecordDict
    from flwr.supercore.differential_privacy import KEY_CLIPPING_NORM

    from fedcharge.federation import arrays as task
    from fedcharge.federation.node_store import dp_clipping_mod

    glob = {"a": np.zeros(3, dtype=np.float32), "b": np.ones((2, 2), dtype=np.float32)}

    def message(clip: float | None) -> Message:
        conf = ConfigRecord({"round": 1} | ({KEY_CLIPPING_NORM: clip} if clip is not None else {}))
        meta = Metadata(run_id=1, message_id="m1", src_node_id=1, dst_node_id=101, reply_to_message_id="",
                        group_id="1", created_at=time.time(), ttl=3600.0, message_type="train")
        return Message(content=RecordDict({"arrays": task.weights_to_arrayrecord(glob), "config": conf}),
                       metadata=meta)

    def app(update: dict[str, np.ndarray]):
        def call(msg: Message, ctx: Context) -> Message:
            w = {k: glob[k] + update.get(k, 0) for k in glob}
            return Message(content=RecordDict({"arrays": task.weights_to_arrayrecord(w)}), reply_to=msg)
        return call

    ctx = Context(run_id=1, node_id=101, node_config={}, state=RecordDict(), run_config={})
    up = {"a": np.array([3.0, 0.0, 0.0], dtype=np.float32), "b": np.full((2, 2), 2.0, dtype=np.float32)}  # norm 5
    for clip, want in ((1.0, 1.0), (10.0, 5.0), (None, 5.0)):
        reply = dp_clipping_mod(message(clip), ctx, app(up))
        assert not reply.has_error()
        w = task.arrayrecord_to_weights(next(iter(reply.content.array_records.values())))
        diff = np.concatenate([(w[k] - glob[k]).ravel() for k in glob])
        assert np.linalg.norm(diff) == pytest.approx(want, rel=1e-6)
        assert np.allclose(diff / np.linalg.norm(diff), np.concatenate([up[k].ravel() for k in glob]) / 5.0)
    reply = dp_clipping_mod(message(1.0), ctx, app({}))  # no step yet: the global weights back
    assert not reply.has_error()
    w = task.arrayrecord_to_weights(next(iter(reply.content.array_records.values())))
    assert all(np.array_equal(w[k], glob[k]) for k in glob)
    assert isinstance(next(iter(reply.content.array_records.values())), ArrayRecord)


def test_a_fleet_is_evaluated_ev_by_ev_with_its_spread_in_the_table_and_the_report(tmp_path):
    """Each EV plays sessions of its own habits with its own battery; the per-type figures pool the EVs of
    the type; each EV's share is recomputed here from its sessions; evaluation.json and the report give
    the best / median / worst EV."""
    from typer.testing import CliRunner

    from fedcharge.cli import app
    from fedcharge.evaluation.sessions import ev_sessions
    from fedcharge.report import build_report

    cfg = paper_config_from({"fleet": VARIED | {"size": 6}, "observation": {"charge_rate": True},
                            "evaluation": {"sessions_per_client": 4},
                            "sac": {"actor_hidden": [16, 16], "critic_hidden": [16, 16]}})
    run = tmp_path / "fleet"
    run.mkdir()
    rd, res = RunDir(run), RunResources(cfg)
    rd.write_config(cfg)
    rd.write_info({"mode": "federated", "agents": [], "status": "completed", "rounds_completed": 1})
    glob = res.new_agent(seed=1)
    rd.save_global(1, glob.get_weights(), glob.dims())
    r = CliRunner().invoke(app, ["evaluate", str(run), "--controllers", "uncontrolled,optimal,mpc,threshold,policy"])
    assert r.exit_code == 0, r.output
    assert ("the fleet's spread, share of optimal savings per EV (best / median / worst): mpc"
            in " ".join(r.output.split()))
    per = pd.read_csv(run / "evaluation_sessions.csv")
    assert sorted(per.ev.unique()) == list(range(6)) and len(per) == 6 * 4 * 5
    assert (per.groupby("user_type").ev.nunique() == 2).all()  # two EVs of each type, pooled
    # an EV's sessions are its own: its habits, on evaluation days; its battery bounds the energy
    s0 = ev_sessions(cfg, res.prices, 0, 4)
    s3 = ev_sessions(cfg, res.prices, 3, 4)  # the same user type, another EV
    assert [s.arrival_h for s in s0] != [s.arrival_h for s in s3]
    opt = per[per.controller == "optimal"]
    for ev in range(6):
        ecfg = ev_config(cfg, ev)
        charged = opt[opt.ev == ev].energy_charged_kwh / opt[opt.ev == ev].duration_h
        assert (charged <= ecfg.battery.a_max * ecfg.battery.capacity_kwh * 1.0001).all()
    shares = pd.read_csv(run / "fleet_evaluation.csv")
    for ev in range(6):
        mine = per[per.ev == ev].groupby("controller").reward.mean()
        want = (mine["mpc"] - mine["uncontrolled"]) / (mine["optimal"] - mine["uncontrolled"])
        got = shares[(shares.ev == ev) & (shares.controller == "mpc")].share_of_optimal_savings.iloc[0]
        assert got == pytest.approx(want, rel=1e-5)
    spread = json.loads((run / "evaluation.json").read_text())["fleet_spread"]
    mpc = shares[shares.controller == "mpc"].share_of_optimal_savings
    assert spread["mpc"]["best"] == pytest.approx(mpc.max()) and spread["mpc"]["worst"] == pytest.approx(mpc.min())
    assert spread["mpc"]["median"] == pytest.approx(mpc.median()) and spread["mpc"]["evs"] == 6
    # each EV's battery in the table; every EV the (untrained) policy leaves worse off than uncontrolled charging
    # or the threshold rule is named, by id, in the console, evaluation.json and the report
    for ev in range(6):
        b, row = ev_config(cfg, ev).battery, shares[shares.ev == ev].iloc[0]
        assert (row.capacity_kwh, row.a_max) == pytest.approx((b.capacity_kwh, b.a_max), rel=1e-5)
        assert row.charger_kw == pytest.approx(b.a_max * b.capacity_kwh, rel=1e-5)
    by = shares.pivot_table(index="ev", columns="controller", values="share_of_optimal_savings")
    want = sorted((ev for ev in range(6) if by.policy[ev] < 0 or by.policy[ev] < by.threshold[ev]),
                  key=lambda ev: by.policy[ev])
    losing = json.loads((run / "evaluation.json").read_text())["losing_evs"]
    assert want and [x["ev"] for x in losing] == want
    for x in losing:
        assert x["below"] == ("uncontrolled" if by.policy[x["ev"]] < 0 else "threshold")
        assert x["share"] == pytest.approx(by.policy[x["ev"]], rel=1e-5) and x["capacity_kwh"] > 0
    out = " ".join(r.output.split())
    assert f"{len(want)} EV(s) where the policy does worse than uncontrolled charging or the threshold rule" in out
    assert all(f"EV {ev} (" in out for ev in want)
    page = build_report(run, cfg, compute=False).read_text()
    assert "<h3>The fleet's spread</h3>" in page and f"{spread['policy']['worst']:.3f}" in page
    assert "<h3>The fleet EV by EV</h3><img" in page and f"{len(want)} EV(s) the policy leaves worse off" in page


@pytest.mark.slow
def test_the_scale_benchmark_runs_a_short_version(tmp_path):
    """benchmarks/fleet_scale.py, shortened (3 and 30 EVs, 2 rounds): one row per fleet size, the sampled
    count per round, a round time, the peak memory of the run's processes and a share per round."""
    import subprocess
    import sys

    bench = Path(__file__).resolve().parents[1] / "benchmarks" / "fleet_scale.py"
    res = subprocess.run([sys.executable, str(bench), "--sizes", "3", "30", "--rounds", "2", "--episodes", "2",
                          "--sessions", "3", "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    rows = json.loads((tmp_path / "fleet_scale.json").read_text())
    assert [(r["n"], r["clients_per_round"]) for r in rows] == [(3, 3), (30, 10)]
    for r in rows:
        assert r["round_s"] > 0 and r["peak_rss_mib"] > 100 and set(r["shares"]) == {"1", "2"}
    assert "| 30 | 10 |" in res.stdout


def test_the_clients_a_round_follow_the_nodes_of_the_mode_and_the_sampling():
    """Flower's FedAvg's counts: every node by default (3 agents; the one pooled node of ``centralized``);
    with sampling max(int(N * fraction_train), min_train_nodes), at least 1."""
    def counts(data):
        cfg = paper_config_from(data)
        return cfg.num_nodes, cfg.min_train_nodes, cfg.clients_per_round

    assert counts({}) == (3, 3, 3)
    assert counts({"federation": {"mode": "centralized"}}) == (1, 1, 1)
    assert counts({"fleet": {"size": 100}, "federation": {"fraction_train": 0.1}}) == (100, 1, 10)
    assert counts({"fleet": {"size": 100}, "federation": {"fraction_train": 0.01, "min_train_nodes": 4}}) == (100, 4, 4)
    assert counts({"fleet": {"size": 5}, "federation": {"fraction_train": 0.5}}) == (5, 1, 2)
