"""The JSON schemas of the recording's and live view's channels take the types of the fields
they carry from the messages' wire declarations (sim/experiments/foxglove_schemas.py)."""

import pytest

from hal.messages import GATE_STATES, HalStatus
from hal.runtime.health import NodeHealth
from sim.experiments.foxglove_schemas import JSON_SCHEMAS, message_properties
from vision.messages import FeatureSetMsg

JSON_TYPE = {"u64": "integer", "i64": "integer", "f64": "number", "bool": "boolean", "str": "string", "json": "string"}


#: per channel, the message whose fields it carries as they are, and which (the others, e.g.
#: /vision/features' s as named features, are the channel's own)
CARRIED = [
    ("/hal/status", HalStatus, ("stamp", "gate", "lifecycle", "controller_id", "stop_reason", "rejected_commands", "arm_count")),
    ("/health", NodeHealth, ("stamp", "program", "state", "rate_hz", "target_rate_hz", "late_cycles", "dropped", "last_error", "uptime_s")),
    ("/vision/features", FeatureSetMsg, ("stamp", "image_seq", "valid", "lost_reason", "depths")),
]


@pytest.mark.parametrize("topic, cls, carried", CARRIED)
def test_a_channels_message_fields_have_the_types_of_their_declarations(topic, cls, carried):
    properties = JSON_SCHEMAS[topic]["properties"]
    kinds = {f.name: f.kind for f in cls.FIELDS}
    for name in carried:
        if kinds[name] == "f64[]":
            assert properties[name]["type"] == "array" and properties[name]["items"] == {"type": "number"}
        else:
            assert properties[name]["type"] == JSON_TYPE[kinds[name]], (topic, name)
    if topic == "/hal/status":
        assert properties["gate"]["enum"] == list(GATE_STATES)


def test_a_field_the_message_does_not_declare_is_refused():
    with pytest.raises(KeyError):
        message_properties(HalStatus, ("stamp", "no_such_field"))
