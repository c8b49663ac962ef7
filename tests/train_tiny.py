"""A tiny regression model, loss and deterministic data iterator for the training tests, and the
worker of the two-process test (`python tests/train_tiny.py WORKDIR OUT.npz`, with the
`JAX_COORDINATOR_ADDRESS` / `JAX_NUM_PROCESSES` / `JAX_PROCESS_ID` environment set)."""

import dataclasses
import signal
import sys

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx


@dataclasses.dataclass(frozen=True)
class TinyConfig:
    d_in: int = 4  # input features
    d_hidden: int = 16  # hidden width
    d_out: int = 2  # regression targets
    noise: float = 0.01  # input noise drawn from the step rng (so resume must restore the rng)

    def create(self, rngs: nnx.Rngs) -> "TinyMLP":
        return TinyMLP(self, rngs=rngs)


class TinyMLP(nnx.Module):
    def __init__(self, cfg: TinyConfig, rngs: nnx.Rngs):
        self.cfg = cfg
        self.hidden = nnx.Linear(cfg.d_in, cfg.d_hidden, rngs=rngs)
        self.out = nnx.Linear(cfg.d_hidden, cfg.d_out, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """x: [B, d_in] -> [B, d_out]."""
        return self.out(nnx.gelu(self.hidden(x)))


def loss_fn(model: TinyMLP, batch: dict, rng: jax.Array):
    """Mean squared error on noisy inputs; also reports the mean absolute error."""
    x = batch["x"] + model.cfg.noise * jax.random.normal(rng, batch["x"].shape)
    err = model(x) - batch["y"]
    return jnp.mean(err**2), {"mae": jnp.mean(jnp.abs(err))}


class ArrayIterator:
    """Batch i is a pure function of (seed, i); this process yields its rows of the global batch.

    `nan_from` makes every batch from that index on hold NaN inputs; `interrupt_at` raises
    KeyboardInterrupt when that batch is requested and `sigint_at` sends the process a SIGINT."""

    def __init__(
        self,
        global_batch: int = 16,
        cfg: TinyConfig = TinyConfig(),
        seed: int = 0,
        process_index: int = 0,
        process_count: int = 1,
        nan_from: int | None = None,
        interrupt_at: int | None = None,
        sigint_at: int | None = None,
    ):
        if global_batch % process_count:
            raise ValueError(f"global_batch={global_batch} must split over {process_count}")
        self.global_batch, self.cfg, self.seed = global_batch, cfg, seed
        self.rows = slice(
            process_index * global_batch // process_count,
            (process_index + 1) * global_batch // process_count,
        )
        self.nan_from, self.interrupt_at, self.sigint_at = nan_from, interrupt_at, sigint_at
        self.index = 0

    def __iter__(self):
        return self

    def global_batch_at(self, index: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([self.seed, index])
        x = rng.normal(size=(self.global_batch, self.cfg.d_in)).astype(np.float32)
        w = np.linspace(-1.0, 1.0, self.cfg.d_in * self.cfg.d_out, dtype=np.float32)
        y = np.tanh(x @ w.reshape(self.cfg.d_in, self.cfg.d_out))
        if self.nan_from is not None and index >= self.nan_from:
            x = np.full_like(x, np.nan)
        return {"x": x, "y": y.astype(np.float32)}

    def __next__(self) -> dict[str, np.ndarray]:
        if self.interrupt_at is not None and self.index == self.interrupt_at:
            raise KeyboardInterrupt
        if self.index == self.sigint_at:
            signal.raise_signal(signal.SIGINT)
        batch = self.global_batch_at(self.index)
        self.index += 1
        return {k: v[self.rows] for k, v in batch.items()}

    def get_state(self) -> dict:
        return {"index": self.index}

    def set_state(self, state: dict) -> None:
        self.index = int(state["index"])


def tiny_optimizer_config(**overrides) -> "OptimizerConfig":  # noqa: F821 - imported late
    from vla3d_jax.train.optimizer import OptimizerConfig

    return OptimizerConfig(**{"peak_lr": 1e-2, "warmup_steps": 1, "total_steps": 10} | overrides)


def run_steps(mesh, num_steps: int, process_index: int = 0, process_count: int = 1) -> dict:
    """`num_steps` jitted train steps of the tiny model with the loop's key layout; returns
    this process's own copy of the final (replicated) parameters, flattened by path."""
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    from vla3d_jax import sharding
    from vla3d_jax.train import optimizer, state, step

    opt = optimizer.make_optimizer(tiny_optimizer_config())
    replicated = NamedSharding(mesh, P())
    init_key, step_key = jax.jit(
        lambda: tuple(jax.random.split(jax.random.key(0))), out_shardings=(replicated, replicated)
    )()
    graphdef, train_state = state.create(TinyConfig().create, opt, mesh, init_key)
    train_step = step.jit_train_step(
        step.make_train_step(graphdef, opt, loss_fn), state.state_shardings(train_state), mesh
    )
    data = ArrayIterator(process_index=process_index, process_count=process_count)
    for _ in range(num_steps):
        train_state, _ = train_step(train_state, sharding.shard_batch(next(data), mesh), step_key)
    return {
        jax.tree_util.keystr(path): np.asarray(leaf.addressable_data(0))
        for path, leaf in jax.tree_util.tree_leaves_with_path(nnx.to_pure_dict(train_state.params))
    }


def worker(workdir: str, out: str) -> None:
    """One process of the two-process run: 3 train steps on a global batch sharded over both
    processes, by hand and through the loop (which also checkpoints)."""
    from jax.experimental import multihost_utils

    from vla3d_jax import sharding
    from vla3d_jax.train import checkpoint, loop, optimizer

    index, count = sharding.init_distributed()
    assert count == 2 and jax.device_count() == 2, (count, jax.devices())
    mesh = sharding.make_mesh(sharding.MeshConfig())
    local = run_steps(mesh, 3, index, count)
    final = loop.train(
        loop.LoopConfig(num_steps=3, log_every=1, checkpoint_every=3, progress=False),
        workdir,
        model_fn=TinyConfig().create,
        optimizer=optimizer.make_optimizer(tiny_optimizer_config()),
        loss_fn=loss_fn,
        train_iter=ArrayIterator(process_index=index, process_count=count),
        mesh=mesh,
        assets={"note": "two-process test"},
    )
    saved = checkpoint.restore_params_only(f"{workdir}/{loop.CHECKPOINT_DIR}")
    saved = {jax.tree_util.keystr(p): v for p, v in jax.tree_util.tree_leaves_with_path(saved)}
    np.savez(
        out,
        final_loss=np.asarray(final["loss"]),
        **{f"local{k}": v for k, v in local.items()},
        **{f"saved{k}": np.asarray(v) for k, v in saved.items()},
    )
    multihost_utils.sync_global_devices("train_tiny.worker.done")


if __name__ == "__main__":
    worker(sys.argv[1], sys.argv[2])
