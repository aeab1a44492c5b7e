"""report.json: the versioned, machine-readable result of a validation run.

`schemas/report.schema.json` is generated from `Report` (see `wp_data.pipeline.schemas`).

Score (0-100): starts at 100; each episode with an error costs 50/N points and each
episode with only warnings 10/N (N = episodes), so a dataset where every episode has an
error scores 50; each check with dataset- or recording-wide findings (no episode) costs
10 when one of them is an error, else 2.
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field

from wp_data.core.outputs import write_text
from wp_data.validate.findings import CHECKS, SEVERITY_RANK, Finding, Severity

FORMAT = "wp_data.validate.report/1"


class CheckSummary(BaseModel):
    id: str
    title: str
    scope: Literal["raw", "episode", "dataset"]
    severity: Severity
    status: Literal["pass", "fail", "skipped", "not judged"]
    findings: int = 0
    not_judged: dict[str, str] = Field(default_factory=dict, description=(
        "streams (raw checks) or episodes (episode checks) the check could not judge, and why; "
        "'more' counts the episodes not named (status 'not judged' when none failed)"))
    episodes: list[str] = Field(default_factory=list, description="episodes with findings")
    thresholds: dict[str, float | int | str | bool] = Field(default_factory=dict)


class FeatureStats(BaseModel):
    n: int
    mean: list[float]
    std: list[float]
    min: list[float]
    max: list[float]


class Sample(BaseModel):
    episodes: int = Field(description="episodes validated")
    of: int = Field(description="episodes (or recording files) in the target")
    seed: int
    chosen: list[str] = Field(description="the validated episodes' labels")


class Report(BaseModel):
    format: Literal["wp_data.validate.report/1"] = FORMAT
    target: str
    kind: Literal["lerobot", "recording"]
    version: str = Field("", description="LeRobot codebase version or recording format")
    fps: float | None = None
    episodes: int = 0
    frames: int = 0
    horizon: int = 10
    score: float = Field(description="0-100, see the report module docstring")
    counts: dict[Severity, int]
    checks: list[CheckSummary]
    findings: list[Finding]
    notes: list[str] = Field(default_factory=list, description="checks skipped and why")
    complete: bool = Field(True, description="false while the run is going (or when it died): "
                           "the findings so far; dataset-wide checks have not run yet")
    sample: Sample | None = Field(None, description="set when --sample validated a subset")
    baseline: str | None = Field(None, description="the --baseline report DRIFT compared with")
    stats: dict[str, FeatureStats] = Field(default_factory=dict, description=(
        "per-feature statistics over the validated frames (episode_length: over episodes); "
        "what a later run's --baseline compares with"))


# points lost, by the worst severity: per episode (divided by N), per dataset-wide check
EPISODE_WEIGHT = {"error": 50.0, "warning": 10.0}
WIDE_WEIGHT = {"error": 10.0, "warning": 2.0}
_SEVERITY_OF = {rank: sev for sev, rank in SEVERITY_RANK.items()}


def score(findings: list[Finding], episodes: int) -> float:
    worst: dict[str, int] = {}
    wide: dict[str, int] = {}
    for f in findings:
        rank = SEVERITY_RANK[f.severity]
        into, key = (wide, f.check) if f.episode is None else (worst, f.episode)
        into[key] = max(into.get(key, 0), rank)
    n = max(episodes, len(worst), 1)
    lost = sum(EPISODE_WEIGHT.get(_SEVERITY_OF[r], 0.0) for r in worst.values()) / n
    lost += sum(WIDE_WEIGHT.get(_SEVERITY_OF[r], 0.0) for r in wide.values())
    return round(max(0.0, 100.0 - lost), 2)


def build_report(*, target: str, kind: str, version: str, fps: float | None, episodes: int,
                 frames: int, findings: list[Finding], cfg, ran: set[str],
                 notes: list[str], complete: bool = True, stats: dict | None = None,
                 sample: Sample | None = None, baseline: str | None = None,
                 not_judged: dict[str, dict[str, str]] | None = None) -> Report:
    """`not_judged`: check -> {stream: why it could not be judged}."""
    by_check: dict[str, list[Finding]] = {}
    for f in findings:
        by_check.setdefault(f.check, []).append(f)
    checks = []
    for spec in CHECKS.values():
        mine = by_check.get(spec.id, [])
        unjudged = dict((not_judged or {}).get(spec.id, {}))
        status = "fail" if any(SEVERITY_RANK[f.severity] >= 1 for f in mine) else (
            "not judged" if unjudged else
            "pass" if spec.id in ran and cfg.enabled(spec.id) and (complete or spec.scope != "dataset")
            else "skipped")
        checks.append(CheckSummary(
            id=spec.id, title=spec.title, scope=spec.scope, severity=cfg.severity(spec.id),
            status=status, findings=len(mine), not_judged=unjudged,
            episodes=sorted({f.episode for f in mine if f.episode is not None}, key=_natural),
            thresholds={k: v for k, v in cfg.params(spec.id).items() if k != "severity"}))
    counts = Counter(f.severity for f in findings)
    return Report(target=target, kind=kind, version=version, fps=fps, episodes=episodes,
                  frames=frames, horizon=cfg.horizon, score=score(findings, episodes),
                  counts={s: counts.get(s, 0) for s in ("error", "warning", "info")},
                  checks=checks, findings=list(findings),
                  notes=notes, complete=complete, stats=stats or {}, sample=sample, baseline=baseline)


def _natural(label: str):
    return (0, int(label), "") if label.isdigit() else (1, 0, label)


def reaches(report: Report, fail_on: str) -> bool:
    """True when a finding is at or above `fail_on` (error or warning)."""
    return any(SEVERITY_RANK[f.severity] >= SEVERITY_RANK[fail_on] for f in report.findings)


def write_json(report: Report, path: str | Path) -> None:
    write_text(path, report.model_dump_json(indent=2) + "\n")
