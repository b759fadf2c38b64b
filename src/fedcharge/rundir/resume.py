"""Where ``fedcharge train --resume`` continues a run: the newest round whose files read back intact.

Pure run-directory logic (:class:`~fedcharge.rundir.RunDir`, no Flower): run.json's last completed
round, its global checkpoint and the agents' state files of that round (metrics.csv says which agents
trained in it).
"""

from __future__ import annotations

from typing import Any

from fedcharge.config import Config, ConfigError, changed_settings
from fedcharge.rundir import RunDir, is_intact
from fedcharge.rundir.layout import LegacyStatesError

#: the settings ``--resume`` may change from what run.json records (``--rounds`` extends a run)
RESUMABLE_CHANGES = ("federation.num_rounds",)


def check_resumable(out: RunDir, info: dict[str, Any], cfg: Config, warn: Any) -> None:
    """Refuse (:class:`ConfigError`, naming every setting that changed) to ``--resume`` with a config other
    than the one run.json records the run was trained with: an edited config.yaml would have one agent's
    learned state drive another user type, and metrics.csv mix the two. Only ``federation.num_rounds``
    (``--rounds``) may change. A run.json of an older fedcharge that records no config is resumed with a
    warning. A run whose agent states fedcharge 0.1's PyTorch learner wrote is refused, naming them."""
    try:
        out.state.check_not_legacy()
    except LegacyStatesError as exc:
        raise ConfigError(f"--resume: {exc}") from None
    trained = out.trained_config()
    if trained is None:
        warn(f"--resume: {out.info} records no config (an older fedcharge): {out.config} is not checked "
             "against the config the run was trained with")
        return
    changed = {k: v for k, v in changed_settings(cfg, trained).items() if k not in RESUMABLE_CHANGES}
    if changed:
        raise ConfigError(
            f"--resume: {out.config} differs from the config the run in {out.path} was trained with (run.json) in "
            f"{len(changed)} setting(s): " + "; ".join(f"{k}: {old!r} -> {new!r}" for k, (old, new) in changed.items())
            + ". Only federation.num_rounds (--rounds) may change; restore the file, or train a new run "
            "(--overwrite or another --out)")


def resume_round(out: RunDir, n_agents: int, warn: Any, states_on_disk: bool = True) -> int:
    """The round ``--resume`` continues after: run.json's last completed round, or the newest round
    before it whose global checkpoint and the state file of every agent that trained in it
    (``states_on_disk``: the run keeps them in DIR/state; every agent where metrics.csv does not say, a
    sampled fleet's agents of that round where it does) read back intact; run.json is set back to it
    (with a warning naming the files used; after round 0, nothing trained yet, the run starts anew from
    the initial model of ``federation.seed``). A missing state file counts as a damaged one: no agent
    silently restarts with an empty replay buffer. An agent not sampled in a round continues from its
    newest state of an earlier round, as it would have."""
    info = out.read_info()
    done = int(info.get("rounds_completed", 0))
    states = out.state
    trained = _agents_by_round(out) if states_on_disk else {}

    def with_states(r: int) -> list[int]:
        return [] if not states_on_disk else sorted(trained.get(r, range(n_agents)))

    for r in range(done, 0, -1):
        bad = [p for p in [out.weights_path("global", r)] + [states.file(i, r) for i in with_states(r)]
               if not is_intact(p)]
        if not bad:
            break
        warn(f"--resume: round {r} cannot be resumed from ({', '.join(str(p) for p in bad)} missing, truncated "
             "or corrupt); trying the round before")
    else:  # round 0: nothing trained yet; the initial model is rebuilt from federation.seed, as a new run's
        r = 0
    if r != done:
        used = ([str(out.weights_path("global", r))] + [str(states.file(i, r)) for i in with_states(r)] if r else
                ["the initial model (federation.seed), as a new run starts"])
        warn(f"--resume: continuing after round {r} from {', '.join(used)}")
        info["rounds_completed"] = r
        out.write_info(info)
    return r


def _agents_by_round(out: RunDir) -> dict[int, set[int]]:
    """{round: the agents whose reply metrics.csv records as ok}: who trained (and saved a state) when."""
    if not out.metrics.is_file():
        return {}
    per: dict[int, set[int]] = {}
    for row in out.read_csv(out.metrics):
        if row.get("status") == "ok" and str(row.get("agent", "")).isdigit():
            per.setdefault(int(row["round"]), set()).add(int(row["agent"]))
    return per
