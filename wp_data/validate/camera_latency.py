"""CAMERA_LATENCY: how much older a camera's images are than their stamps, in ms.

Camera-vs-camera skew (CAMERA_SKEW) pairs each frame with the nearest other frame, so it
reads a lag modulo the frame period (at 20 fps 35 ms reads as 15 ms, at 30 fps as 1.7 ms)
and a lag both cameras share as nothing. This check measures against what does not alias:
the arm's motion. Each frame difference (mean absolute pixel change between consecutive
images) is fitted by how far the arm and the gripper moved between the two frames' stamps
shifted by a candidate lag, on a 1 ms grid; the best-fitting lag is the camera-to-state
latency. A lag L means the image stamped t shows the scene at t - L. A lag below
-max_latency_ms means the reference is stamped late (an image cannot show the future), so
that camera is not judged. The camera's header-minus-log offset is reported beside it
(CLOCK_OFFSET judges that one).
"""
from __future__ import annotations

import numpy as np

from wp_data.core.episode import RawStream
from wp_data.validate.findings import Config, Finding, register

CAMERA_LATENCY = register(
    "CAMERA_LATENCY", "warning", "raw",
    "Camera images older than their stamps, vs the arm's motion (frame differences against joint travel)",
    max_latency_ms=20.0, search_ms=150.0, min_frames=20, min_fit=0.5, min_motion=0.5)
LAG_STEP_MS = 1.0
# a latency is judged only when its jackknife standard error over the recordings' quarters
# is at most MAX_SPREAD_MS (two of them within the zoo's +-8 ms): a flat or bumpy fit curve
# (slow cameras, little motion, quantised images) moves its peak when part of the data is
# left out, and its pooled peak would be a confident-looking wrong number
MAX_SPREAD_MS = 6.0
PARTS = 4            # per recording


class LatencyCheck:
    """CAMERA_LATENCY over one recording or a batch: a camera's latency is a property of
    the rig, so the recordings' fit curves are pooled (per-file estimates go to the evidence).

    For a candidate lag L, frame k's image motion is fitted (least squares, intercept) by
    how far the arm and the gripper moved between stamp[k-1] - L and stamp[k] - L; the L
    with the best fit (R^2) is the latency, refined between 1 ms steps by a parabola.
    """

    def __init__(self, cfg: Config, evidence):
        self.cfg, self.evidence = cfg, evidence
        self.p = cfg.params(CAMERA_LATENCY)
        self.lags = np.arange(-self.p["search_ms"], self.p["search_ms"] + LAG_STEP_MS / 2, LAG_STEP_MS)
        self.pooled: dict[str, list] = {}        # camera -> [sum of fit curves x frames, frames, recordings]
        self.header: dict[str, list[float]] = {}
        self.reference: dict[str, str] = {}
        self.rate: dict[str, float] = {}          # camera -> frames a second
        self.unfitted: dict[str, list[str]] = {}     # camera -> why each recording could not fit it
        self.not_judged: dict[str, str] = {}        # camera -> why (set by finish)

    def add(self, streams: list[RawStream], label: str | None = None) -> None:
        """One recording's cameras; what cannot be measured is said in the evidence."""
        for cam in (s for s in streams if s.kind == "image" and len(s) > 2):
            key = f"{label}: {cam.name}" if label else cam.name
            why = self._fit(cam, streams, key)
            if why:
                self.evidence.latency[key] = {"reason": why}
                self.unfitted.setdefault(cam.name, []).append(f"{label}: {why}" if label else why)

    def _fit(self, cam: RawStream, streams: list[RawStream], key: str) -> str | None:
        """Fit one camera of one recording into the pool; a str says why it cannot be fitted."""
        refs = motion_reference(streams, _rate(cam))
        if not refs:
            return f"no arm state stream at twice the camera's rate ({_rate(cam):.0f} Hz)"
        if cam.clock == "header":
            self.header.setdefault(cam.name, []).append(float(np.median(cam.timestamps - cam.log_times)) / 1e6)
        terms = latency_terms(cam, refs, self.lags, self.p["min_motion"])
        if isinstance(terms, str):
            return terms
        (squares, total), n = fit_curve(*terms), len(terms[0])
        if total <= 0:
            return "no image motion to fit"
        residual = squares.sum(axis=1)
        lag, fit, edge = peak(self.lags, 1 - residual / total)
        # each quarter of the recording's frames (in time), under the recording's fit: the jackknife's parts
        parts = [squares[:, part].sum(axis=1) for part in np.array_split(np.arange(n), PARTS)]
        self.evidence.latency[key] = {"latency_ms": lag, "fit": fit, "frames": n, "at_edge": edge}
        # recordings pool by their image motion: residual and total sums of squares add up,
        # so an episode that barely moves weighs little and one that moves much weighs more
        pool = self.pooled.setdefault(cam.name, [np.zeros(len(self.lags)), 0.0, 0, 0, []])
        pool[0] += residual
        pool[1] += total
        pool[2] += n
        pool[3] += 1
        pool[4] += parts
        self.reference[cam.name] = " + ".join(r.name for r in refs)
        self.rate[cam.name] = _rate(cam)
        return None

    def merge(self, part: "LatencyCheck") -> None:
        """Pool another LatencyCheck's recordings (one checked on a Ray worker) into this one."""
        for name, theirs in part.pooled.items():
            pool = self.pooled.setdefault(name, [np.zeros(len(self.lags)), 0.0, 0, 0, []])
            for i, v in enumerate(theirs):
                pool[i] += v
        for name, offsets in part.header.items():
            self.header.setdefault(name, []).extend(offsets)
        self.reference.update(part.reference)
        self.rate.update(part.rate)
        for name, why in part.unfitted.items():
            self.unfitted.setdefault(name, []).extend(why)

    def finish(self) -> list[Finding]:
        """The findings; every camera seen ends judged or in `not_judged` with the reason."""
        out, p = [], self.p
        # a camera no recording could fit is not judged, never silently passed
        self.not_judged = {name: "; ".join(dict.fromkeys(why)) for name, why in self.unfitted.items()
                           if name not in self.pooled}
        for name, (residual, total, frames, episodes, parts) in self.pooled.items():
            lag, fit, edge = peak(self.lags, 1 - residual / total)
            lag, fit = float(lag), float(fit)
            spread = jackknife_ms(self.lags, parts, total)
            # a slow camera's frame difference spans a longer interval (67 ms at 15 Hz) and its
            # fit is biased in ways the jackknife does not see (the sweep read 0 ms as 28 ms at
            # 15 Hz, 70 ms as 44 ms at 10 Hz): it must pin its lag tighter, in proportion
            limit = MAX_SPREAD_MS * min(1.0, self.rate.get(name, 30.0) / 30.0)
            offset = np.median(self.header[name]) if self.header.get(name) else None
            m = {"latency_ms": lag, "fit": fit, "frames": frames, "episodes": episodes, "at_edge": edge,
                 "header_minus_log_ms": None if offset is None else round(float(offset), 3),
                 "reference": self.reference[name], "jackknife_ms": round(spread, 2) if np.isfinite(spread) else None}
            self.evidence.latency[name] = m
            if frames < p["min_frames"]:
                m["reason"] = f"{frames} frames with motion (< {p['min_frames']}): latency not judged"
            elif fit < p["min_fit"]:
                m["reason"] = (f"image motion follows the arm at R^2 {fit:.2f} only (< {p['min_fit']}): "
                               "latency not judged")
            # images leading the reference by far more than the fit's spread say the reference is
            # late, even where the exact lag is not pinned; said before "not pinned", not instead of it
            elif not spread <= limit and not lag < -p["max_latency_ms"] - 2 * spread:
                m["reason"] = (f"the fit does not pin the latency: {lag:.0f} ms +- {spread:.1f} ms (jackknife "
                               f"over {len(parts)} recording parts; over {limit:.1f} ms at "
                               f"{self.rate.get(name, 30.0):.0f} Hz); latency not judged")
            elif lag < -p["max_latency_ms"]:
                # an image cannot show the scene before its stamp: the reference is stamped late
                # (a lagging sensor or driver), so a negative latency would be a wrong fix
                m["reason"] = (f"images lead {m['reference']} by {-lag:.0f} ms (R^2 {fit:.2f}): the "
                               "reference is stamped late, not the camera early; latency not judged, "
                               "nothing suggested")
            elif lag > p["max_latency_ms"]:
                clock = (f"; header stamps {offset:+.1f} ms vs log time (CLOCK_OFFSET)"
                         if offset is not None else "")
                size = f"at least {lag:.0f} ms (the search's edge)" if edge else f"{lag:.1f} ms"
                fix = "" if edge else (f"; if the rig is right, correct the stamps in the profile: "
                                       f"cameras.{name}.latency_ms: {round(lag):g}")
                out.append(self.cfg.finding(
                    CAMERA_LATENCY, f"camera {name}: images older than their stamps by {size} vs "
                    f"{m['reference']} (R^2 {fit:.2f} over {frames} frames, {episodes} recording(s)"
                    f"{clock}){fix}", stream=name, value=lag, threshold=p["max_latency_ms"]))
                m["suggest"] = None if edge else {f"cameras.{name}.latency_ms": round(lag)}
            if "reason" in m:
                self.not_judged[name] = m["reason"]
        return out


def fit_curve(y: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, float]:
    """(squared residual per lag and frame [lags, N], total sum of squares) of y [N] fitted
    by x [lags, N, K] plus an intercept (least squares); R^2 = 1 - residual sum / total."""
    total = float(((y - y.mean()) ** 2).sum())
    x = np.concatenate([x, np.ones(x.shape[:2] + (1,))], axis=2)
    return np.array([(y - xi @ np.linalg.lstsq(xi, y, rcond=None)[0]) ** 2 for xi in x]), total


def jackknife_ms(lags: np.ndarray, parts: list[np.ndarray], total: float) -> float:
    """Jackknife standard error (ms) of the best-fitting lag over parts' residual curves;
    inf with fewer than 2 parts."""
    if len(parts) < 2:
        return float("inf")
    whole = np.sum(parts, axis=0)
    out = np.array([peak(lags, 1 - (whole - part) / total)[0] for part in parts])
    return float(np.sqrt((len(out) - 1) / len(out) * ((out - out.mean()) ** 2).sum()))


def peak(lags: np.ndarray, fit: np.ndarray) -> tuple[float, float, bool]:
    """(lag at the best fit refined by a parabola through its neighbours, that fit, at the search edge)."""
    i = int(np.nanargmax(fit))
    lag = float(lags[i])
    if 0 < i < len(lags) - 1 and np.isfinite(fit[i - 1:i + 2]).all():
        den = fit[i - 1] - 2 * fit[i] + fit[i + 1]
        lag += 0.5 * (fit[i - 1] - fit[i + 1]) / den * (lags[1] - lags[0]) if den < 0 else 0.0
    return round(lag, 2), round(float(fit[i]), 3), i in (0, len(lags) - 1)


def motion_reference(streams: list[RawStream], cam_rate: float) -> list[RawStream]:
    """Every motion signal to measure a camera of `cam_rate` Hz against: the arm (joint
    states first, else the fastest state stream that is not an action or the gripper),
    sampled at least twice as fast as the camera (so the lag resolves below a frame), then
    every other measured vector stream at least as fast as the camera (gripper, a second
    arm); with no measured arm, the commanded velocity. Empty when there is none."""
    vectors = [s for s in streams if s.kind == "vector" and len(s) > 3 and np.ndim(s.values) == 2
               and np.asarray(s.values).shape[1] > 0 and not s.name.startswith("action")
               and _rate(s) >= cam_rate]
    arms = [s for s in vectors if "gripper" not in f"{s.name} {s.source}" and not _is_velocity(s)
            and _rate(s) >= 2 * cam_rate]
    if not arms:   # no measured arm: the commanded velocity (its lag includes the control delay)
        return [s for s in vectors if _is_velocity(s)][:1]
    arm = max(arms, key=lambda s: ("JointState" in s.msgtype, _rate(s)))
    # a command leads the motion by the control delay: beside a measured arm it would pull
    # the fit off the camera's lag, so it is used only when nothing measured moves
    return [arm] + [s for s in vectors if s is not arm and not _is_velocity(s)]


def _is_velocity(s: RawStream) -> bool:
    return "Twist" in s.msgtype or any(w in s.name.lower() for w in ("cmd_vel", "velocity", "twist"))


def _rate(s: RawStream) -> float:
    span = float(s.timestamps[-1] - s.timestamps[0]) if len(s) > 1 else 0.0
    return (len(s) - 1) * 1e9 / span if span > 0 else 0.0


def frame_motion(s: RawStream) -> np.ndarray:
    """Mean absolute pixel change between consecutive images (about 64x64 points each)."""
    frames = []
    for i in range(len(s)):
        try:
            a = np.asarray(s.values[i])
        except ValueError:      # a corrupt frame (DECODE_ERROR names it): no motion measured there
            frames.append(None)
            continue
        step = max(1, min(a.shape[:2]) // 64)
        frames.append(a[::step, ::step].astype(np.int16))
    return np.array([np.abs(b - a).mean() if a is not None and b is not None and a.shape == b.shape
                     else np.nan for a, b in zip(frames, frames[1:])], dtype=float)


def latency_terms(cam: RawStream, refs: list[RawStream], lags_ms: np.ndarray,
                  min_motion: float) -> tuple[np.ndarray, np.ndarray] | str:
    """(image motion [N], motion columns [lags, N, K]) of the frames whose interval stays
    inside the motion streams for every lag; a str says why there is nothing to fit."""
    a, b = cam.timestamps[:-1].astype(np.float64), cam.timestamps[1:].astype(np.float64)
    motion = frame_motion(cam)
    lo = max(float(r.timestamps[0]) for r in refs)
    hi = min(float(r.timestamps[-1]) for r in refs)
    inside = (a - lags_ms[-1] * 1e6 >= lo) & (b - lags_ms[0] * 1e6 <= hi) & np.isfinite(motion) & (b > a)
    if not inside.any():
        return f"no frame overlaps {refs[0].name} within +-{lags_ms[-1]:g} ms"
    motion, a, b = motion[inside], a[inside], b[inside]
    if np.percentile(motion, 90) < min_motion:
        return (f"too little image motion (90th percentile {np.percentile(motion, 90):.2f} < {min_motion} "
                "grey levels per frame)")
    shift = lags_ms[:, None] * 1e6
    # each joint (or coordinate) moves its own part of the image: one column per dimension,
    # the travel of a position, or speed x interval for a commanded velocity
    cols = [_travel(r, a, b, shift) for r in refs]
    return motion, np.concatenate(cols, axis=2)


def _travel(ref: RawStream, a: np.ndarray, b: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """[lags, N, dims] how far each of the stream's values moved between a - shift and
    b - shift (interpolated); for a velocity, its size at the interval's middle x the interval."""
    t = ref.timestamps.astype(np.float64)
    v = np.nan_to_num(np.asarray(ref.values, dtype=np.float64))
    v = v[:, np.ptp(v, axis=0) > 0] if np.ptp(v, axis=0).any() else v[:, :1]
    if _is_velocity(ref):
        mid = (a + b) / 2 - shift
        return np.stack([np.abs(np.interp(mid, t, c)) * (b - a) / 1e9 for c in v.T], axis=-1)
    return np.stack([np.abs(np.interp(b - shift, t, c) - np.interp(a - shift, t, c)) for c in v.T], axis=-1)
