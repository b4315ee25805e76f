"""Waymo loaders: TFRecord framing, the minimal protos, perception Frames and Motion Scenarios.

The segments and scenarios are simulated here and written in the real on-disk layout (TFRecord framing, Frame /
Scenario protobuf records with the published field numbers); the expected events, gaps and speeds come from the
simulated geometry, computed independently of the loader's corridor code.
"""

from __future__ import annotations

import gzip
import math
import re
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from editfollower.core.errors import DataError, NoEventsError
from editfollower.data import corridor, load_events, loader_options, tfrecord, waymo, waymo_motion, waymo_protos
from editfollower.data.common import Criteria

# ---------------------------------------------------------------------------------------------------------------
# TFRecord framing


def test_crc32c_known_value_and_pure_python_fallback(monkeypatch):
    assert tfrecord.crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value
    data = bytes(range(256)) * 7
    assert tfrecord.crc32c_python(data) == tfrecord.crc32c(data)
    monkeypatch.setitem(sys.modules, "google_crc32c", None)
    tfrecord._crc32c.cache_clear()
    try:
        with pytest.warns(RuntimeWarning, match="slow"):
            assert tfrecord.crc32c(data) == tfrecord.crc32c_python(data)
    finally:
        tfrecord._crc32c.cache_clear()


def test_tfrecord_round_trip_plain_and_gzip(tmp_path):
    records = [b"", b"a", bytes(range(256)) * 40, b"\x00" * 5]
    path = tmp_path / "x.tfrecord"
    assert tfrecord.write_records(path, records) == 4
    assert list(tfrecord.iter_records(path)) == records
    assert path.stat().st_size == sum(len(r) + 16 for r in records)
    zipped = tmp_path / "x.tfrecord.gz"
    zipped.write_bytes(gzip.compress(path.read_bytes()))
    assert list(tfrecord.iter_records(zipped)) == records


def _offset_of_record(records: list[bytes], index: int) -> int:
    return sum(len(r) + 16 for r in records[:index])


def test_tfrecord_crc_mismatch_names_file_and_record(tmp_path):
    records = [b"first record", b"second record", b"third record"]
    path = tmp_path / "bad.tfrecord"
    tfrecord.write_records(path, records)
    raw = bytearray(path.read_bytes())
    raw[_offset_of_record(records, 2) + 12 + 3] ^= 0x01  # one bit of record 2's data
    path.write_bytes(bytes(raw))
    reader = tfrecord.iter_records(path)
    assert next(reader) == records[0] and next(reader) == records[1]
    with pytest.raises(DataError, match=r"record 2 is corrupt: its data CRC") as error:
        next(reader)
    assert error.value.path == path and str(path) in str(error.value)
    assert list(tfrecord.iter_records(path, check_crc=False))[2] != records[2]

    raw = bytearray(path.read_bytes())
    raw[_offset_of_record(records, 1)] ^= 0x40  # record 1's length
    path.write_bytes(bytes(raw))
    with pytest.raises(DataError, match=r"record 1 has a corrupt length header"):
        list(tfrecord.iter_records(path))


@pytest.mark.parametrize("cut", [5, 12 + 4, 12 + 20 + 2])  # inside the header, the data, the data CRC
def test_tfrecord_truncation_names_file_and_record(tmp_path, cut):
    records = [b"x" * 30, b"y" * 20, b"z" * 20]
    path = tmp_path / "cut.tfrecord"
    tfrecord.write_records(path, records)
    path.write_bytes(path.read_bytes()[: _offset_of_record(records, 1) + cut])
    with pytest.raises(DataError, match=r"record 1 is truncated") as error:
        list(tfrecord.iter_records(path))
    assert str(path) in str(error.value)


def test_truncated_gzip_is_a_data_error(tmp_path):
    path = tmp_path / "cut.tfrecord.gz"
    plain = tmp_path / "plain.tfrecord"
    tfrecord.write_records(plain, [bytes(range(256)) * 20] * 3)
    path.write_bytes(gzip.compress(plain.read_bytes())[:-40])
    with pytest.raises(DataError, match=str(path.name)):
        list(tfrecord.iter_records(path))


# ---------------------------------------------------------------------------------------------------------------
# Protos


def test_proto_text_copy_matches_runtime_messages():
    declared = {}
    stack: list[str] = []
    for line in waymo_protos.PROTO_FILE.read_text().splitlines():
        line = line.split("//")[0].strip()
        if m := re.match(r"(message|enum) (\w+) \{", line):
            stack.append(m.group(2) if m.group(1) == "message" else "")
        elif line == "}":
            stack.pop()
        elif m := re.match(r"(optional|repeated) ([\w.]+) (\w+) = (\d+)", line):
            declared[(".".join(stack), m.group(3))] = (int(m.group(4)), m.group(2), m.group(1))
    runtime = {}
    for message, fields, _ in waymo_protos.MESSAGES:
        for name, number, kind, label, ref in fields:
            type_name = ref.split(".")[-1] if ref else kind.lower()
            runtime[(message, name)] = (number, type_name, label)
    assert declared == runtime
    # Field numbers published in waymo-open-dataset, spot-checked.
    assert runtime[("Label.Box", "length")][0] == 5 and runtime[("Label.Box", "width")][0] == 4
    assert runtime[("Frame", "laser_labels")][0] == 6 and runtime[("Scenario", "scenario_id")][0] == 5
    assert runtime[("ObjectState", "valid")][0] == 11


def test_missing_protobuf_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "google.protobuf", None)
    waymo_protos.messages.cache_clear()
    try:
        with pytest.raises(waymo_protos.MissingDependencyError, match=r"pip install 'editfollower\[waymo\]'"):
            waymo_protos.messages()
    finally:
        waymo_protos.messages.cache_clear()
    assert "max_lateral_offset" in loader_options("waymo")  # options do not need protobuf


# ---------------------------------------------------------------------------------------------------------------
# Simulated perception segment: a road curving left (radius R) in a rotated, shifted world frame.

R = 1000.0  # [m] curve radius of lane 0
THETA0 = 0.7  # [rad] road direction at s = 0 in the world frame
ORIGIN = np.array([1234.5, -567.8])  # [m]
N_FRAMES = 200
SDC_HALF = waymo.SDC_LENGTH / 2


def lane_point(s: np.ndarray, n: float, backwards: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) (T, 2) and heading (T,) at arclength s along the lane at lateral offset n (left positive)."""
    radius = R - n
    phi = np.asarray(s, dtype=np.float64) / radius
    local = np.stack([radius * np.sin(phi), R - radius * np.cos(phi)], axis=-1)
    c, s_ = math.cos(THETA0), math.sin(THETA0)
    world = ORIGIN + local @ np.array([[c, s_], [-s_, c]])
    return world, THETA0 + phi + (np.pi if backwards else 0.0)


def chord_gap(s_follower, s_leader, n, l_follower, l_leader, backwards=False):
    """Bumper gap of two vehicles on one lane: chord projected on the follower's tangent, minus half lengths."""
    radius = R - n
    ahead = (np.asarray(s_leader) - s_follower) * (-1 if backwards else 1)
    return radius * np.sin(ahead / radius) - l_follower / 2 - l_leader / 2


TIME = np.arange(N_FRAMES) * 0.1 + 0.003 * np.sin(np.arange(N_FRAMES))  # [s] frame times, a little jitter

# name: (lane offset n, backwards, length, s(t), v(t), a(t), visible frames)
VEHICLES = {
    "A": (0.0, False, 4.5, lambda t: 22 + 12 * t + 2 * np.sin(0.3 * t), lambda t: 12 + 0.6 * np.cos(0.3 * t),
          lambda t: -0.18 * np.sin(0.3 * t), np.arange(N_FRAMES) < 160),  # turns off at frame 160
    "B": (0.0, False, 4.8, lambda t: 45 + 12.3 * t, lambda t: 12.3 + 0 * t, lambda t: 0 * t,
          (np.arange(N_FRAMES) < 175) | (np.arange(N_FRAMES) >= 180)),  # occluded for frames 175..179
    "C": (0.0, False, 4.2, lambda t: s_sdc(t) - 18 - np.sin(0.25 * t), lambda t: v_sdc(t) - 0.25 * np.cos(0.25 * t),
          lambda t: 0.6 * np.cos(0.4 * t) + 0.0625 * np.sin(0.25 * t), np.ones(N_FRAMES, bool)),
    "E": (-3.6, False, 4.6, lambda t: 10 + 12.5 * t, lambda t: 12.5 + 0 * t, lambda t: 0 * t,
          np.ones(N_FRAMES, bool)),  # adjacent lane, same direction, nearer than A
    "F": (3.6, True, 4.4, lambda t: 185 - 12 * t, lambda t: 12 + 0 * t, lambda t: 0 * t, np.ones(N_FRAMES, bool)),
    "G": (3.6, True, 5.0, lambda t: 150 - 11 * t, lambda t: 11 + 0 * t, lambda t: 0 * t, np.ones(N_FRAMES, bool)),
}  # fmt: skip


def s_sdc(t):
    return 12 * t + 3.75 * (1 - np.cos(0.4 * t))


def v_sdc(t):
    return 12 + 1.5 * np.sin(0.4 * t)


def make_frame(k: int, messages) -> bytes:
    """Frame k: SDC pose (rear-axle origin) and laser labels in the vehicle frame, with metadata."""
    t = TIME[k]
    center, yaw = lane_point(s_sdc(t), 0.0)
    forward = np.array([math.cos(yaw), math.sin(yaw)])
    axle = np.append(center - waymo.SDC_CENTER_OFFSET * forward, 17.0)
    rot = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, axle
    frame = messages.Frame(timestamp_micros=1_557_000_000_000_000 + round(t * 1e6))
    frame.context.name = "segment-sim_0001"
    frame.pose.transform.extend(pose.ravel().tolist())

    def add(label_id, kind, pos, heading, length, v=0.0, a=0.0):
        label = frame.laser_labels.add(id=label_id, type=kind)
        local = rot.T @ (np.append(pos, 17.8) - axle)
        u = rot.T @ np.array([math.cos(heading), math.sin(heading), 0.0])  # heading in vehicle axes
        label.box.center_x, label.box.center_y, label.box.center_z = local.tolist()
        label.box.length, label.box.width, label.box.height = length, 2.0, 1.6
        label.box.heading = math.remainder(math.atan2(u[1], u[0]), 2 * math.pi)
        label.metadata.speed_x, label.metadata.speed_y = (v * u[:2]).tolist()  # over the ground, vehicle axes
        label.metadata.accel_x, label.metadata.accel_y = (a * u[:2]).tolist()

    for name, (n, backwards, length, s, v, a, visible) in VEHICLES.items():
        if visible[k]:
            pos, heading = lane_point(s(t), n, backwards)
            length = 9.0 if (name == "A" and k == 3) else length  # one bad box: the median length ignores it
            add(name, 1, pos, heading, length, float(v(t)), float(a(t)))
    pos, heading = lane_point(100.0, 0.0)  # a sign on the road, between SDC and A around t = 7 s
    add("sign", 3, pos, heading, 0.5)
    images = b"\x22\x06" + b"jpeg!!"  # an unknown field (Frame.images, number 4) that must be skipped
    return frame.SerializeToString() + images


@pytest.fixture(scope="module")
def segment(tmp_path_factory) -> Path:
    messages = waymo_protos.messages()
    path = tmp_path_factory.mktemp("waymo") / "segment-sim_0001_with_camera_labels.tfrecord"
    tfrecord.write_records(path, (make_frame(k, messages) for k in range(N_FRAMES)))
    return path


def pairs(events) -> dict[tuple[str, str, int], int]:
    return {(e.follower_id, e.leader_id, round(e.t0 / e.dt)): e.n_samples for e in events}


def test_perception_events_default_criteria(segment):
    events = load_events("waymo", segment, progress=False)
    assert pairs(events) == {("C", "sdc", 0): 200, ("sdc", "A", 0): 160, ("A", "B", 0): 160, ("F", "G", 0): 200}
    by_pair = {(e.follower_id, e.leader_id): e for e in events}
    t = TIME

    e = by_pair[("sdc", "A")]
    _, _, la, s, v, a, _ = VEHICLES["A"]
    assert e.event_id == "waymo/segment-sim_0001/sdc-A/0" and e.recording == "segment-sim_0001"
    np.testing.assert_allclose(e.gap, chord_gap(s_sdc(t[:160]), s(t[:160]), 0, waymo.SDC_LENGTH, la), atol=1e-6)
    np.testing.assert_allclose(e.v_leader, v(t[:160]), atol=1e-9)  # metadata is over the ground
    np.testing.assert_allclose(e.a_leader, a(t[:160]), atol=1e-9)
    np.testing.assert_allclose(e.v_follower, v_sdc(t[:160]), atol=2e-3)  # SDC: differences of its poses
    assert e.follower_length == waymo.SDC_LENGTH and e.leader_length == 4.5  # median despite one 9 m box

    e = by_pair[("C", "sdc")]
    _, _, lc, s, v, _, _ = VEHICLES["C"]
    np.testing.assert_allclose(e.gap, chord_gap(s(t), s_sdc(t), 0, lc, waymo.SDC_LENGTH), atol=1e-6)
    np.testing.assert_allclose(e.v_follower, v(t), atol=1e-9)
    np.testing.assert_allclose(e.v_leader, v_sdc(t), atol=2e-3)
    np.testing.assert_allclose(e.a_leader, 0.6 * np.cos(0.4 * t), atol=0.02)
    assert e.gap.min() > 10

    e = by_pair[("A", "B")]
    np.testing.assert_allclose(e.gap, chord_gap(VEHICLES["A"][3](t[:160]), 45 + 12.3 * t[:160], 0, 4.5, 4.8), atol=1e-6)

    e = by_pair[("F", "G")]  # oncoming traffic follows each other too, never anyone driving the other way
    np.testing.assert_allclose(e.gap, chord_gap(185 - 12 * t, 150 - 11 * t, 3.6, 4.4, 5.0, backwards=True), atol=1e-6)
    np.testing.assert_allclose(e.v_follower, 12, atol=1e-9)
    assert all(e.dt == 0.1 and e.source == "waymo" for e in events)


def test_perception_leader_change_and_validity_gap(segment):
    events = waymo.load_unit(segment, Criteria(min_duration=1.0))
    assert pairs(events) == {
        ("C", "sdc", 0): 200,
        ("sdc", "A", 0): 160,
        ("sdc", "B", 160): 15,  # A turned off: B leads, until it is occluded at frame 175
        ("sdc", "B", 180): 20,  # ...and again once it is seen
        ("A", "B", 0): 160,
        ("F", "G", 0): 200,
    }
    e = next(e for e in events if e.event_id == "waymo/segment-sim_0001/sdc-B/180")
    np.testing.assert_allclose(e.gap, chord_gap(s_sdc(TIME[180:]), 45 + 12.3 * TIME[180:], 0, 5.18, 4.8), atol=1e-6)
    assert e.t0 == pytest.approx(18.0)

    # Without the validity requirement the 0.5 s occlusion is interpolated over; a longer one is not.
    filled = pairs(waymo.load_unit(segment, Criteria(min_duration=1.0, require_valid=False)))
    assert filled[("sdc", "B", 160)] == 40 and ("sdc", "B", 180) not in filled
    short = pairs(waymo.load_unit(segment, Criteria(min_duration=1.0, require_valid=False), max_fill_gap=0.3))
    assert short[("sdc", "B", 160)] == 15


def edited_segment(path: Path, k: int, edit) -> Path:
    """The simulated segment written to ``path`` with frame ``k`` passed through ``edit(frame)``."""
    messages = waymo_protos.messages()
    frames = [make_frame(i, messages) for i in range(N_FRAMES)]
    frame = messages.Frame.FromString(frames[k])
    edit(frame)
    frames[k] = frame.SerializeToString()
    tfrecord.write_records(path, frames)
    return path


def test_perception_acceleration_spike_is_an_invalid_sample(tmp_path, segment):
    def spike(frame):  # the tracker's estimate of A's acceleration jumps to 25 m/s^2 for one frame
        label = next(x for x in frame.laser_labels if x.id == "A")
        label.metadata.accel_x, label.metadata.accel_y = 25.0, 0.0

    path = edited_segment(tmp_path / "segment-spike.tfrecord", 100, spike)
    events = waymo.load_unit(path, Criteria(min_duration=1.0))
    broken = {("sdc", "A", 0): 100, ("sdc", "A", 101): 59, ("A", "B", 0): 100, ("A", "B", 101): 59}
    expected = {k: n for k, n in pairs(waymo.load_unit(segment, Criteria(min_duration=1.0))).items() if "A" not in k}
    assert pairs(events) == {**expected, **broken}
    assert max(np.nanmax(np.abs(np.r_[e.a_follower, e.a_leader]), initial=0.0) for e in events) < 15.0
    # Without the validity requirement the sample is interpolated from its neighbours, not stored.
    filled = waymo.load_unit(path, Criteria(min_duration=1.0, require_valid=False))
    e = next(e for e in filled if (e.follower_id, e.leader_id) == ("sdc", "A"))
    assert e.n_samples == 160 and abs(e.a_leader[100]) < 1.0


def test_perception_sdc_acceleration_spike_is_an_invalid_sample(tmp_path, segment):
    def jump(frame):  # the SDC's pose 0.5 m off for one frame: its differentiated acceleration spikes there
        frame.pose.transform[3] += 0.5

    events = waymo.load_unit(edited_segment(tmp_path / "segment-jump.tfrecord", 100, jump), Criteria(min_duration=1.0))
    found = pairs(events)
    assert found[("C", "sdc", 0)] == 100 and found[("C", "sdc", 101)] == 99
    assert found[("sdc", "A", 0)] == 100 and found[("sdc", "A", 101)] == 59


def test_perception_absurd_acceleration_refuses_the_file(tmp_path):
    def absurd(frame):
        next(x for x in frame.laser_labels if x.id == "A").metadata.accel_x = 1e308

    path = edited_segment(tmp_path / "segment-absurd.tfrecord", 100, absurd)
    with pytest.raises(DataError, match=r"segment-absurd\.tfrecord: laser_labels\.metadata\.accel has acceleration 1e"):
        waymo.load_unit(path, Criteria(min_duration=1.0))


def test_perception_corridor_rules(segment):
    # A corridor wide enough for the adjacent lanes: the same-direction car E (nearer than A) becomes the
    # SDC's leader, while the oncoming F and G, laterally inside it, are still excluded by their heading.
    events = waymo.load_unit(segment, Criteria(min_duration=1.0), max_lateral_offset=5.0)
    found = pairs(events)
    assert found[("sdc", "E", 0)] == 200
    assert {(f, lead) for f, lead, _ in found if "F" in (f, lead) or "G" in (f, lead)} == {("F", "G")}
    assert not any("sign" in (f, lead) for f, lead, _ in found)
    # A heading tolerance of 180 degrees lets oncoming traffic in: the rule is what keeps it out.
    loose = pairs(waymo.load_unit(segment, Criteria(min_duration=1.0), max_lateral_offset=5.0, max_heading_diff=180))
    assert any(lead in ("F", "G") and f not in ("F", "G") for f, lead, _ in loose)


def test_perception_bad_inputs(tmp_path, segment):
    messages = waymo_protos.messages()
    frame = messages.Frame(timestamp_micros=1)  # no pose
    path = tmp_path / "nopose.tfrecord"
    tfrecord.write_records(path, [frame.SerializeToString()])
    with pytest.raises(DataError, match=r"record 0 has no 4x4 vehicle pose.*waymo-motion"):
        waymo.load_unit(path, Criteria())

    path = tmp_path / "offgrid.tfrecord"
    frames = [make_frame(k, messages) for k in range(4)]
    bad = messages.Frame.FromString(frames[2])
    bad.timestamp_micros += 50_000  # half a frame period
    frames[2] = bad.SerializeToString()
    tfrecord.write_records(path, frames)
    with pytest.raises(DataError, match=r"frames 1 and 2 are 0.150 s apart, not a multiple of 0.1 s"):
        waymo.load_unit(path, Criteria())

    path = tmp_path / "garbage.tfrecord"
    tfrecord.write_records(path, [b"\xff\xff\xff"])
    with pytest.raises(DataError, match=r"record 0 is not a valid Frame.*waymo-motion"):
        waymo.load_unit(path, Criteria())

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match="no Waymo TFRecord files"):
        waymo.discover(empty)
    assert waymo.discover(segment.parent) == [segment]


# ---------------------------------------------------------------------------------------------------------------
# Simulated Motion scenarios: a straight road in direction 2.0 rad.

HEADING = 2.0
U = np.array([math.cos(HEADING), math.sin(HEADING)])
LEFT = np.array([-math.sin(HEADING), math.cos(HEADING)])
START = np.array([-300.0, 800.0])
STEPS = np.arange(91) * 0.1  # [s]

# id: (object type, lane offset n, backwards, length, s(t), v(t), valid states)
TRACKS = {
    10: (1, 0.0, False, 4.75, lambda t: 10 * t, lambda t: 10 + 0 * t, np.ones(91, bool)),  # the SDC
    11: (1, 0.0, False, 4.5, lambda t: 25 + 10.5 * t - 0.05 * t**2, lambda t: 10.5 - 0.1 * t, np.ones(91, bool)),
    12: (1, 0.0, False, 4.25, lambda t: -20 + 9.8 * t + 0.5 * np.sin(0.5 * t),
         lambda t: 9.8 + 0.25 * np.cos(0.5 * t), (np.arange(91) < 85) | (np.arange(91) > 88)),
    13: (1, 1.5, True, 4.5, lambda t: 150 - 10 * t, lambda t: 10 + 0 * t, np.ones(91, bool)),  # oncoming
    14: (1, -3.7, False, 4.5, lambda t: 12 + 10 * t, lambda t: 10 + 0 * t, np.ones(91, bool)),  # adjacent lane
    15: (3, 0.0, False, 1.75, lambda t: 15 + 10 * t, lambda t: 10 + 0 * t, np.ones(91, bool)),  # a cyclist
    16: (1, 0.0, False, 4.5, lambda t: -45 + 10 * t, lambda t: 10 + 0 * t, np.arange(91) >= 30),  # appears late
}  # fmt: skip


def make_scenario(messages, scenario_id: str, tracks: dict) -> bytes:
    scenario = messages.Scenario(scenario_id=scenario_id, sdc_track_index=0, current_time_index=10)
    scenario.timestamps_seconds.extend(STEPS.tolist())
    for track_id, (kind, n, backwards, length, s, v, valid) in tracks.items():
        track = scenario.tracks.add(id=track_id, object_type=kind)
        heading = math.remainder(HEADING + (math.pi if backwards else 0.0), 2 * math.pi)
        direction = -U if backwards else U
        for i, t in enumerate(STEPS):
            if not valid[i]:  # the dataset's placeholder for an unobserved state
                track.states.add(center_x=-1, center_y=-1, length=-1, width=-1, height=-1, valid=False)
                continue
            pos = START + float(s(t)) * U + n * LEFT
            vel = float(v(t)) * direction
            track.states.add(
                center_x=pos[0], center_y=pos[1], center_z=3.0, length=length, width=1.875, height=1.5,
                heading=heading, velocity_x=vel[0], velocity_y=vel[1], valid=True,
            )  # fmt: skip
    return scenario.SerializeToString()


@pytest.fixture(scope="module")
def scenarios(tmp_path_factory) -> Path:
    messages = waymo_protos.messages()
    second = {1: TRACKS[10], 2: TRACKS[11], 3: TRACKS[15]}
    path = tmp_path_factory.mktemp("womd") / "training.tfrecord-00000-of-01000"
    tfrecord.write_records(path, [make_scenario(messages, "scn-a", TRACKS), make_scenario(messages, "scn-b", second)])
    return path


def test_motion_default_duration_raises_with_hint(scenarios):
    with pytest.raises(NoEventsError, match=r"Motion scenarios last 9.1 s.*--min-duration 8") as error:
        load_events("waymo-motion", scenarios.parent, progress=False)
    assert str(scenarios.parent) in str(error.value)


def test_motion_events_at_lowered_duration(scenarios):
    events = load_events("waymo-motion", scenarios, Criteria(min_duration=8.0), progress=False)
    assert {e.event_id: e.n_samples for e in events} == {
        "waymo-motion/scn-a/10-11/0": 91,
        "waymo-motion/scn-a/12-10/0": 85,  # 12 is unobserved from state 85 to 88
        "waymo-motion/scn-b/1-2/0": 91,
    }
    e = events[0]
    assert e.recording == "scn-a" and e.follower_id == "10" and e.leader_id == "11"
    np.testing.assert_allclose(e.gap, 25 + 0.5 * STEPS - 0.05 * STEPS**2 - 4.75 / 2 - 4.5 / 2, atol=1e-4)
    np.testing.assert_allclose(e.v_leader, 10.5 - 0.1 * STEPS, atol=1e-5)
    np.testing.assert_allclose(e.v_follower, 10, atol=1e-5)
    assert np.isnan(e.a_follower).all() and e.leader_length == 4.5
    e = events[1]
    t = STEPS[:85]
    np.testing.assert_allclose(e.gap, 20 + 0.2 * t - 0.5 * np.sin(0.5 * t) - 4.25 / 2 - 4.75 / 2, atol=1e-4)
    np.testing.assert_allclose(e.v_follower, 9.8 + 0.25 * np.cos(0.5 * t), atol=1e-5)

    # Shorter events: the late vehicle 16 follows 12 from its first valid state; nobody ever follows the
    # oncoming 13, the adjacent-lane 14 or the cyclist 15, and they follow no one.
    short = {e.event_id: e.n_samples for e in waymo_motion.load_unit(scenarios, Criteria(min_duration=5.0))}
    assert short == {
        "waymo-motion/scn-a/10-11/0": 91,
        "waymo-motion/scn-a/12-10/0": 85,
        "waymo-motion/scn-a/16-12/30": 55,
        "waymo-motion/scn-b/1-2/0": 91,
    }

    filled = {e.event_id: e.n_samples for e in waymo_motion.load_unit(scenarios, Criteria(8.0, require_valid=False))}
    assert filled["waymo-motion/scn-a/12-10/0"] == 91


def test_motion_bad_inputs(tmp_path, segment):
    messages = waymo_protos.messages()
    scenario = messages.Scenario.FromString(make_scenario(messages, "short", {1: TRACKS[10], 2: TRACKS[11]}))
    del scenario.tracks[1].states[-1]
    path = tmp_path / "bad.tfrecord"
    tfrecord.write_records(path, [scenario.SerializeToString()])
    with pytest.raises(DataError, match=r"record 0 \(scenario short\): track 2 has 90 states for 91 timestamps"):
        waymo_motion.load_unit(path, Criteria(min_duration=8))
    with pytest.raises(
        DataError, match=r"record 0 (has no timestamps_seconds|is not a valid Scenario).*source 'waymo'"
    ):
        waymo_motion.load_unit(segment, Criteria(min_duration=8))
    assert waymo_motion.no_events_hint(Criteria(min_duration=9.1), {}).startswith("a follower must keep")


def test_loaders_do_not_warn(segment, scenarios):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        waymo.load_unit(segment, Criteria())
        waymo_motion.load_unit(scenarios, Criteria(min_duration=8))


# ---------------------------------------------------------------------------------------------------------------
# The vectorised corridor search against a plain double loop


def test_find_leaders_matches_a_plain_loop():
    rng = np.random.default_rng(7)
    n_agents, n_frames = 25, 12
    valid = rng.random((n_agents, n_frames)) < 0.8
    x = 5000 + rng.uniform(-80, 80, (n_agents, n_frames))  # far from the origin, as world frames are
    y = -3000 + rng.uniform(-15, 15, (n_agents, n_frames))
    flip = np.pi * (rng.random((n_agents, 1)) < 0.3)  # some oncoming
    heading = wrap(flip + rng.normal(0, 0.25, (n_agents, n_frames)))
    length = rng.uniform(3, 6, n_agents)
    tracks = corridor.Tracks(
        ids=np.arange(n_agents).astype(str).astype(object),
        x=np.where(valid, x, np.nan),
        y=np.where(valid, y, np.nan),
        heading=np.where(valid, heading, np.nan),
        speed=np.ones((n_agents, n_frames)),
        accel=np.full((n_agents, n_frames), np.nan),
        length=length,
        valid=valid,
    )
    leader, gap = corridor.find_leaders(tracks, max_lateral_offset=2.0, max_heading_diff=25.0)
    for t in range(n_frames):
        for i in range(n_agents):
            best, best_lon = -1, math.inf
            for j in range(n_agents):
                if i == j or not (valid[i, t] and valid[j, t]):
                    continue
                c, s = math.cos(heading[i, t]), math.sin(heading[i, t])
                dx, dy = x[j, t] - x[i, t], y[j, t] - y[i, t]
                lon, lat = dx * c + dy * s, dy * c - dx * s
                dh = abs(wrap(heading[j, t] - heading[i, t]))
                if lon > 0 and abs(lat) <= 2.0 and dh <= math.radians(25.0) and lon < best_lon:
                    best, best_lon = j, lon
            assert leader[i, t] == best
            if best >= 0:
                assert gap[i, t] == pytest.approx(best_lon - length[i] / 2 - length[best] / 2, abs=1e-9)
    assert (leader >= 0).sum() > 20  # the scene has leaders to find


def wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi
