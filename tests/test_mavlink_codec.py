"""The link's own MAVLink 2 framing (tiltswarm.mavlink.pack, the unsigned fast decode and the
skipped types) against pymavlink's: the same bytes out, the same messages in, every type of the
dialect; bad frames still counted by pymavlink's reasons."""

from __future__ import annotations

import random

import pytest

from tiltswarm.mavlink import (
    LightMessage,
    MavLink,
    SkippedMessage,
    _decode_unsigned,
    is_clock_marker,
    mav,
    pack,
)

_INT_RANGES = {
    "uint8_t": (0, 255),
    "int8_t": (-128, 127),
    "uint16_t": (0, 65535),
    "int16_t": (-32768, 32767),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


def _value(rng: random.Random, ftype: str, n: int):
    """A random value of a field (``n`` > 0: an array of ``n``); often zero, so that trailing
    zeros get trimmed as MAVLink 2 does."""

    def one():
        if rng.random() < 0.3:
            return 0.0 if ftype in ("float", "double") else 0
        if ftype in ("float", "double"):
            return float(rng.choice([rng.uniform(-1e3, 1e3), 0.125, -2.5]))
        lo, hi = _INT_RANGES[ftype]
        return rng.randint(lo, hi)

    if ftype == "char":
        return bytes(rng.choice(b"abcxyz_") for _ in range(rng.randint(0, n or 1)))
    return [one() for _ in range(n)] if n else one()


def _random_message(cls, rng: random.Random):
    args = [
        _value(rng, t, n) for t, n in zip(cls.fieldtypes, _array_lengths_by_name(cls), strict=True)
    ]
    return cls(*args)


def _array_lengths_by_name(cls) -> list[int]:
    by_name = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    return [by_name[f] for f in cls.fieldnames]


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True
    return a == b


@pytest.fixture
def pair():
    a = MavLink("udpout:127.0.0.1:9", 3, 1)
    b = MavLink("udpout:127.0.0.1:9", 3, 1)
    yield a, b
    a.close()
    b.close()


def test_every_type_packs_and_decodes_as_pymavlink_does(pair):
    ours, theirs = pair
    rng = random.Random(25)
    classes = sorted(set(mav.mavlink_map.values()), key=lambda c: c.id)
    assert len(classes) > 200
    for cls in classes:
        for _ in range(3):
            msg = _random_message(cls, rng)
            ours.mav.seq = theirs.mav.seq = rng.randint(0, 255)
            want = msg.pack(theirs.mav)
            got = pack(msg, ours.mav)
            assert got == want, cls.msgname
            ref = theirs.mav.decode(bytearray(want))
            m = _decode_unsigned(want, 0, len(want), frozenset())
            assert type(m) is type(ref), cls.msgname
            for f in ref.get_fieldnames():
                assert _same(getattr(m, f), getattr(ref, f)), (cls.msgname, f)
            assert vars(m.get_header()) == vars(ref.get_header())
            assert set(vars(m)) == set(vars(ref))
            assert (m.get_msgbuf(), m.get_payload(), m.get_crc()) == (
                ref.get_msgbuf(),
                ref.get_payload(),
                ref.get_crc(),
            )


def test_every_type_decodes_light_as_pymavlink_does(pair):
    """A light record (MavLink.decode_light) has pymavlink's fields, sender and header."""
    ours, theirs = pair
    rng = random.Random(26)
    classes = sorted(set(mav.mavlink_map.values()), key=lambda c: c.id)
    every = frozenset(c.id for c in classes)
    ours.decode_light(c.msgname for c in classes)
    for cls in classes:
        for _ in range(3):
            msg = _random_message(cls, rng)
            theirs.mav.seq = rng.randint(0, 255)
            frame = msg.pack(theirs.mav)
            ref = theirs.mav.decode(bytearray(frame))
            m1 = _decode_unsigned(frame, 0, len(frame), frozenset(), every)
            (m2,) = ours._parse(frame)  # the receive's own path
            for m in (m1, m2):
                assert isinstance(m, LightMessage), cls.msgname
                for f in ref.get_fieldnames():
                    assert _same(getattr(m, f), getattr(ref, f)), (cls.msgname, f)
                got = (m.get_type(), m.get_msgId(), m.get_srcSystem(), m.get_srcComponent())
                assert got == (ref.get_type(), ref.get_msgId(), ref.get_srcSystem(), 1)
                assert m.get_seq() == ref.get_seq() == m._header.seq
                assert m._header.incompat_flags == 0
    assert ours.stats.bad_frames == 0


def test_light_records_come_only_for_the_types_asked_and_markers_stay_markers(pair):
    sender, receiver = pair
    receiver.decode_light(["LOCAL_POSITION_NED"])
    frames = b"".join(
        m.pack(sender.mav)
        for m in (
            mav.MAVLink_local_position_ned_message(20, 1.0, 2.0, 3.0, 0, 0, 0),
            mav.MAVLink_attitude_message(20, 0.5, 0, 0, 0, 0, 0),
            mav.MAVLink_named_value_int_message(20, b"lockstep", 4),
        )
    )
    p, att, marker = receiver._parse(frames)
    assert isinstance(p, LightMessage) and p.x == 1.0 and p.time_boot_ms == 20
    assert not isinstance(att, LightMessage) and att.roll == 0.5
    assert isinstance(marker, LightMessage) and is_clock_marker(marker) and marker.value == 4
    assert receiver.stats.rx_messages == 2  # the marker is the clock's, not counted
    bad = bytearray(mav.MAVLink_local_position_ned_message(20, 1.0, 2, 3, 0, 0, 0).pack(sender.mav))
    bad[-1] ^= 0xFF
    assert receiver._parse(bytes(bad)) == []
    assert receiver.stats.by_reason == {"bad CRC": 1}


def test_a_skipped_type_is_counted_and_heard_not_decoded(pair):
    sender, receiver = pair
    receiver.skip_unread(["LOCAL_POSITION_NED"])
    frames = b"".join(
        m.pack(sender.mav)
        for m in (
            mav.MAVLink_local_position_ned_message(20, 1.0, 2.0, 3.0, 0, 0, 0),
            mav.MAVLink_sys_status_message(*([0] * 13)),
        )
    )
    got = receiver._parse(frames)
    assert [m.get_type() for m in got] == ["LOCAL_POSITION_NED", "SYS_STATUS"]
    assert type(got[1]) is SkippedMessage and got[1].get_srcSystem() == 3
    assert got[0].x == 1.0
    assert receiver.stats.skipped == {"SYS_STATUS": 1}
    assert receiver.stats.bad_frames == 0


def test_bad_frames_of_skipped_and_decoded_types_are_still_named(pair):
    sender, receiver = pair
    receiver.skip_unread(["LOCAL_POSITION_NED"])
    for msg in (
        mav.MAVLink_local_position_ned_message(20, 1.0, 2.0, 3.0, 0, 0, 0),
        mav.MAVLink_sys_status_message(*([0] * 13)),
    ):
        bad = bytearray(msg.pack(sender.mav))
        bad[-1] ^= 0xFF  # the CRC
        assert receiver._parse(bytes(bad)) == []
    unknown = bytearray(mav.MAVLink_heartbeat_message(1, 2, 3, 4, 5, 3).pack(sender.mav))
    unknown[7:10] = (0xF0F0F0).to_bytes(3, "little")
    assert receiver._parse(bytes(unknown)) == []
    assert receiver.stats.bad_frames == 3
    assert receiver.stats.by_reason["bad CRC"] == 2
    assert receiver.stats.skipped == {}


def test_a_setpoint_sent_by_its_fields_is_the_messages_frames(pair):
    """VehicleLink.setpoint sends its two messages by their fields (MavLink.send_fields):
    the same frames as the message objects would give."""
    from ground_station.runtime.vehicle_link import VehicleLink
    from tiltswarm.rotation import quat_from_euler

    sent = []
    vl = VehicleLink("udpout:127.0.0.1:9", 4)
    vl.link._send_datagram = lambda buf, n, nbytes: sent.append(bytes(buf))
    ref = MavLink("udpout:127.0.0.1:9", 255, mav.MAV_COMP_ID_MISSIONPLANNER)
    try:
        vl.setpoint(1.5, -2.0, -3.25, 0.1, -0.05, 0.7, time_boot_ms=123456)
        mask = (
            mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
            | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE
            | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
        )
        amask = (
            mav.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
            | mav.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
            | mav.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
            | mav.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
        )
        a = mav.MAVLink_set_position_target_local_ned_message(
            123456, 4, 1, mav.MAV_FRAME_LOCAL_NED, mask, 1.5, -2.0, -3.25, 0, 0, 0, 0, 0, 0, 0.7, 0
        ).pack(ref.mav)
        ref.mav.seq += 1
        q = quat_from_euler(0.1, -0.05, 0.7)
        b = mav.MAVLink_set_attitude_target_message(123456, 4, 1, amask, q, 0, 0, 0, 0).pack(
            ref.mav
        )
        assert sent == [a + b]
    finally:
        vl.close()
        ref.close()


def test_a_marker_sent_by_its_fields_is_the_markers_frame(pair):
    from tiltswarm.lockstep import MARKER_NAME, marker

    ours, theirs = pair
    got, want = [], []
    ours._send_datagram = lambda buf, n, nbytes: got.append((bytes(buf), n, nbytes))
    theirs._send_datagram = lambda buf, n, nbytes: want.append((bytes(buf), n, nbytes))
    for step, ms in [(0, 20), (17, 360), (5, 0xFFFFFFFF), (-1, 0)]:
        theirs.send(marker(step, ms))
        ours.send_marker_fields((ms, step, MARKER_NAME))
    assert got == want
    with pytest.raises(ValueError, match="marker"):
        ours.send_marker_fields((0, 1, b"other"))
