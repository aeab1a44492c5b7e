"""Motion quality per episode: smoothness (log dimensionless jerk) and time at the joint limits.

`SMOOTHNESS_LOW` is Balasubramanian et al. 2015's LDLJ on the speed profile of the state:
-ln(D^3 / v_peak^2 * integral of (d^2 v / dt^2)^2 dt). It is 0-ish for one smooth reach
and drops by about 4 * ln(k) when a movement breaks into k stop-and-go pieces (a stuttering
stream, a shaky operator). It grows more negative with duration too, so the threshold is a
per-rig setting (deepen-grade's warning cut-off, -20, by default).

`JOINT_LIMIT_SATURATION` holds the state against the robot's declared limits (a profile
lists them per state dimension; the shipped Panda profile carries Franka's), unlike a
proxy from the observed range: a joint parked at its stop is what a policy then learns.
"""
from __future__ import annotations

import numpy as np

from wp_data.core.errors import UserError
from wp_data.core.episode import AlignedEpisode
from wp_data.validate.findings import Config, Finding, frame_runs, frames_at, index_list, register, register_check

SMOOTHNESS = register("SMOOTHNESS_LOW", "warning", "episode",
                      "State moves jerkily (log dimensionless jerk below a threshold)",
                      min_ldlj=-20.0, state_dims="", min_frames=6)
JOINT_LIMITS = register("JOINT_LIMIT_SATURATION", "warning", "episode",
                        "State at or beyond the robot's declared joint limits for a share of the episode",
                        lower="", upper="", margin=0.05, max_share=0.1)


def _floats(text: str) -> list[float]:
    return [float(p) for p in str(text).split(",") if p.strip()]


def _state(ep: AlignedEpisode) -> np.ndarray | None:
    s = ep.features.get("observation.state")
    if s is None or s.ndim != 2 or not len(s):
        return None
    return s.astype(np.float64)


def ldlj(pos: np.ndarray, dt: float) -> float | None:
    """Log dimensionless jerk of a (T, D) position track sampled every dt; None when it
    never moves (no speed peak to normalise by)."""
    speed = np.linalg.norm(np.gradient(pos, dt, axis=0), axis=1)
    peak = float(speed.max())
    if not np.isfinite(peak) or peak <= 1e-9:
        return None
    jerk = np.gradient(np.gradient(speed, dt), dt)
    duration = (len(pos) - 1) * dt
    value = duration ** 3 / peak ** 2 * float(np.sum(jerk ** 2) * dt)
    return float(-np.log(value)) if value > 0 else None


def limits_of(cfg: Config) -> tuple[np.ndarray, np.ndarray] | None:
    """The declared (lower, upper) per state dimension, or None when the profile has none."""
    p = cfg.params(JOINT_LIMITS)
    lo, hi = _floats(p["lower"]), _floats(p["upper"])
    if not lo and not hi:
        return None
    if len(lo) != len(hi) or any(a >= b for a, b in zip(lo, hi)):
        raise UserError(f"profile validate.{JOINT_LIMITS}: lower and upper need one value per joint, "
                        f"lower < upper (got {len(lo)} lower, {len(hi)} upper)")
    return np.array(lo), np.array(hi)


def not_run(cfg: Config) -> dict[str, str]:
    """Checks of this module that cannot run with this configuration, and why."""
    if cfg.enabled(JOINT_LIMITS) and limits_of(cfg) is None:
        return {JOINT_LIMITS: f"{JOINT_LIMITS}: the profile declares no joint limits "
                              "(validate.JOINT_LIMIT_SATURATION.lower / upper)"}
    return {}


@register_check("episode", order=50)
def check_quality(ep: AlignedEpisode, cfg: Config, episode: str, evidence=None) -> list[Finding]:
    state = _state(ep)
    if state is None:
        return []
    found: list[Finding] = []
    if cfg.enabled(SMOOTHNESS):
        found += smoothness(ep, state, cfg, episode)
    if cfg.enabled(JOINT_LIMITS) and (limits := limits_of(cfg)) is not None:
        found += joint_limits(ep, state, limits, cfg, episode)
    return found


def smoothness(ep: AlignedEpisode, state: np.ndarray, cfg: Config, episode: str) -> list[Finding]:
    p = cfg.params(SMOOTHNESS)
    dims = index_list(p["state_dims"]) or list(range(state.shape[1]))
    if len(state) < p["min_frames"] or max(dims) >= state.shape[1]:
        return []
    pos = state[:, dims]
    if not np.isfinite(pos).all():
        return []                    # ACTION_NAN reports it
    value = ldlj(pos, 1.0 / ep.fps)
    if value is None or value >= p["min_ldlj"]:
        return []
    return [cfg.finding(SMOOTHNESS, f"log dimensionless jerk {value:.1f} < {p['min_ldlj']:g} "
                        "(stop-and-go or shaking motion)", episode=episode, stream="observation.state",
                        value=round(value, 3), threshold=p["min_ldlj"],
                        **frames_at(ep, 0, len(state) - 1))]


def joint_limits(ep: AlignedEpisode, state: np.ndarray, limits: tuple[np.ndarray, np.ndarray],
                 cfg: Config, episode: str) -> list[Finding]:
    p = cfg.params(JOINT_LIMITS)
    lo, hi = limits
    n = len(lo)
    if state.shape[1] < n:
        return [cfg.finding(JOINT_LIMITS, f"state has {state.shape[1]} dims, the profile declares "
                            f"limits for {n} joints", episode=episode, stream="observation.state")]
    q = state[:, :n]
    at_limit = (q <= lo + p["margin"]) | (q >= hi - p["margin"])
    share = at_limit.mean(axis=0)
    worst = int(share.argmax())
    if share[worst] <= p["max_share"]:
        return []
    runs = frame_runs(at_limit[:, worst])
    beyond = int(((q[:, worst] < lo[worst]) | (q[:, worst] > hi[worst])).sum())
    return [cfg.finding(JOINT_LIMITS, f"joint {worst} within {p['margin']:g} of its limits "
                        f"[{lo[worst]:g}, {hi[worst]:g}] in {share[worst]:.0%} of frames"
                        + (f" ({beyond} frames beyond them)" if beyond else ""),
                        episode=episode, stream=f"observation.state[{worst}]",
                        value=round(float(share[worst]), 4), threshold=p["max_share"],
                        **frames_at(ep, runs[0][0], runs[-1][1]))]
