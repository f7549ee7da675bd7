"""planning_eval.floor: the learnable floor's estimate (physics plus the residual of the nearest
fresh frames) beats the prompt's physics alone, uses only what the prompt prints, and is seeded."""
import numpy as np
import pytest

from planning_eval import baselines, floor, synthetic
from planning_eval.metrics import score


@pytest.fixture(scope="module")
def frames():
    return synthetic.generate_frames(96, 7, max_objects=4)


def test_the_floor_estimate_beats_the_physics_and_is_reproducible(frames):
    gt = synthetic.ground_truth(frames)
    est = floor.knn_floor(frames.records, frames.tokens, draws=20_000, k=16, chunk=8_000)
    again = floor.knn_floor(frames.records, frames.tokens, draws=20_000, k=16, chunk=8_000)
    assert all(np.array_equal(est[t], again[t]) for t in frames.tokens)
    phys = baselines.predict("prompt_physics", frames.records, frames.tokens)
    l2_floor = score(est, gt)["stp3"]["l2"]["avg"]
    l2_phys = score(phys, gt)["stp3"]["l2"]["avg"]
    assert l2_floor < 0.9 * l2_phys, (l2_floor, l2_phys)


def test_features_are_what_the_prompt_prints(frames):
    feats, goal, phys = floor.printed_features(frames.records, frames.tokens[:3])
    assert feats.shape == (3, 9 + 8) and np.array_equal(feats, np.round(feats, 2))
    for i, t in enumerate(frames.tokens[:3]):
        np.testing.assert_allclose(phys[i], baselines.prompt_physics(frames.records[t]), atol=1e-9)
        assert goal[i] == int(np.argmax(frames.records[t]["gt_ego_fut_cmd"]))


def test_bad_arguments(frames):
    with pytest.raises(ValueError, match="draws >= k >= 1"):
        floor.knn_floor(frames.records, frames.tokens, draws=4, k=8)
