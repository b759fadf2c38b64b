"""Thin glue between Flower and the learner (no algorithm here: SAC lives in ``fedcharge.learner``).

What crosses the network (docs/model.md §6): one ArrayRecord of the flat weights dict of
:meth:`SACAgent.get_weights` (keys ``actor.*``, ``critic1.*``, ``critic2.*``) and one
MetricRecord of the scalars in :data:`ALLOWED_METRICS`. Replay buffers, targets, alpha and
optimiser states never leave a node.

Agent state across rounds: node-local files (``<state-dir>/agent_<i>_r<round>.pt``, the
learner's own ``SACAgent.save``), chosen over Flower's ``context.state`` because (a) it is what
``--resume`` needs anyway and (b) ``context.state`` is pickled with every message
(see ``benchmarks/flower_overhead.py`` for the measured cost of both).
"""

from __future__ import annotations

import functools
import hashlib
import io
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from fedcharge.config import Config, config_from_dict, load_config

#: scalars a client may report (docs/model.md §6: the episode reward and its parts, plus bookkeeping)
ALLOWED_METRICS = (
    "reward",
    "reward_price",
    "reward_anxiety",
    "reward_departure",
    "steps",
    "critic_loss",
    "actor_loss",
    "alpha",
    "num-examples",
    "weight",
    "agent-index",
    "round",
    "train-time",
    "state-time",
)
WEIGHT_PREFIXES = ("actor.", "critic1.", "critic2.")
#: env var for fault injection: "AGENT@ROUND[,AGENT@ROUND...]", ROUND may be "*" (every round)
FAIL_ENV = "FEDCHARGE_FAIL_AGENT"
POOLED = "pooled"


class FederationError(RuntimeError):
    """The federation cannot go on (e.g. every client failed in a round)."""


class InjectedFailure(RuntimeError):
    """Raised by a client on purpose (``FEDCHARGE_FAIL_AGENT``)."""


# ----------------------------------------------------------------------------- settings
@dataclass
class RunSettings:
    """What the ServerApp needs to know about a run (from run_config, with defaults)."""

    config_path: str = ""
    out_dir: str = "runs/flwr"
    num_rounds: int = 0  # 0: cfg.federation.num_rounds
    mode: str = ""  # "": cfg.federation.mode
    resume: bool = False
    state_store: str = "file"  # file | context
    fail_spec: str = ""

    @classmethod
    def from_run_config(cls, rc: Any) -> "RunSettings":
        rc = dict(rc or {})
        return cls(
            config_path=str(rc.get("config-path", "") or ""),
            out_dir=str(rc.get("out-dir", "runs/flwr") or "runs/flwr"),
            num_rounds=int(rc.get("num-server-rounds", 0) or 0),
            mode=str(rc.get("mode", "") or ""),
            resume=bool(rc.get("resume", False)),
            state_store=str(rc.get("state-store", "file") or "file"),
            fail_spec=str(rc.get("fail-agent", "") or ""),
        )

    def to_run_config(self) -> dict[str, Any]:
        return {
            "config-path": self.config_path,
            "out-dir": self.out_dir,
            "num-server-rounds": self.num_rounds,
            "mode": self.mode,
            "resume": self.resume,
            "state-store": self.state_store,
            "fail-agent": self.fail_spec,
        }


def resolve_config(settings: RunSettings) -> Config:
    """The run's Config: the YAML of ``config-path`` (or defaults) with mode / rounds overrides."""
    cfg = load_config(settings.config_path or None)
    if settings.mode:
        cfg.federation.mode = settings.mode  # validated by pydantic (validate_assignment)
    if settings.num_rounds > 0:
        cfg.federation.num_rounds = settings.num_rounds
    return cfg


def cfg_to_text(cfg: Config) -> str:
    return cfg.to_yaml()


@functools.lru_cache(maxsize=8)
def _cfg_from_text_cached(digest: str, text: str) -> Config:
    return config_from_dict(yaml.safe_load(text), source="<server config>")


def cfg_from_text(text: str) -> Config:
    """Config sent by the server (cached per process: clients get the same text every round)."""
    return _cfg_from_text_cached(hashlib.sha1(text.encode()).hexdigest(), text).model_copy(deep=True)


# ----------------------------------------------------------------------------- agents
def num_agents(cfg: Config) -> int:
    """Federation nodes: one per configured agent, or one for ``centralized``."""
    return 1 if cfg.federation.mode == "centralized" else len(cfg.federation.agents)


def agent_user_type(cfg: Config, index: int) -> str | None:
    """User type of agent ``index`` (``None``: pooled sessions of all types, centralised mode)."""
    if cfg.federation.mode == "centralized":
        return None
    agents = cfg.federation.agents
    if not 0 <= index < len(agents):
        raise ValueError(f"agent index {index} out of range: federation.agents has {len(agents)} entries")
    return agents[index]


def user_type_label(cfg: Config, index: int) -> str:
    t = agent_user_type(cfg, index)
    return POOLED if t is None else t


def episodes_per_round(cfg: Config) -> int:
    """Episodes an agent plays per round; the centralised agent plays all agents' share."""
    e = cfg.federation.episodes_per_round
    return e * len(cfg.federation.agents) if cfg.federation.mode == "centralized" else e


def agent_seed(cfg: Config, index: int) -> int:
    return int(cfg.federation.seed) * 1009 + 1 + int(index)


def round_rng(cfg: Config, index: int, server_round: int) -> np.random.Generator:
    """Episode RNG of one agent in one round: stateless, so ``--resume`` replays it exactly."""
    return np.random.default_rng([int(cfg.federation.seed), int(index), int(server_round)])


_ENV_CACHE: dict[tuple[str, str | None, str], Any] = {}


def get_env(cfg: Config, user_type: str | None, split: str = "train"):
    """An :func:`fedcharge.env.make_env` env, cached per process (samplers are stateless)."""
    key = (hashlib.sha1(cfg.to_yaml().encode()).hexdigest(), user_type, split)
    env = _ENV_CACHE.get(key)
    if env is None:
        from fedcharge.env import make_env

        env = _ENV_CACHE[key] = make_env(cfg, user_type=user_type, split=split)
    return env


def new_agent(cfg: Config, seed: int, user_type: str | None = None):
    """A fresh :class:`SACAgent` sized for the config's environment."""
    from fedcharge.learner import SACAgent

    env = get_env(cfg, user_type if user_type is not None else (cfg.federation.agents[0]), "train")
    post_decision = None
    if cfg.sac.critic == "post_decision":
        from fedcharge.learner.post_decision import PostDecisionModel

        post_decision = PostDecisionModel.for_env(env)
    return SACAgent(
        int(env.observation_space.shape[0]),
        float(np.asarray(env.action_space.low).reshape(-1)[0]),
        float(np.asarray(env.action_space.high).reshape(-1)[0]),
        cfg.sac,
        seed=seed,
        post_decision=post_decision,
    )


# ----------------------------------------------------------------------------- records
def weights_to_arrayrecord(weights: dict[str, np.ndarray]):
    from flwr.app import Array, ArrayRecord

    return ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in weights.items()})


def arrayrecord_to_weights(record) -> dict[str, np.ndarray]:
    # Array.numpy() is a read-only view: copy
    return {k: np.array(v.numpy(), copy=True) for k, v in record.items()}


# ----------------------------------------------------------------------------- faults
_FAIL_RE = re.compile(r"^\s*(\d+)\s*@\s*(\d+|\*)\s*$")


def parse_fail_spec(spec: str) -> set[tuple[int, int | None]]:
    """``"1@2,0@*"`` -> {(1, 2), (0, None)} (None: every round)."""
    out: set[tuple[int, int | None]] = set()
    for part in (spec or "").split(","):
        if not part.strip():
            continue
        m = _FAIL_RE.match(part)
        if not m:
            raise ValueError(f"{FAIL_ENV}: cannot parse {part!r}; expected AGENT@ROUND, e.g. 1@2 or 1@*")
        out.add((int(m.group(1)), None if m.group(2) == "*" else int(m.group(2))))
    return out


def should_fail(spec: str, agent: int, server_round: int) -> bool:
    return any(a == agent and (r is None or r == server_round) for a, r in parse_fail_spec(spec))


# ----------------------------------------------------------------------------- state files
_STATE_RE = re.compile(r"^agent_(\d+)_r(\d+)\.pt$")


def state_path(state_dir: Path, agent: int, server_round: int) -> Path:
    return Path(state_dir) / f"agent_{agent}_r{server_round:04d}.pt"


def latest_state(state_dir: Path, agent: int, before_round: int) -> tuple[Path, int] | None:
    """The newest state file of ``agent`` saved after a round < ``before_round``."""
    best: tuple[Path, int] | None = None
    d = Path(state_dir)
    if not d.is_dir():
        return None
    for p in d.iterdir():
        m = _STATE_RE.match(p.name)
        if m and int(m.group(1)) == agent:
            r = int(m.group(2))
            if r < before_round and (best is None or r > best[1]):
                best = (p, r)
    return best


def save_state_file(agent_obj, state_dir: Path, agent: int, server_round: int, keep: int = 2) -> Path:
    """Atomically write the agent's full state for ``server_round``; keep the newest ``keep`` files."""
    d = Path(state_dir)
    d.mkdir(parents=True, exist_ok=True)
    path = state_path(d, agent, server_round)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    agent_obj.save(tmp)
    os.replace(tmp, path)
    files = sorted(
        (int(m.group(2)), p) for p in d.iterdir() if (m := _STATE_RE.match(p.name)) and int(m.group(1)) == agent
    )
    for r, p in files[:-keep]:
        if r < server_round:
            p.unlink(missing_ok=True)
    return path


def agent_to_bytes(agent_obj) -> bytes:
    """The agent's whole state in the learner's own format (:meth:`SACAgent.save`)."""
    buf = io.BytesIO()
    agent_obj.save(buf)
    return buf.getvalue()


def agent_from_bytes(data: bytes):
    from fedcharge.learner import SACAgent

    return SACAgent.load(io.BytesIO(data))
