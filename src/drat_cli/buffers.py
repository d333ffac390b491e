"""Per-task replay buffers: preallocated tensors `[n_tasks, capacity, ...]`, an episode index.

One tensor per field for all tasks lets a meta-batch of `B` tasks × `b` transitions be
drawn with a single gather. Storage grows 1.25× (whole blocks) up to `max_size`
transitions per task, then becomes a ring. Every transition carries what sample transfer needs
(docs/design.md, "What is stored"): the simulator states the reward functions read and the
behaviour policy's log-probability.

The buffers are the one trajectory store of a run. Relabelers do not keep copies: they read
whole trajectories through the episode index, which records for every stored trajectory
its task, where it starts in its task's stream and how many steps it has, in arrival order
over all tasks. A trajectory the ring has (partly) overwritten drops out of the index.

`move_episodes` moves stored trajectories to other tasks (HFR as its authors run it): they
keep their ids, their transitions join the new task's stream and leave the old one's, whose
later transitions close the gap, and the store's views (`EpisodeSubset`, PEARL's encoder
buffers) follow them. Each task's valid transitions are always one contiguous stretch of
its stream, the `size` newest of the `written`.
"""

from __future__ import annotations

import weakref
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from drat_cli.api import Episodes

INITIAL_CAPACITY = 1024
GROWTH = 1.25  # capacity grows by this factor (in whole INITIAL_CAPACITY blocks), not 2

FieldSpec = tuple[tuple[int, ...], torch.dtype]


def transition_fields(obs_dim: int, state_dim: int, action_dim: int) -> dict[str, FieldSpec]:
    """Field name → (per-transition shape, dtype): the fields of every stored transition
    (obs, action, pre_tanh_action, next_obs `float32`; state, next_state `float64`;
    reward, dense_reward, behaviour_logp `float32` scalars; terminal `bool`). A base builds
    its `TaskBuffers` with these, and relabelers read them back as `Episodes.data`."""
    f32 = torch.float32
    return {
        "obs": ((obs_dim,), f32),
        "action": ((action_dim,), f32),
        "pre_tanh_action": ((action_dim,), f32),
        "next_obs": ((obs_dim,), f32),
        # float64: relabelling recomputes rewards from these, and rounding them to float32
        # would move rewards (see docs/benchmarks.md, memory)
        "state": ((state_dim,), torch.float64),
        "next_state": ((state_dim,), torch.float64),
        "reward": ((), f32),
        "dense_reward": ((), f32),
        "terminal": ((), torch.bool),
        "behaviour_logp": ((), f32),
    }


class TaskBuffers:
    """Replay storage for `n_tasks` tasks; `size[k]` transitions are valid for task k.

    The one trajectory store of a run: a base adds each collected trajectory with
    `add_path(task, path)` (arrays `[L, ...]` named as `transition_fields`), draws its
    meta-batches with `sample(task_ids, n, generator)` (`[len(task_ids), n, ...]` tensors)
    and hands the store to `SampleTransfer.prepare`. Relabelers read it as an
    `EpisodeStore`: `recent_episodes(n)`, `latest_episodes(task_ids, k)` (episode ids)
    and `episodes(ids, T, names)`, an `Episodes` of numpy arrays (`.data[name]`
    `[M, T, ...]`, `.valid[M, T]`, `.length[M]`, `.source[M]`, `.seq[M]`). The transfer
    component also reads `task_view(k)` (p_ψ's training data), `n_episodes` and, for MOVE
    relabelers, `move_episodes`. Public state: `n_episodes` (episodes ever added, the
    next id), `size[n_tasks]` (valid transitions per task), `data[name]`
    (`[rows, capacity, ...]` tensors, one row per stored task; read through the methods).

    Storage rows exist only for `tasks` (default: all), the tasks that are ever written (a
    base stores train tasks only; test tasks cost nothing). With `index_episodes` (the
    default) every `add_path` is one episode of the index; the encoder buffers, which are
    cleared every iteration and never read by episode, skip it.
    """

    def __init__(
        self,
        n_tasks: int,
        fields: Mapping[str, FieldSpec],
        max_size: int,
        index_episodes: bool = True,
        tasks: np.ndarray | None = None,
    ) -> None:
        self.n_tasks = int(n_tasks)
        self.fields = dict(fields)
        self.max_size = int(max_size)
        stored = np.arange(self.n_tasks) if tasks is None else np.asarray(tasks, dtype=np.int64)
        self.row = np.full(self.n_tasks, -1, dtype=np.int64)  # task id -> storage row
        self.row[stored] = np.arange(len(stored))
        self.n_rows = len(stored)
        self.capacity = min(INITIAL_CAPACITY, self.max_size)
        self.data = {
            name: torch.zeros((self.n_rows, self.capacity, *shape), dtype=dtype)
            for name, (shape, dtype) in self.fields.items()
        }
        self._views()
        self.size = np.zeros(self.n_tasks, dtype=np.int64)
        self.ptr = np.zeros(self.n_tasks, dtype=np.int64)
        self.index_episodes = bool(index_episodes)
        # transitions written to each task since its last clear (positions never wrap here)
        self.written = np.zeros(self.n_tasks, dtype=np.int64)
        self.n_episodes = 0  # episodes ever added: the next episode's id
        self._ep = _EpisodeIndex()
        # the EpisodeSubsets of this store, told when an episode moves (weak: a view the
        # base drops goes away)
        self._subsets: list[weakref.ReferenceType[EpisodeSubset]] = []

    def _views(self) -> None:
        """Numpy views of the storage: writes of whole trajectories are plain slice copies."""
        self._np = {name: t.numpy() for name, t in self.data.items()}

    def _rows(self, task_ids: np.ndarray) -> np.ndarray:
        rows = self.row[np.asarray(task_ids, dtype=np.int64)]
        if np.any(rows < 0):
            bad = sorted(set(np.asarray(task_ids)[rows < 0].tolist()))
            raise KeyError(f"tasks {bad} have no storage in these buffers")
        return rows

    def _grow(self, needed: int) -> None:
        block = INITIAL_CAPACITY
        new_cap = self.capacity
        while new_cap < needed and new_cap < self.max_size:
            new_cap = min(-(-int(GROWTH * new_cap) // block) * block, self.max_size)
        if new_cap == self.capacity:
            return
        self._np = {}  # the views would keep every old tensor alive until the last copy
        # storage grown during a rollout (under inference_mode) must stay normal tensors:
        # moving episodes (HFR) later updates it in place, which inference tensors refuse
        with torch.inference_mode(False):
            for name in list(self.data):  # one field at a time: old and new coexist briefly
                shape, dtype = self.fields[name]
                new = torch.zeros((self.n_rows, new_cap, *shape), dtype=dtype)
                new[:, : self.capacity] = self.data[name]
                self.data[name] = new
                del new
        self.capacity = new_cap
        self._views()

    def add_path(self, task: int, path: Mapping[str, np.ndarray | torch.Tensor]) -> int:
        """Append one trajectory (arrays `[L, ...]`) to task `task`; returns its episode id
        (-1 for an empty path). Fields of `path` the buffer does not store are ignored."""
        length = int(len(path["obs"]))
        if length == 0:
            return -1
        start = self._write(task, path, length)
        episode = -1
        if self.index_episodes:
            episode = self.n_episodes
            self._ep.append(episode, int(task), start, length)
            self.n_episodes += 1
        return episode

    def _write(self, task: int, path: Mapping[str, np.ndarray | torch.Tensor], length: int) -> int:
        """Append `length` transitions to task `task`'s stream; returns where they start (in
        the stream's positions, which never wrap; storage row `position % capacity`)."""
        if length > self.max_size:
            raise ValueError(f"a path of {length} steps does not fit max_size {self.max_size}")
        row = int(self._rows(np.array([task]))[0])
        self._grow(int(self.ptr[task]) + length)
        start = int(self.ptr[task])
        head = min(length, self.capacity - start)  # the rest wraps to the ring's start
        for name, array in self._np.items():
            value = path[name]
            if isinstance(value, torch.Tensor):
                value = value.detach().cpu().numpy()
            value = np.asarray(value).reshape(length, *array.shape[2:])
            array[row, start : start + head] = value[:head]
            if head < length:
                array[row, : length - head] = value[head:]
        written = int(self.written[task])
        self.written[task] += length
        self.ptr[task] = (
            (start + length) % self.max_size if self.capacity == self.max_size else (start + length)
        )
        self.size[task] = min(int(self.size[task]) + length, self.max_size)
        return written

    def clear(self, task: int) -> None:
        self.size[task] = 0
        self.ptr[task] = 0
        self.written[task] = 0
        if self.index_episodes:
            self._ep.drop_task(int(task))

    def sample(
        self,
        task_ids: np.ndarray,
        batch_size: int,
        generator: torch.Generator,
        names: Sequence[str] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Uniform sample with replacement: `[len(task_ids), batch_size, ...]` per field."""
        task_ids = np.asarray(task_ids)
        sizes = self.size[task_ids]
        if np.any(sizes == 0):
            empty = sorted(set(task_ids[sizes == 0].tolist()))
            raise RuntimeError(f"cannot sample from empty buffers of tasks {empty}")
        u = torch.rand((len(task_ids), batch_size), generator=generator, dtype=torch.float64)
        idx = (u * torch.from_numpy(sizes)[:, None]).long()
        oldest = self._oldest_row(task_ids)
        if oldest.any():  # a ring a move has left a gap in: the valid rows start there
            idx = (idx + torch.from_numpy(oldest)[:, None]) % self.capacity
        rows = torch.from_numpy(self._rows(task_ids))[:, None]
        names = names or tuple(self.data)
        return {name: self.data[name][rows, idx] for name in names}

    def _oldest_row(self, task_ids: np.ndarray) -> np.ndarray:
        """Storage row of each task's oldest valid transition, 0 where every row is valid.

        The valid transitions are the stream positions `written − size … written − 1`, at rows
        `position % capacity`: rows `0 … size − 1` until the ring first wraps, every row once
        it is full. Only a move out of a full ring leaves a gap (`size < capacity` with
        `written > size`). Where every row is valid, row `idx` itself is used (any rotation is
        as uniform; this one keeps the draws of buffers that never moved an episode)."""
        task_ids = np.asarray(task_ids, dtype=np.int64)
        size, written = self.size[task_ids], self.written[task_ids]
        return np.where(size == self.capacity, 0, (written - size) % self.capacity)

    def stream_positions(
        self, task_ids: np.ndarray, offsets: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Storage (row, column) of transitions given by their offset in arrival order from
        each task's oldest valid transition: `task_ids[n]`, `offsets[n, ...]` (long, each in
        `0 … size − 1`). Unlike `sample`'s rows, consecutive offsets are consecutive steps of
        the stream even in a wrapped ring, so a trajectory's earlier steps are at smaller
        offsets (the mql base reads history windows this way, docs/design.md)."""
        task_ids = np.asarray(task_ids, dtype=np.int64)
        first = (self.written[task_ids] - self.size[task_ids]) % self.capacity
        extra = (1,) * (offsets.dim() - 1)
        first_t = torch.from_numpy(first).view(-1, *extra)
        rows = torch.from_numpy(self._rows(task_ids)).view(-1, *extra).expand_as(offsets)
        return rows, (offsets + first_t) % self.capacity

    def task_view(self, task: int, names: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
        """The valid transitions of one task, oldest first."""
        n = int(self.size[task])
        names = names or tuple(self.data)
        row = int(self._rows(np.array([task]))[0])
        first = (int(self.written[task]) - n) % self.capacity  # the oldest valid row
        if first == 0:
            return {name: self.data[name][row, :n] for name in names}
        order = torch.from_numpy((first + np.arange(n)) % self.capacity)
        return {name: self.data[name][row, order] for name in names}

    # -- the episode index ----------------------------------------------------------------
    def _intact(self) -> np.ndarray:
        """Mask over index entries: the episode's first step has not been overwritten."""
        ep = self._ep
        oldest = self.written[ep.task] - self.size[ep.task]
        return ep.start >= oldest

    def recent_episodes(self, n: int) -> np.ndarray:
        """Ids of the stored episodes among the `n` most recently added (all tasks), oldest
        first."""
        ep = self._ep
        last = np.flatnonzero(ep.seq >= self.n_episodes - int(n))
        return ep.seq[last[self._intact()[last]]]

    def latest_episodes(self, task_ids: np.ndarray, k: int) -> np.ndarray:
        """Ids of each task's `k` most recent stored episodes: tasks in ascending order,
        newest first within a task; tasks without episodes give none."""
        ep = self._ep
        intact = self._intact()
        out = []
        for task in np.unique(np.asarray(task_ids, dtype=np.int64)):
            own = np.flatnonzero((ep.task == task) & intact)
            out.append(ep.seq[own[::-1][: int(k)]])
        return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)

    def episode_start_obs(self, task: int) -> torch.Tensor:
        """Observations at the first step of task `task`'s stored episodes, oldest first."""
        ep = self._ep
        own = np.flatnonzero((ep.task == task) & self._intact())
        pos = torch.from_numpy(ep.start[own] % self.capacity)
        return self.data["obs"][int(self._rows(np.array([task]))[0]), pos]

    def episodes(
        self, ids: np.ndarray, horizon: int, names: Sequence[str] | None = None
    ) -> Episodes:
        """The episodes `ids` as zero-padded numpy arrays `[M, horizon, ...]` (one gather)."""
        ep = self._ep
        at = self._locate(ids)
        task, start, length = ep.task[at], ep.start[at], ep.length[at]
        if len(at) and int(length.max()) > horizon:
            raise ValueError(f"an episode of {int(length.max())} steps exceeds {horizon}")
        valid = np.arange(horizon)[None, :] < length[:, None]
        pos = (start[:, None] + np.minimum(np.arange(horizon)[None, :], length[:, None] - 1)) % (
            self.capacity
        )
        rows, cols = torch.from_numpy(self._rows(task))[:, None], torch.from_numpy(pos)
        valid_t = torch.from_numpy(valid)
        data = {}
        for name in names or tuple(self.data):
            x = self.data[name][rows, cols]
            mask = valid_t.reshape(valid_t.shape + (1,) * (x.dim() - 2))
            data[name] = torch.where(mask, x, torch.zeros((), dtype=x.dtype)).numpy()
        return Episodes(
            data=data,
            valid=valid,
            length=length.copy(),
            source=task.copy(),
            seq=np.asarray(ids, dtype=np.int64).copy(),
        )

    def holds(self, ids: np.ndarray, task: int) -> np.ndarray:
        """`[M]` bool: episode `ids[m]` is stored, intact, under task `task`."""
        ep = self._ep
        ids = np.asarray(ids, dtype=np.int64)
        at = np.minimum(np.searchsorted(ep.seq, ids), max(len(ep.seq) - 1, 0))
        if len(ep.seq) == 0:
            return np.zeros(len(ids), dtype=bool)
        return (ep.seq[at] == ids) & (ep.task[at] == task) & self._intact()[at]

    def _locate(self, ids: np.ndarray) -> np.ndarray:
        """Positions in the index of the episodes `ids` (KeyError for ids it does not hold)."""
        ep = self._ep
        ids = np.asarray(ids, dtype=np.int64)
        at = np.searchsorted(ep.seq, ids)
        if len(at) and (at.max() >= len(ep.seq) or not np.array_equal(ep.seq[at], ids)):
            raise KeyError("episode ids not in the index (overwritten or cleared)")
        return at

    # -- moving episodes between tasks ------------------------------------------------
    def move_episodes(
        self,
        ids: np.ndarray,
        tasks: np.ndarray,
        replace: Mapping[str, np.ndarray] | None = None,
    ) -> int:
        """Move the stored episodes `ids[M]` to the tasks `tasks[M]`; returns how many moved.

        An episode keeps its id (so its place in the arrival order, `recent_episodes`). Its
        transitions are appended to the new task's stream as `add_path` appends, with the
        fields of `replace` (`name -> [M, T, ...]`, T at least the episode's length, its first
        `length` steps used: rewards relabelled under the new task) in place of the stored
        ones and every other field as stored. They leave the old task's stream: its later
        transitions close the gap, so that task's sampling, `task_view`, start states and
        episodes never return them again. Every EpisodeSubset of this store that holds a
        moved episode for its old task holds it for the new one instead (appended last).
        Episodes whose new task is their own stay where they are. Ids must be distinct,
        stored and intact (KeyError otherwise).
        """
        ids = np.asarray(ids, dtype=np.int64)
        tasks = np.asarray(tasks, dtype=np.int64)
        if ids.shape != tasks.shape or ids.ndim != 1:
            raise ValueError(f"ids {ids.shape} and tasks {tasks.shape} must be matching vectors")
        if not self.index_episodes:
            raise RuntimeError("buffers without an episode index cannot move episodes")
        if len(np.unique(ids)) != len(ids):
            raise ValueError("an episode can move only once per call")
        ep = self._ep
        at = self._locate(ids)
        if len(at) and not self._intact()[at].all():
            raise KeyError("episodes the ring has overwritten cannot move")
        self._rows(tasks)  # every new task has storage
        go = np.flatnonzero(ep.task[at] != tasks)
        if len(go) == 0:
            return 0
        at, ids, tasks = at[go], ids[go], tasks[go]
        source = ep.task[at].copy()
        # 1. read the moving episodes, every field, before anything is written
        paths = []
        for m, a, task in zip(go, at, source, strict=True):
            length = int(ep.length[a])
            pos = (int(ep.start[a]) + np.arange(length)) % self.capacity
            row = int(self.row[task])
            path = {name: array[row, pos].copy() for name, array in self._np.items()}
            for name, value in (replace or {}).items():
                if name not in path:
                    raise KeyError(f"field {name!r} is not stored")
                path[name] = np.asarray(value[m][:length]).astype(path[name].dtype)
            paths.append(path)
        # 2. close the gaps they leave in their old tasks' streams
        for task in np.unique(source):
            self._cut(int(task), at[source == task])
        # 3. append them to their new tasks, in id order, under their own ids
        for a, task, path in zip(at, tasks, paths, strict=True):
            ep.start[a] = self._write(int(task), path, int(ep.length[a]))
            ep.task[a] = task
        # 4. the views follow
        for ref in self._subsets:
            subset = ref()
            if subset is not None:
                subset.follow_moves(ids, source, tasks)
        return len(ids)

    def _cut(self, task: int, at: np.ndarray) -> None:
        """Remove the index entries `at`'s transitions from task `task`'s stream: the later
        transitions move back to close the gaps, and so do their episodes' starts."""
        ep = self._ep
        lo, hi = int(ep.start[at].min()), int(self.written[task])
        gone = np.zeros(hi - lo, dtype=bool)
        for a in at:
            gone[int(ep.start[a]) - lo : int(ep.start[a]) - lo + int(ep.length[a])] = True
        kept = lo + np.flatnonzero(~gone)
        row = int(self.row[task])
        src = torch.from_numpy(kept % self.capacity)
        dst = torch.from_numpy((lo + np.arange(len(kept))) % self.capacity)
        for t in self.data.values():
            t[row, dst] = t[row, src]  # the right side is gathered first: overlap is safe
        removed = int(gone.sum())
        before = np.concatenate([[0], np.cumsum(gone)])  # removed positions before lo + i
        later = np.flatnonzero((ep.task == task) & (ep.start >= lo))
        later = later[~np.isin(later, at)]
        ep.start[later] -= before[ep.start[later] - lo]
        self.written[task] -= removed
        self.size[task] -= removed
        written = int(self.written[task])
        self.ptr[task] = written % self.max_size if self.capacity == self.max_size else written

    # -- checkpointing ----------------------------------------------------------------
    def state_dict(self) -> dict:
        # rows in use: the first `size` until the ring wraps (or a move cut it), then all
        wrapped = self.written != self.size
        used = int(np.where(wrapped, self.capacity, self.size).max()) if self.n_tasks else 0
        used = min(used, self.capacity)
        return {
            "capacity": self.capacity,
            "row": torch.from_numpy(self.row.copy()),
            "size": torch.from_numpy(self.size.copy()),
            "ptr": torch.from_numpy(self.ptr.copy()),
            "written": torch.from_numpy(self.written.copy()),
            "n_episodes": self.n_episodes,
            "episodes": self._ep.state_dict(),
            "data": {name: t[:, :used].clone() for name, t in self.data.items()},
        }

    def load_state_dict(self, state: Mapping) -> None:
        if not np.array_equal(state["row"].numpy(), self.row):
            raise ValueError("these buffers store other tasks than the saved ones")
        self.capacity = int(state["capacity"])
        self.data = {
            name: torch.zeros((self.n_rows, self.capacity, *shape), dtype=dtype)
            for name, (shape, dtype) in self.fields.items()
        }
        for name, saved in state["data"].items():
            self.data[name][:, : saved.shape[1]] = saved
        self._views()
        self.size = state["size"].numpy().copy()
        self.ptr = state["ptr"].numpy().copy()
        self.written = state["written"].numpy().copy()
        self.n_episodes = int(state["n_episodes"])
        self._ep.load_state_dict(state["episodes"])


class _EpisodeIndex:
    """Growable columns (id, task, start, length) of the stored episodes, ids ascending."""

    COLUMNS = ("seq", "task", "start", "length")

    def __init__(self) -> None:
        self._n = 0
        self._cols = {c: np.zeros(256, dtype=np.int64) for c in self.COLUMNS}

    def append(self, seq: int, task: int, start: int, length: int) -> None:
        if self._n == len(self._cols["seq"]):
            self._cols = {c: np.concatenate([v, np.zeros_like(v)]) for c, v in self._cols.items()}
        for c, v in zip(self.COLUMNS, (seq, task, start, length), strict=True):
            self._cols[c][self._n] = v
        self._n += 1

    def drop_task(self, task: int) -> None:
        keep = self.task != task
        n = int(keep.sum())
        for v in self._cols.values():
            v[:n] = v[: self._n][keep]
        self._n = n

    @property
    def seq(self) -> np.ndarray:
        return self._cols["seq"][: self._n]

    @property
    def task(self) -> np.ndarray:
        return self._cols["task"][: self._n]

    @property
    def start(self) -> np.ndarray:
        return self._cols["start"][: self._n]

    @property
    def length(self) -> np.ndarray:
        return self._cols["length"][: self._n]

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {c: torch.from_numpy(v[: self._n].copy()) for c, v in self._cols.items()}

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        cols = {c: np.asarray(state[c].numpy(), dtype=np.int64) for c in self.COLUMNS}
        self._n = len(cols["seq"])
        size = max(256, self._n)
        self._cols = {c: np.zeros(size, dtype=np.int64) for c in self.COLUMNS}
        for c, v in cols.items():
            self._cols[c][: self._n] = v


class EpisodeSubset:
    """Some of a store's episodes per task, sampled like a TaskBuffers of their own.

    PEARL's encoder buffers (the recent trajectories its context is drawn from) are this:
    a list of episode ids per task into the replay buffers, not a copy of the data. `sample`
    draws exactly as `TaskBuffers.sample` would from a buffer holding those episodes in the
    order they were added (the same random numbers, the same transitions).

    When its store moves an episode to another task (`follow_moves`), the subset moves it
    too. A task the moves of one call would leave empty keeps what it held before its last
    `clear` instead (those of its episodes still stored under it): HFR's code clears a
    task's encoder buffer only when something is added to it in an iteration, so a task
    whose every new trajectory went elsewhere keeps its earlier context.
    """

    def __init__(self, store: TaskBuffers) -> None:
        self.store = store
        self.episodes: dict[int, list[int]] = {}
        self.lengths: dict[int, list[int]] = {}
        self.size = np.zeros(store.n_tasks, dtype=np.int64)
        # what each task held before its last clear (episode ids, lengths): see follow_moves
        self.before_clear: dict[int, tuple[list[int], list[int]]] = {}
        store._subsets.append(weakref.ref(self))  # told when the store moves an episode

    def add(self, task: int, episode: int, length: int) -> None:
        if episode < 0:
            return
        self.episodes.setdefault(int(task), []).append(int(episode))
        self.lengths.setdefault(int(task), []).append(int(length))
        self.size[task] += int(length)
        if self.size[task] > self.store.max_size:
            raise ValueError("an episode subset cannot hold more than its store's max_size")

    def clear(self, task: int) -> None:
        episodes = self.episodes.pop(int(task), [])
        lengths = self.lengths.pop(int(task), [])
        if episodes:
            self.before_clear[int(task)] = (episodes, lengths)
        self.size[task] = 0

    def follow_moves(self, ids: np.ndarray, source: np.ndarray, target: np.ndarray) -> None:
        """The store moved episodes `ids[M]` from tasks `source[M]` to `target[M]`
        (`TaskBuffers.move_episodes` calls this): one this subset holds for its source task
        it holds for its target task instead, appended last, as a newly added episode of that
        task would be; the others stay out. A source task these moves leave empty gets back
        what it held before its last clear (its episodes still stored under it), if any."""
        emptied = []
        for episode, old, new in zip(ids.tolist(), source.tolist(), target.tolist(), strict=True):
            held = self.episodes.get(int(old), [])
            if episode not in held:
                continue
            j = held.index(episode)
            del held[j]
            length = self.lengths[int(old)].pop(j)
            self.size[old] -= length
            if not held:
                self.episodes.pop(int(old))
                self.lengths.pop(int(old))
                emptied.append(int(old))
            self.add(int(new), episode, length)
        for task in emptied:
            if self.episodes.get(task) or task not in self.before_clear:
                continue  # refilled by a move into it, or nothing to go back to
            earlier, lengths = self.before_clear.pop(task)
            for episode, length in zip(earlier, lengths, strict=True):
                if self.store.holds(np.array([episode]), task)[0]:
                    self.add(task, episode, length)

    def sample(
        self,
        task_ids: np.ndarray,
        batch_size: int,
        generator: torch.Generator,
        names: Sequence[str] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Uniform sample with replacement: `[len(task_ids), batch_size, ...]` per field."""
        store = self.store
        task_ids = np.asarray(task_ids)
        sizes = self.size[task_ids]
        if np.any(sizes == 0):
            empty = sorted(set(task_ids[sizes == 0].tolist()))
            raise RuntimeError(f"cannot sample from empty buffers of tasks {empty}")
        u = torch.rand((len(task_ids), batch_size), generator=generator, dtype=torch.float64)
        idx = (u * torch.from_numpy(sizes)[:, None]).long().numpy()
        pos = np.empty_like(idx)
        ep = store._ep
        for task in np.unique(task_ids):
            ids = np.asarray(self.episodes[int(task)], dtype=np.int64)
            at = np.searchsorted(ep.seq, ids)
            if at.max() >= len(ep.seq) or not np.array_equal(ep.seq[at], ids):
                raise KeyError(f"episodes of task {int(task)} left the store (overwritten)")
            starts = ep.start[at]
            ends = np.cumsum(self.lengths[int(task)])
            mine = task_ids == task
            k = np.searchsorted(ends, idx[mine], side="right")  # which episode
            offset = idx[mine] - (ends[k] - np.asarray(self.lengths[int(task)])[k])
            pos[mine] = (starts[k] + offset) % store.capacity
        rows = torch.from_numpy(store._rows(task_ids))[:, None]
        cols = torch.from_numpy(pos)
        names = names or tuple(store.data)
        return {name: store.data[name][rows, cols] for name in names}

    def state_dict(self) -> dict:
        before = sorted(self.before_clear)
        return {
            "tasks": torch.tensor(sorted(self.episodes), dtype=torch.int64),
            "episodes": [torch.tensor(self.episodes[t]) for t in sorted(self.episodes)],
            "lengths": [torch.tensor(self.lengths[t]) for t in sorted(self.episodes)],
            "before_clear_tasks": torch.tensor(before, dtype=torch.int64),
            "before_clear_episodes": [torch.tensor(self.before_clear[t][0]) for t in before],
            "before_clear_lengths": [torch.tensor(self.before_clear[t][1]) for t in before],
        }

    def load_state_dict(self, state: Mapping) -> None:
        self.episodes, self.lengths, self.before_clear = {}, {}, {}
        self.size = np.zeros(self.store.n_tasks, dtype=np.int64)
        for task, eps, lens in zip(
            state["tasks"].tolist(), state["episodes"], state["lengths"], strict=True
        ):
            self.episodes[int(task)] = [int(e) for e in eps.tolist()]
            self.lengths[int(task)] = [int(n) for n in lens.tolist()]
            self.size[task] = sum(self.lengths[int(task)])
        if "before_clear_tasks" in state:  # checkpoints from before moves existed have none
            for task, eps, lens in zip(
                state["before_clear_tasks"].tolist(),
                state["before_clear_episodes"],
                state["before_clear_lengths"],
                strict=True,
            ):
                self.before_clear[int(task)] = (
                    [int(e) for e in eps.tolist()],
                    [int(n) for n in lens.tolist()],
                )
