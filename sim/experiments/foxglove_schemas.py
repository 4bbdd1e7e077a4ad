"""The channels of the recording and the live view, and the JSON schemas of vservo's own
channels (:mod:`sim.experiments.foxglove_view` maps messages onto them; docs/recordings.md
describes them field by field)."""

from __future__ import annotations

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
            "stamp": _STAMP,
            "image_seq": {"type": "integer"},
            "valid": {"type": "boolean"},
            "lost_reason": {"type": "string"},
            "s": _FEATURE_OBJECT,
            "s_star": _FEATURE_OBJECT,
            "error": {**_FEATURE_OBJECT, "description": "e = s - s* (alpha wrapped); null when the target is lost"},
            "error_norm": _num("||s - s*||, null when the target is lost"),
            "depths": {"type": "array", "items": {"type": "number"}, "description": "depth of each dot [m]"},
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
        "properties": {
            "stamp": _STAMP,
            "gate": {"type": "string", "enum": ["disarmed", "armed", "stopping"]},
            "lifecycle": {"type": "string"},
            "controller_id": {"type": "string"},
            "stop_reason": {"type": "string"},
            "rejected_commands": {"type": "integer"},
            "arm_count": {"type": "integer"},
        },
        "required": ["stamp", "gate", "lifecycle"],
    },
    "/health": {
        "title": "vservo.NodeHealth",
        "type": "object",
        "properties": {
            "stamp": _STAMP,
            "program": {"type": "string"},
            "state": {"type": "string"},
            "rate_hz": {"type": "number"},
            "target_rate_hz": {"type": "number"},
            "late_cycles": {"type": "integer"},
            "dropped": {"type": "integer"},
            "last_error": {"type": "string"},
            "uptime_s": {"type": "number"},
        },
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
