"""``eval.py closed-loop`` and the model planner (distill.evaluation.closed_loop) on a tiny checkpoint."""
import json

import pytest

import eval as eval_script
from planning_eval.closed_loop import prompt_messages
from planning_eval.synthetic import episode_first_frame, generate_episodes


def test_closed_loop_cli_with_a_baseline(tmp_path, capsys):
    result = eval_script.main(["closed-loop", "--baseline", "expert", "--episodes", "3", "--duration", "3",
                               "--out", str(tmp_path)])
    agg = result["aggregate"]
    assert agg["collision_rate"] == 0.0 and abs(agg["progress"] - 1.0) < 1e-9 and agg["parse_failures"] == 0
    on_disk = json.loads((tmp_path / "closed_loop.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    assert on_disk["planner"] == {"checkpoint": None, "baseline": "expert"} and on_disk["episodes_source"]["num"] == 3
    assert (tmp_path / "closed_loop.png").stat().st_size > 1000
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["collision_rate"] == 0.0


@pytest.mark.parametrize("argv,match", [
    (["--baseline", "expert", "--episodes", "0"], r"episodes \(--episodes\) must be >= 1"),
])
def test_closed_loop_cli_bad_input(tmp_path, argv, match):
    with pytest.raises(ValueError, match=match):
        eval_script.main(["closed-loop", *argv, "--out", str(tmp_path)])
    with pytest.raises(SystemExit):  # one planner, not both
        eval_script.main(["closed-loop", "--baseline", "expert", "--checkpoint", "x", "--out", str(tmp_path)])


def test_model_planner_drives_and_batches_like_one_episode_at_a_time(tmp_path, sft_teacher_dir):
    from distill.evaluation.closed_loop import ModelPlanner, closed_loop

    planner = ModelPlanner(sft_teacher_dir, max_new_tokens=24, batch_size=4)
    msgs = [prompt_messages(episode_first_frame(ep)) for ep in generate_episodes(3, 1, duration=2.0)]
    together = planner(msgs)
    assert together == [planner([m])[0] for m in msgs]  # lockstep answers = each episode's own
    result = closed_loop(out=tmp_path, checkpoint=sft_teacher_dir, episodes=2, duration=2.0, max_new_tokens=24)
    agg = result["aggregate"]
    # 24 new tokens never reach a trajectory: every call is a counted parse failure, the ego drives on
    assert agg["parse_failures"] == 2 * agg["n_ticks"] and agg["parse_failure_rate"] == 1.0
    assert result["open_loop"]["format_errors"] == 2
    assert (tmp_path / "closed_loop.png").is_file() and (tmp_path / "closed_loop.json").is_file()
