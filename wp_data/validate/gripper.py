"""Gripper checks over one aligned episode: range, polarity, inert, chatter, lag, convention.

The gripper command is one action dimension (`action_dim`, default the last) between
`command_open` and `command_closed` (auto: the dataset's declared convention, signed: -1
open, +1 close; unit: 0 open, 1 close). The gripper state is one state dimension
(`state_dim`, default -2: LIBERO's left finger qpos) between `open` and `closed`. Both are
mapped to "closedness" (0 open, 1 closed) to compare. A check that cannot judge an episode
(a command that never toggles, a state that never moves, too few frames) says why in the
evidence's `not_judged`, which the report lists: it is never a silent pass.
"""
from __future__ import annotations

import numpy as np

from wp_data.core.episode import AlignedEpisode
from wp_data.validate.evidence import Evidence
from wp_data.validate.findings import Config, Finding, capped, frame_runs, frames_at, register, register_check

_AXES = dict(action_dim=-1, state_dim=-2, open=0.04, closed=0.0, command_open="auto", command_closed="auto")
RANGE = register("GRIPPER_RANGE", "warning", "episode",
                 "Gripper state outside the declared open/closed range", tol=0.1, **_AXES)
POLARITY = register("GRIPPER_POLARITY", "error", "episode",
                    "Gripper state moves opposite to the command (inverted convention)",
                    min_corr=0.5, max_lag_s=0.5, **_AXES)
INERT = register("GRIPPER_INERT", "warning", "episode",
                 "Gripper state never changes in an episode that should grasp",
                 min_change=0.05, expect_grasp=True, **_AXES)
CHATTER = register("GRIPPER_CHATTER", "warning", "episode", "Rapid gripper command toggling",
                   window_s=1.0, max_toggles=4, **_AXES)
LAG = register("GRIPPER_LAG", "warning", "episode",
               "Gripper state follows the command later than a threshold",
               max_lag_ms=300.0, move=0.1, **_AXES)
NOT_NORMALIZED = register("GRIPPER_NOT_NORMALIZED", "warning", "episode",
                          "Gripper command not in the declared convention", tol=0.05, **_AXES)


# which gripper signals each check reads
NEEDS = {RANGE: {"state"}, NOT_NORMALIZED: {"command"}, CHATTER: {"command"},
         INERT: {"state", "command"}, POLARITY: {"state", "command"}, LAG: {"state", "command"}}


def not_run(cfg: Config) -> dict[str, str]:
    """Gripper checks not judged: the profile maps no gripper state / command for them to read
    (and no `validate:` setting names the dims), so they do not run on an arm joint."""
    if cfg.gripper_roles is None:
        return {}
    out = {}
    for check, needs in NEEDS.items():
        missing = needs - cfg.gripper_roles
        told = {"state_dim", "action_dim"} & set(cfg.overrides.get(check, {}))
        if missing and not told and cfg.enabled(check):
            what = " and ".join(f"gripper {m}" for m in sorted(missing, reverse=True))
            out[check] = (f"{check}: not judged: the profile maps no {what} (no `gripper:` section"
                          f"{'' if 'command' not in missing else ' / action.gripper_topic'}; see docs/profile.md)")
    if cfg.command_from_state:   # the action's gripper is the state's own change: it always agrees
        for check in (POLARITY, LAG):
            if check not in out and cfg.enabled(check):
                out[check] = (f"{check}: not judged: the action's gripper is derived from the gripper state "
                              "(action from state_delta / next_state), so it cannot disagree with it; map a "
                              "recorded gripper command (action.gripper_topic) to judge it")
    return out


def command_range(cfg: Config, check: str) -> tuple[float, float]:
    """The gripper command's (open, closed): as set, else the declared convention's."""
    p = cfg.params(check)
    auto = (-1.0, 1.0) if cfg.gripper_convention == "signed" else (0.0, 1.0)
    return tuple(a if str(v).strip().lower() == "auto" else float(v)
                 for a, v in zip(auto, (p["command_open"], p["command_closed"])))


def _axes(cfg: Config, check: str, ep: AlignedEpisode):
    """(command closedness, state closedness, raw command, raw state, (open, closed)), or a
    str saying why the episode has no gripper to judge."""
    p = cfg.params(check)
    act, state = ep.features.get("action"), ep.features.get("observation.state")
    if state is None or state.ndim != 2 or not len(state):
        return "the episode has no observation.state vector"
    if act is None or act.ndim != 2 or len(act) != len(state):
        if "command" in NEEDS[check]:
            return "the episode has no action vector beside its state"
        act = None                                    # GRIPPER_RANGE reads the state alone
    try:
        s = np.nan_to_num(state[:, p["state_dim"]].astype(float))     # NaNs: ACTION_NAN says so
        cmd = np.zeros(len(s)) if act is None else np.nan_to_num(act[:, p["action_dim"]].astype(float))
    except IndexError:
        return (f"action_dim {p['action_dim']} / state_dim {p['state_dim']} outside the episode's "
                f"{'no' if act is None else act.shape[1]}-D action / {state.shape[1]}-D state")
    opened, closed = p["open"], p["closed"]
    c_open, c_closed = command_range(cfg, check)
    # not clipped: a 0..100 command clipped to [0, 1] reads as constant, and judges nothing
    k = (cmd - c_open) / ((c_closed - c_open) or 1.0)
    c = (s - opened) / ((closed - opened) or 1.0)
    return k, c, cmd, s, (opened, closed)


@register_check("episode", order=30)
def check_gripper(ep: AlignedEpisode, cfg: Config, episode: str,
                  evidence: Evidence | None = None) -> list[Finding]:
    """Each gripper check's findings; a check that cannot judge the episode (its function
    returns a str) says why in `evidence.not_judged`."""
    found: list[Finding] = []
    skipped = not_run(cfg)
    for check, fn in [(RANGE, gripper_range), (NOT_NORMALIZED, not_normalized),
                      (INERT, inert), (POLARITY, polarity), (CHATTER, chatter), (LAG, lag)]:
        if not cfg.enabled(check) or check in skipped:
            continue
        axes = _axes(cfg, check, ep)
        out = axes if isinstance(axes, str) else fn(axes, ep, cfg, episode)
        if isinstance(out, str):
            if evidence is not None:
                evidence.add_not_judged(check, episode, out)
        else:
            found += capped(out)
    axes = _axes(cfg, LAG, ep)
    if evidence is not None and not isinstance(axes, str) and LAG not in skipped:
        evidence.add_gripper(episode, ep.fps, axes[0], axes[1],
                             flagged=any(f.check.startswith("GRIPPER") for f in found))
    return found


def gripper_range(axes, ep, cfg: Config, episode: str) -> list[Finding]:
    _, c, _, s, (opened, closed) = axes
    tol = cfg.params(RANGE)["tol"]
    out = []
    for a, b in frame_runs((c < -tol) | (c > 1 + tol)):
        worst = s[a:b + 1][np.argmax(np.abs(c[a:b + 1] - 0.5))]
        out.append(cfg.finding(
            RANGE, f"state {worst:.4f} outside [{min(opened, closed)}, {max(opened, closed)}] "
            f"(+-{tol:.0%})", episode=episode, stream="observation.state",
            value=round(float(worst), 6), threshold=max(opened, closed) if worst > max(opened, closed)
            else min(opened, closed), **frames_at(ep, a, b)))
    return out


def not_normalized(axes, ep, cfg: Config, episode: str) -> list[Finding]:
    cmd = axes[2]
    p = cfg.params(NOT_NORMALIZED)
    tol = p["tol"]
    where = dict(episode=episode, stream="action", **frames_at(ep, 0, len(cmd) - 1))
    if "auto" not in {str(p["command_open"]).strip().lower(), str(p["command_closed"]).strip().lower()}:
        # a declared command range (a raw 0..100 command): held to it, tol a share of its span
        lo, hi = sorted(command_range(cfg, NOT_NORMALIZED))
        bad = cmd[(cmd < lo - tol * (hi - lo)) | (cmd > hi + tol * (hi - lo))]
        return [cfg.finding(NOT_NORMALIZED, f"gripper command {bad[0]:.3f} outside the declared "
                            f"command range [{lo:g}, {hi:g}]", value=round(float(bad[0]), 6),
                            threshold=hi if bad[0] > hi else lo, **where)] if len(bad) else []
    lo, hi = (-1.0, 1.0) if cfg.gripper_convention == "signed" else (0.0, 1.0)
    if cmd.min() < lo - tol or cmd.max() > hi + tol:
        bad = cmd[(cmd < lo - tol) | (cmd > hi + tol)]
        return [cfg.finding(NOT_NORMALIZED, f"gripper command {bad[0]:.3f} outside the "
                            f"{cfg.gripper_convention} range [{lo}, {hi}]",
                            value=round(float(bad[0]), 6), threshold=hi if bad[0] > hi else lo,
                            **where)]
    if cfg.gripper_convention == "signed" and cmd.min() >= -tol and np.any(np.abs(cmd) <= tol) \
            and cmd.max() > 0.5:
        return [cfg.finding(NOT_NORMALIZED, "gripper command spans [0, 1] (unit convention) "
                            "where the dataset declares signed [-1, 1]",
                            value=round(float(cmd.min()), 6), threshold=-1.0, **where)]
    if cfg.gripper_convention == "unit" and cmd.min() < -tol:
        return [cfg.finding(NOT_NORMALIZED, "gripper command goes negative (signed convention) "
                            "where the dataset declares unit [0, 1]",
                            value=round(float(cmd.min()), 6), threshold=0.0, **where)]
    return []


def inert(axes, ep, cfg: Config, episode: str) -> list[Finding] | str:
    k, c = axes[0], axes[1]
    p = cfg.params(INERT)
    commanded = np.ptp(k) > 0.5
    if not (commanded or p["expect_grasp"]):
        return "the command never toggles and expect_grasp is off: nothing says the gripper should move"
    if np.ptp(c) >= p["min_change"]:
        return []
    why = "the command toggles" if commanded else "the episode should grasp"
    return [cfg.finding(INERT, f"gripper state never changes (spread {np.ptp(c):.3f} of the "
                        f"open-closed range) although {why}", episode=episode,
                        stream="observation.state", value=round(float(np.ptp(c)), 6),
                        threshold=p["min_change"], **frames_at(ep, 0, len(c) - 1))]


def _corr(x: np.ndarray, y: np.ndarray) -> float:
    if len(x) < 3 or np.std(x) < 1e-9 or np.std(y) < 1e-9:
        return 0.0
    return float(np.corrcoef(x, y)[0, 1])


def _unjudgeable(axes, cfg: Config, check: str, min_state: float) -> str | None:
    """Why command and state cannot be compared (None: they can)."""
    k, c, cmd = axes[0], axes[1], axes[2]
    if len(k) < 3:
        return f"{len(k)} frame(s): too few to compare command and state"
    if k.min() < -0.5 or k.max() > 1.5:     # read against the wrong range, a toggle means nothing
        lo, hi = command_range(cfg, check)
        return (f"the command spans {cmd.min():.4g}..{cmd.max():.4g}, far outside its open-closed range "
                f"{lo:g}..{hi:g} (command_open / command_closed set it)")
    if np.ptp(k) <= 0.5:
        return (f"the command never toggles (it spans {np.ptp(k):.2f} of its open-closed range; "
                "command_open / command_closed set that range)")
    if np.ptp(c) < min_state:
        return (f"the state never moves (it spans {np.ptp(c):.3f} of its open-closed range; "
                "open / closed set that range)")
    return None


def polarity(axes, ep, cfg: Config, episode: str) -> list[Finding] | str:
    k, c = axes[0], axes[1]
    p = cfg.params(POLARITY)
    if why := _unjudgeable(axes, cfg, POLARITY, 0.05):
        return why
    lags = range(0, max(0, min(int(p["max_lag_s"] * ep.fps), len(k) - 3)) + 1)
    corr = max((_corr(k[:len(k) - L], c[L:]) for L in lags), key=abs)
    if corr >= -p["min_corr"]:
        return []
    return [cfg.finding(POLARITY, f"state closes when the command opens (correlation {corr:.2f}): "
                        "inverted gripper convention", episode=episode, stream="observation.state",
                        value=round(corr, 4), threshold=-p["min_corr"],
                        **frames_at(ep, 0, len(k) - 1))]


def _toggles(k: np.ndarray) -> np.ndarray:
    closed = k > 0.5
    return np.flatnonzero(closed[1:] != closed[:-1]) + 1


def chatter(axes, ep, cfg: Config, episode: str) -> list[Finding] | str:
    p = cfg.params(CHATTER)
    if axes[0].min() < -0.5 or axes[0].max() > 1.5:
        return _unjudgeable(axes, cfg, CHATTER, 0.0)
    t = _toggles(axes[0])
    win = max(1, int(round(p["window_s"] * ep.fps)))
    dense = np.zeros(len(axes[0]), dtype=bool)
    worst = 0
    for i in range(len(t)):
        j = np.searchsorted(t, t[i] + win)
        if j - i > p["max_toggles"]:
            dense[t[i]:t[j - 1] + 1] = True
            worst = max(worst, j - i)
    return [cfg.finding(CHATTER, f"{worst} command toggles within {p['window_s']} s",
                        episode=episode, stream="action", value=float(worst),
                        threshold=float(p["max_toggles"]), **frames_at(ep, a, b))
            for a, b in frame_runs(dense)]


def lag(axes, ep, cfg: Config, episode: str) -> list[Finding] | str:
    k, c = axes[0], axes[1]
    p = cfg.params(LAG)
    if why := _unjudgeable(axes, cfg, LAG, p["move"]):
        return why
    lags, first = [], None
    for i in _toggles(k):
        d = 1.0 if k[i] > k[i - 1] else -1.0
        moved = np.flatnonzero((c[i:] - c[i - 1]) * d > p["move"])
        if len(moved):
            lags.append(moved[0])
            first = i if first is None else first
    if not lags:
        return []
    ms = float(np.median(lags)) / ep.fps * 1000
    if ms <= p["max_lag_ms"]:
        return []
    return [cfg.finding(LAG, f"state follows the command {ms:.0f} ms late (median of "
                        f"{len(lags)} toggles)", episode=episode, stream="observation.state",
                        value=round(ms, 3), threshold=p["max_lag_ms"],
                        **frames_at(ep, first, first + int(np.median(lags))))]
