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
from pipelines.stages.common import connect

REUSE_GAP_FRAMES = 100
"""A vehicle absent for more than this many frames (10 s) and back under the same id is another vehicle."""
EXAMPLES = 3
STAGE = "audit raw data"

_KEY_COLUMNS = ("dataset_id", "vehicle_id", "frame_id")
_CONTENT_COLUMNS = ("total_frames", "global_time", "local_x", "local_y", "global_x", "global_y", "v_length",
                    "v_width", "v_class", "v_vel", "v_acc", "lane_id", "preceding", "following", "space_headway",
                    "time_headway")

# Each query yields one row per finding: (source_file, line_number) of its first row, in file order.
QUERIES: dict[str, str] = {
    "conflicting rows on one (dataset, vehicle, frame)": f"""
        with repeated as (
            select {', '.join(_KEY_COLUMNS)} from raw.trajectories group by all having count(*) > 1)
        select min(source_file), min(line_number) from raw.trajectories join repeated using ({', '.join(_KEY_COLUMNS)})
        group by {', '.join(_KEY_COLUMNS)} having count(distinct hash({', '.join(_CONTENT_COLUMNS)})) > 1""",
    f"vehicle id reused in one file (frames jump by > {REUSE_GAP_FRAMES})": f"""
        with steps as (
            select source_file, line_number,
                   frame_id - lag(frame_id) over (partition by dataset_id, vehicle_id order by frame_id) as step
            from raw.trajectories)
        select source_file, line_number from steps where step > {REUSE_GAP_FRAMES}""",
    f"frame gap inside a track (2..{REUSE_GAP_FRAMES} frames)": f"""
        with steps as (
            select source_file, line_number,
                   frame_id - lag(frame_id) over (partition by dataset_id, vehicle_id order by frame_id) as step
            from raw.trajectories)
        select source_file, line_number from steps where step between 2 and {REUSE_GAP_FRAMES}""",
    "overlapping vehicles (same frame and lane)": """
        with ahead as (
            select source_file, line_number, vehicle_id, local_y,
                   lead(vehicle_id) over w as next_id,
                   lead(local_y) over w - lead(v_length) over w as next_rear
            from raw.trajectories
            window w as (partition by dataset_id, frame_id, lane_id order by local_y, vehicle_id))
        select source_file, line_number from ahead
        where next_id is not null and next_id <> vehicle_id and local_y > next_rear""",
}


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
    """Counts each kind of suspicious raw data in raw.trajectories of ``db_path`` (read only)."""
    t0 = time.perf_counter()
    with connect(db_path, read_only=True) as con:
        rows = con.sql("select count(*) from raw.trajectories").fetchall()[0][0]
        findings = []
        for kind, query in QUERIES.items():
            first = con.sql(f"select count(*) over () as n, * from ({query}) order by all limit {int(examples)}"
                            ).fetchall()
            count = first[0][0] if first else 0
            findings.append(Finding(kind, int(count), [f"{f}:{line}" for _, f, line in first]))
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
