"""`wp-data probe`: check the serving layers one at a time (WAM, policy, simulator), each with
one observation, as a user does before a long evaluation. Returns a row per layer."""
from __future__ import annotations

import time

from wp_data.core.errors import UserError


def _timed(fn):
    start = time.perf_counter()
    value = fn()
    return value, 1000 * (time.perf_counter() - start)


def blank_observation(cameras, state_dim: int, image_size: int) -> dict:
    """Black frames for `cameras`, a zero state of `state_dim` and an instruction."""
    import numpy as np
    return {**{c: np.zeros((image_size, image_size, 3), np.uint8) for c in cameras},
            "state": np.zeros(state_dim, np.float32), "instruction": "lift the red cube"}


def probe(wam: str | None = None, policy: str | None = None, sim: str | None = None,
          image_size: int = 64) -> list[dict]:
    """Check the serving layers one at a time: WAM, policy, simulator. Returns result rows."""
    import numpy as np
    rows = []

    def check(layer: str, fn) -> None:
        try:
            detail, ms = _timed(fn)
            rows.append({"layer": layer, "ok": True, "ms": round(ms, 1), "detail": detail})
        except Exception as e:  # a probe reports, it does not crash
            rows.append({"layer": layer, "ok": False, "ms": None, "detail": f"{type(e).__name__}: {e}"})

    from wp_data.sim.envs.tasks import PANDA
    obs = blank_observation(PANDA.cameras, PANDA.state_dim, image_size)   # the sim's, until one answers
    if sim:
        def sim_check():
            from wp_data.sim.envs.tasks import SimTask
            task = SimTask(sim, image_size=image_size)
            try:
                o = task.reset(seed=0)
            finally:
                task.close()
            obs.update({k: o[k] for k in (*task.cameras, "state", "instruction") if k in o})
            return {k: list(np.shape(v)) if not isinstance(v, str) else v for k, v in o.items()}
        check(f"sim {sim}", sim_check)
    if wam:
        def wam_check():   # the live observation through the same WAM input transform as eval
            from wp_data.wam.live import LivePriors
            from wp_data.wam.open import open_wam
            with open_wam(wam, batch_size=1) as model:
                spec = model.spec
                out = LivePriors(model, state_dim=len(obs["state"]))(obs)
            return {"latents": list(out.latents.shape), "trajectory": list(out.trajectory.shape),
                    "declared": {"latent_shape": spec.latent_shape, "horizon": spec.horizon}}
        check(f"wam {wam}", wam_check)
    if policy:
        def policy_check():
            from pathlib import Path
            from wp_data.policies.adapters import make_policy
            if Path(policy).is_dir():
                from wp_data.policies.checkpoint import check_priors
                check_priors(policy, wam, no_priors=False)
            p = make_policy(policy, wam=wam)
            meta = getattr(p, "metadata", None) or {}
            if meta.get("priors") not in (None, "none") and not meta.get("wam"):
                raise UserError(f"policy server {policy}: serves a policy trained with WAM priors "
                                f"({meta['priors']}) without a WAM: its priors are dropped")
            o = obs
            if p.io is not None and not sim:   # no simulator: an observation of the policy's own shape
                o = blank_observation(p.io.cameras, p.io.state_dim, image_size)
            elif p.io is not None:
                from wp_data.sim.envs.tasks import SimTask
                p.io.check_env(SimTask.embodiment, policy, sim)
            p.reset()
            chunk = np.asarray(p.act(o))
            if chunk.ndim != 2 or not np.isfinite(chunk).all():
                raise UserError(f"policy answered {chunk.shape} (expected [K, A], finite)")
            return {"chunk": list(chunk.shape)}
        check(f"policy {policy}", policy_check)
    return rows
