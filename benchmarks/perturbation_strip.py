"""Render a strip of agentview images per perturbation axis and level (a test artefact).

    .venv/bin/python benchmarks/perturbation_strip.py [--task lift] [--size 96] [--out docs/img/perturbation_strip.png]

Rows: axes (none first), columns: levels 0-5, same episode seed. The language row shows
the instruction the policy would receive.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="lift")
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs/img/perturbation_strip.png")
    args = ap.parse_args(argv)
    from wp_data.sim.envs.strip import perturbation_strip
    path = perturbation_strip(args.task, Path(args.out), size=args.size, seed=args.seed)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
