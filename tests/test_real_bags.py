"""Recordings as other tools leave them (issue 16 items 1, 2, 3, 5), made with the real
writers (rosbags, mcap) and then changed the way rosbag2 and a dying recorder change them:
metadata.yaml with rosbag2's QoS text, split files without metadata.yaml or with one
missing, stamps going backwards, an MCAP file cut short."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from support.recording_factory import TOPICS, write_teleop_recording
from wp_data.cli import main
from wp_data.ingest.recording_report import inspect_recording
from wp_data.core.profile import Profile
from wp_data.sources import recording

PANDA = Path(__file__).resolve().parents[1] / "pipelines" / "teleop_ros2_panda.yaml"

# offered_qos_profiles as rosbag2 writes it into metadata.yaml (a YAML string; the form of
# rosbag2_tests/resources/reindex_test_bags/target_metadata/multiple_files/metadata.yaml).
# The storage written beside it carries other QoS text, so the two never compare equal.
ROSBAG2_QOS = ("- history: 1\n  depth: 1\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 9223372036\n"
               "    nsec: 854775807\n  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n  liveliness: 1\n"
               "  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n"
               "  avoid_ros_namespace_conventions: false")


def truth_counts(truth: dict) -> dict[str, int]:
    return {t: len(v["log_ns"]) for t, v in truth["topics"].items()}


def edit_metadata(bag: Path, edit) -> None:
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    edit(meta["rosbag2_bagfile_information"])
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))


def rosbag2_qos(info: dict) -> None:
    """The topic metadata as rosbag2's own test bags have it: its QoS string, no type hash."""
    for t in info["topics_with_message_count"]:
        t["topic_metadata"].update(offered_qos_profiles=ROSBAG2_QOS, type_description_hash="")


def profile(tmp: Path, **extra) -> Path:
    spec = yaml.safe_load(PANDA.read_text())
    spec["episodes"] = {"split": "per_file"}
    for c in spec["cameras"]:
        c["resize"] = [48, 64]
    spec.update(extra)
    (tmp / "profile.yaml").write_text(yaml.safe_dump(spec))
    return tmp / "profile.yaml"


def rewrite_mcap(src: Path, dst: Path, use_chunking: bool = True, after_message=None, before_finish=None) -> None:
    """Copy an MCAP message by message through the mcap library's own writer; the hooks see
    the output file after each message and the writer (with its channel ids) before finish."""
    from mcap.reader import make_reader
    from mcap.writer import Writer
    with open(src, "rb") as f, open(dst, "wb") as out:
        w = Writer(out, use_chunking=use_chunking)
        w.start(profile="ros2", library="test")
        ids = {}
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic not in ids:
                ids[channel.topic] = w.register_channel(channel.topic, channel.message_encoding,
                                                        w.register_schema(schema.name, schema.encoding, schema.data))
            w.add_message(ids[channel.topic], msg.log_time, msg.data, msg.publish_time)
            if after_message:
                after_message(out, msg)
        if before_finish:
            before_finish(w, ids)
        w.finish()


def findings(report: Path, check: str) -> list[dict]:
    return [f for f in json.loads(report.read_text())["findings"] if f["check"] == check]


# ---------------------------------------------------------------- item 1: count what the bag says

@pytest.mark.parametrize("fmt", ["rosbag2_sqlite3", "rosbag2_mcap"])
def test_rosbag2_qos_text_in_metadata_does_not_drop_messages(tmp_path, fmt):
    bag = tmp_path / "bag"
    truth = write_teleop_recording(bag, fmt, seconds=0.5)
    edit_metadata(bag, rosbag2_qos)
    from rosbags.highlevel import AnyReader
    with AnyReader([bag]) as r:    # the upstream behaviour this works around: every connection dropped
        assert sum(1 for _ in r.messages()) == 0
    report = inspect_recording(bag, progress=False)
    assert {t["topic"]: t["count"] for t in report["topics"]} == truth_counts(truth)
    assert report["findings"] == []
    ep = recording.read_episode(bag, "0", Profile.model_validate(yaml.safe_load(profile(tmp_path).read_text())))
    assert ep.length >= 8     # 0.5 s at 20 fps

    # metadata.yaml that counts wrong: a finding naming the topic and both counts, in both commands
    joints = TOPICS["joints"]
    n = truth_counts(truth)[joints]
    edit_metadata(bag, lambda info: next(t for t in info["topics_with_message_count"]
                                         if t["topic_metadata"]["name"] == joints).update(message_count=n + 5))
    report = inspect_recording(bag, progress=False)
    assert [(f["check"], f["topic"], f["message"]) for f in report["findings"]] == [
        ("RECORDING_COUNT_MISMATCH", joints, f"{n} message(s) read; metadata.yaml: {n + 5}")]
    assert main(["validate", str(bag), "--no-progress", "--json", str(tmp_path / "r.json")]) == 1
    found = findings(tmp_path / "r.json", "RECORDING_COUNT_MISMATCH")
    assert [(f["stream"], f["message"], f["severity"]) for f in found] == [
        (joints, f"{n} message(s) read; metadata.yaml: {n + 5}", "error")]


@pytest.mark.parametrize("mode", ["FILE", "MESSAGE"])
def test_a_compressed_bag_with_rosbag2_qos_text_is_read_whole(tmp_path, mode):
    """Compressed bags go through rosbags' directory reader: its connections are matched to
    the storage's on topic and type, so rosbag2's QoS text drops nothing there either."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_HUMBLE)
    String = ts.types["std_msgs/msg/String"]
    bag = tmp_path / "bag"
    w = Writer(bag, version=9, storage_plugin=StoragePlugin.SQLITE3)
    w.set_compression(getattr(CompressionMode, mode), CompressionFormat.ZSTD)
    with w:
        conn = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        for i in range(20):
            w.write(conn, 10**18 + i * 10**8, ts.serialize_cdr(String(data=f"hello {i}"), "std_msgs/msg/String"))
    edit_metadata(bag, rosbag2_qos)
    report = inspect_recording(bag, progress=False)
    assert [(t["topic"], t["count"]) for t in report["topics"]] == [("/chatter", 20)] and not report["findings"]
    assert report["topics"][0]["texts"][:2] == ["hello 0", "hello 1"]


def test_mcap_storage_statistics_are_cross_checked(tmp_path):
    bag = tmp_path / "bag"
    truth = write_teleop_recording(bag, "rosbag2_mcap", seconds=0.5)
    rec = recording.RosbagRecording(bag)
    with rec:
        declared = rec.declared_counts()
    # both indexes are read, and both agree with the messages the writer wrote
    assert declared == {"metadata.yaml": truth_counts(truth), "the MCAP summary statistics": truth_counts(truth)}
    with recording.McapRecording(next(bag.glob("*.mcap"))) as rec:
        assert rec.declared_counts() == {"the MCAP summary statistics": truth_counts(truth)}


def test_mcap_statistics_that_disagree_with_the_messages_are_a_finding(tmp_path):
    """The mcap writer, its statistics record raised by 3 for one channel before it is written
    (a writer that counted a message it lost): the messages are all read, the count is a finding."""
    src = tmp_path / "src.mcap"
    truth = write_teleop_recording(src, "mcap", seconds=0.5)
    lying = tmp_path / "lying.mcap"
    def lie(w, ids):
        w._Writer__statistics.channel_message_counts[ids[TOPICS["joints"]]] += 3
    rewrite_mcap(src, lying, before_finish=lie)
    n = truth_counts(truth)[TOPICS["joints"]]
    report = inspect_recording(lying, progress=False)
    assert report["messages"] == sum(truth_counts(truth).values())
    assert [(f["check"], f["topic"], f["message"]) for f in report["findings"]] == [
        ("RECORDING_COUNT_MISMATCH", TOPICS["joints"], f"{n} message(s) read; the MCAP summary statistics: {n + 3}")]
    assert main(["validate", str(lying), "--no-progress", "--json", str(tmp_path / "r.json")]) == 1
    assert [f["stream"] for f in findings(tmp_path / "r.json", "RECORDING_COUNT_MISMATCH")] == [TOPICS["joints"]]


# ---------------------------------------------------------------- item 2: split and index-less bags

def split_bag(src: Path, dst: Path, parts: int) -> list[Path]:
    """Re-record `src` as rosbag2 splits `dst/<dst.name>_<i>.mcap` (each by rosbags' writer),
    cut at equal log-time steps, with rosbag2's metadata.yaml listing them all."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_HUMBLE)
    dst.mkdir()
    with AnyReader([src]) as r:
        msgs = list(r.messages())
        first, span = msgs[0][1], msgs[-1][1] + 1 - msgs[0][1]
        edges = [first + span * i // parts for i in range(parts + 1)]   # ints: ns at 1.7e18 overflow a float
        files, topics = [], {}
        for i in range(parts):
            tmp = dst.parent / f"part{i}"
            with Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP) as w:
                conns = {}
                for c, t, raw in msgs:
                    if edges[i] <= t < edges[i + 1]:
                        if c.topic not in conns:
                            conns[c.topic] = w.add_connection(c.topic, c.msgtype, typestore=ts)
                        w.write(conns[c.topic], t, raw)
                        topics[c.topic, c.msgtype] = topics.get((c.topic, c.msgtype), 0) + 1
            files.append(dst / f"{dst.name}_{i}.mcap")
            shutil.move(next(tmp.glob("*.mcap")), files[-1])
            shutil.rmtree(tmp)
    info = {"version": 9, "storage_identifier": "mcap", "relative_file_paths": [f.name for f in files],
            "duration": {"nanoseconds": int(msgs[-1][1] - msgs[0][1])},
            "starting_time": {"nanoseconds_since_epoch": int(msgs[0][1])}, "message_count": len(msgs),
            "topics_with_message_count": [{"topic_metadata": {"name": t, "type": ty, "serialization_format": "cdr",
                                                              "offered_qos_profiles": ROSBAG2_QOS},
                                           "message_count": n} for (t, ty), n in topics.items()],
            "compression_format": "", "compression_mode": ""}
    (dst / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False))
    return files


def test_split_mcap_files_without_metadata_are_one_recording_in_time_order(tmp_path):
    truth = write_teleop_recording(tmp_path / "whole", "rosbag2_mcap", seconds=1.0)
    bag = tmp_path / "rec"
    split_bag(tmp_path / "whole", bag, 3)
    (bag / "metadata.yaml").unlink()            # what `ros2 bag reindex` is for
    report = inspect_recording(bag, progress=False)
    assert {t["topic"]: t["count"] for t in report["topics"]} == truth_counts(truth)
    assert report["findings"] == []
    # one recording, in log-time order: the streams match the writer's log times exactly
    for s in recording.read_streams(bag, None):
        want = truth["topics"][s.source.rsplit(":", 1)[-1]]["log_ns"]
        assert np.array_equal(s.log_times, want), s.name
    # a folder walk takes the bag folder as one source, validate reads it as one recording
    from wp_data.sources import expand_sources
    assert expand_sources([str(tmp_path)]) == [bag.resolve(), (tmp_path / "whole").resolve()]
    assert main(["validate", str(bag), "--no-progress", "--json", str(tmp_path / "r.json")]) in (0, 1)
    checks = {f["check"] for f in json.loads((tmp_path / "r.json").read_text())["findings"]}
    assert not checks & {"TIMESTAMP_NON_MONOTONIC", "RECORDING_COUNT_MISMATCH", "DECODE_ERROR"}, checks


def test_a_split_listed_but_missing_is_a_finding_and_the_rest_is_read(tmp_path):
    truth = write_teleop_recording(tmp_path / "whole", "rosbag2_mcap", seconds=1.0)
    bag = tmp_path / "rec"
    files = split_bag(tmp_path / "whole", bag, 3)
    report = inspect_recording(bag, progress=False)
    assert {t["topic"]: t["count"] for t in report["topics"]} == truth_counts(truth) and not report["findings"]
    with recording.McapRecording(files[1]) as middle:
        lost = {}
        for topic, *_ in middle.messages():
            lost[topic] = lost.get(topic, 0) + 1
    files[1].unlink()
    report = inspect_recording(bag, progress=False)
    read = {t["topic"]: t["count"] for t in report["topics"]}
    assert read == {t: n - lost.get(t, 0) for t, n in truth_counts(truth).items()}
    checks = [(f["check"], f["topic"]) for f in report["findings"]]
    assert checks[0] == ("RECORDING_FILE_MISSING", None) and files[1].name in report["findings"][0]["message"]
    assert sorted(checks[1:]) == sorted(("RECORDING_COUNT_MISMATCH", t) for t in lost)
    assert main(["validate", str(bag), "--no-progress", "--json", str(tmp_path / "r.json")]) == 1
    assert [f["message"] for f in findings(tmp_path / "r.json", "RECORDING_FILE_MISSING")] == [
        report["findings"][0]["message"]]


# ---------------------------------------------------------------- item 3: stamps going backwards

@pytest.mark.parametrize("policy", ["quarantine", "sort", "drop"])
def test_backwards_stamps_follow_the_profile_policy(tmp_path, policy, capfd):
    bag = tmp_path / "bag"
    truth = write_teleop_recording(bag, "rosbag2_sqlite3", seconds=1.0, defects={"non_monotonic": "joints"})
    joints = truth["topics"][TOPICS["joints"]]
    k = len(joints["header_ns"]) // 2           # the factory swapped the stamps of messages k and k+1
    prof = profile(tmp_path, timestamps={"non_monotonic": policy})
    # validate: a finding with both stamps, whatever the policy
    assert main(["validate", str(bag), "--profile", str(prof), "--no-progress", "--json", str(tmp_path / "r.json")]) == 1
    found = findings(tmp_path / "r.json", "TIMESTAMP_NON_MONOTONIC")
    a, b = joints["header_ns"][k + 1], joints["header_ns"][k]
    assert [f["stream"] for f in found] == [TOPICS["joints"]]
    assert f"{a / 1e9:.6f}s after {b / 1e9:.6f}s" in found[0]["message"]
    out = tmp_path / "ds"
    code = main(["ingest", str(bag), "--profile", str(prof), "--out", str(out)])
    err = capfd.readouterr().err
    if policy == "quarantine":
        assert code == 2 and "TIMESTAMP_NON_MONOTONIC" in err and not out.exists()
        return
    assert code == 0
    ep = json.loads((out / "ingest_report.json").read_text())["episodes"][0]
    done = "sorted 2 message(s) into stamp order" if policy == "sort" else "dropped 1 message(s) stamped before"
    assert len(ep["repairs"]) == 1 and done in ep["repairs"][0] and TOPICS["joints"] in ep["repairs"][0]
    assert f"stamp {a / 1e9:.6f}s after {b / 1e9:.6f}s" in ep["repairs"][0] and done in err
    # what the repaired stream holds
    p = Profile.model_validate(yaml.safe_load(prof.read_text()))
    with recording.open_recording(bag, p) as rec:
        roles = [r for r in recording._profile_roles(p, rec.topics(), str(bag)) if r[0].topic == TOPICS["joints"]]
        s = recording._read(rec, roles, order=policy)[roles[0][0].name]
    assert np.all(np.diff(s.timestamps) >= 0)
    assert len(s.timestamps) == len(joints["header_ns"]) - (policy == "drop")


# ---------------------------------------------------------------- item 5: a truncated MCAP

def whole_chunks(path: Path, cut: int) -> int | None:
    """From the intact file's chunk index: the last message time of the chunks wholly before `cut`."""
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    ends = [c.message_end_time for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    return max(ends) if ends else None


def test_a_truncated_mcap_is_read_to_its_last_whole_chunk(tmp_path):
    full = tmp_path / "full.mcap"
    truth = write_teleop_recording(full, "mcap", seconds=2.0, episodes=2)
    data = full.read_bytes()
    seen = []
    for frac in (0.3, 0.55, 0.8, 0.999):
        cut = tmp_path / f"cut_{frac}.mcap"
        cut.write_bytes(data[:int(len(data) * frac)])
        end = whole_chunks(full, int(len(data) * frac))
        report = inspect_recording(cut, progress=False)
        want = {t: int((v["log_ns"] <= end).sum()) for t, v in truth["topics"].items()}
        assert {t["topic"]: t["count"] for t in report["topics"] if t["count"]} == {t: n for t, n in want.items() if n}
        assert [f["check"] for f in report["findings"]] == ["RECORDING_TRUNCATED"]
        assert f"cut after t={end / 1e9:.6f}s" in report["findings"][0]["message"]
        seen.append(report["messages"])
    assert seen == sorted(seen) and seen[-1] == sum(truth_counts(truth).values())
    assert main(["inspect", str(tmp_path / "cut_0.55.mcap")]) == 0


def test_a_truncated_unchunked_mcap_is_read_to_its_last_whole_message(tmp_path):
    """The mcap writer without chunks writes each message as it comes: a cut keeps every
    message whose record ends before it (offsets taken from the writer as it wrote)."""
    src = tmp_path / "chunked.mcap"
    write_teleop_recording(src, "mcap", seconds=0.5)
    flat = tmp_path / "flat.mcap"
    ends = []
    rewrite_mcap(src, flat, use_chunking=False, after_message=lambda out, msg: ends.append((out.tell(), msg.log_time)))
    data = flat.read_bytes()
    for cut in (len(data) // 3, len(data) // 3 + 7, 2 * len(data) // 3):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        whole = [t for end, t in ends if end <= cut]
        report = inspect_recording(tmp_path / "cut.mcap", progress=False)
        assert report["messages"] == len(whole)
        assert f"cut after t={max(whole) / 1e9:.6f}s" in report["findings"][0]["message"]


def test_a_rosbag2_folder_left_by_a_dead_recorder_is_read_to_the_cut(tmp_path):
    """rosbag2 killed mid-recording: its last split is cut short and metadata.yaml was never
    written. The splits are read in time order, the last one up to its last whole chunk."""
    # frames large enough that rosbags' 1 MiB chunks close several times per split
    truth = write_teleop_recording(tmp_path / "whole", "rosbag2_mcap", seconds=1.0, size=(240, 320))
    bag = tmp_path / "rec"
    files = split_bag(tmp_path / "whole", bag, 2)
    (bag / "metadata.yaml").unlink()
    intact = files[1].read_bytes()
    cut = len(intact) * 6 // 10
    files[1].write_bytes(intact[:cut])
    end = whole_chunks_of(intact, cut, tmp_path)
    report = inspect_recording(bag, progress=False)
    want = {t: int((v["log_ns"] <= end).sum()) for t, v in truth["topics"].items()}
    assert {t["topic"]: t["count"] for t in report["topics"]} == want
    assert [f["check"] for f in report["findings"]] == ["RECORDING_TRUNCATED"]
    assert f"cut after t={end / 1e9:.6f}s" in report["findings"][0]["message"]
    assert main(["validate", str(bag), "--no-progress", "--json", str(tmp_path / "r.json")]) == 1
    assert len(findings(tmp_path / "r.json", "RECORDING_TRUNCATED")) == 1


def whole_chunks_of(data: bytes, cut: int, tmp: Path) -> int:
    (tmp / "intact.mcap").write_bytes(data)
    return whole_chunks(tmp / "intact.mcap", cut)


def test_ingest_salvages_the_whole_episodes_of_a_truncated_mcap_when_asked(tmp_path, capfd):
    full = tmp_path / "full.mcap"
    truth = write_teleop_recording(full, "mcap", seconds=1.0, episodes=3)
    data = full.read_bytes()
    (first_stop, second_stop) = truth["episodes"][0][1], truth["episodes"][1][1]
    # cut inside the second episode: the first is whole, the second is not
    frac = next(f for f in np.arange(0.3, 1.0, 0.02) if first_stop + 5e8 < (whole_chunks(full, int(len(data) * f)) or 0)
                < second_stop)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * frac)])
    spec = yaml.safe_load(PANDA.read_text())
    for c in spec["cameras"]:
        c["resize"] = [48, 64]
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(spec))
    assert main(["ingest", str(cut), "--profile", str(tmp_path / "p.yaml"), "--out", str(tmp_path / "no")]) == 2
    assert "not a complete MCAP file" in capfd.readouterr().err and not (tmp_path / "no").exists()
    spec["salvage"] = True
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(spec))
    assert main(["ingest", str(cut), "--profile", str(tmp_path / "p.yaml"), "--out", str(tmp_path / "ds")]) == 0
    report = json.loads((tmp_path / "ds" / "ingest_report.json").read_text())
    assert [e["source_episode"] for e in report["episodes"]] == ["0"]
    assert [q["source_episode"] for q in report["quarantined"]] == ["1"]
    assert "runs past the cut" in report["quarantined"][0]["reason"]
    # validate reports the cut as a finding, with or without a profile
    for args in ([], ["--profile", str(tmp_path / "p.yaml")]):
        assert main(["validate", str(cut), *args, "--no-progress", "--json", str(tmp_path / "r.json")]) == 1
        assert len(findings(tmp_path / "r.json", "RECORDING_TRUNCATED")) == 1
