"""Foxglove's well-known message schemas for the flight logs and the live view: frames, the
tricopter drawn as itself, positions on the globe, events.

The messages are the Foxglove SDK's (``foxglove.messages``), protobuf-encoded: the SDK is the
published, versioned definition of the schemas, its ``get_schema()`` gives the schema record
(name ``foxglove.SceneUpdate``, encoding ``protobuf``, a FileDescriptorSet) that Foxglove and
Lichtblick recognise, and the same bytes go to an MCAP file (:mod:`tiltswarm.flightlog`) and to
the SDK's WebSocket server. Protobuf keeps a 48-agent scene at ~20 kB a message (its JSON form
is several times larger) and encodes the same message to the same bytes, so lockstep logs stay
byte-identical.

Frames (every message says which): ``map`` is the viewer's root with z up (east, north, up);
``ned`` hangs from it (the static :func:`ned_in_map`) and every position of the swarm is given
in it, north-east-down as everywhere else in tiltswarm; a vehicle's body frame (FRD) hangs
from ``ned``. The ground station names its vehicles' frames ``agent<N>`` (their poses as
reported over MAVLink); a vehicle's own log names its frame ``vehicle<N>`` (the simulator's true
pose).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from foxglove import messages as fm
from foxglove.messages import FrameTransforms, LocationFix, Log, PosesInFrame, SceneUpdate

from tiltswarm.airframe import TricopterGeometry
from tiltswarm.geo import geodetic
from tiltswarm.rotation import quat_from_euler

MAP_FRAME = "map"
NED_FRAME = "ned"
#: Propeller radius drawn [m]: the 10-inch propeller of docs/airframe.md.
PROP_RADIUS_M = 0.127

#: Agent states and their colours (r, g, b, a): in the formation, held out of it (sigma 0),
#: lost (the supervisor's decision), taking off or landing; the rotors, slots and links.
COLORS = {
    "flying": (0.20, 0.55, 0.95, 1.0),
    "held": (0.95, 0.65, 0.10, 1.0),
    "lost": (0.90, 0.15, 0.15, 1.0),
    "transit": (0.65, 0.65, 0.70, 1.0),
    "rotor": (0.85, 0.85, 0.85, 0.55),
    "slot": (0.30, 0.85, 0.40, 0.45),
    "link_ok": (0.25, 0.80, 0.35, 0.9),
    "link_poor": (0.95, 0.65, 0.10, 0.9),
    "link_bad": (0.90, 0.15, 0.15, 0.9),
    "text": (1.0, 1.0, 1.0, 1.0),
}


#: The vehicle log's viewer channels (:mod:`tiltswarm.flightlog` topic specs), at the rate of
#: its ``/vehicle/state``: the true pose (``map`` -> ``ned`` -> ``vehicle<N>``), the airframe
#: with the rotors at their measured tilt, the position on the globe, and its events.
VEHICLE_VIEWER_TOPICS = {
    "/vehicle/tf": FrameTransforms,
    "/vehicle/scene": SceneUpdate,
    "/vehicle/fix": LocationFix,
    "/vehicle/log": Log,
}
__all__ = ["FrameTransforms", "LocationFix", "Log", "PosesInFrame", "SceneUpdate"]


_COLOR_CACHE: dict[str, fm.Color] = {}


def color(name_or_rgba: str | Sequence[float]) -> fm.Color:
    """A :data:`COLORS` entry (made once) or an ``(r, g, b, a)`` as a ``foxglove.Color``."""
    if isinstance(name_or_rgba, str):
        c = _COLOR_CACHE.get(name_or_rgba)
        if c is None:
            r, g, b, a = COLORS[name_or_rgba]
            c = _COLOR_CACHE[name_or_rgba] = fm.Color(r=r, g=g, b=b, a=a)
        return c
    r, g, b, a = name_or_rgba
    return fm.Color(r=r, g=g, b=b, a=a)


def stamp(time_ns: int) -> fm.Timestamp:
    return fm.Timestamp(time_ns // 1_000_000_000, time_ns % 1_000_000_000)


def quaternion_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> fm.Quaternion:
    """The body (FRD) to NED rotation of Z-Y-X Euler angles [rad]."""
    return quaternion_wxyz(quat_from_euler(roll_rad, pitch_rad, yaw_rad))


def quaternion_wxyz(q_wxyz: Sequence[float]) -> fm.Quaternion:
    w, x, y, z = q_wxyz
    return fm.Quaternion(w=w, x=x, y=y, z=z)


def pose(ned6: Sequence[float]) -> fm.Pose:
    """A pose in ``ned`` from a 6-DOF vector (north, east, down [m], roll, pitch, yaw [rad])."""
    n, e, d, roll, pitch, yaw = ned6
    return fm.Pose(
        position=fm.Vector3(x=n, y=e, z=d), orientation=quaternion_from_euler(roll, pitch, yaw)
    )


def ned_in_map(time_ns: int) -> fm.FrameTransform:
    """``map`` (x east, y north, z up) to ``ned``: half a turn about the axis (1, 1, 0)."""
    h = math.sqrt(0.5)
    return fm.FrameTransform(
        timestamp=stamp(time_ns),
        parent_frame_id=MAP_FRAME,
        child_frame_id=NED_FRAME,
        translation=fm.Vector3(x=0.0, y=0.0, z=0.0),
        rotation=fm.Quaternion(x=h, y=h, z=0.0, w=0.0),
    )


def body_transform(
    time_ns: int, frame: str, ned_m: Sequence[float], rotation: fm.Quaternion
) -> fm.FrameTransform:
    """``ned`` to a vehicle's body frame ``frame``: its position [m] and attitude."""
    return fm.FrameTransform(
        timestamp=stamp(time_ns),
        parent_frame_id=NED_FRAME,
        child_frame_id=frame,
        translation=fm.Vector3(x=ned_m[0], y=ned_m[1], z=ned_m[2]),
        rotation=rotation,
    )


def _rotor_orientation(t_dir: Sequence[float], tilt_rad: float) -> fm.Quaternion:
    """The disc's axis (its local z) along the rotor's thrust axis reversed (up in FRD is -z):
    z turned by ``tilt_rad`` about (t_y, -t_x, 0) becomes cos(a) z - sin(a) t."""
    s, c = math.sin(tilt_rad / 2), math.cos(tilt_rad / 2)
    return fm.Quaternion(w=c, x=s * t_dir[1], y=-s * t_dir[0], z=0.0)


def tricopter_entity(
    time_ns: int,
    frame: str,
    entity_id: str,
    geometry: TricopterGeometry,
    tilt_rad: Sequence[float] | None,
    state: str = "flying",
    label: str = "",
) -> fm.SceneEntity:
    """The tricopter drawn in its body frame ``frame`` (FRD): a centre body, three arms, and a
    propeller disc at each hub, normal to that rotor's thrust axis at tilt ``tilt_rad[i]``
    [rad] (None: untilted); the body coloured by ``state`` (a :data:`COLORS` key), ``label``
    floating above it. The entity is frame-locked: it moves with the frame's transforms."""
    tilts = tilt_rad if tilt_rad is not None else (0.0, 0.0, 0.0)
    hubs = geometry.rotor_positions_m
    origin = fm.Point3(x=0.0, y=0.0, z=0.0)
    arms = fm.LinePrimitive(
        type=fm.LinePrimitiveLineType.LineList,
        thickness=0.025,
        points=[p for h in hubs for p in (origin, fm.Point3(x=h[0], y=h[1], z=h[2]))],
        color=color(state),
    )
    discs = [
        fm.CylinderPrimitive(
            pose=fm.Pose(
                position=fm.Vector3(x=h[0], y=h[1], z=h[2] - 0.03),
                orientation=_rotor_orientation(t, a),
            ),
            size=fm.Vector3(x=2 * PROP_RADIUS_M, y=2 * PROP_RADIUS_M, z=0.012),
            color=color("rotor"),
        )
        for h, t, a in zip(hubs, geometry.tilt_directions, tilts, strict=True)
    ]
    body = fm.CubePrimitive(
        pose=fm.Pose(
            position=fm.Vector3(x=0.0, y=0.0, z=0.0),
            orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
        ),
        size=fm.Vector3(x=0.14, y=0.10, z=0.06),
        color=color(state),
    )
    texts = (
        [
            fm.TextPrimitive(
                pose=fm.Pose(
                    position=fm.Vector3(x=0.0, y=0.0, z=-0.25),
                    orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                ),
                billboard=True,
                font_size=14.0,
                scale_invariant=True,
                color=color("lost" if state == "lost" else "text"),
                text=label,
            )
        ]
        if label
        else []
    )
    return fm.SceneEntity(
        timestamp=stamp(time_ns),
        frame_id=frame,
        id=entity_id,
        frame_locked=True,
        lines=[arms],
        cylinders=discs,
        cubes=[body],
        texts=texts,
    )


def location_fix(
    time_ns: int, frame: str, home: Sequence[float], ned_m: Sequence[float], rgba=None
) -> fm.LocationFix:
    lat, lon, alt = geodetic(home, *ned_m[:3])
    return fm.LocationFix(
        timestamp=stamp(time_ns),
        frame_id=frame,
        latitude=lat,
        longitude=lon,
        altitude=alt,
        position_covariance_type=fm.LocationFixPositionCovarianceType.Unknown,
        color=None if rgba is None else color(rgba),
    )


def vehicle_scene(
    time_ns: int,
    sysid: int,
    position_ned_m: Sequence[float],
    q_wxyz: Sequence[float],
    geometry: TricopterGeometry,
    tilt_rad: Sequence[float],
    home: Sequence[float],
) -> list[tuple[str, object]]:
    """A vehicle log's viewer messages at ``time_ns`` (:data:`VEHICLE_VIEWER_TOPICS` but the
    log): its pose (``map`` -> ``ned`` -> ``vehicle<N>``), its airframe at ``tilt_rad`` [rad],
    its place on the globe from ``home``; ``(topic, message)`` pairs."""
    frame = f"vehicle{sysid}"
    body = body_transform(time_ns, frame, position_ned_m, quaternion_wxyz(q_wxyz))
    entity = tricopter_entity(time_ns, frame, frame, geometry, tilt_rad, label=str(sysid))
    return [
        ("/vehicle/tf", FrameTransforms(transforms=[ned_in_map(time_ns), body])),
        ("/vehicle/scene", SceneUpdate(entities=[entity])),
        ("/vehicle/fix", location_fix(time_ns, frame, home, position_ned_m)),
    ]


#: MAVLink STATUSTEXT severities (0 emergency .. 7 debug) as Foxglove log levels.
_SEVERITY_LEVEL = {
    0: fm.LogLevel.Fatal,
    1: fm.LogLevel.Fatal,
    2: fm.LogLevel.Fatal,
    3: fm.LogLevel.Error,
    4: fm.LogLevel.Warning,
    5: fm.LogLevel.Info,
    6: fm.LogLevel.Info,
    7: fm.LogLevel.Debug,
}


def log_entry(time_ns: int, name: str, text: str, severity: int = 6) -> fm.Log:
    """A ``foxglove.Log`` line from ``name`` at MAVLink ``severity``."""
    return fm.Log(
        timestamp=stamp(time_ns),
        level=_SEVERITY_LEVEL.get(severity, fm.LogLevel.Info),
        message=text,
        name=name,
    )
