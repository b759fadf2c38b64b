"""Every patch fedcharge makes to a third-party library's internals, in one place.

Each one names the version it was written against and why it is there, and has a check that raises
:class:`InternalsChanged` where the installed version no longer has what it patches
(``tests/test_patches.py`` runs every check, so a new pinned Flower or Ray fails loudly there, not
silently at run time). At run time a failed check only logs a warning and leaves the library as it is
(slower, still correct).

1. **Flower 1.42, simulation runtime: message polling** (:func:`tune_grid`, :func:`fast_message_polling`).
   Flower's simulation runtime hands messages between the ServerApp and the ClientApps by polling its
   in-memory LinkState: the ServerApp's :class:`~flwr.superlink.grid.InMemoryGrid` sleeps
   ``pull_interval`` (0.1 s) between looks for replies, and the runtime's extractor thread
   (``flwr.server.superlink.fleet.vce.vce_api.add_messages_to_queue``) waits 0.1 s between looks for
   new requests. Each round therefore waits up to 0.2 s (about 0.1 s on average) for nothing; with
   rounds of ~0.1 s of local training that is most of a round's wall time. fedcharge shortens both to
   :data:`POLL_S` and changes nothing else of Flower: the grid's ``pull_interval`` is a public
   constructor argument, set on the grid the ServerApp receives (:func:`tune_grid`, which the
   embedded runtime hands to ``make_server_app(on_grid=...)``); the extractor is wrapped
   (:func:`fast_message_polling`, for the duration of one ``run_simulation``) so that its
   ``f_stop.wait(t)`` waits at most :data:`POLL_S`: the function itself, its loop and its stop event
   are Flower's. A poll costs a few microseconds per node (a dict look-up under a lock), so 200
   polls/s of a few nodes cost nothing measurable; since each poll looks at every node, a fleet's
   interval grows with its size (:func:`extractor_interval`: 5 ms up to 100 nodes, Flower's 0.1 s
   from 2,000). Check: :func:`check_flower_internals`.
2. **Ray 2.x (as installed with flwr[simulation] 1.42): its SIGTERM handler**
   (:func:`ray_keeps_our_sigterm`). ``ray.init`` replaces the process's SIGTERM handler (through
   ``ray._private.utils.set_sigterm_handler``) with one raising ``SystemExit``; while training,
   fedcharge keeps its own (:meth:`fedcharge.launch.supervisor.ProcessSupervisor.signals`), which
   cancels Ray's abort timer and stops the run within seconds. Check: :func:`check_ray_internals`.
3. **Flower 1.42, simulation runtime: which Ray actor runs a node** (:func:`node_affine_actors`).
   Flower's ``BasicActorPool.submit`` hands a node's message to the idle actor it pushed back last (a
   stack), so with N nodes on N actors a node lands on the actor that ran it the round before about
   1 in N times. A ClientApp process keeps the agent it trained last in memory and reads its state
   file back only where another process trained it since
   (:class:`~fedcharge.federation.node_store.NodeStore`): every move costs a read of the agent's
   state. While inside :func:`node_affine_actors`, ``submit`` takes the actor that ran the node last
   where that one is idle, else Flower's choice; what runs, and where the reply goes, are Flower's.
   Check: :func:`check_actor_pool_internals`.
4. **Flower 1.42, simulation runtime: Ray shut down under running calls** (:func:`ray_outlives_its_callers`).
   When the runtime stops (an interrupt, a failure), ``RayBackend.terminate`` ends the idle actors and
   calls ``ray.shutdown()`` at once, while Flower's worker threads may still wait in ``ray.get`` for a
   busy actor's reply. A Ray call after the shutdown makes Ray's core worker end the whole process with
   exit code 1 ("The core worker has already been shutdown"), before fedcharge can mark the run
   interrupted and exit 130 / 143. While inside, ``terminate`` first refuses new calls, ends the busy
   actors (``ray.kill``: their callers' ``ray.get`` raises at once) and waits up to
   :data:`CALLERS_WAIT_S` for the calls to return; then Flower's own ``terminate`` runs. A normal end
   has no call under way and is unchanged. Check: :func:`check_backend_internals`.
"""

from __future__ import annotations

import contextlib
import inspect
import logging
import threading
from collections.abc import Iterator
from typing import Any

POLL_S = 0.005
"""Seconds between two polls of Flower's in-memory LinkState (Flower's default: 0.1 s)."""
SCAN_BUDGET_S_PER_NODE = 5e-5
"""The extractor's poll looks at every node in turn (a few µs each): its interval grows by this much per
node, so that a fleet's scans take about a tenth of a core (3,000 nodes: Flower's own 0.1 s)."""
FLOWER_POLL_S = 0.1


def extractor_interval(num_nodes: int, poll_s: float = POLL_S) -> float:
    """Seconds between two looks for new requests with ``num_nodes`` simulated nodes: ``poll_s`` for a
    few nodes, longer for a fleet (:data:`SCAN_BUDGET_S_PER_NODE`), never longer than Flower's 0.1 s."""
    return min(FLOWER_POLL_S, max(poll_s, num_nodes * SCAN_BUDGET_S_PER_NODE))

_EXTRACTOR = "add_messages_to_queue"
_EXTRACTOR_PARAMS = ["state", "queue", "nodes_mapping", "f_stop"]


class InternalsChanged(RuntimeError):
    """A patched library no longer has the internals a patch of this module expects."""


#: the name the Flower check raises (kept: the same class)
FlowerInternalsChanged = InternalsChanged


def _patchable(check: Any, left_alone: str) -> bool:
    """Whether ``check()`` passes; where it raises :class:`InternalsChanged`, log ``left_alone: <why>``."""
    try:
        check()
    except InternalsChanged as exc:
        logging.getLogger(__name__).warning("%s: %s", left_alone, exc)
        return False
    return True


def _raise_if_flower_changed(problems: list[str]) -> None:
    """Raise :class:`InternalsChanged` naming the installed Flower and ``problems`` (none: return)."""
    if problems:
        import flwr  # flwr: for its version in the message

        raise InternalsChanged(f"flwr {flwr.__version__}: " + "; ".join(problems))


def check_flower_internals() -> None:
    """Raise :class:`FlowerInternalsChanged` unless Flower's simulation runtime is as this module
    expects: ``InMemoryGrid(pull_interval=...)`` kept as the attribute ``pull_interval`` and read in
    ``send_and_receive``; ``vce_api.add_messages_to_queue(state, queue, nodes_mapping, f_stop)``
    that waits with ``f_stop.wait`` and is looked up by name in ``vce_api.run_api``."""
    # flwr: only the simulation runtime needs these (keeps the CLI's start-up fast)
    from flwr.server.superlink.fleet.vce import vce_api
    from flwr.superlink.grid import InMemoryGrid

    problems = []
    if "pull_interval" not in inspect.signature(InMemoryGrid.__init__).parameters:
        problems.append("InMemoryGrid.__init__ has no pull_interval parameter")
    if "pull_interval" not in InMemoryGrid.send_and_receive.__code__.co_names:
        problems.append("InMemoryGrid.send_and_receive no longer reads self.pull_interval")
    fn = getattr(vce_api, _EXTRACTOR, None)
    fn = getattr(fn, "__wrapped__", fn)
    if not callable(fn):
        problems.append(f"vce_api.{_EXTRACTOR} is gone")
    else:
        params = list(inspect.signature(fn).parameters)
        if params != _EXTRACTOR_PARAMS:
            problems.append(f"vce_api.{_EXTRACTOR} takes {params}, not {_EXTRACTOR_PARAMS}")
        if not {"wait", "is_set"} <= set(fn.__code__.co_names):
            problems.append(f"vce_api.{_EXTRACTOR} no longer polls with f_stop.wait / f_stop.is_set")
    if _EXTRACTOR not in getattr(getattr(vce_api, "run_api", None), "__code__", compile("", "", "exec")).co_names:
        problems.append(f"vce_api.run_api no longer starts {_EXTRACTOR} by its module-level name")
    _raise_if_flower_changed(problems)


class _CappedWait:
    """An event whose ``wait(timeout)`` waits at most ``cap`` seconds (everything else: the event's)."""

    def __init__(self, event: threading.Event, cap: float) -> None:
        self._event, self._cap = event, cap

    def wait(self, timeout: float | None = None) -> bool:
        return self._event.wait(self._cap if timeout is None else min(timeout, self._cap))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._event, name)


def tune_grid(grid: Any, poll_s: float = POLL_S) -> bool:
    """Set the ServerApp's grid to poll for replies every ``poll_s`` seconds where it is Flower's
    in-memory grid (the simulation runtime's); any other grid is left alone. Returns whether it did."""
    # flwr: the ServerApp imports it anyway; kept local so this module loads without flwr
    from flwr.superlink.grid import InMemoryGrid

    if not isinstance(grid, InMemoryGrid):
        return False
    grid.pull_interval = min(float(grid.pull_interval), poll_s)
    return True


@contextlib.contextmanager
def fast_message_polling(poll_s: float = POLL_S) -> Iterator[bool]:
    """While inside, Flower's simulation runtime looks for new requests every ``poll_s`` seconds
    (yields whether it does: ``False`` with a warning where Flower's internals differ)."""
    # flwr: only the simulation runtime needs it (keeps the CLI's start-up fast)
    from flwr.server.superlink.fleet.vce import vce_api

    if not _patchable(check_flower_internals, "Flower's polling intervals left as they are"):
        yield False
        return
    orig = getattr(vce_api, _EXTRACTOR)

    def extractor(state: Any, queue: Any, nodes_mapping: Any, f_stop: threading.Event) -> None:
        orig(state, queue, nodes_mapping, _CappedWait(f_stop, extractor_interval(len(nodes_mapping), poll_s)))

    extractor.__wrapped__ = orig  # type: ignore[attr-defined]  # check_flower_internals looks through it
    setattr(vce_api, _EXTRACTOR, extractor)
    try:
        yield True
    finally:
        setattr(vce_api, _EXTRACTOR, orig)


# ----------------------------------------------------------------------------- 2. Ray's SIGTERM handler
def check_ray_internals() -> None:
    """Raise :class:`InternalsChanged` unless ``ray._private.utils.set_sigterm_handler(handler)`` exists
    and ``ray.init`` (its worker module) still calls it by that module-level name."""
    # ray: installed with flwr[simulation]; only training needs it
    import ray
    import ray._private.utils as ray_utils
    import ray._private.worker as ray_worker

    problems = []
    fn = getattr(ray_utils, "set_sigterm_handler", None)
    if not callable(fn):
        problems.append("ray._private.utils.set_sigterm_handler is gone")
    elif list(inspect.signature(fn).parameters) != ["sigterm_handler"]:
        problems.append(f"set_sigterm_handler takes {list(inspect.signature(fn).parameters)}, not ['sigterm_handler']")
    if "set_sigterm_handler" not in inspect.getsource(ray_worker):
        problems.append("ray._private.worker no longer calls set_sigterm_handler")
    if problems:
        raise InternalsChanged(f"ray {ray.__version__}: " + "; ".join(problems))


@contextlib.contextmanager
def ray_keeps_our_sigterm() -> Iterator[None]:
    """While inside, ``ray.init`` leaves the process's SIGTERM handler as it is (see the module's
    patch 2); outside, Ray's own behaviour is back."""
    # ray: installed with flwr[simulation]; only training needs it
    import ray._private.utils as ray_utils

    if not _patchable(check_ray_internals, "Ray's SIGTERM handler left as it is"):
        yield
        return
    orig = ray_utils.set_sigterm_handler
    ray_utils.set_sigterm_handler = lambda sigterm_handler: None
    try:
        yield
    finally:
        ray_utils.set_sigterm_handler = orig


# ----------------------------------------------------------------------------- 3. node-affine actors
_SUBMIT_PARAMS = ["self", "actor_fn", "job"]


def check_actor_pool_internals() -> None:
    """Raise :class:`InternalsChanged` unless Flower's ``BasicActorPool.submit(self, actor_fn, job)`` takes
    its actor with ``self.pool.pop()`` from the idle actors' list ``pool`` and ``job`` is
    ``(app_fn, message, cid, context)``."""
    # flwr: only the simulation runtime needs it (keeps the CLI's start-up fast)
    from flwr.simulation.ray_transport.ray_actor import BasicActorPool

    problems = []
    fn = getattr(BasicActorPool.submit, "__wrapped__", BasicActorPool.submit)
    params = list(inspect.signature(fn).parameters)
    if params != _SUBMIT_PARAMS:
        problems.append(f"BasicActorPool.submit takes {params}, not {_SUBMIT_PARAMS}")
    src = inspect.getsource(fn)
    if "self.pool.pop()" not in src or "app_fn, mssg, cid, context = job" not in src:
        problems.append("BasicActorPool.submit no longer pops an idle actor from self.pool for a "
                        "(app_fn, message, cid, context) job")
    _raise_if_flower_changed(problems)


@contextlib.contextmanager
def node_affine_actors() -> Iterator[bool]:
    """While inside, Flower's actor pool gives a node's message to the actor that ran that node last
    where it is idle (see the module's patch 3; yields whether it does: ``False`` with a warning where
    Flower's internals differ)."""
    # flwr: only the simulation runtime needs it (keeps the CLI's start-up fast)
    from flwr.simulation.ray_transport.ray_actor import BasicActorPool

    if not _patchable(check_actor_pool_internals, "Flower's actor pool left as it is"):
        yield False
        return
    orig = BasicActorPool.submit
    lock = threading.Lock()
    last: dict[tuple[int, str], Any] = {}  # (pool, node's cid) -> the actor that ran it last

    def submit(self: Any, actor_fn: Any, job: tuple[Any, Any, str, Any]) -> Any:
        key = (id(self), str(job[2]))
        with lock:  # Flower's worker threads submit concurrently
            prev = last.get(key)
            at = next((i for i, a in enumerate(self.pool) if a is prev), None)
            if at is not None:  # move it to the top of the stack: Flower's own pop takes it
                self.pool.append(self.pool.pop(at))
            future = orig(self, actor_fn, job)
            last[key] = self._future_to_actor[future]
        return future

    submit.__wrapped__ = orig  # type: ignore[attr-defined]  # check_actor_pool_internals looks through it
    BasicActorPool.submit = submit  # type: ignore[method-assign]
    try:
        yield True
    finally:
        BasicActorPool.submit = orig  # type: ignore[method-assign]


# ----------------------------------------------------------------------------- 4. Ray shut down after its callers
_PROCESS_PARAMS = ["self", "message", "context"]
CALLERS_WAIT_S = 10.0
"""Seconds :func:`ray_outlives_its_callers` waits for the ClientApp calls under way to end before Ray shuts down."""


def check_backend_internals() -> None:
    """Raise :class:`InternalsChanged` unless Flower's ``RayBackend.process_message(self, message, context)``
    runs a message on an actor of ``self.pool`` (whose busy actors are the values of ``_future_to_actor``)
    and ``RayBackend.terminate(self)`` shuts Ray down."""
    # flwr: only the simulation runtime needs it (keeps the CLI's start-up fast)
    from flwr.server.superlink.fleet.vce.backend.raybackend import RayBackend
    from flwr.simulation.ray_transport.ray_actor import BasicActorPool

    problems = []
    process = getattr(RayBackend.process_message, "__wrapped__", RayBackend.process_message)
    params = list(inspect.signature(process).parameters)
    if params != _PROCESS_PARAMS:
        problems.append(f"RayBackend.process_message takes {params}, not {_PROCESS_PARAMS}")
    if "self.pool.submit" not in inspect.getsource(process):
        problems.append("RayBackend.process_message no longer submits to self.pool")
    terminate = getattr(RayBackend.terminate, "__wrapped__", RayBackend.terminate)
    if list(inspect.signature(terminate).parameters) != ["self"] or "shutdown" not in terminate.__code__.co_names:
        problems.append("RayBackend.terminate(self) no longer shuts Ray down")
    submit = getattr(BasicActorPool.submit, "__wrapped__", BasicActorPool.submit)
    if "self._future_to_actor[future] = actor" not in inspect.getsource(submit):
        problems.append("BasicActorPool.submit no longer keeps its busy actors in _future_to_actor")
    _raise_if_flower_changed(problems)


@contextlib.contextmanager
def ray_outlives_its_callers(wait_s: float = CALLERS_WAIT_S) -> Iterator[bool]:
    """While inside, Flower's Ray backend ends the ClientApp calls under way before it shuts Ray down
    (see the module's patch 4; yields whether it does: ``False`` with a warning where Flower's
    internals differ)."""
    # flwr and ray: only the simulation runtime needs them (keeps the CLI's start-up fast)
    import ray
    from flwr.server.superlink.fleet.vce.backend.raybackend import RayBackend

    if not _patchable(check_backend_internals, "Flower's Ray backend left as it is"):
        yield False
        return
    orig_process, orig_terminate = RayBackend.process_message, RayBackend.terminate
    calls = threading.Condition()
    state = {"busy": 0, "closing": False}

    def process_message(self: Any, message: Any, context: Any) -> Any:
        with calls:
            if state["closing"]:  # Flower's worker reports it as the message's error, as any failed call
                raise RuntimeError("the simulation runtime is shutting down")
            state["busy"] += 1
        try:
            return orig_process(self, message, context)
        finally:
            with calls:
                state["busy"] -= 1
                calls.notify_all()

    def terminate(self: Any) -> None:
        with calls:
            state["closing"] = True
            busy = state["busy"] > 0
        if busy and self.pool is not None:  # their ray.get returns (RayActorError) once the actor is gone
            for actor in list(self.pool._future_to_actor.values()):
                with contextlib.suppress(Exception):
                    ray.kill(actor, no_restart=True)
        with calls:
            if not calls.wait_for(lambda: state["busy"] == 0, timeout=wait_s):
                logging.getLogger(__name__).warning("%d ClientApp call(s) still under way after %.0f s; Ray "
                                                    "shuts down under them", state["busy"], wait_s)
        orig_terminate(self)

    process_message.__wrapped__ = orig_process  # type: ignore[attr-defined]  # the check looks through them
    terminate.__wrapped__ = orig_terminate  # type: ignore[attr-defined]
    RayBackend.process_message, RayBackend.terminate = process_message, terminate  # type: ignore[method-assign]
    try:
        yield True
    finally:
        RayBackend.process_message, RayBackend.terminate = orig_process, orig_terminate  # type: ignore[method-assign]
