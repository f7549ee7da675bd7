"""Reliability of what planning_eval loads and scores: the restricted unpickler (a malicious pickle is
refused before it runs, pickles of the real layouts load), inputs that must not be scored (wrong
shapes, unknown or duplicate keys, a NaN ground truth), non-finite predictions as format errors, and
strict JSON out; ``eval.py score`` end to end on a table of bad inputs."""
import collections
import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import eval as eval_script
from planning_eval import DataFormatError, load_ground_truth, load_info, load_predictions, write_predictions
from planning_eval.loaders import (
    GroundTruth,
    UnsafePickleError,
    load_pickle,
    loads_pickle,
    write_json,
    write_jsonl,
    write_pickle,
)
from planning_eval.metrics import score
from planning_eval.synthetic import write_dataset

ROOT = Path(__file__).resolve().parents[1]


def strict_json(text: str):
    """json.loads that refuses NaN / Infinity (Python's json accepts them by default)."""
    def refuse(name):
        raise ValueError(f"non-strict JSON constant {name}")
    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic")
    write_dataset(out, num_train=2, num_val=4, seed=21)
    return out


@pytest.fixture(scope="module")
def val(ds):
    return list(pickle.loads((ds / "gt" / "gt_traj.pkl").read_bytes()))


# ----------------------------------------------------------------------------- restricted unpickling
class _System:
    """Unpickling calls os.system(command): creates the marker file when it runs."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


class _Open:
    """Unpickling opens (creates) the marker file for writing."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


class _Eval:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return eval, (f"open({self.marker!r}, 'w')",)


@pytest.mark.parametrize("payload", [_System, _Open, _Eval])
def test_the_payloads_do_run_under_plain_pickle(tmp_path, payload):
    """The control: what the restricted unpickler refuses below really has a side effect."""
    marker = tmp_path / "pwned"
    result = pickle.loads(pickle.dumps(payload(marker)))
    if hasattr(result, "close"):
        result.close()
    assert marker.exists()


@pytest.mark.parametrize("protocol", [0, 2, pickle.HIGHEST_PROTOCOL])
@pytest.mark.parametrize("payload,refused", [(_System, "system"), (_Open, "open"), (_Eval, "builtins.eval")])
@pytest.mark.parametrize("wrap", ["bare", "in_dict", "in_object_array"])
def test_malicious_pickle_refused_before_it_runs(tmp_path, payload, refused, wrap, protocol):
    marker = tmp_path / "pwned"
    evil = payload(marker)
    obj = {"bare": lambda: evil,
           "in_dict": lambda: {"a" * 32: np.zeros((1, 6, 2), np.float32), "b" * 32: [evil]},
           "in_object_array": lambda: np.array([evil, 1], dtype=object)}[wrap]()
    path = tmp_path / "pred.pkl"
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    assert not marker.exists()
    for load in (load_pickle, load_predictions, load_info):
        with pytest.raises(UnsafePickleError, match=rf"pred.pkl: refuses to unpickle \S*{refused} \(only numpy arrays "
                                                    r"and builtin containers are allowed\)"):
            load(path)
    assert not marker.exists()
    assert issubclass(UnsafePickleError, DataFormatError) and issubclass(UnsafePickleError, ValueError)


def test_malicious_ground_truth_refused(tmp_path, ds):
    marker = tmp_path / "pwned"
    d = tmp_path / "gt"
    shutil.copytree(ds / "gt", d)
    for name in ("gt_traj.pkl", "vad_gt_seg.pkl", "object_boxes.pkl"):
        good = (d / name).read_bytes()
        (d / name).write_bytes(pickle.dumps({"x": _System(marker)}))
        with pytest.raises(UnsafePickleError, match=rf"{name}: refuses to unpickle"):
            load_ground_truth(d)
        (d / name).write_bytes(good)
    with pytest.raises(UnsafePickleError, match="refuses to unpickle collections.Counter"):
        loads_pickle(pickle.dumps(collections.Counter("ab")), "counter.pkl")  # a class outside the list
    assert not marker.exists()
    load_ground_truth(d)  # restored


def test_prepare_refuses_a_malicious_info_pickle(tmp_path, ds):
    from planning_eval.prepare import prepare

    src = tmp_path / "download"
    shutil.copytree(ds, src)
    marker = tmp_path / "pwned"
    (src / "cached_nuscenes_info.pkl").write_bytes(pickle.dumps({"a" * 32: {"gt_boxes": _System(marker)}}))
    with pytest.raises(UnsafePickleError, match=r"cached_nuscenes_info.pkl: refuses to unpickle \S*system"):
        prepare(src, tmp_path / "out", verbose=False)
    assert not marker.exists()


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_real_shaped_pickles_load_as_before(protocol):
    six = np.arange(12, dtype=np.float32).reshape(1, 6, 2)
    obj = {
        "gt_traj": {"a" * 32: six, "b" * 32: np.vstack([np.zeros((1, 2)), six[0]])[None]},  # (1,6,2), (1,7,2)
        "record": {"gt_names": np.array(["car", "human.pedestrian.adult"]), "gt_boxes": np.zeros((2, 9), np.float32),
                   "gt_ego_fut_cmd": np.array([0.0, 0.0, 1.0]), "token": "c" * 32, "frame": 7},
        "grid": np.asfortranarray(np.zeros((1, 6, 200, 200), np.uint8)),  # protocol 5 _frombuffer
        "names_object": np.array(["car", "truck"], dtype=object),
        "scalars": [np.float32(1.5), np.float64(2.0), np.int64(3), np.bool_(True), np.str_("x"), 1j, None, True],
        "containers": (collections.OrderedDict(a=1), {1, 2}, frozenset([3]), b"raw", bytearray(b"ba")),
        "structured": np.zeros(2, dtype=[("x", "<f4"), ("valid", "?")]),
    }
    got = loads_pickle(pickle.dumps(obj, protocol=protocol))
    assert got["record"]["token"] == "c" * 32
    assert got["record"]["gt_names"].tolist() == ["car", "human.pedestrian.adult"]
    assert got["record"]["gt_names"].dtype.kind == "U" and got["gt_traj"]["a" * 32].dtype == np.float32
    np.testing.assert_array_equal(got["gt_traj"]["b" * 32][0, 1:], six[0])
    assert got["grid"].shape == (1, 6, 200, 200) and got["names_object"].tolist() == ["car", "truck"]
    assert got["scalars"] == obj["scalars"] and got["containers"] == obj["containers"]
    assert got["structured"].dtype == obj["structured"].dtype


def test_numpy1_pickles_load():
    """Files written by numpy 1.x name numpy.core.* (numpy 2.x writes numpy._core.*)."""
    data = pickle.dumps({"t": np.ones((1, 6, 2), np.float32), "s": np.float32(2.0)}, protocol=2)
    old = data.replace(b"numpy._core.", b"numpy.core.")
    assert b"numpy.core.multiarray" in old and b"numpy._core" not in old
    got = loads_pickle(old)
    assert got["t"].shape == (1, 6, 2) and got["s"] == 2.0


def test_writers_load_back(tmp_path, ds):
    preds = {"a" * 32: np.arange(12.0).reshape(6, 2), "b" * 32: None, "c" * 32: np.arange(14.0).reshape(7, 2)}
    write_predictions(tmp_path / "p.pkl", preds)
    back = load_predictions(tmp_path / "p.pkl")
    assert list(back) == ["a" * 32, "c" * 32]
    np.testing.assert_array_equal(back["c" * 32], np.arange(2.0, 14.0).reshape(6, 2))
    with pytest.raises(DataFormatError, match=r"p.pkl: token b+: shape \(2, 6\)"):
        write_predictions(tmp_path / "p.pkl", {"b" * 32: np.zeros((2, 6))})
    records = load_info(ds / "cached_nuscenes_info.pkl")  # written by write_pickle (synthetic)
    write_pickle(tmp_path / "info.pkl", records)
    assert set(load_info(tmp_path / "info.pkl")) == set(records)
    assert load_ground_truth(ds / "gt").boxes is not None  # every synthetic gt/ file loads


def test_planning_eval_imports_no_torch():
    code = ("import sys, planning_eval, planning_eval.commands, planning_eval.metrics, planning_eval.prepare; "
            "bad = [m for m in ('torch', 'distill', 'rollout') if m in sys.modules]; print(bad); sys.exit(bool(bad))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


# ----------------------------------------------------------------------------- scoring refuses nonsense
def _gt(n=2):
    return GroundTruth(tokens=[f"t{i}" for i in range(n)], traj=np.zeros((n, 6, 2)), mask=np.ones((n, 6, 2)))


def test_score_refuses_wrong_shapes_unknown_keys_and_nan_gt():
    gt = _gt(3)
    ok = np.ones((6, 2))
    with pytest.raises(DataFormatError, match=r"predictions: 2 prediction\(s\) not a \(6,2\) array of numbers: "
                                              r"'t0' \(shape \(2, 6\)\), 't2' \(shape \(12,\)\)"):
        score({"t0": ok.T, "t1": ok, "t2": ok.ravel()}, gt)
    with pytest.raises(DataFormatError, match=r"pred.pkl: 1 prediction\(s\) not a \(6,2\).*'t1' \(str"):
        score({"t1": "(0, 1)"}, gt, source="pred.pkl")
    with pytest.raises(DataFormatError, match=r"pred.pkl: 7 key\(s\) match no ground-truth frame: 'u0', 'u1', 'u2', "
                                              r"'u3', 'u4', \.\.\. \(7 in all\)"):
        score({**{f"u{i}": ok for i in range(7)}, "t0": ok}, gt, source="pred.pkl")
    with pytest.raises(DataFormatError, match="'t0_trajectory'"):  # the pickle spelling is load_predictions' job
        score({"t0_trajectory": ok}, gt)
    gt.traj[1, 2, 0] = np.nan
    gt.traj[2, 0, 1] = np.inf
    with pytest.raises(DataFormatError, match=r"ground truth: NaN or inf in the trajectory of 2 token\(s\): t1, t2"):
        score({"t0": ok}, gt)
    assert score({"t0": ok}, gt, tokens=["t0"])["n_parsed"] == 1  # only the scored frames are checked
    gt = _gt(1)
    gt.mask[0, 0, 0] = np.nan
    with pytest.raises(DataFormatError, match=r"mask not finite in \[0, 1\] of 1 token\(s\): t0"):
        score({}, gt)


def test_non_finite_prediction_is_a_format_error():
    gt = _gt(4)
    nan, inf, far = np.ones((6, 2)), np.ones((6, 2)), np.ones((6, 2))
    nan[5, 1], inf[0, 0], far[3] = np.nan, -np.inf, (1.7e308, -1.7e308)
    m = score({"t0": np.ones((6, 2)), "t1": nan, "t2": inf, "t3": far}, gt)
    assert (m["n_parsed"], m["format_errors"], m["format_error_rate"]) == (1, 3, 0.75)
    assert m["l2_per_step"] == pytest.approx([np.sqrt(2)] * 6)
    huge = score({"t0": np.full((6, 2), 1e200)}, gt)  # finite, squares overflow: still a finite L2
    assert huge["n_parsed"] == 1 and huge["l2_per_step"] == pytest.approx([np.sqrt(2) * 1e200] * 6)
    for metrics in (m, huge, score({}, gt)):
        assert strict_json(json.dumps(metrics, allow_nan=False)) == metrics


def test_strict_json_writers(tmp_path):
    with pytest.raises(ValueError, match=r"m.json: refuses to write a NaN or inf float at stp3.l2.avg"):
        write_json(tmp_path / "m.json", {"n": 1, "stp3": {"l2": {"avg": float("nan")}}})
    with pytest.raises(ValueError, match=r"rows.jsonl: refuses to write a NaN or inf float at line 2: x\[1\]"):
        write_jsonl(tmp_path / "rows.jsonl", [{"x": [1.0]}, {"x": [0.0, float("inf")]}])
    assert not list(tmp_path.iterdir())  # nothing half-written
    write_json(tmp_path / "m.json", {"a": None, "b": [1.5]})
    assert strict_json((tmp_path / "m.json").read_text()) == {"a": None, "b": [1.5]}


def test_ground_truth_shapes(tmp_path, ds, val):
    d = tmp_path / "gt"
    shutil.copytree(ds / "gt", d)
    trajs = pickle.loads((d / "gt_traj.pkl").read_bytes())
    ref = load_ground_truth(d, segmentation=False)
    # documented layouts: (1,6,2), (1,7,2) with t=0 first; masks (1,6,2)
    seven = {t: np.concatenate([np.zeros((1, 1, 2), np.float32), a], axis=1) for t, a in trajs.items()}
    pickle.dump(seven, open(d / "gt_traj.pkl", "wb"))
    np.testing.assert_array_equal(load_ground_truth(d, segmentation=False).traj, ref.traj)
    for bad in (trajs[val[1]].transpose(0, 2, 1), trajs[val[1]][0].T, np.zeros((1, 12), np.float32)):
        pickle.dump({**trajs, val[1]: bad}, open(d / "gt_traj.pkl", "wb"))
        with pytest.raises(DataFormatError, match=rf"gt_traj.pkl: token {val[1]}: shape"):
            load_ground_truth(d, segmentation=False)
    for value in (np.nan, np.inf):
        broken = {t: a.copy() for t, a in trajs.items()}
        broken[val[2]][0, 4, 0] = value
        pickle.dump(broken, open(d / "gt_traj.pkl", "wb"))
        with pytest.raises(DataFormatError,
                           match=rf"gt_traj.pkl: NaN or inf in the trajectory of 1 token\(s\): {val[2]}"):
            load_ground_truth(d, segmentation=False)


def test_prediction_pickle_duplicates_and_shapes(tmp_path):
    p = tmp_path / "pred.pkl"
    ok = np.ones((6, 2))
    pickle.dump({"a": ok, "a_trajectory": ok, "b": ok, "b_trajectory": None}, open(p, "wb"))
    with pytest.raises(DataFormatError, match=r"pred.pkl: 2 frame\(s\) predicted twice .*keys 'a' and 'a_trajectory', "
                                              r"'b' and 'b_trajectory'"):
        load_predictions(p)
    pickle.dump({f"k{i}": np.ones((2, 6)) for i in range(8)} | {"s": "text", "r": [[1, 2], [3]]}, open(p, "wb"))
    with pytest.raises(DataFormatError, match=r"pred.pkl: wrong prediction shape for 10 key\(s\) .*'k0' \(shape "
                                              r"\(2, 6\)\), 'k1' .*\(10 in all\)"):
        load_predictions(p)
    pickle.dump({"s": np.array(["1"] * 12), "b": np.ones((6, 2), bool)}, open(p, "wb"))
    with pytest.raises(DataFormatError, match=r"'s' \(dtype <U1, shape \(12,\)\), 'b' \(dtype bool"):
        load_predictions(p)


# ----------------------------------------------------------------------------- eval.py score end to end
def _case(tmp_path, ds, val, kind):
    """The prediction pickle of a bad-input case and the gt folder to score it against."""
    gt_dir = ds / "gt"
    if kind == "nan_gt":
        gt_dir = tmp_path / "gt"
        shutil.copytree(ds / "gt", gt_dir)
        trajs = pickle.loads((gt_dir / "gt_traj.pkl").read_bytes())
        trajs[val[3]] = trajs[val[3]].copy()
        trajs[val[3]][0, 0, 1] = np.nan
        pickle.dump(trajs, open(gt_dir / "gt_traj.pkl", "wb"))
    ok = {t: np.full((6, 2), 0.5) for t in val}
    obj = {
        "malicious": lambda: {val[0]: _System(tmp_path / "pwned")},
        "transposed": lambda: {**ok, val[1]: np.ones((2, 6))},
        "unknown_key": lambda: {**ok, "f" * 32: np.ones((6, 2))},
        "duplicate_key": lambda: {**ok, val[2] + "_trajectory": np.ones((6, 2))},
        "nan_gt": lambda: ok,
        "non_finite": lambda: {**ok, val[0]: np.full((6, 2), np.nan), val[1]: np.full((6, 2), np.inf)},
    }[kind]()
    path = tmp_path / f"{kind}.pkl"
    path.write_bytes(pickle.dumps(obj))
    return path, gt_dir


@pytest.mark.parametrize("kind,error", [
    ("malicious", r"malicious.pkl: refuses to unpickle \S*system \(only numpy arrays and builtin containers"),
    ("transposed", r"transposed.pkl: wrong prediction shape for 1 key\(s\) .*'{v1}' \(shape \(2, 6\)\)"),
    ("unknown_key", r"unknown_key.pkl: 1 key\(s\) match no ground-truth frame: 'f{{32}}'"),
    ("duplicate_key", r"duplicate_key.pkl: 1 frame\(s\) predicted twice .*'{v2}' and '{v2}_trajectory'"),
    ("nan_gt", r"gt_traj.pkl: NaN or inf in the trajectory of 1 token\(s\): {v3}"),
    ("non_finite", None),
])
def test_eval_score_bad_inputs(tmp_path, ds, val, kind, error, capsys):
    pred, gt_dir = _case(tmp_path, ds, val, kind)
    out = tmp_path / "metrics.json"
    argv = ["score", "--pred", str(pred), "--gt", str(gt_dir), "--out", str(out)]
    if error is not None:
        with pytest.raises(DataFormatError, match=error.format(v1=val[1], v2=val[2], v3=val[3])):
            eval_script.main(argv)
        assert not out.exists() and not (tmp_path / "pwned").exists()
        return
    m = eval_script.main(argv)
    assert (m["n_frames"], m["n_parsed"], m["format_errors"], m["format_error_rate"]) == (4, 2, 2, 0.5)
    assert m["l2_per_step"] is not None and "| non_finite | 2/4 |" in capsys.readouterr().out
    written = strict_json(out.read_text())
    assert written["format_errors"] == 2 and written["source"] == str(pred)


def test_eval_score_metrics_json_is_strict_when_nothing_parses(tmp_path, ds, val):
    pred = tmp_path / "none.pkl"
    pickle.dump({t: np.full((6, 2), np.nan) for t in val}, open(pred, "wb"))
    out = tmp_path / "metrics.json"
    eval_script.main(["score", "--pred", str(pred), "--gt", str(ds / "gt"), "--out", str(out)])
    text = out.read_text()
    m = strict_json(text)
    assert m["n_parsed"] == 0 and m["l2_per_step"] is None and m["stp3"]["l2"] is None
    assert "NaN" not in text and "Infinity" not in text


def test_eval_score_help_names_the_restriction(capsys):
    with pytest.raises(SystemExit):
        eval_script.main(["score", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "restricted unpickler" in text and "only numpy arrays and builtin containers" in text


def test_a_full_disk_while_writing_an_output_names_it_and_keeps_the_old_file(tmp_path, monkeypatch):
    import errno

    from planning_eval import loaders

    dest = tmp_path / "metrics.json"
    loaders.write_json(dest, {"a": 1})

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(os, "chmod", full)  # inside the write, after the data went to the temp file
    with pytest.raises(OSError, match=r"no space left on the device while writing .*metrics.json; nothing there "
                                      r"was replaced"):
        loaders.write_json(dest, {"a": 2})
    assert dest.read_text().strip() == '{"a": 1}' and sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


def test_outputs_follow_the_umask(tmp_path):
    import os

    from planning_eval import loaders

    old = os.umask(0o027)
    try:
        loaders.write_json(tmp_path / "m.json", {"a": 1})
    finally:
        os.umask(old)
    assert (os.stat(tmp_path / "m.json").st_mode & 0o777) == 0o640
