"""A fork server for the crash tests: imports the heavy stages once, then forks one child per
command line, so each of the many killed `wp-data` runs costs a fork, not 10 s of imports.

stdin, one JSON per line: {"run": [argv...], "log": path, "deterministic": bool} -> {"pid": N}
                          {"wait": N} -> {"pid": N, "rc": exit code or -signal}
The child is a real process running `wp_data.cli.main(argv)`; the test SIGKILLs it by pid.
"""
from __future__ import annotations

import json
import os
import sys

import lerobot.datasets.lerobot_dataset  # noqa: F401  (preloaded for the children)
import torch

import wp_data.cache.precompute  # noqa: F401
import wp_data.cli
import wp_data.ingest.run  # noqa: F401
import wp_data.train.loop  # noqa: F401
import wp_data.shards  # noqa: F401


def child(req: dict) -> None:
    fd = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    sys.stdin.close()
    if req.get("deterministic"):
        torch.use_deterministic_algorithms(True)
    rc = 99
    try:
        rc = wp_data.cli.main(req["run"])
    except BaseException:
        import traceback
        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)


def main() -> None:
    torch.set_num_threads(1)
    print(json.dumps({"ready": os.getpid()}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        if "run" in req:
            pid = os.fork()
            if pid == 0:
                child(req)
            print(json.dumps({"pid": pid}), flush=True)
        elif "wait" in req:
            _, status = os.waitpid(req["wait"], 0)
            rc = os.waitstatus_to_exitcode(status)
            print(json.dumps({"pid": req["wait"], "rc": rc}), flush=True)


if __name__ == "__main__":
    main()
