"""`drat estimate`: value targets judged against the simulator's truth, without training.

docs/estimate.md describes the experiment. For one family and
each dynamics-mismatch level (`env.log_scale_limit`):

1. behaviour data: trajectories of μ in every train task (μ = the family's reference
   controller plus Gaussian action noise, `drat_cli.reference_policies`); the simulator's
   whole state is saved before every step (`drat_cli.truth`);
2. the dynamics model p_ψ: the per-task ensemble fitted on each task's own data exactly as
   in training (`SampleTransfer.fit_dynamics`, the base's settings), or the oracle
   (`OracleDynamics`: the simulator's own next state under each task);
3. `--pairs` (source i, target j ≠ i) pairs, each one window of W consecutive steps of a
   trajectory of task i (W = the longest horizon of the targets, at most T);
4. the truth: V_j^π(s) for every state of the windows and Q_j^π(s_t, a_t) = r_j(s_t, a_t,
   f_j(s_t, a_t)) + γ V_j^π(f_j(s_t, a_t)), by setting task j's simulator to the saved state
   and averaging K rollouts of π (K from a pilot: standard error ≤ 2 % of the spread);
5. the critic: the truth plus N(0, (η · spread)²) noise, one draw per state (V) and per
   transferred (s, a) (Q), spread = the standard deviation of the truth Q over rows;
6. every target's critic targets for the windows (tiled into windows of its own horizon H;
   drae's ρ_l from a first pass, Alg. 1 line 13), compared with Q_j^π(s_t, a_t): signed
   bias, RMSE and RMSE / spread, with percentile-bootstrap 95 % CIs over pairs.

Everything a run can refuse (an unknown or broken target plugin, a family whose state
cannot be set or that has no reference controller, a checkpoint of another family, bad
option values) is refused by `plan` before any rollout.
"""

from __future__ import annotations

import functools
import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drat_cli import discovery
from drat_cli.config import ConfigError
from drat_cli.truth_policy import CheckpointPolicy, state_from_obs

DEFAULT_ETAS = (0.0, 0.1, 0.3)
DEFAULT_MISMATCH = (0.0, 1.0, 2.0, 3.0)
SE_TARGET = 0.02  # the truth's standard error, as a fraction of its spread
PILOT_QUERIES = 64  # states the pilot rolls out from to choose K
PILOT_K = 8
BOOTSTRAP = 1000

Reporter = Callable[[str, int, int], None]  # (what, done, total)


@dataclass(frozen=True)
class TargetSpec:
    """One `--target`: a registered name with optional `key=value` overrides of its config
    (`drae,kernel=between-task`); `label` is how it is shown."""

    name: str
    overrides: tuple[str, ...] = ()

    @property
    def label(self) -> str:
        return ",".join([self.name, *self.overrides])

    @staticmethod
    def parse(text: str) -> TargetSpec:
        parts = [p.strip() for p in str(text).split(",") if p.strip()]
        if not parts:
            raise ConfigError("--target needs a target name (see `drat list targets`).")
        bad = [p for p in parts[1:] if "=" not in p]
        if bad:
            raise ConfigError(
                f"--target {text!r}: {', '.join(bad)} is not KEY=VALUE; write a target as "
                "NAME or NAME,KEY=VALUE,... (such as drae,kernel=between-task)."
            )
        return TargetSpec(parts[0], tuple(parts[1:]))


@dataclass
class EstimateSettings:
    env: str
    targets: Sequence[str]
    out: Path
    checkpoint: Path | None = None
    pairs: int = 20
    seed: int = 0
    oracle_model: bool = False
    etas: Sequence[float] = DEFAULT_ETAS
    mismatch: Sequence[float] = DEFAULT_MISMATCH
    preset: str | None = "cpu"
    pi_std: float = 0.1  # π = controller + N(0, pi_std²)
    mu_std: float = 0.3  # μ = controller + N(0, mu_std²)
    trajectories: int = 8  # μ trajectories per train task (the model's data, the pairs')
    oracle_std: float = 0.1  # the oracle density's std in p_ψ's normalised units
    k_max: int = 256
    batch: int = 2048  # rollout slots stepped together
    threads: int = 1  # torch CPU threads (the checkpoint's policy, the targets, p_ψ)
    workers: int = 1  # processes the truth's rollouts run in (reference policies only)
    overrides: Sequence[str] = ()


@dataclass
class Plan:
    """What `plan` resolved and checked: every refusal happens before it is returned."""

    settings: EstimateSettings
    specs: list[TargetSpec]
    levels: list[float | None]  # None: the family has no dynamics mismatch to vary
    controller_label: str
    notes: list[str] = field(default_factory=list)
    run_cfg: Any = None  # the checkpoint's config (--checkpoint)


# -- refusals ---------------------------------------------------------------------------
def plan(settings: EstimateSettings) -> Plan:
    """Check everything `drat estimate` can refuse, before any rollout."""
    from drat_cli import discovery
    from drat_cli.plugin_checks import check_plugin
    from drat_cli.reference_policies import REFERENCE_CONTROLLERS
    from drat_cli.truth import settable_kind

    s = settings
    if s.pairs < 1:
        raise ConfigError(f"--pairs must be at least 1 (got {s.pairs}).")
    if s.k_max < 1 or s.threads < 1 or s.batch < 1 or s.workers < 1:
        raise ConfigError(
            f"--k-max, --threads, --workers and the batch must be at least 1 (got "
            f"{s.k_max}, {s.threads}, {s.workers}, {s.batch})."
        )
    if s.trajectories < 1:
        raise ConfigError(f"--trajectories must be at least 1 (got {s.trajectories}).")
    for eta in s.etas:
        if not (math.isfinite(eta) and eta >= 0):
            raise ConfigError(f"--eta values must be finite and >= 0 (got {eta}).")
    for level in s.mismatch:
        if not (math.isfinite(level) and level >= 0):
            raise ConfigError(f"--mismatch values must be finite and >= 0 (got {level}).")
    if not (s.mu_std > 0):
        raise ConfigError(
            f"--mu-std must be > 0 (got {s.mu_std}): the behaviour policy's log-probability "
            "of its own actions must be finite."
        )
    if s.pi_std < 0:
        raise ConfigError(f"--pi-std must be >= 0 (got {s.pi_std}).")
    if not s.targets:
        raise ConfigError("give at least one --target (see `drat list targets`).")
    try:
        discovery.entry_point("envs", s.env)
    except discovery.PluginError as exc:
        raise ConfigError(str(exc)) from None
    family_cls = discovery.load("envs", s.env)
    settable = [
        n for n in discovery.names("envs") if n in REFERENCE_CONTROLLERS
    ]  # built-in families with both a settable state and a reference controller
    kind = settable_kind(family_cls)
    if kind is None:
        raise ConfigError(
            f"env {s.env!r} has no simulator whose state drat can set (its backends: "
            f"{', '.join(getattr(family_cls, 'backends', ())) or 'none'}), so the truth "
            "Q_j^π(s, a) cannot be rolled out from a stored state; `drat estimate` runs on "
            f"families with the analytic or the mujoco backend: {', '.join(settable)}."
        )
    if s.checkpoint is None and s.env not in REFERENCE_CONTROLLERS:
        raise ConfigError(
            f"env {s.env!r} has no reference controller to serve as π and μ without "
            f"--checkpoint; families with one: {', '.join(settable)} (or give --checkpoint "
            "of a run on this family)."
        )
    run_cfg = None
    if s.checkpoint is not None:
        from drat_cli.rundir import load_checkpoint

        _, run_cfg = load_checkpoint(Path(s.checkpoint))
        if str(run_cfg.env.name) != s.env:
            raise ConfigError(
                f"--checkpoint {str(s.checkpoint)!r} is a run on env "
                f"{str(run_cfg.env.name)!r}, not on --env {s.env!r}: its policy, critic and "
                f"dynamics model belong to that family. Give --env {run_cfg.env.name} or a "
                f"checkpoint of a run on {s.env}."
            )
        if str(run_cfg.base.name) != "pearl":
            raise ConfigError(
                f"--checkpoint {str(s.checkpoint)!r} is a run of the {run_cfg.base.name!r} "
                "base; `drat estimate` reads the policy, critic and latents of PEARL runs "
                "(base pearl) only."
            )
    specs = [TargetSpec.parse(t) for t in s.targets]
    problems = []
    for spec in specs:
        try:
            discovery.entry_point("targets", spec.name)
        except discovery.PluginError as exc:
            raise ConfigError(str(exc)) from None
        result = check_plugin("drat.targets", spec.name)
        problems += [f"target {spec.name!r} ({result.distribution}): {p}" for p in result.problems]
    if problems:
        raise ConfigError(
            "these value targets do not meet drat's ValueTarget protocol (drat_cli.api), so "
            f"no rollout was run: {'; '.join(p.rstrip('.') for p in problems)}. `drat check "
            f"{' '.join(sorted({sp.name for sp in specs}))}` checks them on their own."
        )
    labels = [sp.label for sp in specs]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ConfigError(f"--target {', '.join(dup)} is given twice; give each target once.")
    has_mismatch = "log_scale_limit" in {f.name for f in _fields(family_cls.Config)}
    levels: list[float | None] = [float(x) for x in s.mismatch] if has_mismatch else [None]
    notes = []
    if not has_mismatch:
        notes.append(f"{s.env} has no dynamics parameters: one mismatch level (none).")
    if run_cfg is not None:
        levels = [float(run_cfg.env.log_scale_limit)] if has_mismatch else [None]
        notes.append(
            "--checkpoint: the run's own tasks and mismatch level, its critic (no η levels), "
            "its policy under z_j (π) and z_i (μ)"
        )
    # every target builds from its config (bad override values are refused here too)
    for spec in specs:
        build_target(s, levels[0], spec)
    label = "the checkpoint's policy" if run_cfg is not None else REFERENCE_CONTROLLERS[s.env][0]
    return Plan(s, specs, levels, label, notes, run_cfg)


def _fields(cls: Any) -> tuple[Any, ...]:
    from dataclasses import fields, is_dataclass

    return fields(cls) if is_dataclass(cls) else ()


def compose_level(s: EstimateSettings, level: float | None, spec: TargetSpec) -> Any:
    """The run config of `spec` on the family at mismatch `level` (PEARL's settings)."""
    from drat_cli.compose import compose

    overrides = [f"run.seed={s.seed}", *s.overrides, *(f"target.{o}" for o in spec.overrides)]
    if level is not None:
        overrides.append(f"env.log_scale_limit={level}")
    return compose(s.env, "pearl", "none", spec.name, preset=s.preset, overrides=overrides)


@dataclass
class LoadedRun:
    cfg: Any
    comps: Any
    z: Any  # [n_tasks, latent]


def load_run(path: Path, seed: int) -> LoadedRun:
    """The checkpoint's agent with its buffers (the encoder buffers give z_k)."""
    import torch

    from drat_cli.bases.pearl.base import Pearl
    from drat_cli.checkpoint import CheckpointError
    from drat_cli.components import build
    from drat_cli.rundir import load_checkpoint
    from drat_cli.train import restore

    payload, cfg = load_checkpoint(path)
    comps = build(cfg, check=False)
    try:
        restore(comps, payload, weights_only=False, path=path)
    except CheckpointError as exc:
        raise ConfigError(
            f"{exc} `drat estimate --checkpoint` needs the run's buffers (the encoder "
            "buffers give each task's latent z): give the run's checkpoints/latest.pt, not "
            "a weights-only iter_NNNNNN.pt snapshot."
        ) from None
    base = comps.base
    assert isinstance(base, Pearl)  # `plan` refuses a checkpoint of another base
    critic = base.critic
    critic.gen.manual_seed(int(seed))
    ids = np.arange(len(comps.family.tasks))
    with torch.no_grad():
        z = torch.zeros(len(ids), int(base.agent.latent_dim))
        train = np.asarray(comps.family.train_ids)
        z[torch.as_tensor(train)] = critic.infer_z(train).float()
    return LoadedRun(cfg, comps, z)


def build_target(s: EstimateSettings, level: float | None, spec: TargetSpec) -> Any:
    from drat_cli.components import construct

    cfg = compose_level(s, level, spec)
    try:
        return construct("targets", spec.name, cfg.target)
    except ValueError as exc:
        raise ConfigError(f"--target {spec.label}: {exc}") from None


# -- data -------------------------------------------------------------------------------
@dataclass
class Collected:
    """μ's trajectories in every train task: `[n_tasks, n_traj, T, ...]` arrays."""

    task: np.ndarray  # [N] the task of trajectory n (N = n_tasks × n_traj)
    full: np.ndarray  # [N, T + 1, S] simulator states before each step (and after the last)
    state: np.ndarray  # [N, T + 1, state_dim]
    obs: np.ndarray  # [N, T + 1, obs_dim]
    action: np.ndarray  # [N, T, action_dim] the action stepped
    pre_tanh: np.ndarray  # [N, T, action_dim] before the policy's squashing (= action, else)
    logp: np.ndarray  # [N, T] log μ(a_t | s_t) under the trajectory's own task
    terminal: np.ndarray  # [N, T] s_{t+1} is terminal
    valid: np.ndarray  # [N, T]
    length: np.ndarray  # [N]


def collect(sim: Any, family: Any, mu: Any, n_traj: int, rng: np.random.Generator) -> Collected:
    ids = np.repeat(np.asarray(family.train_ids, dtype=np.int64), n_traj)
    n, T = len(ids), int(family.max_path_length)
    assert sim.n == n
    sim.set_tasks(ids)
    sim.reset(rng)
    full = np.zeros((n, T + 1, sim.size))
    state = np.zeros((n, T + 1, family.state_dim))
    obs = np.zeros((n, T + 1, family.obs_dim))
    action = np.zeros((n, T, family.action_dim))
    pre_tanh = np.zeros((n, T, family.action_dim))
    logp = np.zeros((n, T))
    terminal = np.zeros((n, T), dtype=bool)
    valid = np.zeros((n, T), dtype=bool)
    alive = np.ones(n, dtype=bool)
    full[:, 0], state[:, 0] = sim.get_state(), sim.state()
    obs[:, 0] = _observe(sim, family, state[:, 0])
    for t in range(T):
        a, pre, lp = mu.draw(ids, sim.policy_input(mu), rng)
        logp[:, t] = lp
        out = sim.step(a, alive)
        valid[:, t] = alive
        action[:, t] = a
        pre_tanh[:, t] = pre
        state[:, t + 1] = out.state
        obs[:, t + 1] = out.obs
        full[:, t + 1] = sim.get_state()
        term = np.asarray(out.terminated, dtype=bool) & alive
        terminal[:, t] = term
        alive &= ~term
        if not alive.any():
            break
    return Collected(ids, full, state, obs, action, pre_tanh, logp, terminal, valid, valid.sum(-1))


def _observe(sim: Any, family: Any, state: np.ndarray) -> np.ndarray:
    if sim.kind == "analytic":
        return np.asarray(family.observe(state))
    return np.asarray(family.observe(state, sim.env.extra))


@dataclass
class Rows:
    """The pairs' windows: `[P, W]` transferred steps of a trajectory of source i, seen from
    target j."""

    source: np.ndarray  # [P]
    target: np.ndarray  # [P]
    traj: np.ndarray  # [P] the trajectory (row of Collected)
    start: np.ndarray  # [P]
    valid: np.ndarray  # [P, W]
    full: np.ndarray  # [P, W + 1, S]
    state: np.ndarray  # [P, W + 1, state_dim]
    obs: np.ndarray  # [P, W + 1, obs_dim]
    action: np.ndarray  # [P, W, action_dim]
    pre_tanh: np.ndarray  # [P, W, action_dim]
    logp_mu: np.ndarray  # [P, W]
    terminal: np.ndarray  # [P, W]


def choose_rows(
    data: Collected, family: Any, pairs: int, width: int, rng: np.random.Generator
) -> Rows:
    tasks = np.asarray(family.train_ids, dtype=np.int64)
    if len(tasks) < 2:
        raise ConfigError(f"env {family.name!r} has one train task: no pair to transfer.")
    src = rng.choice(tasks, size=pairs)
    off = rng.integers(1, len(tasks), size=pairs)
    pos = np.searchsorted(tasks, src)
    tgt = tasks[(pos + off) % len(tasks)]
    n_traj = len(data.task) // len(tasks)
    traj = pos * n_traj + rng.integers(0, n_traj, size=pairs)
    span = np.maximum(data.length[traj] - width, 0)
    start = np.floor(rng.random(pairs) * (span + 1)).astype(np.int64)
    steps = start[:, None] + np.arange(width)[None, :]
    T = data.valid.shape[1]
    in_range = steps < T
    sc = np.minimum(steps, T - 1)
    steps1 = np.minimum(start[:, None] + np.arange(width + 1)[None, :], T)
    return Rows(
        source=src,
        target=tgt,
        traj=traj,
        start=start,
        valid=data.valid[traj[:, None], sc] & in_range,
        full=data.full[traj[:, None], steps1],
        state=data.state[traj[:, None], steps1],
        obs=data.obs[traj[:, None], steps1],
        action=data.action[traj[:, None], sc],
        pre_tanh=data.pre_tanh[traj[:, None], sc],
        logp_mu=data.logp[traj[:, None], sc],
        terminal=data.terminal[traj[:, None], sc],
    )


# -- the oracle dynamics model ------------------------------------------------------------
class OracleDynamics:
    """p_ψ replaced by the simulator: every train task's true next state of every
    transferred (s, a), looked up by the transition's bytes (`DynamicsModel` protocol).

    The dynamics are deterministic, so the true density is a point mass and p_j / p_i is 0
    or undefined; the oracle is a Gaussian of fixed std `std` (p_ψ's normalised units) at
    the true next state, the limit of a perfectly learned model with that residual spread.
    Kernels built on the members' means (between-task: τ = the tasks' spread of predicted
    means) then see the true spread of the tasks' next states.
    """

    def __init__(
        self, normaliser: Any, obs: np.ndarray, act: np.ndarray, next_obs: np.ndarray, std: float
    ) -> None:
        import torch

        self.obs_dim = int(normaliser.obs_dim)
        self.n_tasks = int(next_obs.shape[0])
        self.std = float(std)
        self.norm = normaliser
        self._keys = {
            self._key(o, a): i
            for i, (o, a) in enumerate(
                zip(obs.astype(np.float32), act.astype(np.float32), strict=True)
            )
        }
        self._next = torch.as_tensor(next_obs, dtype=torch.float32)  # [K, R, d]
        self._obs = torch.as_tensor(obs, dtype=torch.float32)

    @staticmethod
    def _key(o: np.ndarray, a: np.ndarray) -> bytes:
        return (
            np.ascontiguousarray(o, dtype=np.float32).tobytes()
            + np.ascontiguousarray(a, dtype=np.float32).tobytes()
        )

    def _lookup(self, obs: Any, act: Any) -> tuple[Any, Any, tuple[int, ...]]:
        import torch

        o = torch.as_tensor(obs, dtype=torch.float32)
        a = torch.as_tensor(act, dtype=torch.float32)
        lead = tuple(o.shape[:-1])
        of = o.reshape(-1, o.shape[-1]).cpu().numpy()
        af = a.reshape(-1, a.shape[-1]).cpu().numpy()
        idx = np.array([self._keys.get(self._key(x, y), -1) for x, y in zip(of, af, strict=True)])
        return torch.from_numpy(idx), torch.from_numpy(of), lead

    def _all_next(self, obs: Any, act: Any) -> tuple[Any, Any, tuple[int, ...]]:
        import torch

        idx, of, lead = self._lookup(obs, act)
        known = idx >= 0
        nxt = self._next[:, idx.clamp(min=0)]  # [K, n, d]
        nxt = torch.where(known[None, :, None], nxt, of[None])  # unknown (padding): s' = s
        return nxt, of, lead

    def predict_all_tasks(self, obs: Any, act: Any) -> tuple[Any, Any]:
        import torch

        nxt, of, lead = self._all_next(obs, act)
        mean = self.norm.normalised_delta(of[None].expand_as(nxt), nxt)
        std = torch.full_like(mean, self.std)
        k = self.n_tasks
        return mean.reshape(k, *lead, self.obs_dim), std.reshape(k, *lead, self.obs_dim)

    def predict(self, task_ids: Any, obs: Any, act: Any) -> tuple[Any, Any]:
        import torch

        means, stds = self.predict_all_tasks(obs, act)
        lead = tuple(means.shape[1:-1])
        tid = torch.as_tensor(task_ids).long()
        tid = tid.reshape(tid.shape + (1,) * (len(lead) - tid.dim())).expand(lead)
        flat = means.reshape(self.n_tasks, -1, self.obs_dim)
        rows = torch.arange(flat.shape[1])
        mean = flat[tid.reshape(-1), rows].reshape(*lead, self.obs_dim)
        return mean, stds[0]

    def predict_next_obs(self, task_ids: Any, obs: Any, act: Any) -> Any:
        import torch

        nxt, of, lead = self._all_next(obs, act)
        tid = torch.as_tensor(task_ids).long()
        tid = tid.reshape(tid.shape + (1,) * (len(lead) - tid.dim())).expand(lead)
        rows = torch.arange(nxt.shape[1])
        return nxt[tid.reshape(-1), rows].reshape(*lead, self.obs_dim)

    def normalised_delta(self, obs: Any, next_obs: Any) -> Any:
        return self.norm.normalised_delta(obs, next_obs)

    def log_prob(
        self, task_ids: Any, obs: Any, act: Any, next_obs: Any, per_dim: bool = False
    ) -> Any:
        mean, _ = self.predict(task_ids, obs, act)
        y = self.norm.normalised_delta(obs, next_obs).to(mean)
        z = (y - mean) / self.std
        lp = -0.5 * z * z - math.log(self.std) - 0.5 * math.log(2 * math.pi)
        return lp if per_dim else lp.sum(-1)

    def min_std(self, task_ids: Any = None, obs: Any = None, act: Any = None) -> float:
        return self.std


def fit_model(
    cfg: Any, family: Any, data: Collected, seed: int, normaliser_only: bool = False
) -> tuple[Any, dict[str, float]]:
    """The per-task ensemble fitted as in training: `SampleTransfer.fit_dynamics` on every
    train task's own transitions (newest 10 % held out, early stopping), the base's
    settings (`transfer.dynamics_*`)."""
    import torch

    from drat_cli.buffers import TaskBuffers
    from drat_cli.relabel.returns import ReturnRelabel
    from drat_cli.targets.drae import DRAETarget
    from drat_cli.transfer.component import SampleTransfer, TransferSettings

    # the component fits p_ψ for a TRANSFER relabeler (this one is never asked to select)
    # and a target that needs a model; drae's, asking besides for what any kernel may read
    # off the fitted model: p_ψ's held-out RMSE (`bandwidth: model_rmse`) and the task
    # classifiers (`kernel: classifier`, with drae's default classifier settings)
    target = DRAETarget()
    target.needs_heldout_rmse = target.needs_classifier = True
    gen = torch.Generator().manual_seed(int(seed))
    settings = TransferSettings.from_config(cfg.transfer)
    st = SampleTransfer(ReturnRelabel(), target, family, settings, gen)
    views = {}
    train = np.asarray(family.train_ids, dtype=np.int64)
    for k in train.tolist():
        rows = data.task == k
        v = data.valid[rows]
        views[int(k)] = {
            "obs": data.obs[rows, :-1][v].astype(np.float32),
            "action": data.action[rows][v].astype(np.float32),
            "next_obs": data.obs[rows, 1:][v].astype(np.float32),
        }
    if normaliser_only:
        assert st.dynamics is not None
        keys = ("obs", "action", "next_obs")
        st.dynamics.update_normalizer(*([v[k] for v in views.values()] for k in keys))
        return st.dynamics, {}
    # every train task's transitions in a store, as the replay buffers hold them
    od, ad = int(family.obs_dim), int(family.action_dim)
    fields = {"obs": ((od,), torch.float32), "action": ((ad,), torch.float32)}
    fields["next_obs"] = fields["obs"]
    size = max([1, *(len(v["obs"]) for v in views.values())])
    store = TaskBuffers(len(family.tasks), fields, size, index_episodes=False, tasks=train)
    for k, v in views.items():
        store.add_path(k, v)
    out = st.fit_dynamics(store, gen)
    out.update(st.fit_classifier(store, gen))
    return st.dynamics, out


# -- the truth --------------------------------------------------------------------------
class Queries:
    """Distinct (task, full state) pairs whose V_j^π is needed, by id."""

    def __init__(self) -> None:
        self.index: dict[bytes, int] = {}
        self.task: list[int] = []
        self.full: list[np.ndarray] = []

    def add(self, task: int, full: np.ndarray) -> int:
        key = int(task).to_bytes(8, "little", signed=True) + np.ascontiguousarray(full).tobytes()
        got = self.index.get(key)
        if got is None:
            got = self.index[key] = len(self.task)
            self.task.append(int(task))
            self.full.append(np.array(full, dtype=np.float64))
        return got

    def __len__(self) -> int:
        return len(self.task)


@dataclass
class Truth:
    """The truth and the critic's inputs on the rows `[P, W]`."""

    v: np.ndarray  # V_j(s_t)
    v_next: np.ndarray  # V_j(s_{t+1}) (the stored next state; 0 where terminal)
    q: np.ndarray  # Q_j(s_t, a_t)
    v_id: np.ndarray  # [P, W + 1] query ids of the window's states
    q_next_id: np.ndarray  # [P, W] query ids of f_j(s_t, a_t) (−1: terminal)
    reward_j: np.ndarray  # [P, W] r_j(s_t, a_t, s_{t+1}) of the stored next state (unscaled)
    q_se: np.ndarray  # [P, W] the standard error of Q (γ · that of V(f_j(s_t, a_t)))
    spread: float  # std of Q over the valid rows
    k: int
    info: dict[str, Any]


def true_values(
    family: Any,
    sim: Any,
    pi: Any,
    rows: Rows,
    spec: Any,
    rng: np.random.Generator,
    k_max: int,
    extra_states: Callable[[Queries], Any] | None = None,
    report: Reporter | None = None,
    pool: Any = None,
) -> tuple[Truth, Queries, np.ndarray, np.ndarray]:
    """Q_j^π and V_j^π on the rows; returns the truth, the queries and their values / SEs
    (`extra_states` may add queries, such as the model's next states, before the rollouts)."""
    from drat_cli.truth import choose_k, mc_values_parallel

    P, W = rows.valid.shape
    dense = bool(spec.dense)
    q = Queries()
    v_id = np.full((P, W + 1), -1, dtype=np.int64)
    valid1 = np.concatenate([rows.valid[:, :1], rows.valid], axis=1)  # states 0..W in use
    for p in range(P):
        for t in range(W + 1):
            if valid1[p, t] and not (t > 0 and rows.terminal[p, t - 1]):
                v_id[p, t] = q.add(int(rows.target[p]), rows.full[p, t])
    # one step under task j from every stored (s_t, a_t): f_j(s_t, a_t) and its reward
    flat = np.flatnonzero(rows.valid.reshape(-1))
    pp, tt = np.divmod(flat, W)
    q_next_id = np.full((P, W), -1, dtype=np.int64)
    r_step = np.zeros((P, W))
    term_step = np.zeros((P, W), dtype=bool)
    for start in range(0, len(flat), sim.n):
        sl = slice(start, start + sim.n)
        p_, t_ = pp[sl], tt[sl]
        m = len(p_)
        tasks = rows.target[p_]
        fulls = rows.full[p_, t_]
        acts = rows.action[p_, t_]
        if m < sim.n:
            tasks = np.concatenate([tasks, np.full(sim.n - m, tasks[-1])])
            fulls = np.concatenate([fulls, np.repeat(fulls[-1:], sim.n - m, axis=0)])
            acts = np.concatenate([acts, np.repeat(acts[-1:], sim.n - m, axis=0)])
        sim.set_tasks(tasks)
        sim.set_state(fulls)
        active = np.arange(sim.n) < m
        out = sim.step(acts, active)
        nxt = sim.get_state()[:m]
        r = (out.dense_reward if dense else out.reward)[:m]
        term = np.asarray(out.terminated, dtype=bool)[:m]
        r_step[p_, t_] = r
        term_step[p_, t_] = term
        for k_ in range(m):
            if not term[k_]:
                q_next_id[p_[k_], t_[k_]] = q.add(int(tasks[k_]), nxt[k_])
    if extra_states is not None:
        extra_states(q)
    task_arr = np.asarray(q.task, dtype=np.int64)
    full_arr = np.stack(q.full) if len(q) else np.zeros((0, sim.size))
    # K: a pilot on a random subset, so that the standard error is SE_TARGET of the spread
    deterministic = bool(getattr(pi, "deterministic", False))
    info: dict[str, Any] = {
        "queries": len(q),
        "deterministic_policy": deterministic,
        "slots": int(sim.n),
    }
    if deterministic:
        k = 1
        info["k_rule"] = (
            "K = 1: the policy and the simulator are deterministic, one rollout is the value"
        )
    else:
        pick = rng.choice(len(q), size=min(PILOT_QUERIES, len(q)), replace=False)
        pilot = mc_values_parallel(
            sim, pi, task_arr[pick], full_arr[pick], PILOT_K, spec, rng, None, pool
        )
        spread_pilot = float(np.std(pilot.mean))
        k = choose_k(pilot.std, spread_pilot, SE_TARGET, k_max)
        info["k_rule"] = (
            f"K from a pilot of {PILOT_K} rollouts at {len(pick)} states: K = ceil((RMS "
            f"std / ({SE_TARGET:g} x spread))^2), at most {k_max}"
        )
        info["pilot"] = {
            "spread": spread_pilot,
            "rms_std": float(np.sqrt(np.mean(pilot.std**2))),
            "rollouts": pilot.rollouts,
            "env_steps": pilot.steps,
            "seconds": pilot.seconds,
        }
    progress = (lambda d, n: report("truth rollouts", d, n)) if report is not None else None
    res = mc_values_parallel(sim, pi, task_arr, full_arr, k, spec, rng, progress, pool)
    gamma, scale = float(spec.gamma), float(spec.reward_scale)
    # the pilot's K is a guess: where the standard error of Q is still above SE_TARGET of
    # Q's spread, roll out more (once, up to k_max in all) and pool the two runs
    spread_now = _q_spread(rows, q_next_id, res.mean, scale, gamma, r_step)
    pilot_std = info.get("pilot", {}).get("rms_std")

    def state_std(r: Any, k: int) -> np.ndarray:
        """Each state's rollout std: its own with K ≥ 2, the pilot's RMS std with K = 1
        (one rollout has no spread of its own, which would report a standard error of 0)."""
        if k >= 2 or pilot_std is None:
            return r.std
        return np.full_like(r.std, float(pilot_std))

    se_now = _q_se_rms(rows, q_next_id, state_std(res, k) / math.sqrt(k), gamma)
    if not deterministic and spread_now > 0 and se_now > SE_TARGET * spread_now and k < k_max:
        k_all = min(k_max, math.ceil(k * (se_now / (SE_TARGET * spread_now)) ** 2 * 1.1))
        more = mc_values_parallel(sim, pi, task_arr, full_arr, k_all - k, spec, rng, progress, pool)
        res = pool_results(res, more)
        info["k_topped_up_from"] = k
        k = k_all
    values, se = res.mean, state_std(res, k) / math.sqrt(k)
    info["se_from"] = "rollouts" if k >= 2 or pilot_std is None else "pilot (K = 1)"
    take = np.where(v_id >= 0, v_id, 0)
    v_all = np.where(v_id >= 0, values[take], 0.0)
    vq = np.where(q_next_id >= 0, values[np.maximum(q_next_id, 0)], 0.0)
    se_q = np.where(q_next_id >= 0, gamma * se[np.maximum(q_next_id, 0)], 0.0)
    q_true = scale * r_step + gamma * vq
    s_state = rows.state
    reward_j = np.asarray(
        family.reward(
            rows.target[:, None],
            s_state[:, :-1],
            rows.action,
            s_state[:, 1:],
            dense=dense,
        ),
        dtype=np.float64,
    )
    valid = rows.valid
    spread = float(np.std(q_true[valid])) if valid.any() else 0.0
    info.update(
        {
            "k": k,
            "rollouts": res.rollouts,
            "env_steps": res.steps,
            "seconds": res.seconds,
            "rollout_length": int(spec.length),
            "truncation_weight": float(gamma ** int(spec.length)),
            "spread_q": spread,
            "q_se_rms": float(np.sqrt(np.mean(se_q[valid] ** 2))) if valid.any() else 0.0,
            "q_se_max": float(se_q[valid].max()) if valid.any() else 0.0,
            "v_se_rms": float(np.sqrt(np.mean(se**2))) if len(se) else 0.0,
        }
    )
    info["q_se_rms_over_spread"] = info["q_se_rms"] / spread if spread > 0 else 0.0
    info["v_se_rms_over_spread"] = info["v_se_rms"] / spread if spread > 0 else 0.0
    truth = Truth(
        v=v_all[:, :-1],
        v_next=v_all[:, 1:],
        q=q_true,
        v_id=v_id,
        q_next_id=q_next_id,
        reward_j=reward_j,
        q_se=se_q,
        spread=spread,
        k=k,
        info=info,
    )
    return truth, q, values, se


def _q_spread(
    rows: Rows,
    q_next_id: np.ndarray,
    values: np.ndarray,
    scale: float,
    gamma: float,
    r_step: np.ndarray,
) -> float:
    vq = np.where(q_next_id >= 0, values[np.maximum(q_next_id, 0)], 0.0)
    q = scale * r_step + gamma * vq
    return float(np.std(q[rows.valid])) if rows.valid.any() else 0.0


def _q_se_rms(rows: Rows, q_next_id: np.ndarray, se: np.ndarray, gamma: float) -> float:
    sq = np.where(q_next_id >= 0, gamma * se[np.maximum(q_next_id, 0)], 0.0)
    return float(np.sqrt(np.mean(sq[rows.valid] ** 2))) if rows.valid.any() else 0.0


def pool_results(a: Any, b: Any) -> Any:
    """Two MCResults of the same queries as one (K = K_a + K_b)."""
    from drat_cli.truth import MCResult

    ka, kb = a.k, b.k
    k = ka + kb
    mean = (ka * a.mean + kb * b.mean) / k
    ss = (ka - 1) * a.std**2 + (kb - 1) * b.std**2
    ss += ka * (a.mean - mean) ** 2 + kb * (b.mean - mean) ** 2
    std = np.sqrt(np.maximum(ss, 0.0) / max(1, k - 1))
    return MCResult(mean, std, k, a.rollouts + b.rollouts, a.steps + b.steps, a.seconds + b.seconds)


# -- the targets against the truth --------------------------------------------------------
def window_tiles(width: int, horizon: int) -> np.ndarray:
    """`[n_tiles, H]` step indices of the tiling of W steps into windows of H (−1: none)."""
    h = max(1, min(int(horizon), int(width)))
    n = math.ceil(width / h)
    idx = np.arange(n * h).reshape(n, h)
    return np.where(idx < width, idx, -1)


def target_errors(
    target: Any,
    rows: Rows,
    truth: Truth,
    gamma: float,
    reward_scale: float,
    w_d: Any,
    log_pi: np.ndarray,
    critic: dict[str, np.ndarray],
    rho_l: float,
) -> tuple[np.ndarray, dict[str, float], Any]:
    """The target's critic targets on the rows, minus Q_j^π: `[P, W]` errors (NaN where no
    row), its diagnostics and its (ρ_var, kept) for ρ_l."""
    import torch

    from drat_cli.api import TransferWindows

    P, W = rows.valid.shape
    tiles = window_tiles(W, int(target.horizon))
    n_t, H = tiles.shape
    has = tiles >= 0
    tc = np.maximum(tiles, 0)

    def g(x: np.ndarray, fill: Any = 0.0) -> Any:
        arr = np.asarray(x)[:, tc]  # [P, n_t, H]
        arr = np.where(has[None], arr, fill)
        return torch.as_tensor(arr.reshape(P * n_t, H))

    valid = g(rows.valid, False).bool()
    f32 = torch.float32
    kw: dict[str, Any] = {}
    if "v_model_next" in critic:
        kw["v_target_model_next"] = g(critic["v_model_next"]).to(f32)
    if "reward_model_next" in critic and _has_field("reward_model_next"):
        kw["reward_model_next"] = g(reward_scale * critic["reward_model_next"]).to(f32)
    windows = TransferWindows(
        reward=g(reward_scale * truth.reward_j).to(f32),
        done=g(rows.terminal, False).bool(),
        valid=valid,
        v=g(critic["v"]).to(f32),
        q=g(critic["q"]).to(f32),
        v_next=g(critic["v_next"]).to(f32),
        v_target_next=g(critic["v_target_next"]).to(f32),
        log_pi=g(log_pi).to(f32),
        behaviour_logp=g(rows.logp_mu).to(f32),
        w_d=g(np.asarray(w_d)).to(f32),
        source_task=torch.as_tensor(np.repeat(rows.source, n_t)),
        target_task=torch.as_tensor(np.repeat(rows.target, n_t)),
        **kw,
    )
    with torch.no_grad():
        out = target.targets(windows, float(gamma), float(rho_l))
    y = out.targets.double().numpy().reshape(P, n_t, H)
    err = np.full((P, W), np.nan)
    for a in range(n_t):
        for b in range(H):
            step = tiles[a, b]
            if step >= 0:
                err[:, step] = y[:, a, b] - truth.q[:, step]
    err[~rows.valid] = np.nan
    rv = (out.rho_var, out.rho_var_kept) if out.rho_var is not None else None
    return err, dict(out.diagnostics), rv


def _has_field(name: str) -> bool:
    from dataclasses import fields

    from drat_cli.api import TransferWindows

    return name in {f.name for f in fields(TransferWindows)}


def summarise(err: np.ndarray, spread: float, rng: np.random.Generator) -> dict[str, Any]:
    """Signed bias, RMSE and RMSE / spread over the valid rows, with percentile-bootstrap
    95 % CIs over pairs (pairs resampled with replacement, rows pooled)."""
    ok = np.isfinite(err)
    n = ok.sum(-1).astype(np.float64)
    e = np.where(ok, err, 0.0)
    s1, s2 = e.sum(-1), (e * e).sum(-1)
    keep = n > 0
    n, s1, s2 = n[keep], s1[keep], s2[keep]
    tot = n.sum()
    bias = float(s1.sum() / tot) if tot else math.nan
    rmse = float(math.sqrt(s2.sum() / tot)) if tot else math.nan
    idx = rng.integers(0, len(n), size=(BOOTSTRAP, len(n)))
    nb = n[idx].sum(-1)
    bb = s1[idx].sum(-1) / nb
    rb = np.sqrt(s2[idx].sum(-1) / nb)
    rel = spread if spread > 0 else math.nan

    def ci(x: np.ndarray) -> list[float]:
        return [float(np.percentile(x, 2.5)), float(np.percentile(x, 97.5))]

    return {
        "rows": int(tot),
        "pairs": int(len(n)),
        "bias": bias,
        "bias_ci": ci(bb),
        "rmse": rmse,
        "rmse_ci": ci(rb),
        "rel_rmse": rmse / rel,
        "rel_rmse_ci": [x / rel for x in ci(rb)],
    }


# -- one mismatch level -------------------------------------------------------------------
def family_of_level(s: EstimateSettings, level: float | None, spec: TargetSpec) -> Any:
    """The family at mismatch `level` (what a rollout worker builds for itself)."""
    from drat_cli.components import construct

    cfg = compose_level(s, level, spec)
    return construct("envs", cfg.env.name, cfg.env)


def run_level(
    p: Plan,
    level: float | None,
    report: Reporter,
    run: LoadedRun | None = None,
    pool: Any = None,
) -> dict[str, Any]:
    """Collect, fit, roll out the truth and judge every target at one mismatch level
    (`run`: a checkpoint's family, policy, critic and dynamics model)."""
    import torch

    from drat_cli.api import ValueTarget, optional_member
    from drat_cli.components import construct
    from drat_cli.reference_policies import REFERENCE_CONTROLLERS, GaussianPolicy
    from drat_cli.targets.estimators import rho_l_update
    from drat_cli.truth import RolloutSpec, SettableSim

    s = p.settings
    t0 = time.perf_counter()
    lvl = "none" if level is None else f"{level:g}"
    rng = np.random.default_rng([int(s.seed), 0 if level is None else int(round(level * 1000))])
    torch.manual_seed(int(s.seed))
    pi: Any
    mu: Any
    if run is not None:
        cfg, family = run.cfg, run.comps.family
        pi = mu = CheckpointPolicy(run.comps.base.agent, run.z, int(s.seed))
    else:
        cfg = compose_level(s, level, p.specs[0])
        family = construct("envs", cfg.env.name, cfg.env)
        controller = REFERENCE_CONTROLLERS[s.env][1]
        goals = np.asarray(family.tasks.goals)
        if goals.shape[-1] == 0:
            goals = np.zeros((len(family.tasks), 0))
        pi = GaussianPolicy(controller, goals, int(family.action_dim), float(s.pi_std))
        mu = GaussianPolicy(controller, goals, int(family.action_dim), float(s.mu_std))
    gamma = float(cfg.base.discount)
    scale = float(cfg.base.reward_scale)
    dense = str(getattr(cfg.base, "critic_reward", "sparse")) == "dense"
    spec = RolloutSpec(gamma, scale, dense, RolloutSpec.length_for(gamma), int(s.batch))
    targets = [build_target(s, level, sp) for sp in p.specs]
    T = int(family.max_path_length)
    width = max(1, min(T, max(int(t.horizon) for t in targets)))

    n_slots = min(int(s.batch), max(1, int(s.pairs) * width * 4))
    if pool is not None:  # the workers build this level's family themselves
        pool.key, pool.n_slots = ("level", level), n_slots
        pool.build_family = functools.partial(family_of_level, s, level, p.specs[0])
    report(f"mismatch {lvl}: collecting μ's trajectories", 0, 1)
    n_col = len(family.train_ids) * int(s.trajectories)
    data = collect(SettableSim(family, n_col), family, mu, int(s.trajectories), rng)
    rows = choose_rows(data, family, int(s.pairs), width, rng)
    sim = SettableSim(family, n_slots)
    needs_model = any(bool(t.needs_dynamics) or bool(t.needs_model_next) for t in targets)
    needs_next = any(bool(t.needs_model_next) for t in targets)
    P, W = rows.valid.shape
    obs_t = rows.obs[:, :-1].reshape(P * W, -1)
    act_t = rows.action.reshape(P * W, -1)
    model: Any = None
    model_info: dict[str, Any] = {}
    if needs_model:
        ensemble = run.comps.base.transfer.dynamics if run is not None else None
        if ensemble is not None:
            model_info = {"fitted": "the checkpoint's own ensemble"}
        elif s.oracle_model:  # the oracle needs the ensemble's normalisation only
            ensemble = fit_model(cfg, family, data, int(s.seed), normaliser_only=True)[0]
        else:
            report(f"mismatch {lvl}: fitting the dynamics model", 0, 1)
            ensemble, fit_out = fit_model(cfg, family, data, int(s.seed))
            model_info = {k: float(v) for k, v in fit_out.items()}
        if s.oracle_model:
            nxt = oracle_next_obs(sim, family, rows)
            model = OracleDynamics(ensemble, obs_t, act_t, nxt, float(s.oracle_std))
            model_info["model"] = f"oracle (std {s.oracle_std:g} in normalised units)"
        else:
            model = ensemble
            model_info["model"] = "ensemble (fitted as in training)"
    # the model's next states under task j (drae-mb, dr2): V_j and r_j there
    model_next_obs = None
    if needs_next:
        with torch.no_grad():
            pred = model.predict_next_obs(
                torch.as_tensor(np.repeat(rows.target, W)),
                torch.as_tensor(obs_t, dtype=torch.float32),
                torch.as_tensor(act_t, dtype=torch.float32),
            )
        model_next_obs = pred.double().numpy().reshape(P, W, -1)
    mn_state = None
    mn_ids = np.full((P, W), -1, dtype=np.int64)
    if model_next_obs is not None:
        mn_state = state_from_obs(family, model_next_obs, rows.state[:, :-1])

    def add_model_next(q: Queries) -> None:
        if mn_state is None:
            return
        full = sim.with_family_state(rows.full[:, :-1], mn_state)
        for pp in range(P):
            for tt in range(W):
                if rows.valid[pp, tt] and not bool(family.terminated(mn_state[pp, tt])):
                    mn_ids[pp, tt] = q.add(int(rows.target[pp]), full[pp, tt])

    report(f"mismatch {lvl}: rolling out the truth", 0, 1)
    truth, _, values, _ = true_values(
        family, sim, pi, rows, spec, rng, int(s.k_max), add_model_next, report, pool
    )
    v_model = np.where(mn_ids >= 0, values[np.maximum(mn_ids, 0)], 0.0)
    r_model = None
    if mn_state is not None:
        r_model = np.asarray(
            family.reward(rows.target[:, None], rows.state[:, :-1], rows.action, mn_state, dense),
            dtype=np.float64,
        )
    if run is None:
        log_pi = pi.log_prob(
            np.repeat(rows.target, W), rows.state[:, :-1].reshape(P * W, -1), act_t
        ).reshape(P, W)
    src_t = torch.as_tensor(rows.source)
    tgt_t = torch.as_tensor(rows.target)
    obs_w = torch.as_tensor(rows.obs[:, :-1], dtype=torch.float32)
    act_w = torch.as_tensor(rows.action, dtype=torch.float32)
    nobs_w = torch.as_tensor(rows.obs[:, 1:], dtype=torch.float32)
    valid_w = torch.as_tensor(rows.valid)
    results: list[dict[str, Any]] = []
    n_q = int(truth.v_id.max() + 1) if truth.v_id.size else 0
    n_all = max(n_q, int(values.shape[0]))
    critics: list[tuple[float | None, dict[str, np.ndarray]]] = []
    if run is not None:  # the run's critic under each row's z_j
        critic, log_pi = checkpoint_critic(run, rows, model_next_obs)
        critics.append((None, critic))
    for e_i, eta_f in enumerate(s.etas if run is None else ()):
        noise_rng = np.random.default_rng([int(s.seed), 7, e_i])
        eps_v = noise_rng.standard_normal(n_all)
        eps_q = noise_rng.standard_normal((P, W))
        sd = float(eta_f) * truth.spread

        def noisy(ids: np.ndarray, base: np.ndarray, eps: np.ndarray = eps_v, s_: float = sd):
            return base + s_ * np.where(ids >= 0, eps[np.maximum(ids, 0)], 0.0)

        critic = {
            "v": noisy(truth.v_id[:, :-1], truth.v),
            "v_next": noisy(truth.v_id[:, 1:], truth.v_next),
            "q": truth.q + sd * eps_q,
        }
        critic["v_target_next"] = critic["v_next"]  # the target network is the critic here
        if model_next_obs is not None:
            critic["v_model_next"] = noisy(mn_ids, v_model)
        critics.append((float(eta_f), critic))
    for e_i, (eta, critic) in enumerate(critics):
        if r_model is not None:
            critic["reward_model_next"] = r_model
        for spec_t, target in zip(p.specs, targets, strict=True):
            report(f"mismatch {lvl}, {_eta_label(eta)}: {spec_t.label}", 0, 1)
            with target_failures(spec_t.label):  # a target's own error: one paragraph
                rho_l = 0.0
                w_d, w_diag = target.dynamics_weights(
                    src_t, tgt_t, obs_w, act_w, nobs_w, model, rho_l, valid=valid_w
                )
                err, diag, rv = target_errors(
                    target, rows, truth, gamma, scale, w_d, log_pi, critic, rho_l
                )
                if bool(target.updates_rho_l) and rv is not None:
                    mode = str(optional_member(target, ValueTarget, "rho_l_mode"))
                    new = rho_l_update([rv[0]], [rv[1]], clip=mode != "mean")
                    if new is not None:  # Alg. 1 line 13, then line 10 with the new ρ_l
                        rho_l = float(new)
                        w_d, w_diag = target.dynamics_weights(
                            src_t, tgt_t, obs_w, act_w, nobs_w, model, rho_l, valid=valid_w
                        )
                        err, diag, rv = target_errors(
                            target, rows, truth, gamma, scale, w_d, log_pi, critic, rho_l
                        )
                wv = torch.as_tensor(w_d).double().numpy()[rows.valid]
                row = {
                    "target": spec_t.label,
                    "mismatch": level,
                    "eta": eta,
                    **summarise(err, truth.spread, np.random.default_rng([int(s.seed), 11, e_i])),
                    "w_d_mean": float(wv.mean()) if wv.size else math.nan,
                    "rho_l": rho_l,
                    "diagnostics": {k: float(v) for k, v in {**w_diag, **diag}.items()},
                }
            results.append(row)
    return {
        "mismatch": level,
        "truth": truth.info,
        "model": model_info,
        "rows": int(rows.valid.sum()),
        "pairs": P,
        "window": W,
        "discount": gamma,
        "reward_scale": scale,
        "seconds": time.perf_counter() - t0,
        "results": results,
    }


@contextmanager
def target_failures(label: str) -> Iterator[None]:
    """A target that raises while it is judged (a ValueError of its own checks, a bug in a
    plugin) stops `drat estimate` with one paragraph naming it, not a traceback."""
    try:
        yield
    except (ConfigError, discovery.PluginError):
        raise
    except Exception as exc:
        name = label.split(",", 1)[0]
        first = str(exc).strip().splitlines()
        raise discovery.PluginError(
            f"{discovery.label('targets', name)} failed while drat estimate judged {label!r}: "
            f"{type(exc).__name__}: {first[0] if first else ''}"
        ) from None


def eta_text(eta: float | None) -> str:
    """η as the table shows it ("ckpt": the checkpoint's critic)."""
    return "ckpt" if eta is None else f"{eta:g}"


def _eta_label(eta: float | None) -> str:
    return "the checkpoint's critic" if eta is None else f"eta {eta:g}"


def checkpoint_critic(
    run: LoadedRun, rows: Rows, model_next_obs: np.ndarray | None
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The run's V, min Q, V̄ and log π on the rows, every pair's under its target's z_j
    (the WindowCritic the transfer component evaluates windows with)."""
    import torch

    critic = run.comps.base.critic
    f = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
    z = run.z[torch.as_tensor(rows.target)]
    obs, nxt = f(rows.obs[:, :-1]), f(rows.obs[:, 1:])
    act, pre = f(rows.action), f(rows.pre_tanh)
    vals = critic.window_values(obs, act, pre, nxt, z, True)
    out = {
        "v": vals.v.double().numpy(),
        "q": vals.q.double().numpy(),
        "v_next": vals.v_next.double().numpy(),
        "v_target_next": vals.v_target_next.double().numpy(),
    }
    if model_next_obs is not None:
        mn = critic.window_values(obs, act, pre, f(model_next_obs), z, False)
        out["v_model_next"] = mn.v_target_next.double().numpy()
    return out, vals.log_pi.double().numpy()


def oracle_next_obs(sim: Any, family: Any, rows: Rows) -> np.ndarray:
    """`[K, P·W, obs_dim]`: every train task's true next observation of every row."""
    P, W = rows.valid.shape
    fulls = rows.full[:, :-1].reshape(P * W, -1)
    acts = rows.action.reshape(P * W, -1)
    tasks = np.asarray(family.train_ids, dtype=np.int64)
    out = np.zeros((len(tasks), P * W, family.obs_dim))
    n = P * W
    for ki, k in enumerate(tasks.tolist()):
        for start in range(0, n, sim.n):
            m = min(sim.n, n - start)
            f = fulls[start : start + m]
            a = acts[start : start + m]
            if m < sim.n:
                f = np.concatenate([f, np.repeat(f[-1:], sim.n - m, axis=0)])
                a = np.concatenate([a, np.repeat(a[-1:], sim.n - m, axis=0)])
            sim.set_tasks(np.full(sim.n, k))
            sim.set_state(f)
            o = sim.step(a, np.arange(sim.n) < m).obs
            out[ki, start : start + m] = o[:m]
    return out


# -- the whole command --------------------------------------------------------------------
def run_estimate(p: Plan, report: Reporter) -> dict[str, Any]:
    from drat_cli.perf import set_threads

    s = p.settings
    t0 = time.perf_counter()
    set_threads(int(s.threads))
    run = None
    if s.checkpoint is not None:
        report("loading the checkpoint", 0, 1)
        run = load_run(Path(s.checkpoint), int(s.seed))
    from drat_cli.truth import rollout_pool

    # the rollout workers (each builds its own simulator of each level's family)
    pool = rollout_pool(int(s.workers)) if run is None else None
    try:
        levels = [run_level(p, level, report, run, pool) for level in p.levels]
    finally:
        if pool is not None:
            pool.close()
    result = {
        "env": s.env,
        "targets": [sp.label for sp in p.specs],
        "seed": s.seed,
        "preset": s.preset,
        "overrides": list(s.overrides),
        "pairs": s.pairs,
        "etas": [float(e) for e in s.etas] if run is None else [None],
        "checkpoint": None if s.checkpoint is None else str(s.checkpoint),
        "mismatch": [lv["mismatch"] for lv in levels],
        "policy": {
            "pi": f"{p.controller_label} + N(0, {s.pi_std:g}^2) per action dim (under z_j: "
            "the target task's goal)",
            "mu": f"{p.controller_label} + N(0, {s.mu_std:g}^2) per action dim (the source "
            "task's goal)",
        },
        "critic": "truth + N(0, (eta * spread)^2), spread = std of Q_j^pi over the rows"
        if run is None
        else "the checkpoint's critic (V, min Q, target V) under z_j",
        "model": "oracle" if s.oracle_model else "ensemble",
        "notes": p.notes,
        "levels": levels,
        "seconds": time.perf_counter() - t0,
    }
    return result


def rows_table(result: dict[str, Any]) -> list[dict[str, Any]]:
    return [r for lv in result["levels"] for r in lv["results"]]


def _fmt_ci(x: float, ci: Sequence[float]) -> str:
    return f"{x:.3g} [{ci[0]:.3g}, {ci[1]:.3g}]"


def markdown(result: dict[str, Any]) -> str:
    lines = [
        f"# drat estimate: {result['env']} ({result['model']} model, seed {result['seed']})",
        "",
        f"- π: {result['policy']['pi']}",
        f"- μ: {result['policy']['mu']}",
        f"- critic: {result['critic']}",
        "",
        "| mismatch | η | target | bias [95 % CI] | RMSE [95 % CI] | RMSE / spread | "
        "mean w_d | rows |",
        "|---:|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows_table(result):
        m = "none" if r["mismatch"] is None else f"{r['mismatch']:g}"
        lines.append(
            f"| {m} | {eta_text(r['eta'])} | {r['target']} | {_fmt_ci(r['bias'], r['bias_ci'])} | "
            f"{_fmt_ci(r['rmse'], r['rmse_ci'])} | {r['rel_rmse']:.3f} | {r['w_d_mean']:.3g} | "
            f"{r['rows']} |"
        )
    lines += ["", "| mismatch | K | truth SE / spread (Q) | spread | rollouts | seconds |"]
    lines.append("|---:|---:|---:|---:|---:|---:|")
    for lv in result["levels"]:
        t = lv["truth"]
        m = "none" if lv["mismatch"] is None else f"{lv['mismatch']:g}"
        lines.append(
            f"| {m} | {t['k']} | {t['q_se_rms_over_spread']:.4f} | {t['spread_q']:.4g} | "
            f"{t['rollouts']} | {lv['seconds']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def figure(result: dict[str, Any], path: Path) -> None:
    """RMSE / spread and signed bias against mismatch, one line per target, a column per η."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    etas = result["etas"]
    fig, axes = plt.subplots(2, len(etas), figsize=(4.2 * len(etas), 6.4), squeeze=False)
    rows = rows_table(result)
    for c, eta in enumerate(etas):
        for label in result["targets"]:
            rs = [r for r in rows if r["target"] == label and r["eta"] == eta]
            x = [0.0 if r["mismatch"] is None else r["mismatch"] for r in rs]
            for ax, key in ((axes[0][c], "rmse"), (axes[1][c], "bias")):
                spread = [
                    lv["truth"]["spread_q"] or 1.0
                    for lv in result["levels"]
                    for r in lv["results"]
                    if r["target"] == label and r["eta"] == eta
                ]
                y = [r[key] / sp for r, sp in zip(rs, spread, strict=True)]
                lo = [r[f"{key}_ci"][0] / sp for r, sp in zip(rs, spread, strict=True)]
                hi = [r[f"{key}_ci"][1] / sp for r, sp in zip(rs, spread, strict=True)]
                err = [np.subtract(y, lo), np.subtract(hi, y)]
                ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=label)
        axes[0][c].set_title(f"η = {eta:g}" if eta is not None else "the checkpoint's critic")
        axes[0][c].set_ylabel("RMSE / spread of Q_j^π")
        axes[1][c].set_ylabel("bias / spread of Q_j^π")
        axes[1][c].axhline(0.0, color="grey", lw=0.8)
        for r_ in range(2):
            axes[r_][c].set_xlabel("dynamics mismatch (env.log_scale_limit)")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{result['env']}: critic targets vs the simulator's truth ({result['model']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(result: dict[str, Any], out: Path) -> dict[str, Path]:
    from drat_cli.json_safe import json_safe

    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "estimate.json", "md": out / "estimate.md", "png": out / "estimate.png"}
    paths["json"].write_text(json.dumps(json_safe(result), indent=2, allow_nan=False) + "\n")
    paths["md"].write_text(markdown(result))
    figure(result, paths["png"])
    return paths
