"""The suite's files longest first, so the two pytest-xdist workers (a file each, `--dist
loadfile`) finish together.

xdist's own order is by number of tests: the files of one or two minutes-long tests (the
demos, the README blocks) came last, and one worker ran them while the other waited.
tests/durations.json holds each file's seconds from a full run; a file it lacks runs after
those it has, in pytest's order. A stale figure changes only the order. To refresh it:

    ./wp test --junitxml=/tmp/junit.xml && .venv/bin/python tests/support/order.py /tmp/junit.xml > tests/durations.json
"""
from __future__ import annotations

import json
import sys
import xml.etree.ElementTree as ET
from collections import defaultdict
from pathlib import Path

TESTS = Path(__file__).resolve().parents[1]
DURATIONS = TESTS / "durations.json"


def configure(config) -> None:
    # loadfile would sort the files by their number of tests again, undoing longest_first
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def longest_first(items: list) -> None:
    """Sort the collected tests by their file's seconds, longest first (stable: a file's tests
    keep their order and stay together)."""
    seconds = json.loads(DURATIONS.read_text()) if DURATIONS.is_file() else {}
    items.sort(key=lambda item: -seconds.get(item.nodeid.partition("::")[0], 0.0))


def file_seconds(junit: Path) -> dict[str, float]:
    """tests/FILE.py -> the seconds its tests took (setup, call and teardown), from a JUnit XML."""
    total: dict[str, float] = defaultdict(float)
    for case in ET.parse(junit).iter("testcase"):
        parts = case.get("classname", "").split(".")
        # the longest prefix of the dotted name that is a file: a class inside it adds a part
        path = next((p for n in range(len(parts), 0, -1)
                     if (TESTS.parent / (p := "/".join(parts[:n]) + ".py")).is_file()), None)
        if path:
            total[path] += float(case.get("time", 0.0))
    return dict(sorted(((p, round(s, 1)) for p, s in total.items()), key=lambda kv: -kv[1]))


if __name__ == "__main__":
    print(json.dumps(file_seconds(Path(sys.argv[1])), indent=1))
