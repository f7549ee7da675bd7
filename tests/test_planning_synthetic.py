"""The synthetic generator's invariants: kinematics, goals, no GT collision, coverage, determinism."""
import numpy as np
import pytest

from planning_eval import META_ACTIONS, meta_action, notable_objects
from planning_eval.collision import _START, RESOLUTION, box_corners
from planning_eval.metrics import score
from planning_eval.prompt import object_tracks
from planning_eval.synthetic import generate_frames, ground_truth, rasterize


@pytest.fixture(scope="module")
def frames():
    return generate_frames(800, seed=3)


def test_kinematics(frames):
    for tok, r in frames.records.items():
        assert len(tok) == 32 and int(tok, 16) >= 0
        his, fut = r["gt_ego_his_trajs"], r["gt_ego_fut_trajs"]
        assert his.dtype == np.float32 and fut.dtype == np.float32
        np.testing.assert_array_equal(r["gt_ego_his_diff"], np.diff(his, axis=0))
        np.testing.assert_array_equal(r["gt_ego_fut_diff"], np.diff(fut, axis=0))
        assert np.all(his[-1] == 0) and np.all(fut[0] == 0)
        lcf = r["gt_ego_lcf_feat"]
        assert lcf[5] == np.float32(4.084) and lcf[6] == np.float32(1.85)
        # speed (m/s) against the displacement over the last history / first future half second
        v_his = np.linalg.norm(r["gt_ego_his_diff"][-1]) / 0.5
        v_fut = np.linalg.norm(r["gt_ego_fut_diff"][0]) / 0.5
        assert min(abs(lcf[7] - v_his), abs(lcf[7] - v_fut)) < 1.1
        assert abs(lcf[1] - lcf[7]) < 0.15 and abs(lcf[0]) < 0.15
        final_x = fut[-1, 0]
        goal = "RIGHT" if final_x >= 2 else "LEFT" if final_x <= -2 else "FORWARD"
        assert ["RIGHT", "LEFT", "FORWARD"][int(np.argmax(r["gt_ego_fut_cmd"]))] == goal
        assert r["gt_ego_fut_cmd"].sum() == 1
        assert not (np.any(np.abs(fut[:, 0]) >= 2) and final_x == 0)
        n = len(r["gt_names"])
        assert r["gt_boxes"].shape == (n, 7) and r["gt_agent_fut_trajs"].shape == (n, 12)
        # masked future steps have zero offsets
        off = r["gt_agent_fut_trajs"].reshape(n, 6, 2)
        assert np.all(off[r["gt_agent_fut_masks"] == 0] == 0)


def test_scene_statistics(frames):
    recs = list(frames.records.values())
    kept = np.array([len(object_tracks(r)) for r in recs])
    assert 1 <= np.median(kept) <= 8 and kept.max() >= 10 and (kept == 0).any()
    masks = np.concatenate([r["gt_agent_fut_masks"].ravel() for r in recs])
    assert 0.005 < (masks == 0).mean() < 0.2
    names = {n.split(".")[-1] for r in recs for n in r["gt_names"]}
    assert {"car", "truck", "bus", "pedestrian", "bicycle", "barrier", "traffic_cone"} <= names
    assert any("." in n for r in recs for n in r["gt_names"])  # unmapped classes keep their path
    assert 0.05 < np.mean([bool(notable_objects(r)) for r in recs]) < 0.6
    actions = [meta_action(r) for r in recs]
    assert 0.05 < np.mean([a == "STOP" for a in actions]) < 0.3
    assert 0.05 < np.mean([a.startswith("TURN") for a in actions]) < 0.35


def test_no_gt_collision(frames):
    gt = ground_truth(frames)
    m = score({t: frames.fut[i] for i, t in enumerate(frames.tokens)}, gt)
    assert set(m["gt_collision_steps"]) == {"occupancy_vehicle", "occupancy_vehicle_pedestrian", "box_overlap"}
    assert all(v == [0] * 6 for v in m["gt_collision_steps"].values())
    assert gt.seg_vehicle.any() and (gt.seg_vehicle_pedestrian.sum() > gt.seg_vehicle.sum())


def test_raster_matches_dense_reference(frames):
    rows = np.arange(12)
    veh, vp = rasterize(frames, rows)
    r = np.arange(200)
    cy = r * RESOLUTION + _START  # cell centres: rows along +y, columns along -x
    cx = -(r * RESOLUTION + _START)
    for k, i in enumerate(rows):
        for t in range(7):
            ref_v = np.zeros((200, 200), bool)
            ref_p = np.zeros((200, 200), bool)
            for m in np.nonzero(frames.valid[i, t])[0]:
                g = frames.grid_class[i, m]
                if g == 0:
                    continue
                x, y, w, length, yaw = frames.boxes[i, t, m].astype(np.float64)
                px, py = cx[None, :] - x, cy[:, None] - y
                u = px * np.cos(yaw) + py * np.sin(yaw)
                v = -px * np.sin(yaw) + py * np.cos(yaw)
                inside = (np.abs(u) <= w / 2) & (np.abs(v) <= length / 2)
                ref_p |= inside
                if g == 1:
                    ref_v |= inside
            np.testing.assert_array_equal(np.unpackbits(veh[k, t], axis=-1).astype(bool), ref_v)
            np.testing.assert_array_equal(np.unpackbits(vp[k, t], axis=-1).astype(bool), ref_p)
    assert box_corners(frames.boxes[0, 0, :1]).shape == (1, 4, 2)


def test_every_meta_action_reachable():
    sweep = generate_frames(6000, seed=0, max_objects=1)
    assert {meta_action(r) for r in sweep.records.values()} == set(META_ACTIONS)


def test_deterministic():
    a, b, c = generate_frames(40, seed=9), generate_frames(40, seed=9), generate_frames(40, seed=10)
    assert a.tokens == b.tokens and not set(a.tokens) & set(c.tokens)
    for t in a.tokens:
        for k, v in a.records[t].items():
            np.testing.assert_array_equal(v, b.records[t][k])
    np.testing.assert_array_equal(a.boxes, b.boxes)


def test_episode_road_tiles_leave_the_first_frames_unchanged():
    """Road tiles (generate_episodes) are drawn after everything else: the first frames, the ego and
    the t = 0 objects are those of road_tiles=False; the tiles lie outside the annotation range at t = 0,
    carry no lead vehicle, and are laid along the expert route."""
    from planning_eval.prompt import render_messages
    from planning_eval.synthetic import ANNOTATION_RANGE, episode_first_frame, generate_episodes

    tiled, plain = generate_episodes(12, seed=3), generate_episodes(12, seed=3, road_tiles=False)
    extra = 0
    for a, b in zip(tiled, plain):
        np.testing.assert_array_equal(a.ego_xy, b.ego_xy)
        fa, fb = episode_first_frame(a), episode_first_frame(b)
        assert render_messages(fa) == render_messages(fb)
        for k in fb:
            np.testing.assert_array_equal(fa[k], fb[k])
        tile = a.obj_tile != 0
        extra += tile.sum()
        assert np.all(np.abs(a.obj_xy[tile, a.i0]).max(-1) > ANNOTATION_RANGE)
        assert set(np.unique(a.obj_tile[tile])) <= {-1, 1, 2, 3, 4}
    assert extra > 12 * 20  # about 40 more objects per episode
