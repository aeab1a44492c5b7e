"""Read whole episodes of a LeRobot v3.0 dataset: frames decoded once, sequentially.

The WAM stages (training, precompute) visit every frame of an episode in order, so
they decode each episode's video range front to back with PyAV (one seek per episode
and camera) instead of LeRobot's per-sample random access.
"""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from wp_data.errors import UserError

# Dataset keys tried for each WAM view when none is given (LIBERO sim / IPEC LeRobot names).
VIEW_KEYS = {
    "primary": ["observation.images.agentview", "observation.images.image", "observation.images.primary",
                "observation.images.front"],
    "wrist": ["observation.images.wrist", "observation.images.wrist_image", "observation.images.eye_in_hand"],
}


class EpisodeReader:
    def __init__(self, root: str | Path):
        import pyarrow.parquet as pq

        self.root = Path(root)
        try:
            self.info = json.loads((self.root / "meta" / "info.json").read_text())
        except (FileNotFoundError, json.JSONDecodeError) as e:
            raise UserError(f"{self.root}: not a readable LeRobot dataset (meta/info.json: {e})") from None
        if self.info.get("codebase_version") != "v3.0":
            raise UserError(f"{self.root}: dataset version {self.info.get('codebase_version')} is not v3.0; "
                            "convert it with lerobot's convert_dataset_v21_to_v30 first")
        self.fps = float(self.info["fps"])
        self.features = self.info["features"]
        rows: list[dict] = []
        for f in sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
            cols = [c for c in pq.read_schema(f).names if not c.startswith("stats/")]
            rows += pq.read_table(f, columns=cols).to_pylist()
        self._episodes = {int(r["episode_index"]): r for r in rows}
        self._data_cache: tuple | None = None

    @property
    def episodes(self) -> list[int]:
        return sorted(self._episodes)

    def meta(self, ep: int) -> dict:
        try:
            return self._episodes[ep]
        except KeyError:
            raise UserError(f"{self.root}: no episode {ep} (episodes {self.episodes[:5]}...)") from None

    def length(self, ep: int) -> int:
        return int(self.meta(ep)["length"])

    def task(self, ep: int) -> str:
        tasks = self.meta(ep).get("tasks") or [""]
        return str(tasks[0])

    def view_keys(self, mapping: dict[str, str] | None, views: list[str]) -> dict[str, str]:
        """WAM view -> dataset image key, from `mapping` or the usual names."""
        images = [k for k, v in self.features.items() if v.get("dtype") in ("video", "image")]
        out = {}
        for view in views:
            key = (mapping or {}).get(view) or next((k for k in VIEW_KEYS.get(view, []) if k in images), None)
            if key not in images:
                raise UserError(f"{self.root}: no image feature for WAM view {view!r} (have {images}); "
                                f"pass --view {view}=KEY")
            out[view] = key
        return out

    def _rows(self, ep: int):
        """(data table of the episode's file, its rows of this episode in frame order)."""
        import pyarrow.parquet as pq

        m = self.meta(ep)
        f = self.root / self.info["data_path"].format(chunk_index=m["data/chunk_index"],
                                                       file_index=m["data/file_index"])
        if self._data_cache is None or self._data_cache[0] != f:
            table = pq.read_table(f)
            self._data_cache = (f, table, table.column("episode_index").to_numpy(),
                                table.column("frame_index").to_numpy())
        _, table, episodes, frames = self._data_cache
        sel = np.flatnonzero(episodes == ep)
        return table, sel[np.argsort(frames[sel], kind="stable")]

    def vectors(self, ep: int, key: str) -> np.ndarray:
        """A float feature of one episode as float32 [T, D], in frame order."""
        table, rows = self._rows(ep)
        if key not in table.column_names:
            raise UserError(f"{self.root}: episode {ep} has no feature {key!r}")
        col = table.column(key).take(rows).combine_chunks()
        if hasattr(col, "flatten"):   # list<float> column: one fixed-size list per frame
            return col.flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(rows), -1)
        return col.to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(rows), -1)

    def frames(self, ep: int, key: str) -> np.ndarray:
        """All frames of one camera of one episode, uint8 [T, H, W, 3], decoded once in order."""
        if self.features[key]["dtype"] == "image":
            return self._image_frames(ep, key)
        m = self.meta(ep)
        f = self.root / self.info["video_path"].format(video_key=key, chunk_index=m[f"videos/{key}/chunk_index"],
                                                        file_index=m[f"videos/{key}/file_index"])
        return decode_range(f, float(m[f"videos/{key}/from_timestamp"]), self.length(ep), self.fps,
                            where=f"episode {ep} {key}")

    def _image_frames(self, ep: int, key: str) -> np.ndarray:
        from PIL import Image

        table, rows = self._rows(ep)
        cells = table.column(key).take(rows).to_pylist()
        return np.stack([np.asarray(Image.open(io.BytesIO(c["bytes"])).convert("RGB")) for c in cells])


def decode_range(path: Path, start_s: float, count: int, fps: float, where: str = "") -> np.ndarray:
    """`count` frames from `start_s` of a video file, decoded sequentially with PyAV."""
    import av

    half = 0.5 / fps
    frames: list[np.ndarray] = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            container.seek(int(max(start_s - half, 0) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.time is None or frame.time < start_s - half:
                    continue
                frames.append(frame.to_ndarray(format="rgb24"))
                if len(frames) == count:
                    break
    except (av.error.FFmpegError, OSError) as e:
        raise UserError(f"{path}: cannot decode ({where}): {e}") from None
    if len(frames) != count:
        raise UserError(f"{path}: {where}: decoded {len(frames)} frames from t={start_s:.3f}s, expected {count}")
    return np.stack(frames)
