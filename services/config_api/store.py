"""The config_api's SQLite store: assemblies, deployments and their status, with schema migrations.

Durable against kill -9 (a crash of the service): WAL journal, every change in one transaction,
``synchronous = NORMAL`` (a commit is in the WAL, in the operating system's hands, when it returns;
no fsync per commit, which on a loaded disk can stall a request for 100 ms). A power loss or an
operating-system crash leaves a consistent database too, but may undo the last commits before the
WAL was synced (at its checkpoints): after a reboot the store may be back at an earlier deployment.
A deployment goes ``computing`` (its design being made) -> ``pending`` (published with its design,
waiting for the controller to report it running) -> ``active``; or ``failed``. The active one becomes ``superseded``
when a newer one is confirmed; a pending one that a newer request overtakes is superseded too; one
left ``computing`` by a crash is marked failed on the next start (``fail_interrupted``).
"""
from __future__ import annotations

import json
import sqlite3
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

STATUSES = ("computing", "pending", "active", "failed", "superseded")

# migrations[k] brings the schema from version k to k + 1; never edit one that has shipped
MIGRATIONS = (
    """
    CREATE TABLE assemblies (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        name TEXT NOT NULL,
        body TEXT NOT NULL,
        created REAL NOT NULL
    );
    CREATE TABLE deployments (
        id TEXT PRIMARY KEY,
        assembly_id INTEGER NOT NULL REFERENCES assemblies(id),
        status TEXT NOT NULL CHECK (status IN ('computing', 'pending', 'active', 'failed', 'superseded')),
        error TEXT,
        summary TEXT,
        settings TEXT NOT NULL,
        plant TEXT NOT NULL,
        created REAL NOT NULL,
        activated REAL,
        requested_by TEXT NOT NULL
    );
    CREATE INDEX deployments_by_status ON deployments(status, created);
    """,
    """
    ALTER TABLE deployments ADD COLUMN uncertainty TEXT;
    ALTER TABLE deployments ADD COLUMN client TEXT NOT NULL DEFAULT '';
    CREATE INDEX deployments_by_created ON deployments(created);
    CREATE TABLE uncertainty_overrides (
        library TEXT PRIMARY KEY,
        spec TEXT NOT NULL,
        updated REAL NOT NULL,
        updated_by TEXT NOT NULL
    );
    """,
    # the controller design made once (shared.runtime.deployment.design_of), JSON; NULL for older deployments
    """
    ALTER TABLE deployments ADD COLUMN design TEXT;
    """,
    # topology discovery (services/config_api/topology.py): the chains the plant reported, and the policy
    """
    CREATE TABLE topologies (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        seq INTEGER NOT NULL,
        detected REAL NOT NULL,
        library TEXT NOT NULL,
        modules TEXT NOT NULL,
        source TEXT NOT NULL,
        received REAL NOT NULL,
        status TEXT NOT NULL CHECK (status IN ('current', 'pending', 'deploying', 'deployed', 'refused', 'ignored',
                                               'superseded')),
        reason TEXT,
        deployment_id TEXT
    );
    CREATE TABLE topology_policy (
        robot TEXT PRIMARY KEY,
        policy TEXT NOT NULL CHECK (policy IN ('auto', 'confirm', 'off')),
        updated REAL NOT NULL,
        updated_by TEXT NOT NULL
    );
    """,
)
# every column of a deployment but its design (up to a few MB): what lists and summaries read
_ROW = ("id, assembly_id, status, error, summary, settings, plant, created, activated, requested_by, uncertainty, "
        "client")


@dataclass(frozen=True)
class AssemblyRow:
    id: int
    name: str
    body: dict  # the assembly JSON as posted (without settings / plant)
    created: float


@dataclass(frozen=True)
class DeploymentRow:
    id: str
    assembly_id: int
    status: str
    error: str | None
    summary: dict | None
    settings: dict
    plant: dict
    created: float
    activated: float | None
    requested_by: str  # the name of the bearer token, or "local"
    uncertainty: dict | None = None  # the library's uncertainty override it was built with (None: the shipped one)
    client: str = ""  # what the client says it is (X-Requested-By), unauthenticated
    design: dict | None = None  # the design published with it (shared.runtime.deployment.design_of); None: made before
    #                             designs were stored, not designed yet, or not read (``with_design=False``)


@dataclass(frozen=True)
class TopologyRow:
    """A topology the plant reported and what became of it: ``current`` (the chain deployed already),
    ``pending`` (waiting for POST /topology/{seq}/accept), ``deploying``, ``deployed`` (``deployment_id``),
    ``refused`` (``reason``), ``ignored`` (policy off) or ``superseded`` (a newer one came while pending)."""

    id: int
    seq: int
    detected: float
    library: str
    modules: list[str]
    source: str
    received: float
    status: str
    reason: str | None
    deployment_id: str | None
    deployment_status: str | None = None  # that deployment's status now (read with the row, not stored in it)


@dataclass(frozen=True)
class UncertaintyRow:
    library: str
    spec: dict  # UncertaintySpec JSON (shared/model/library.py) as stored
    updated: float
    updated_by: str


class Store:
    """All SQL of the service. Thread-safe: bus callbacks and request handlers share one connection."""

    def __init__(self, path: str | Path):
        self.path = str(path)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA foreign_keys = ON")
        self._db.execute("PRAGMA journal_mode = WAL")
        self._db.execute("PRAGMA synchronous = NORMAL")
        self._db.execute("PRAGMA busy_timeout = 5000")
        self.migrate()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def schema_version(self) -> int:
        with self._lock:
            return self._version()

    def _version(self) -> int:
        self._db.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")
        row = self._db.execute("SELECT version FROM schema_version").fetchone()
        return 0 if row is None else int(row[0])

    def migrate(self) -> None:
        """Apply every migration newer than the file's schema version, each in one transaction."""
        with self._lock:
            version = self._version()
            if version > len(MIGRATIONS):
                raise RuntimeError(f"{self.path}: schema version {version} is newer than this program's "
                                   f"{len(MIGRATIONS)}")
            for k in range(version, len(MIGRATIONS)):
                try:
                    self._db.executescript(f"BEGIN; {MIGRATIONS[k]}; DELETE FROM schema_version; "
                                           f"INSERT INTO schema_version VALUES ({k + 1}); COMMIT;")
                except sqlite3.Error:
                    if self._db.in_transaction:
                        self._db.execute("ROLLBACK")
                    raise

    # --- assemblies ------------------------------------------------------------------------
    def add_assembly(self, name: str, body: dict) -> int:
        with self._lock:
            return self._insert_assembly(name, body)

    def _insert_assembly(self, name: str, body: dict) -> int:
        cur = self._db.execute("INSERT INTO assemblies (name, body, created) VALUES (?, ?, ?)",
                               (name, json.dumps(body), time.time()))
        return int(cur.lastrowid)

    def assembly(self, assembly_id: int) -> AssemblyRow | None:
        with self._lock:
            row = self._db.execute("SELECT * FROM assemblies WHERE id = ?", (assembly_id,)).fetchone()
        return None if row is None else AssemblyRow(row["id"], row["name"], json.loads(row["body"]), row["created"])

    # --- deployments -----------------------------------------------------------------------
    def add_deployment(self, assembly_id: int, settings: dict, plant: dict, requested_by: str,
                       uncertainty: dict | None = None, client: str = "") -> str:
        with self._lock:
            return self._insert_deployment(assembly_id, settings, plant, requested_by, uncertainty, client)

    def add_request(self, name: str, body: dict, settings: dict, plant: dict, requested_by: str,
                    uncertainty: dict | None = None, client: str = "") -> tuple[int, str]:
        """The assembly and its ``computing`` deployment, in one transaction: (assembly id, deployment id)."""
        with self._lock, self._transaction():
            assembly_id = self._insert_assembly(name, body)
            return assembly_id, self._insert_deployment(assembly_id, settings, plant, requested_by, uncertainty,
                                                        client)

    def _insert_deployment(self, assembly_id: int, settings: dict, plant: dict, requested_by: str,
                           uncertainty: dict | None, client: str) -> str:
        deployment_id = uuid.uuid4().hex[:12]
        self._db.execute(
            "INSERT INTO deployments (id, assembly_id, status, settings, plant, created, requested_by, uncertainty, "
            "client) VALUES (?, ?, 'computing', ?, ?, ?, ?, ?, ?)",
            (deployment_id, assembly_id, json.dumps(settings), json.dumps(plant), time.time(), requested_by,
             None if uncertainty is None else json.dumps(uncertainty), client))
        return deployment_id

    def fail_interrupted(self) -> int:
        """After a restart: deployments a crash left ``computing`` failed; how many."""
        with self._lock:
            cur = self._db.execute("UPDATE deployments SET status = 'failed', error = 'interrupted: the config_api "
                                   "stopped while computing it' WHERE status = 'computing'")
            self._db.execute("UPDATE topologies SET status = 'refused', reason = 'interrupted: the config_api stopped "
                             "while deploying it' WHERE status = 'deploying'")
            return cur.rowcount

    def mark_pending(self, deployment_id: str, summary: dict, design: dict | None = None) -> None:
        """Designed, about to be published: supersede any older deployment still waiting, store its
        summary and design, then wait for the controller."""
        with self._lock, self._transaction():
            self._db.execute("UPDATE deployments SET status = 'superseded' WHERE status = 'pending'")
            self._db.execute("UPDATE deployments SET status = 'pending', summary = ?, design = ? WHERE id = ?",
                             (json.dumps(summary), None if design is None else json.dumps(design), deployment_id))

    def set_design(self, deployment_id: str, summary: dict, design: dict) -> None:
        """A new summary and design for a stored deployment (designed again), its status kept."""
        with self._lock:
            self._db.execute("UPDATE deployments SET summary = ?, design = ? WHERE id = ?",
                             (json.dumps(summary), json.dumps(design), deployment_id))

    def mark_failed(self, deployment_id: str, error: str) -> None:
        with self._lock:
            self._db.execute("UPDATE deployments SET status = 'failed', error = ? WHERE id = ?",
                             (error, deployment_id))

    def activate(self, deployment_id: str) -> bool:
        """The controller runs it: it becomes the active one, the previous active one superseded.
        False (and nothing changed) unless it was pending."""
        with self._lock, self._transaction():
            row = self._db.execute("SELECT status FROM deployments WHERE id = ?", (deployment_id,)).fetchone()
            if row is None or row["status"] != "pending":
                return False
            self._db.execute("UPDATE deployments SET status = 'superseded' WHERE status = 'active'")
            self._db.execute("UPDATE deployments SET status = 'active', activated = ? WHERE id = ?",
                             (time.time(), deployment_id))
            return True

    # The lookups read the design only when asked (``with_design``): answers over HTTP never carry it.
    def deployment(self, deployment_id: str, with_design: bool = True) -> DeploymentRow | None:
        return self._one("SELECT {} FROM deployments WHERE id = ?", (deployment_id,), with_design)

    def with_status(self, status: str, with_design: bool = True) -> DeploymentRow | None:
        """The newest deployment with this status."""
        return self._one("SELECT {} FROM deployments WHERE status = ? ORDER BY created DESC, rowid DESC LIMIT 1",
                         (status,), with_design)

    def latest(self, with_design: bool = True) -> DeploymentRow | None:
        return self._one("SELECT {} FROM deployments ORDER BY created DESC, rowid DESC LIMIT 1", (), with_design)

    def history(self, limit: int, offset: int = 0) -> list[DeploymentRow]:
        """Deployments, newest first, without their designs."""
        with self._lock:
            rows = self._db.execute(f"SELECT {_ROW} FROM deployments ORDER BY created DESC, rowid DESC LIMIT ? "
                                    "OFFSET ?", (limit, offset)).fetchall()
        return [_deployment_row(r) for r in rows]

    def count(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM deployments").fetchone()[0])

    def _one(self, sql: str, params: tuple, with_design: bool) -> DeploymentRow | None:
        with self._lock:
            row = self._db.execute(sql.format(f"{_ROW}, design" if with_design else _ROW), params).fetchone()
        return None if row is None else _deployment_row(row)

    # --- uncertainty overrides per library -------------------------------------------------
    def set_uncertainty(self, library: str, spec: dict, updated_by: str) -> UncertaintyRow:
        with self._lock:
            self._db.execute("INSERT INTO uncertainty_overrides (library, spec, updated, updated_by) "
                             "VALUES (?, ?, ?, ?) ON CONFLICT (library) DO UPDATE SET spec = excluded.spec, "
                             "updated = excluded.updated, updated_by = excluded.updated_by",
                             (library, json.dumps(spec), time.time(), updated_by))
        return self.uncertainty(library)

    def uncertainty(self, library: str) -> UncertaintyRow | None:
        with self._lock:
            row = self._db.execute("SELECT * FROM uncertainty_overrides WHERE library = ?", (library,)).fetchone()
        return None if row is None else UncertaintyRow(row["library"], json.loads(row["spec"]), row["updated"],
                                                       row["updated_by"])

    def delete_uncertainty(self, library: str) -> bool:
        with self._lock:
            return self._db.execute("DELETE FROM uncertainty_overrides WHERE library = ?", (library,)).rowcount > 0

    # --- topologies and the topology policy ------------------------------------------------
    def add_topology(self, seq: int, detected: float, library: str, modules: list[str], source: str, status: str,
                     reason: str | None = None) -> TopologyRow:
        """A newly reported topology; any older one still pending is superseded by it."""
        with self._lock, self._transaction():
            self._db.execute("UPDATE topologies SET status = 'superseded' WHERE status = 'pending'")
            cur = self._db.execute("INSERT INTO topologies (seq, detected, library, modules, source, received, status, "
                                   "reason) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                                   (seq, detected, library, json.dumps(modules), source, time.time(), status, reason))
            row_id = int(cur.lastrowid)
        return self.topology(row_id)

    def set_topology_status(self, row_id: int, status: str, reason: str | None = None,
                            deployment_id: str | None = None) -> TopologyRow:
        with self._lock:
            self._db.execute("UPDATE topologies SET status = ?, reason = ?, deployment_id = ? WHERE id = ?",
                             (status, reason, deployment_id, row_id))
        return self.topology(row_id)

    def topology(self, row_id: int) -> TopologyRow | None:
        return self._one_topology(f"{_TOPOLOGIES} WHERE t.id = ?", (row_id,))

    def pending_topology(self) -> TopologyRow | None:
        return self._one_topology(f"{_TOPOLOGIES} WHERE t.status = 'pending' ORDER BY t.id DESC LIMIT 1", ())

    def topologies(self, limit: int) -> list[TopologyRow]:
        """The newest first."""
        with self._lock:
            rows = self._db.execute(f"{_TOPOLOGIES} ORDER BY t.id DESC LIMIT ?", (limit,)).fetchall()
        return [_topology_row(r) for r in rows]

    def _one_topology(self, sql: str, params: tuple) -> TopologyRow | None:
        with self._lock:
            row = self._db.execute(sql, params).fetchone()
        return None if row is None else _topology_row(row)

    def topology_policy(self, robot: str) -> tuple[str, float, str] | None:
        """(policy, updated, updated_by) of this robot, None if never set."""
        with self._lock:
            row = self._db.execute("SELECT * FROM topology_policy WHERE robot = ?", (robot,)).fetchone()
        return None if row is None else (row["policy"], row["updated"], row["updated_by"])

    def set_topology_policy(self, robot: str, policy: str, updated_by: str) -> None:
        with self._lock:
            self._db.execute("INSERT INTO topology_policy (robot, policy, updated, updated_by) VALUES (?, ?, ?, ?) "
                             "ON CONFLICT (robot) DO UPDATE SET policy = excluded.policy, updated = excluded.updated, "
                             "updated_by = excluded.updated_by", (robot, policy, time.time(), updated_by))

    @contextmanager
    def _transaction(self):
        self._db.execute("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            self._db.execute("ROLLBACK")
            raise
        self._db.execute("COMMIT")


def _deployment_row(row: sqlite3.Row) -> DeploymentRow:
    return DeploymentRow(
        id=row["id"], assembly_id=row["assembly_id"], status=row["status"], error=row["error"],
        summary=None if row["summary"] is None else json.loads(row["summary"]),
        settings=json.loads(row["settings"]), plant=json.loads(row["plant"]), created=row["created"],
        activated=row["activated"], requested_by=row["requested_by"],
        uncertainty=None if row["uncertainty"] is None else json.loads(row["uncertainty"]), client=row["client"],
        design=json.loads(row["design"]) if "design" in row.keys() and row["design"] is not None else None)


# the topologies with their deployments' status now
_TOPOLOGIES = ("SELECT t.*, d.status AS deployment_status FROM topologies t "
               "LEFT JOIN deployments d ON d.id = t.deployment_id")


def _topology_row(row: sqlite3.Row) -> TopologyRow:
    return TopologyRow(id=row["id"], seq=row["seq"], detected=row["detected"], library=row["library"],
                       modules=json.loads(row["modules"]), source=row["source"], received=row["received"],
                       status=row["status"], reason=row["reason"], deployment_id=row["deployment_id"],
                       deployment_status=row["deployment_status"])
