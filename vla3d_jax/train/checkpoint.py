"""Checkpoints: an Orbax `CheckpointManager` with three items per step.

- `params`: the model parameters as a pure nested dict (`nnx.to_pure_dict`), so evaluation and
  export read them without the optimiser (`restore_params_only`).
- `train_state`: everything else a step replaces (step, optimiser state, model variables,
  counters) and the base rng key, so a resumed run continues exactly.
- `assets` (JSON): the run's own description (config, dataset statistics, tokenizer bytes as
  base64 via `encode_bytes`) under `"user"`, and every process's data iterator state under
  `"data_iterators"` (index = process index).

Orbax writes each step into a temporary directory and renames it when complete, so a crash
during a save never loses the checkpoints already written. Nothing is pickled.
"""

import base64
import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from etils import epath
from flax import nnx
from jax.experimental import multihost_utils

from vla3d_jax.train.state import TrainState

_BYTES_KEY = "__bytes_base64__"


def encode_bytes(data: bytes) -> str:
    """Bytes (e.g. a SentencePiece model file) as base64 text for the JSON `assets`."""
    return base64.b64encode(data).decode("ascii")


def decode_bytes(text: str) -> bytes:
    """The inverse of `encode_bytes`."""
    return base64.b64decode(text.encode("ascii"), validate=True)


def _check_json(value: Any, what: str) -> None:
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise TypeError(
            f"{what} must be JSON-serialisable (dicts, lists, str, finite numbers, bools, None; "
            f"bytes through encode_bytes): {err}"
        ) from None


def _wrap_iterator_state(state: Any) -> Any:
    # Grain's DatasetIterator gives a dict; its DataLoader iterator gives JSON bytes.
    return {_BYTES_KEY: encode_bytes(state)} if isinstance(state, bytes) else state


def _unwrap_iterator_state(state: Any) -> Any:
    if isinstance(state, dict) and set(state) == {_BYTES_KEY}:
        return decode_bytes(state[_BYTES_KEY])
    return state


def _allgather_json(value: Any) -> list[Any]:
    """`value` from every process, in process order (a collective: every process calls it)."""
    if jax.process_count() == 1:
        return [value]
    data = np.frombuffer(json.dumps(value).encode("utf-8"), np.uint8)
    sizes = multihost_utils.process_allgather(np.array([data.size], np.int32))
    padded = np.zeros(int(np.max(sizes)), np.uint8)
    padded[: data.size] = data
    gathered = multihost_utils.process_allgather(padded)
    return [
        json.loads(bytes(row[: int(n)]).decode("utf-8"))
        for row, n in zip(gathered, np.ravel(sizes), strict=True)
    ]


@dataclasses.dataclass(frozen=True)
class Restored:
    step: int
    state: TrainState
    rng: jax.Array  # the run's base key, as created
    assets: dict[str, Any]  # the user assets saved with the step
    data_state: Any  # this process's data iterator state (None if none was saved)


class Checkpointer:
    """Saves and restores train states under `directory` (one subdirectory per step)."""

    def __init__(
        self,
        directory: str | Path,
        *,
        save_every: int = 1000,
        keep: int | None = 3,
        async_save: bool = True,
    ):
        if save_every < 1:
            raise ValueError(f"save_every must be >= 1, got {save_every}")
        if keep is not None and keep < 1:
            raise ValueError(f"keep must be >= 1 or None (keep all), got {keep}")
        self.directory = Path(directory).absolute()
        policies = ocp.checkpoint_managers
        options = ocp.CheckpointManagerOptions(
            save_decision_policy=policies.FixedIntervalPolicy(save_every),
            preservation_policy=policies.LatestN(keep),
            enable_async_checkpointing=async_save,
            create=True,
        )
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def should_save(self, step: int) -> bool:
        return self.manager.should_save(step)

    def save(
        self,
        state: TrainState,
        *,
        rng: jax.Array,
        assets: Mapping[str, Any],
        data_state: Any = None,
        force: bool = False,
    ) -> bool:
        """Save `state` at its step if the interval says so (or `force`); True if saved.

        Every process calls it (the data iterator states are gathered here). A step that is
        already saved is not saved again.
        """
        step = int(np.asarray(state.step.addressable_data(0)))
        if step in self.manager.all_steps() or not (force or self.should_save(step)):
            return False
        _check_json(dict(assets), "checkpoint assets")
        data_state = _wrap_iterator_state(data_state)
        _check_json(data_state, "the data iterator state")
        payload = {
            "user": dict(assets),
            "data_iterators": _allgather_json(data_state),
            "process_count": jax.process_count(),
        }
        train_state = {"state": state.replace(params=None), "rng": jax.random.key_data(rng)}
        args = ocp.args.Composite(
            train_state=ocp.args.StandardSave(train_state),
            params=ocp.args.StandardSave(nnx.to_pure_dict(state.params)),
            assets=ocp.args.JsonSave(payload),
        )
        return self.manager.save(step, args=args, force=True)

    def restore(
        self, abstract: TrainState, rng_like: jax.Array, step: int | None = None
    ) -> Restored:
        """Restore `step` (default: the latest) onto `abstract`'s shapes and shardings.

        `abstract` is the train state as `jax.ShapeDtypeStruct`s with shardings
        (`state.abstract_state`); `rng_like` is a key of the kind the run uses.
        """
        steps = self.all_steps()
        if step is None:
            step = self.latest_step()
        if step is None or step not in steps:
            raise FileNotFoundError(
                f"no checkpoint at step {step} in {self.directory}; saved steps: {steps}"
            )
        replicated = jax.tree.leaves(abstract.step)[0].sharding
        key_data = jax.random.key_data(rng_like)
        target = {
            "state": abstract.replace(params=None),
            "rng": jax.ShapeDtypeStruct(key_data.shape, key_data.dtype, sharding=replicated),
        }
        restored = self.manager.restore(
            step,
            args=ocp.args.Composite(
                train_state=ocp.args.StandardRestore(target),
                params=ocp.args.StandardRestore(nnx.to_pure_dict(abstract.params)),
                assets=ocp.args.JsonRestore(),
            ),
        )
        params = jax.tree.map(lambda x: x, abstract.params)  # fresh Variables to fill
        nnx.replace_by_pure_dict(params, restored.params)
        state = restored.train_state["state"].replace(params=params)
        rng = restored.train_state["rng"]
        if jnp.issubdtype(rng_like.dtype, jax.dtypes.prng_key):
            impl = jax.random.key_impl(rng_like)
            rng = jax.jit(lambda d: jax.random.wrap_key_data(d, impl=impl))(rng)
        payload = restored.assets
        saved_count = payload.get("process_count", 1)
        if saved_count != jax.process_count():
            raise ValueError(
                f"checkpoint step {step} in {self.directory} was written by {saved_count} "
                f"processes, this run has {jax.process_count()}: the data iterator states "
                "cannot be matched to processes"
            )
        data_state = _unwrap_iterator_state(payload["data_iterators"][jax.process_index()])
        return Restored(step, state, rng, payload["user"], data_state)

    def wait_until_finished(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()

    def __enter__(self) -> "Checkpointer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def resolve_step(directory: str | Path, step: int | None = None) -> int:
    """`step` if it is saved under `directory`, the latest saved step if `step` is None."""
    directory = Path(directory).absolute()
    manager = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(create=False))
    steps = list(manager.all_steps())
    wanted = manager.latest_step() if step is None else step
    manager.close()
    if not steps:
        raise FileNotFoundError(f"no checkpoint saved in {directory} (the run saved none yet)")
    if wanted not in steps:
        raise FileNotFoundError(f"no checkpoint at step {wanted} in {directory}; saved: {steps}")
    return wanted


def _step_dir(directory: str | Path, step: int | None) -> Path:
    return Path(directory).absolute() / str(resolve_step(directory, step))


def restore_params_only(
    directory: str | Path, step: int | None = None, target: Any = None
) -> dict[str, Any]:
    """The parameters of `step` (default: the latest) as a pure nested dict.

    Without `target` the arrays come back as host numpy arrays (any device count can read
    them; keys of list entries come back as strings, which `nnx.replace_by_pure_dict`
    accepts). With `target` (a pure dict of `jax.ShapeDtypeStruct`s with shardings, e.g.
    `nnx.to_pure_dict(abstract.params)`) they are restored sharded onto it.
    """
    path = epath.Path(_step_dir(directory, step) / "params")
    handler = ocp.PyTreeCheckpointHandler()
    if target is None:
        metadata = handler.metadata(path).tree
        restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), metadata)
        args = ocp.args.PyTreeRestore(restore_args=restore_args)
    else:
        restore_args = ocp.checkpoint_utils.construct_restore_args(target)
        args = ocp.args.PyTreeRestore(item=target, restore_args=restore_args)
    return handler.restore(path, args=args)


def restore_assets(directory: str | Path, step: int | None = None) -> dict[str, Any]:
    """The user assets saved with `step` (default: the latest)."""
    path = epath.Path(_step_dir(directory, step) / "assets")
    return ocp.JsonCheckpointHandler().restore(path, args=ocp.args.JsonRestore())["user"]
