"""A LIBERO demo policy on the same scene offline and closed loop: its first query at init
state I (after LIBERO's 10 settling steps, as `wp-data eval` asks it) against the training
row of the demo recorded from init state I.

    .venv/bin/python benchmarks/live_vs_shards.py OUT RUN [RUN ...] [--episodes 3]

OUT: a `pipelines/libero_demo.yaml` output (recordings/, shards/, wam/); RUN: its runs/<priors>
folders (a run with priors gets OUT/wam online). Per demo: the live frames against the shard
rows' (which row matches) and against the recorded HDF5 frame (uncompressed, turned upright),
the normalised state against the row's, and the first action of the chunk the policy gives
live, on the shard row (the same noise) and in the demo. Writes
benchmarks/results/live_vs_shards.json.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def compare(out: Path, runs: list[str], episodes: int) -> list[dict]:
    import h5py
    import numpy as np
    import torch
    from wp_data.policies.checkpoint import load_policy, trained_priors
    from wp_data.shards import ShardDataset
    from wp_data.sim.envs.libero_env import WAIT_STEPS, LiberoTask

    rec = json.loads((out / "recordings" / "record.json").read_text())
    task = rec["tasks"][0]
    inits = [t["init_state"] for t in task["tried"] if t["success"]]
    ds = ShardDataset(out / "shards")
    h5 = h5py.File(glob.glob(str(out / "recordings" / task["file"]))[0], "r")
    env = LiberoTask(rec["suite"], task["task_id"], ds.manifest.image_size)
    policies = {r: load_policy(r, wam=out / "wam" if trained_priors(r) != "none" else None) for r in runs}
    rows = []
    for ep, init in enumerate(inits[:episodes]):
        env.reset(init, None, render=False)
        obs = env.wait(WAIT_STEPS)
        b = ds.__getitems__(ds.episode_rows([ep])[:4].tolist())
        live = np.stack([obs[v] for v in ds.manifest.views]).astype(int)
        image_diff = [float(np.abs(b["images"][i].numpy().astype(int) - live).mean()) for i in range(4)]
        k = int(np.argmin(image_diff))
        raw = h5[f"data/demo_{ep}/obs/agentview_rgb"][WAIT_STEPS][::-1, ::-1].astype(int)
        row = {"init_state": init, "episode": ep, "shard_row": k,
               "image_abs_diff_rows_0_3": [round(d, 2) for d in image_diff],
               "image_abs_diff_hdf5": round(float(np.abs(raw - obs[ds.manifest.views[0]].astype(int)).mean()), 3),
               "policies": {}}
        for run, p in policies.items():
            p.reset()
            a_live = p.act(obs)
            noise = torch.randn(1, p.cfg.horizon, p.cfg.action_dim, generator=torch.Generator().manual_seed(p.seed))
            one = {key: v[k:k + 1] if torch.is_tensor(v) else v for key, v in b.items()}
            a_row = p.io.actions(p.model.sample(one, noise=noise)[0].numpy())
            demo = p.io.actions(b["actions"][k].numpy())
            row["policies"][Path(run).name] = {
                "state_max_abs_diff": float(np.abs(p.io.observation(obs)["state"] - b["state"][k].numpy()).max()),
                "live_first_action": np.round(a_live[0], 3).tolist(), "row_first_action": np.round(a_row[0], 3).tolist(),
                "demo_first_action": np.round(demo[0], 3).tolist(),
                "mse_live_demo": round(float(np.mean((a_live - demo) ** 2)), 5),
                "mse_row_demo": round(float(np.mean((a_row - demo) ** 2)), 5),
                "mse_live_row": round(float(np.mean((a_live - a_row) ** 2)), 5)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    env.close()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--episodes", type=int, default=3)
    a = ap.parse_args()
    rows = compare(a.out, a.runs, a.episodes)
    dest = Path(__file__).parent / "results" / "live_vs_shards.json"
    dest.write_text(json.dumps({"out": str(a.out), "runs": a.runs, "rows": rows}, indent=1) + "\n")
    print(f"wrote {dest}")


if __name__ == "__main__":
    main()
