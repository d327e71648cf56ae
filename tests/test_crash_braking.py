"""``recipes/crash_braking.py``: the ego's speed change grouped by which pedestrians it sees."""
import numpy as np
import pytest
from recipe_utils import load_recipe
from test_model_errors import NoChange

from grader_envs import CrashEnv

crash_braking = load_recipe("crash_braking")


def test_braking_table_groups_every_transition_by_the_pedestrians_the_ego_sees():
    env = CrashEnv(setting="C", split="test", ped_steering=20)
    obs, act, nxt, seen = crash_braking.play(env, 6, seed=1)
    assert obs.shape == nxt.shape == (len(seen), 30) and act.shape == (len(seen), 8)
    rows = crash_braking.braking_table(NoChange(env.node_layout), env.node_layout, obs, act, nxt, seen)
    assert [r["group"] for r in rows] == [g for g, _ in crash_braking.GROUPS]
    assert sum(r["transitions"] for r in rows) == len(seen)
    for r in rows:
        if r["transitions"]:
            assert r["predicted_speed_change"] == pytest.approx(0.0)  # NoChange predicts no change
            assert r["rmse"] >= abs(r["true_speed_change"]) - 1e-6  # RMSE of predicting 0 >= |mean change|
    # the ego brakes whenever it sees a pedestrian: every such step slows it down (or it stands still)
    speed = env.node_layout.state_slices()[env.node_layout.state_names.index("ego_vel")].start
    dv = nxt[:, speed] - obs[:, speed]
    sees = seen.any(1)
    assert sees.any() and (dv[sees] <= 1e-6).all()
    assert (dv[sees] < -0.1).mean() > 0.5
    # on the test split of C both pedestrians are present and both get seen
    assert seen[:, 1].any()


def test_crash_braking_refuses_a_run_of_another_env(tmp_path):
    (tmp_path / "config.yaml").write_text("env:\n  name: Chemistry\n")
    with pytest.raises(SystemExit):
        crash_braking.main([str(tmp_path)])
