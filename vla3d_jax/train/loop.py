"""The generic training loop every stage runs: a stage supplies a model factory, an optimiser,
a loss function and a data iterator; the loop owns the run directory, state creation or exact
resume, logging, evaluation, checkpoints and interruption.

Run directory layout: `checkpoints/<step>/` (Orbax), `metrics.jsonl`, `tensorboard/`.

The data iterator protocol is Grain's: `next(it)` gives this process's slice of the global batch
(a dict of numpy arrays), `it.get_state()` a JSON-able state (a dict, or JSON bytes) and
`it.set_state(state)` rewinds to it. States are saved with every checkpoint, so a resumed run
sees exactly the batches it would have seen.
"""

import contextlib
import dataclasses
import shutil
import time
import warnings
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import nnx
from jax.experimental import multihost_utils
from jax.sharding import Mesh

from vla3d_jax import runtime, sharding
from vla3d_jax.sharding import MeshConfig
from vla3d_jax.train import checkpoint as ckpt_lib
from vla3d_jax.train import metrics_log
from vla3d_jax.train import step as step_lib
from vla3d_jax.train.optimizer import Optimizer
from vla3d_jax.train.prefetch import Prefetcher
from vla3d_jax.train.state import ModelFn, TrainState, abstract_state, state_shardings

CHECKPOINT_DIR = "checkpoints"
# eval_fn(graphdef, state) -> scalar metrics, logged with the prefix "eval/".
EvalFn = Callable[[nnx.GraphDef, TrainState], Mapping[str, float]]


# Host timings on each metrics line (see `train`): they differ between otherwise equal runs.
TIMING_KEYS = ("steps_per_sec", "step_ms", "input_ms", "wait_ms")


class NonFiniteError(FloatingPointError):
    """Raised when too many consecutive train steps had a non-finite loss or gradient."""


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    num_steps: int = 1000  # train steps (micro-batches) to reach; a resumed run continues to it
    log_every: int = 10  # write metrics every this many steps (and at the last step)
    eval_every: int = 0  # run eval_fn every this many steps; 0 = only after the last step
    checkpoint_every: int = 1000  # save every this many steps (and at the last step)
    keep: int = 3  # checkpoints kept on disk (the most recent ones)
    max_nonfinite: int = 10  # stop with NonFiniteError after this many non-finite steps in a row
    # Also stop (evaluate, checkpoint) after this many minutes of training, counted from the end of
    # the first step (its compilation excluded); 0: no limit.
    max_minutes: float = 0.0
    seed: int = 0  # base key of the run: model init and every step's rng derive from it
    progress: bool = True  # show a tqdm progress bar (process 0)
    tensorboard: bool = True  # write TensorBoard event files beside metrics.jsonl
    # CPU only: compile the train and eval steps without LLVM's backend optimisation (about 40%
    # less compile time, steps about 2x slower): for debug runs of up to a few hundred steps.
    quick_compile: bool = False
    # Batches a background thread keeps ready on the devices ahead of the step (taking them from
    # the iterator and copying them over while the loop dispatches); 0: taken between steps.
    prefetch: int = 2
    # With prefetch: stop with TimeoutError when no batch comes for this many seconds (a data
    # iterator that blocks forever, e.g. on a loader worker that died while starting); 0: wait.
    data_timeout_s: float = 600.0

    def __post_init__(self):
        for field in ("num_steps", "log_every", "checkpoint_every", "keep", "max_nonfinite"):
            if getattr(self, field) < 1:
                raise ValueError(f"LoopConfig.{field} must be >= 1, got {getattr(self, field)}")
        if self.prefetch < 0:
            raise ValueError(f"LoopConfig.prefetch must be >= 0, got {self.prefetch}")
        if self.data_timeout_s < 0:
            raise ValueError(f"LoopConfig.data_timeout_s must be >= 0, got {self.data_timeout_s}")
        if self.eval_every < 0:
            raise ValueError(f"LoopConfig.eval_every must be >= 0, got {self.eval_every}")
        if self.max_minutes < 0:
            raise ValueError(f"LoopConfig.max_minutes must be >= 0, got {self.max_minutes}")


def _check_iterator(it: Any) -> None:
    missing = [m for m in ("__next__", "get_state", "set_state") if not hasattr(it, m)]
    if missing:
        raise TypeError(
            f"train_iter must be an iterator with get_state() and set_state(state) (like "
            f"grain's DatasetIterator); {type(it).__name__} lacks {', '.join(missing)}"
        )


def _host_int(x: jax.Array) -> int:
    return int(np.asarray(x.addressable_data(0)))


def _stop_reason(sigint: bool, deadline: float | None) -> str | None:
    """Why process 0 stops after this step: "sigint", "max_minutes" or None (go on). Every
    process gets process 0's answer, in one broadcast per step on a multi-process run (clocks
    and signals differ; the processes must stop together)."""
    code = 2 if sigint else int(deadline is not None and time.perf_counter() >= deadline)
    if jax.process_count() > 1:
        code = int(multihost_utils.broadcast_one_to_all(np.int32(code)))
    return (None, "max_minutes", "sigint")[code]


def _loaded(init_params: Callable | None, abstract_params: Any) -> list | None:
    """`init_params` applied to the abstract parameters, as `init`'s `loaded` list: the arrays
    it set, None for the leaves it passed through."""
    if init_params is None:
        return None
    given = jax.tree.leaves(init_params(abstract_params))
    if len(given) != len(jax.tree.leaves(abstract_params)):
        raise ValueError("init_params must return the parameters' tree, leaf for leaf")
    return [None if isinstance(x, jax.ShapeDtypeStruct) else x for x in given]


def _prepare(workdir: Path, resume: bool, overwrite: bool) -> None:
    """Every process checks the directory; process 0 clears our own outputs on overwrite."""
    runtime.prepare_run_dir(workdir, overwrite=overwrite, resume=resume)
    if overwrite and not resume and jax.process_index() == 0:
        for name in (CHECKPOINT_DIR, metrics_log.TENSORBOARD_DIR):
            shutil.rmtree(workdir / name, ignore_errors=True)
        (workdir / metrics_log.METRICS_FILE).unlink(missing_ok=True)
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices("vla3d_jax.train.loop.prepare")


def held_out_eval(
    loss_fn: step_lib.LossFn,
    batches: Callable[[], Iterable[Mapping[str, Any]]],
    mesh: Mesh,
    seed: int = 0,
    quick_compile: bool = False,
) -> EvalFn:
    """An `EvalFn` averaging `loss_fn`'s metrics over the held-out batches `batches()` yields
    (a fresh iterable each call, so every evaluation sees the same data), with a fixed rng per
    batch index. Means with a count (`metrics_log.count_key`) are weighted by it, the rest get
    equal weight per batch. `quick_compile` as `LoopConfig.quick_compile`."""
    # Keyed by identity: a run passes the same graphdef every time, and graphdefs of models
    # holding lists in their attributes (e.g. conv padding) are not hashable.
    jitted: list[tuple[nnx.GraphDef, Callable]] = []

    def step_for(graphdef: nnx.GraphDef, state: TrainState) -> Callable:
        for known, fn in jitted:
            if known is graphdef:
                return fn
        fn = step_lib.jit_eval_step(
            step_lib.make_eval_step(graphdef, loss_fn), state_shardings(state), mesh, quick_compile
        )
        jitted.append((graphdef, fn))
        return fn

    def eval_fn(graphdef: nnx.GraphDef, state: TrainState) -> dict[str, float]:
        step = step_for(graphdef, state)
        base = jax.random.key(seed)
        records = []
        for i, batch in enumerate(batches()):
            metrics = step(state, sharding.shard_batch(batch, mesh), jax.random.fold_in(base, i))
            records.append(metrics_log.to_host(metrics))
        if not records:
            raise ValueError("held-out evaluation got no batches from batches()")
        return metrics_log.weighted_mean(records)

    return eval_fn


def train(
    loop_cfg: LoopConfig,
    workdir: str | Path,
    *,
    model_fn: ModelFn,
    optimizer: Optimizer,
    loss_fn: step_lib.LossFn,
    train_iter: Any,
    mesh: Mesh,
    assets: Mapping[str, Any] | None = None,
    eval_fn: EvalFn | None = None,
    mesh_cfg: MeshConfig | None = None,
    resume: bool = False,
    overwrite: bool = False,
    init_params: Callable[[nnx.State], nnx.State] | None = None,
) -> dict[str, float]:
    """Train to `loop_cfg.num_steps`; return the last step's metrics (and the last eval's).

    `resume` continues from the latest checkpoint in `workdir` if there is one (step,
    parameters, optimiser state, rng and data iterator state all restored) and else starts
    fresh; `overwrite` starts fresh in an existing directory, deleting its checkpoints and
    logs. A directory holding files needs one or the other. `init_params` sets the parameters a
    fresh run starts from (e.g. pretrained weights): it gets them as abstract leaves
    (`jax.ShapeDtypeStruct`s with their shardings) and returns the same tree with the leaves it
    sets replaced by arrays on those shardings (`weights.placed_like`); the leaves it returns
    as they were get the model's own initialisation, and only those are compiled and computed.
    It is not applied on resume. A SIGINT (Ctrl-C) stops the loop after the step
    in flight (process 0's signal decides on a multi-process run); that state is checkpointed
    and KeyboardInterrupt raised. A second SIGINT, or a KeyboardInterrupt raised elsewhere
    (the data iterator, a thread), interrupts at once; the state is still checkpointed where
    it is intact. If `train_iter` runs out early the run ends there (with a warning),
    checkpointed as if it were the last step. A `train_iter` with a `close()` method (a
    `Loader` with worker processes) is closed when training ends.

    Besides the step's metrics, each log line has `steps_per_sec` and three host timings, means
    over the steps since the last line: `step_ms`, the time spent in the call that queues the
    jitted step (near zero unless dispatch blocks), `input_ms`, the time to get the next batch
    on the devices (with `LoopConfig.prefetch`, only the wait for the background thread; spent
    while the device runs the step), and `wait_ms`, the time then left waiting for the step to
    finish. A loop whose `wait_ms` is near zero is held back by the host (input or dispatch),
    not by the device. When the run's first step has finished, one printed line says how long
    after the loop began and when the state was ready (built or restored); the rest of that
    time is the first batch, the step's compile and its run.
    """
    _check_iterator(train_iter)
    began = time.perf_counter()
    workdir = Path(workdir).absolute()
    _prepare(workdir, resume, overwrite)
    user_assets = dict(assets or {})
    for key in ("train_loop", "optimizer"):
        if key in user_assets:
            raise ValueError(f"assets key {key!r} is reserved: the loop stores its config there")
    user_assets |= {
        "train_loop": dataclasses.asdict(loop_cfg),
        "optimizer": dataclasses.asdict(optimizer.cfg),
    }

    replicated = sharding.replicated(mesh)
    # One key for model init, one that every step folds its index into; replicated arrays,
    # so they are valid jit arguments on every process of a multi-host run.
    init_rng, rng = jax.jit(
        lambda: tuple(jax.random.split(jax.random.key(loop_cfg.seed))),
        out_shardings=(replicated, replicated),
    )()
    graphdef, abstract, init = abstract_state(model_fn, optimizer, mesh, init_rng, mesh_cfg)
    train_step = step_lib.jit_train_step(
        step_lib.make_train_step(graphdef, optimizer, loss_fn),
        state_shardings(abstract),
        mesh,
        loop_cfg.quick_compile,
    )
    with contextlib.ExitStack() as cleanup:  # closes in reverse order, whatever happens
        checkpoints = cleanup.enter_context(
            ckpt_lib.Checkpointer(
                workdir / CHECKPOINT_DIR, save_every=loop_cfg.checkpoint_every, keep=loop_cfg.keep
            )
        )
        if resume and checkpoints.latest_step() is not None:
            restored = checkpoints.restore(abstract, rng)
            state, rng = restored.state, restored.rng
            if restored.data_state is not None:
                train_iter.set_state(restored.data_state)
        else:
            state = init(_loaded(init_params, abstract.params))
        step = _host_int(state.step)
        # The loop holds the state as its leaves (`TrainStep.flat`); `state_now()` rebuilds
        # the TrainState for what needs one (saving, evaluating).
        leaves = train_step.leaves(state)
        del state
        state_s = time.perf_counter() - began
        at = train_step.index

        def state_now() -> TrainState:
            return train_step.state(leaves)

        writer = cleanup.enter_context(
            metrics_log.MetricsWriter(workdir, start_step=step, tensorboard=loop_cfg.tensorboard)
        )
        progress = metrics_log.Progress(
            loop_cfg.num_steps, step, enabled=None if loop_cfg.progress else False
        )
        cleanup.callback(progress.close)
        data_state = train_iter.get_state()
        fetch = Prefetcher(
            train_iter, mesh, loop_cfg.prefetch, loop_cfg.num_steps - step, loop_cfg.data_timeout_s
        )

        def close_input() -> None:  # the thread stops reading first
            if fetch.close():  # it read ahead of the last step: rewind to where training ended
                train_iter.set_state(data_state)
            # A blocked iterator is left as it is: closing it would wait on it as well.
            if not fetch.blocked and callable(getattr(train_iter, "close", None)):
                train_iter.close()

        cleanup.callback(close_input)
        sigint = cleanup.enter_context(runtime.deferred_sigint())

        def save(force: bool) -> None:
            if force or checkpoints.should_save(step):
                checkpoints.save(
                    state_now(), rng=rng, assets=user_assets, data_state=data_state, force=force
                )

        final: dict[str, float] = {}
        last_log = (step, time.perf_counter())
        host_s = dict.fromkeys(("step", "input", "wait"), 0.0)  # since the last log line
        deadline = None  # set when the first step returns: compiling it is not training
        saved_on_stop = False
        started = False  # the first step of this run has finished
        try:
            batch = None
            if step < loop_cfg.num_steps:
                try:
                    batch, batch_data_state = fetch.next()
                except StopIteration:
                    raise ValueError(f"train_iter yielded no batch (at step {step})") from None
            while batch is not None:
                t0 = time.perf_counter()
                leaves, metrics = train_step.flat(leaves, batch, rng)
                host_s["step"] += time.perf_counter() - t0
                if deadline is None and loop_cfg.max_minutes:
                    deadline = time.perf_counter() + 60.0 * loop_cfg.max_minutes
                step += 1
                data_state = batch_data_state  # matches the state: the next batch is unread
                batch = None
                reason = _stop_reason(sigint.requested, deadline)
                if reason == "sigint":
                    save(force=True)
                    saved_on_stop = True
                    raise KeyboardInterrupt(f"SIGINT: stopped after step {step}, checkpointed")
                if reason == "max_minutes":
                    print(f"stopping at step {step}: LoopConfig.max_minutes reached")
                elif step < loop_cfg.num_steps:
                    t0 = time.perf_counter()
                    try:  # the next batch, while the device runs this step
                        batch, batch_data_state = fetch.next()
                    except StopIteration:
                        warnings.warn(
                            f"train_iter ran out after step {step} of {loop_cfg.num_steps}",
                            stacklevel=2,
                        )
                    host_s["input"] += time.perf_counter() - t0
                last = batch is None
                t0 = time.perf_counter()
                streak = _host_int(leaves[at.nonfinite_streak])  # waits for this step
                host_s["wait"] += time.perf_counter() - t0
                if not started:  # where a slow start went
                    started = True
                    print(
                        f"first step done {time.perf_counter() - began:.1f} s after the loop "
                        f"began: the state was ready at {state_s:.1f} s, then came the first "
                        "batch, the step's compile and its run"
                    )
                if step % loop_cfg.log_every == 0 or last or streak:
                    now = time.perf_counter()
                    steps = max(step - last_log[0], 1)
                    timing = {
                        "steps_per_sec": (step - last_log[0]) / max(now - last_log[1], 1e-9),
                        **{f"{k}_ms": 1e3 * v / steps for k, v in host_s.items()},
                    }
                    last_log, host_s = (step, now), dict.fromkeys(host_s, 0.0)
                    final = metrics_log.without_empty(metrics_log.to_host(metrics))
                    record = writer.write(step, {**final, **timing})
                    progress.update(step, record["loss"])
                else:
                    progress.update(step)
                if streak >= loop_cfg.max_nonfinite:
                    raise NonFiniteError(
                        f"{streak} consecutive train steps had a non-finite loss or gradient "
                        f"(steps {step - streak + 1}..{step}, updates skipped); the parameters "
                        f"are those after step {step - streak}. Lower the learning rate, set "
                        "grad_clip_norm, or check the data."
                    )
                # Saved before its evaluation: a run killed while evaluating (a cold compile
                # past a time limit) keeps what it trained.
                save(force=last)
                eval_due = loop_cfg.eval_every and step % loop_cfg.eval_every == 0
                if eval_fn is not None and (eval_due or last):
                    results = dict(eval_fn(graphdef, state_now()))
                    writer.write(step, results, prefix="eval/")
                    final |= {f"eval/{k}": float(v) for k, v in results.items()}
        except KeyboardInterrupt:
            if not saved_on_stop and not any(x.is_deleted() for x in leaves):
                save(force=True)  # the Checkpointer's close waits for it to be written
            raise
    return final
