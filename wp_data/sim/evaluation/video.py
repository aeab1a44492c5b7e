"""Rollout videos: a trial's frames as an H.264 mp4 named for its task, axis, level, episode and outcome."""
from __future__ import annotations

from pathlib import Path

from wp_data.core.outputs import staged_file


def write_video(folder: Path, rec: dict) -> Path:
    """The record's frames as FOLDER/<task>_<axis>_L<level>_ep<episode>_<ok|fail>.mp4; returns its path."""
    import av
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{rec['task']}_{rec['axis']}_L{rec['level']}_ep{rec['episode']}_{'ok' if rec['success'] else 'fail'}.mp4"
    frames = rec["frames"]
    with staged_file(path) as tmp, av.open(str(tmp), "w") as container:
        stream = container.add_stream("libx264", rate=20)
        stream.height, stream.width = frames.shape[1], frames.shape[2]
        stream.pix_fmt = "yuv420p"
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path
