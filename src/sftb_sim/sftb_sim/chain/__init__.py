"""Plant description files: lumped mass-spring-damper chains as YAML, their models and twin.

A description file (``sftb_sim/models/*.yaml``, read by :mod:`sftb_sim.chain.schema` into a
:class:`ChainDescription`, :mod:`sftb_sim.chain.description`) names the bodies of a
mechanism, its springs and dampers, the actuator, the load cell and optional
disturbance inputs. From it :class:`ChainModel` (:mod:`sftb_sim.chain.model`) builds the
state-space model (physical and scaled, with or without the load cell) and the analytic
derivatives ``dA/dp, dB/dp, dC/dp`` of every named parameter, and :class:`ChainTwin`
(:mod:`sftb_sim.chain.twin`) samples it exactly like :class:`sftb_sim.twin_core.DiscreteTwin`
samples the SFTB (zero-order hold, command delay, seeded noise), with the disturbance
signals (:mod:`sftb_sim.chain.signals`) generated exactly between samples.
"""

from sftb_sim.chain.description import (
    GROUND,
    ROLES,
    SENSOR_KINDS,
    Actuator,
    Body,
    ChainDescription,
    Disturbance,
    Link,
    LoadCell,
    Parameter,
    Sensor,
)
from sftb_sim.chain.errors import (
    DescriptionError,
)
from sftb_sim.chain.model import (
    ChainModel,
)
from sftb_sim.chain.schema import (
    MODEL_DIR,
    builtin_models,
    description_from_text,
    load_description,
    parse_description,
    read_document,
)
from sftb_sim.chain.signals import (
    DisturbanceSignal,
    PeriodicDisturbance,
    StepDisturbance,
    fill_signal_msg,
    signal_from_msg,
    signals_from_msgs,
)
from sftb_sim.chain.twin import (
    ChainTwin,
    channel_noise_seed,
)

__all__ = [
    "GROUND",
    "MODEL_DIR",
    "ROLES",
    "SENSOR_KINDS",
    "Actuator",
    "Body",
    "ChainDescription",
    "ChainModel",
    "ChainTwin",
    "DescriptionError",
    "Disturbance",
    "DisturbanceSignal",
    "Link",
    "LoadCell",
    "Parameter",
    "PeriodicDisturbance",
    "Sensor",
    "StepDisturbance",
    "builtin_models",
    "channel_noise_seed",
    "description_from_text",
    "fill_signal_msg",
    "load_description",
    "parse_description",
    "read_document",
    "signal_from_msg",
    "signals_from_msgs",
]
