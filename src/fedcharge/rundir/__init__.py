"""A run on disk: the run directory's layout (:class:`RunDir`), its files' atomic writes, its lock,
what a run records (:mod:`~fedcharge.rundir.recorder`) and where ``--resume`` continues
(:mod:`~fedcharge.rundir.resume`)."""

from fedcharge.rundir.files import (
                                    CorruptFileError,
                                    atomic_write,
                                    check_zip,
                                    file_digest,
                                    is_intact,
                                    link_or_copy,
                                    save_weights,
                                    sync_dirs_at_end,
                                    write_json,
                                    write_text,
)
from fedcharge.rundir.layout import AgentStates, RunDir
from fedcharge.rundir.lock import RunDirBusyError, RunLock

__all__ = ["AgentStates", "CorruptFileError", "RunDir", "RunDirBusyError", "RunLock", "atomic_write", "check_zip",
           "file_digest", "is_intact", "link_or_copy", "save_weights", "sync_dirs_at_end", "write_json", "write_text"]
