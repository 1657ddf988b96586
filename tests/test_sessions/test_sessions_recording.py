"""Recording to MCAP and reading back: same samples, schemas valid, Foxglove names."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter

import jsonschema
import pytest
from mcap.reader import make_reader
from support.sessions import hand_driven_session, scripted_session

from controller.metrics import summary_metrics
from controller.sample_buffer import SampleBuffer
from controller.scenario import build_scenario, load_scenario
from controller.simulation import Simulation
from controller.step import OperatorCommand
from sessions.catalogue import inspect_session
from sessions.reader import SessionError, SessionReader, load_session, sample_from_dict
from sessions.recording import (
    Recorder,
    RecordingError,
    SessionWriter,
    make_event,
    session_metadata,
)
from sessions.schemas import SAMPLE_TOPIC


def test_record_run_reads_back_the_same_samples(tmp_path):
    path = tmp_path / "run.mcap"
    scenario, samples = scripted_session(path)
    session = load_session(path)
    assert session.samples == [s.to_dict() for s in samples]
    assert [sample_from_dict(d).to_dict() for d in session.samples] == session.samples
    meta = session.metadata
    assert meta["scenario"] == scenario.name
    assert meta["scenario_raw"] == scenario.raw
    assert meta["seed"] == scenario.seed
    assert meta["strategy"] == "adaptive"
    assert meta["params"] == scenario.controller.updated(strategy="adaptive").to_dict()
    assert meta["step_s"] == scenario.step_s
    assert meta["software_version"]
    # The scenario's eye rotation is on the event channel, before the step it starts in.
    [event] = session.events
    assert event["kind"] == "eye-rotation" and event["data"]["scripted"] is True
    assert event["t_s"] == scenario.events[0].start_s
    kinds = [kind for kind, _ in session.order]
    first_after = session.samples[kinds[:kinds.index("event")].count("sample")]
    assert first_after["t_s"] + 1e-9 >= event["t_s"]
    # Session times follow the twin's time for a headless run.
    assert session.sample_times_s[1] - session.sample_times_s[0] == pytest.approx(
        scenario.step_s)
    assert session.duration_s == pytest.approx(len(samples) * scenario.step_s)


def test_recorder_with_events_reads_back_in_order(tmp_path):
    path = tmp_path / "live.mcap"
    samples, events = hand_driven_session(path)
    session = load_session(path)
    assert session.samples == [s.to_dict() for s in samples]
    assert session.events == events
    # Every event lies before the sample of its step and after the one before.
    sample_steps = [session.samples[i]["step"] for kind, i in session.order if kind == "sample"]
    position = 0
    for kind, index in session.order:
        if kind == "sample":
            position += 1
        else:
            assert sample_steps[position] == session.events[index]["step"]
    assert session.summary["samples"] == len(samples)
    assert session.summary["dropped"] == 0
    assert session.summary["peak_force_mN"] == max(s.tau_norm_mN for s in samples)
    assert session.summary["strategies"] == ["adaptive", "airs"]


def test_every_message_is_valid_against_its_channel_schema(tmp_path):
    path = tmp_path / "live.mcap"
    hand_driven_session(path, steps=50)
    seen = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            validator = jsonschema.Draft202012Validator(json.loads(schema.data))
            validator.validate(json.loads(message.data))
            seen[channel.topic] = schema.name
    assert seen == {"/rcm/sample": "rcm.Sample", "/rcm/event": "rcm.Event",
                    "/tf": "foxglove.FrameTransform", "/scene": "foxglove.SceneUpdate"}


def test_schemas_reject_what_they_should():
    """The validation above can fail: a sample or a transform missing a field does."""
    from sessions.schemas import CHANNELS

    schemas = {spec.schema_name: spec.schema for spec in CHANNELS}
    scenario = load_scenario("phantom-master-slave")
    sample = Simulation.from_scenario(scenario).step(OperatorCommand.zero())
    good = sample.to_dict()
    jsonschema.validate(good, schemas["rcm.Sample"])
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({k: v for k, v in good.items() if k != "q_mm"},
                            schemas["rcm.Sample"])
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"parent_frame_id": "base", "child_frame_id": "tool"},
                            schemas["foxglove.FrameTransform"])


def test_foxglove_schema_text_is_the_official_one():
    from sessions.foxglove_schemas import FRAME_TRANSFORM_SCHEMA_TEXT, SCENE_UPDATE_SCHEMA_TEXT

    frame = json.loads(FRAME_TRANSFORM_SCHEMA_TEXT)
    scene = json.loads(SCENE_UPDATE_SCHEMA_TEXT)
    assert frame["title"] == "foxglove.FrameTransform"
    assert set(frame["required"]) == {"timestamp", "parent_frame_id", "child_frame_id",
                                      "translation", "rotation"}
    assert scene["title"] == "foxglove.SceneUpdate"
    entity = scene["properties"]["entities"]["items"]
    assert entity["title"] == "foxglove.SceneEntity"
    assert "spheres" in entity["properties"] and "arrows" in entity["properties"]


def test_recorded_file_is_indexed_for_time_queries(tmp_path):
    path = tmp_path / "run.mcap"
    _, samples = scripted_session(path)
    with SessionReader(path) as reader:
        assert len(reader.summary.chunk_indexes) >= 1
        assert reader.sample_at(2.05).data == samples[20].to_dict()
        assert reader.sample_at(-5.0).data == samples[0].to_dict()
        assert reader.sample_at(float("inf")).data == samples[-1].to_dict()
        window = [r.data["step"] for r in reader.records(1.0, 2.0, topics=(SAMPLE_TOPIC,))]
        assert window == list(range(10, 20))
    session = load_session(path)
    assert session.sample_at(2.05) == samples[20].to_dict()
    assert session.index_at(-1.0) == 0


def test_drop_oldest_queue_counts_what_it_drops():
    """The recorder's sample queue is the loop's drop-oldest buffer."""
    queue = SampleBuffer("recorder", 3)
    for i in range(5):
        queue.sample(i)
    assert queue.dropped == 2
    assert queue.drain() == [2, 3, 4]
    assert queue.drain() == []
    queue.count_dropped()
    assert queue.dropped == 3


def test_recorder_refuses_bad_metadata_and_events(tmp_path):
    scenario = load_scenario("phantom-master-slave")
    sim = Simulation.from_scenario(scenario)
    metadata = session_metadata(scenario, sim.params, sim.seed)
    incomplete = {k: v for k, v in metadata.items() if k != "seed"}
    with pytest.raises(RecordingError, match="seed"):
        Recorder(tmp_path / "a.mcap", incomplete)
    assert not (tmp_path / "a.mcap").exists()
    with pytest.raises(RecordingError, match="cannot record"):
        Recorder(tmp_path / "missing-dir" / "a.mcap", metadata)
    with pytest.raises(ValueError, match="unknown event kind"):
        make_event("teleport", 0, 0.0, {})
    with pytest.raises(ValueError, match="JSON"):
        make_event("params", 0, 0.0, {"changes": {"beta_mN": object()}})
    recorder = Recorder(tmp_path / "b.mcap", metadata)
    with pytest.raises(ValueError, match="step"):
        recorder.event("estop", -1, 0.0)
    recorder.close()
    recorder.sample(sim.step(OperatorCommand.zero()))  # ignored after close
    assert load_session(tmp_path / "b.mcap").samples == []


def test_reader_errors_are_clear(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    with pytest.raises(SessionError, match="not an MCAP file"):
        load_session(text)
    with pytest.raises(SessionError, match="no such session file"):
        load_session(tmp_path / "absent.mcap")
    path = tmp_path / "run.mcap"
    scripted_session(path)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(SessionError, match="sessions recover"):
        load_session(cut)


def test_inspect_reads_the_metrics_the_recorder_wrote_equal_to_the_samples_own(tmp_path):
    """The summary record's metrics and event counts are what the samples give (bit
    for bit), so inspect need not read the samples."""
    scripted_session(tmp_path / "run.mcap")  # with a scripted eye rotation: peak after
    hand_driven_session(tmp_path / "live.mcap")
    for name in ("run.mcap", "live.mcap"):
        session = load_session(tmp_path / name)
        meta = session.metadata
        assert "metrics" in session.summary and "event_kinds" in session.summary
        inspected = inspect_session(tmp_path / name)
        assert inspected["metrics"] == summary_metrics(
            build_scenario(meta["scenario_raw"]), meta["strategy"], meta["seed"],
            session.sample_objects())
        assert inspected["events"] == dict(Counter(e["kind"] for e in session.events))
        assert inspected["samples"] == len(session.samples)
    assert "peak_force_after_mN" in inspect_session(tmp_path / "run.mcap")["metrics"]


def test_a_file_deleted_before_it_is_finished_is_an_error(tmp_path):
    scenario = load_scenario("phantom-master-slave")
    sim = Simulation.from_scenario(scenario)
    path = tmp_path / "gone.mcap"
    writer = SessionWriter(path, session_metadata(scenario, sim.params, sim.seed))
    writer.write_sample(sim.step(OperatorCommand.zero()).to_dict(), 1)
    path.unlink()
    with pytest.raises(RecordingError, match="deleted"):
        writer.finish()


def test_run_record_from_the_command_line(tmp_path):
    path = tmp_path / "cli.mcap"
    out = subprocess.run(
        [sys.executable, "-m", "server.cli", "run", "--scenario", "phantom-master-slave",
         "--strategy", "fixed", "--record", str(path), "--json"],
        capture_output=True, text=True, check=True)
    metrics = json.loads(out.stdout)
    session = load_session(path)
    assert len(session.samples) == metrics["steps"]
    assert session.metadata["strategy"] == "fixed"
    assert max(s["force_mN"]["norm"] for s in session.samples) == metrics["peak_force_mN"]
