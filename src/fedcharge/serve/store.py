"""Everything a CSMS serves, in one SQLite file (``RUN_DIR/serve.sqlite``, or ``fedcharge serve --db PATH``):
the charge points' connections, each transaction with what its charger said and the defaults used, every
reading, every hourly step (state, action, setpoint, price, energy, cost, reward) and every flag.

Each write is committed at once (WAL journal), so a CSMS that is killed loses nothing it has answered for.
"""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

SCHEMA = """
CREATE TABLE IF NOT EXISTS connections (
  cp_id TEXT NOT NULL, ocpp TEXT NOT NULL, connected_at TEXT NOT NULL, disconnected_at TEXT);
CREATE TABLE IF NOT EXISTS transactions (
  transaction_id TEXT PRIMARY KEY, cp_id TEXT NOT NULL, evse_id INTEGER NOT NULL, started TEXT NOT NULL,
  arrival_h INTEGER NOT NULL, soc_arrival REAL, departure_h INTEGER, soc_departure REAL, anxious_h INTEGER,
  d2 REAL, defaults_used TEXT, ended TEXT, soc_end REAL, status TEXT NOT NULL DEFAULT 'open');
CREATE TABLE IF NOT EXISTS readings (
  cp_id TEXT NOT NULL, transaction_id TEXT, timestamp TEXT NOT NULL, hour INTEGER NOT NULL, soc REAL,
  energy_wh REAL, power_w REAL);
CREATE TABLE IF NOT EXISTS steps (
  cp_id TEXT NOT NULL, transaction_id TEXT NOT NULL, hour INTEGER NOT NULL, k INTEGER NOT NULL,
  timestamp TEXT NOT NULL, soc REAL NOT NULL, soc_end REAL NOT NULL, action_requested REAL NOT NULL,
  action REAL NOT NULL, setpoint_w REAL NOT NULL, sent_w REAL NOT NULL, price_usd_per_mwh REAL NOT NULL,
  energy_kwh REAL NOT NULL, cost_usd REAL NOT NULL, reward REAL NOT NULL, profile_status TEXT,
  uncontrolled_cost_usd REAL,
  PRIMARY KEY (transaction_id, k));
CREATE TABLE IF NOT EXISTS flags (
  cp_id TEXT NOT NULL, transaction_id TEXT, at TEXT NOT NULL, why TEXT NOT NULL);
"""


class ServeStore:
    """The CSMS's SQLite database (created where missing; an existing one is continued)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.db = sqlite3.connect(self.path, isolation_level=None)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")
            self.db.executescript(SCHEMA)
        except (OSError, sqlite3.Error) as exc:
            raise OSError(f"{self.path}: cannot open the CSMS database ({exc})") from None

    def _write(self, sql: str, args: tuple[Any, ...]) -> None:
        self.db.execute(sql, args)

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """The writes inside as one transaction, committed at the end (a control step's rows: one commit)."""
        self.db.execute("BEGIN")
        try:
            yield
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        self.db.execute("COMMIT")

    def connected(self, cp_id: str, ocpp: str, at: str) -> None:
        self._write("INSERT INTO connections (cp_id, ocpp, connected_at) VALUES (?, ?, ?)", (cp_id, ocpp, at))

    def disconnected(self, cp_id: str, at: str) -> None:
        self._write("UPDATE connections SET disconnected_at = ? WHERE cp_id = ? AND disconnected_at IS NULL",
                    (at, cp_id))

    def started(self, tx: str, cp_id: str, evse_id: int, at: str, arrival_h: int, soc: float | None) -> None:
        self._write("INSERT OR IGNORE INTO transactions (transaction_id, cp_id, evse_id, started, arrival_h, "
                    "soc_arrival) VALUES (?, ?, ?, ?, ?, ?)", (tx, cp_id, evse_id, at, arrival_h, soc))

    def planned(self, tx: str, soc: float, departure_h: int, soc_departure: float, anxious_h: int, d2: float,
                defaults_used: list[str]) -> None:
        self._write("UPDATE transactions SET soc_arrival = ?, departure_h = ?, soc_departure = ?, anxious_h = ?, "
                    "d2 = ?, defaults_used = ? WHERE transaction_id = ?",
                    (soc, departure_h, soc_departure, anxious_h, d2, json.dumps(defaults_used), tx))

    def ended(self, tx: str, at: str, soc: float | None) -> None:
        self._write("UPDATE transactions SET ended = ?, soc_end = ?, status = 'ended' WHERE transaction_id = ?",
                    (at, soc, tx))

    def reading(self, cp_id: str, tx: str | None, at: str, hour: int, soc: float | None,
                energy_wh: float | None, power_w: float | None) -> None:
        self._write("INSERT INTO readings VALUES (?, ?, ?, ?, ?, ?, ?)", (cp_id, tx, at, hour, soc, energy_wh, power_w))

    def step(self, cp_id: str, tx: str, row: dict[str, Any]) -> None:
        cols = ("hour", "k", "timestamp", "soc", "soc_end", "action_requested", "action", "setpoint_w", "sent_w",
                "price_usd_per_mwh", "energy_kwh", "cost_usd", "reward", "profile_status", "uncontrolled_cost_usd")
        self._write(f"INSERT OR REPLACE INTO steps (cp_id, transaction_id, {', '.join(cols)}) VALUES "
                    f"({', '.join('?' * (len(cols) + 2))})", (cp_id, tx, *(row.get(c) for c in cols)))

    def profile_status(self, tx: str, k: int, status: str) -> None:
        self._write("UPDATE steps SET profile_status = ? WHERE transaction_id = ? AND k = ?", (status, tx, k))

    def flag(self, cp_id: str, tx: str | None, at: str, why: str) -> None:
        self._write("INSERT INTO flags VALUES (?, ?, ?, ?)", (cp_id, tx, at, why))

    def open_transactions(self) -> list[dict[str, Any]]:
        """The transactions not ended, in the order they started, each with its steps (ordered by k)."""
        txs = self.rows("SELECT * FROM transactions WHERE status = 'open' ORDER BY rowid")
        for t in txs:
            t["steps"] = self.rows("SELECT * FROM steps WHERE transaction_id = ? ORDER BY k", (t["transaction_id"],))
        return txs

    def latest_hour(self) -> int:
        """The newest hour a reading or a step names (-1: none)."""
        got = self.rows("SELECT MAX(h) AS h FROM (SELECT MAX(hour) AS h FROM readings UNION ALL "
                        "SELECT MAX(hour) FROM steps UNION ALL SELECT MAX(arrival_h) FROM transactions)")
        return -1 if not got or got[0]["h"] is None else int(got[0]["h"])

    def rows(self, sql: str, args: tuple[Any, ...] = ()) -> list[Any]:
        """Rows of a query, by column name."""
        cur = self.db.execute(sql, args)
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r)) for r in cur.fetchall()]

    def close(self) -> None:
        self.db.close()
