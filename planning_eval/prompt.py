"""GPT-Driver prompt rendering, byte-exact (docs/data_format.md, "Rendering the prompt and the answer").

Renders the system, user and assistant messages of one frame record (the fields of
``cached_nuscenes_info.pkl``; docs/data_format.md, "The frame record").

1. User message: objects filtered (stays behind; beyond 20 m), annotation order, ``:.2f``.
2. Assistant message: rule-based notable objects against a constant-acceleration ego estimate,
   the 31 meta actions ("CHANE" typo kept), then the ``Trajectory:`` block (no trailing newline).

Deliberate choices where GPT-Driver's format leaves room:

1. Arithmetic is done in the record's own float dtype (float32 for real and synthetic files), with
   the original code's promotions (the ego estimate is summed in float64), so that ``:.2f`` and the
   notable-object comparisons see the very same numbers.
2. The constant-acceleration estimate uses the unrounded v and a (the printed quantities before
   formatting).
3. A non-STOP frame whose future leaves the 2 m corridor but ends at exactly x = 0 has no defined
   behaviour (the original code fails there): ``ValueError``.
"""
from __future__ import annotations

import numpy as np

SYSTEM_MESSAGE = (
    "\n"
    "**Autonomous Driving Planner**\n"
    "Role: You are the brain of an autonomous vehicle. Plan a safe 3-second driving trajectory. "
    "Avoid collisions with other objects.\n"
    "\n"
    "Context\n"
    "- Coordinates: X-axis is perpendicular, and Y-axis is parallel to the direction you're facing. "
    "You're at point (0,0).\n"
    "- Objective: Create a 3-second route using 6 waypoints, one every 0.5 seconds.\n"
    "\n"
    "Inputs\n"
    "1. Perception & Prediction: Info about surrounding objects and their predicted movements.\n"
    "2. Historical Trajectory: Your past 2-second route, given by 4 waypoints.\n"
    "3. Ego-States: Your current state including velocity, heading angular velocity, can bus data, "
    "heading speed, and steering signal.\n"
    "4. Mission Goal: Goal location for the next 3 seconds.\n"
    "\n"
    "Task\n"
    "- Thought Process: Note down critical objects and potential effects from your perceptions and "
    "predictions.\n"
    "- Action Plan: Detail your meta-actions based on your analysis.\n"
    "- Trajectory Planning: Develop a safe and feasible 3-second route using 6 new waypoints.\n"
    "\n"
    "Output\n"
    "- Thoughts:\n"
    "  - Notable Objects\n"
    "    Potential Effects\n"
    "- Meta Action\n"
    "- Trajectory (MOST IMPORTANT):\n"
    "  - [(x1,y1), (x2,y2), ... , (x6,y6)]\n"
)

PERCEPTION_RANGE = 20.0  # m, objects with any |coordinate| beyond are not printed
EGO_HALF_WIDTH = 0.925  # 1.85 / 2
EGO_HALF_LENGTH = 2.04  # the original's rounded 4.084 / 2
LATERAL_MARGIN = 1.0
LONGITUDINAL_MARGIN = 3.0
SPEED_EPS = 0.5  # m per 0.5 s
CORRIDOR = 2.0  # m, |x| below which the plan is "move forward"
TURN_OFFSET = 4.0  # m, |final x| beyond which a lateral plan is a turn

_SPEEDS = (
    "a deceleration to zero",
    "a constant speed",
    "a quick deceleration",
    "a deceleration",
    "a quick acceleration",
    "an acceleration",
)
_BEHAVIOURS = (
    "move forward",
    "turn left",
    "chane lane to left",  # sic: the typo is in the real targets
    "turn right",
    "change lane to right",
)
META_ACTIONS: tuple[str, ...] = tuple(f"{b} with {s}".upper() for b in _BEHAVIOURS for s in _SPEEDS) + (
    "STOP",
)

_REQUIRED = (
    "gt_boxes", "gt_names", "gt_agent_fut_trajs", "gt_agent_fut_masks", "gt_ego_his_trajs",
    "gt_ego_his_diff", "gt_ego_fut_trajs", "gt_ego_fut_diff", "gt_ego_fut_cmd", "gt_ego_lcf_feat",
)


def _arr(record: dict, key: str) -> np.ndarray:
    """The field as an array in its own float dtype (non-float input becomes float64)."""
    if key not in record:
        raise ValueError(f"record is missing field {key!r}")
    a = np.asarray(record[key])
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    return a


def _pair(x, y) -> str:
    return f"({x:.2f},{y:.2f})"


def _pairs(points: np.ndarray) -> str:
    return "[" + ", ".join(_pair(p[0], p[1]) for p in points) + "]"


def object_tracks(record: dict):
    """Objects kept by the prompt filters, in annotation order.

    Returns a list of ``(index, name, points (7,2), valid (7,) bool)``: current centre then the 6
    cumulative future positions (masked offsets are 0, so a masked step repeats the last position).
    """
    boxes = _arr(record, "gt_boxes")
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise ValueError(f"gt_boxes must be (N,7) or (N,9), got {boxes.shape}")
    n = boxes.shape[0]
    offsets = _arr(record, "gt_agent_fut_trajs").reshape(n, 6, 2)
    masks = _arr(record, "gt_agent_fut_masks").reshape(n, 6)
    names = list(record["gt_names"])
    kept = []
    for i in range(n):
        loc = boxes[i, :2]
        fut = np.cumsum(offsets[i], axis=0) + loc  # (6, 2)
        if np.all(fut[:, 1] <= 0) and loc[1] <= 0:
            continue
        if np.any(np.abs(fut) > PERCEPTION_RANGE) or np.any(np.abs(loc) > PERCEPTION_RANGE):
            continue
        points = np.concatenate([loc[None], fut], axis=0)  # (7, 2)
        valid = np.concatenate([[True], masks[i] > 0])
        kept.append((i, str(names[i]).split(".")[-1], points, valid))
    return kept


def ego_state(record: dict) -> dict:
    """The printed ego quantities (unrounded): velocity and acceleration are per 0.5 s."""
    lcf = _arr(record, "gt_ego_lcf_feat")
    his_diff = _arr(record, "gt_ego_his_diff")
    if lcf.shape != (9,):
        raise ValueError(f"gt_ego_lcf_feat must have shape (9,), got {lcf.shape}")
    if his_diff.shape != (4, 2):
        raise ValueError(f"gt_ego_his_diff must have shape (4,2), got {his_diff.shape}")
    return {
        "vx": lcf[0] * 0.5, "vy": lcf[1] * 0.5, "v_yaw": lcf[4],
        "ax": his_diff[-1, 0] - his_diff[-2, 0], "ay": his_diff[-1, 1] - his_diff[-2, 1],
        "can_x": lcf[2], "can_y": lcf[3], "heading_speed": lcf[7] * 0.5, "steering": lcf[8],
    }


def mission_goal(record: dict) -> str:
    cmd = _arr(record, "gt_ego_fut_cmd")
    if cmd.shape != (3,):
        raise ValueError(f"gt_ego_fut_cmd must have shape (3,), got {cmd.shape}")
    for value, word in zip(cmd, ("RIGHT", "LEFT", "FORWARD")):
        if value > 0:
            return word
    raise ValueError(f"gt_ego_fut_cmd has no positive entry: {cmd.tolist()}")


def render_user_message(record: dict) -> str:
    """The user message (leading newline, every line ends in a newline)."""
    lines = ["", "Perception and Prediction:"]
    for i, name, points, valid in object_tracks(record):
        where = "unknown location" if not valid[-1] else _pair(points[-1, 0], points[-1, 1])
        lines.append(f" - {name} at {_pair(points[0, 0], points[0, 1])}, moving to {where}.")
    s = ego_state(record)
    his = _arr(record, "gt_ego_his_trajs")
    if his.shape != (5, 2):
        raise ValueError(f"gt_ego_his_trajs must have shape (5,2), got {his.shape}")
    lines += [
        "Ego-States:",
        f" - Velocity (vx,vy): {_pair(s['vx'], s['vy'])}",
        f" - Heading Angular Velocity (v_yaw): ({s['v_yaw']:.2f})",
        f" - Acceleration (ax,ay): {_pair(s['ax'], s['ay'])}",
        f" - Can Bus: {_pair(s['can_x'], s['can_y'])}",
        f" - Heading Speed: ({s['heading_speed']:.2f})",
        f" - Steering: ({s['steering']:.2f})",
        f"Historical Trajectory (last 2 seconds): {_pairs(his[:4])}",
        f"Mission Goal: {mission_goal(record)}",
    ]
    return "\n".join(lines) + "\n"


def ego_constant_acceleration(record: dict) -> np.ndarray:
    """(7,2) ego estimate: cumulative sum of the per-step velocities [0, v, v+a, ..., v+5a].

    The per-step velocities are formed in the record's dtype and summed in float64, exactly as the
    original list-then-``np.cumsum`` does.
    """
    s = ego_state(record)
    vx, vy, ax, ay = s["vx"], s["vy"], s["ax"], s["ay"]
    velos = [[0, 0], [vx, vy]] + [[vx + k * ax, vy + k * ay] for k in range(1, 6)]
    return np.cumsum(velos, axis=0)  # (7, 2)


def notable_objects(record: dict) -> list[tuple[str, float, float, int]]:
    """Flagged objects as ``(name, x, y, first_step)`` in annotation order (the notable-objects rule)."""
    ego = ego_constant_acceleration(record)
    boxes = _arr(record, "gt_boxes")
    out = []
    for i, name, points, valid in object_tracks(record):
        w, length = boxes[i, 3], boxes[i, 4]
        for t in range(7):
            if not valid[t]:
                continue
            dx = abs(ego[t, 0] - points[t, 0])
            dy = points[t, 1] - ego[t, 1]
            if (dx < EGO_HALF_WIDTH + w / 2 + LATERAL_MARGIN and dy > 0
                    and dy < EGO_HALF_LENGTH + length / 2 + LONGITUDINAL_MARGIN):
                out.append((name, points[0, 0], points[0, 1], t))
                break
    return out


def meta_action(record: dict) -> str:
    """One of ``META_ACTIONS``, from the history's last step and the GT future."""
    his_diff = _arr(record, "gt_ego_his_diff")
    fut_diff = _arr(record, "gt_ego_fut_diff")
    fut = _arr(record, "gt_ego_fut_trajs")
    if fut_diff.shape != (6, 2) or fut.shape != (7, 2):
        raise ValueError(f"gt_ego_fut_diff / gt_ego_fut_trajs must be (6,2) / (7,2), "
                         f"got {fut_diff.shape} / {fut.shape}")
    cur = np.linalg.norm(his_diff, axis=1)[-1]  # row norms, as the original computes them
    end = np.linalg.norm(fut_diff, axis=1)[-1]
    if cur < SPEED_EPS and end < SPEED_EPS:
        return "STOP"
    if end < SPEED_EPS:
        speed = "a deceleration to zero"
    elif abs(end - cur) < SPEED_EPS:
        speed = "a constant speed"
    elif cur > end:
        speed = "a quick deceleration" if cur > 2 * end else "a deceleration"
    else:
        speed = "a quick acceleration" if end > 2 * cur else "an acceleration"
    final_x = fut[-1, 0]
    if np.all(np.abs(fut[:, 0]) < CORRIDOR):
        behaviour = "move forward"
    elif final_x < 0:
        behaviour = "turn left" if abs(final_x) > TURN_OFFSET else "chane lane to left"
    elif final_x > 0:
        behaviour = "turn right" if abs(final_x) > TURN_OFFSET else "change lane to right"
    else:
        raise ValueError("gt_ego_fut_trajs leaves the 2 m corridor but ends at x == 0: no meta action is defined")
    return f"{behaviour} with {speed}".upper()


def render_assistant_message(record: dict) -> str:
    """The assistant target: thoughts, meta action, trajectory (no trailing newline)."""
    lines = ["Thoughts:"]
    flagged = notable_objects(record)
    if not flagged:
        lines += [" - Notable Objects from Perception: None", "   Potential Effects from Prediction: None"]
    for name, x, y, t in flagged:
        lines += [
            f" - Notable Objects from Perception: {name} at {_pair(x, y)}",
            f"   Potential Effects from Prediction: within the safe zone of the ego-vehicle "
            f"at the {t * 0.5}-second timestep",
        ]
    lines.append(f"Meta Action: {meta_action(record)}")
    lines.append("Trajectory:")
    lines.append(_pairs(_arr(record, "gt_ego_fut_trajs")[1:7]))
    return "\n".join(lines)


def render_messages(record: dict) -> list[dict]:
    """``[system, user, assistant]`` chat messages of one frame, as in the fine-tuning JSONL."""
    return [
        {"role": "system", "content": SYSTEM_MESSAGE},
        {"role": "user", "content": render_user_message(record)},
        {"role": "assistant", "content": render_assistant_message(record)},
    ]
