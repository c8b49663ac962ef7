"""Closed-loop evaluation under the CALVIN-like and RLBench-like protocols, in batch.

    python -m experiments.evaluate --suite calvin --policy expert --out runs/eval/calvin_expert
    python -m experiments.evaluate --suite rlbench --policy random --out runs/eval/rlb_random
    python -m experiments.evaluate --suite calvin --policy bc --out runs/eval/calvin_bc \
        --bc.demos 512 --bc.steps 2000                     # trains the BC baseline first
    python -m experiments.evaluate --suite rlbench --policy checkpoint --checkpoint DIR --out DIR
    python -m experiments.evaluate --suite calvin --policy world_model --checkpoint ALIGN_DIR \
        --out DIR [--no-imagine-goal]         # the aligned world model, with / without its goal
    python -m experiments.evaluate --suite offline --checkpoint DIR --out DIR   # per family
    python -m experiments.evaluate --suite calvin --policy expert --chains 8 --length 2 \
        --out runs/eval/debug --overwrite                  # a debug size: minutes on CPU
    python -m experiments.evaluate --suite calvin --policy expert --devices 0 --out DIR
                                                # the worlds split over every visible device

Writes into `--out`: `report.md` (the results table in the paper's layout, the protocol card and,
for CALVIN, per-task success), `results.json` (card + summary), `episodes.json` (every chain or
episode: tasks, success, steps) and `strips/*.png` (front-view frames of the first rollouts).
Chains / episodes run `--chunk` at a time through one compiled program (0: all at once). Ctrl-C
(SIGINT) stops after the chunk in flight: the report and `episodes.json` cover the chunks done
(`summary.interrupted` in `results.json` says how many of how many), then the command exits.
"""

import dataclasses
import platform
import time
from pathlib import Path
from typing import Any, Literal

import jax
import numpy as np
import tyro
from tqdm import tqdm

from vla3d_jax.eval import baselines, protocol
from vla3d_jax.eval.offline import OfflineConfig
from vla3d_jax.export.policy import PolicyConfig
from vla3d_jax.infer import WorldModelConfig
from vla3d_jax.runtime import (
    Partial,
    deferred_sigint,
    enable_compilation_cache,
    prepare_run_dir,
    write_json,
)
from vla3d_jax.sharding import devices_mesh


@dataclasses.dataclass(frozen=True)
class Evaluate:
    """Batched closed-loop evaluation of one policy on one suite."""

    suite: Literal["calvin", "rlbench", "offline"] = "calvin"  # offline: held-out samples
    policy: Literal["expert", "random", "bc", "checkpoint", "world_model"] = "expert"
    # --policy checkpoint: the trained VLA model's directory; world_model: an alignment run's
    checkpoint: str | None = None
    out: str = "runs/eval"  # output directory (refused when not empty, unless --overwrite)
    chains: int = 1000  # calvin: chains
    length: int = 5  # calvin: subtasks per chain
    episodes: int = 500  # rlbench: test episodes per task column
    steps: int = 0  # step budget per subtask / episode (0: 360 for calvin, 300 for rlbench)
    calls: int = 0  # policy calls per subtask / episode (a keyframe budget; 0: none)
    chunk: int = 0  # chains / episodes per compiled batch (0: all at once)
    devices: int = 1  # devices the worlds of each chunk are split over (0: every device)
    seed: int = 0  # evaluation seed
    image_size: tuple[int, int] = (128, 128)  # rendered views (H, W) when a policy needs images
    strips: int = 4  # rollouts drawn as PNG strips (0: none; adds a front view to the env)
    strip_every: int = 15  # control steps between strip frames
    paper_rows: bool = True  # add the paper's rows (original benchmarks) to the table
    bc: baselines.BCConfig = baselines.BCConfig()  # --policy bc: network and training
    bc_seed: int = 0  # --policy bc: seed of the recorded demonstrations and of training
    vla: PolicyConfig = PolicyConfig()  # --policy checkpoint: how the VLA model acts
    offline: OfflineConfig = OfflineConfig(checkpoint="")  # --suite offline: samples, decoding
    imagine_goal: bool = True  # --policy world_model: act towards the imagined goal scene
    world_model: WorldModelConfig = WorldModelConfig()  # --policy world_model: decoding, sampling
    overwrite: bool = False

    def __post_init__(self):
        if self.policy in ("checkpoint", "world_model") and not self.checkpoint:
            raise ValueError(f"--policy {self.policy} needs --checkpoint DIR")
        if self.suite == "offline" and not self.checkpoint:
            raise ValueError("--suite offline needs --checkpoint DIR (a pretraining run)")
        if min(self.chains, self.length, self.episodes) < 1 or self.steps < 0:
            raise ValueError(f"chains, length, episodes must be >= 1 and steps >= 0: {self}")
        if self.strips < 0 or self.strip_every < 1:
            raise ValueError(f"strips must be >= 0 and strip_every >= 1: {self}")


def load_checkpoint_policy(cfg: "Evaluate", params_out: dict):
    """The VLA model's batched policy (key actions, executed as keyframes) from a checkpoint."""
    from vla3d_jax.export.policy import from_checkpoint

    policy = from_checkpoint(cfg.checkpoint, cfg.vla)
    params_out["params"] = policy.params
    return policy.as_rollout_policy()


def _checkpoint_views(directory: str) -> tuple[tuple[str, ...], tuple[int, int]]:
    """The views and image size the checkpoint's model was trained on."""
    from vla3d_jax.train import checkpoint as ckpt_lib

    feat = ckpt_lib.restore_assets(Path(directory) / "checkpoints")["dataset_features"]
    return tuple(feat["views"]), tuple(feat["image_size"])


def _views(cfg: Evaluate) -> tuple[tuple[str, ...], tuple[int, int]]:
    """Rendered views and their size: what the policy needs, plus `front` for strips."""
    if cfg.policy == "bc":
        views, size = (cfg.bc.view,), cfg.bc.image_size
    elif cfg.policy in ("checkpoint", "world_model"):
        views, size = _checkpoint_views(cfg.checkpoint)
    else:
        views, size = (), cfg.image_size
    if cfg.strips and "front" not in views:
        views = (*views, "front")
    return views, size


def _policy(cfg: Evaluate, env: Any, params_out: dict) -> Any:
    from envs_mjx import experts
    from envs_mjx.tasks import rlbench_expert

    if cfg.policy == "expert":
        if cfg.suite == "calvin":
            return baselines.expert_policy(experts.playtable_expert(env))
        return baselines.expert_policy(rlbench_expert.rlbench_expert(env))
    if cfg.policy == "random":
        return baselines.random_policy()
    if cfg.policy == "bc":
        # Demonstrations come from the data-generation key stream (seed `bc_seed`), never from
        # the evaluation episodes' stream.
        policy, params, metrics = baselines.train_bc(cfg.bc, cfg.suite, cfg.bc_seed, progress=True)
        print(f"bc: {metrics}")
        params_out["params"], params_out["bc"] = params, metrics
        return policy
    if cfg.policy == "world_model":
        from vla3d_jax.infer import WorldModel

        wm = WorldModel.from_checkpoint(cfg.checkpoint, cfg.world_model)
        params_out["params"] = wm.params
        return wm.as_rollout_policy(cfg.imagine_goal)
    return load_checkpoint_policy(cfg, params_out)


def _suite(cfg: Evaluate):
    """(evaluator, env) for the suite, with the policy bound."""
    from envs_mjx.tasks import playtable
    from vla3d_jax.eval import calvin, rlbench

    mesh = devices_mesh(cfg.devices)
    views, size = _views(cfg)
    record = dict(record_every=cfg.strip_every, record_worlds=cfg.strips)
    params: dict = {}
    if cfg.suite == "calvin":
        env = playtable.PlaytableEnv(playtable.PlaytableConfig(views=views, image_size=size))
        policy = _policy(cfg, env, params)
        ev_cfg = calvin.CalvinConfig(
            chains=cfg.chains,
            length=cfg.length,
            steps_per_task=cfg.steps or 360,
            seed=cfg.seed,
            chunk=cfg.chunk,
            max_calls=cfg.calls,
            **record,
        )
        return calvin.CalvinEval(env, policy, ev_cfg, mesh), env, params.get("params")
    envs = rlbench.make_envs(views=views, image_size=size)
    policy = _policy(cfg, envs[0], params)
    ev_cfg = rlbench.RLBenchEvalConfig(
        episodes=cfg.episodes,
        max_steps=cfg.steps or 300,
        max_calls=cfg.calls,
        seed=cfg.seed,
        chunk=cfg.chunk,
        **record,
    )
    return rlbench.RLBenchEval(envs, policy, ev_cfg, mesh), envs[0], params.get("params")


def _card(cfg: Evaluate, ev: Any, env: Any, wall: float) -> protocol.ProtocolCard:
    from vla3d_jax.eval import calvin, rlbench

    is_calvin = cfg.suite == "calvin"
    policy = ev.policy
    return protocol.ProtocolCard(
        suite=cfg.suite,
        policy=policy.name,
        episodes=ev.config.chains if is_calvin else ev.num_episodes,
        episodes_per_column=None if is_calvin else ev.config.episodes,
        subtasks=ev.config.length if is_calvin else 1,
        seed=cfg.seed,
        key_stream=calvin.CHAIN_STREAM if is_calvin else rlbench.RLBENCH_STREAM,
        step_budget=ev.engine.config.max_steps,
        call_budget=cfg.calls,
        control_hz=1.0 / ev.engine.dt,
        policy_mode=policy.mode,
        policy_horizon=policy.horizon,
        views=tuple(env.config.views),
        image_size=tuple(env.config.image_size),
        deviations=protocol.CALVIN_DEVIATIONS if is_calvin else protocol.RLBENCH_DEVIATIONS,
        environment={"env": type(env).__name__, "config": repr(env.config)},
        runtime={
            "device": jax.devices()[0].device_kind,
            "jax": jax.__version__,
            "platform": platform.platform(),
            "wall time": f"{wall:.0f} s (compile included)",
            "chunk": cfg.chunk or "all at once",
            "devices": ev.engine.world_multiple,
        },
    )


def _strips(cfg: Evaluate, ev: Any, env: Any, out: Path) -> list[str]:
    if not cfg.strips or ev.frames is None:
        return []
    frames, sub = ev.frames["frames"], ev.frames["frame_sub"]
    paths = []
    for r in range(sub.shape[1]):
        if cfg.suite == "calvin":
            chain = ev.frames["chains"][r]
            labels = [env.task_names[chain[s]] if s >= 0 else "" for s in sub[:, r]]
            name = f"chain_{r:03d}.png"
        else:
            column = ev.config.columns[ev.frames["column"][r]]
            labels = [column if s >= 0 else "" for s in sub[:, r]]
            name = f"episode_{r:03d}_{column}.png"
        paths.append(str(protocol.save_strip(out / "strips" / name, frames[:, r], labels,
                                             cfg.strip_every)))  # fmt: skip
    return paths


def offline(cfg: Evaluate, out: Path) -> dict[str, Any]:
    """Offline metrics per task family on the checkpoint's held-out split."""
    from vla3d_jax.eval.offline import evaluate_offline

    report = evaluate_offline(dataclasses.replace(cfg.offline, checkpoint=cfg.checkpoint))
    write_json(out / "results.json", {k: report[k] for k in ("config", "results")})
    write_json(out / "predictions.json", report["samples"])
    (out / "report.md").write_text(
        f"# Offline evaluation of {cfg.checkpoint}\n\n{report['table']}\n"
    )
    print(report["table"])
    print(f"wrote {out / 'report.md'}, {out / 'results.json'}, {out / 'predictions.json'}")
    return report


def main(cfg: Evaluate) -> dict[str, Any]:
    enable_compilation_cache()
    out = prepare_run_dir(cfg.out, overwrite=cfg.overwrite)
    if cfg.suite == "offline":
        return offline(cfg, out)
    ev, env, params = _suite(cfg)
    total = ev.config.chains if cfg.suite == "calvin" else ev.num_episodes
    unit = "chain" if cfg.suite == "calvin" else "episode"
    bar = tqdm(total=total, desc=f"{cfg.suite} / {ev.policy.name}", unit=unit)

    def progress(done: int, partial: dict) -> None:
        bar.update(done - bar.n)
        key = "completed" if cfg.suite == "calvin" else "success"
        bar.set_postfix({"avg len" if cfg.suite == "calvin" else "success": float(
            np.mean(partial[key]))})  # fmt: skip

    t0 = time.time()
    with deferred_sigint() as sigint:  # Ctrl-C: stop after the chunk, report what is done
        result = ev.run(params, progress=progress, stop=lambda: sigint.requested)
    bar.close()
    wall = time.time() - t0
    summary = result["summary"]
    done = len(result["index"])
    cut = Partial(done, total, unit) if done < total else None
    if cut:
        summary["interrupted"] = cut.record()
    card = _card(cfg, ev, env, wall)
    if cfg.suite == "calvin":
        table = protocol.calvin_table([(ev.policy.name, summary)], paper=cfg.paper_rows)
        extra = "## Per-task success\n\n" + protocol.task_table(summary["tasks"])
        episodes = [
            {"chain": int(i), "tasks": [env.task_names[t] for t in ch],
             "success": s.tolist(), "steps": f.tolist(), "diverged": bool(d)}
            for i, ch, s, f, d in zip(result["index"], result["chain"], result["success"],
                                      result["first"], result["diverged"], strict=True)
        ]  # fmt: skip
    else:
        table = protocol.rlbench_table([(ev.policy.name, summary)], paper=cfg.paper_rows)
        extra = ""
        episodes = [
            {"episode": int(i), "column": ev.config.columns[c], "variation": int(v),
             "success": bool(s), "steps": int(f), "diverged": bool(d)}
            for i, c, v, s, f, d in zip(result["index"], result["column"], result["variation"],
                                        result["success"], result["first"], result["diverged"],
                                        strict=True)
        ]  # fmt: skip
    if cut:
        extra = f"{cut.note()}\n\n" + extra
    paths = protocol.write_report(out, card, table, summary, extra)
    write_json(out / "episodes.json", episodes)
    if cut:
        raise cut.error(out)
    strips = _strips(cfg, ev, env, out)
    print(table)
    print(f"wrote {paths['markdown']}, {paths['json']}, {len(strips)} strips ({wall:.0f} s)")
    return {"summary": summary, "card": card.to_dict(), "strips": strips, "out": str(out)}


if __name__ == "__main__":
    main(tyro.cli(Evaluate))
