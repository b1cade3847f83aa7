"""The ground station's mission sequence, shared by its two roles, and its log topics.

A mission's ground station is a coordinator (:mod:`ground_station.runtime.coordinator`: the mission
clock, the supervisor, the topology and the mission's log) and one or more shards
(:mod:`ground_station.runtime.shard`: vehicle links and formation nodes for a subset of the agents),
in one process (``tiltswarm up``, ``tiltswarm gs``) or several (``tiltswarm up --gs-processes K``,
``tiltswarm gs --coordinator`` / ``--agents``, on one host or many). The mission sequence:

CONNECT   every vehicle's HEARTBEAT (else: "vehicle N unreachable", nothing takes off); the
          coordinator waits until every agent is claimed by exactly one shard
CONFIGURE HEARTBEAT at the mission's rate, LOCAL_POSITION_NED and ATTITUDE at the control rate
READY     a shard's vehicles are configured; it waits for the coordinator's take-off
ARM, TAKEOFF to the altitude of the first reference, all vehicles of all shards holding there
FORMATION the mission clock starts (t = 0): nodes stream u_i, vehicles go OFFBOARD, the
          supervisor watches; mission faults are injected at their times by the shard
          flying the agent
LAND      at ``duration_s``: every vehicle still flying lands; DONE when all are disarmed

Log topics of the coordinator's ``gs.mcap`` (timestamps: ground-station time):
``/gs/agent<i>`` (y_i, h_i, u_i, sigma_i, e_i, the slot r + h_i, the formation error: every
agent's, from its shard's reports), ``/gs/reference``, ``/gs/topology``, ``/gs/events``,
``/gs/links``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from tiltswarm.flightlog import _num, _obj, _vec
from tiltswarm.mavlink import mav

#: ACTUATOR_OUTPUT_STATUS (the rotors' tilt angles, for the 3D scene) is asked for this often
#: [s]: the scene's rate (ground_station.view.scene).
ACTUATOR_STREAM_S = 0.1
#: Command retry period [s of ground-station time].
RETRY_S = 0.5
#: GCS HEARTBEAT period to the vehicles [s].
GCS_HEARTBEAT_S = 0.1
#: Stream-rate requests are repeated (the acknowledgements counted afresh) this often [s] on a
#: wall clock (realtime, speed-up): 30 vehicles on a busy machine answered slower than RETRY_S
#: and a retry threw their answers away before they were complete. Under lockstep a vehicle
#: answers at the next step, and the retry stays RETRY_S (of granted time).
CONFIGURE_RETRY_S = 2.0
#: How long the vehicles may take to accept their stream rates [s of wall time].
CONFIGURE_TIMEOUT_S = 20.0
TAKEOFF_TIMEOUT_S = 40.0
LAND_TIMEOUT_S = 40.0
ALT_TOLERANCE_M = 0.15
#: Lockstep: how long (wall) a node waits for its neighbours' outputs of the same step.
NEIGHBOUR_WAIT_S = 5.0
MODE_TAKEOFF, MODE_HOLD, MODE_OFFBOARD, MODE_LAND = 1, 2, 3, 4
FAULT_UNITS = {
    "rotor": (mav.FAILURE_UNIT_SYSTEM_MOTOR, mav.FAILURE_TYPE_OFF),
    "tilt": (mav.FAILURE_UNIT_SYSTEM_SERVO, mav.FAILURE_TYPE_STUCK),
    "sensor": (mav.FAILURE_UNIT_SENSOR_GPS, mav.FAILURE_TYPE_STUCK),
    "link": (mav.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL, mav.FAILURE_TYPE_OFF),
}


class Stage(Enum):
    CONNECT = "connect"
    CONFIGURE = "configure"
    READY = "ready"  # a shard: its vehicles connected and configured, waiting to take off
    ARM = "arm"
    TAKEOFF = "takeoff"
    FORMATION = "formation"
    LAND = "land"
    DONE = "done"


class StartError(RuntimeError):
    """The mission cannot start (a vehicle unreachable, refusing to arm, ...)."""


def gs_topics(agents) -> dict[str, tuple[str, dict]]:
    """Kept in one piece: the log's topics and their schemas, one entry each (the DESIGN.md
    contract)."""
    v6 = {
        "y": _vec("m, rad", "measured output x y z roll pitch yaw", 6),
        "h": _vec("m, rad", "formation offset", 6),
        "slot": _vec("m, rad", "formation slot r + h", 6),
        "e": _vec("m, rad", "consensus + pinning error of eq. (35)", 6),
    }
    agent_schema = _obj(
        "one agent's formation node, each control period",
        {
            "t_mission_s": _num("s", "mission time"),
            **v6,
            "u": {
                "type": ["array", "null"],
                "items": {"type": "number"},
                "unit": "m, rad",
                "description": "6-DOF setpoint sent (null: none)",
            },
            "sigma": _num("1", "sigma_i in force"),
            "err_m": _num("m", "distance of the vehicle from its formation slot"),
            "flying": {"type": "boolean", "description": "in the formation (sigma_i > 0)"},
            "tilt_rad": {
                "type": ["array", "null"],
                "items": {"type": "number"},
                "unit": "rad",
                "description": "tilt angles 1..3 its vehicle last streamed "
                "(ACTUATOR_OUTPUT_STATUS; null: none yet) [rad]",
            },
        },
    )
    topics = {f"/gs/agent{a}": ("tiltswarm.gs.AgentStep", agent_schema) for a in agents}
    topics["/gs/reference"] = (
        "tiltswarm.gs.Reference",
        _obj(
            "leader reference r_0",
            {"t_mission_s": _num("s", "mission time"), "r": _vec("m, rad", "reference", 6)},
        ),
    )
    topics["/gs/topology"] = (
        "tiltswarm.gs.Topology",
        _obj(
            "supervisor decision",
            {
                "version": {"type": "integer", "description": "decision number"},
                "agents": {"type": "array", "description": "mission agents"},
                "edges": {"type": "array", "description": "[i, j, a_ij]"},
                "pinning": {"type": "object", "description": "g_i"},
                "sigma": {"type": "object", "description": "sigma_i"},
                "reason": {"type": "string", "description": "why"},
            },
        ),
    )
    topics["/gs/events"] = (
        "tiltswarm.gs.Event",
        _obj(
            "ground-station event",
            {
                "t_mission_s": _num("s", "mission time (negative: before the formation)"),
                "kind": {"type": "string", "description": "stage, lost, rejoined, fault, ..."},
                "agent": {"type": ["integer", "null"], "description": "agent, if one"},
                "text": {"type": "string", "description": "what happened"},
            },
        ),
    )
    topics["/gs/links"] = (
        "tiltswarm.gs.Links",
        _obj(
            "simulated link impairment per link and refused inputs per agent, cumulative "
            "(once a second and at the end)",
            {
                "links": {
                    "type": "object",
                    "description": "link name (mavlink/<agent>/up|down, zenoh/<j>-><i>) -> "
                    "offered, delivered, lost_random, lost_burst, lost_blackout, "
                    "lost_partition, delayed, reordered, loss_pct [%], mean_delay_ms [ms], "
                    "delay_max_s [s]",
                },
                "rejected": {
                    "type": "object",
                    "description": "agent -> inputs refused by reason (mavlink_bad_frames, "
                    "mavlink_bad_signature, telemetry_out_of_order, zenoh_undecodable, "
                    "zenoh_overtaken), cumulative",
                },
            },
        ),
    )
    return topics


@dataclass
class Sample:
    """One agent, one control period, for the summary."""

    t_s: float
    agent: int
    err_m: float
    flying: bool
