"""`slow`: the quick preset really learns on point-robot (make test-slow)."""

from __future__ import annotations

import numpy as np
import pytest

from drat_cli.components import build
from drat_cli.compose import compose
from drat_cli.train import evaluate_checkpoint


def straight_line_return(family, episodes: int = 200, seed: int = 0) -> float:
    """Mean return of the policy that walks straight at full speed to the goal, on test
    tasks from uniform starts (the dense point robot's reward, one trajectory)."""
    rng = np.random.default_rng(seed)
    tasks = rng.choice(family.test_ids, size=episodes)
    s = rng.uniform(-1, 1, size=(episodes, 2))
    goal = family.tasks.goals[tasks]
    total = np.zeros(episodes)
    for _ in range(family.max_path_length):
        a = np.clip((goal - s) / 0.1, -1, 1)
        a = a / np.maximum(np.abs(a).max(-1, keepdims=True), 1.0)
        s2 = family.analytic_step(tasks, s, a)
        total += family.reward(tasks, s, a, s2)
        s = s2
    return float(total.mean())


@pytest.mark.slow
def test_quick_preset_learns_point_robot(cli, tmp_path):
    cfg = compose("point-robot", "pearl", "none", "td", preset="quick")
    comps = build(cfg)
    untrained = comps.base.evaluate("test", 4, np.random.default_rng(1))["mean"]
    oracle = straight_line_return(comps.family)
    assert oracle > untrained + 5  # the references are far apart
    run = tmp_path / "run"
    cli(
        "train",
        "--env",
        "point-robot",
        "--method",
        "pearl",
        "--preset",
        "quick",
        "--quiet",
        "--run-dir",
        run,
    )
    final = evaluate_checkpoint(run / "checkpoints" / "latest.pt", "test", 4, seed=1)["mean"]
    gained = (final - untrained) / (oracle - untrained)
    print(
        f"untrained {untrained:.2f}, straight line {oracle:.2f}, trained {final:.2f}, "
        f"fraction of the way {gained:.2f}"
    )
    assert gained >= 0.5
