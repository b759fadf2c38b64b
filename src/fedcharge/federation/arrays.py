"""The model as Flower carries it: the flat weights dict <-> Flower's ArrayRecord.

What crosses the network (docs/model.md §6): one ArrayRecord of the flat weights dict of
:meth:`SACAgent.get_weights` (keys ``actor.*``, ``critic1.*``, ``critic2.*``) and one
MetricRecord of the scalars in :data:`fedcharge.metrics.ALLOWED_METRICS`. Replay buffers,
targets, alpha and optimiser states never leave a node.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # flwr: imported where used (keeps the CLI's start-up fast)
    from flwr.app import Array, ArrayRecord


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
