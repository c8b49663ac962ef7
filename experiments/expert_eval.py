"""Scripted-expert success rates: every task of a suite, many randomised episodes, one batched run.

    python -m experiments.expert_eval --episodes 256 --json runs/experts/calvin.json   # GPU
    python -m experiments.expert_eval --episodes 4 --tasks open_drawer lift_red_block_table
    python -m experiments.expert_eval --suite rlbench --episodes 256

All episodes of all tasks run as one batch (task id traced per world, `experts.rollout`: a
`lax.while_loop` that stops each world at its first success) from a fixed seed, without
rendering. Prints a table (task, episodes, success %, mean steps to success, diverged) and writes
it as JSON with the hardware it ran on.
"""

import dataclasses
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from vla3d_jax.runtime import enable_compilation_cache, write_json


@dataclasses.dataclass(frozen=True)
class ExpertEval:
    """Success of the scripted experts over randomised initial states."""

    suite: str = "calvin"  # task suite: "calvin" (the playtable) or "rlbench"
    episodes: int = 256  # randomised episodes per task
    steps: int = 360  # step budget per episode (CALVIN's per-subtask budget)
    tasks: tuple[str, ...] = ()  # task names (default: all of the suite)
    seed: int = 0
    chunk: int = 0  # worlds per batched run (0: all at once); lower it if memory runs out
    json: str | None = None  # where to write the results


def _suite(name: str):
    from envs_mjx import experts
    from envs_mjx.tasks import playtable, rlbench, rlbench_expert

    if name == "calvin":
        env = playtable.PlaytableEnv(playtable.PlaytableConfig(views=()))
        return env, experts.playtable_expert(env)
    if name == "rlbench":
        # variation=None: every episode draws a seen colour variation of its cup.
        env = rlbench.RLBenchEnv(rlbench.RLBenchConfig(views=(), variation=None))
        return env, rlbench_expert.rlbench_expert(env)
    raise SystemExit(f"unknown suite {name!r}; known: calvin, rlbench")


def main(cfg: ExpertEval) -> dict:
    enable_compilation_cache()
    from envs_mjx import experts

    env, expert = _suite(cfg.suite)
    names = cfg.tasks or env.task_names
    # Episode-major order: every chunk holds every task, so partial results stay balanced.
    ids = np.tile(np.array([env.task_id(n) for n in names], np.int32), cfg.episodes)
    keys = jax.random.split(jax.random.key(cfg.seed), len(ids))

    @jax.jit
    def run(keys, ids):
        state = jax.vmap(env.reset_task)(keys, ids)
        _, out = experts.rollout(env, expert, state, cfg.steps)
        return out["success"], out["steps"], out["diverged"]

    chunk = cfg.chunk or len(ids)
    t0 = time.time()
    outs = []
    for lo in range(0, len(ids), chunk):
        sl = slice(lo, lo + chunk)
        k, i = keys[sl], jnp.asarray(ids[sl])
        if len(i) < chunk:  # pad the last chunk so every call reuses one program
            pad = chunk - len(i)
            k = jnp.concatenate([k, keys[:pad]])
            i = jnp.concatenate([i, jnp.asarray(ids[:pad])])
        n = len(ids[sl])
        outs.append([np.asarray(x)[:n] for x in run(k, i)])
        done = min(lo + chunk, len(ids))
        rate = np.concatenate([o[0] for o in outs]).mean()
        print(
            f"{done}/{len(ids)} episodes, {100 * rate:.1f}% so far, {time.time() - t0:.0f} s",
            flush=True,
        )
        if cfg.json:
            _report(cfg, env, names, ids[:done], outs, time.time() - t0, quiet=True)
    return _report(cfg, env, names, ids, outs, time.time() - t0)


def _report(cfg, env, names, ids, outs, wall, quiet=False) -> dict:
    success, first, diverged = (np.concatenate(x) for x in zip(*outs, strict=True))
    rows = []
    for name in names:
        m = ids == env.task_id(name)
        ok = success[m]
        rows.append(
            {
                "task": name,
                "category": env.task(name).category,
                "episodes": int(m.sum()),
                "success": float(ok.mean()),
                "mean_steps": float(first[m][ok].mean()) if ok.any() else None,
                "diverged": int((diverged[m] > 0).sum()),
            }
        )
    overall = float(success.mean())
    if not quiet:
        print(
            f"{'task':28s} {'episodes':>8s} {'success %':>9s} {'mean steps':>10s} {'diverged':>8s}"
        )
        for r in rows:
            steps = f"{r['mean_steps']:.1f}" if r["mean_steps"] is not None else "-"
            print(
                f"{r['task']:28s} {r['episodes']:8d} {100 * r['success']:9.1f} {steps:>10s} "
                f"{r['diverged']:8d}"
            )
        print(
            f"overall {100 * overall:.1f}% over {len(ids)} episodes in {wall:.0f} s "
            f"(compile included) on {jax.devices()[0].device_kind}"
        )
    result = {
        "config": dataclasses.asdict(cfg),
        "rows": rows,
        "overall_success": overall,
        "wall_s": wall,
        "device": jax.devices()[0].device_kind,
        "platform": platform.platform(),
        "jax": jax.__version__,
    }
    if cfg.json:
        write_json(cfg.json, result)
    return result


if __name__ == "__main__":
    main(tyro.cli(ExpertEval))
