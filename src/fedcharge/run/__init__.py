"""A training run on disk: the run directory's layout (:class:`RunDir`), its agents, its recorder."""

from fedcharge.run.rundir import AgentStates, RunDir, atomic_write, save_weights, write_json, write_text

__all__ = ["AgentStates", "RunDir", "atomic_write", "save_weights", "write_json", "write_text"]
