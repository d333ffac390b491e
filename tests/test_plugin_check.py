"""`drat check` and the same checks in `drat train`, on a throwaway plugin package with one
mistake per plugin, installed like a third-party package (pip install into a folder)."""

from __future__ import annotations

import sys
import textwrap

import pytest
from conftest import pip_install_into

from drat_cli import discovery

# the installs of the plugin tests run in one pytest-xdist worker (tests/test_plugin_example)
pytestmark = pytest.mark.xdist_group("drat-example")

PYPROJECT = """\
[build-system]
requires = ["setuptools>=68"]
build-backend = "setuptools.build_meta"

[project]
name = "drat-throwaway"
version = "0.1.0"

[project.entry-points."drat.envs"]
good-line = "drat_throwaway.families:GoodLine"
no-config-env = "drat_throwaway.families:NoConfigLine"
plain-config-env = "drat_throwaway.families:PlainConfigLine"
no-dense-env = "drat_throwaway.families:NoDenseLine"

[project.entry-points."drat.relabelers"]
no-mode = "drat_throwaway.relabelers:NoMode"
bad-select = "drat_throwaway.relabelers:BadSelect"
numpy-state = "drat_throwaway.relabelers:NumpyState"
numpy-later = "drat_throwaway.relabelers:NumpyLater"

[project.entry-points."drat.relabeler"]
typo-rel = "drat_throwaway.relabelers:Good"

[project.entry-points."drat.targets"]
no-weights = "drat_throwaway.targets:NoWeights"

[tool.setuptools]
packages = ["drat_throwaway"]
"""

FAMILIES = """\
from dataclasses import dataclass

import numpy as np

from drat_cli.plugin import FamilyConfig, TaskFamilyBase, TaskSet


@dataclass
class LineConfig(FamilyConfig):
    name: str = "good-line"


class GoodLine(TaskFamilyBase):
    Config = LineConfig
    name = "good-line"
    backends = ("analytic",)
    obs_dim = state_dim = action_dim = 1
    max_path_length = 5

    def sample_task_set(self, n, rng):
        return TaskSet(goals=rng.uniform(-1.0, 1.0, size=(n, 1)))

    def initial_state(self, task_ids, rng):
        return np.zeros((len(task_ids), 1))

    def analytic_step(self, task_ids, state, action):
        return state + 0.1 * np.clip(action, -1.0, 1.0)

    def observe(self, state):
        return state.copy()

    def reward(self, task_ids, state, action, next_state, dense=False):
        return -np.abs(next_state[..., 0] - self.goal_of(task_ids)[..., 0])


class NoConfigLine(GoodLine):
    Config = None


@dataclass
class PlainConfig:
    name: str = "plain-config-env"
    step_size: float = 0.1


class PlainConfigLine(GoodLine):
    Config = PlainConfig


class NoDenseLine(GoodLine):
    def reward(self, task_ids, state, action, next_state):
        return -np.abs(next_state[..., 0] - self.goal_of(task_ids)[..., 0])
"""

RELABELERS = """\
from dataclasses import dataclass

import numpy as np

from drat_cli.plugin import RelabelerDefaults, TransferMode


@dataclass
class RelConfig:
    name: str = ""


class Good(RelabelerDefaults):
    Config = RelConfig
    name = "good"
    mode = TransferMode.TRANSFER

    def __init__(self, cfg=None):
        self.cfg = cfg

    def select(self, family, store, train_ids, rng, critic):
        return None


class NoMode(RelabelerDefaults):
    Config = RelConfig
    name = "no-mode"

    def __init__(self, cfg=None):
        self.cfg = cfg

    def select(self, family, store, train_ids, rng, critic):
        return None


class BadSelect(Good):
    def select(self, family, store, rng):
        return None


class NumpyState(Good):
    def state_dict(self):
        return {"seen": np.zeros(3)}


class NumpyLater(Good):
    # passes every check at build time; its state gains a numpy array once it selects

    seen = None

    def select(self, family, store, train_ids, rng, critic):
        self.seen = np.asarray(train_ids)
        return None

    def state_dict(self):
        return {} if self.seen is None else {"seen": self.seen}
"""

TARGETS = """\
from drat_cli.targets.td import TDConfig, TDTarget


class NoWeights:
    Config = TDConfig
    name = "no-weights"
    horizon = 1
    needs_dynamics = needs_critic = updates_rho_l = needs_model_next = False
    metrics = ()
    plots = {}

    def __init__(self, cfg=None):
        self.td = TDTarget(cfg)

    def targets(self, windows, gamma, rho_l=0.0):
        return self.td.targets(windows, gamma, rho_l)

    def values(self, windows, gamma):
        return None

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass
"""


@pytest.fixture(scope="module")
def throwaway_site(tmp_path_factory):
    source = tmp_path_factory.mktemp("src") / "drat-throwaway"
    package = source / "drat_throwaway"
    package.mkdir(parents=True)
    (source / "pyproject.toml").write_text(PYPROJECT)
    (package / "__init__.py").write_text("")
    for name, text in (("families", FAMILIES), ("relabelers", RELABELERS), ("targets", TARGETS)):
        (package / f"{name}.py").write_text(textwrap.dedent(text))
    site = tmp_path_factory.mktemp("site")
    pip_install_into(source, site)
    return site


@pytest.fixture
def throwaway(throwaway_site, monkeypatch):
    monkeypatch.syspath_prepend(str(throwaway_site))
    discovery.clear_cache()
    yield throwaway_site
    monkeypatch.undo()
    discovery.clear_cache()
    for name in [m for m in sys.modules if m.split(".")[0] == "drat_throwaway"]:
        del sys.modules[name]


WHO = "({} 0.1.0)".format("drat-throwaway")
# each plugin's one mistake: (group, name, the one problem `drat check` reports,
# the train command's plugin options)
MISTAKES = [
    (
        "drat.envs",
        "no-config-env",
        "has no `Config` dataclass: every plugin declares its config keys and their defaults "
        "as `Config`, a dataclass with a `name` key",
        ["--env", "no-config-env", "--method", "pearl"],
    ),
    (
        "drat.envs",
        "plain-config-env",
        "`Config` (PlainConfig) lacks the keys every family has: backend, n_train_tasks, "
        "n_test_tasks, task_seed; subclass drat_cli.plugin.FamilyConfig",
        ["--env", "plain-config-env", "--method", "pearl"],
    ),
    (
        "drat.envs",
        "no-dense-env",
        "`reward(task_ids, state, action, next_state)` cannot be called as drat calls it, "
        "`reward(task_ids, state, action, next_state, dense=...)`: got an unexpected keyword "
        "argument 'dense'",
        ["--env", "no-dense-env", "--method", "pearl"],
    ),
    (
        "drat.relabelers",
        "no-mode",
        "lacks `mode` (TransferMode): what the transfer component does with `select`'s result "
        "(required)",
        ["--env", "good-line", "--relabel", "no-mode", "--target", "td"],
    ),
    (
        "drat.relabelers",
        "bad-select",
        "`select(family, store, rng)` cannot be called as drat calls it, "
        "`select(family, store, train_ids, rng, critic)`: too many positional arguments",
        ["--env", "good-line", "--relabel", "bad-select", "--target", "td"],
    ),
    (
        "drat.relabelers",
        "numpy-state",
        "relabel.state_dict()['seen'] is a numpy.ndarray, which checkpoints cannot hold: they "
        "load with torch.load(weights_only=True), which takes tensors and plain Python values "
        "only (use torch.as_tensor(x) or x.tolist())",
        ["--env", "good-line", "--relabel", "numpy-state", "--target", "td"],
    ),
    (
        "drat.targets",
        "no-weights",
        "lacks `dynamics_weights` (method): w_d `[M, T]` for the transitions `[M, T, ·]` moved "
        "from source to target tasks, and diagnostics of the weights; called once per "
        "transfer set",
        ["--env", "good-line", "--relabel", "none", "--target", "no-weights"],
    ),
]


def one_line(text: str) -> str:
    return " ".join(text.split())


@pytest.mark.parametrize("group,name,problem,options", MISTAKES, ids=[m[1] for m in MISTAKES])
def test_each_mistake_is_one_problem_in_check_and_refused_by_train(
    throwaway, cli, tmp_path, group, name, problem, options
):
    from drat_cli.plugin_checks import check_plugin

    result = check_plugin(group, name)
    assert result.distribution == "drat-throwaway" and result.problems == (problem,)
    out = cli("check", name, expect=1).output
    assert name in out and "drat-throwaway" in out
    assert "1 of 1 plugin(s) have problems." in out
    kind = group.split(".")[1].rstrip("s")
    run = tmp_path / "run"
    out = cli("train", *options, "--preset", "smoke", "--run-dir", run, expect=2).output
    assert one_line(out) == one_line(
        "error: the plugins of this run do not meet drat's plugin protocols (drat_cli.api), "
        f"so nothing was written: {kind} {name!r} {WHO}: {problem}. `drat check {name}` "
        "checks them on their own."
    )
    assert not run.exists()


def test_a_good_plugin_passes_and_trains(throwaway, cli, tmp_path):
    out = cli("check", "good-line").output
    assert "good-line" in out and "ok" in out
    run = tmp_path / "run"
    cli(
        "train",
        "--env",
        "good-line",
        "--method",
        "pearl",
        "--preset",
        "smoke",
        "--quiet",
        "--run-dir",
        run,
    )
    assert (run / "progress.csv").is_file()


def test_state_a_checkpoint_cannot_hold_stops_the_run_at_its_first_checkpoint(
    throwaway, cli, tmp_path
):
    run = tmp_path / "run"
    args = ["--env", "good-line", "--relabel", "numpy-later", "--target", "td"]
    cli("check", "numpy-later")  # nothing to see before it has selected
    out = cli("train", *args, "--preset", "smoke", "--quiet", "--run-dir", run, expect=2).output
    assert one_line(out) == one_line(
        f"run directory: {run} error: training stopped at iteration 0, before its checkpoint "
        "was written: the "
        f"relabeler 'numpy-later' {WHO} keeps state a checkpoint cannot hold: "
        "relabel.state_dict()['seen'] is a numpy.ndarray, which checkpoints cannot hold: they "
        "load with torch.load(weights_only=True), which takes tensors and plain Python values "
        "only (use torch.as_tensor(x) or x.tolist()). `drat eval` and `--resume` could never "
        "read such a checkpoint, so the run stops now rather than at its end; fix the "
        "plugin's state_dict and start the run again."
    )
    assert not (run / "checkpoints" / "latest.pt").exists()
    assert not (run / "progress.csv").exists()


def test_a_checkpoint_a_weights_only_load_refuses_names_the_component(throwaway, cli, tmp_path):
    import numpy as np
    import torch

    run = tmp_path / "run"
    cli(
        "train",
        "--env",
        "good-line",
        "--method",
        "pearl",
        "--preset",
        "smoke",
        "--quiet",
        "--run-dir",
        run,
    )
    latest = run / "checkpoints" / "latest.pt"
    payload = torch.load(latest, weights_only=True)
    payload["base"]["transfer"]["relabeler"]["seen"] = np.zeros(3)  # as a plugin once wrote
    torch.save(payload, latest)
    expected = (
        f"error: {str(latest)!r} cannot be loaded: the relabeler's state holds objects a "
        "weights-only load refuses, at base.transfer.relabeler.seen "
        "(numpy._core.multiarray._reconstruct); torch: Unsupported global: GLOBAL "
        "numpy._core.multiarray._reconstruct. drat never unpickles such objects, since "
        "unpickling a file can run arbitrary code. The iter_NNNNNN.pt snapshots beside it "
        "hold no relabeler, target or transfer state and still evaluate; `drat check` finds "
        "such a plugin before a run starts."
    )
    for args in (("eval", latest), ("train", "--resume", run, "run.iterations=3")):
        out = cli(*args, expect=2).output
        assert "\x1b" not in out
        assert one_line(out) == one_line(expected)
    cli("eval", run / "checkpoints" / "iter_000001.pt")  # the snapshot still evaluates


def test_every_builtin_passes_check(cli):
    from drat_cli.plugin_checks import check_names

    results = check_names([])
    assert {r.name for r in results} >= {"point-robot", "pearl", "air", "drae-mb", "mujoco"}
    assert [(r.name, r.problems) for r in results if r.problems] == []


def test_a_misspelt_group_is_warned_about_in_check_and_named_in_train(throwaway, cli, tmp_path):
    warning = (
        "warning: drat-throwaway 0.1.0 registers 'typo-rel' in the entry-point group "
        "'drat.relabeler', which drat does not read (did you mean 'drat.relabelers'?); drat's "
        "groups are drat.envs, drat.backends, drat.bases, drat.relabelers, drat.targets."
    )
    assert warning in one_line(cli("check", "good-line").output)
    out = cli(
        "train",
        "--env",
        "good-line",
        "--relabel",
        "typo-rel",
        "--target",
        "td",
        "--preset",
        "smoke",
        "--run-dir",
        tmp_path / "run",
        expect=2,
    ).output
    assert one_line(out).endswith(
        "(drat-throwaway 0.1.0 registers 'typo-rel' in the group 'drat.relabeler', which drat "
        "does not read; it belongs in 'drat.relabelers')"
    )
    assert not (tmp_path / "run").exists()


def test_check_of_an_unknown_name_is_a_one_paragraph_error(cli):
    out = cli("check", "pointrobot", expect=2).output
    assert one_line(out) == (
        "error: no plugin is called 'pointrobot' (did you mean 'point-robot'?); `drat list` "
        "shows them all."
    )


def test_an_optional_member_may_be_left_out_but_not_mistyped():
    from drat_cli import api
    from drat_cli.conformance import member_problems

    class Sim:
        Config = object
        name = "sim"

        def make(self, family, n_slots):
            raise ValueError

    assert member_problems(Sim(), api.Backend) == []
    assert api.optional_member(Sim, api.Backend, "family_protocol") is None  # the protocol's
    Sim.family_protocol = "AnalyticFamily"
    (problem,) = member_problems(Sim(), api.Backend)
    assert "`family_protocol` is a str" in problem
    with pytest.raises(KeyError):  # a member the protocol requires has no default to read
        api.optional_member(Sim, api.Backend, "name")
