"""The simulator's sensor catalogue: ``SENSORS`` maps a name to a sensor (the
:class:`~featnet_jax.sim.sensors.Sensor` protocol; frozen dataclasses, change one with
``dataclasses.replace`` or :func:`~featnet_jax.sim.sensors.remount`). Not used by the presets."""
from __future__ import annotations

from featnet_jax.sim.sensor_models.rosette import LIVOX_MID40
from featnet_jax.sim.sensor_models.spinning import HDL32E, HDL64E, OS0_128, OS1_64, OS1_128, VLP16
from featnet_jax.sim.sensor_models.terrestrial import SURVEY_SCANNER
from featnet_jax.sim.sensors import PushBroom, Sensor

SENSORS: dict[str, Sensor] = {
    "sick_lms151": PushBroom(),
    "vlp16": VLP16,
    "hdl32e": HDL32E,
    "hdl64e": HDL64E,
    "os1_64": OS1_64,
    "os1_128": OS1_128,
    "os0_128": OS0_128,
    "livox_mid40": LIVOX_MID40,
    "terrestrial": SURVEY_SCANNER,
}
