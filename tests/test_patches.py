"""Every patch of a third-party internal (fedcharge.launch.patches) against the pinned Flower and Ray: the
check of each passes on the installed version, fails loudly where the patched attribute is gone, and the
patch is undone on leaving its context. (Flower's polling patch at work: tests/test_federation.py.)"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

import pytest

from fedcharge.launch import patches
from fedcharge.launch.patches import InternalsChanged

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("check", [patches.check_flower_internals, patches.check_ray_internals,
                                   patches.check_actor_pool_internals, patches.check_backend_internals],
                         ids=["flower-polling", "ray-sigterm", "flower-actor-pool", "flower-ray-backend"])
def test_each_patch_matches_the_pinned_version(check):
    check()


def test_the_flower_check_fails_loudly_where_the_extractor_is_gone(monkeypatch):
    from flwr.server.superlink.fleet.vce import vce_api

    monkeypatch.delattr(vce_api, "add_messages_to_queue")
    with pytest.raises(InternalsChanged, match=r"flwr 1\.42\.\d+: vce_api.add_messages_to_queue is gone"):
        patches.check_flower_internals()


def test_the_flower_check_fails_loudly_where_the_grid_lost_its_pull_interval(monkeypatch):
    from flwr.superlink.grid import InMemoryGrid

    def init(self, state_factory):  # an __init__ without pull_interval
        pass

    monkeypatch.setattr(InMemoryGrid, "__init__", init)
    with pytest.raises(InternalsChanged, match="InMemoryGrid.__init__ has no pull_interval parameter"):
        patches.check_flower_internals()


def test_the_ray_check_fails_loudly_where_set_sigterm_handler_is_gone(monkeypatch):
    import ray._private.utils as ray_utils

    monkeypatch.delattr(ray_utils, "set_sigterm_handler")
    with pytest.raises(InternalsChanged, match=r"ray \d+\.\d+\.\d+: ray._private.utils.set_sigterm_handler is gone"):
        patches.check_ray_internals()


def test_ray_keeps_our_sigterm_only_inside_its_context():
    import signal

    import ray._private.utils as ray_utils

    orig = ray_utils.set_sigterm_handler
    before = signal.getsignal(signal.SIGTERM)
    with patches.ray_keeps_our_sigterm():
        assert ray_utils.set_sigterm_handler is not orig
        ray_utils.set_sigterm_handler(lambda *a: None)  # what ray.init calls: our handler stays
        assert signal.getsignal(signal.SIGTERM) is before
    assert ray_utils.set_sigterm_handler is orig


def test_a_failed_check_leaves_ray_alone_with_a_warning(monkeypatch, caplog):
    import ray._private.utils as ray_utils

    orig = ray_utils.set_sigterm_handler

    def changed() -> None:
        raise InternalsChanged("ray 9.9.9: set_sigterm_handler is gone")

    monkeypatch.setattr(patches, "check_ray_internals", changed)
    with caplog.at_level("WARNING"), patches.ray_keeps_our_sigterm():
        assert ray_utils.set_sigterm_handler is orig
    assert "Ray's SIGTERM handler left as it is: ray 9.9.9" in caplog.text


def test_the_shipped_flower_app_is_the_checkouts():
    """`fedcharge train --runtime superlink` hands `flwr run` the package's own app file (no checkout
    needed); `flwr run .` in a checkout reads pyproject.toml: the two [tool.flwr.app] are the same."""
    shipped = tomllib.loads(resources.files("fedcharge").joinpath("data", "flower_app.toml").read_text())
    checkout = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert shipped["tool"]["flwr"]["app"] == checkout["tool"]["flwr"]["app"]
    assert shipped["project"]["name"] == checkout["project"]["name"]
    assert shipped["project"]["version"] == checkout["project"]["version"]


def _pool_of(actors):
    """Flower's BasicActorPool over stand-in actors (its constructor asks a running Ray for the cluster's size)."""
    from flwr.simulation.ray_transport.ray_actor import BasicActorPool

    pool = BasicActorPool.__new__(BasicActorPool)
    pool.pool, pool.num_actors, pool._future_to_actor = list(actors), len(actors), {}
    return pool


def _runs(pool, cids):
    """Submit one job per node (in this order) to Flower's pool, then let them all finish; which actor ran each."""
    futures = {cid: pool.submit(lambda actor, *_job: object(), (None, None, cid, None)) for cid in cids}
    ran = {cid: pool._future_to_actor[f] for cid, f in futures.items()}
    for f in futures.values():
        pool.add_actor_back_to_pool(f)
    return ran


def test_a_node_runs_on_the_actor_that_ran_it_last_only_inside_the_context():
    """Flower's own pool (a stack of idle actors) moves nodes between actors as the arrival order changes;
    inside node_affine_actors each node keeps its actor; outside, Flower's choice is back."""
    from flwr.simulation.ray_transport.ray_actor import BasicActorPool

    orders = [["0", "1", "2"], ["2", "0", "1"], ["1", "2", "0"], ["0", "2", "1"]]
    pool = _pool_of(["actor-1", "actor-2", "actor-3"])
    flower = [_runs(pool, order) for order in orders]
    assert any(flower[k] != flower[0] for k in range(1, len(orders)))  # Flower's pool moves them
    with patches.node_affine_actors() as on:
        assert on
        affine = [_runs(pool, order) for order in orders]
    assert all(a == affine[0] for a in affine) and sorted(affine[0].values()) == ["actor-1", "actor-2", "actor-3"]
    assert BasicActorPool.submit is getattr(BasicActorPool.submit, "__wrapped__", BasicActorPool.submit)
    fresh = _pool_of(["actor-1", "actor-2", "actor-3"])
    assert [_runs(fresh, order) for order in orders] == flower  # unpatched again: Flower's choices


def test_the_actor_pool_check_fails_loudly_and_leaves_flower_alone(monkeypatch, caplog):
    from flwr.simulation.ray_transport.ray_actor import BasicActorPool

    def submit(self, fn, value):  # another signature
        return None

    monkeypatch.setattr(BasicActorPool, "submit", submit)
    with pytest.raises(InternalsChanged, match=r"flwr 1\.42\.\d+: BasicActorPool.submit takes"):
        patches.check_actor_pool_internals()
    with caplog.at_level("WARNING"), patches.node_affine_actors() as on:
        assert not on and BasicActorPool.submit is submit
    assert "Flower's actor pool left as it is" in caplog.text


@pytest.mark.slow
def test_ray_shuts_down_only_after_the_calls_under_way_have_ended():
    """Flower's RayBackend.terminate shuts Ray down while a worker thread still waits in ray.get for a busy
    actor (a Ray call after the shutdown ends the process with exit code 1). Inside the patch, terminate
    ends the busy actor, the call returns with an error, and only then does Ray shut down; a call that
    comes after is refused without touching Ray."""
    import shutil
    import tempfile
    import threading
    import time
    from types import SimpleNamespace

    import ray
    from flwr.common.constant import PARTITION_ID_KEY
    from flwr.server.superlink.fleet.vce.backend.raybackend import RayBackend

    @ray.remote
    class Busy:  # a ClientApp actor in the middle of a long round
        def run(self, *_job):
            time.sleep(120)

        def terminate(self):  # what Flower's terminate asks of each idle actor
            pass

    ray_tmp = tempfile.mkdtemp(prefix="fcray-")  # short: Ray's socket paths must stay < 108 chars
    ray.init(num_cpus=1, include_dashboard=False, _temp_dir=ray_tmp, logging_level="ERROR")
    try:
        backend = RayBackend.__new__(RayBackend)
        backend.pool, backend.app_fn = _pool_of([Busy.remote()]), lambda: None
        context = SimpleNamespace(node_config={PARTITION_ID_KEY: 0})
        ended: dict[str, object] = {}

        def call():
            try:
                backend.process_message("message", context)
            except Exception as exc:  # what Flower's worker reports as the message's error
                ended.update(error=type(exc).__name__, ray_up=ray.is_initialized(), at=time.monotonic())

        with patches.ray_outlives_its_callers() as on:
            assert on
            worker = threading.Thread(target=call)
            worker.start()
            deadline = time.monotonic() + 30
            while not backend.pool._future_to_actor and time.monotonic() < deadline:  # the call is under way
                time.sleep(0.05)
            assert backend.pool._future_to_actor
            t0 = time.monotonic()
            backend.terminate()
            shut = time.monotonic()
            worker.join(timeout=5)
            assert not ray.is_initialized()
            assert ended["error"] == "ActorDiedError" and ended["ray_up"] is True and ended["at"] <= shut
            assert shut - t0 < patches.CALLERS_WAIT_S
            with pytest.raises(RuntimeError, match="shutting down"):
                backend.process_message("late message", context)
        assert RayBackend.terminate is getattr(RayBackend.terminate, "__wrapped__", RayBackend.terminate)
    finally:
        if ray.is_initialized():
            ray.shutdown()
        shutil.rmtree(ray_tmp, ignore_errors=True)
