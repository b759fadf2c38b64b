"""Secure aggregation (federation.secagg) with Flower's SecAgg+: the server sees only the sum."""

from __future__ import annotations

import csv
import json
import time

import numpy as np
import pytest

from fedcharge.config import ConfigError
from fedcharge.rundir import RunDir
from helpers import paper_config_from


def _cfg(rounds: int = 2, fleet_size: int | None = None, **fed):
    return paper_config_from({
        "prices": {"model_days": 45}, "sac": {"learning_starts": 8, "batch_size": 8, "buffer_size": 2000},
        "fleet": {"size": fleet_size},
        "federation": {"num_rounds": rounds, "eval_every": 0, "secagg": {"enabled": True}} | fed})


@pytest.mark.slow
def test_the_server_sees_only_the_masked_sum_and_its_mean_is_the_clients_mean(tmp_path, monkeypatch):
    """Three agents, two rounds under SecAgg+ in the simulation: every reply the ServerApp receives carries
    no array (the weights go as masked integer vectors only), the server writes no agent's upload, and the
    released global model is the plain mean of the three agents' own weights (their node-side state files)
    within the quantisation error 2 * clipping_range / quantization_range, though the agents differ."""
    from flwr.superlink.grid import InMemoryGrid

    from fedcharge.launch.training import train
    from fedcharge.learner import SACAgent

    seen: list = []
    orig = InMemoryGrid.send_and_receive

    def spy(self, messages, *, timeout=None):
        replies = list(orig(self, messages, timeout=timeout))
        seen.extend(replies)
        return replies

    monkeypatch.setattr(InMemoryGrid, "send_and_receive", spy)
    out = tmp_path / "run"
    info = train(_cfg(), out, progress=False)
    assert info["status"] == "completed" and info["rounds_completed"] == 2 and info["failures_count"] == 0, info
    assert info["secure_aggregation"]["protocol"] == "SecAgg+ (Flower)"

    valid = [m for m in seen if not m.has_error()]
    assert len(valid) == len(seen) >= 2 * 4 * 3  # four protocol stages, three clients, two rounds
    assert all(len(rec) == 0 for m in valid for rec in m.content.array_records.values())
    masked = [m for m in valid if "masked_params" in m.content.config_records.get("secaggplus_configs", {})]
    assert len(masked) == 6  # one masked vector per client and round, nothing else carried weights

    rd = RunDir(out)
    assert not list(rd.checkpoints.glob("agent_*")), "the server kept a client's weights"
    with rd.metrics.open() as f:
        assert [(r["round"], r["agent"], r["status"]) for r in csv.DictReader(f)] == [
            (str(r), str(a), "ok") for r in (1, 2) for a in range(3)]
    bound = 2 * 8.0 / 2**22
    g = rd.load_weights("global", round=2)
    own = [SACAgent.load(rd.state.file(i, 2)).get_weights() for i in range(3)]
    mean = {k: np.mean([w[k] for w in own], axis=0) for k in g}
    err = max(float(np.max(np.abs(g[k] - mean[k]))) for k in g)
    assert 0 < err <= bound * 1.01, err  # quantised, and within the bound
    apart = min(max(float(np.max(np.abs(g[k] - w[k]))) for k in g) for w in own)
    assert apart > 1000 * bound, "the agents trained alike: the test would not tell a client from the mean"
    assert g[next(iter(g))].dtype == np.float32


@pytest.mark.slow
def test_secure_aggregation_with_dp_accounts_like_dp_alone(tmp_path):
    """A fleet of 6 EVs, Flower sampling 3 a round, under SecAgg+ with client-side clipping and Flower's DP
    noise: each round averages 3 sampled EVs, and its (epsilon, delta) is Flower's RDP accountant's for
    the noise, 3 sampled and 6 EVs (recomputed here), in rounds.csv and run.json."""
    from flwr.serverapp import GaussianPrivacyEvent, NeighboringRelation, PrivacyConfig, RdpAccountant, SamplingMethod

    from fedcharge.launch.training import train

    info = train(_cfg(2, fleet_size=6, fraction_train=0.5, dp={"enabled": True, "noise_multiplier": 0.5,
                                                               "clipping_norm": 0.5}), tmp_path / "sa", progress=False)
    assert info["status"] == "completed" and info["privacy"]["spent"]["releases"] == 2
    acc = RdpAccountant(PrivacyConfig(target_delta=1e-5, population_size=6, neighboring_relation=NeighboringRelation
                                      .ADD_OR_REMOVE_ONE, sampling_method=SamplingMethod.NO_AMPLIFICATION))
    eps = []
    for _ in range(2):
        acc.compose(GaussianPrivacyEvent(noise_multiplier=0.5, sample_size=3, population_size=6))
        eps.append(acc.get_privacy_spent().epsilon)
    with (tmp_path / "sa" / "rounds.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [float(r["epsilon"]) for r in rows] == pytest.approx(eps, rel=1e-6)
    assert [(r["ok"], r["aggregated"], len(r["agents"].split())) for r in rows] == [("3", "1", 3)] * 2
    assert info["privacy"]["spent"]["epsilon"] == pytest.approx(eps[1], rel=1e-6) and eps[1] > eps[0] > 0


def _fitins_message(weights: dict[str, np.ndarray], clipping_range: float = 8.0):
    from flwr.app import Message, Metadata
    from flwr.common import FitIns, ndarrays_to_parameters
    from flwr.compat.common import recorddict_compat as compat

    from fedcharge.federation.secagg import WEIGHT_KEYS

    fitins = FitIns(ndarrays_to_parameters(list(weights.values())),
                    {"round": 3, WEIGHT_KEYS: ",".join(weights), "secagg-clipping-range": clipping_range})
    meta = Metadata(run_id=1, message_id="m1", src_node_id=1, dst_node_id=101, reply_to_message_id="",
                    group_id="3", created_at=time.time(), ttl=3600.0, message_type="train")
    return Message(content=compat.fitins_to_recorddict(fitins, keep_input=True), metadata=meta)


def test_the_legacy_fit_mod_gives_train_its_own_message_and_refuses_weights_secagg_would_clip():
    """SecAgg+'s legacy FitIns reaches train as the ClientApp's own message (weights by name, the round's
    config); the reply goes back as a FitRes of weight 1 with the weights and metrics; a weight beyond
    federation.secagg.clipping_range is an error, not a silent clip; other messages pass untouched."""
    from flwr.app import Context, Message, MetricRecord, RecordDict
    from flwr.common import parameters_to_ndarrays
    from flwr.compat.common import recorddict_compat as compat

    from fedcharge.federation import arrays as task
    from fedcharge.federation.secagg import legacy_fit_mod, secagg_mod

    glob = {"actor.w": np.full((2, 3), 0.5, dtype=np.float32), "critic1.b": np.arange(4, dtype=np.float32)}
    got = {}

    def train(step: float):
        def call(msg: Message, ctx: Context) -> Message:
            got["arrays"] = task.arrayrecord_to_weights(msg.content.array_records["arrays"])
            got["config"] = dict(msg.content.config_records["config"])
            w = {k: v + step for k, v in got["arrays"].items()}
            return Message(RecordDict({"arrays": task.weights_to_arrayrecord(w),
                                       "metrics": MetricRecord({"agent-index": 2, "reward": -1.5})}), reply_to=msg)
        return call

    ctx = Context(run_id=1, node_id=101, node_config={}, state=RecordDict(), run_config={})
    reply = legacy_fit_mod(_fitins_message(glob), ctx, train(0.25))
    assert list(got["arrays"]) == list(glob) and all(np.array_equal(got["arrays"][k], glob[k]) for k in glob)
    assert got["config"]["round"] == 3
    res = compat.recorddict_to_fitres(reply.content, keep_input=True)
    assert res.num_examples == 1 and res.metrics == {"agent-index": 2, "reward": -1.5}
    back = parameters_to_ndarrays(res.parameters)
    assert all(np.allclose(b, glob[k] + 0.25) for b, k in zip(back, glob))

    with pytest.raises(ValueError, match=r"\|w\| = 4\.25, beyond federation.secagg.clipping_range = 4"):
        legacy_fit_mod(_fitins_message(glob, clipping_range=4.0), ctx, train(1.25))

    plain = _fitins_message(glob)
    plain.content = RecordDict({"config": plain.content.config_records["fitins.config"]})
    assert secagg_mod(plain, ctx, lambda m, c: m) is plain  # no SecAgg+ record: not the protocol's message
    assert legacy_fit_mod(plain, ctx, lambda m, c: m) is plain  # no FitIns: the Message API as it is


def test_run_json_names_the_secagg_settings(tmp_path):
    from fedcharge.rundir.recorder import RunRecorder

    rec = RunRecorder(RunDir(tmp_path), _cfg(secagg={"enabled": True, "clipping_range": 2.0}), resume=False)
    rec.write_info()
    sa = json.loads((tmp_path / "run.json").read_text())["secure_aggregation"]
    assert sa["clipping_range"] == 2.0 and sa["max_error_per_weight"] == pytest.approx(4.0 / 2**22)
    rec = RunRecorder(RunDir(tmp_path / "b"), _cfg(secagg={"enabled": False}), resume=False)
    rec.write_info()
    assert json.loads((tmp_path / "b" / "run.json").read_text())["secure_aggregation"] is None


@pytest.mark.slow
def test_a_client_that_fails_mid_protocol_is_unmasked_out_of_its_round(tmp_path):
    """Agent 2 raises in round 2 after SecAgg+'s key exchange: Flower unmasks the sum of agents 0 and 1
    from the shares (threshold 2 of 3), the round's global model is their mean within the quantisation
    error, the failure is recorded for agent 2 with its reason, and the run goes on."""
    from faults import failing_client_app
    from fedcharge.launch.training import train
    from fedcharge.learner import SACAgent

    out = tmp_path / "run"
    info = train(_cfg(3), out, progress=False, client_app=failing_client_app([(2, 2)]))
    assert info["status"] == "completed" and info["rounds_completed"] == 3, info
    assert [(f["round"], f["agent"]) for f in info["failures"]] == [(2, 2)]
    assert "injected failure of agent 2 in round 2" in info["failures"][0]["reason"]
    rd = RunDir(out)
    with rd.rounds.open() as f:
        assert [(r["ok"], r["failed"], r["agents"]) for r in csv.DictReader(f)] == [
            ("3", "0", "0 1 2"), ("2", "1", "0 1"), ("3", "0", "0 1 2")]
    g = rd.load_weights("global", round=2)
    own = [SACAgent.load(rd.state.file(i, 2)).get_weights() for i in (0, 1)]
    err = max(float(np.max(np.abs(g[k] - (own[0][k] + own[1][k]) / 2))) for k in g)
    assert err <= 2 * 8.0 / 2**22 * 1.01, err


def test_num_shares_is_a_share_of_the_round_or_an_odd_neighbourhood_that_fits_each_round():
    """A proportion goes to Flower as a float; a count as an int while the round has more clients, else 1.0 (all);
    an even, fractional above 1 or too small count is refused in one line."""
    sa = _cfg().federation.secagg
    assert sa.flower_num_shares(300) == 1.0 and isinstance(sa.flower_num_shares(300), float)
    for shares, clients, want in [(0.1, 300, 0.1), (11, 300, 11), (11.0, 12, 11), (11, 11, 1.0), (11, 5, 1.0)]:
        got = _cfg(secagg={"enabled": True, "num_shares": shares}).federation.secagg.flower_num_shares(clients)
        assert got == want and type(got) is type(want), (shares, clients, got)
    for bad in (2, 4, 3.5):
        with pytest.raises(ConfigError, match=f"num_shares = {bad:g}: a share of the round's clients"):
            _cfg(secagg={"enabled": True, "num_shares": bad})


@pytest.mark.slow
def test_a_neighbourhood_of_three_shares_unmasks_the_mean_of_a_round_of_six(tmp_path):
    """num_shares 3 (each client's secret split among itself and one neighbour on either side), 6 clients:
    the released model is still the plain mean of the six agents' own weights within the quantisation error."""
    from fedcharge.launch.training import train
    from fedcharge.learner import SACAgent

    out = tmp_path / "run"
    cfg = _cfg(1, fleet_size=6, secagg={"enabled": True, "num_shares": 3})
    info = train(cfg, out, progress=False)
    assert info["status"] == "completed" and info["failures_count"] == 0
    assert info["secure_aggregation"]["num_shares"] == 3
    g, rd = RunDir(out).load_weights("global", round=1), RunDir(out)
    own = [SACAgent.load(rd.state.file(i, 1)).get_weights() for i in range(6)]
    err = max(float(np.max(np.abs(g[k] - np.mean([w[k] for w in own], axis=0)))) for k in g)
    assert err <= 2 * 8.0 / 2**22 * 1.01, err
