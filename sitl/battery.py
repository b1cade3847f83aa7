"""Simulated battery: charge drawn by the rotors' aerodynamic power and the avionics.

Consumes: rotor speeds [rad/s] each physics step. Publishes: voltage [V], current [A],
remaining charge [%] - what a smart battery or power module reports.

Rotor shaft power is ``k_d w^3`` per rotor (drag torque times speed); electrical power is that
over ``SIM_MOT_EFF`` plus ``SIM_AVIONICS_W``. Open-circuit voltage falls linearly from 4.2 V to
3.5 V per cell with charge; the internal resistance sags it under load. At hover the default
airframe draws about 220 W (14 A), a 3300 mAh pack lasts about 14 minutes.
"""

from __future__ import annotations

from tiltswarm.params import ParamTable

_V_FULL = 4.2
_V_EMPTY = 3.5


class Battery:
    def __init__(self, p: ParamTable) -> None:
        self._cap_as = p["SIM_BAT_CAP"] * 3.6  # mAh -> A s
        self._cells = int(p["SIM_BAT_CELLS"])
        self._r = p["SIM_BAT_R"]
        self._eff = p["SIM_MOT_EFF"]
        self._avionics = p["SIM_AVIONICS_W"]
        self._kd = p["SIM_KD"]
        self.charge_as = self._cap_as * p["SIM_BAT_START"] / 100.0
        self.current_a = 0.0
        self.voltage_v = self.open_circuit_v

    @property
    def remaining_pct(self) -> float:
        return max(0.0, 100.0 * self.charge_as / self._cap_as)

    @property
    def consumed_mah(self) -> float:
        return (self._cap_as - self.charge_as) / 3.6

    @property
    def open_circuit_v(self) -> float:
        soc = max(0.0, self.charge_as / self._cap_as)
        return self._cells * (_V_EMPTY + (_V_FULL - _V_EMPTY) * soc)

    def step(self, dt_s: float, rotor_speed_rad_s) -> None:
        w1, w2, w3 = rotor_speed_rad_s
        shaft = self._kd * (w1 * w1 * w1 + w2 * w2 * w2 + w3 * w3 * w3)
        power = shaft / self._eff + self._avionics
        v_oc = self.open_circuit_v
        # V = V_oc - I R and P = V I  ->  I = (V_oc - sqrt(V_oc^2 - 4 R P)) / (2 R)
        if self._r > 0.0:
            disc = max(0.0, v_oc * v_oc - 4.0 * self._r * power)
            i = (v_oc - disc**0.5) / (2.0 * self._r)
        else:
            i = power / v_oc
        self.current_a = i
        self.voltage_v = v_oc - i * self._r
        self.charge_as = max(0.0, self.charge_as - i * dt_s)
