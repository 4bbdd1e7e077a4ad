"""The channels of the recording and the live view, and the JSON schemas of vservo's own
channels (:mod:`sim.experiments.foxglove_view` maps messages onto them; docs/recordings.md
describes them field by field).

A channel that carries a message's fields as they are (``/hal/status``, ``/health``, the
scalars of ``/vision/features``) takes their JSON types from the message's wire declarations
(:func:`message_properties`: the ``FIELDS`` that :func:`hal.runtime.codec.register` derives),
not from a second list; what a channel adds (the named features, the errors, the stack's
levels) is written here, with each field's description.
"""

from __future__ import annotations

from hal.messages import GATE_STATES, HalStatus
from hal.runtime.health import NodeHealth
from vision.messages import FeatureSetMsg

#: the JSON type of each wire kind (hal.runtime.codec.KINDS)
_JSON_TYPES: dict[str, dict] = {
    "u64": {"type": "integer"}, "i64": {"type": "integer"}, "f64": {"type": "number"}, "bool": {"type": "boolean"},
    "str": {"type": "string"}, "json": {"type": "string"}, "bytes": {"type": "string"},
    "str[]": {"type": "array", "items": {"type": "string"}}, "f64[]": {"type": "array", "items": {"type": "number"}},
}


def message_properties(cls, names, descriptions: dict[str, dict] | None = None) -> dict[str, dict]:
    """JSON-schema properties of the fields ``names`` of the message class ``cls``, each of the
    JSON type of its wire kind (``cls.FIELDS``), with what ``descriptions`` adds to it (a
    description, an enum); a name ``cls`` does not declare raises KeyError."""
    kinds = {f.name: f.kind for f in cls.FIELDS}
    extra = descriptions or {}
    return {name: {**_JSON_TYPES[kinds[name]], **extra.get(name, {})} for name in names}

def _num(description: str = "") -> dict:
    return {"type": ["number", "null"], "description": description} if description else {"type": ["number", "null"]}


_STAMP = {"type": "number", "description": "publisher's wall clock [s since the epoch]"}
_FEATURE_OBJECT = {
    "type": "object",
    "properties": {n: _num() for n in ("x_g", "y_g", "alpha", "a_n", "s_x", "s_y")},
    "description": "x_g, y_g [-], alpha [rad], a_n [m], s_x, s_y [-]",
}
_PER_TASK = {"type": "object", "additionalProperties": {"type": "number"}, "description": "task name -> value"}

JSON_SCHEMAS: dict[str, dict] = {
    "/joints/normalised": {
        "title": "vservo.JointsNormalised",
        "type": "object",
        "description": "joint positions normalised between their limits: 0 at q_min, 1 at q_max; avoidance acts below lower_band and above upper_band",
        "properties": {
            "stamp": _STAMP,
            "rho": {"type": "number", "description": "avoidance band, fraction of each joint's range"},
            "lower_band": {"type": "number", "description": "rho"},
            "upper_band": {"type": "number", "description": "1 - rho"},
            "joints": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "name": {"type": "string"},
                        "position": {"type": "number", "description": "(q - q_min) / (q_max - q_min) [-]"},
                        "in_band": {"type": "boolean", "description": "inside an avoidance band"},
                    },
                    "required": ["name", "position", "in_band"],
                },
            },
            "in_band": {"type": "array", "items": {"type": "string"}, "description": "names of the joints inside a band"},
        },
        "required": ["stamp", "rho", "lower_band", "upper_band", "joints", "in_band"],
    },
    "/vision/features": {
        "title": "vservo.Features",
        "type": "object",
        "properties": {
            **message_properties(FeatureSetMsg, ("stamp", "image_seq", "valid", "lost_reason"), {"stamp": _STAMP}),
            "s": _FEATURE_OBJECT,
            "s_star": _FEATURE_OBJECT,
            "error": {**_FEATURE_OBJECT, "description": "e = s - s* (alpha wrapped); null when the target is lost"},
            "error_norm": _num("||s - s*||, null when the target is lost"),
            **message_properties(FeatureSetMsg, ("depths",), {"depths": {"description": "depth of each dot [m]"}}),
            "dots": {"type": "integer", "description": "number of dots detected"},
        },
        "required": ["stamp", "valid", "lost_reason", "s", "error", "error_norm"],
    },
    "/controller/stack": {
        "title": "vservo.Stack",
        "type": "object",
        "properties": {
            "stamp": _STAMP,
            "mode": {"type": "string", "description": "waiting, running, stopping, stopped or converged"},
            "reason": {"type": "string"},
            "levels": {
                "type": "array",
                "description": "the stacked tasks, level 1 = highest priority",
                "items": {
                    "type": "object",
                    "properties": {
                        "level": {"type": "integer"},
                        "task": {"type": "string"},
                        "error": {"type": "number", "description": "||e_i||"},
                        "c1": {"type": "number"},
                        "c2": {"type": "number"},
                    },
                    "required": ["level", "task", "error", "c1", "c2"],
                },
            },
            "stack": {"type": "string", "description": "the stack in one line, highest priority first"},
            "removed": {"type": "array", "items": {"type": "string"}, "description": "taken out by the stack controller, not yet back"},
            "pending": {"type": "array", "items": {"type": "string"}, "description": "not pushed yet"},
            "event_count": {"type": "integer"},
            "recent_events": {"type": "array", "items": {"type": "string"}, "description": "the last events, newest first: 't [s] kind task'"},
        },
        "required": ["stamp", "mode", "reason", "levels", "stack", "removed", "pending", "event_count", "recent_events"],
    },
    "/controller/errors": {
        "title": "vservo.Errors",
        "type": "object",
        "properties": {
            "stamp": _STAMP,
            "feature_error": _num("||s - s*|| as the controller computes it; null before the first valid feature set"),
            "command_norm": {"type": "number", "description": "||qdot sent|| [rad/s]"},
            "task": {**_PER_TASK, "description": "stacked task -> ||e_i||"},
        },
        "required": ["stamp", "feature_error", "command_norm", "task"],
    },
    "/controller/criteria": {
        "title": "vservo.Criteria",
        "type": "object",
        "description": "removal criteria of the stacked tasks (0 when not computed: zero avoidance gradient)",
        "properties": {
            "stamp": _STAMP,
            "c1": {**_PER_TASK, "description": "task -> C1 = -<J+ e, g>/||e|| (eq. 22)"},
            "c2": {**_PER_TASK, "description": "task -> C2 = ||(I - J+ J) g|| (eq. 23)"},
        },
        "required": ["stamp", "c1", "c2"],
    },
    "/controller/events": {
        "title": "vservo.StackEvent",
        "type": "object",
        "properties": {
            "index": {"type": "integer"},
            "time_s": {"type": "number", "description": "controller time since it was armed [s]"},
            "t": {"type": "number", "description": "time_s, as older controllers named it [s]"},
            "kind": {"type": "string", "enum": ["push", "remove", "reinsert", "hold", "resume"]},
            "task": {"type": "string", "description": "empty for hold / resume"},
            "reason": {"type": "string"},
            "level": {"type": "integer", "description": "index in the stack (-1 for hold / resume)"},
            "cost": {"type": "number", "description": "V(q)"},
            "predicted_cost": {"type": "number", "description": "V(q + dt qdot)"},
            "criteria": {"type": "object", "description": "task -> {c1, c2, score} at the decision"},
        },
        "required": ["index", "t", "kind", "task", "reason"],
    },
    "/hal/status": {
        "title": "vservo.HalStatus",
        "type": "object",
        "properties": message_properties(
            HalStatus, ("stamp", "gate", "lifecycle", "controller_id", "stop_reason", "rejected_commands", "arm_count"),
            {"stamp": _STAMP, "gate": {"enum": list(GATE_STATES)}},
        ),
        "required": ["stamp", "gate", "lifecycle"],
    },
    "/health": {
        "title": "vservo.NodeHealth",
        "type": "object",
        "properties": message_properties(
            NodeHealth, ("stamp", "program", "state", "rate_hz", "target_rate_hz", "late_cycles", "dropped", "last_error", "uptime_s"),
            {"stamp": _STAMP},
        ),
        "required": ["stamp", "program", "state"],
    },
}

#: topic -> Foxglove protobuf schema name, for the well-known messages
PROTOBUF_CHANNELS: dict[str, str] = {
    "/camera/image": "foxglove.CompressedImage",
    "/camera/calibration": "foxglove.CameraCalibration",
    "/camera/dots": "foxglove.ImageAnnotations",
    "/camera/desired_dots": "foxglove.ImageAnnotations",
    "/joints/state": "foxglove.JointStates",
    "/joints/command": "foxglove.JointStates",
    "/tf": "foxglove.FrameTransforms",
    "/log": "foxglove.Log",
}
#: every channel of the view: topic -> schema name
CHANNELS: dict[str, str] = {**PROTOBUF_CHANNELS, **{t: s["title"] for t, s in JSON_SCHEMAS.items()}}
