"""Replay buffer of one agent (docs/model.md §5: 1e5 transitions; docs/model.md §6: it never leaves the agent).

Storage is ONE preallocated ``float32`` numpy array of shape ``(capacity, W)``; each row is a
transition laid out as::

    [ obs (D) | action (1) | reward (1) | next_obs (D) | terminated (1) ]     W = 2*D + 3

so that sampling a batch is a single row gather (one op, not five). The buffer is a ring: once
full, the oldest transition is overwritten. The compiled update (:mod:`fedcharge.learner.update`)
draws its batch indices itself and gathers the rows from :meth:`ReplayBuffer.device_rows`, a copy
of the storage on the learner's device kept up to date block by block: a round that added 20
transitions moves one block of :data:`SYNC_BLOCK_ROWS` rows to it, not the whole capacity.

Only *terminated* (a true end of the MDP: the EV departs) is stored, not *truncated*: the
critic target bootstraps through a time-limit truncation (``done`` in the target is
``terminated``).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

ArrayLike = Any

SYNC_BLOCK_ROWS = 256
"""Rows per block of the device copy (:meth:`ReplayBuffer.device_rows`): a block written since the last
update is copied whole (one shape, one compiled program)."""


@functools.partial(jax.jit, donate_argnums=0)
def _write_block(copy: jax.Array, rows: jax.Array, start: jax.Array) -> jax.Array:
    """``copy`` (donated: written in place) with ``rows`` written from row ``start`` on."""
    return jax.lax.dynamic_update_slice(copy, rows, (start, jnp.zeros((), start.dtype)))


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
        self._copy: jax.Array | None = None  # device_rows' copy of _data, and the device it is on
        self._copy_device: jax.Device | None = None
        self._dirty: set[int] = set()  # blocks of rows written since the copy was last brought up to date

    def _written(self, start: int, stop: int) -> None:
        """Rows ``start:stop`` of the storage have changed (the device copy's blocks of them are stale)."""
        if stop > start:
            self._dirty.update(range(start // SYNC_BLOCK_ROWS, (stop - 1) // SYNC_BLOCK_ROWS + 1))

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
        self._written(self._pos, self._pos + 1)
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
            self._written(0, self.capacity)
            self._pos = 0
            self._size = self.capacity
            return
        end = self._pos + n
        if end <= self.capacity:
            self._data[self._pos : end] = rows
            self._written(self._pos, end)
        else:
            k = self.capacity - self._pos
            self._data[self._pos :] = rows[:k]
            self._data[: n - k] = rows[k:]
            self._written(self._pos, self.capacity)
            self._written(0, n - k)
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
        """The whole storage, (capacity, W), as a ``jax.Array`` on ``device`` (default: JAX's default
        device) for the compiled update to index (rows past ``len(buffer)`` are never drawn).

        A copy, equal to the storage when returned, kept between calls: the first call (and one on
        another device) copies the whole storage; a later one copies only the blocks of
        :data:`SYNC_BLOCK_ROWS` rows written since. The previous call's array is invalid afterwards
        (its memory is reused): pass each one to one computation.
        """
        device = device if device is not None else jax.devices()[0]
        block = SYNC_BLOCK_ROWS
        # copies of the host rows: a device array may alias the numpy memory it was made from
        if self._copy is None or self._copy_device != device or self.capacity < block:
            self._copy, self._copy_device = jax.device_put(self._data.copy(), device), device
        else:
            for k in sorted(self._dirty):
                start = min(k * block, self.capacity - block)
                rows = jax.device_put(self._data[start:start + block].copy(), device)
                self._copy = _write_block(self._copy, rows, jax.device_put(np.int32(start), device))
        self._dirty.clear()
        return self._copy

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
        self._copy = None  # device_rows copies the whole storage next
        self._dirty.clear()
        if n:
            self.add_batch(d["obs"], d["action"], d["reward"], d["next_obs"], d["terminated"])
        self._pos = int(d.get("pos", n)) % self.capacity
