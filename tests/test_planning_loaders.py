"""Loaders: round trips of the synthetic files, rejection of malformed input with named errors,
and the eval.py subcommands end to end."""
import json
import pickle
import sys
import types

import numpy as np
import pytest

import eval as eval_script
from planning_eval import (
    DataFormatError,
    load_ground_truth,
    load_info,
    load_messages,
    load_predictions,
    load_split,
    render_messages,
)
from planning_eval.synthetic import write_dataset


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic")
    write_dataset(out, num_train=6, num_val=5, seed=11, num_test=2)
    return out


def test_round_trip(ds):
    records = load_info(ds / "cached_nuscenes_info.pkl")
    split = load_split(ds / "split.json")
    assert [len(split[k]) for k in ("train", "val", "val_all", "test")] == [6, 5, 5, 2]
    for name in ("train", "val", "test"):
        rows = load_messages(ds / f"{name}.json")
        assert [r["token"] for r in rows] == split[name]
        for r in rows:
            assert r["messages"] == render_messages(records[r["token"]])
    gt = load_ground_truth(ds / "gt")
    assert gt.tokens == split["val"]
    for i, t in enumerate(gt.tokens):
        np.testing.assert_array_equal(gt.traj[i], records[t]["gt_ego_fut_trajs"][1:])
    assert gt.seg_vehicle.shape == (5, 6, 200, 25) and gt.boxes.shape[:2] == (5, 6)
    assert load_ground_truth(ds / "gt_test").tokens == split["test"]


def test_messages_without_token(tmp_path):
    p = tmp_path / "train.json"
    p.write_text(json.dumps({"messages": [{"role": "user", "content": "hi"}]}) + "\n\n")
    assert load_messages(p) == [{"token": None, "messages": [{"role": "user", "content": "hi"}]}]


@pytest.mark.parametrize("line,field", [
    ("{not json", "invalid JSON"),
    ('{"token": "a"}', "'messages'"),
    ('{"messages": [{"role": "user"}]}', "messages\\[0\\]"),
    ('{"messages": []}', "'messages'"),
    ('{"messages": [{"role": "user", "content": "x"}], "token": 5}', "'token'"),
])
def test_bad_jsonl_names_line_and_field(tmp_path, line, field):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"messages": [{"role": "user", "content": "ok"}]}) + "\n" + line + "\n")
    with pytest.raises(DataFormatError, match=rf"bad.json: line 2: .*{field}"):
        load_messages(p)


def _bad_info(tmp_path, ds, mutate):
    records = pickle.load(open(ds / "cached_nuscenes_info.pkl", "rb"))
    tok = next(iter(records))
    mutate(records[tok])
    p = tmp_path / "info.pkl"
    pickle.dump(records, open(p, "wb"))
    return p, tok


@pytest.mark.parametrize("mutate,field", [
    (lambda r: r.pop("gt_ego_fut_diff"), "gt_ego_fut_diff"),
    (lambda r: r.__setitem__("gt_ego_his_trajs", np.zeros((4, 2), np.float32)), "gt_ego_his_trajs"),
    (lambda r: r.__setitem__("gt_boxes", np.zeros((len(r["gt_names"]), 5), np.float32)), "gt_boxes"),
    (lambda r: r.__setitem__("gt_agent_fut_masks", np.zeros((len(r["gt_names"]) + 1, 6), np.float32)),
     "gt_agent_fut_masks"),
    (lambda r: r.__setitem__("gt_ego_lcf_feat", np.full(9, np.nan, np.float32)), "gt_ego_lcf_feat"),
])
def test_bad_record_names_token_and_field(tmp_path, ds, mutate, field):
    p, tok = _bad_info(tmp_path, ds, mutate)
    with pytest.raises(DataFormatError, match=rf"info.pkl: token {tok}: .*{field}"):
        load_info(p)


def test_nine_column_boxes_accepted(tmp_path, ds):
    p, tok = _bad_info(tmp_path, ds, lambda r: r.__setitem__("gt_boxes", np.zeros((len(r["gt_names"]), 9), np.float32)))
    assert load_info(p)[tok]["gt_boxes"].shape[1] == 9


def test_bad_split(tmp_path):
    p = tmp_path / "split.json"
    p.write_text(json.dumps({"train": ["a", "b"], "val": ["b"], "val_all": ["b"]}))
    with pytest.raises(DataFormatError, match="share tokens"):
        load_split(p)
    p.write_text(json.dumps({"train": ["a"], "val": ["b"], "val_all": []}))
    with pytest.raises(DataFormatError, match="'val' is not a subset of 'val_all'"):
        load_split(p)
    p.write_text(json.dumps({"train": ["a"]}))
    with pytest.raises(DataFormatError, match="'val'"):
        load_split(p)


def test_predictions_keys_and_shapes(tmp_path):
    p = tmp_path / "pred.pkl"
    six = np.arange(12.0).reshape(6, 2)
    pickle.dump({"a_trajectory": six[None], "b": np.vstack([[0, 0], six]), "c": six.ravel(), "d": None}, open(p, "wb"))
    out = load_predictions(p)
    assert set(out) == {"a", "b", "c", "d"} and out["d"] is None
    for k in "abc":
        np.testing.assert_array_equal(out[k], six)
    pickle.dump({"x": np.zeros((5, 2))}, open(p, "wb"))
    with pytest.raises(DataFormatError,
                       match=r"pred.pkl: wrong prediction shape for 1 key\(s\).*'x' \(shape \(5, 2\)\)"):
        load_predictions(p)


def test_ground_truth_missing_token_and_shape(tmp_path, ds):
    import shutil

    d = tmp_path / "gt"
    shutil.copytree(ds / "gt", d)
    masks = pickle.load(open(d / "gt_traj_mask.pkl", "rb"))
    tok = next(iter(masks))
    masks.pop(tok)
    pickle.dump(masks, open(d / "gt_traj_mask.pkl", "wb"))
    with pytest.raises(DataFormatError, match=rf"gt_traj_mask.pkl: token {tok} missing"):
        load_ground_truth(d, segmentation=False)
    trajs = pickle.load(open(d / "gt_traj.pkl", "rb"))
    trajs[tok] = np.zeros((1, 5, 2))
    pickle.dump(trajs, open(d / "gt_traj.pkl", "wb"))
    with pytest.raises(DataFormatError, match=rf"gt_traj.pkl: token {tok}: shape"):
        load_ground_truth(d, tokens=[tok], segmentation=False)
    (d / "vad_gt_seg.pkl").write_bytes(b"garbage")
    with pytest.raises(DataFormatError, match="vad_gt_seg.pkl: not a readable pickle"):
        load_ground_truth(d, tokens=list(trajs)[1:2])


def test_eval_cli(tmp_path, ds, capsys):
    out = tmp_path / "m.json"
    eval_script.main(["score", "--baseline", "ground_truth", "--data", str(ds), "--out", str(out)])
    m = json.loads(out.read_text())
    assert m["n_parsed"] == 5 and m["l2_per_step"] == [0.0] * 6
    assert all(v == [0.0] * 6 for v in m["collision_per_step"].values()) and len(m["collision_per_step"]) == 3
    assert "| ground_truth | 5/5 |" in capsys.readouterr().out
    records = load_info(ds / "cached_nuscenes_info.pkl")
    split = load_split(ds / "split.json")
    pred = tmp_path / "cv.pkl"
    pickle.dump({t + "_trajectory": records[t]["gt_ego_fut_trajs"][1:] + 1.0 for t in split["val"][:4]},
                open(pred, "wb"))
    m = eval_script.main(["score", "--pred", str(pred), "--gt", str(ds / "gt"), "--out", str(out)])
    assert m["format_errors"] == 1 and m["l2_per_step"] == pytest.approx([np.sqrt(2)] * 6)
    rows = eval_script.main(["compare", "--pred", f"a={pred}", "--pred", f"b={pred}", "--data", str(ds)])
    assert set(rows) == {"a", "b"}
    pytest.importorskip("matplotlib")
    fig = tmp_path / "fig.png"
    res = eval_script.main(["figure", "--data", str(ds), "--auto", "turn", "--pred", f"cv={pred}", "--out", str(fig)])
    assert fig.stat().st_size > 1000 and res["ade"]["cv"] == pytest.approx(np.sqrt(2))


def test_generate_delegates_to_distill(monkeypatch):
    seen = {}
    fake = types.ModuleType("distill.evaluation.evaluate")
    fake.main = lambda **options: seen.setdefault("options", options)
    monkeypatch.setitem(sys.modules, "distill.evaluation.evaluate", fake)
    eval_script.main(["generate", "--checkpoint", "ck", "--data", "d", "--out", "o", "--limit", "3"])
    assert seen["options"] == {"checkpoint": "ck", "data": "d", "split": "val", "out": "o", "max_new_tokens": 512,
                               "batch_size": 16, "limit": 3, "device": None, "cuda_graph": None, "draft": None,
                               "draft_k": 4}
