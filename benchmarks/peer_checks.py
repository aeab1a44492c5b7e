"""`wp-data validate` side by side with the peer tools on the same datasets.

The peers (lerobot-lint, lerobot-doctor, deepen-grade, from the package registry) go into
a throwaway venv (--peers, made with uv when missing); each runs with its own JSON output
on:

- sim_lift: scripted robosuite lift demos recorded as MCAP by `wp-data sim record` and
  ingested to LeRobot v3.0 with pipelines/sim_mcap.yaml (real sim, real ingest);
- defects: 12 synthetic demos written by our LeRobot v3.0 writer (over lerobot) with
  planted defects: episode 1 a state stream held at half rate (stutter), episode 2 a copy
  of episode 0, episode 3 drifts 50 cm off in its second half;
- teleop_mcap: a two-episode Panda teleop MCAP from the test recording factory (deepen-grade
  and wp-data read MCAP; the LeRobot-only tools do not).

    .venv/bin/python benchmarks/peer_checks.py                 # data cached under --data
    .venv/bin/python benchmarks/peer_checks.py --sim-episodes 6 --data /tmp/peer_checks

Writes benchmarks/results/peer_checks.json: per dataset and tool the exit code, seconds,
and the findings as {check: [episodes]} (lerobot-doctor: its areas' messages).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "peer_checks.json"
PEERS = {"lerobot-lint": "0.1.1", "lerobot-doctor": "0.2.0", "deepen-grade": "0.4.1"}
EXTRAS = {"deepen-grade": "[mcap,ros]"}     # its MCAP and ROS bag readers
WP = [sys.executable, "-m", "wp_data.cli"]
PLANTED = {"defects": {"1": "stuttering state (held at half rate)", "2": "copy of episode 0",
                       "3": "drifts 50 cm off in the second half"}}
# the defects data's state is eef pose + fingers: smoothness on the arm dims, as in the tests
DEFECTS_PROFILE = {"validate": {"SMOOTHNESS_LOW": {"state_dims": "0,1,2,3,4,5", "min_ldlj": -10.0}}}


def ensure_peers(venv: Path) -> Path:
    if not (venv / "bin" / "python").exists():
        subprocess.run(["uv", "venv", str(venv), "-p", f"{sys.version_info.major}.{sys.version_info.minor}"],
                       check=True)
    subprocess.run(["uv", "pip", "install", "-q", "-p", str(venv)]     # a no-op once installed
                   + [f"{k}{EXTRAS.get(k, '')}=={v}" for k, v in PEERS.items()], check=True)
    return venv / "bin"


def make_sim(data: Path, episodes: int) -> Path:
    out = data / "sim_lift"
    if not (out / "meta" / "info.json").exists():
        rec = data / "sim_rec"
        shutil.rmtree(rec, ignore_errors=True)
        subprocess.run(WP + ["sim", "record", "--task", "lift", "--episodes", str(episodes), "--out", str(rec),
                             "--format", "mcap"], check=True)
        subprocess.run(WP + ["ingest", str(rec), "--profile", "pipelines/sim_mcap.yaml", "--out", str(out)],
                       check=True, cwd=REPO)
    return out


def make_defects(data: Path) -> Path:
    out = data / "defects"
    if not (out / "meta" / "info.json").exists():
        sys.path.insert(0, str(REPO / "tests"))
        import numpy as np
        from support.validate_episodes import clean_episode
        from wp_data.lerobot.writer import write_dataset
        eps = [clean_episode(s) for s in range(12)]
        s = eps[1].features["observation.state"]
        s[:, :6] = s[(np.arange(len(s)) // 2) * 2, :6]
        eps[2] = clean_episode(0)
        s = eps[3].features["observation.state"]
        u = np.clip((np.arange(len(s)) - 30) / 29, 0, 1)
        s[:, 0] += 0.5 * (10 * u ** 3 - 15 * u ** 4 + 6 * u ** 5)
        write_dataset(eps, out)
    return out


def make_teleop(data: Path) -> Path:
    out = data / "teleop.mcap"
    if not out.exists():
        sys.path.insert(0, str(REPO / "tests"))
        from support.recording_factory import write_teleop_recording
        write_teleop_recording(out, "mcap", seconds=3.0, episodes=2, size=(48, 64), texture=True)
    return out


def run(cmd: list[str], timeout: int = 1800) -> tuple[int, float, str, str]:
    """(exit code, seconds, stdout, stderr) of a tool run, offline."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "COLUMNS": "200"}
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO)
        return p.returncode, round(time.perf_counter() - t0, 2), p.stdout, p.stderr
    except subprocess.TimeoutExpired:
        return 124, float(timeout), "", "timed out"


def _by_check(pairs) -> dict[str, list[str]]:
    out: dict[str, set[str]] = {}
    for check, episode in pairs:
        out.setdefault(check, set()).add("-" if episode is None else str(episode))
    return {k: sorted(v, key=lambda e: (len(e), e)) for k, v in sorted(out.items())}


def wp_data(target: Path, out: Path, profile: str | None) -> dict:
    cmd = WP + ["validate", str(target), "--json", str(out), "--no-progress"] + (["--profile", profile] if profile else [])
    rc, secs, _, log = run(cmd)
    if not out.exists():
        return {"rc": rc, "seconds": secs, "error": log[-2000:]}
    r = json.loads(out.read_text())
    return {"rc": rc, "seconds": secs, "score": r["score"],
            "findings": _by_check((f["check"], f["episode"]) for f in r["findings"] if f["severity"] != "info")}


def lerobot_lint(bin_: Path, target: Path, out: Path) -> dict:
    rc, secs, _, log = run([str(bin_ / "lelint"), "check", str(target), "--json", str(out)])
    if not out.exists():
        return {"rc": rc, "seconds": secs, "error": log[-2000:]}
    r = json.loads(out.read_text())
    return {"rc": rc, "seconds": secs,
            "findings": _by_check((f["check"], f["episode"]) for f in r["findings"] if f["severity"] != "info")}


def lerobot_doctor(bin_: Path, target: Path) -> dict:
    rc, secs, log, err = run([str(bin_ / "lerobot-doctor"), "check", str(target), "--json"])
    try:
        r = json.loads(log[log.index("{"):log.rindex("}") + 1])
    except ValueError:
        return {"rc": rc, "seconds": secs, "error": (log + err)[-2000:]}
    return {"rc": rc, "seconds": secs, "findings": {
        c["name"]: [m["message"] for m in c["messages"] if m["severity"].lower() != "pass"]
        for c in r["checks"] if c["severity"].lower() != "pass"}}


def deepen_grade(bin_: Path, target: Path, out: Path) -> dict:
    rc, secs, _, log = run([str(bin_ / "deepen"), "grade", str(target), "--json", "-o", str(out), "--quiet"])
    if not out.exists():
        return {"rc": rc, "seconds": secs, "error": log[-2000:]}
    r = json.loads(out.read_text())
    pairs = [(c["check_id"], e["episode_id"]) for e in r.get("episodes", []) for c in e["checks"]
             if c["severity"] in ("warn", "fail")]
    pairs += [(c["check_id"], None) for c in r.get("dataset_level_checks", []) if c["severity"] in ("warn", "fail")]
    return {"rc": rc, "seconds": secs, "grade": r["overall"]["grade"], "findings": _by_check(pairs)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="/tmp/peer_checks")
    ap.add_argument("--peers", default="/tmp/peers", help="throwaway venv for the peer tools")
    ap.add_argument("--sim-episodes", type=int, default=6)
    args = ap.parse_args()
    data = Path(args.data)
    data.mkdir(parents=True, exist_ok=True)
    bin_ = ensure_peers(Path(args.peers))
    (data / "defects_profile.yaml").write_text(json.dumps(DEFECTS_PROFILE))   # JSON is YAML
    targets = {"sim_lift": (make_sim(data, args.sim_episodes), "pipelines/sim_mcap.yaml", True),
               "defects": (make_defects(data), str(data / "defects_profile.yaml"), True),
               "teleop_mcap": (make_teleop(data), "pipelines/teleop_ros2_panda.yaml", False)}
    results = {"command": " ".join(["benchmarks/peer_checks.py"] + sys.argv[1:]), "peers": PEERS,
               "planted": PLANTED, "datasets": {}}
    for name, (target, profile, lerobot) in targets.items():
        out = data / "reports" / name
        out.mkdir(parents=True, exist_ok=True)
        row = {"target": str(target), "wp-data": wp_data(target, out / "wp.json", profile),
               "deepen-grade": deepen_grade(bin_, target, out / "deepen.json")}
        if lerobot:
            row["lerobot-lint"] = lerobot_lint(bin_, target, out / "lelint.json")
            row["lerobot-doctor"] = lerobot_doctor(bin_, target)
        results["datasets"][name] = row
        print(json.dumps({name: row}, indent=1)[:3000], flush=True)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
