"""The training loop: exact resume, run-directory rules, logs, checkpoints, evaluation, the
non-finite stop and interruption, on the tiny regression model."""

import json
import signal
import struct
import threading

import grain
import jax
import numpy as np
import pytest
from flax import nnx
from tensorboardX.proto import event_pb2
from train_tiny import ArrayIterator, TinyConfig, loss_fn, tiny_optimizer_config

from vla3d_jax import runtime, sharding
from vla3d_jax.train import checkpoint, loop, metrics_log
from vla3d_jax.train import state as state_lib
from vla3d_jax.train.optimizer import make_optimizer
from vla3d_jax.train.prefetch import Prefetcher

MODEL = TinyConfig()


@pytest.fixture(scope="module")
def mesh():
    return sharding.make_mesh(sharding.MeshConfig(data=4, fsdp=2))


def _train(workdir, mesh, num_steps, it=None, **kw):
    loop_kw = {k: kw.pop(k) for k in list(kw) if k in loop.LoopConfig.__dataclass_fields__}
    cfg = loop.LoopConfig(
        **{"num_steps": num_steps, "log_every": 1, "checkpoint_every": 2, "progress": False}
        | loop_kw
    )
    return loop.train(
        cfg,
        workdir,
        model_fn=MODEL.create,
        optimizer=make_optimizer(tiny_optimizer_config()),
        loss_fn=loss_fn,
        train_iter=ArrayIterator() if it is None else it,
        mesh=mesh,
        **{"assets": {"dataset": {"mean": [0.5, 1.5]}}} | kw,
    )


def _train_records(workdir):
    """The last record of every train step (later records supersede earlier ones)."""
    records = {}
    for r in metrics_log.read_metrics(workdir):
        if "loss" in r:
            records[r["step"]] = {k: v for k, v in r.items() if k not in loop.TIMING_KEYS}
    return records


def _params(workdir):
    return checkpoint.restore_params_only(workdir / loop.CHECKPOINT_DIR)


def _assert_trees_equal(a, b):
    flat_a, flat_b = _flatten(a), _flatten(b)
    assert flat_a.keys() == flat_b.keys()
    for k in flat_a:
        np.testing.assert_array_equal(flat_a[k], flat_b[k], err_msg=k)


def _flatten(tree, prefix=""):
    out = {}
    for k, v in tree.items():
        out |= _flatten(v, f"{prefix}/{k}") if isinstance(v, dict) else {f"{prefix}/{k}": v}
    return out


def test_train_two_then_resume_to_four_equals_four_straight(tmp_path, mesh):
    straight = tmp_path / "straight"
    final = _train(straight, mesh, 4)
    resumed = tmp_path / "resumed"
    _train(resumed, mesh, 2)
    assert checkpoint.Checkpointer(resumed / loop.CHECKPOINT_DIR).all_steps() == [2]
    # The checkpoint's rng stream wins over the config's seed on resume.
    final_resumed = _train(resumed, mesh, 4, resume=True, seed=123)

    assert final_resumed == final and final["loss"] > 0
    _assert_trees_equal(_params(resumed), _params(straight))
    assert _train_records(resumed) == _train_records(straight)
    assert sorted(_train_records(resumed)) == [1, 2, 3, 4]
    # The checkpoint holds the data position and the run's description.
    restored = checkpoint.Checkpointer(resumed / loop.CHECKPOINT_DIR)
    assert restored.all_steps() == [2, 4]
    assets = checkpoint.restore_assets(resumed / loop.CHECKPOINT_DIR)
    assert assets["dataset"] == {"mean": [0.5, 1.5]}
    assert assets["train_loop"]["num_steps"] == 4 and assets["optimizer"]["peak_lr"] == 1e-2


def test_prefetched_and_inline_batches_train_alike(tmp_path, mesh):
    final = _train(tmp_path / "ahead", mesh, 5, prefetch=3)
    assert _train(tmp_path / "inline", mesh, 5, prefetch=0) == final
    _assert_trees_equal(_params(tmp_path / "ahead"), _params(tmp_path / "inline"))
    assert _train_records(tmp_path / "ahead") == _train_records(tmp_path / "inline")
    # The checkpoint's data state is the one after the last batch trained on, not after the
    # batches the thread had taken ahead.
    ckpt = checkpoint.Checkpointer(tmp_path / "ahead" / loop.CHECKPOINT_DIR)
    assert ckpt.all_steps() == [2, 4, 5]


def test_an_iterator_error_in_the_prefetch_thread_reaches_the_loop(tmp_path, mesh):
    class Broken(ArrayIterator):
        def __next__(self):
            if self.index == 3:
                raise OSError("train-00007.array_record: unreadable")
            return super().__next__()

    with pytest.raises(OSError, match="train-00007.array_record: unreadable"):
        _train(tmp_path, mesh, 6, it=Broken())
    assert checkpoint.Checkpointer(tmp_path / loop.CHECKPOINT_DIR).all_steps() == [2]
    fetch = Prefetcher(Broken(), mesh, depth=2, limit=6)
    assert [fetch.next()[1] for _ in range(3)] == [{"index": i} for i in (1, 2, 3)]
    for _ in range(2):  # the error stays: a second call does not wait for a stopped thread
        with pytest.raises(OSError, match="unreadable"):
            fetch.next()
    assert not fetch.close()


def test_a_blocked_iterator_stops_the_loop_with_a_timeout(tmp_path, mesh):
    # As a Grain loader does when one of its worker processes died while starting: next()
    # never returns, and closing it would wait on the same dead worker.
    class Blocked(ArrayIterator):
        closed = False

        def __next__(self):
            if self.index == 3:
                threading.Event().wait()
            return super().__next__()

        def close(self):
            self.closed = True

    it = Blocked()
    with pytest.raises(TimeoutError, match="no batch from the data iterator within 1 s"):
        _train(tmp_path, mesh, 6, it=it, data_timeout_s=1.0)
    assert not it.closed  # left alone: closing it would block the same way
    assert checkpoint.Checkpointer(tmp_path / loop.CHECKPOINT_DIR).all_steps() == [2]
    fetch = Prefetcher(Blocked(), mesh, depth=2, limit=6, timeout_s=0.2)
    assert [fetch.next()[1] for _ in range(3)] == [{"index": i} for i in (1, 2, 3)]
    with pytest.raises(TimeoutError):
        fetch.next()
    assert fetch.blocked and not fetch.close()  # returns at once, without joining the thread
    with pytest.raises(ValueError, match="data_timeout_s must be >= 0"):
        loop.LoopConfig(data_timeout_s=-1.0)


def test_resume_with_a_grain_iterator(tmp_path, mesh):
    source = ArrayIterator()
    rows = [
        {k: v[i] for k, v in source.global_batch_at(j).items()} for j in range(4) for i in range(16)
    ]

    def grain_iter():
        return iter(grain.MapDataset.source(rows).batch(16).to_iter_dataset())

    _train(tmp_path / "straight", mesh, 4, it=grain_iter())
    _train(tmp_path / "resumed", mesh, 2, it=grain_iter())
    it = grain_iter()
    _train(tmp_path / "resumed", mesh, 4, it=it, resume=True)
    assert it.get_state() == {"next_index": 4}  # restored to 2, then two more batches
    _assert_trees_equal(_params(tmp_path / "resumed"), _params(tmp_path / "straight"))
    # The grain run saw the same data as the in-memory iterator.
    _train(tmp_path / "memory", mesh, 4)
    _assert_trees_equal(_params(tmp_path / "memory"), _params(tmp_path / "straight"))


def test_an_iterator_with_close_is_closed_when_training_ends(tmp_path, mesh):
    class Closing(ArrayIterator):
        closed = 0

        def close(self):
            self.closed += 1

    it = Closing()
    _train(tmp_path, mesh, 2, it=it)
    assert it.closed == 1


def test_run_directory_is_refused_without_resume_or_overwrite(tmp_path, mesh):
    _train(tmp_path, mesh, 2)
    with pytest.raises(FileExistsError, match="--resume.*--overwrite"):
        _train(tmp_path, mesh, 2)
    # Overwrite starts afresh: old checkpoints and logs are gone, not mixed in.
    _train(tmp_path, mesh, 1, overwrite=True, checkpoint_every=5)
    assert checkpoint.Checkpointer(tmp_path / loop.CHECKPOINT_DIR).all_steps() == [1]
    assert [r["step"] for r in metrics_log.read_metrics(tmp_path)] == [1]


def _read_events(path):
    """Scalars of a TensorBoard event file: TFRecord framing (length, crc, data, crc)."""
    data, offset, scalars = path.read_bytes(), 0, []
    while offset < len(data):
        (length,) = struct.unpack("<Q", data[offset : offset + 8])
        event = event_pb2.Event.FromString(data[offset + 12 : offset + 12 + length])
        offset += 12 + length + 4
        scalars += [(event.step, v.tag, v.simple_value) for v in event.summary.value]
    return scalars


def test_metrics_jsonl_and_tensorboard_are_written(tmp_path, mesh, capsys):
    final = _train(tmp_path, mesh, 3, log_every=2, checkpoint_every=10)
    # One line says how long the start took (state, then the first step's batch and compile).
    (started,) = [x for x in capsys.readouterr().out.splitlines() if x.startswith("first step")]
    assert "after the loop began: the state was ready at" in started
    records = metrics_log.read_metrics(tmp_path)
    assert [r["step"] for r in records] == [2, 3]  # every log_every steps, and the last
    for key in ("loss", "grad_norm", "param_norm", "update_norm", "learning_rate", "mae"):
        assert all(np.isfinite(r[key]) for r in records), key
    assert records[-1]["nonfinite"] == 0.0 and records[-1]["loss"] == final["loss"]
    (events,) = (tmp_path / metrics_log.TENSORBOARD_DIR).glob("events.out.tfevents.*")
    scalars = _read_events(events)
    losses = [(step, value) for step, tag, value in scalars if tag == "loss"]
    assert losses == [(r["step"], pytest.approx(r["loss"], rel=1e-6)) for r in records]
    assert {tag for _, tag, _ in scalars} >= {"learning_rate", "grad_norm", "steps_per_sec"}
    # Host timings of each log window: input (next batch) and the wait for the step, in ms.
    assert all(r[k] >= 0.0 for r in records for k in loop.TIMING_KEYS)
    # The writer appends: a second writer on the same directory keeps what is there.
    with metrics_log.MetricsWriter(tmp_path, start_step=3, tensorboard=False) as writer:
        writer.write(4, {"loss": float("nan")})
    lines = (tmp_path / metrics_log.METRICS_FILE).read_text().splitlines()
    assert len(lines) == 3 and json.loads(lines[-1]) == {"step": 4, "loss": None}


def test_nonfinite_steps_stop_the_loop(tmp_path, mesh):
    it = ArrayIterator(nan_from=2)
    with pytest.raises(loop.NonFiniteError, match="3 consecutive train steps.*after step 2"):
        _train(tmp_path, mesh, 10, it=it, max_nonfinite=3, log_every=100)
    records = metrics_log.read_metrics(tmp_path)
    # Skipped steps are always logged, whatever log_every says.
    assert [(r["step"], r["nonfinite"], r["loss"]) for r in records] == [
        (3, 1.0, None),
        (4, 1.0, None),
        (5, 1.0, None),
    ]
    assert all(r["update_norm"] == 0.0 for r in records)


def test_interrupt_saves_a_checkpoint_and_resume_continues_exactly(tmp_path, mesh):
    _train(tmp_path / "straight", mesh, 4)
    run = tmp_path / "interrupted"
    with pytest.raises(KeyboardInterrupt):
        _train(run, mesh, 4, it=ArrayIterator(interrupt_at=3), checkpoint_every=10)
    assert checkpoint.Checkpointer(run / loop.CHECKPOINT_DIR).all_steps() == [3]
    _train(run, mesh, 4, resume=True)
    _assert_trees_equal(_params(run), _params(tmp_path / "straight"))


def test_sigint_stops_after_the_step_checkpointed_and_resume_continues_exactly(tmp_path, mesh):
    # Without prefetching, batch 3 is taken (and the signal sent) after step 3 is dispatched:
    # the loop runs step 4 on it, then stops. The state of step 4 is saved, not lost in a
    # donated call, and the resumed run matches the straight one.
    _train(tmp_path / "straight", mesh, 6)
    run, before = tmp_path / "interrupted", signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt, match="stopped after step 4, checkpointed"):
        _train(run, mesh, 6, it=ArrayIterator(sigint_at=3), checkpoint_every=10, prefetch=0)
    assert checkpoint.Checkpointer(run / loop.CHECKPOINT_DIR).all_steps() == [4]
    assert signal.getsignal(signal.SIGINT) is before
    _train(run, mesh, 6, resume=True)
    _assert_trees_equal(_params(run), _params(tmp_path / "straight"))


def test_deferred_sigint_asks_once_then_interrupts():
    before = signal.getsignal(signal.SIGINT)
    with runtime.deferred_sigint() as stop:
        assert not stop.requested
        signal.raise_signal(signal.SIGINT)
        assert stop.requested
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is before
    seen = []

    def in_thread():
        with runtime.deferred_sigint() as stop:
            seen.append((stop.requested, signal.getsignal(signal.SIGINT)))

    thread = threading.Thread(target=in_thread)
    thread.start()
    thread.join()
    assert seen == [(False, before)]


def test_checkpoints_keep_and_restore_params_only(tmp_path, mesh):
    final = _train(tmp_path, mesh, 5, checkpoint_every=1, keep=2)
    ckpt_dir = tmp_path / loop.CHECKPOINT_DIR
    assert checkpoint.Checkpointer(ckpt_dir).all_steps() == [4, 5]
    latest, earlier = checkpoint.restore_params_only(ckpt_dir), _params_at(ckpt_dir, 4)
    assert isinstance(latest["out"]["kernel"], np.ndarray)
    assert latest["hidden"]["kernel"].shape == (MODEL.d_in, MODEL.d_hidden)
    assert not np.array_equal(latest["out"]["kernel"], earlier["out"]["kernel"])
    norm = np.sqrt(sum(np.sum(v.astype(np.float64) ** 2) for v in _flatten(latest).values()))
    assert norm == pytest.approx(final["param_norm"], rel=1e-5)
    # Onto a target: sharded as the target says (here FSDP over 2 devices, another layout
    # than the run's replicated one).
    fsdp = sharding.MeshConfig(fsdp=2, fsdp_min_size=32)
    opt = make_optimizer(tiny_optimizer_config())
    _, abstract, _ = state_lib.abstract_state(MODEL.create, opt, mesh, jax.random.key(0), fsdp)
    sharded = checkpoint.restore_params_only(ckpt_dir, target=nnx.to_pure_dict(abstract.params))
    kernel = sharded["hidden"]["kernel"]
    assert kernel.sharding.spec == jax.sharding.PartitionSpec(None, "fsdp")
    np.testing.assert_array_equal(kernel, latest["hidden"]["kernel"])
    with pytest.raises(FileNotFoundError, match=r"no checkpoint at step 1 .*saved: \[4, 5\]"):
        checkpoint.restore_params_only(ckpt_dir, step=1)


def test_resolve_step_says_when_a_run_saved_nothing(tmp_path):
    with checkpoint.Checkpointer(tmp_path / "checkpoints"):
        pass
    with pytest.raises(FileNotFoundError, match="no checkpoint saved in .*checkpoints"):
        checkpoint.resolve_step(tmp_path / "checkpoints")


def _params_at(ckpt_dir, step):
    return checkpoint.restore_params_only(ckpt_dir, step=step)


def test_assets_round_trip_bytes_and_reject_non_json(tmp_path, mesh):
    blob = bytes(range(256))
    _train(tmp_path / "ok", mesh, 1, assets={"tokenizer": checkpoint.encode_bytes(blob)})
    saved = checkpoint.restore_assets(tmp_path / "ok" / loop.CHECKPOINT_DIR)
    assert checkpoint.decode_bytes(saved["tokenizer"]) == blob
    with pytest.raises(TypeError, match="checkpoint assets must be JSON-serialisable"):
        _train(tmp_path / "bad", mesh, 1, assets={"tokenizer": blob})
    with pytest.raises(ValueError, match="'optimizer' is reserved"):
        _train(tmp_path / "reserved", mesh, 1, assets={"optimizer": "adam"})


def test_held_out_evaluation_is_logged(tmp_path, mesh):
    held_out = ArrayIterator(seed=7)
    batches = [held_out.global_batch_at(i) for i in range(2)]
    eval_fn = loop.held_out_eval(loss_fn, lambda: iter(batches), mesh)
    final = _train(tmp_path, mesh, 4, eval_fn=eval_fn, eval_every=2)
    evals = [r for r in metrics_log.read_metrics(tmp_path) if "eval/loss" in r]
    assert [r["step"] for r in evals] == [2, 4]
    assert evals[0]["eval/loss"] != evals[1]["eval/loss"]  # the model moved in between
    assert final["eval/loss"] == pytest.approx(evals[1]["eval/loss"])
    assert set(final) >= {"loss", "mae", "eval/loss", "eval/mae"}


def test_the_last_step_is_saved_before_its_evaluation(tmp_path, mesh):
    # An evaluation that never returns (here: fails) leaves the trained state on disk; a run
    # killed outright while compiling its evaluation gets no chance to save afterwards.
    def failing_eval(graphdef, state):
        raise RuntimeError("evaluation failed")

    with pytest.raises(RuntimeError, match="evaluation failed"):
        _train(tmp_path, mesh, 3, eval_fn=failing_eval)
    assert checkpoint.Checkpointer(tmp_path / loop.CHECKPOINT_DIR).all_steps() == [2, 3]


def test_iterator_without_state_is_refused(tmp_path, mesh):
    with pytest.raises(TypeError, match="get_state.*lacks get_state, set_state"):
        _train(tmp_path, mesh, 1, it=iter([{"x": np.zeros((16, 4))}]))


def test_loop_config_errors():
    with pytest.raises(ValueError, match="LoopConfig.max_nonfinite must be >= 1"):
        loop.LoopConfig(max_nonfinite=0)
    with pytest.raises(ValueError, match="LoopConfig.eval_every must be >= 0"):
        loop.LoopConfig(eval_every=-1)
    with pytest.raises(ValueError, match="LoopConfig.max_minutes must be >= 0"):
        loop.LoopConfig(max_minutes=-1.0)


def test_time_limit_stops_with_a_checkpoint_and_resume_continues(tmp_path, mesh):
    """A run past max_minutes stops after the step in flight, saved as a last step; a resumed
    run without the limit continues to num_steps."""
    it = ArrayIterator()
    _train(tmp_path, mesh, 6, it=it, max_minutes=1e-9, prefetch=4)
    assert checkpoint.Checkpointer(tmp_path / loop.CHECKPOINT_DIR).latest_step() == 1
    assert it.get_state() == {"index": 1}  # the batches taken ahead are given back
    _train(tmp_path, mesh, 3, resume=True)
    assert sorted(_train_records(tmp_path)) == [1, 2, 3]


class _BytesStateIterator(ArrayIterator):
    """State as JSON bytes, as Grain's DataLoader iterator gives it."""

    def get_state(self) -> bytes:
        return json.dumps(super().get_state()).encode()

    def set_state(self, state: bytes) -> None:
        assert isinstance(state, bytes), type(state)
        super().set_state(json.loads(state))


def test_bytes_iterator_state_round_trips(tmp_path, mesh):
    _train(tmp_path / "straight", mesh, 3)
    _train(tmp_path / "resumed", mesh, 2, it=_BytesStateIterator())
    it = _BytesStateIterator()
    _train(tmp_path / "resumed", mesh, 3, it=it, resume=True)
    assert it.get_state() == b'{"index": 3}'
    _assert_trees_equal(_params(tmp_path / "resumed"), _params(tmp_path / "straight"))


def test_empty_iterator_is_an_error(tmp_path, mesh):
    with pytest.raises(ValueError, match="train_iter yielded no batch"):
        _train(tmp_path, mesh, 2, it=_Empty())


class _Empty(ArrayIterator):
    def __next__(self):
        raise StopIteration


def test_means_are_weighted_by_their_counts_and_empty_ones_dropped():
    batches = [
        {"loss": 2.0, "accuracy": 0.5, "tokens": 10.0, "loss_a": 1.0, "tokens_a": 10.0,
         "loss_b": 0.0, "tokens_b": 0.0, "rgbd_loss": 0.0, "rgbd_samples": 0.0, "mae": 4.0},
        {"loss": 4.0, "accuracy": 1.0, "tokens": 30.0, "loss_a": 3.0, "tokens_a": 20.0,
         "loss_b": 5.0, "tokens_b": 10.0, "rgbd_loss": 6.0, "rgbd_samples": 2.0, "mae": 2.0},
    ]  # fmt: skip
    mean = metrics_log.weighted_mean(batches)
    assert mean["loss"] == 3.0 and mean["mae"] == 3.0  # no count: equal weight per batch
    assert mean["accuracy"] == pytest.approx((0.5 * 10 + 30) / 40)
    assert mean["loss_a"] == pytest.approx((10 + 60) / 30)
    assert mean["loss_b"] == 5.0 and mean["rgbd_loss"] == 6.0  # the empty batch does not count
    assert metrics_log.weighted_mean([batches[0]]).keys() == {
        "loss", "accuracy", "tokens", "loss_a", "tokens_a", "tokens_b", "rgbd_samples", "mae"
    }  # fmt: skip
    assert (
        metrics_log.without_empty(batches[0]).keys()
        == metrics_log.weighted_mean([batches[0]]).keys()
    )


def test_init_params_get_abstract_leaves_and_loaded_ones_skip_the_initialiser(tmp_path, mesh):
    opt = make_optimizer(tiny_optimizer_config())
    _, abstract, init = state_lib.abstract_state(MODEL.create, opt, mesh, jax.random.key(0))
    fresh = init()
    given = np.full(abstract.params["out"]["kernel"].shape, 0.5, np.float32)
    sharding_of = abstract.params["out"]["kernel"].sharding
    names = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(fresh.params)]
    loaded = [
        jax.device_put(given, sharding_of) if "'out'" in n and "kernel" in n else None
        for n in names
    ]
    assert sum(x is not None for x in loaded) == 1
    state = init(loaded)
    np.testing.assert_array_equal(state.params["out"]["kernel"], given)
    pairs = zip(names, jax.tree.leaves(fresh.params), jax.tree.leaves(state.params), strict=True)
    for n, a, b in pairs:
        if "'out'" not in n or "kernel" not in n:
            np.testing.assert_array_equal(a, b, err_msg=n)  # the model's own initialisation
    assert int(state.step) == 0 and not any(np.any(x) for x in jax.tree.leaves(state.opt_state))
    for x, want in zip(jax.tree.leaves(state), jax.tree.leaves(abstract), strict=True):
        assert x.sharding == want.sharding
    with pytest.raises(ValueError, match="1 loaded entries for 4 parameter leaves"):
        init(loaded[:1])

    # In the loop: `init_params` sees the abstract leaves and sets the ones it loads.
    seen = []

    def init_params(params):
        seen.extend(type(x) for x in jax.tree.leaves(params))
        out = params["out"]["kernel"]
        params["out"]["kernel"] = jax.device_put(np.full(out.shape, 0.5, out.dtype), out.sharding)
        return params

    _train(tmp_path, mesh, 1, init_params=init_params)
    assert set(seen) == {jax.ShapeDtypeStruct}
    np.testing.assert_allclose(_params(tmp_path)["out"]["kernel"], 0.5, atol=0.05)
