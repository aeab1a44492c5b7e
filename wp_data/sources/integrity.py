"""What a recording's container says against what was read: message counts, listed files
that are missing, a file cut short. Each is a `ReadProblem` named by its validate check ID;
`wp-data inspect` prints them and `wp-data validate` reports them as findings.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

COUNT_MISMATCH = "RECORDING_COUNT_MISMATCH"
FILE_MISSING = "RECORDING_FILE_MISSING"
TRUNCATED = "RECORDING_TRUNCATED"


@dataclass
class ReadProblem:
    check: str
    message: str
    topic: str | None = None
    time_ns: int | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def count_problems(declared: dict[str, dict[str, int]], counts: dict[str, int]) -> list[ReadProblem]:
    """Per topic, the messages read against each index that counts them (metadata.yaml,
    the MCAP summary statistics)."""
    out = []
    for index, by_topic in declared.items():
        for topic in sorted(set(by_topic) | set(counts)):
            want, got = by_topic.get(topic, 0), counts.get(topic, 0)
            if want != got:
                out.append(ReadProblem(COUNT_MISMATCH, f"{got} message(s) read; {index}: {want}", topic))
    return out
