"""Result store: one SQLite file (stdlib, WAL) holding every grid cell's runs and episodes.

A cell is keyed by :func:`cell_hash` of its fully resolved config. The invariant the
grid relies on to resume: **a cell has episode rows if and only if its status is
``done``**, and then it has all of them. :meth:`ResultStore.finish` writes a cell in
one transaction, :meth:`ResultStore.mark_running` and :meth:`ResultStore.mark_failed`
drop stale rows in theirs, so a process killed at any moment leaves each cell either
complete or empty.

Only the driver process writes (workers return rows to it); any number of readers
(reports, notebooks) may open the file at the same time thanks to WAL, read-only
(``ResultStore(path, read_only=True)``) so that reading leaves the file as it was.

Schema (version :data:`SCHEMA_VERSION`)::

    meta(key PK, value)
    runs(cell_hash PK, scenario, planner, objective, seed, config_json,
         status in {running, done, failed}, started_at, finished_at, wall_s,
         versions_json, error, attempts)
    episodes(cell_hash, episode_seed, outcome in {success, collision, timeout}, steps,
             distance, then one column per metric field of capo.metrics.METRICS
             (speed, jerk, ade, fde, control_error, planner_fallbacks,
             prediction_fallbacks, planner_ms); PK(cell_hash, episode_seed))
    train_logs(cell_hash, idx, epoch, metrics_json; PK(cell_hash, idx))
    artifacts(cell_hash, kind, path, sha256; PK(cell_hash, kind))
    diagnostics(cell_hash PK, status in {done, failed}, settings_json, metrics_json,
                error, wall_s, finished_at)
    frontier_points(cell_hash, cruise_speed, k, status in {done, failed}, settings_json,
                    reuses_cell, error, wall_s, finished_at, versions_json; PK(cell_hash, cruise_speed, k))
    frontier_episodes(cell_hash, cruise_speed, k, episode_seed, outcome, steps, distance, then the
                      metric columns of episodes; PK(cell_hash, cruise_speed, k, episode_seed))

``diagnostics`` holds the grid's diagnose stage (:mod:`capo.diagnose`): one row per done
cell, the open-loop metrics as JSON (NaN as null) and the settings they were computed
with (frames, seed). A store written before the table existed gets it, empty, on open
(``CREATE TABLE IF NOT EXISTS``; the schema version is unchanged). A cell that runs again
loses its diagnosis with its other rows.

``frontier_points`` / ``frontier_episodes`` hold the grid's frontier stage (:mod:`capo.frontier`):
a done cell's test episodes rerun at another cruise speed [m/s] and test-time K, one point per
(cell, cruise speed, K), written in one transaction with its episodes (a point has episode rows
if and only if it is ``done``). A point with ``reuses_cell = 1`` is the cell's default operating
point: its episodes are the cell's own rows, not copied. A cell that runs again loses its points.

Timestamps are ISO-8601 UTC strings. NaN floats are stored as NULL and read back as
``float("nan")``. A metric column the file lacks (a store written before the metric
existed, or a metric registered since) is added on open with ``ALTER TABLE ADD
COLUMN``; its old rows read NULL (NaN, or the metric's default).

Example::

    with ResultStore(tmp / "results.sqlite") as store:
        store.mark_running(cfg)
        store.finish(cfg, rows, train_log=[{"epoch": 0, "loss": 1.2}], artifacts={}, wall_s=3.0)
        assert cell_hash(cfg) in store.done_hashes()
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import sqlite3
from collections.abc import Collection, Iterator, Mapping, Sequence
from contextlib import contextmanager
from datetime import datetime, timezone
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any

from capo.metrics import BASE_FIELDS, episode_defaults, episode_fields

SCHEMA_VERSION = 1
DEFAULT_PATH = Path("capo-results") / "results.sqlite"
STATUSES = ("running", "done", "failed")
OUTCOMES = ("success", "collision", "timeout")
VERSIONED_PACKAGES = ("torch", "capo", "casadi", "osqp", "numpy")

# The episode columns after cell_hash are capo.metrics.episode_fields(), read at each call
# so that a registered metric is stored too; the type says how to coerce a value.
_BASE_COLUMNS = frozenset(name for name, _ in BASE_FIELDS)
_RUN_KEYS = ("scenario", "planner", "objective", "seed")
_EPISODE_TABLES = ("episodes", "frontier_episodes")  # tables with one column per episode field

_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS meta (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS runs (
    cell_hash TEXT PRIMARY KEY,
    scenario TEXT NOT NULL,
    planner TEXT NOT NULL,
    objective TEXT NOT NULL,
    seed INTEGER NOT NULL,
    config_json TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN {STATUSES!r}),
    started_at TEXT,
    finished_at TEXT,
    wall_s REAL,
    versions_json TEXT,
    error TEXT,
    attempts INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS episodes (
    cell_hash TEXT NOT NULL REFERENCES runs(cell_hash),
    episode_seed INTEGER NOT NULL,
    outcome TEXT NOT NULL CHECK (outcome IN {OUTCOMES!r}),
    steps INTEGER,
    distance REAL,
    PRIMARY KEY (cell_hash, episode_seed)
);
CREATE TABLE IF NOT EXISTS train_logs (
    cell_hash TEXT NOT NULL REFERENCES runs(cell_hash),
    idx INTEGER NOT NULL,
    epoch INTEGER,
    metrics_json TEXT NOT NULL,
    PRIMARY KEY (cell_hash, idx)
);
CREATE TABLE IF NOT EXISTS artifacts (
    cell_hash TEXT NOT NULL REFERENCES runs(cell_hash),
    kind TEXT NOT NULL,
    path TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    PRIMARY KEY (cell_hash, kind)
);
CREATE TABLE IF NOT EXISTS diagnostics (
    cell_hash TEXT PRIMARY KEY REFERENCES runs(cell_hash),
    status TEXT NOT NULL CHECK (status IN ('done', 'failed')),
    settings_json TEXT NOT NULL,
    metrics_json TEXT,
    error TEXT,
    wall_s REAL,
    finished_at TEXT
);
CREATE TABLE IF NOT EXISTS frontier_points (
    cell_hash TEXT NOT NULL REFERENCES runs(cell_hash),
    cruise_speed REAL NOT NULL,
    k INTEGER NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('done', 'failed')),
    settings_json TEXT NOT NULL,
    reuses_cell INTEGER NOT NULL DEFAULT 0,
    error TEXT,
    wall_s REAL,
    finished_at TEXT,
    versions_json TEXT,
    PRIMARY KEY (cell_hash, cruise_speed, k)
);
CREATE TABLE IF NOT EXISTS frontier_episodes (
    cell_hash TEXT NOT NULL,
    cruise_speed REAL NOT NULL,
    k INTEGER NOT NULL,
    episode_seed INTEGER NOT NULL,
    outcome TEXT NOT NULL CHECK (outcome IN {OUTCOMES!r}),
    steps INTEGER,
    distance REAL,
    PRIMARY KEY (cell_hash, cruise_speed, k, episode_seed),
    FOREIGN KEY (cell_hash, cruise_speed, k) REFERENCES frontier_points(cell_hash, cruise_speed, k)
);
CREATE INDEX IF NOT EXISTS runs_by_cell ON runs (planner, objective, seed);
"""


def canonical_json(config: Mapping[str, Any]) -> str:
    """The config as canonical JSON (sorted keys, no whitespace): the input of :func:`cell_hash`."""
    return json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=False)


def cell_hash(config: Mapping[str, Any]) -> str:
    """First 16 hex digits of the SHA-256 of the config's canonical JSON."""
    return hashlib.sha256(canonical_json(config).encode("utf-8")).hexdigest()[:16]


def file_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 hex digest of a file's contents."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def environment_versions() -> dict[str, str | None]:
    """Python and key package versions (None for a package that is not installed)."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in VERSIONED_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


@lru_cache(maxsize=1)
def _versions_json() -> str:
    # Package versions cannot change under a running process; look them up once.
    return json.dumps(environment_versions())


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def _column_sql(name: str, kind: type, default: Any) -> str:
    """The definition of a metric's episode column (``ALTER TABLE ADD COLUMN`` accepts it)."""
    sql = f"{name} {'INTEGER' if kind is int else 'REAL' if kind is float else 'TEXT'}"
    return sql if default is None else f"{sql} NOT NULL DEFAULT {default!r}"


def _to_db(kind: type, value: Any) -> Any:
    """One episode value as stored: NaN -> NULL, types coerced so a bad value fails loudly."""
    if value is None:
        return None
    if kind is float:
        x = float(value)
        return None if math.isnan(x) else x
    return kind(value)


def _from_db(kind: type | None, value: Any, default: Any = None) -> Any:
    if value is None and default is not None:
        return default
    if kind is float:
        return float("nan") if value is None else float(value)
    return value


def _as_filter(column: str, value: Any) -> tuple[str, list[Any]]:
    """SQL condition for ``column`` equal to a value or in a collection of values."""
    if isinstance(value, Collection) and not isinstance(value, (str, bytes)):
        values = list(value)
        if not values:
            return "0", []
        return f"{column} IN ({','.join('?' * len(values))})", values
    return f"{column} = ?", [value]


class ResultStore:
    """SQLite store of grid results; see the module docstring for the schema and invariant.

    Only one process (the grid driver) may write; readers may run concurrently.
    ``read_only=True`` opens an existing store without changing it (reports, studies): writes raise.
    Usable as a context manager, which closes the connection on exit.
    """

    def __init__(self, path: str | os.PathLike[str] = DEFAULT_PATH, read_only: bool = False) -> None:
        self.path = Path(path)
        self.read_only = read_only
        self._columns: tuple[tuple[str, type], ...] = ()
        if read_only:
            # A reader changes nothing in the file, not even its journal mode (a committed store stays
            # byte-identical); a grid may be writing it meanwhile.
            if not self.path.is_file():
                raise FileNotFoundError(f"{self.path}: no result store")
            self._conn = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=ro", uri=True, timeout=30.0,
                                         isolation_level=None)
            self._conn.row_factory = sqlite3.Row
            self._check_readable()
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # isolation_level=None: we issue BEGIN/COMMIT ourselves so a transaction spans
        # exactly what we say (the stdlib's implicit transactions do not cover DELETE+INSERT
        # predictably across Python versions).
        self._conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
        self._conn.row_factory = sqlite3.Row
        self._conn.execute("PRAGMA journal_mode=WAL")
        self._conn.execute("PRAGMA foreign_keys=ON")
        self._init_schema()

    # -- lifecycle -------------------------------------------------------------------

    def _init_schema(self) -> None:
        with self._transaction() as c:
            for statement in filter(str.strip, _SCHEMA.split(";")):
                c.execute(statement)
            row = c.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
            if row is None:
                c.execute("INSERT INTO meta (key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            elif int(row["value"]) != SCHEMA_VERSION:
                raise RuntimeError(f"{self.path}: schema version {row['value']}, this capo reads {SCHEMA_VERSION}")
            self._add_metric_columns(c)

    def _check_readable(self) -> None:
        """A read-only store's schema version; the episode columns it has (a missing one reads NULL)."""
        tables = {r[0] for r in self._conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if not {"meta", "runs", "episodes"} <= tables:
            raise RuntimeError(f"{self.path}: not a capo result store (tables: {', '.join(sorted(tables)) or 'none'})")
        row = self._conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        if row is None or int(row["value"]) != SCHEMA_VERSION:
            raise RuntimeError(f"{self.path}: schema version {None if row is None else row['value']}, "
                               f"this capo reads {SCHEMA_VERSION}")
        self._tables = tables
        self._columns = episode_fields()

    def _add_metric_columns(self, c: sqlite3.Connection) -> None:
        """Add the episode columns of metrics the file does not have yet (within a transaction)."""
        defaults = episode_defaults()
        for table in _EPISODE_TABLES:
            have = {r["name"] for r in c.execute(f"PRAGMA table_info({table})")}
            for name, kind in episode_fields():
                if name not in have and name not in _BASE_COLUMNS:
                    c.execute(f"ALTER TABLE {table} ADD COLUMN {_column_sql(name, kind, defaults.get(name))}")
        self._columns = episode_fields()

    def _ensure_columns(self) -> tuple[tuple[str, type], ...]:
        """The current episode fields, their columns added first if a metric was registered since opening."""
        fields = episode_fields()
        if fields != self._columns and not self.read_only:
            with self._transaction() as c:
                self._add_metric_columns(c)
        return fields

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: everything inside commits together or not at all."""
        self._conn.execute("BEGIN IMMEDIATE")
        try:
            yield self._conn
        except BaseException:
            self._conn.execute("ROLLBACK")
            raise
        self._conn.execute("COMMIT")

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def journal_mode(self) -> str:
        return str(self._conn.execute("PRAGMA journal_mode").fetchone()[0])

    # -- writes (driver only) ----------------------------------------------------------

    @staticmethod
    def _run_fields(config: Mapping[str, Any]) -> tuple[str, list[Any]]:
        missing = [k for k in _RUN_KEYS if k not in config]
        if missing:
            raise KeyError(f"cell config lacks {missing}")
        fields = [str(config["scenario"]), str(config["planner"]), str(config["objective"]), int(config["seed"])]
        return cell_hash(config), fields

    def _clear_cell(self, c: sqlite3.Connection, h: str) -> None:
        for table in ("episodes", "train_logs", "artifacts", "diagnostics", "frontier_episodes", "frontier_points"):
            c.execute(f"DELETE FROM {table} WHERE cell_hash = ?", (h,))

    def _upsert_run(self, c: sqlite3.Connection, config: Mapping[str, Any], new_attempt: bool,
                    **values: Any) -> str:
        """Insert the cell's run row, or set ``values`` on the existing one."""
        h, fields = self._run_fields(config)
        values["versions_json"] = _versions_json()
        cols = ["cell_hash", *_RUN_KEYS, "config_json", "attempts", *values]
        params = [h, *fields, canonical_json(config), 1, *values.values(), int(new_attempt)]
        updates = ", ".join(f"{k} = excluded.{k}" for k in values)
        c.execute(
            f"INSERT INTO runs ({', '.join(cols)}) VALUES ({', '.join('?' * (len(cols)))}) "
            f"ON CONFLICT (cell_hash) DO UPDATE SET attempts = runs.attempts + ?, {updates}",
            params,
        )
        return h

    def mark_running(self, config: Mapping[str, Any]) -> str:
        """Record that the cell started (one more attempt); stale rows of the cell are dropped.

        Returns the cell hash.
        """
        with self._transaction() as c:
            h = self._upsert_run(c, config, True, status="running", started_at=_now(), finished_at=None,
                                 wall_s=None, error=None)
            self._clear_cell(c, h)
        return h

    def finish(self, config: Mapping[str, Any], rows: Sequence[Mapping[str, Any]],
               train_log: Sequence[Mapping[str, Any]] = (),
               artifacts: Mapping[str, str | os.PathLike[str]] | None = None, wall_s: float | None = None) -> str:
        """Write a finished cell in one transaction: previous rows replaced, status ``done``.

        ``rows`` are episode dicts (see :func:`capo.metrics.episode_fields`; a missing
        field is NULL, or the metric's default); ``train_log`` one dict
        per logged epoch (``epoch`` key optional, defaults to the position);
        ``artifacts`` maps a kind (e.g. ``"checkpoint"``) to a file whose SHA-256 the
        store computes. Any exception (a bad row, a duplicate episode seed) rolls the
        whole cell back to its previous state. Returns the cell hash.
        """
        # Hash files before taking the write lock: reading a checkpoint may be slow.
        arts = [(kind, os.fspath(Path(p).resolve()), file_sha256(p)) for kind, p in (artifacts or {}).items()]
        fields, defaults = self._ensure_columns(), episode_defaults()
        with self._transaction() as c:
            h = self._upsert_run(c, config, False, status="done", finished_at=_now(),
                                 wall_s=None if wall_s is None else float(wall_s), error=None)
            self._clear_cell(c, h)
            names = [name for name, _ in fields]
            # A generator: rows are converted inside the transaction, so a bad one rolls back.
            c.executemany(
                f"INSERT INTO episodes (cell_hash, {', '.join(names)}) VALUES (?{', ?' * len(names)})",
                ((h, *(_to_db(kind, r.get(n, defaults.get(n))) for n, kind in fields)) for r in rows),
            )
            c.executemany(
                "INSERT INTO train_logs (cell_hash, idx, epoch, metrics_json) VALUES (?, ?, ?, ?)",
                ((h, i, int(entry.get("epoch", i)), json.dumps(dict(entry), default=float))
                 for i, entry in enumerate(train_log)),
            )
            c.executemany("INSERT INTO artifacts (cell_hash, kind, path, sha256) VALUES (?, ?, ?, ?)",
                          ((h, *a) for a in arts))
        return h

    def mark_failed(self, config: Mapping[str, Any], error: str) -> str:
        """Record that the cell failed with ``error`` (e.g. a traceback); its rows are dropped."""
        with self._transaction() as c:
            h = self._upsert_run(c, config, False, status="failed", finished_at=_now(), error=str(error))
            self._clear_cell(c, h)
        return h

    # -- reads -------------------------------------------------------------------------

    def status(self, h: str) -> str | None:
        """Status of the cell with hash ``h`` (None when unknown)."""
        row = self._conn.execute("SELECT status FROM runs WHERE cell_hash = ?", (h,)).fetchone()
        return None if row is None else str(row["status"])

    def done_hashes(self) -> set[str]:
        """Hashes of the cells that finished (the grid skips these)."""
        return {r[0] for r in self._conn.execute("SELECT cell_hash FROM runs WHERE status = 'done'")}

    def runs(self, status: str | Collection[str] | None = None) -> list[dict[str, Any]]:
        """Run rows as dicts; ``config`` and ``versions`` are parsed from their JSON."""
        where, params = _as_filter("status", status) if status is not None else ("1", [])
        out = []
        for r in self._conn.execute(f"SELECT * FROM runs WHERE {where} ORDER BY planner, objective, seed", params):
            d = dict(r)
            d["config"] = json.loads(d.pop("config_json"))
            d["versions"] = json.loads(d.pop("versions_json") or "null")
            out.append(d)
        return out

    def episodes(self, *, scenario: Any = None, planner: Any = None, objective: Any = None,
                 seed: Any = None, cell_hash: Any = None) -> list[dict[str, Any]]:
        """Episode rows of finished cells joined with their run keys.

        Each filter is a value or a collection of values; None means any. Every row
        has the episode columns plus ``scenario, planner, objective, seed, cell_hash``.
        """
        conds, params = self._run_filters(scenario=scenario, planner=planner, objective=objective, seed=seed,
                                          cell_hash=cell_hash)
        kinds, defaults = dict(self._ensure_columns()), episode_defaults()
        sql = (f"SELECT r.cell_hash, r.scenario, r.planner, r.objective, r.seed, "
               f"{self._episode_columns('episodes', kinds)} FROM episodes e JOIN runs r USING (cell_hash) "
               f"WHERE {' AND '.join(conds)} ORDER BY r.scenario, r.planner, r.objective, r.seed, e.episode_seed")
        return [{k: _from_db(kinds.get(k), v, defaults.get(k)) for k, v in dict(r).items()}
                for r in self._conn.execute(sql, params)]

    def _episode_columns(self, table: str, kinds: Mapping[str, type]) -> str:
        """``e.<field>`` for each episode field, ``NULL AS <field>`` for one ``table`` lacks (read-only)."""
        have = {r["name"] for r in self._conn.execute(f"PRAGMA table_info({table})")}
        return ", ".join(f"e.{n}" if n in have else f"NULL AS {n}" for n in kinds)

    @staticmethod
    def _run_filters(**filters: Any) -> tuple[list[str], list[Any]]:
        """``r.<key>`` conditions of finished cells for the filters that are not None."""
        conds, params = ["r.status = 'done'"], []
        for key, value in filters.items():
            if value is not None:
                cond, p = _as_filter(f"r.{key}", value)
                conds.append(cond)
                params += p
        return conds, params

    def train_log(self, h: str) -> list[dict[str, Any]]:
        """The cell's training log entries, in logged order."""
        rows = self._conn.execute("SELECT metrics_json FROM train_logs WHERE cell_hash = ? ORDER BY idx", (h,))
        return [json.loads(r[0]) for r in rows]

    def artifacts(self, h: str) -> dict[str, dict[str, str]]:
        """The cell's artifacts: kind -> {"path", "sha256"}."""
        rows = self._conn.execute("SELECT kind, path, sha256 FROM artifacts WHERE cell_hash = ?", (h,))
        return {r["kind"]: {"path": r["path"], "sha256": r["sha256"]} for r in rows}

    # -- diagnostics (the grid's diagnose stage) ------------------------------------------------

    def _write_diagnosis(self, h: str, status: str, settings: Mapping[str, Any], metrics: Mapping[str, Any] | None,
                         error: str | None, wall_s: float | None) -> None:
        if self.status(h) != "done":
            raise KeyError(f"cell {h} is not done: only a done cell has a diagnosis")
        blob = None if metrics is None else json.dumps(
            {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in metrics.items()},
            sort_keys=True, allow_nan=False)
        with self._transaction() as c:
            c.execute("INSERT OR REPLACE INTO diagnostics (cell_hash, status, settings_json, metrics_json, error, "
                      "wall_s, finished_at) VALUES (?, ?, ?, ?, ?, ?, ?)",
                      (h, status, canonical_json(settings), blob, error,
                       None if wall_s is None else float(wall_s), _now()))

    def finish_diagnosis(self, h: str, metrics: Mapping[str, Any], settings: Mapping[str, Any],
                         wall_s: float | None = None) -> None:
        """Store the done cell ``h``'s open-loop metrics (a :func:`capo.diagnose.diagnose` dict; NaN -> null),
        computed with ``settings`` (e.g. ``{"frames": 512, "seed": 0}``), replacing any earlier diagnosis."""
        self._write_diagnosis(h, "done", settings, metrics, None, wall_s)

    def fail_diagnosis(self, h: str, error: str, settings: Mapping[str, Any], wall_s: float | None = None) -> None:
        """Record that diagnosing the done cell ``h`` failed (a later grid run tries again)."""
        self._write_diagnosis(h, "failed", settings, None, str(error), wall_s)

    def diagnostics(self, status: str | Collection[str] | None = "done",
                    settings: Mapping[str, Any] | None = None) -> dict[str, dict[str, Any]]:
        """cell hash -> ``{"status", "settings", "metrics", "error", "wall_s", "finished_at"}``.

        Only cells that are done (a diagnosis of a cell that ran again is dropped with it);
        ``status`` filters the diagnoses (None: any), ``settings`` keeps those computed with
        exactly these settings. ``metrics`` nulls read back as NaN.
        """
        if self.read_only and "diagnostics" not in self._tables:
            return {}  # a store written before the diagnose stage
        where, params = _as_filter("d.status", status) if status is not None else ("1", [])
        sql = (f"SELECT d.* FROM diagnostics d JOIN runs r USING (cell_hash) WHERE r.status = 'done' AND {where} "
               f"ORDER BY d.cell_hash")
        want = None if settings is None else canonical_json(settings)
        out = {}
        for r in self._conn.execute(sql, params):
            if want is not None and r["settings_json"] != want:
                continue
            metrics = None if r["metrics_json"] is None else {
                k: float("nan") if v is None else v for k, v in json.loads(r["metrics_json"]).items()}
            out[r["cell_hash"]] = {"status": r["status"], "settings": json.loads(r["settings_json"]),
                                   "metrics": metrics, "error": r["error"], "wall_s": r["wall_s"],
                                   "finished_at": r["finished_at"]}
        return out

    # -- the frontier stage ---------------------------------------------------------------------------

    def _has_frontier(self) -> bool:
        return not self.read_only or "frontier_points" in self._tables  # a store written before the stage

    def _write_point(self, c: sqlite3.Connection, h: str, cruise_speed: float, k: int, status: str,
                     settings: Mapping[str, Any], reuses_cell: bool, error: str | None, wall_s: float | None) -> None:
        if self.status(h) != "done":
            raise KeyError(f"cell {h} is not done: only a done cell has frontier points")
        c.execute("DELETE FROM frontier_episodes WHERE cell_hash = ? AND cruise_speed = ? AND k = ?",
                  (h, cruise_speed, k))
        c.execute("INSERT OR REPLACE INTO frontier_points (cell_hash, cruise_speed, k, status, settings_json, "
                  "reuses_cell, error, wall_s, finished_at, versions_json) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                  (h, cruise_speed, k, status, canonical_json(settings), int(reuses_cell), error,
                   None if wall_s is None else float(wall_s), _now(), _versions_json()))

    def finish_frontier_point(self, h: str, cruise_speed: float, k: int, settings: Mapping[str, Any],
                              rows: Sequence[Mapping[str, Any]], wall_s: float | None = None,
                              reuses_cell: bool = False) -> None:
        """Store the done cell ``h``'s point at ``cruise_speed`` [m/s] and ``k`` samples with its episode
        ``rows`` (:func:`capo.metrics.episode_fields`), computed with ``settings``, in one transaction that
        replaces an earlier point. ``reuses_cell``: the point is the cell's own test episodes (``rows``
        empty; they are read from the cell's rows)."""
        if reuses_cell and rows:
            raise ValueError("a point that reuses the cell's episodes stores no rows of its own")
        fields, defaults = self._ensure_columns(), episode_defaults()
        cruise_speed, k = float(cruise_speed), int(k)
        with self._transaction() as c:
            self._write_point(c, h, cruise_speed, k, "done", settings, reuses_cell, None, wall_s)
            names = [name for name, _ in fields]
            c.executemany(
                f"INSERT INTO frontier_episodes (cell_hash, cruise_speed, k, {', '.join(names)}) "
                f"VALUES (?, ?, ?{', ?' * len(names)})",
                ((h, cruise_speed, k, *(_to_db(kind, r.get(n, defaults.get(n))) for n, kind in fields)) for r in rows),
            )

    def fail_frontier_point(self, h: str, cruise_speed: float, k: int, settings: Mapping[str, Any], error: str,
                            wall_s: float | None = None) -> None:
        """Record that measuring the point failed (its rows dropped; a later grid run tries again)."""
        with self._transaction() as c:
            self._write_point(c, h, float(cruise_speed), int(k), "failed", settings, False, str(error), wall_s)

    def frontier_points(self, status: str | Collection[str] | None = "done",
                        settings: Mapping[str, Any] | None = None) -> dict[tuple[str, float, int], dict[str, Any]]:
        """(cell hash, cruise speed [m/s], k) -> ``{"status", "settings", "reuses_cell", "error", "wall_s",
        "finished_at"}`` of done cells' points; ``settings`` keeps those computed with exactly these."""
        if not self._has_frontier():
            return {}
        where, params = _as_filter("p.status", status) if status is not None else ("1", [])
        want = None if settings is None else canonical_json(settings)
        sql = (f"SELECT p.* FROM frontier_points p JOIN runs r USING (cell_hash) WHERE r.status = 'done' AND {where} "
               f"ORDER BY p.cell_hash, p.cruise_speed, p.k")
        return {(r["cell_hash"], float(r["cruise_speed"]), int(r["k"])): {
                    "status": r["status"], "settings": json.loads(r["settings_json"]),
                    "reuses_cell": bool(r["reuses_cell"]), "error": r["error"], "wall_s": r["wall_s"],
                    "finished_at": r["finished_at"]}
                for r in self._conn.execute(sql, params) if want is None or r["settings_json"] == want}

    def frontier_episodes(self, *, scenario: Any = None, planner: Any = None, objective: Any = None,
                          seed: Any = None, cell_hash: Any = None) -> list[dict[str, Any]]:
        """Episode rows of every done frontier point, joined with their run keys.

        Each row has the episode columns plus ``scenario, planner, objective, seed, cell_hash, kind``
        (``trained`` / ``baseline``), ``cruise_speed`` [m/s] and ``k``; a point that reuses its cell's
        episodes gives the cell's rows. Filters as in :meth:`episodes`.
        """
        if not self._has_frontier():
            return []
        conds, params = self._run_filters(scenario=scenario, planner=planner, objective=objective, seed=seed,
                                          cell_hash=cell_hash)
        kinds, defaults = dict(self._ensure_columns()), episode_defaults()
        keys = ("r.cell_hash, r.scenario, r.planner, r.objective, r.seed, json_extract(r.config_json, '$.kind') AS "
                "kind, p.cruise_speed, p.k")
        where = " AND ".join([*conds, "p.status = 'done'"])
        own = (f"SELECT {keys}, {self._episode_columns('frontier_episodes', kinds)} FROM frontier_episodes e "
               f"JOIN frontier_points p USING (cell_hash, cruise_speed, k) JOIN runs r USING (cell_hash) "
               f"WHERE {where} AND p.reuses_cell = 0")
        reused = (f"SELECT {keys}, {self._episode_columns('episodes', kinds)} FROM episodes e "
                  f"JOIN frontier_points p USING (cell_hash) JOIN runs r USING (cell_hash) "
                  f"WHERE {where} AND p.reuses_cell = 1")
        sql = f"{own} UNION ALL {reused} ORDER BY 2, 3, 4, 5, 7, 8, episode_seed"
        floats = {**kinds, "cruise_speed": float}
        return [{k: _from_db(floats.get(k), v, defaults.get(k)) for k, v in dict(r).items()}
                for r in self._conn.execute(sql, params + params)]
