"""Replay buffer of one agent (docs/model.md §5: 1e5 transitions; docs/model.md §6: it never leaves the agent).

Storage is ONE preallocated ``float32`` numpy array of shape ``(capacity, W)``; each row is a
transition laid out as::

    [ obs (D) | action (1) | reward (1) | next_obs (D) | terminated (1) ]     W = 2*D + 3

so that sampling a batch is a single row gather (one op, not five), and the torch view of the
storage (``torch.from_numpy``, shared memory) is made once. The buffer is a ring: once full,
the oldest transition is overwritten.

Only *terminated* (a true end of the MDP: the EV departs) is stored, not *truncated*: the
critic target bootstraps through a time-limit truncation (``done`` in the target is
``terminated``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

ArrayLike = Any


class ReplayBuffer:
    """Ring buffer of ``capacity`` transitions of an ``obs_dim``-dimensional observation, 1-D action.

    Parameters
    ----------
    obs_dim:
        D, the length of an observation.
    capacity:
        Number of transitions kept (``cfg.buffer_size``).
    seed:
        Seed of the buffer's own ``torch.Generator`` used to draw sample indices.
    """

    ACTION_DIM = 1

    def __init__(self, obs_dim: int, capacity: int, seed: int) -> None:
        if obs_dim < 1:
            raise ValueError(f"obs_dim must be >= 1, got {obs_dim}")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.obs_dim = int(obs_dim)
        self.capacity = int(capacity)
        d = self.obs_dim
        # column slices of a row
        self._o = slice(0, d)
        self._a = slice(d, d + 1)
        self._r = d + 1
        self._no = slice(d + 2, 2 * d + 2)
        self._t = 2 * d + 2
        self.width = 2 * d + 3
        self._data = np.zeros((self.capacity, self.width), dtype=np.float32)
        self._tdata = torch.from_numpy(self._data)  # shares memory with _data
        self._pos = 0  # next row written
        self._size = 0
        self.generator = torch.Generator().manual_seed(int(seed))

    # ------------------------------------------------------------------ writing
    def __len__(self) -> int:
        return self._size

    def add(self, obs: ArrayLike, action: ArrayLike, reward: float, next_obs: ArrayLike, terminated: bool) -> None:
        """Store one transition. ``obs``, ``next_obs``: (D,); ``action``: (1,) or scalar."""
        row = self._data[self._pos]
        row[self._o] = obs
        row[self._a] = action
        row[self._r] = reward
        row[self._no] = next_obs
        row[self._t] = float(terminated)
        self._pos = (self._pos + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def add_batch(
        self,
        obs: ArrayLike,
        action: ArrayLike,
        reward: ArrayLike,
        next_obs: ArrayLike,
        terminated: ArrayLike,
    ) -> None:
        """Store B transitions: ``obs``/``next_obs`` (B, D), ``action`` (B, 1), ``reward``/``terminated`` (B,)."""
        obs = np.asarray(obs, dtype=np.float32).reshape(-1, self.obs_dim)
        n = obs.shape[0]
        rows = np.empty((n, self.width), dtype=np.float32)
        rows[:, self._o] = obs
        rows[:, self._a] = np.asarray(action, dtype=np.float32).reshape(n, 1)
        rows[:, self._r] = np.asarray(reward, dtype=np.float32).reshape(n)
        rows[:, self._no] = np.asarray(next_obs, dtype=np.float32).reshape(n, self.obs_dim)
        rows[:, self._t] = np.asarray(terminated, dtype=np.float32).reshape(n)
        if n >= self.capacity:  # only the newest `capacity` survive
            rows = rows[-self.capacity :]
            self._data[:] = rows
            self._pos = 0
            self._size = self.capacity
            return
        end = self._pos + n
        if end <= self.capacity:
            self._data[self._pos : end] = rows
        else:
            k = self.capacity - self._pos
            self._data[self._pos :] = rows[:k]
            self._data[: n - k] = rows[k:]
        self._pos = end % self.capacity
        self._size = min(self._size + n, self.capacity)

    # ------------------------------------------------------------------ reading
    def split(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        """Views of a (..., W) tensor of rows as the transition fields.

        Returns ``obs`` (..., D), ``action`` (..., 1), ``reward`` (..., 1),
        ``next_obs`` (..., D), ``terminated`` (..., 1).
        """
        r, t = self._r, self._t
        return {
            "obs": rows[..., self._o],
            "action": rows[..., self._a],
            "reward": rows[..., r : r + 1],
            "next_obs": rows[..., self._no],
            "terminated": rows[..., t : t + 1],
        }

    def sample_rows(self, num_batches: int, batch_size: int) -> torch.Tensor:
        """``num_batches`` batches drawn uniformly with replacement in one gather: (num_batches, batch_size, W)."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = torch.randint(0, self._size, (num_batches * batch_size,), generator=self.generator)
        return self._tdata.index_select(0, idx).view(num_batches, batch_size, self.width)

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        """A batch of ``batch_size`` transitions (uniform, with replacement) as float32 tensors.

        Keys and shapes: ``obs`` (B, D), ``action`` (B, 1), ``reward`` (B, 1), ``next_obs`` (B, D),
        ``terminated`` (B, 1). The tensors are copies: later writes to the buffer do not change them.
        """
        return self.split(self.sample_rows(1, batch_size)[0])

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        """The filled part only, so persisting it costs what was collected, not the capacity.

        Rows are in storage order (``rows[:len]``) together with ``pos``, the next row written,
        so a restored buffer samples exactly the same transitions for the same generator state;
        oldest first is ``np.roll(rows, -pos, axis=0)`` (and ``pos == len`` until the ring is full).
        Keys: ``obs`` (n, D), ``action`` (n, 1), ``reward`` (n,), ``next_obs`` (n, D),
        ``terminated`` (n,) float32 numpy copies; ``obs_dim``, ``capacity``, ``pos``;
        ``generator`` (the sampling RNG state, a uint8 torch tensor).
        """
        rows = self._data[: self._size]
        return {
            "obs_dim": self.obs_dim,
            "capacity": self.capacity,
            "pos": self._pos,
            "obs": rows[:, self._o].copy(),
            "action": rows[:, self._a].copy(),
            "reward": rows[:, self._r].copy(),
            "next_obs": rows[:, self._no].copy(),
            "terminated": rows[:, self._t].copy(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`. The capacity and obs_dim must match this buffer's."""
        if int(d["obs_dim"]) != self.obs_dim or int(d["capacity"]) != self.capacity:
            raise ValueError(
                f"buffer state has obs_dim={d['obs_dim']}, capacity={d['capacity']}; "
                f"this buffer has obs_dim={self.obs_dim}, capacity={self.capacity}"
            )
        n = int(np.asarray(d["obs"]).shape[0])
        if n > self.capacity:
            raise ValueError(f"buffer state holds {n} transitions > capacity {self.capacity}")
        self._pos = 0
        self._size = 0
        if n:
            self.add_batch(d["obs"], d["action"], d["reward"], d["next_obs"], d["terminated"])
        self._pos = int(d.get("pos", n)) % self.capacity
        if "generator" in d:
            self.generator.set_state(d["generator"])
