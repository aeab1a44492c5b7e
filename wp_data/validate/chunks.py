"""Chunk-format checks for a policy that predicts K-step action chunks (horizon K).

The World Pilot recipe: actions normalised to [-1, 1], chunks of K frames from every start
frame, padded past the episode end. The action's width and which dims are rotations come from
the data, not from a robot: ACTION_DIM_MISMATCH holds each episode to `dim` when a profile
sets it, else to the width the dataset declares (its action feature), else to the width of
the first episode checked; ROTATION_WRAP judges the dims `rot_dims` names (radians), by default
those whose feature names say a rotation (roll/pitch/yaw, rx/ry/rz, wx/wy/wz, axis_angle), each in
the unit its range shows: radians up to 2.5 pi, degrees from 4 pi (a joint in degrees); a range
in between, or an action without names, is not judged, and the report says why.
"""
from __future__ import annotations

import re

import numpy as np

from wp_data.core.episode import AlignedEpisode
from wp_data.validate.findings import (Config, Finding, capped, frame_runs, frames_at, index_list, indices,
                                      register, register_check)

SHORT = register("CHUNK_SHORT_EPISODE", "error", "episode", "Episode shorter than the horizon K")
PADDING = register("CHUNK_PADDING", "warning", "dataset", "Share of chunks that need padding",
                   max_share=0.2)
DIM = register("ACTION_DIM_MISMATCH", "error", "episode",
               "Action dimension differs from the dataset's", dim=0)
NAN = register("ACTION_NAN", "error", "episode", "NaN or infinite action/state values")
RANGE = register("ACTION_RANGE", "warning", "episode",
                 "Actions outside the normalisation range the recipe uses", low=-1.0, high=1.0)
WRAP = register("ROTATION_WRAP", "error", "episode",
                "Rotation delta jumps across +-pi", rot_dims="auto", threshold=float(np.pi))
ROTATION_NAME = re.compile(r"(^|[_.])(d_)?(roll|pitch|yaw|r[xyz]|w[xyz]|axis_angle\d?)($|[_.])", re.I)
DIVERGENCE = register("ACTION_STATE_DIVERGENCE", "warning", "episode",
                      "Integrated delta actions disagree with the state trajectory",
                      action_dims="0,1,2", state_dims="0,1,2", min_corr=0.3, max_lag=2)
DELTA_ABS = register("ACTION_DELTA_ABSOLUTE", "warning", "episode",
                     "Action looks absolute where declared delta, or the reverse",
                     action_dims="0,1,2", state_dims="0,1,2", ratio=0.5)


@register_check("episode", order=20)
def check_chunks(ep: AlignedEpisode, cfg: Config, episode: str, evidence=None) -> list[Finding]:
    act = ep.features.get("action")
    state = ep.features.get("observation.state")
    found: list[Finding] = []
    K, T = cfg.horizon, ep.length
    if cfg.enabled(SHORT) and T < K:
        found.append(cfg.finding(SHORT, f"{T} frames < horizon K={K}: no full chunk",
                                 episode=episode, value=float(T), threshold=float(K),
                                 **frames_at(ep, 0, max(T - 1, 0))))
    if act is None or act.ndim != 2:
        return found
    want, whose = expected_action_dim(ep, act, cfg, episode)
    if cfg.enabled(DIM) and act.shape[1] != want:
        found.append(cfg.finding(DIM, f"action has {act.shape[1]} dims, {whose} {want}",
                                 episode=episode, stream="action", value=float(act.shape[1]),
                                 threshold=float(want)))
    if cfg.enabled(NAN):
        for key, arr in (("action", act), ("observation.state", state)):
            if arr is not None and arr.ndim == 2:
                bad = ~np.isfinite(arr).all(axis=1)
                found += capped([cfg.finding(NAN, f"{b - a + 1} frame(s) with NaN/inf", episode=episode,
                                             stream=key, value=float(b - a + 1), threshold=0.0,
                                             **frames_at(ep, a, b)) for a, b in frame_runs(bad)])
    finite = np.nan_to_num(act.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    if cfg.enabled(RANGE):
        found += capped(action_range(finite, ep, cfg, episode))
    if cfg.enabled(WRAP):
        wraps, why = rotation_wrap(finite, ep, cfg, episode)
        found += capped(wraps)
        if why and evidence is not None:
            evidence.add_not_judged(WRAP, episode, why)
    if state is not None and state.ndim == 2 and T > 3:
        a, s = _hold(act), _hold(state)
        for check, fn in [(DIVERGENCE, divergence), (DELTA_ABS, delta_absolute)]:
            if cfg.enabled(check):
                found += fn(a, s, ep, cfg, episode)
    return found


def expected_action_dim(ep: AlignedEpisode, act: np.ndarray, cfg: Config, episode: str) -> tuple[int, str]:
    """(width, who expects it): the profile's `dim`, the width the action's feature names
    declare, the dataset's declared width (cfg.action_dim), or the first episode's, kept."""
    if dim := int(cfg.params(DIM)["dim"]):
        return dim, "the profile expects"
    names = ep.names.get("action")
    if names and len(names) != act.shape[1]:
        return len(names), "its feature names declare"
    if cfg.action_dim is None:
        cfg.action_dim, cfg.action_dim_from = act.shape[1], f"the first episode ({episode}) has"
    return cfg.action_dim, cfg.action_dim_from


def rotation_dims(ep: AlignedEpisode, width: int, cfg: Config) -> list[int]:
    """The action dims ROTATION_WRAP judges: `rot_dims` as set, or those whose names say a rotation."""
    p = cfg.params(WRAP)
    if str(p["rot_dims"]).strip().lower() != "auto":
        return [d for d in index_list(p["rot_dims"]) if d < width]
    names = ep.names.get("action") or []
    return [i for i, n in enumerate(names) if ROTATION_NAME.search(str(n))] if len(names) == width else []


def _hold(x: np.ndarray) -> np.ndarray:
    """Non-finite rows replaced by the last finite one (ACTION_NAN reports them)."""
    x = x.astype(np.float64)
    ok = np.isfinite(x).all(axis=1)
    if ok.all() or not ok.any():
        return np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
    idx = np.maximum.accumulate(np.where(ok, np.arange(len(x)), 0))
    idx[:np.argmax(ok)] = np.argmax(ok)          # leading bad rows take the first good one
    return x[idx]


def action_range(act: np.ndarray, ep, cfg: Config, episode: str) -> list[Finding]:
    p = cfg.params(RANGE)
    out = []
    for a, b in frame_runs(((act < p["low"]) | (act > p["high"])).any(axis=1)):
        seg = act[a:b + 1]
        worst = seg.flat[np.argmax(np.maximum(seg - p["high"], p["low"] - seg))]
        dims = sorted(set(np.flatnonzero(((seg < p["low"]) | (seg > p["high"])).any(axis=0))))
        out.append(cfg.finding(RANGE, f"action dim(s) {indices(dims)} reach {worst:.3f}, outside "
                               f"[{p['low']}, {p['high']}]", episode=episode, stream="action",
                               value=round(float(worst), 6),
                               threshold=p["high"] if worst > p["high"] else p["low"],
                               **frames_at(ep, a, b)))
    return out


# |values| of a rotation dim: up to RADIANS_MAX it is radians (an angle, or a delta across a
# wrap: about 2 pi); from DEGREES_MIN ("well over 2 pi") degrees; in between it cannot tell
RADIANS_MAX, DEGREES_MIN = 2.5 * np.pi, 4 * np.pi


def rotation_units(act: np.ndarray, dims: list[int], names: list[str], explicit: bool):
    """(dims judged, their units "rad" / "deg", why the others are not judged or None)."""
    if explicit:                                  # `rot_dims` set: the user says radians
        return dims, ["rad"] * len(dims), None
    judged, units, unsure = [], [], []
    for d in dims:
        peak = float(np.abs(act[:, d]).max()) if len(act) else 0.0
        if peak <= RADIANS_MAX or peak >= DEGREES_MIN:
            judged.append(d)
            units.append("rad" if peak <= RADIANS_MAX else "deg")
        else:
            unsure.append(f"{names[d]} reaches {peak:.2f}")
    why = (f"{', '.join(unsure)}: neither radians (<= 2.5 pi) nor clearly degrees (>= 4 pi); "
           "rot_dims names the radian dims") if unsure else None
    return judged, units, why


def rotation_wrap(act: np.ndarray, ep, cfg: Config, episode: str) -> tuple[list[Finding], str | None]:
    """(findings, why some rotation dims were not judged or None)."""
    p = cfg.params(WRAP)
    explicit = str(p["rot_dims"]).strip().lower() != "auto"
    names = ep.names.get("action") or []
    if not explicit and len(names) != act.shape[1]:
        return [], "the action has no names to tell its rotation dims by; rot_dims names them"
    names = names if len(names) == act.shape[1] else [f"dim {i}" for i in range(act.shape[1])]
    dims, units, why = rotation_units(act, rotation_dims(ep, act.shape[1], cfg), names, explicit)
    if not dims:
        return [], why
    rot = act[:, dims]
    if cfg.action_convention == "absolute":     # absolute angles: the jump is between frames
        rot = np.vstack([np.zeros((1, len(dims))), np.diff(rot, axis=0)])
    limit = np.array([p["threshold"] * (1 if u == "rad" else 180 / np.pi) for u in units])
    over = np.abs(rot) / limit
    out = []
    for a, b in frame_runs((over > 1).any(axis=1)):
        i, j = np.unravel_index(np.argmax(over[a:b + 1]), (b - a + 1, len(dims)))
        step = rot[a + i, j]
        out.append(cfg.finding(WRAP, f"{names[dims[j]]}: rotation step of {step:.3f} {units[j]} "
                               f"(a +-{'pi' if units[j] == 'rad' else '180 deg'} wrap, not a motion)",
                               episode=episode, stream="action", value=round(float(abs(step)), 6),
                               threshold=round(float(limit[j]), 6), **frames_at(ep, a, b)))
    return out, why


def _corr(x: np.ndarray, y: np.ndarray) -> float | None:
    if len(x) < 3 or np.std(x) < 1e-9 or np.std(y) < 1e-9:
        return None
    return float(np.corrcoef(x, y)[0, 1])


def _dims(p: dict, act: np.ndarray, s: np.ndarray) -> list[tuple[int, int]]:
    pairs = zip(index_list(p["action_dims"]), index_list(p["state_dims"]))
    return [(a, b) for a, b in pairs if a < act.shape[1] and b < s.shape[1]]


def divergence(act, s, ep, cfg: Config, episode: str) -> list[Finding]:
    """Delta actions should move the state the same way (best lag up to max_lag frames)."""
    p = cfg.params(DIVERGENCE)
    corrs = []
    for da, ds in _dims(p, act, s):
        target = np.diff(s[:, ds]) if cfg.action_convention == "delta" else s[1:, ds]
        best = [c for L in range(int(p["max_lag"]) + 1)
                if (c := _corr(act[:len(target) - L, da], target[L:])) is not None]
        if best:
            corrs.append(max(best))
    if not corrs or min(corrs) >= p["min_corr"]:
        return []
    return [cfg.finding(DIVERGENCE, f"action vs state motion correlation {min(corrs):.2f} "
                        f"(per dim: {', '.join(f'{c:.2f}' for c in corrs)})", episode=episode,
                        stream="action", value=round(min(corrs), 4), threshold=p["min_corr"],
                        **frames_at(ep, 0, ep.length - 1))]


def delta_absolute(act, s, ep, cfg: Config, episode: str) -> list[Finding]:
    """An absolute action sits near the next state; a delta one near zero."""
    p = cfg.params(DELTA_ABS)
    dims = _dims(p, act, s)
    if not dims:
        return []
    a = act[:-1, [d for d, _ in dims]]
    nxt = s[1:, [d for _, d in dims]]
    if np.abs(nxt).mean() < 1e-3 or np.abs(a).mean() < 1e-9:
        return []                               # state at the origin: cannot tell
    ratio = float(np.abs(a - nxt).mean() / np.abs(a).mean())
    looks = "absolute" if ratio < p["ratio"] else "delta"
    if looks == cfg.action_convention:
        return []
    return [cfg.finding(DELTA_ABS, f"action looks {looks} (|action - next state| / |action| = "
                        f"{ratio:.3f}) but the convention is {cfg.action_convention}",
                        episode=episode, stream="action", value=round(ratio, 4),
                        threshold=p["ratio"], **frames_at(ep, 0, ep.length - 1))]
