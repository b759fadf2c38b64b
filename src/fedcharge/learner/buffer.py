"""Replay buffer of one agent (docs/model.md §5: 1e5 transitions; docs/model.md §6: it never leaves the agent).

Storage is ONE preallocated ``float32`` numpy array of shape ``(capacity, W)``; each row is a
transition laid out as::

    [ obs (D) | action (1) | reward (1) | next_obs (D) | terminated (1) ]     W = 2*D + 3

so that sampling a batch is a single row gather (one op, not five). The buffer is a ring: once
full, the oldest transition is overwritten. The compiled update (:mod:`fedcharge.learner.update`)
draws its batch indices itself and gathers the rows from :meth:`ReplayBuffer.device_rows`, the
storage as a ``jax.Array`` (on the CPU a view of the same memory, no copy).

Only *terminated* (a true end of the MDP: the EV departs) is stored, not *truncated*: the
critic target bootstraps through a time-limit truncation (``done`` in the target is
``terminated``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

ArrayLike = Any


class ReplayBuffer:
    """Ring buffer of ``capacity`` transitions of an ``obs_dim``-dimensional observation, 1-D action.

    Parameters
    ----------
    obs_dim:
        D, the length of an observation.
    capacity:
        Number of transitions kept (``cfg.buffer_size``).
    """

    ACTION_DIM = 1

    def __init__(self, obs_dim: int, capacity: int) -> None:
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
        self._pos = 0  # next row written
        self._size = 0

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
    @property
    def size(self) -> int:
        """Transitions held (``len(buffer)``)."""
        return self._size

    def split(self, rows: Any) -> dict[str, Any]:
        """Views of a (..., W) array of rows (numpy or jax) as the transition fields.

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

    def device_rows(self, device: jax.Device | None = None) -> jax.Array:
        """The whole storage, (capacity, W), as a ``jax.Array`` for the compiled update to index
        (rows past ``len(buffer)`` are zeros and never drawn).

        On the CPU this is a view of the numpy storage (JAX aliases an aligned numpy array): the
        caller must finish every computation that reads it (block on its results) before the
        buffer is written again, as :meth:`SACAgent.update` does. On another device it is a copy.
        """
        return jnp.asarray(self._data) if device is None else jax.device_put(self._data, device)

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """A batch of ``batch_size`` transitions (uniform, with replacement) as float32 numpy copies.

        Keys and shapes as :meth:`split`. (The update draws its own batches inside the compiled loop;
        this is for inspection and tests.)
        """
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return self.split(self._data[rng.integers(0, self._size, batch_size)])

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        """The filled part only, so persisting it costs what was collected, not the capacity.

        Rows are in storage order (``rows[:len]``) together with ``pos``, the next row written,
        so a restored buffer samples exactly the same transitions for the same batch indices;
        oldest first is ``np.roll(rows, -pos, axis=0)`` (and ``pos == len`` until the ring is full).
        Keys: ``obs`` (n, D), ``action`` (n, 1), ``reward`` (n,), ``next_obs`` (n, D),
        ``terminated`` (n,) float32 numpy copies; ``obs_dim``, ``capacity``, ``pos``.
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
