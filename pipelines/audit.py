"""Suspicious raw data: what the reference keeps without a word, counted and shown, and refused with ``--strict``.

Four kinds, each found in ``raw.trajectories`` after ingestion (feet, 0.1 s frames), per dataset:

- **conflicting rows**: two or more rows with the same (dataset, vehicle, frame) that differ in some source
  column (exact duplicates are not counted here: staging removes and counts those);
- **id reuse**: a vehicle id whose frames jump by more than :data:`REUSE_GAP_FRAMES` inside one file, i.e. two
  vehicles merged into one track (NGSIM restarts ids only between files);
- **frame gaps**: a jump of 2 to :data:`REUSE_GAP_FRAMES` frames inside a track, so a sample's 3 s history
  crosses missing frames;
- **overlapping vehicles**: in one frame and lane, a vehicle's front (Local_Y) lies inside the body of the
  next vehicle ahead of it (that vehicle's Local_Y minus its v_Length), i.e. two bodies occupy the same road.

The reference preprocessing keeps all of them, and so does the ETL by default: each kind's count and its first
examples (``file:line``) go into the run's report (terminal and Prefect artifact). With ``--strict`` any of
them stops the run with :class:`SuspiciousData`, before a table is published.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from pipelines.layouts import IngestError
from pipelines.report import StageReport
from pipelines.stages.common import connect, count, sql_text

REUSE_GAP_FRAMES = 100
"""A vehicle absent for more than this many frames (10 s) and back under the same id is another vehicle."""
EXAMPLES = 3
STAGE = "audit raw data"

KINDS: dict[str, str] = {
    "conflict": "conflicting rows on one (dataset, vehicle, frame)",
    "reuse": f"vehicle id reused in one file (frames jump by > {REUSE_GAP_FRAMES})",
    "gap": f"frame gap inside a track (2..{REUSE_GAP_FRAMES} frames)",
    "overlap": "overlapping vehicles (same frame and lane)",
}
"""The query's kind codes and how reports name them, in report order."""


class SuspiciousData(IngestError):
    """Raw data that the reference would keep but ``--strict`` refuses; the message gives counts and lines."""


@dataclass
class Finding:
    kind: str
    count: int
    examples: list[str] = field(default_factory=list)
    """``file:line`` of the first findings, in file order."""

    def describe(self) -> str:
        more = ", ..." if self.count > len(self.examples) else ""
        return f"{self.kind}: {self.count:,} (first at {', '.join(self.examples)}{more})"


@dataclass
class AuditResult:
    rows: int
    findings: list[Finding]
    duration_s: float = 0.0

    @property
    def suspicious(self) -> list[Finding]:
        return [f for f in self.findings if f.count]

    def as_report(self) -> StageReport:
        """The audit as a row of the stage report: each kind found, with its first lines, as a note."""
        notes = {f"{f.kind}, first at {', '.join(f.examples)}": f.count for f in self.suspicious}
        return StageReport(STAGE, "raw.trajectories", self.rows, self.rows, {}, notes, self.duration_s)

    def summary(self) -> str:
        if not self.suspicious:
            return "no suspicious raw data"
        return "; ".join(f.describe() for f in self.suspicious)


def audit_database(db_path: Path, examples: int = EXAMPLES) -> AuditResult:
    """Counts each kind of suspicious raw data in raw.trajectories of ``db_path`` (read only), all four in
    one query (sql/queries/audit_findings.sql) that sorts the rows twice, once per window order."""
    t0 = time.perf_counter()
    with connect(db_path, read_only=True) as con:
        rows = count(con, "raw.trajectories")
        found = {kind: (count, first) for kind, count, first in con.execute(
            sql_text("queries/audit_findings"), {"reuse_gap": REUSE_GAP_FRAMES, "examples": int(examples)}).fetchall()}
    findings = [Finding(name, int(found.get(kind, (0, []))[0]), list(found.get(kind, (0, []))[1]))
                for kind, name in KINDS.items()]
    return AuditResult(int(rows), findings, time.perf_counter() - t0)


def audit_step(db_path: Path, strict: bool) -> StageReport:
    """The audit of a build copy: its report row, or SuspiciousData when ``strict`` and something was found."""
    result = audit_database(db_path)
    if strict and result.suspicious:
        raise SuspiciousData(
            f"--strict: the raw files hold suspicious data that the reference would keep: {result.summary()}; "
            "run without --strict to keep them (each is counted in the report), or fix the raw files"
        )
    return result.as_report()


def enforce(reports: list[StageReport], strict: bool) -> None:
    """SuspiciousData when ``strict`` and the audit row among ``reports`` (fresh or recorded) found something."""
    if not strict:
        return
    for report in reports:
        if report.stage == STAGE and report.notes:
            found = "; ".join(f"{kind}: {n:,}" for kind, n in report.notes.items())
            raise SuspiciousData(
                f"--strict: the raw files hold suspicious data that the reference would keep: {found}; run "
                "without --strict to keep them (each is counted in the report), or fix the raw files")
