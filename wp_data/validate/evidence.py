"""What the HTML report plots, collected while checks run, with fixed caps.

Validation streams episodes, so everything kept here is bounded: sampled arrays, a few
gripper traces, a few thumbnails. Checks add to it; `html.py` draws it.
"""
from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np

MAX_POINTS = 20_000      # per plotted series
MAX_TRACES = 4           # gripper traces
MAX_THUMBS = 12
MAX_ACTION_ROWS = 20_000
MAX_NOT_JUDGED = 20      # episodes named per check that could not judge them (the rest counted)


def _sample(a: np.ndarray, n: int = MAX_POINTS) -> np.ndarray:
    return a if len(a) <= n else a[np.linspace(0, len(a) - 1, n).astype(int)]


@dataclass
class Evidence:
    skew_ms: dict[str, np.ndarray] = field(default_factory=dict)            # "camA vs camB"
    gaps: dict[str, tuple[np.ndarray, np.ndarray, float]] = field(default_factory=dict)
    gripper: list[tuple[str, float, np.ndarray, np.ndarray, bool]] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    action_names: list[str] | None = None
    lengths: list[int] = field(default_factory=list)
    thumbs: list[tuple[str, bytes]] = field(default_factory=list)
    latency: dict[str, dict] = field(default_factory=dict)                 # CAMERA_LATENCY per camera
    not_judged: dict[str, dict[str, str]] = field(default_factory=dict)    # check -> {episode: why}
    not_judged_more: dict[str, int] = field(default_factory=dict)          # check -> episodes not named
    _action_rows: int = 0
    _action_seen: int = 0

    def add_skew(self, pair: str, skew_ms: np.ndarray) -> None:
        self.skew_ms[pair] = _sample(np.asarray(skew_ms, dtype=np.float32))

    def add_gaps(self, stream: str, t_s: np.ndarray, dt_ms: np.ndarray, limit_ms: float) -> None:
        idx = np.linspace(0, len(t_s) - 1, min(len(t_s), MAX_POINTS)).astype(int)
        self.gaps[stream] = (t_s[idx].astype(np.float32), dt_ms[idx].astype(np.float32), limit_ms)

    def add_gripper(self, episode: str, fps: float, command: np.ndarray, state: np.ndarray,
                    flagged: bool) -> None:
        """Keep flagged episodes first: a clean trace is replaced by a flagged one."""
        item = (episode, fps, command.astype(np.float32), state.astype(np.float32), flagged)
        if len(self.gripper) < MAX_TRACES:
            self.gripper.append(item)
        elif flagged:
            for i, old in enumerate(self.gripper):
                if not old[4]:
                    self.gripper[i] = item
                    break

    def add_not_judged(self, check: str, episode: str, why: str) -> None:
        """An episode check that could not judge this episode says why (never a silent pass)."""
        mine = self.not_judged.setdefault(check, {})
        if episode in mine or len(mine) < MAX_NOT_JUDGED:
            mine[episode] = why
        else:
            self.not_judged_more[check] = self.not_judged_more.get(check, 0) + 1

    def add_actions(self, action: np.ndarray) -> None:
        """Stride-sample rows so the kept set covers the whole dataset, not its head."""
        self._action_seen += len(action)
        budget = MAX_ACTION_ROWS - self._action_rows
        if budget <= 0:
            keep = max(1, len(action) * MAX_ACTION_ROWS // max(self._action_seen, 1))
            drop = np.random.default_rng(self._action_seen).integers(0, len(self.actions))
            self._action_rows -= len(self.actions[drop])
            self.actions.pop(drop)
        else:
            keep = min(len(action), budget)
        rows = _sample(action, keep)
        self.actions.append(rows.astype(np.float32))
        self._action_rows += len(rows)

    def add_thumb(self, caption: str, image: np.ndarray) -> None:
        if len(self.thumbs) >= MAX_THUMBS:
            return
        from PIL import Image
        img = Image.fromarray(np.ascontiguousarray(image))
        if max(img.size) < 96:          # tiny frames: enlarge so a person can see them
            img = img.resize((img.width * 3, img.height * 3), Image.NEAREST)
        buf = io.BytesIO()
        img.save(buf, format="PNG")
        self.thumbs.append((caption, buf.getvalue()))

    def merge(self, part: Evidence) -> None:
        """Add what one episode's checks collected elsewhere (`--engine ray`), as if they had
        run here: the same caps and replacement rules, in the same order."""
        self.skew_ms.update(part.skew_ms)
        self.latency.update(part.latency)
        self.gaps.update(part.gaps)
        for item in part.gripper:
            self.add_gripper(*item)
        for check, episodes in part.not_judged.items():
            for episode, why in episodes.items():
                self.add_not_judged(check, episode, why)
        for check, n in part.not_judged_more.items():
            self.not_judged_more[check] = self.not_judged_more.get(check, 0) + n
        self.thumbs += part.thumbs[:max(0, MAX_THUMBS - len(self.thumbs))]
