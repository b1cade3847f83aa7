"""Geometry of the multi-tilt tricopter (paper Section 3.1, Fig. 2).

Both the simulated world (``sitl``, with the true values) and the flight software (``onboard``,
with the values it believes) describe the airframe with :class:`TricopterGeometry`.

Body frame FRD. Rotor 3 is the tail rotor on the negative x axis; rotors 1 and 2 sit at +-120
degrees from it (rotor 1 front-right, rotor 2 front-left), all at arm length ``l0`` in the
plane of the centre of mass. Each rotor tilts about its arm: at tilt ``alpha_i`` its thrust
axis is ``cos(alpha_i) * (0, 0, -1) + sin(alpha_i) * t_i`` where ``t_i`` is the horizontal unit
vector of the columns of ``Psi_t`` (eq. 5). The thrust is ``k_t omega_i^2`` along the axis and
the drag torque ``spin_i k_d omega_i^2`` about it; ``spin_i = +1`` for every rotor reproduces
the paper's matrix M exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tiltswarm.rotation import Vec3

GRAVITY_M_S2 = 9.80665
SQRT3_2 = math.sqrt(3.0) / 2.0
THRUST_AXIS_UNTILTED: Vec3 = (0.0, 0.0, -1.0)


def cross(a: Vec3, b: Vec3) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@dataclass(frozen=True)
class TricopterGeometry:
    """Airframe constants.

    Attributes
    ----------
    arm_m: arm length ``l0`` [m].
    k_t: thrust constant [N / (rad/s)^2].
    k_d: drag-torque constant [N m / (rad/s)^2].
    spin: drag-torque sign of each rotor (+1 as in the paper, -1 for the opposite spin).
    """

    arm_m: float
    k_t: float
    k_d: float
    spin: tuple[float, float, float] = (1.0, 1.0, 1.0)

    @property
    def rotor_positions_m(self) -> tuple[Vec3, Vec3, Vec3]:
        """Rotor hub positions in the body frame [m] (rows of ``G_o``)."""
        l0 = self.arm_m
        return (
            (0.5 * l0, SQRT3_2 * l0, 0.0),
            (0.5 * l0, -SQRT3_2 * l0, 0.0),
            (-l0, 0.0, 0.0),
        )

    @property
    def tilt_directions(self) -> tuple[Vec3, Vec3, Vec3]:
        """Unit vectors ``t_i`` the thrust axis leans toward for positive tilt (eq. 5)."""
        return ((-SQRT3_2, 0.5, 0.0), (SQRT3_2, 0.5, 0.0), (0.0, -1.0, 0.0))
