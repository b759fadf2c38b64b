"""The agents a process keeps in memory between rounds, so that it need not read their state back.

A node's process (:class:`fedcharge.federation.node_store.NodeStore`) keeps the agent it trained
last and uses it instead of reading its state file back when the next round of that agent comes to
the same process: only where the kept agent is of round ``server_round - 1`` (the round just before:
no other process can have trained that agent since), of the same run config, and its file on disk is
still the one it wrote (:func:`_file_id`). Anything else restores from the file. Pure Python: no
Flower, no jax.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # jax-backed; the agents come in from the caller
    from fedcharge.learner import SACAgent


@dataclass
class _Kept:
    server_round: int
    agent: SACAgent
    file_id: tuple[int, int, int, int]


def _file_id(path: Path) -> tuple[int, int, int, int] | None:
    """Identity of a file as written (inode, size, mtime and ctime in ns); ``None``: it is gone."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns


class AgentMemory:
    """The agents this process saved after the newest round it saw and the round before (older ones
    are dropped), by state folder, agent index and run config (a SHA-256 of its YAML text). A kept
    agent's unfilled replay-buffer rows are never touched, so they take no resident memory."""

    def __init__(self) -> None:
        self._kept: dict[tuple[str, int, str], _Kept] = {}

    def take(self, key: tuple[str, int, str], server_round: int, file: Path) -> SACAgent | None:
        """The agent kept under ``key`` if it is of round ``server_round - 1`` and ``file`` (its state
        file of that round) is the one it wrote; it leaves the memory either way (a round that fails
        halfway must not leave a half-trained agent behind)."""
        kept = self._kept.pop(key, None)
        if kept is None or kept.server_round != server_round - 1 or _file_id(file) != kept.file_id:
            return None
        return kept.agent

    def keep(self, key: tuple[str, int, str], server_round: int, agent: SACAgent, file: Path) -> None:
        """Keep ``agent`` as saved to ``file`` after ``server_round``; forget agents of older rounds
        (they can never be used: their next round has passed)."""
        fid = _file_id(file)
        self._kept = {k: v for k, v in self._kept.items() if v.server_round >= server_round - 1 and k != key}
        if fid is not None:
            self._kept[key] = _Kept(server_round, agent, fid)

    def clear(self) -> None:
        self._kept.clear()
