"""The CALVIN-like long-horizon protocol on the MJX playtable: chains of 5 subtasks, run in batch.

    ev = CalvinEval(PlaytableEnv(PlaytableConfig(views=())), policy, CalvinConfig(chains=1000))
    result = ev.run(params)          # result["summary"]: success rates of 1..5 in a row, avg len

Protocol (REFERENCE.md "CALVIN protocol"):

* Chain c (c = 0..chains-1) starts from its own initial state: the reset of a fixture task
  (open/close drawer, move slider, light bulb or LED on/off), drawn with `np.random` seeded by
  (seed, c). Such a reset sets that one fixture to the task's start value and draws everything
  else from the playtable's generic distribution: each fixture uniform, each block on the table or
  (p = 0.3) in the sliding cabinet, nothing grasped or stacked, poses and colours randomised (the
  env key is `rollout.episode_keys(seed, CHAIN_STREAM, c)`). This mirrors CALVIN's initial
  states (drawer, slider, lights, blocks on the table or in the slider).
* Its 5 tasks are drawn from that state's symbolic state by `envs_mjx.tasks.base.sample_chain`
  (seeded by (seed, c)): each task's precondition holds after the previous ones' effects, no two
  share a category. Chains depend on (seed, c, env config) only, never on the chunking.
* One reset per chain; each subtask has a fixed instruction and `steps_per_task` (360) control
  steps at 30 Hz; success is checked after every step against the state at the subtask's start
  (`set_task` re-snapshots it); the chain stops at its first failure.
* Reported: the share of chains with at least k successes in a row, k = 1..5, the average length
  (their sum), and each task's success rate over the subtasks where it was attempted.

All chains of a chunk run in one jitted program (`rollout.Engine` with `switch=env.set_task`);
chunks reuse it. A reset program per chunk comes first: its symbolic states seed the chains.
With `mesh` (`CalvinEval(env, policy, config, mesh)`), each chunk's chains are split over the
mesh's devices, the chunk rounded up to a multiple of their count: the same chains and
episodes, with the physics equal up to float rounding (a subtask may end a step sooner or later).
"""

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from envs_mjx.env import split_keys
from envs_mjx.tasks.base import TaskSpec, sample_chain
from envs_mjx.tasks.playtable import FIXTURE_KEYS, PlaytableEnv
from vla3d_jax.eval.rollout import (
    Engine,
    KeyframeConfig,
    Policy,
    RolloutConfig,
    batched_reset_task,
    episode_keys,
    run_chunked,
)

CHAIN_STREAM = 0xCA17  # the evaluation key stream of CALVIN-like chains (see episode_keys)


@dataclasses.dataclass(frozen=True)
class CalvinConfig:
    """The CALVIN-like protocol (defaults: CALVIN's 1000 chains x 5 subtasks x 360 steps)."""

    chains: int = 1000  # chains evaluated
    length: int = 5  # subtasks per chain
    steps_per_task: int = 360  # control steps (30 Hz) each subtask gets
    seed: int = 0  # initial states and chains are a function of (seed, chain index)
    chunk: int = 0  # chains per compiled batch (0: all at once); lower it if memory runs out
    max_calls: int = 0  # policy calls per subtask (a keyframe budget); 0 = no limit
    keyframe: KeyframeConfig = KeyframeConfig()  # how keyframe policies are executed
    record_every: int = 0  # a front-view frame every this many steps of the first chunk's ...
    record_worlds: int = 4  # ... first this many chains (0 = no frames)

    def __post_init__(self):
        if self.chains < 1 or self.length < 1 or self.steps_per_task < 1:
            raise ValueError(f"CalvinConfig: chains, length, steps_per_task must be >= 1: {self}")
        if self.chunk < 0 or self.record_every < 0 or self.record_worlds < 0:
            raise ValueError(f"CalvinConfig: chunk, record_* must be >= 0: {self}")


def fixture_tasks(tasks: Sequence[TaskSpec]) -> np.ndarray:
    """Indices of the tasks whose reset only fixes a fixture (the initial-state resets)."""
    ids = [i for i, t in enumerate(tasks) if t.category in FIXTURE_KEYS]
    if not ids:
        raise ValueError("no fixture tasks (categories drawer/slider/lightbulb/led) to reset from")
    return np.asarray(ids, np.int32)


def reset_tasks(tasks: Sequence[TaskSpec], seed: int, indices: np.ndarray) -> np.ndarray:
    """int32 [N]: the fixture task whose reset draws each chain's initial state."""
    choices = fixture_tasks(tasks)
    return np.asarray(
        [choices[np.random.default_rng([seed, int(c), 0]).integers(len(choices))] for c in indices],
        np.int32,
    )


def sample_chains(
    tasks: Sequence[TaskSpec],
    syms: Sequence[dict[str, int]],
    indices: np.ndarray,
    seed: int,
    length: int,
) -> np.ndarray:
    """int32 [N, length]: the chain of each initial symbolic state `syms[n]` (chain `indices[n]`),
    by `sample_chain` with a generator seeded by (seed, index). Raises if a state has none."""
    out = np.zeros((len(indices), length), np.int32)
    for n, (sym, c) in enumerate(zip(syms, indices, strict=True)):
        chain = sample_chain(tasks, sym, np.random.default_rng([seed, int(c), 1]), length)
        if chain is None:
            raise ValueError(f"chain {int(c)}: no valid chain of {length} tasks from state {sym}")
        out[n] = chain
    return out


def summarise(chains: np.ndarray, success: np.ndarray, task_names: Sequence[str]) -> dict:
    """Results of chains [N, S] with success [N, S] (a subtask after a failure counts as failed).

    Returns `in_a_row` [S] (share of chains with >= k successes, k = 1..S), `avg_len` (their
    sum: the mean number of subtasks completed), and per task attempts / successes / rate.
    """
    success = np.asarray(success, bool)
    completed = np.cumprod(success, axis=1).sum(axis=1)
    in_a_row = [float(np.mean(completed >= k)) for k in range(1, success.shape[1] + 1)]
    attempted = np.arange(success.shape[1])[None, :] <= completed[:, None]
    tasks = {}
    for i, name in enumerate(task_names):
        mask = (chains == i) & attempted
        n, ok = int(mask.sum()), int((mask & success).sum())
        tasks[name] = {"attempts": n, "successes": ok, "rate": ok / n if n else float("nan")}
    return {
        "chains": int(success.shape[0]),
        "in_a_row": in_a_row,
        "avg_len": float(completed.mean()),
        "tasks": tasks,
    }


class CalvinEval:
    """The CALVIN-like protocol for one policy on one playtable env (see the module docstring)."""

    def __init__(
        self,
        env: PlaytableEnv,
        policy: Policy,
        config: CalvinConfig = CalvinConfig(),
        mesh: Mesh | None = None,
    ):
        self.env, self.policy, self.config = env, policy, config
        rollout = RolloutConfig(
            max_steps=config.steps_per_task,
            max_calls=config.max_calls,
            keyframe=config.keyframe,
            record_every=config.record_every if config.record_worlds else 0,
            record_worlds=max(config.record_worlds, 1),
        )
        self.texts = tuple(t.instruction for t in env.tasks)
        self.engine = Engine(env, policy, rollout, self.texts, switch=env.set_task, mesh=mesh)
        self.reset = batched_reset_task(env)
        self.frames: dict[str, np.ndarray] | None = None  # the first chunk's recording

    def initial_states(self, indices: np.ndarray):
        """(batched reset states, their symbolic states as host dicts, policy keys) of chains
        `indices`."""
        cfg = self.config
        keys = episode_keys(cfg.seed, CHAIN_STREAM, indices)
        reset_keys, policy_keys = split_keys(keys, 1)
        first = jnp.asarray(reset_tasks(self.env.tasks, cfg.seed, indices))
        state = self.reset(reset_keys, first)
        sym = jax.device_get(state.info["start"]["sym"])
        syms = [{k: int(v[n]) for k, v in sym.items()} for n in range(len(indices))]
        return state, syms, policy_keys

    def chain_inputs(self, indices: np.ndarray):
        """(batched reset states, the chains' task ids [N, length] on the host, policy keys)
        of chains `indices`: what `engine.run` takes besides the parameters."""
        cfg = self.config
        state, syms, policy_keys = self.initial_states(indices)
        chains = sample_chains(self.env.tasks, syms, indices, cfg.seed, cfg.length)
        return state, chains, policy_keys

    def run_chunk(self, params: Any, indices: np.ndarray, chunk_number: int) -> dict[str, Any]:
        """Chains `indices` (one chunk) from reset to the end; per-chain host arrays."""
        cfg = self.config
        state, chains, policy_keys = self.chain_inputs(indices)
        record = jnp.bool_(chunk_number == 0 and self.engine.frames(cfg.length) > 0)
        out = self.engine.run(params, state, jnp.asarray(chains), policy_keys, record)
        if chunk_number == 0 and "frames" in out:
            self.frames = {k: np.asarray(out[k]) for k in ("frames", "frame_sub")}
            self.frames["chains"] = chains[: self.frames["frame_sub"].shape[1]]
        host = {k: np.asarray(out[k]) for k in ("success", "first", "completed", "diverged")}
        return {**host, "calls": np.asarray(out["calls"]), "chain": chains, "index": indices}

    def run(
        self,
        params: Any = None,
        progress: Callable[[int, dict], None] | None = None,
        stop: Callable[[], bool] | None = None,
    ) -> dict[str, Any]:
        """Every chain (or the chunks done when `stop()` turns true); returns per-chain arrays
        and `summary` (see `summarise`)."""
        cfg = self.config
        run = lambda idx, n: self.run_chunk(params, idx, n)  # noqa: E731
        out = run_chunked(cfg.chains, cfg.chunk, run, progress, self.engine.world_multiple, stop)
        out["summary"] = summarise(out["chain"], out["success"], self.env.task_names)
        out["summary"]["diverged"] = int(out["diverged"].sum())
        return out
