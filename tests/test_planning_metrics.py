"""Metrics on hand-computed tiny cases: L2 conventions, occupancy (with the load-time flips),
box overlap, GT-collision exclusion, format errors, the table."""
import pickle

import numpy as np
import pytest

from planning_eval import load_ground_truth
from planning_eval.collision import box_collisions, ego_boxes, ego_footprint, rectangles_overlap
from planning_eval.loaders import GroundTruth, pack_grid
from planning_eval.metrics import format_table, score, stp3_summary, uniad_summary


def gt_dir(tmp_path, trajs, veh_cells=(), vp_cells=(), seven=True):
    """Write eval_share files. *_cells: (frame, step 1..6, row, col) occupied in the INTERNAL layout;
    the RAW files get the inverse of the original loader's flips."""
    n = len(trajs)
    veh = np.zeros((n, 7, 200, 200), np.uint8)
    vp = np.zeros((n, 7, 200, 200), np.uint8)
    for f, t, r, c in veh_cells:
        veh[f, t, r, c] = 1
    for f, t, r, c in vp_cells:
        vp[f, t, r, c] = 1
    if not seven:
        veh, vp = veh[:, 1:], vp[:, 1:]
    toks = [f"{i:032x}" for i in range(n)]
    d = tmp_path / "gt"
    d.mkdir()
    def dump(name, obj):
        pickle.dump(obj, open(d / name, "wb"))

    dump("gt_traj.pkl", {t: np.asarray(trajs[i], np.float32)[None] for i, t in enumerate(toks)})
    dump("gt_traj_mask.pkl", {t: np.ones((1, 6, 2), np.float32) for t in toks})
    dump("planing_gt_segmentation_val", {t: veh[i, :, :, ::-1][None].copy() for i, t in enumerate(toks)})
    dump("vad_gt_seg.pkl", {t: vp[i, :, ::-1, ::-1][None].copy() for i, t in enumerate(toks)})
    return d, toks


STILL = np.zeros((6, 2))


def test_footprint_cells():
    r, c = ego_footprint()
    assert len(r) == 32 and set(r) == set(range(97, 105)) and set(c) == set(range(98, 102))


def test_l2_conventions():
    per = np.array([0.25, 0.5, 0.75, 1.0, 1.25, 1.5])
    assert uniad_summary(per) == pytest.approx({"1s": 0.5, "2s": 1.0, "3s": 1.5, "avg": 1.0})
    assert stp3_summary(per) == pytest.approx({"1s": 0.375, "2s": 0.625, "3s": 0.875, "avg": 0.625})
    gt = GroundTruth(tokens=["a", "b"], traj=np.zeros((2, 6, 2)), mask=np.ones((2, 6, 2)))
    gt.mask[1, 5] = 0  # masked step adds 0 but still counts in the denominator
    k = np.arange(1, 7)[:, None]
    m = score({"a": np.hstack([0.3 * k, 0.4 * k]), "b": np.array([[0.0, 0.0]] * 5 + [[7.0, 7.0]])}, gt)
    assert m["l2_per_step"] == pytest.approx(per)
    assert m["uniad"]["l2"]["avg"] == pytest.approx(1.0) and m["stp3"]["l2"]["avg"] == pytest.approx(0.625)
    assert m["collision_per_step"] == {}  # no grids, no boxes: no collision method is reported


def test_occupancy_flips_sign_and_steps(tmp_path):
    # frame 0: vehicle cell ahead at step 3 (row 110, col 99); frame 1: a pedestrian-only cell to the
    # right of the ego at step 1 (col 95 is x = +1.5 m: columns run along -x)
    d, toks = gt_dir(tmp_path, [STILL, STILL], veh_cells=[(0, 3, 110, 99)], vp_cells=[(0, 3, 110, 99), (1, 1, 100, 95)])
    gt = load_ground_truth(d)
    ahead = np.zeros((6, 2))
    ahead[2] = (0.0, 3.0)  # rows 103..110 at step 3
    right = np.zeros((6, 2))
    right[0] = (1.5, 0.0)  # cols 95..98 at step 1
    m = score({toks[0]: ahead, toks[1]: right}, gt)
    assert m["collision_per_step"]["occupancy_vehicle"] == pytest.approx([0, 0, 50, 0, 0, 0])
    assert m["collision_per_step"]["occupancy_vehicle_pedestrian"] == pytest.approx([50, 0, 50, 0, 0, 0])
    assert m["uniad"]["collision"]["occupancy_vehicle"]["2s"] == 0
    assert m["stp3"]["collision"]["occupancy_vehicle"]["2s"] == pytest.approx(12.5)
    left = np.zeros((6, 2))
    left[0] = (-1.5, 0.0)  # cols 101..104: misses col 95
    m = score({toks[0]: STILL, toks[1]: left}, gt)
    assert m["collision_per_step"]["occupancy_vehicle_pedestrian"] == [0.0] * 6


def test_truncation_and_clip(tmp_path):
    d, toks = gt_dir(tmp_path, [STILL, STILL], veh_cells=[(0, 1, 105, 99), (1, 2, 199, 99)], seven=False)
    gt = load_ground_truth(d, segmentation=True)
    y049 = np.zeros((6, 2))
    y049[0] = (0, 0.49)  # int(97.98) = 97: rows 97..104, misses 105
    y050 = np.zeros((6, 2))
    y050[0] = (0, 0.50)  # rows 98..105
    far = np.zeros((6, 2))
    far[1] = (0, 80.0)  # clipped to row 199
    assert score({toks[0]: y049, toks[1]: STILL}, gt)["collision_per_step"]["occupancy_vehicle"] == [0.0] * 6
    per_step = score({toks[0]: y050, toks[1]: far}, gt)["collision_per_step"]["occupancy_vehicle"]
    assert per_step == pytest.approx([50, 50, 0, 0, 0, 0])


def test_gt_collision_excluded(tmp_path):
    gt_traj = np.zeros((6, 2))
    gt_traj[2] = (0.0, 3.0)  # the GT itself hits the cell at step 3
    d, toks = gt_dir(tmp_path, [gt_traj], veh_cells=[(0, 3, 110, 99)])
    gt = load_ground_truth(d)
    pred = np.zeros((6, 2))
    pred[2] = (0.0, 3.2)
    m = score({toks[0]: pred}, gt)
    assert m["collision_per_step"]["occupancy_vehicle"] == [0.0] * 6
    assert m["gt_collision_steps"]["occupancy_vehicle"] == [0, 0, 1, 0, 0, 0]


def _gt_with_boxes(traj, boxes, valid):
    n = len(traj)
    return GroundTruth(tokens=[str(i) for i in range(n)], traj=np.asarray(traj, float), mask=np.ones((n, 6, 2)),
                       boxes=np.asarray(boxes, np.float32), box_valid=np.asarray(valid, bool))


def test_box_overlap_heading_and_exclusion():
    dirv = np.array([1.0, 1.0]) / np.sqrt(2)  # driving diagonally to the right
    pred = np.arange(1, 7)[:, None] * np.array([2.0, 2.0])
    centre = pred[0] + 0.5 * dirv  # ego box centre at step 1
    perp = np.array([-dirv[1], dirv[0]])
    beside = centre + 1.3 * perp  # clear of the oriented box, inside the axis-aligned one
    ahead = centre + 1.5 * dirv  # inside the oriented box
    boxes = np.zeros((3, 6, 1, 5), np.float32)
    valid = np.zeros((3, 6, 1), bool)
    boxes[0, 0, 0] = [*beside, 0.4, 0.4, 0.0]
    boxes[1, 0, 0] = [*ahead, 0.4, 0.4, 0.0]
    boxes[2, 0, 0] = [*ahead, 0.4, 0.4, 0.0]
    valid[:, 0] = True
    gt_traj = np.zeros((3, 6, 2)) + [0.0, -20.0]
    gt_traj[2] = pred  # frame 2: the GT collides too -> excluded
    gt = _gt_with_boxes(gt_traj, boxes, valid)
    m = score({"0": pred, "1": pred, "2": pred}, gt)
    assert m["collision_per_step"]["box_overlap"] == pytest.approx([100 / 3, 0, 0, 0, 0, 0])
    assert m["gt_collision_steps"]["box_overlap"] == [1, 0, 0, 0, 0, 0]
    # an axis-aligned ego box would have hit the "beside" object: the heading matters
    aligned = np.array([*centre, 1.85, 4.084, 0.0])
    assert rectangles_overlap(aligned, boxes[0, 0, 0])
    # invalid (masked) steps never collide
    valid[1, 0] = False
    assert not box_collisions(ego_boxes(pred[None]), boxes[1:2], valid[1:2]).any()


def test_heading_kept_when_standing():
    traj = np.array([[[0, 2.0], [0, 2.05], [2, 4.0], [2, 4.0], [2, 4.0], [2, 4.0]]])
    yaw = ego_boxes(traj)[0, :, 4]
    assert yaw[0] == 0 and yaw[1] == 0  # 0.05 m step: heading kept
    assert yaw[2] == pytest.approx(np.arctan2(-2.0, 1.95)) and np.all(yaw[3:] == yaw[2])


def test_format_errors_and_table():
    gt = GroundTruth(tokens=list("abcd"), traj=np.zeros((4, 6, 2)), mask=np.ones((4, 6, 2)),
                     seg_vehicle=pack_grid(np.zeros((4, 6, 200, 200), bool)))
    bad = np.zeros((6, 2))
    bad[3, 1] = np.nan
    m = score({"a": np.ones((6, 2)), "b": None, "c": bad}, gt)  # "d" missing
    assert (m["n_frames"], m["n_parsed"], m["format_errors"], m["format_error_rate"]) == (4, 1, 3, 0.75)
    assert m["l2_per_step"] == pytest.approx([np.sqrt(2)] * 6)
    table = format_table({"teacher": m, "student": score({t: np.zeros((6, 2)) for t in "abcd"}, gt)})
    assert "| teacher | 1/4 |" in table and "| student | 4/4 |" in table
    assert "method occupancy_vehicle" in table and "75.00% (3)" in table and "ST-P3" in table and "UniAD" in table
    none = score({}, gt)
    assert none["n_parsed"] == 0 and none["l2_per_step"] is None
    assert "| model | 0/4 | - |" in format_table(none)
    with pytest.raises(ValueError, match="tokens"):
        score({}, gt, tokens=["zzz"])


def test_score_is_vectorised():
    import time

    from planning_eval import synthetic

    frames = synthetic.generate_frames(300, seed=5)
    gt = synthetic.ground_truth(frames)
    preds = {t: frames.fut[i] + 0.3 for i, t in enumerate(frames.tokens)}
    t0 = time.perf_counter()
    m = score(preds, gt)
    assert time.perf_counter() - t0 < 1.0
    assert set(m["collision_per_step"]) == {"occupancy_vehicle", "occupancy_vehicle_pedestrian", "box_overlap"}


def test_baselines_hand_computed():
    from planning_eval import baselines
    from planning_eval.loaders import boxes_from_record

    rec = {"gt_ego_his_diff": np.array([[0, 3.0], [0, 3.0], [0.1, 2.0], [0.1, 1.0]]),
           "gt_ego_fut_trajs": np.arange(14.0).reshape(7, 2)}
    np.testing.assert_allclose(baselines.constant_velocity(rec), np.arange(1, 7)[:, None] * [0.1, 1.0])
    # v = (0.1, 1.0), a = (0, -1): steps (0.1, 0) then backwards -> clamped to a stop
    np.testing.assert_allclose(baselines.constant_acceleration(rec), [[0.1, 0.0]] * 6)
    np.testing.assert_array_equal(baselines.ground_truth(rec), rec["gt_ego_fut_trajs"][1:])
    with pytest.raises(ValueError, match="baseline"):
        baselines.predict("nope", {})
    record = {"gt_boxes": np.array([[1.0, 2.0, 0, 2.0, 4.0, 1.5, 0.3]]),
              "gt_agent_fut_trajs": np.tile([0.5, 1.0], 6)[None], "gt_agent_fut_masks": np.array([[1, 1, 1, 1, 0, 0]])}
    boxes, valid = boxes_from_record(record)
    expected = np.c_[1 + 0.5 * np.arange(1, 7), 2 + np.arange(1, 7), [[2.0, 4.0, 0.3]] * 6]
    np.testing.assert_allclose(boxes[:, 0], expected, rtol=1e-6)
    assert valid[:, 0].tolist() == [True] * 4 + [False] * 2


def test_score_answers_and_prediction_pickle(tmp_path):
    from planning_eval.loaders import load_predictions, write_predictions
    from planning_eval.metrics import score_answers

    gt = GroundTruth(tokens=["a", "b", "c"], traj=np.zeros((3, 6, 2)), mask=np.ones((3, 6, 2)))
    pts = "[(0.00,1.00), (0.00,1.00), (0.00,1.00), (0.00,1.00), (0.00,1.00), (0.00,1.00)]"
    m = score_answers({"a": "Trajectory:\n" + pts, "b": "Trajectory:\n" + pts + "\nbye", "c": "?"}, gt)
    assert m["format_errors"] == 2 and m["lenient"]["format_errors"] == 1
    assert m["l2_per_step"] == pytest.approx([1.0] * 6) and m["lenient"]["n_parsed"] == 2
    write_predictions(tmp_path / "p.pkl", {"a": np.ones((6, 2)), "b": None})
    assert list(load_predictions(tmp_path / "p.pkl")) == ["a"]


@pytest.mark.parametrize("v,a,kappa", [(10.0, 0.5, 0.04), (6.0, 0.0, -0.1), (4.0, -4.0, 0.0), (0.0, 1.0, 0.0)])
def test_prompt_physics_integrates_the_printed_ego_state(v, a, kappa):
    """The prompt's speed, CAN-bus acceleration and yaw rate (printed exactly here), integrated
    against the closed form of constant acceleration (clipped at a stop) on a constant-curvature arc."""
    from planning_eval import baselines, synthetic
    from planning_eval.prompt import render_user_message

    frames = synthetic.generate_frames(1, 3, max_objects=2)
    rec = dict(frames.records[frames.tokens[0]])
    rec["gt_ego_lcf_feat"] = np.array([0.0, v, a, v * v * kappa, v * kappa, 4.084, 1.85, v, kappa], np.float32)
    state = baselines.printed_ego_state(render_user_message(rec))
    assert state == pytest.approx({"v": v, "a": a, "v_yaw": v * kappa, "steering": kappa}, abs=1e-6)
    t = np.arange(1, 7) * 0.5
    stop = np.inf if a >= 0 else v / -a
    s = np.where(t < stop, v * t + 0.5 * a * t ** 2, v * stop + 0.5 * a * stop ** 2)
    expected = np.stack([-(1 - np.cos(kappa * s)) / kappa, np.sin(kappa * s) / kappa], -1) if kappa else \
        np.stack([0 * s, s], -1)
    np.testing.assert_allclose(baselines.prompt_physics(rec), expected, atol=2e-3)
    assert "prompt_physics" in baselines.BASELINES


def test_prompt_physics_needs_the_ego_lines():
    from planning_eval import baselines

    with pytest.raises(ValueError, match="no 'v_yaw' line"):
        baselines.printed_ego_state("Ego-States:\n - Can Bus: (0.10,0.00)\n")
