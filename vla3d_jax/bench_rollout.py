"""`python -m experiments.bench rollout`: throughput of the closed-loop rollout engine.

CALVIN-like chains (`vla3d_jax.eval.calvin`) of a policy that needs no checkpoint, the scripted
expert or the random baseline, through the evaluation's own compiled program (`Engine.run`), at
one or more batch sizes. Per batch size: the first call (compile included) and the best of
`repeats` timed calls on fresh initial states, the loop's control steps (the slowest world's),
how many steps rendered, and env-steps/s = worlds x loop steps / seconds (worlds that finished
early still step, held still, so this is the program's rate, not the useful steps').
"""

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vla3d_jax import sharding
from vla3d_jax.runtime import hardware

POLICIES = ("expert", "random")


@dataclasses.dataclass(frozen=True)
class RolloutBench:
    """Rollout engine throughput on CALVIN-like chains (see the module docstring)."""

    policy: str = "expert"  # "expert" (dense, re-plans every step) or "random" (keyframes)
    batch_sizes: tuple[int, ...] = (8,)  # chains per compiled batch; add 1000 on an accelerator
    length: int = 2  # subtasks per chain
    steps: int = 60  # control steps each subtask gets (the protocol's is 360)
    images: bool = True  # render the views at each policy call (off: physics and control only)
    views: tuple[str, ...] = ("front", "wrist")  # rendered views
    image_size: tuple[int, int] = (128, 128)  # rows, columns per view
    repeats: int = 2  # timed calls after the first; the best is reported
    devices: int = 1  # devices the worlds are split over (0: every device); batches divide by it
    seed: int = 0
    json: str | None = None  # write the results here
    trace: str | None = None  # write a profiler trace of the run here (experiments.trace_summary)

    def __post_init__(self):
        if self.policy not in POLICIES:
            raise ValueError(f"RolloutBench.policy must be one of {POLICIES}, got {self.policy!r}")
        sizes = (*self.batch_sizes, self.length, self.steps, self.repeats, *self.image_size)
        if not self.batch_sizes or min(sizes) < 1:
            raise ValueError(
                f"RolloutBench: batch_sizes, length, steps, repeats and image_size must be >= 1, "
                f"got {self}"
            )


def _evaluator(cfg: RolloutBench, chains: int):
    from envs_mjx import experts
    from envs_mjx.tasks import playtable
    from vla3d_jax.eval import baselines, calvin

    env = playtable.PlaytableEnv(
        playtable.PlaytableConfig(views=cfg.views, image_size=cfg.image_size)
    )
    if cfg.policy == "expert":
        policy = baselines.expert_policy(experts.playtable_expert(env))
    else:
        policy = baselines.random_policy()
    policy = dataclasses.replace(policy, images=cfg.images)
    ev_cfg = calvin.CalvinConfig(
        chains=chains, length=cfg.length, steps_per_task=cfg.steps, seed=cfg.seed, record_worlds=0
    )
    return calvin.CalvinEval(env, policy, ev_cfg, sharding.devices_mesh(cfg.devices))


def _call(ev, indices: np.ndarray) -> tuple[float, dict[str, Any]]:
    """One rollout of chains `indices` from fresh initial states; (seconds, outputs)."""
    state, chains, keys = ev.chain_inputs(indices)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    out = ev.engine.run(None, state, jnp.asarray(chains), keys, jnp.bool_(False))
    out = jax.device_get({k: out[k] for k in ("steps", "renders", "completed")})
    return time.perf_counter() - t0, out


def bench_batch(cfg: RolloutBench, batch: int) -> dict[str, Any]:
    ev = _evaluator(cfg, batch)
    indices = np.arange(batch)
    first_s, _ = _call(ev, indices)
    best, out = min((_call(ev, indices) for _ in range(cfg.repeats)), key=lambda r: r[0])
    steps = int(out["steps"])
    return {
        "batch": batch,
        "devices": ev.engine.world_multiple,
        "first_call_s": first_s,
        "run_s": best,
        "loop_steps": steps,
        "render_steps": int(out["renders"]),
        "env_steps_per_s": batch * steps / best,
        "chains_per_s": batch / best,
        "avg_len": float(np.mean(out["completed"])),
    }


def bench_rollout(cfg: RolloutBench) -> dict[str, Any]:
    result: dict[str, Any] = {
        "benchmark": "rollout", "config": dataclasses.asdict(cfg), "hardware": hardware(),
        "rows": [],
    }  # fmt: skip
    print(
        f"{'batch':>6} {'first call s':>13} {'run s':>8} {'loop steps':>11} {'renders':>8} "
        f"{'env-steps/s':>12} {'chains/s':>9} {'avg len':>8}   policy {cfg.policy}, "
        f"images {'on' if cfg.images else 'off'}, {cfg.length} x {cfg.steps} steps"
    )
    for batch in cfg.batch_sizes:
        r = bench_batch(cfg, batch)
        result["rows"].append(r)
        print(
            f"{r['batch']:>6} {r['first_call_s']:>13.1f} {r['run_s']:>8.2f} {r['loop_steps']:>11} "
            f"{r['render_steps']:>8} {r['env_steps_per_s']:>12.0f} {r['chains_per_s']:>9.2f} "
            f"{r['avg_len']:>8.2f}"
        )
    return result
