"""The RLBench-like protocol: the four task columns of the paper's RLBench table, run in batch.

    envs = make_envs(views=())                 # (seen env, unseen-colour env)
    ev = RLBenchEval(envs, policy, RLBenchEvalConfig(episodes=500))
    result = ev.run(params)                    # result["summary"]["columns"]["knife"]["rate"]

Columns (REFERENCE.md "RLBench-like tasks"): `knife` (put_knife_on_chopping_board), `umbrella`
(take_umbrella_out_of_umbrella_stand), `cup` (pick_up_cup, variation 0: the paper trains on
variation 0) and `cup_unseen` (pick_up_cup with a target colour drawn uniformly from variations
10-19, never shown in a seen episode, not even on the distractor).

Episodes: `episodes` per column (default 500), in episode-major order (episode e of every column,
then e + 1), so that partial results stay balanced. Episode n's env and policy keys are
`rollout.episode_keys(seed, RLBENCH_STREAM, n)`: the extra stream fold keeps them distinct from
the data-generation episodes (`fold_in(key(seed), index)`, `vla3d_jax.data.sim`) for every seed,
so no test episode is a training episode. Each episode gets `max_steps` control steps (30 Hz) and,
optionally, `max_calls` policy calls (a keyframe budget); it ends at its first success.

The seen and unseen columns reset through two env configs (the colour variation is drawn at
reset) whose step programs are the same; every chunk's rollout runs in one program.
"""

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from envs_mjx.env import State, split_keys, tree_where
from envs_mjx.tasks import rlbench as rb
from vla3d_jax.eval.rollout import (
    Engine,
    KeyframeConfig,
    Policy,
    RolloutConfig,
    batched_reset_task,
    episode_keys,
    run_chunked,
)

RLBENCH_STREAM = 0x7E57  # the evaluation key stream of RLBench-like episodes (see episode_keys)
COLUMNS = ("knife", "umbrella", "cup", "cup_unseen")
COLUMN_TASK = {"knife": rb.KNIFE, "umbrella": rb.UMBRELLA, "cup": rb.CUP, "cup_unseen": rb.CUP}
SEEN_VARIATION = 0  # the cup colour of the seen column (the paper trains on variation 0)


@dataclasses.dataclass(frozen=True)
class RLBenchEvalConfig:
    """The RLBench-like protocol (see the module docstring)."""

    episodes: int = 500  # test episodes per column
    columns: tuple[str, ...] = COLUMNS  # which columns to run
    max_steps: int = 300  # control steps per episode (10 s at 30 Hz)
    max_calls: int = 0  # policy calls per episode (a keyframe budget); 0 = no limit
    seed: int = 0  # the test seed (its key stream is distinct from data generation's)
    chunk: int = 0  # episodes per compiled batch (0: all at once)
    keyframe: KeyframeConfig = KeyframeConfig()
    record_every: int = 0  # a front-view frame every this many steps of the first chunk's ...
    record_worlds: int = 4  # ... first this many episodes (0 = no frames)

    def __post_init__(self):
        if self.episodes < 1 or self.max_steps < 1:
            raise ValueError(f"RLBenchEvalConfig: episodes and max_steps must be >= 1: {self}")
        unknown = [c for c in self.columns if c not in COLUMNS]
        if unknown or not self.columns or len(set(self.columns)) != len(self.columns):
            raise ValueError(
                f"RLBenchEvalConfig.columns: expected distinct names from {COLUMNS}, got "
                f"{self.columns}"
            )
        if self.chunk < 0 or self.record_every < 0 or self.record_worlds < 0:
            raise ValueError(f"RLBenchEvalConfig: chunk, record_* must be >= 0: {self}")


def make_envs(**overrides: Any) -> tuple[rb.RLBenchEnv, rb.RLBenchEnv]:
    """(seen env, unseen env): variation 0, and colours drawn from the unseen split.
    `overrides` (views, image_size, ...) apply to both."""
    seen = rb.RLBenchEnv(rb.RLBenchConfig(variation=SEEN_VARIATION, **overrides))
    unseen = rb.RLBenchEnv(
        rb.RLBenchConfig(task="pick_up_cup", variation=None, variation_set="unseen", **overrides)
    )
    return seen, unseen


def instruction_texts() -> tuple[str, ...]:
    """The instruction table: knife, umbrella, then pick_up_cup in each of the 20 colours."""
    cups = tuple(rb.instruction("pick_up_cup", v) for v in range(rb.NUM_VARIATIONS["pick_up_cup"]))
    return (rb.instruction("put_knife_on_chopping_board"),
            rb.instruction("take_umbrella_out_of_umbrella_stand"), *cups)  # fmt: skip


def instruction_index(state: State) -> jax.Array:
    """int32 []: a world's row in `instruction_texts()` (its task, and its cup's colour)."""
    task = state.info["task_id"]
    return jnp.where(task == rb.CUP, 2 + state.info["variation"], task).astype(jnp.int32)


def episode_columns(columns: tuple[str, ...], indices: np.ndarray) -> np.ndarray:
    """int32 [N]: the column (index into `columns`) of each episode (episode-major order)."""
    return (np.asarray(indices) % len(columns)).astype(np.int32)


def summarise(columns: tuple[str, ...], column: np.ndarray, success: np.ndarray, first, diverged):
    """Per column: episodes, successes, rate, mean steps to success, diverged."""
    out = {}
    for i, name in enumerate(columns):
        m = column == i
        ok = success[m]
        steps = first[m][ok]
        out[name] = {
            "episodes": int(m.sum()),
            "successes": int(ok.sum()),
            "rate": float(ok.mean()) if m.any() else float("nan"),
            "mean_steps": float(steps.mean()) if ok.any() else None,
            "diverged": int(diverged[m].sum()),
        }
    return {"columns": out, "episodes": int(len(column))}


class RLBenchEval:
    """The RLBench-like protocol for one policy (see the module docstring). `envs`: the
    (seen, unseen) pair from `make_envs`; rollouts run through the seen env's step."""

    def __init__(
        self,
        envs: tuple[rb.RLBenchEnv, rb.RLBenchEnv],
        policy: Policy,
        config: RLBenchEvalConfig = RLBenchEvalConfig(),
        mesh: Mesh | None = None,
    ):
        self.env, self.unseen_env = envs
        if self.env.config.variation != SEEN_VARIATION or self.unseen_env.config.variation_set != (
            "unseen"
        ):
            raise ValueError("RLBenchEval: envs must be (seen, unseen) as built by make_envs")
        self.policy, self.config = policy, config
        rollout = RolloutConfig(
            max_steps=config.max_steps,
            max_calls=config.max_calls,
            keyframe=config.keyframe,
            record_every=config.record_every if config.record_worlds else 0,
            record_worlds=max(config.record_worlds, 1),
        )
        self.texts = instruction_texts()
        self.engine = Engine(
            self.env, policy, rollout, self.texts, instruction_index=instruction_index, mesh=mesh
        )
        self.reset_seen = batched_reset_task(self.env)
        self.reset_unseen = batched_reset_task(self.unseen_env)
        self.frames: dict[str, np.ndarray] | None = None

    @property
    def num_episodes(self) -> int:
        return self.config.episodes * len(self.config.columns)

    def initial_states(self, indices: np.ndarray) -> tuple[State, jax.Array, np.ndarray]:
        """(batched reset states, policy keys, columns) of episodes `indices`."""
        cfg = self.config
        column = episode_columns(cfg.columns, indices)
        names = [cfg.columns[c] for c in column]
        tasks = jnp.asarray([COLUMN_TASK[n] for n in names], jnp.int32)
        unseen = np.asarray([n == "cup_unseen" for n in names])
        reset_keys, policy_keys = split_keys(episode_keys(cfg.seed, RLBENCH_STREAM, indices), 1)
        state = None
        if not unseen.all():
            state = self.reset_seen(reset_keys, tasks)
        if unseen.any():
            other = self.reset_unseen(reset_keys, tasks)
            state = other if state is None else tree_where(jnp.asarray(unseen), other, state)
        return state, policy_keys, column

    def run_chunk(self, params: Any, indices: np.ndarray, chunk_number: int) -> dict[str, Any]:
        state, policy_keys, column = self.initial_states(indices)
        tasks = state.info["task_id"][:, None]
        record = jnp.bool_(chunk_number == 0 and self.engine.frames(1) > 0)
        variation = np.asarray(state.info["variation"])
        out = self.engine.run(params, state, tasks, policy_keys, record)
        if chunk_number == 0 and "frames" in out:
            self.frames = {k: np.asarray(out[k]) for k in ("frames", "frame_sub")}
            self.frames["column"] = column[: self.frames["frame_sub"].shape[1]]
        return {
            "index": indices,
            "column": column,
            "variation": variation,
            "success": np.asarray(out["success"])[:, 0],
            "first": np.asarray(out["first"])[:, 0],
            "diverged": np.asarray(out["diverged"]),
            "calls": np.asarray(out["calls"]),
        }

    def run(
        self,
        params: Any = None,
        progress: Callable[[int, dict], None] | None = None,
        stop: Callable[[], bool] | None = None,
    ) -> dict[str, Any]:
        """Every episode (or the chunks done when `stop()` turns true); per-episode arrays and
        `summary` (per column, see `summarise`)."""
        cfg = self.config
        run = lambda idx, n: self.run_chunk(params, idx, n)  # noqa: E731
        out = run_chunked(
            self.num_episodes, cfg.chunk, run, progress, self.engine.world_multiple, stop
        )
        out["summary"] = summarise(
            cfg.columns, out["column"], out["success"], out["first"], out["diverged"]
        )
        return out
