"""The `mjx` backend: MuJoCo XLA (JAX), every slot advanced by one compiled, vmap-ed call.

On an accelerator one batched XLA program for thousands of slots replaces the `mujoco`
backend's host loop over MjData; on CPU it is slower (bench/bench_backends.py), and it is
here so that collection can move to a GPU with the networks (`run.device`).

What stays on the host is the `mujoco` backend's: each task's model is the nominal model
with the task's multipliers and `mj_setConst` (`rand_params.apply_params`), and reset
noise is drawn from the caller's generator by the family, so both backends give the same
trajectories (to 1e-9 in float64; tests/test_mjx.py). Only the model fields that differ
between the family's tasks are stacked, `[n_slots, ...]`, and passed to the compiled step
as arguments; the rest of the model is a constant of the program. `set_tasks` rewrites
rows of those arrays, so swapping tasks never recompiles. Frame skip runs inside the
compiled step (`lax.fori_loop` over `mjx.step`).

Compiled programs go to JAX's persistent cache (`$JAX_COMPILATION_CACHE_DIR`, else
`~/.cache/drat/jax`), so a second run of the same family and slot count skips most of the
first call's compile time. jax and mujoco-mjx are imported only here, when an env is made.
"""

from __future__ import annotations

import contextlib
import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from drat_cli.api import Backend
from drat_cli.backends.slots import SlotVecEnv, check_pairing
from drat_cli.envs.rand_params import apply_params

EXTRA_MESSAGE = (
    "the mjx backend runs MuJoCo on JAX (the mujoco-mjx package), and jax or mujoco-mjx is "
    "not installed in this environment. Install the extra that brings them, "
    "`pip install 'drat-cli[jax]'` (or `pip install -e '.[jax]'` in a checkout), then run "
    "again; the mujoco and dm-control backends do not need it."
)
PRECISIONS = ("float64", "float32")
DEFAULT_CACHE = Path("~/.cache/drat/jax")


class MissingExtraError(ValueError):
    """jax or mujoco-mjx is missing (a ValueError: the run is refused, exit code 2)."""


@dataclass
class MjxConfig:
    # float64 matches the `mujoco` backend to 1e-9; float32 (1e-4) is the fast choice on
    # GPUs; one precision per process (JAX's 64-bit switch is process-wide)
    precision: str = "float64"
    cache_dir: str = ""  # empty: $JAX_COMPILATION_CACHE_DIR, else ~/.cache/drat/jax

    RANGES: ClassVar[dict[str, str]] = {"precision": "{float64, float32}"}


def require_mjx() -> tuple[Any, Any]:
    """(jax, mujoco.mjx), or a clear error naming the `[jax]` extra."""
    try:
        import jax

        # mujoco-mjx prints a line when its optional warp backend is absent
        with contextlib.redirect_stdout(io.StringIO()):
            from mujoco import mjx
    except ImportError:
        raise MissingExtraError(EXTRA_MESSAGE) from None
    return jax, mjx


_PRECISION: list[bool] = []  # the process's x64 setting, once the first env chose it


def set_precision(jax: Any, precision: str) -> bool:
    """Switch JAX's 64-bit mode for `precision`, once per process; returns x64.

    JAX's x64 switch is process-wide, and programs traced under one setting must not meet
    the other (MJX's RK4 step fails to lower when they do), so a process runs one precision.
    """
    x64 = precision == "float64"
    if _PRECISION and _PRECISION[0] != x64:
        raise ValueError(
            f"the mjx backend runs one precision per process, and this process already "
            f"runs {PRECISIONS[0] if _PRECISION[0] else PRECISIONS[1]}; start another "
            f"process for {precision}."
        )
    if not _PRECISION:
        jax.config.update("jax_enable_x64", x64)
        _PRECISION.append(x64)
    return x64


def enable_compilation_cache(jax: Any, cache_dir: str = "") -> None:
    """Point JAX's persistent compilation cache at `cache_dir` unless one is set already."""
    if jax.config.jax_compilation_cache_dir and not cache_dir:
        return  # $JAX_COMPILATION_CACHE_DIR or the caller's own choice
    path = Path(cache_dir or os.path.expanduser(DEFAULT_CACHE))
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))


def task_fields(family: Any, base: Any) -> tuple[list[str], dict[str, np.ndarray]]:
    """The model arrays that differ between the family's tasks, and their values per task.

    Every task is applied (multipliers, `mj_setConst`) to one copy of the nominal model, as
    the `mujoco` backend applies tasks to its slots; a field is kept when any task changes
    it. Returns the field names and `{name: [n_tasks, *shape]}`.
    """
    import copy

    import mujoco

    scratch = copy.deepcopy(base)
    data = mujoco.MjData(scratch)
    names = [
        n for n in dir(base) if not n.startswith("_") and isinstance(getattr(base, n), np.ndarray)
    ]
    nominal = {n: np.array(getattr(base, n)) for n in names}
    rows: dict[str, list[np.ndarray]] = {n: [] for n in names}
    for task_id in range(len(family.tasks)):
        apply_params(scratch, data, family.nominal, family.task_params(task_id))
        for n in names:
            rows[n].append(np.array(getattr(scratch, n)))
    varying = [n for n in names if any(not np.array_equal(r, nominal[n]) for r in rows[n])]
    return varying, {n: np.stack(rows[n]) for n in varying}


def batched_programs(mjx_model: Any, frame_skip: int, jax: Any, mjx: Any) -> tuple[Any, Any]:
    """The jit-ed (step, reset) over slots for one nominal model.

    `step(fields, data, ctrl, active)` advances the active slots `frame_skip` physics steps
    with their own `fields` and returns (data, qpos, qvel); `reset(data, qpos, qvel, mask)`
    puts fresh data at (qpos, qvel) into the masked slots. The carried data keep the dtypes
    of `mjx.make_data` (MJX's contact ids come out of a step as int64 under x64).
    """
    jnp = jax.numpy
    template = mjx.make_data(mjx_model)

    def cast_like(new: Any, old: Any) -> Any:
        return jax.tree.map(lambda a, b: a.astype(b.dtype), new, old)

    def select(mask: Any, new: Any, old: Any) -> Any:
        def pick(a: Any, b: Any) -> Any:
            return jnp.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)

        return jax.tree.map(pick, new, old)

    def advance_one(fields: dict[str, Any], data: Any, ctrl: Any) -> Any:
        model = mjx_model.tree_replace(fields)
        start = data.replace(ctrl=ctrl.astype(data.ctrl.dtype))
        return jax.lax.fori_loop(
            0, frame_skip, lambda _, d: cast_like(mjx.step(model, d), start), start
        )

    def step(fields: dict[str, Any], data: Any, ctrl: Any, active: Any) -> Any:
        new = select(active, jax.vmap(advance_one)(fields, data, ctrl), data)
        return new, new.qpos, new.qvel

    def reset(data: Any, qpos: Any, qvel: Any, mask: Any) -> Any:
        n = qpos.shape[0]
        fresh = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), template)
        fresh = fresh.replace(
            qpos=qpos.astype(fresh.qpos.dtype), qvel=qvel.astype(fresh.qvel.dtype)
        )
        return select(mask, fresh, data)

    return jax.jit(step), jax.jit(reset)


@dataclass
class Programs:
    """One nominal model's compiled programs, the empty data they start from, field dtypes."""

    step: Any
    reset: Any
    template: Any
    dtypes: dict[str, Any]

    @classmethod
    def build(cls, family: Any, base: Any, fields: list[str], jax: Any, mjx: Any) -> Programs:
        try:
            mjx_model = mjx.put_model(base)
        except NotImplementedError as exc:
            raise ValueError(
                f"MJX cannot simulate env {family.name!r}: its model uses a feature MJX "
                f"does not implement ({exc}); use --backend mujoco."
            ) from None
        missing = [n for n in fields if not hasattr(mjx_model, n)]
        if missing:
            raise ValueError(
                f"env {family.name!r}: its tasks change model fields that MJX keeps "
                f"elsewhere ({', '.join(missing)}); use --backend mujoco."
            )
        step, reset = batched_programs(mjx_model, int(family.frame_skip), jax, mjx)
        dtypes = {n: getattr(mjx_model, n).dtype for n in fields}
        return cls(step, reset, mjx.make_data(mjx_model), dtypes)


# (MJCF, asset names, frame skip, float64) -> Programs, for the life of the process
_PROGRAMS: dict[tuple[str, tuple[str, ...], int, bool], Programs] = {}


class MjxVecEnv(SlotVecEnv):
    """Slots held as one batched `mjx.Data`, stepped by one compiled call."""

    def __init__(self, family: Any, n_slots: int, cfg: MjxConfig | None = None) -> None:
        self.cfg = cfg or MjxConfig()
        if self.cfg.precision not in PRECISIONS:
            raise ValueError(
                f"mjx precision {self.cfg.precision!r} is not one of {', '.join(PRECISIONS)}."
            )
        super().__init__(family, n_slots)

    def _build(self) -> None:
        import mujoco

        jax, mjx = require_mjx()
        enable_compilation_cache(jax, self.cfg.cache_dir)
        self._jax = jax
        self._x64 = set_precision(jax, self.cfg.precision)
        fam = self.family
        if fam.n_obs_extra:
            raise ValueError(
                f"env {fam.name!r} observes simulator quantities beyond qpos and qvel, which "
                "the mjx backend does not compute; use --backend mujoco."
            )
        base = mujoco.MjModel.from_xml_string(fam.model_xml(), fam.model_assets())
        self.field_names, self._per_task = task_fields(fam, base)
        key = (fam.model_xml(), tuple(sorted(fam.model_assets())), int(fam.frame_skip), self._x64)
        if key not in _PROGRAMS:  # envs of one model share their compiled programs
            _PROGRAMS[key] = Programs.build(fam, base, self.field_names, jax, mjx)
        programs = _PROGRAMS[key]
        self._dtypes = programs.dtypes
        self._step_fn, self._reset_fn = programs.step, programs.reset
        self._data = jax.tree.map(
            lambda x: jax.numpy.broadcast_to(x, (self.n, *x.shape)), programs.template
        )
        self._rows = {
            n: np.empty((self.n, *v.shape[1:]), dtype=np.float64) for n, v in self._per_task.items()
        }
        self._fields: dict[str, Any] | None = None  # on the device; None: rows changed
        self._nq = int(fam.nq)
        self._nqv = int(fam.nq + fam.nv)

    def _apply_task(self, slot: int, task_id: int) -> None:
        for name, values in self._per_task.items():
            self._rows[name][slot] = values[task_id]
        self._fields = None

    def _device_fields(self) -> dict[str, Any]:
        if self._fields is None:
            jnp = self._jax.numpy
            self._fields = {n: jnp.asarray(v, dtype=self._dtypes[n]) for n, v in self._rows.items()}
        return self._fields

    def _reset_slots(self, rng: np.random.Generator, slots: np.ndarray) -> None:
        qpos, qvel = self.family.initial_qpos_qvel(rng, len(slots))
        all_qpos = np.zeros((self.n, self._nq))
        all_qvel = np.zeros((self.n, self._nqv - self._nq))
        all_qpos[slots], all_qvel[slots] = qpos, qvel
        mask = np.zeros(self.n, dtype=bool)
        mask[slots] = True
        self._data = self._reset_fn(self._data, all_qpos, all_qvel, mask)
        self.state[slots, : self._nq] = np.asarray(self._data.qpos)[slots]
        self.state[slots, self._nq : self._nqv] = np.asarray(self._data.qvel)[slots]

    def _advance(self, ctrl: np.ndarray, slots: np.ndarray) -> None:
        active = np.zeros(self.n, dtype=bool)
        active[slots] = True
        self._data, qpos, qvel = self._step_fn(self._device_fields(), self._data, ctrl, active)
        qpos, qvel = np.asarray(qpos), np.asarray(qvel)
        self.state[slots, : self._nq] = qpos[slots]
        self.state[slots, self._nq : self._nqv] = qvel[slots]


class MjxBackend:
    """Builds `MjxVecEnv`s for families that list "mjx" among their backends."""

    Config: ClassVar[type] = MjxConfig
    name = "mjx"
    family_protocol: ClassVar[type | None] = None  # none declared: `drat check` checks none

    def __init__(self, cfg: MjxConfig | None = None) -> None:
        self.cfg = cfg or MjxConfig()

    def make(self, family: Any, n_slots: int) -> MjxVecEnv:
        check_pairing(self.name, family)
        require_mjx()  # the missing extra before anything else
        return MjxVecEnv(family, n_slots, self.cfg)


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[Backend] = MjxBackend
