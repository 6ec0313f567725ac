"""Policy evaluation: success, stability, affordance distance across conditions, masses and scales."""

from __future__ import annotations

import json
import math

import pytest

from grabdata.errors import InputError
from grabdata.sim.evaluate import evaluate_policy

METRICS = {"episodes", "success_rate", "stability_rate", "stable_given_success", "lifted_rate",
           "affordance_distance", "affordance_distance_success", "return_mean", "length_mean"}


def test_evaluation_is_deterministic_for_a_seed_and_json_able():
    a = evaluate_policy("scripted", ["mug"], episodes=1, seed=0, conditions=("clean", "noisy"))
    b = evaluate_policy("scripted", "mug", episodes=1, seed=0, conditions=("clean", "noisy"))
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    doc = json.loads(json.dumps(a))
    assert {"policy", "seed", "episodes", "objects", "conditions", "masses", "scales", "cells", "by_condition", "overall"} <= set(doc)
    assert [(c["object"], c["condition"]) for c in doc["cells"]] == [("mug", "clean"), ("mug", "noisy")]
    for cell in doc["cells"]:
        assert METRICS <= set(cell)
        assert 0.0 <= cell["success_rate"] <= 1.0 and 0.0 <= cell["stability_rate"] <= cell["success_rate"]
        assert 0.0 <= cell["affordance_distance"] < 0.5  # metres
        assert cell["length_mean"] == 200
    # The scripted grasp lifts the mug in the clean condition (ENV's baseline), and holds it through the pushes.
    clean = doc["by_condition"]["clean"]
    assert clean["success_rate"] == 1.0 and clean["lifted_rate"] == 1.0
    assert doc["overall"]["episodes"] == 2


def test_grid_over_masses_and_scales_and_seeds_differ():
    r = evaluate_policy("random", ["mug"], episodes=1, seed=3, conditions=("clean",), masses=(0.2, 1.0),
                        scales=(0.8, 1.2), stability=False, episode_steps=20, per_episode=True)
    cells = r["cells"]
    assert [(c["mass"], c["scale"]) for c in cells] == [(0.2, 0.8), (0.2, 1.2), (1.0, 0.8), (1.0, 1.2)]
    assert all(c["per_episode"][0]["seed"] == 3 for c in cells)
    assert all(c["success_rate"] == 0.0 for c in cells)  # 20 steps cannot hold 50 grasped steps
    # A bigger object sits differently under the same actions: the distances change with the scale.
    assert cells[0]["affordance_distance"] != cells[1]["affordance_distance"]
    other = evaluate_policy("random", ["mug"], episodes=1, seed=4, conditions=("clean",), masses=(0.2,),
                            scales=(0.8,), stability=False, episode_steps=20)
    assert not math.isclose(other["cells"][0]["return_mean"], cells[0]["return_mean"])


def test_bad_arguments_fail_before_any_episode():
    with pytest.raises(InputError, match="condition"):
        evaluate_policy("scripted", ["mug"], episodes=1, conditions=("windy",))
    with pytest.raises(InputError, match="masses"):
        evaluate_policy("scripted", ["mug"], episodes=1, masses=(-1.0,))
    with pytest.raises(InputError, match="episodes"):
        evaluate_policy("scripted", ["mug"], episodes=0)
    with pytest.raises(InputError, match="policy.pt"):
        evaluate_policy("/nonexistent/checkpoint", ["mug"], episodes=1)


def test_cli_eval_policy_writes_the_json_report(tmp_path):
    from typer.testing import CliRunner

    from grabdata.cli import app

    out = tmp_path / "eval.json"
    res = CliRunner().invoke(app, ["eval", "policy", "random", "--objects", "mug", "--episodes", "1", "--episode-steps", "10",
                                   "--no-stability", "--noisy", "--scales", "1,1.1", "--json", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert [(c["condition"], c["scale"]) for c in doc["cells"]] == [("clean", 1.0), ("clean", 1.1), ("noisy", 1.0), ("noisy", 1.1)]
    bad = CliRunner().invoke(app, ["eval", "policy", str(tmp_path / "nothing"), "--objects", "mug"])
    assert bad.exit_code == 2 and "policy.pt" in bad.output
    bad = CliRunner().invoke(app, ["eval", "policy", "random", "--masses", "heavy"])
    assert bad.exit_code == 2 and "heavy" in bad.output
