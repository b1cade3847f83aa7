import pytest

from sitl.params import noiseless_sensor_params
from sitl.vehicle import VehicleSim


@pytest.fixture
def hovering():
    """A noiseless vehicle in trimmed hover at 2 m altitude, as a factory of fresh sims."""

    def make(**kw) -> VehicleSim:
        sim = VehicleSim(sensors=noiseless_sensor_params(), **kw)
        sim.hover_at(0.0, 0.0, -2.0)
        return sim

    return make
