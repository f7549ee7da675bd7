"""The closed-loop simulator's checks (planning_eval/closed_loop.py, synthetic.generate_episodes)."""
import json

import numpy as np
import pytest

from planning_eval.closed_loop import (
    COMFORT_BOUNDS,
    BaselinePlanner,
    ExpertPlanner,
    comfort,
    evaluate,
    format_answer,
    frame_record,
    run_closed_loop,
    simulate,
    to_local,
)
from planning_eval.parser import parse_trajectory
from planning_eval.prompt import render_messages
from planning_eval.synthetic import ANNOTATION_RANGE, Episode, episode_first_frame, generate_episodes

DT = 0.1


@pytest.fixture(scope="module")
def episodes():
    return generate_episodes(24, seed=5)


def make_episode(duration, xy_fn, yaw_fn, speed, objects=()):
    """A hand-built episode: expert position / heading as functions of t (arrays), constant speed.

    ``objects``: (x, y, w, l, yaw) stationary boxes, valid throughout.
    """
    t = np.round(np.arange(-20, int(round((duration + 3) / DT)) + 1) * DT, 10)
    m = len(objects)
    obj = np.array(objects, np.float64).reshape(m, 5)
    return Episode(
        token="0" * 32, manoeuvre="test", duration=duration, t=t, ego_xy=xy_fn(t), ego_yaw=yaw_fn(t),
        ego_speed=np.full(t.size, float(speed)), names=np.array(["car"] * m, dtype="<U40"),
        obj_wlh=np.concatenate([obj[:, 2:4], np.full((m, 1), 1.5)], 1), obj_z=np.zeros(m), obj_yaw=obj[:, 4],
        obj_xy=np.repeat(obj[:, None, :2], t.size, 1), obj_valid=np.ones((m, t.size), bool))


def straight(v):
    return lambda t: np.stack([np.zeros_like(t), v * t], -1)


def left_turn(v, radius):
    """Straight along +y for t < 0, then a left arc of ``radius`` at speed v (x right, yaw left)."""
    def xy(t):
        th = np.maximum(t, 0) * v / radius
        return np.where((t < 0)[:, None], np.stack([np.zeros_like(t), v * t], -1),
                        np.stack([-radius * (1 - np.cos(th)), radius * np.sin(th)], -1))
    return xy, (lambda t: np.maximum(t, 0) * v / radius)


def stop_planner(messages):
    return [format_answer(np.zeros((6, 2)), precise=False) for _ in messages]


@pytest.mark.parametrize("replan", [0.5, 1.0])
def test_expert_replay_is_exact(episodes, replan):
    out = simulate(ExpertPlanner(), episodes, replan_every=replan)
    json.dumps(out, allow_nan=False)
    agg = out["aggregate"]
    assert agg["collision_rate"] == 0.0 and agg["parse_failures"] == 0
    assert agg["n_progress"] >= 18
    for row in out["episodes"]:
        assert not row["collision"] and row["first_collision_s"] is None
        if row["progress"] is not None:
            assert row["progress"] == pytest.approx(1.0, abs=1e-9)
        assert row["final_displacement_m"] < 1e-9 and row["mean_tick_displacement_m"] < 1e-9
        assert row["max_lateral_deviation_m"] < 0.05  # between knots the cubic departs from the expert by mm
    # the tick-0 answers are the open-loop predictions: the expert's, so L2 is float32 rounding only
    assert out["open_loop"]["n_parsed"] == len(episodes) and out["open_loop"]["uniad"]["l2"]["avg"] < 1e-5
    assert out["open_loop"]["collision_per_step"]["box_overlap"] == [0.0] * 6


def test_rendered_expert_answers_drive_close_to_the_expert(episodes):
    out = simulate(ExpertPlanner(precise=False), episodes, replan_every=1.0)
    agg = out["aggregate"]
    assert agg["parse_failures"] == 0 and agg["final_displacement_m"] < 0.2


def test_constant_velocity_drift_on_a_turn_is_analytic():
    v, radius, duration = 8.0, 30.0, 4.0
    xy, yaw = left_turn(v, radius)
    ep = make_episode(duration, xy, yaw, v)
    run = run_closed_loop(BaselinePlanner("constant_velocity"), [ep], replan_every=1.0)
    # the history is straight, so constant velocity keeps driving straight on at v
    i0 = ep.i0
    t = ep.t[i0 : i0 + ep.num_steps + 1]
    np.testing.assert_allclose(run.xy[0, i0:], np.stack([np.zeros_like(t), v * t], -1), atol=1e-5)
    th = v * t / radius
    expected = np.hypot(radius * (1 - np.cos(th)), v * t - radius * np.sin(th))
    row = evaluate(run)["episodes"][0]
    assert row["final_displacement_m"] == pytest.approx(expected[-1], abs=1e-4)
    ticks = [10, 20, 30, 40]
    assert row["mean_tick_displacement_m"] == pytest.approx(expected[ticks].mean(), abs=1e-4)
    assert expected[-1] > 5.0  # a real drift: 32 m of straight line against a 61 degree arc


def test_stop_plan_makes_no_progress(episodes):
    out = simulate(stop_planner, episodes, replan_every=1.0)
    moving = [r for r in out["episodes"] if r["progress"] is not None]
    assert moving and all(r["progress"] == 0.0 for r in moving)
    fast = [r for r, ep in zip(out["episodes"], episodes) if ep.ego_speed[ep.i0] > 3.0]
    assert fast and all(not r["comfort"]["comfortable"] and r["comfort"]["min_lon_accel"] < -4.05 for r in fast)
    assert out["aggregate"]["parse_failures"] == 0


def test_driving_into_a_stopped_lead_vehicle_collides_on_time():
    v = 10.0
    lead = (0.0, 30.0, 1.8, 4.0, 0.0)  # rear bumper at y = 28 m
    ep = make_episode(8.0, straight(v), lambda t: np.zeros_like(t), v, objects=[lead])
    out = simulate(BaselinePlanner("constant_velocity"), [ep], replan_every=0.5)
    row = out["episodes"][0]
    # ego front = y + 0.5 + 4.084 / 2 passes 28 m at t = 2.5458 s: the first 0.1 s step after is 2.6 s
    assert row["collision"] and row["first_collision_s"] == pytest.approx(2.6)
    # an expert that stops short does not collide
    ep.ego_xy = np.stack([np.zeros_like(ep.t), np.minimum(v * ep.t, 20.0)], -1)
    assert simulate(ExpertPlanner(), [ep])["aggregate"]["collision_rate"] == 0.0


def test_tick_zero_reproduces_the_open_loop_frame(episodes):
    run = run_closed_loop(BaselinePlanner("constant_velocity"), episodes, replan_every=1.0, keep_prompts=True)
    for e, ep in enumerate(episodes):
        frame = episode_first_frame(ep)
        assert run.prompts[0][e] == render_messages(frame)[:2]
        rec = run.first_records[e]
        assert rec.keys() == frame.keys()
        for k in frame:
            assert rec[k].dtype == frame[k].dtype
            np.testing.assert_array_equal(rec[k], frame[k])
    assert any("moving to" in run.prompts[0][e][1]["content"] for e in range(len(episodes)))
    # later ticks are rendered from the simulated state: history from the executed motion
    assert run.prompts[1][0] != run.prompts[0][0]


def test_lockstep_equals_one_at_a_time(episodes):
    sub = episodes[:6]
    together = simulate(BaselinePlanner("constant_velocity"), sub, replan_every=0.5)["episodes"]
    alone = [simulate(BaselinePlanner("constant_velocity"), [ep], replan_every=0.5)["episodes"][0] for ep in sub]
    assert together == alone


def test_unparsable_answers_are_counted_and_the_fallback_drives_on(episodes):
    expert = ExpertPlanner()

    def first_only(messages, contexts):
        good = expert(messages, contexts)
        return good if contexts[0].time == 0 else ["Trajectory: I am not sure"] * len(messages)
    first_only.wants_context = True

    run = run_closed_loop(first_only, episodes, replan_every=1.0)
    out = evaluate(run)
    n_ticks = out["aggregate"]["n_ticks"]
    assert out["aggregate"]["parse_failures"] == len(episodes) * (n_ticks - 1)
    assert all(r["parse_failures"] == n_ticks - 1 for r in out["episodes"])
    # tick 1 falls back on the tick-0 plan's remainder: the expert's waypoints up to t = 3 s
    i = episodes[0].i0 + 20
    for e, ep in enumerate(episodes):
        assert np.hypot(*(run.xy[e, i] - ep.ego_xy[i])) < 1e-9
    assert out["open_loop"]["format_errors"] == 0

    garbage = simulate(lambda m: ["no trajectory"] * len(m), episodes, replan_every=1.0)
    assert garbage["aggregate"]["parse_failure_rate"] == 1.0
    assert garbage["open_loop"]["format_errors"] == len(episodes)
    moving = [r for r in garbage["episodes"] if r["progress"] is not None and r["expert_progress_m"] > 10]
    assert moving and all(r["progress"] > 0 for r in moving)  # constant velocity from the state


def test_episodes_are_deterministic_and_replay_nonreactive_agents():
    a, b = generate_episodes(5, seed=2), generate_episodes(5, seed=2)
    c = generate_episodes(5, seed=3)
    for x, y in zip(a, b):
        assert x.token == y.token
        np.testing.assert_array_equal(x.ego_xy, y.ego_xy)
        np.testing.assert_array_equal(x.obj_xy, y.obj_xy)
    assert a[0].token != c[0].token
    ep = a[0]
    assert ep.t[ep.i0] == 0 and ep.t[-1] == pytest.approx(11.0) and ep.num_steps == 80
    assert np.all(ep.ego_xy[ep.i0] == 0) and ep.ego_yaw[ep.i0] == 0
    # validity is a prefix in time
    assert np.all(np.diff(ep.obj_valid.astype(int), axis=1) <= 0)


def test_answer_format_round_trips():
    traj = np.array([[1e-5, -0.0], [1.5, 2.25], [-3.1, 7.0], [0.1, 8.0], [0.2, 9.0], [1 / 3, 1e6]])
    np.testing.assert_array_equal(parse_trajectory(format_answer(traj)), traj)
    with pytest.raises(ValueError):
        run_closed_loop(stop_planner, generate_episodes(1, seed=0), replan_every=0.25)


# ---------------------------------------------------------------- objects entering and leaving the range

def _annotated(ep, i, origin, yaw):
    """Indices of the objects a frame record at step ``i`` holds, computed apart from episode_record."""
    local = to_local(ep.obj_xy[:, i], origin, yaw)
    return np.nonzero(ep.obj_valid[:, i] & (np.abs(local).max(-1) <= ANNOTATION_RANGE))[0]


def _printed(messages):
    """The objects a prompt prints (one "- name at (x,y), moving to (x,y)." line each)."""
    return [ln for ln in messages[1]["content"].splitlines() if " at (" in ln]


def test_objects_enter_and_leave_the_annotation_range(episodes):
    plain = generate_episodes(24, seed=5, road_tiles=False)
    run = run_closed_loop(ExpertPlanner(), episodes, replan_every=1.0, keep_prompts=True)
    entered = left = printed_later = 0
    for e, (ep, ep0) in enumerate(zip(episodes, plain)):
        first = ep.obj_tile == 0
        # the t = 0 draw is the episode without road tiles, and it is all a first frame holds
        np.testing.assert_array_equal(ep.obj_xy[first], ep0.obj_xy)
        np.testing.assert_array_equal(ep.names[first], ep0.names)
        assert set(_annotated(ep, ep.i0, ep.ego_xy[ep.i0], 0.0)) == set(np.nonzero(first & ep.obj_valid[:, ep.i0])[0])
        assert np.all(np.abs(ep.obj_xy[~first, ep.i0]).max(-1) > ANNOTATION_RANGE)
        before = set()
        for k, i in enumerate(run.tick_steps):
            now = set(_annotated(ep, i, run.xy[e, i], run.yaw[e, i]))
            record = frame_record(ep, run.xy[e], run.yaw[e], run.speed[e], i)[0]
            np.testing.assert_array_equal(record["gt_names"], ep.names[sorted(now)])
            if k:
                entered, left = entered + len(now - before), left + len(before - now)
                printed_later += any(ep.obj_tile[j] != 0 for j in now) and len(_printed(run.prompts[k][e])) > 0
            before = now
    assert entered > 2 * len(episodes) and left > len(episodes)  # a flow: ~9 in and ~7 out per episode
    assert printed_later > 0


def test_later_ticks_hold_and_print_the_objects_of_their_time():
    v = 10.0
    far = (3.5, 85.0, 1.8, 4.0, 0.0)  # next lane, 85 m ahead: annotated from t = 3.38 s, printed (<= 20 m) from 6.5 s
    near = (3.5, 15.0, 1.8, 4.0, 0.0)  # printed until it is behind (t = 1.5 s), annotated until 51.2 m behind
    ep = make_episode(8.0, straight(v), lambda t: np.zeros_like(t), v, objects=[far, near])
    run = run_closed_loop(ExpertPlanner(), [ep], replan_every=1.0, keep_prompts=True)
    held = [len(frame_record(ep, run.xy[0], run.yaw[0], run.speed[0], i)[0]["gt_names"]) for i in run.tick_steps]
    assert held == [1, 1, 1, 1, 2, 2, 2, 1]
    assert [len(_printed(run.prompts[k][0])) for k in range(8)] == [1, 1, 0, 0, 0, 0, 0, 1]
    assert simulate(ExpertPlanner(), [ep])["aggregate"]["collision_rate"] == 0.0


# ---------------------------------------------------------------- comfort

def test_comfort_estimator_is_a_least_squares_polynomial_derivative():
    """The definition, point by point: fit the window's polynomial with np.polyfit (the first and last
    window for the edge points) and differentiate it where the point lies."""
    from planning_eval.closed_loop import savgol

    y = np.random.default_rng(1).normal(size=(2, 30)).cumsum(-1)
    dt = 0.1
    for window, poly, deriv in [(5, 2, 1), (5, 3, 2), (15, 2, 1), (7, 2, 0)]:
        h, n = window // 2, y.shape[-1]
        expected = np.empty_like(y)
        for row in range(y.shape[0]):
            for i in range(n):
                lo = min(max(i - h, 0), n - window)
                t = (np.arange(lo, lo + window) - i) * dt  # time about the point
                coef = np.polyder(np.polyfit(t, y[row, lo : lo + window], poly), deriv) if deriv else \
                    np.polyfit(t, y[row, lo : lo + window], poly)
                expected[row, i] = np.polyval(coef, 0.0)
        np.testing.assert_allclose(savgol(y, window, poly, deriv, dt), expected, atol=1e-8, rtol=1e-8)


def test_comfort_estimator_is_scipys_savgol():
    signal = pytest.importorskip("scipy.signal")  # a second reference where scipy is installed
    from planning_eval.closed_loop import savgol

    y = np.random.default_rng(0).normal(size=(3, 50)).cumsum(-1)
    for window, poly, deriv in [(5, 2, 1), (5, 3, 2), (15, 2, 1), (7, 2, 0)]:
        np.testing.assert_allclose(savgol(y, window, poly, deriv, 0.1),
                                   signal.savgol_filter(y, window, poly, deriv, delta=0.1, axis=-1), atol=1e-9)


def test_tracker_is_exact_on_constant_deceleration():
    """The tracker's slopes are exact on constant acceleration: the speed is the expert's at every
    step, so the comfort metrics read the motion, not the interpolation (harmonic-mean PCHIP slopes
    made the speed dip by up to 0.1 m/s at every knot, 0.5 m/s^2 swings)."""
    v0, a = 12.0, -1.0
    xy = lambda t: np.stack([np.zeros_like(t), v0 * t + 0.5 * a * t**2], -1)  # noqa: E731
    ep = make_episode(8.0, xy, lambda t: np.zeros_like(t), v0)
    ep.ego_speed = v0 + a * ep.t
    for replan in (0.5, 1.0, 2.0):
        run = run_closed_loop(ExpertPlanner(), [ep], replan_every=replan)
        np.testing.assert_allclose(run.speed[0], ep.ego_speed[: run.speed.shape[1]], atol=1e-9)
        c = evaluate(run)["episodes"][0]["comfort"]
        assert c["min_lon_accel"] == pytest.approx(a, abs=1e-6) and c["max_lon_accel"] == pytest.approx(a, abs=1e-6)
        assert c["max_abs_lon_jerk"] < 1e-6 and c["comfortable"]


# the expert on generate_episodes(128, seed=0), replan 1 s (1,000 episodes: 88.9% closed loop, 92.8% its own motion)
PINNED_EXPERT_COMFORT = 116 / 128
PINNED_EXPERT_OWN_COMFORT = 117 / 128
PINNED_EXPERT_FAILS = {"min_lon_accel": 3, "max_lon_accel": 2, "max_abs_lat_accel": 4, "max_abs_yaw_rate": 0,
                       "max_abs_yaw_accel": 7, "max_abs_lon_jerk": 2, "max_abs_jerk": 0}


def test_expert_comfort_pass_rate_is_pinned():
    """The expert's comfort over 128 episodes (seed 0), replayed closed loop; the failures are the
    generator's own motion (docs/closed_loop.md, "Comfort"): turn entries (curvature steps: yaw
    acceleration; tight fast arcs: lateral acceleration), hard stops and wide accelerations."""
    eps = generate_episodes(128, seed=0)
    out = simulate(ExpertPlanner(), eps, replan_every=1.0)
    rows = [r["comfort"] for r in out["episodes"]]
    assert out["aggregate"]["comfortable_rate"] == pytest.approx(PINNED_EXPERT_COMFORT, abs=1e-12)
    fails = {k: sum((r[k] < b) if k == "min_lon_accel" else (r[k] > b) for r in rows)
             for k, b in COMFORT_BOUNDS.items()}
    assert fails == PINNED_EXPERT_FAILS
    # the expert's own motion, without the tracker, on the same episodes
    n = eps[0].i0 + eps[0].num_steps + 1
    own = comfort(np.stack([e.ego_speed[:n] for e in eps]), np.stack([e.ego_yaw[:n] for e in eps]), 0.1, eps[0].i0)
    assert own["comfortable"].mean() == pytest.approx(PINNED_EXPERT_OWN_COMFORT, abs=1e-12)


def test_near_drive_view_keeps_the_objects_a_drive_comes_near():
    from planning_eval.closed_loop import near_drive_view

    v = 10.0
    objects = [(3.5, 85.0, 1.8, 4.0, 0.0), (3.5, 300.0, 1.8, 4.0, 0.0), (-60.0, 0.0, 1.8, 4.0, 0.0)]
    ep = make_episode(8.0, straight(v), lambda t: np.zeros_like(t), v, objects=objects)
    shown = near_drive_view(ep)  # the expert reaches y = 80: the first object only
    assert shown.obj_valid[:, ep.i0].tolist() == [True, False, False]
    sideways = np.stack([-v * ep.t, np.zeros_like(ep.t)], -1)  # a drive to the left passes the third
    assert near_drive_view(ep, sideways).obj_valid[:, ep.i0].tolist() == [True, False, True]
    assert ep.obj_valid.all()  # a copy: the episode is unchanged
