"""What the ServerApp and ClientApp share: run settings, the config they run, Flower records.

What crosses the network (docs/model.md §6): one ArrayRecord of the flat weights dict of
:meth:`SACAgent.get_weights` (keys ``actor.*``, ``critic1.*``, ``critic2.*``) and one
MetricRecord of the scalars in :data:`fedcharge.metrics.ALLOWED_METRICS`. Replay buffers,
targets, alpha and optimiser states never leave a node. The server sends the run's config
as YAML text (``cfg-yaml``) in every round's ConfigRecord; a client process parses it once
(:class:`fedcharge.run.agents.ConfigTextCache`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from fedcharge.config import Config, load_config

if TYPE_CHECKING:  # flwr: imported where used (keeps the CLI's start-up fast)
    from collections.abc import Sequence

    from flwr.app import Array, ArrayRecord

    from fedcharge.run.recorder import ClientFailure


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


def weights_to_arrayrecord(weights: dict[str, np.ndarray]) -> "ArrayRecord":
    """A flat weights dict as Flower's ArrayRecord."""
    from flwr.app import Array, ArrayRecord  # flwr: keeps the CLI's start-up fast

    return ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in weights.items()})


def arrayrecord_to_weights(record: "ArrayRecord") -> dict[str, np.ndarray]:
    """An ArrayRecord as a flat weights dict of writable copies (``Array.numpy()`` is read-only)."""
    return {k: _to_numpy(v) for k, v in record.items()}


_NPY_MAGIC = b"\x93NUMPY"


def _to_numpy(array: "Array") -> np.ndarray:
    """A writable copy of ``array``'s data: ``Array.numpy()``, whose ``np.load`` parses each array's
    .npy header with ``ast.literal_eval`` (~30 us an array, ~1 ms a model), here read directly from
    the payload where the header says what ``Array`` already holds (a C-ordered array of its dtype
    and shape; ``weights_to_arrayrecord`` and Flower's aggregation write such arrays), else through
    ``Array.numpy()``."""
    data = array.data
    if array.stype == "numpy.ndarray" and data[:6] == _NPY_MAGIC and data[6] in (1, 2, 3):
        size = 2 if data[6] == 1 else 4
        start = 8 + size + int.from_bytes(data[8 : 8 + size], "little")
        dtype, shape = np.dtype(array.dtype), tuple(int(n) for n in array.shape)
        if (b"'fortran_order': False" in data[8 + size : start] and dtype.str.encode() in data[8 + size : start]
                and len(data) - start == dtype.itemsize * int(np.prod(shape, dtype=np.int64))):
            return np.frombuffer(data, dtype=dtype, offset=start).reshape(shape).copy()
    return np.array(array.numpy(), copy=True)
