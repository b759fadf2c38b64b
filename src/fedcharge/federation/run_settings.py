"""What the ServerApp needs to know of a run (:class:`RunSettings`: ``[tool.flwr.app.config]``), and the
error that ends a federation.

The server sends the run's config as YAML text (``cfg-yaml``) in every round's ConfigRecord; a
client process parses it once (:class:`fedcharge.agent_setup.ConfigTextCache`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from fedcharge.config import Config, load_config

if TYPE_CHECKING:
    from collections.abc import Sequence

    from fedcharge.rundir.recorder import ClientFailure


class FederationError(RuntimeError):
    """The federation cannot go on (e.g. every client failed in a round)."""


def all_failed(server_round: int, asked: int, failures: "Sequence[ClientFailure]") -> FederationError:
    """The error that stops a run whose round ``server_round`` got no valid reply from its ``asked`` clients."""
    reasons = "; ".join(f.reason[-200:] for f in failures) or "no replies (timeout?)"
    return FederationError(f"round {server_round}: all {asked} clients failed, stopping the run: {reasons}")


@dataclass
class RunSettings:
    """What the ServerApp needs to know about a run (``[tool.flwr.app.config]``, with defaults)."""

    config_path: str = ""
    out_dir: str = "runs/flwr"
    num_rounds: int = 0  # 0: cfg.federation.num_rounds
    mode: str = ""  # "": cfg.federation.mode
    resume: bool = False
    state_store: str = "file"  # file | context

    @classmethod
    def from_run_config(cls, rc: Any) -> "RunSettings":
        """Settings from Flower's ``context.run_config`` (missing keys: the defaults)."""
        rc = dict(rc or {})
        return cls(
            config_path=str(rc.get("config-path", "") or ""),
            out_dir=str(rc.get("out-dir", "runs/flwr") or "runs/flwr"),
            num_rounds=int(rc.get("num-server-rounds", 0) or 0),
            mode=str(rc.get("mode", "") or ""),
            resume=bool(rc.get("resume", False)),
            state_store=str(rc.get("state-store", "file") or "file"),
        )

    def to_run_config(self) -> dict[str, Any]:
        """The settings as ``flwr run --run-config`` keys."""
        return {
            "config-path": self.config_path,
            "out-dir": self.out_dir,
            "num-server-rounds": self.num_rounds,
            "mode": self.mode,
            "resume": self.resume,
            "state-store": self.state_store,
        }

    def resolve_config(self) -> Config:
        """The run's Config: the YAML of ``config-path`` (or defaults) with mode / rounds overrides."""
        cfg = load_config(self.config_path or None)
        if self.mode:
            cfg.federation.mode = self.mode  # type: ignore[assignment]  # validated by pydantic on assignment
        if self.num_rounds > 0:
            cfg.federation.num_rounds = self.num_rounds
        return cfg
