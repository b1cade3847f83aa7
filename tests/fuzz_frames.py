"""Random and mutated MAVLink frames for robustness tests (no frame a flight stack must obey)."""

from __future__ import annotations

import random
import struct

from tiltswarm.mavlink import mav

SUPPORTED_COMMANDS = {400, 22, 21, 17, 176, 511, 512, 520, 420}


def _valid(rng: random.Random, target: int):
    """A well-formed message addressed to ``target`` that the vehicle must refuse or that does
    nothing to its flight (setpoints are ignored outside OFFBOARD; bad fields are refused)."""
    nasty = [float("nan"), float("inf"), -float("inf"), 1e38, -1e38, 0.0]

    def f():
        return rng.choice(nasty) if rng.random() < 0.5 else rng.uniform(-1e6, 1e6)

    k = rng.randrange(7)
    if k == 0:
        return mav.MAVLink_set_position_target_local_ned_message(
            rng.randrange(2**32),
            target,
            1,
            rng.randrange(256),
            rng.randrange(65536),
            *(f() for _ in range(11)),
        )
    if k == 1:
        return mav.MAVLink_set_attitude_target_message(
            rng.randrange(2**32),
            target,
            1,
            rng.randrange(256),
            [f() for _ in range(4)],
            f(),
            f(),
            f(),
            f(),
        )
    if k == 2:
        name = rng.choice([b"NOPE_PARAM", b"SMC_X_K", b"FS_GCS_TIMEOUT", b"\xff\xfe", b""])
        return mav.MAVLink_param_set_message(
            target, 1, name, rng.choice([-1e30, 1e30, float("nan")]), rng.randrange(256)
        )
    if k == 3:
        return mav.MAVLink_param_request_read_message(
            target, 1, b"X" * rng.randrange(17), rng.randrange(-32768, 32768)
        )
    if k == 4:
        cmd = rng.randrange(1000, 65535)
        while cmd in SUPPORTED_COMMANDS:
            cmd = rng.randrange(1000, 65535)
        return mav.MAVLink_command_long_message(
            target, 1, cmd, rng.randrange(256), *(f() for _ in range(7))
        )
    if k == 5:
        return mav.MAVLink_heartbeat_message(
            rng.randrange(256),
            rng.randrange(256),
            rng.randrange(256),
            rng.randrange(2**32),
            rng.randrange(256),
            rng.randrange(256),
        )
    # a command that would matter, but for another system
    other = rng.choice([t for t in range(1, 255) if t != target])
    return mav.MAVLink_command_long_message(
        other,
        1,
        rng.choice([400, 21, 176]),
        0,
        21196.0 if rng.random() < 0.5 else 0.0,
        0,
        0,
        0,
        0,
        0,
        0,
    )


def fuzz_frames(n: int, seed: int, target: int, src_sysid: int = 77) -> list[bytes]:
    """``n`` datagrams: valid-but-hostile frames, bit-flipped, truncated, garbage, unknown ids,
    MAVLink 1, and several frames glued into one datagram."""
    rng = random.Random(seed)
    enc = mav.MAVLink(None, src_sysid, 1)
    out: list[bytes] = []
    while len(out) < n:
        buf = bytearray(_valid(rng, target).pack(enc))
        enc.seq = (enc.seq + 1) % 256
        kind = rng.random()
        if kind < 0.25:
            pass  # as it is
        elif kind < 0.5:
            for _ in range(rng.randint(1, 4)):
                i = rng.randrange(len(buf))
                buf[i] ^= 1 << rng.randrange(8)
        elif kind < 0.62:
            buf = buf[: rng.randrange(1, len(buf))]
        elif kind < 0.75:
            buf = bytearray(rng.randbytes(rng.randint(1, 300)))
            if rng.random() < 0.5:
                buf[0] = 0xFD
        elif kind < 0.85:  # unknown message id, plausible header
            payload = rng.randbytes(rng.randint(0, 40))
            hdr = struct.pack(
                "<BBBBBBBHB",
                0xFD,
                len(payload),
                0,
                0,
                rng.randrange(256),
                src_sysid,
                1,
                rng.randrange(0x8000, 0xFFFF),
                0x7F,
            )
            buf = bytearray(hdr + payload + rng.randbytes(2))
        elif kind < 0.92:  # MAVLink 1 magic with junk
            buf = bytearray(b"\xfe" + rng.randbytes(rng.randint(5, 40)))
        else:  # several frames in one datagram, one of them broken
            other = bytearray(_valid(rng, target).pack(enc))
            other[rng.randrange(len(other))] ^= 0xFF
            buf = buf + other + bytearray(_valid(rng, target).pack(enc))
        out.append(bytes(buf))
    return out
