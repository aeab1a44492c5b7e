"""Raw-stream checks: camera sync, clocks, rates, drops, duplicates, frozen cameras.

These run on what came off the rig (`RawStream`s), before alignment hides the problem.
Times in findings are seconds from the recording's first stamp (any stream).
"""
from __future__ import annotations

import numpy as np

from wp_data.core.episode import AlignedEpisode, RawStream
from wp_data.lerobot.fingerprints import fps_drift, fps_lie
from wp_data.validate.evidence import Evidence
from wp_data.validate.findings import Config, Finding, capped, frame_runs, register, register_check, registered

CAMERA_SKEW = register("CAMERA_SKEW", "warning", "raw",
                       "Pairwise skew between cameras beyond tolerance", tolerance_ms=20.0)
CLOCK_OFFSET = register("CLOCK_OFFSET", "warning", "raw",
                        "Constant header-vs-log or camera-vs-state clock offset",
                        max_offset_ms=20.0)
FRAME_DROP = register("FRAME_DROP", "warning", "raw", "Gaps beyond 1.5 frame periods",
                      factor=1.5)
FRAME_DUPLICATE = register("FRAME_DUPLICATE", "warning", "raw",
                           "Repeated stamps or identical consecutive images", pixel_tol=0.5)
NON_MONOTONIC = register("TIMESTAMP_NON_MONOTONIC", "error", "raw",
                         "Timestamps going backwards")
FPS_MISMATCH = register("FPS_MISMATCH", "warning", "raw", "Measured vs declared rate",
                        fps=0.0, rel_tol=0.05)
TIMESTAMP_FPS = register("TIMESTAMP_FPS_MISMATCH", "error", "raw",
                         "Frame timestamps disagree with the declared fps by more than a frame")
FROZEN_CAMERA = register("FROZEN_CAMERA", "warning", "raw",
                         "Camera image unchanged for a long run", min_seconds=0.5, pixel_tol=0.5)
SAMPLE_AGE = register("SAMPLE_AGE", "warning", "episode",
                      "Aligned frames whose sample is older than the tolerance", tolerance_ms=0.0)


def check_streams(streams: list[RawStream], cfg: Config, evidence: Evidence | None = None,
                  episode: str | None = None) -> list[Finding]:
    """Every registered raw-stream check over one recording (or one episode of it): those
    per stream, stream by stream, then those over all streams."""
    evidence = evidence or Evidence()
    t0 = min((int(s.timestamps[0]) for s in streams if len(s)), default=0)
    checks = [c for c in registered("raw") if c.check is None or cfg.enabled(c.check)]
    found: list[Finding] = []
    for s in streams:
        if len(s) >= 2:
            found += [f for c in checks if c.each_stream and s.kind in c.kinds
                      for f in capped(c.run(s, cfg, t0, episode, evidence))]
    for c in checks:
        if not c.each_stream:
            seen = streams if c.kinds is None else [s for s in streams if s.kind in c.kinds and len(s)]
            found += c.run(seen, cfg, t0, episode, evidence)
    return found


# text/events are irregular by nature; depth gets the timing checks (its pixels are not uint8)
_TIMED = ("image", "vector", "depth")


def _rel_s(t_ns, t0: int) -> float:
    return round((int(t_ns) - t0) / 1e9, 6)


@register_check("raw", order=10, check=NON_MONOTONIC, each_stream=True, kinds=_TIMED)
def non_monotonic(s: RawStream, cfg: Config, t0: int, episode, evidence) -> list[Finding]:
    dt = np.diff(s.timestamps)
    return [cfg.finding(NON_MONOTONIC, f"{s.clock} time goes back {-dt[i - 1] / 1e6:.3f} ms at message {i}: "
                        f"{s.timestamps[i] / 1e9:.6f}s after {s.timestamps[i - 1] / 1e9:.6f}s"
                        + (f" (log time {s.log_times[i] / 1e9:.6f}s)" if s.clock != "log" else ""),
                        episode=episode, stream=s.name, frame_start=int(i), frame_end=int(i),
                        t_start_s=_rel_s(s.timestamps[i], t0), t_end_s=_rel_s(s.timestamps[i], t0),
                        value=float(dt[i - 1] / 1e6), threshold=0.0)
            for i in np.flatnonzero(dt < 0) + 1]


def _period_ns(s: RawStream) -> float | None:
    dt = np.diff(s.timestamps)
    dt = dt[dt > 0]
    return float(np.median(dt)) if len(dt) else None


@register_check("raw", order=20, check=FRAME_DROP, each_stream=True, kinds=_TIMED)
def frame_drop(s: RawStream, cfg: Config, t0: int, episode, evidence: Evidence) -> list[Finding]:
    p = cfg.params(FRAME_DROP)
    period = _period_ns(s)             # the stream's own rate: a camera may run above the grid fps
    if period is None:
        return []
    limit = p["factor"] * period
    dt = np.diff(s.timestamps)
    evidence.add_gaps(s.name, (s.timestamps[1:] - t0) / 1e9, dt / 1e6, limit / 1e6)
    out = []
    for i in np.flatnonzero(dt > limit):
        a, b = s.timestamps[i], s.timestamps[i + 1]
        missing = int(round(dt[i] / period)) - 1
        out.append(cfg.finding(
            FRAME_DROP, f"gap of {dt[i] / 1e6:.1f} ms (~{missing} frame(s) missing) after message {i}",
            episode=episode, stream=s.name, t_start_s=_rel_s(a, t0), t_end_s=_rel_s(b, t0),
            frame_start=int(i), frame_end=int(i + 1), value=float(dt[i] / 1e6),
            threshold=round(limit / 1e6, 3)))
    return out


_DIFFS: dict[int, tuple[RawStream, np.ndarray]] = {}


def _image_diffs(s: RawStream) -> np.ndarray:
    """Mean absolute difference between consecutive images, on a sparse pixel grid.

    Both the duplicate and the frozen check need it; the last stream's result is kept.
    """
    hit = _DIFFS.get(id(s))
    if hit and hit[0] is s:
        return hit[1]
    _DIFFS.clear()
    prev, out = None, np.zeros(max(len(s) - 1, 0))
    for i in range(len(s)):
        try:
            small = np.asarray(s.values[i])[::4, ::4].astype(np.int16)
        except ValueError:     # a corrupt frame: the episode's DECODE_ERROR names it; it differs from both sides
            small = None
        if i:
            same = small is not None and prev is not None and small.shape == prev.shape
            out[i - 1] = np.abs(small - prev).mean() if same else 255.0
        prev = small
    _DIFFS[id(s)] = (s, out)
    return out


@register_check("raw", order=30, check=FRAME_DUPLICATE, each_stream=True, kinds=_TIMED)
def frame_duplicate(s: RawStream, cfg: Config, t0: int, episode, evidence) -> list[Finding]:
    p = cfg.params(FRAME_DUPLICATE)
    dt = np.diff(s.timestamps)
    out = [cfg.finding(FRAME_DUPLICATE, f"message {i} repeats the stamp of message {i - 1}",
                       episode=episode, stream=s.name, frame_start=int(i - 1), frame_end=int(i),
                       t_start_s=_rel_s(s.timestamps[i], t0), t_end_s=_rel_s(s.timestamps[i], t0),
                       value=0.0, threshold=0.0)
           for i in np.flatnonzero(dt == 0) + 1]
    if s.kind == "image":
        # Short runs of identical images are duplicates; long ones are a frozen camera.
        frozen_min = _frozen_min_frames(s, cfg)
        for a, b in frame_runs(_image_diffs(s) <= p["pixel_tol"]):
            if b - a + 2 < frozen_min:
                out.append(cfg.finding(
                    FRAME_DUPLICATE, f"{b - a + 1} image(s) identical to the one before",
                    episode=episode, stream=s.name, frame_start=a, frame_end=b + 1,
                    t_start_s=_rel_s(s.timestamps[a], t0), t_end_s=_rel_s(s.timestamps[b + 1], t0),
                    value=float(b - a + 1), threshold=p["pixel_tol"]))
    return sorted(out, key=lambda f: f.frame_start)


def _frozen_min_frames(s: RawStream, cfg: Config) -> int:
    period = _period_ns(s) or 1e9
    return max(3, int(np.ceil(cfg.params(FROZEN_CAMERA)["min_seconds"] * 1e9 / period)))


@register_check("raw", order=40, check=FROZEN_CAMERA, each_stream=True, kinds=("image",))
def frozen_camera(s: RawStream, cfg: Config, t0: int, episode, evidence: Evidence) -> list[Finding]:
    p = cfg.params(FROZEN_CAMERA)
    min_frames = _frozen_min_frames(s, cfg)
    out = []
    for a, b in frame_runs(_image_diffs(s) <= p["pixel_tol"]):
        n = b - a + 2                                  # frames in the unchanged run
        if n >= min_frames:
            secs = (s.timestamps[b + 1] - s.timestamps[a]) / 1e9
            out.append(cfg.finding(
                FROZEN_CAMERA, f"{n} consecutive images unchanged for {secs:.2f} s",
                episode=episode, stream=s.name, frame_start=a, frame_end=b + 1,
                t_start_s=_rel_s(s.timestamps[a], t0), t_end_s=_rel_s(s.timestamps[b + 1], t0),
                value=round(float(secs), 6), threshold=p["min_seconds"]))
            evidence.add_thumb(f"{s.name} frozen from t={_rel_s(s.timestamps[a], t0)} s",
                               s.values[a])
    return out


@register_check("raw", order=50, check=FPS_MISMATCH, kinds=("image",))
def fps_mismatch(images: list[RawStream], cfg: Config, t0: int, episode, evidence) -> list[Finding]:
    """Each camera against its own nominal rate: the check's `fps` setting when declared,
    else the standard camera rate nearest its measured one (mixed-rate rigs are normal:
    a 15 Hz wrist camera beside 30 Hz ones is no defect).

    The profile's fps is the dataset grid, not a camera rate: a camera may run faster, but
    one slower than the grid makes aligned frames repeat unevenly (15 Hz on a 20 Hz grid), so
    that is flagged too; a grid a whole multiple of its rate (15 Hz on 30) holds each of its
    frames the same number of times, which is what a mixed-rate rig's slower camera does.
    """
    p = cfg.params(FPS_MISMATCH)
    rates = {s.name: 1e9 / per for s in images if len(s) > 2 and (per := _period_ns(s))}
    out = []
    for name, rate in rates.items():
        want, src = (p["fps"], "declared") if p["fps"] else (_nominal(rate), "its nominal")
        if want and abs(rate - want) > p["rel_tol"] * want:
            out.append(cfg.finding(
                FPS_MISMATCH, f"measured {rate:.2f} Hz vs {src} {want:.2f} Hz", episode=episode,
                stream=name, value=round(rate, 3), threshold=round(want, 3)))
        elif (cfg.fps and rate < cfg.fps * (1 - p["rel_tol"])
              and abs(cfg.fps / rate - round(cfg.fps / rate)) > p["rel_tol"] * cfg.fps / rate):
            out.append(cfg.finding(
                FPS_MISMATCH, f"measured {rate:.2f} Hz is below the dataset fps {cfg.fps:g}: "
                "aligned frames will repeat", episode=episode, stream=name,
                value=round(rate, 3), threshold=cfg.fps))
    return out


# rates cameras run at; a camera's nominal rate is the nearest one
NOMINAL_HZ = (1, 2, 5, 6, 7.5, 10, 12, 15, 20, 24, 25, 30, 40, 45, 50, 60, 90, 100, 120, 144, 200, 240)


def _nominal(rate: float) -> float:
    return float(min(NOMINAL_HZ, key=lambda r: abs(np.log(rate / r))))


@register_check("raw", order=60, check=CAMERA_SKEW, kinds=("image",))
def camera_skew(images: list[RawStream], cfg: Config, t0: int, episode,
                evidence: Evidence) -> list[Finding]:
    """Each frame of the slower camera vs the nearest frame of the other: a faster camera's
    in-between frames have no partner, so pairing them would read the slower period as skew."""
    tol = cfg.params(CAMERA_SKEW)["tolerance_ms"]
    out = []
    for i, first in enumerate(images):
        for second in images[i + 1:]:
            pa, pb = _period_ns(first), _period_ns(second)
            a, b = (second, first) if pa and pb and pa < pb * 0.9 else (first, second)
            tb = np.sort(b.timestamps)
            j = np.clip(np.searchsorted(tb, a.timestamps), 1, len(tb) - 1)
            near = np.where(np.abs(a.timestamps - tb[j - 1]) <= np.abs(tb[j] - a.timestamps),
                            tb[j - 1], tb[j]) if len(tb) > 1 else np.full(len(a), tb[0])
            skew = (a.timestamps - near) / 1e6
            inside = (a.timestamps >= tb[0]) & (a.timestamps <= tb[-1])
            skew = skew[inside]
            if not len(skew):
                continue
            evidence.add_skew(f"{a.name} - {b.name}", skew)
            mag = np.abs(skew)
            med, p95, mx = np.median(mag), np.percentile(mag, 95), mag.max()
            if p95 > tol:
                bad = np.flatnonzero(inside)[mag > tol]
                out.append(cfg.finding(
                    CAMERA_SKEW, f"skew vs {b.name}: median {med:.1f} ms, p95 {p95:.1f} ms, "
                    f"max {mx:.1f} ms", episode=episode, stream=a.name,
                    t_start_s=_rel_s(a.timestamps[bad[0]], t0),
                    t_end_s=_rel_s(a.timestamps[bad[-1]], t0), frame_start=int(bad[0]),
                    frame_end=int(bad[-1]), value=round(float(p95), 3), threshold=tol))
    return out


@register_check("raw", order=70, check=CLOCK_OFFSET)
def clock_offset(streams: list[RawStream], cfg: Config, t0: int, episode, evidence) -> list[Finding]:
    """Header-minus-log delay per header-clocked stream, and camera vs state delay."""
    lim = cfg.params(CLOCK_OFFSET)["max_offset_ms"]
    delay = {}
    for s in streams:
        if s.clock == "header" and len(s):
            d = (s.timestamps - s.log_times) / 1e6
            delay[s.name] = (float(np.median(d)), float(np.std(d)), s.kind)
    out, flagged = [], set()
    for name, (med, spread, _) in delay.items():
        if abs(med) > lim:
            flagged.add(name)
            side = "behind" if med < 0 else "ahead of"
            out.append(cfg.finding(
                CLOCK_OFFSET, f"header stamps {abs(med):.1f} ms {side} log time "
                f"(spread {spread:.1f} ms)", episode=episode, stream=name,
                value=round(med, 3), threshold=lim))
    states = [(n, m) for n, (m, _, k) in delay.items() if k == "vector" and n not in flagged]
    for name, (med, _, kind) in delay.items():
        if kind != "image" or name in flagged:
            continue
        for sname, smed in states:
            rel = med - smed
            if abs(rel) > lim:
                out.append(cfg.finding(
                    CLOCK_OFFSET, f"camera clock {rel:+.1f} ms relative to {sname} "
                    "(header-minus-log delays differ)", episode=episode, stream=name,
                    value=round(rel, 3), threshold=lim))
    return out


@register_check("episode", order=60, check=SAMPLE_AGE)
def sample_age(ep: AlignedEpisode, cfg: Config, episode: str, evidence=None) -> list[Finding]:
    """Frames whose aligned sample (from provenance) is older than the tolerance."""
    fixed = cfg.params(SAMPLE_AGE)["tolerance_ms"]      # 0: the profile's align tolerances
    out = []
    for stream, age in (ep.provenance.get("sample_age_ms") or {}).items():
        # the aligner's own allowance first: under hold it includes one interval of the stream
        tol = (fixed or (ep.provenance.get("tolerance_ms") or {}).get(stream)
               or cfg.sample_age_per_stream.get(stream) or cfg.sample_age_ms or 50.0)
        age = np.abs(np.asarray(age, dtype=float))
        for a, b in frame_runs(age > tol):
            out.append(cfg.finding(
                SAMPLE_AGE, f"{b - a + 1} frame(s) use a sample up to {age[a:b + 1].max():.1f} ms old",
                episode=episode, stream=stream, frame_start=a, frame_end=b,
                t_start_s=round(a / ep.fps, 6), t_end_s=round(b / ep.fps, 6),
                value=round(float(age[a:b + 1].max()), 3), threshold=tol))
    return capped(out)


def check_timestamps(timestamps_s: np.ndarray, fps: float, cfg: Config,
                     episode: str) -> list[Finding]:
    """The timing checks on a dataset's per-frame `timestamp` column (seconds)."""
    if len(timestamps_s) < 2:
        return []
    ns = np.round(np.asarray(timestamps_s, dtype=np.float64) * 1e9).astype(np.int64)
    s = RawStream(name="timestamp", kind="vector", timestamps=ns, values=None)
    t0 = int(ns[0])
    found: list[Finding] = []
    for check, fn in [(NON_MONOTONIC, non_monotonic), (FRAME_DROP, frame_drop)]:
        if cfg.enabled(check):
            found += capped(fn(s, cfg, t0, episode, _NO_EVIDENCE))
    if cfg.enabled(TIMESTAMP_FPS) and (lie := fps_lie(timestamps_s, fps)):
        k, drift = fps_drift(timestamps_s, fps)
        found.append(cfg.finding(TIMESTAMP_FPS, lie, episode=episode, stream="timestamp", frame_start=k,
                                 frame_end=k, t_start_s=round(float(timestamps_s[k]), 6),
                                 t_end_s=round(float(timestamps_s[k]), 6), value=round(drift, 6),
                                 threshold=round(1 / fps, 6)))
    period = _period_ns(s)
    p = cfg.params(FPS_MISMATCH)
    if cfg.enabled(FPS_MISMATCH) and period and abs(1e9 / period - fps) > p["rel_tol"] * fps:
        found.append(cfg.finding(FPS_MISMATCH, f"timestamps step at {1e9 / period:.2f} Hz vs "
                                 f"info.json fps {fps:g}", episode=episode, stream="timestamp",
                                 value=round(1e9 / period, 3), threshold=fps))
    return found


class _NoEvidence(Evidence):
    def add_gaps(self, *a, **k) -> None:     # a dataset's timeline is its frame grid: not plotted
        pass


_NO_EVIDENCE = _NoEvidence()
