"""Sweep the rig zoo outside pytest and list what each draw got silently wrong:

    .venv/bin/python tests/zoo_sweep.py FIRST LAST [containers,comma,separated]

prints every draw (tests/support/zoo.py) with the judges' complaints and a count by kind at the end;
the recordings go to a temporary folder. The same judges run in tests/test_zoo.py."""
from __future__ import annotations

import collections
import contextlib
import io
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import test_zoo  # noqa: E402
import zoo  # noqa: E402


def main(first: int, last: int, containers: tuple[str, ...] = zoo.CONTAINERS) -> int:
    kinds: collections.Counter = collections.Counter()
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(first, last):
            d = zoo.draw(seed, containers=containers)
            here = Path(tmp) / str(seed)
            try:
                with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                    wrong = test_zoo.judged(d, here)
            except Exception as e:         # a crash is a finding of the sweep, not its end
                wrong = [f"CRASH {type(e).__name__}: {str(e)[:300]}"]
            print(d, flush=True)
            for w in wrong:
                print("   ", w, flush=True)
                kinds[" ".join(w.split()[:2])] += 1
    print(dict(kinds))
    return 1 if kinds else 0


if __name__ == "__main__":
    args = sys.argv[1:]
    sys.exit(main(int(args[0]), int(args[1]), tuple(args[2].split(",")) if len(args) > 2 else zoo.CONTAINERS))
