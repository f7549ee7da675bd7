"""Byte-exact GPT-Driver rendering against hand-written expected text (docs/data_format.md, "Rendering the
prompt and the answer")."""
import numpy as np
import pytest

from planning_eval import META_ACTIONS, SYSTEM_MESSAGE, meta_action, render_assistant_message, render_user_message
from planning_eval.prompt import render_messages

EXPECTED_SYSTEM = """
**Autonomous Driving Planner**
Role: You are the brain of an autonomous vehicle. Plan a safe 3-second driving trajectory. Avoid collisions with other objects.

Context
- Coordinates: X-axis is perpendicular, and Y-axis is parallel to the direction you're facing. You're at point (0,0).
- Objective: Create a 3-second route using 6 waypoints, one every 0.5 seconds.

Inputs
1. Perception & Prediction: Info about surrounding objects and their predicted movements.
2. Historical Trajectory: Your past 2-second route, given by 4 waypoints.
3. Ego-States: Your current state including velocity, heading angular velocity, can bus data, heading speed, and steering signal.
4. Mission Goal: Goal location for the next 3 seconds.

Task
- Thought Process: Note down critical objects and potential effects from your perceptions and predictions.
- Action Plan: Detail your meta-actions based on your analysis.
- Trajectory Planning: Develop a safe and feasible 3-second route using 6 new waypoints.

Output
- Thoughts:
  - Notable Objects
    Potential Effects
- Meta Action
- Trajectory (MOST IMPORTANT):
  - [(x1,y1), (x2,y2), ... , (x6,y6)]
"""


def f32(a):
    return np.asarray(a, np.float32)


def make_record(objects, his, fut, lcf, cmd):
    """objects: (name, x, y, w, l, offsets [6 x (dx,dy)], mask [6] or None)."""
    rec = {
        "gt_boxes": f32([[o[1], o[2], -0.5, o[3], o[4], 1.5, 0.1] for o in objects]).reshape(-1, 7),
        "gt_names": np.array([o[0] for o in objects], dtype="<U40"),
        "gt_agent_fut_trajs": f32([np.ravel(o[5]) for o in objects]).reshape(-1, 12),
        "gt_agent_fut_masks": f32([np.ones(6) if o[6] is None else o[6] for o in objects]).reshape(-1, 6),
        "gt_ego_his_trajs": f32(his),
        "gt_ego_fut_trajs": f32(fut),
        "gt_ego_fut_cmd": f32(cmd),
        "gt_ego_lcf_feat": f32(lcf),
    }
    rec["gt_ego_his_diff"] = np.diff(rec["gt_ego_his_trajs"], axis=0)
    rec["gt_ego_fut_diff"] = np.diff(rec["gt_ego_fut_trajs"], axis=0)
    return rec


# Frame 1: every object filter, masked futures (tail and a middle step), two notable objects
# flagged at later steps (one skipping a masked step), negative zero, constant speed forward.
FRAME1 = make_record(
    [
        ("car", -14.26, 8.85, 1.9, 4.6, [(0.01, 0.0)] * 6, None),
        ("movable_object.debris", 3.0, 25.0, 0.5, 0.5, [(0, 0)] * 6, None),  # centre beyond 20 m
        ("pedestrian", 2.0, -5.0, 0.67, 0.73, [(0, 0.5)] * 6, None),  # stays behind
        ("pedestrian", 2.0, -1.0, 0.67, 0.73, [(0, 0.5)] * 6, None),  # behind now, ahead later: kept
        ("truck", 18.0, 5.0, 2.5, 7.0, [(0.5, 0)] * 6, None),  # future leaves 20 m
        ("bicycle", -3.0, 12.0, 0.6, 1.7, [(0, 1)] * 3 + [(0, 0)] * 3, [1, 1, 1, 0, 0, 0]),
        ("vehicle.emergency.police", -0.3, 9.0, 2.0, 5.0, [(0, 0.2)] * 6, None),
        ("car", 1.0, 14.0, 1.9, 4.5, [(0, -1), (0, -1), (0, 0), (0, -1), (0, -1), (0, -1)], [1, 1, 0, 1, 1, 1]),
    ],
    his=[(-0.003, -8), (-0.002, -6), (-0.001, -4), (0.0, -2), (0, 0)],
    fut=[(0, 0), (0.01, 2), (0.02, 4), (0.03, 6), (0.04, 8), (0.05, 10), (0.06, 12)],
    lcf=[-0.004, 4.0, 0.12, -0.034, 0.0012, 4.084, 1.85, 4.02, -0.0031],
    cmd=[0, 0, 1],
)
USER1 = """
Perception and Prediction:
 - car at (-14.26,8.85), moving to (-14.20,8.85).
 - pedestrian at (2.00,-1.00), moving to (2.00,2.00).
 - bicycle at (-3.00,12.00), moving to unknown location.
 - police at (-0.30,9.00), moving to (-0.30,10.20).
 - car at (1.00,14.00), moving to (1.00,9.00).
Ego-States:
 - Velocity (vx,vy): (-0.00,2.00)
 - Heading Angular Velocity (v_yaw): (0.00)
 - Acceleration (ax,ay): (-0.00,0.00)
 - Can Bus: (0.12,-0.03)
 - Heading Speed: (2.01)
 - Steering: (-0.00)
Historical Trajectory (last 2 seconds): [(-0.00,-8.00), (-0.00,-6.00), (-0.00,-4.00), (0.00,-2.00)]
Mission Goal: FORWARD
"""
ASSISTANT1 = """Thoughts:
 - Notable Objects from Perception: police at (-0.30,9.00)
   Potential Effects from Prediction: within the safe zone of the ego-vehicle at the 0.5-second timestep
 - Notable Objects from Perception: car at (1.00,14.00)
   Potential Effects from Prediction: within the safe zone of the ego-vehicle at the 2.0-second timestep
Meta Action: MOVE FORWARD WITH A CONSTANT SPEED
Trajectory:
[(0.01,2.00), (0.02,4.00), (0.03,6.00), (0.04,8.00), (0.05,10.00), (0.06,12.00)]"""

# Frame 2: no objects at all, a right turn with a deceleration.
FRAME2 = make_record(
    [],
    his=[(0, -12), (0, -9), (0, -6), (0, -3), (0, 0)],
    fut=[(0, 0), (0.2, 2.8), (0.8, 5.4), (1.8, 7.8), (3.0, 9.8), (4.4, 11.5), (6.0, 12.9)],
    lcf=[0.0, 6.0, -1.5, 0.8, -0.35, 4.084, 1.85, 6.0, -0.058],
    cmd=[1, 0, 0],
)
USER2 = """
Perception and Prediction:
Ego-States:
 - Velocity (vx,vy): (0.00,3.00)
 - Heading Angular Velocity (v_yaw): (-0.35)
 - Acceleration (ax,ay): (0.00,0.00)
 - Can Bus: (-1.50,0.80)
 - Heading Speed: (3.00)
 - Steering: (-0.06)
Historical Trajectory (last 2 seconds): [(0.00,-12.00), (0.00,-9.00), (0.00,-6.00), (0.00,-3.00)]
Mission Goal: RIGHT
"""
ASSISTANT2 = """Thoughts:
 - Notable Objects from Perception: None
   Potential Effects from Prediction: None
Meta Action: TURN RIGHT WITH A DECELERATION
Trajectory:
[(0.20,2.80), (0.80,5.40), (1.80,7.80), (3.00,9.80), (4.40,11.50), (6.00,12.90)]"""

# Frame 3: standing still behind a car (flagged at step 0), an object beyond 20 m laterally,
# a true negative zero in the velocity, mission goal LEFT.
FRAME3 = make_record(
    [("car", 0.5, 6.0, 1.9, 4.6, [(0, 0)] * 6, None),
     ("human.pedestrian.adult", -25.0, 3.0, 0.6, 0.7, [(0, 0)] * 6, None)],
    his=[(0, 0)] * 5,
    fut=[(0, 0)] * 7,
    lcf=[-0.0, 0.0, 0.0, 0.0, 0.0, 4.084, 1.85, 0.0, 0.0],
    cmd=[0, 1, 0],
)
USER3 = """
Perception and Prediction:
 - car at (0.50,6.00), moving to (0.50,6.00).
Ego-States:
 - Velocity (vx,vy): (-0.00,0.00)
 - Heading Angular Velocity (v_yaw): (0.00)
 - Acceleration (ax,ay): (0.00,0.00)
 - Can Bus: (0.00,0.00)
 - Heading Speed: (0.00)
 - Steering: (0.00)
Historical Trajectory (last 2 seconds): [(0.00,0.00), (0.00,0.00), (0.00,0.00), (0.00,0.00)]
Mission Goal: LEFT
"""
ASSISTANT3 = """Thoughts:
 - Notable Objects from Perception: car at (0.50,6.00)
   Potential Effects from Prediction: within the safe zone of the ego-vehicle at the 0.0-second timestep
Meta Action: STOP
Trajectory:
[(0.00,0.00), (0.00,0.00), (0.00,0.00), (0.00,0.00), (0.00,0.00), (0.00,0.00)]"""


def test_system_message_exact():
    assert SYSTEM_MESSAGE == EXPECTED_SYSTEM
    # GPT-Driver's system_message: 1,134 characters, a newline first and a single newline last
    assert len(SYSTEM_MESSAGE) == 1134
    assert SYSTEM_MESSAGE[0] == "\n" and SYSTEM_MESSAGE[1] == "*"
    assert SYSTEM_MESSAGE.endswith("(x6,y6)]\n") and not SYSTEM_MESSAGE.endswith("\n\n")


@pytest.mark.parametrize("record", [FRAME1, FRAME2, FRAME3])
def test_no_message_ends_in_a_blank_line(record):
    for m in render_messages(record):
        assert not m["content"].endswith("\n\n"), m["role"]


@pytest.mark.parametrize("record,user,assistant", [(FRAME1, USER1, ASSISTANT1), (FRAME2, USER2, ASSISTANT2), (FRAME3, USER3, ASSISTANT3)])
def test_frames_byte_exact(record, user, assistant):
    assert render_user_message(record) == user
    assert render_assistant_message(record) == assistant
    msgs = render_messages(record)
    assert [m["role"] for m in msgs] == ["system", "user", "assistant"]
    assert msgs[1]["content"] == user and msgs[2]["content"] == assistant


def speed_record(cur, end, xs):
    """History last step of length cur; future whose last step has length end (x5 == x6)."""
    assert xs[5] == xs[6]
    d = np.linspace(cur, end, 6)
    fut = np.stack([xs, np.concatenate([[0], np.cumsum(d)])], 1)
    his = np.stack([np.zeros(5), np.arange(-4, 1) * cur], 1)
    return make_record([], his, fut, [0, 2 * cur, 0, 0, 0, 4.084, 1.85, 2 * cur, 0], [0, 0, 1])


SPEEDS = [  # (cur, end, expected wording)
    (3.0, 0.3, "A DECELERATION TO ZERO"),
    (2.0, 2.3, "A CONSTANT SPEED"),
    (3.0, 1.2, "A QUICK DECELERATION"),
    (3.0, 2.0, "A DECELERATION"),
    (1.0, 2.5, "A QUICK ACCELERATION"),
    (2.0, 3.0, "AN ACCELERATION"),
]
BEHAVIOURS = [  # (x profile of the 7 future points, expected wording)
    ([0, 0.3, 0.6, 1.0, 1.4, 1.9, 1.9], "MOVE FORWARD"),
    ([0, -0.5, -1.5, -2.5, -3.5, -4.5, -4.5], "TURN LEFT"),
    ([0, -0.5, -1.0, -2.0, -2.5, -3.0, -3.0], "CHANE LANE TO LEFT"),
    ([0, 0.5, 1.5, 2.5, 3.5, 4.5, 4.5], "TURN RIGHT"),
    ([0, 0.5, 1.0, 2.0, 2.5, 3.0, 3.0], "CHANGE LANE TO RIGHT"),
]


def test_all_31_meta_actions():
    seen = set()
    for xs, behaviour in BEHAVIOURS:
        for cur, end, speed in SPEEDS:
            got = meta_action(speed_record(cur, end, np.array(xs, float)))
            assert got == f"{behaviour} WITH {speed}"
            seen.add(got)
    assert meta_action(speed_record(0.3, 0.2, np.array(BEHAVIOURS[1][0], float))) == "STOP"
    seen.add("STOP")
    assert seen == set(META_ACTIONS) and len(META_ACTIONS) == 31


def test_meta_action_edges():
    # |end - cur| == 0.5 exactly is not "constant"; 2.0 is outside the corridor
    assert meta_action(speed_record(2.0, 2.5, np.zeros(7))) == "MOVE FORWARD WITH AN ACCELERATION"
    assert meta_action(speed_record(2.0, 2.0, np.array([0, 0, 0, 0, 0, 2.0, 2.0]))) == "CHANGE LANE TO RIGHT WITH A CONSTANT SPEED"
    # the corridor is left in the middle and re-entered: the final sign decides
    assert meta_action(speed_record(2.0, 2.0, np.array([0, 1, 2.5, 2.5, 1.5, 1.0, 1.0]))) == "CHANGE LANE TO RIGHT WITH A CONSTANT SPEED"
    # exactly 4.0 is a lane change, above is a turn
    assert meta_action(speed_record(2.0, 2.0, np.array([0, -1, -2, -3, -4, -4.0, -4.0]))).startswith("CHANE LANE TO LEFT")
    with pytest.raises(ValueError, match="x == 0"):
        meta_action(speed_record(2.0, 2.0, np.array([0, 1, 2.5, 2.5, 1.0, 0.0, 0.0])))


def test_missing_field_is_named():
    rec = dict(FRAME2)
    del rec["gt_ego_lcf_feat"]
    with pytest.raises(ValueError, match="gt_ego_lcf_feat"):
        render_user_message(rec)
