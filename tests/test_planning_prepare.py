"""planning_eval.prepare on a fake GPT-Driver download built from synthetic records: the output equals
what the synthetic writer produces, links are links, messages files are compared, and bad input gives
errors that name the file, token and field."""
import json
import os
import pickle
import shutil

import numpy as np
import pytest

from planning_eval import DataFormatError, load_ground_truth, load_messages, load_split
from planning_eval.prepare import GT_FILES, main, prepare
from planning_eval.synthetic import write_dataset


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """The synthetic writer's full output: the reference for what prepare must produce."""
    out = tmp_path_factory.mktemp("synthetic")
    write_dataset(out, num_train=10, num_val=7, seed=5)
    return out


def fake_download(src, dst, *, gt_layout="gt"):
    """The files a GPT-Driver user has (no JSONL, no object boxes), gt/ or at the top level."""
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("cached_nuscenes_info.pkl", "split.json"):
        shutil.copy(src / name, dst / name)
    gt = dst / "gt" if gt_layout == "gt" else dst
    gt.mkdir(exist_ok=True)
    for name in GT_FILES:
        shutil.copy(src / "gt" / name, gt / name)
    return dst


def rewrite_pickle(path, edit):
    with open(path, "rb") as f:
        data = pickle.load(f)
    edit(data)
    with open(path, "wb") as f:
        pickle.dump(data, f)


def test_output_equals_synthetic_writer(synthetic, tmp_path):
    src = fake_download(synthetic, tmp_path / "download")
    out = tmp_path / "out"
    s = prepare(src, out, verbose=False)
    split = load_split(synthetic / "split.json")
    for name in ("train", "val"):
        assert (out / f"{name}.json").read_bytes() == (synthetic / f"{name}.json").read_bytes()
        rows = load_messages(out / f"{name}.json")
        assert [r["token"] for r in rows] == split[name]
    # the pickles are hard links to the inputs, not rewritten
    for name in ("cached_nuscenes_info.pkl", "split.json", "gt/gt_traj.pkl", "gt/vad_gt_seg.pkl"):
        assert os.path.samefile(out / name, src / name), name
        assert s["files"][name] == "link"
    ref, got = load_ground_truth(synthetic / "gt"), load_ground_truth(out / "gt")
    assert got.tokens == ref.tokens == split["val"]
    for attr in ("traj", "mask", "seg_vehicle", "seg_vehicle_pedestrian"):
        np.testing.assert_array_equal(getattr(got, attr), getattr(ref, attr))
    # object boxes from the records match the generator's own boxes on every valid step
    m = got.boxes.shape[2]
    np.testing.assert_array_equal(got.box_valid, ref.box_valid[:, :, :m])
    assert not ref.box_valid[:, :, m:].any()
    v = got.box_valid
    np.testing.assert_allclose(got.boxes[v], ref.boxes[:, :, :m][v], atol=1e-4)
    # summary
    assert s["frames"] == {"train": 10, "val": 7, "val_all": 7}
    assert len(s["warnings"]) == 3 and "23388" in s["warnings"][0]
    assert s["format_problems"] == dict.fromkeys(s["format_problems"], 0)
    assert sum(c for _, c in s["meta_actions"]) <= 17 and len(s["meta_actions"]) <= 10
    recs = pickle.loads((synthetic / "cached_nuscenes_info.pkl").read_bytes())
    assert s["objects"]["total"] == sum(len(recs[t]["gt_names"]) for t in split["train"] + split["val"])
    # a rerun over the same output works, with no count warnings when the counts are as expected
    s2 = prepare(src, out, expected={"train": 10, "val": 7}, verbose=False)
    assert s2["warnings"] == [] and s2["files"]["split.json"] == "same"


def test_top_level_gt_explicit_gt_and_cli(synthetic, tmp_path, capsys):
    src = fake_download(synthetic, tmp_path / "flat", gt_layout="top")
    s = main(["--gpt-driver", str(src), "--out", str(tmp_path / "o1"), "--copy"])
    printed = capsys.readouterr()
    assert "val" in printed.out and "format problems" in printed.out and "WARNING" in printed.err
    assert s["gt_source"] == str(src)
    assert not os.path.samefile(tmp_path / "o1" / "gt" / "gt_traj.pkl", src / "gt_traj.pkl")
    assert (tmp_path / "o1" / "gt" / "gt_traj.pkl").read_bytes() == (src / "gt_traj.pkl").read_bytes()
    # an explicit --gt folder elsewhere
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("cached_nuscenes_info.pkl", "split.json"):
        shutil.copy(src / name, bare / name)
    with pytest.raises(FileNotFoundError, match="gt_traj.pkl"):
        prepare(bare, tmp_path / "o2", verbose=False)
    s = prepare(bare, tmp_path / "o2", gt_dir=src, verbose=False, check_segmentation=False)
    assert load_ground_truth(tmp_path / "o2" / "gt").tokens == load_split(src / "split.json")["val"]


def test_messages_file_comparison(synthetic, tmp_path):
    src = fake_download(synthetic, tmp_path / "download")
    rows = [json.loads(line) for line in (synthetic / "train.json").read_text().splitlines()]
    no_token = tmp_path / "gpt_driver_train.json"  # GPT-Driver's own file: no token field
    with open(no_token, "w") as f:
        for i, r in enumerate(rows):
            msgs = r["messages"]
            if i == 3:
                msgs[2]["content"] = msgs[2]["content"].replace("Meta Action:", "Meta action:")
            f.write(json.dumps({"messages": msgs}) + "\n")
    m = prepare(src, tmp_path / "out", messages=no_token, verbose=False)["messages"]
    assert m["lines"] == 10 and m["compared"] == 10 and m["differ"] == 1 and m["unmatched"] == 0
    assert m["first_difference"].startswith("line 4") and "Meta action" in m["first_difference"]
    assert "train" in m["matched_by"]
    with_token = tmp_path / "tokens.json"  # by token: an unknown token is unmatched, not an error
    rows[0]["token"] = "f" * 32
    with_token.write_text("".join(json.dumps(r) + "\n" for r in rows))
    m = prepare(src, tmp_path / "out", messages=with_token, verbose=False)["messages"]
    assert m["matched_by"] == "token" and m["unmatched"] == 1 and m["differ"] == 1  # line 4 still edited


def test_errors_name_file_token_and_field(synthetic, tmp_path):
    split = load_split(synthetic / "split.json")
    tok = split["val"][2]

    src = fake_download(synthetic, tmp_path / "missing_token")
    rewrite_pickle(src / "cached_nuscenes_info.pkl", lambda d: d.pop(tok))
    with pytest.raises(DataFormatError,
                       match=rf"split.json: token {tok} of field 'val' is missing from .*cached_nuscenes_info.pkl"):
        prepare(src, tmp_path / "o", verbose=False)

    src = fake_download(synthetic, tmp_path / "missing_field")
    rewrite_pickle(src / "cached_nuscenes_info.pkl", lambda d: d[tok].pop("gt_ego_lcf_feat"))
    with pytest.raises(DataFormatError,
                       match=rf"cached_nuscenes_info.pkl: token {tok}: missing field 'gt_ego_lcf_feat'"):
        prepare(src, tmp_path / "o", verbose=False)

    src = fake_download(synthetic, tmp_path / "bad_shape")
    rewrite_pickle(src / "cached_nuscenes_info.pkl", lambda d: d[tok].update(gt_ego_fut_trajs=np.zeros((6, 2))))
    with pytest.raises(DataFormatError, match=rf"token {tok}: field 'gt_ego_fut_trajs' has shape"):
        prepare(src, tmp_path / "o", verbose=False)

    def undefined_action(d):  # leaves the 2 m corridor, ends at x == 0: no meta action exists
        fut = d[tok]["gt_ego_fut_trajs"]
        fut[:, 1] = np.arange(7) * 3.0
        fut[:, 0] = [0, 1, 2.5, 3, 2, 1, 0]
        d[tok]["gt_ego_fut_diff"] = np.diff(fut, axis=0)

    src = fake_download(synthetic, tmp_path / "unrenderable")
    rewrite_pickle(src / "cached_nuscenes_info.pkl", undefined_action)
    with pytest.raises(DataFormatError, match=rf"token {tok}: cannot render"):
        prepare(src, tmp_path / "o", verbose=False)

    src = fake_download(synthetic, tmp_path / "gt_token")
    rewrite_pickle(src / "gt" / "gt_traj_mask.pkl", lambda d: d.pop(tok))
    with pytest.raises(DataFormatError, match=rf"gt_traj_mask.pkl: token {tok} missing"):
        prepare(src, tmp_path / "o", verbose=False)

    src = fake_download(synthetic, tmp_path / "same_out")
    with pytest.raises(ValueError, match="GPT-Driver folder itself"):
        prepare(src, src, verbose=False)

    src = fake_download(synthetic, tmp_path / "no_split")
    (src / "split.json").unlink()
    with pytest.raises(FileNotFoundError, match="split.json"):
        prepare(src, tmp_path / "o", verbose=False)
    src = fake_download(synthetic, tmp_path / "no_vad")
    (src / "gt" / "vad_gt_seg.pkl").unlink()
    with pytest.raises(FileNotFoundError, match="vad_gt_seg.pkl"):
        prepare(src, tmp_path / "o", verbose=False)


def test_reported_problems_do_not_fail(synthetic, tmp_path):
    src = fake_download(synthetic, tmp_path / "download")
    tok = load_split(src / "split.json")["val"][0]
    rewrite_pickle(src / "gt" / "gt_traj.pkl", lambda d: d[tok].__iadd__(0.5))
    s = prepare(src, tmp_path / "out", verbose=False)
    assert s["format_problems"]["gt_traj_vs_record"] == 1
    assert tok in s["format_problem_examples"]["gt_traj_vs_record"]


def test_summary_counts_match_the_renderer(synthetic, tmp_path):
    from collections import Counter

    from planning_eval import meta_action, notable_objects
    from planning_eval.prompt import object_tracks

    s = prepare(fake_download(synthetic, tmp_path / "download"), tmp_path / "out", verbose=False)
    split = load_split(synthetic / "split.json")
    recs = pickle.loads((synthetic / "cached_nuscenes_info.pkl").read_bytes())
    frames = [recs[t] for t in split["train"] + split["val"]]
    assert s["objects"]["in_prompt"] == sum(len(object_tracks(r)) for r in frames)
    assert s["objects"]["notable"] == sum(len(notable_objects(r)) for r in frames) > 0
    counts = Counter(meta_action(r) for r in frames)
    assert s["distinct_meta_actions"] == len(counts)
    assert [c for _, c in s["meta_actions"]] == sorted(counts.values(), reverse=True)[:10]
    assert all(counts[a] == c for a, c in s["meta_actions"])
