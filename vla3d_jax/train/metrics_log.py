"""Training logs: one JSON object per logged step in `metrics.jsonl`, TensorBoard event files,
and a progress bar.

`metrics.jsonl` is opened for appending and flushed after every record, so a crash loses nothing
written and a resumed run continues the same file; after a resume, steps past the restored
checkpoint appear twice and the later record is the one that counts. Non-finite values are
written as `null` (strict JSON). TensorBoard events are written with tensorboardX (protobuf-only,
no TensorFlow); a resumed run's writer purges the events past the restored step.
"""

import json
import math
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import tqdm
from tensorboardX import SummaryWriter

METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"


def to_host(metrics: Mapping[str, Any]) -> dict[str, float]:
    """Scalar metrics (replicated `jax.Array`s, numpy or Python numbers) as Python floats.

    Works on every process of a multi-host run: a replicated array is read from a local shard.
    """
    out = {}
    for name, value in metrics.items():
        if isinstance(value, jax.Array) and not value.is_fully_addressable:
            if not value.is_fully_replicated:
                raise ValueError(f"metric {name!r} is sharded across processes; reduce it first")
            value = value.addressable_data(0)
        value = np.asarray(value)
        if value.shape != ():
            raise ValueError(f"metric {name!r} must be a scalar, got shape {value.shape}")
        out[name] = float(value)
    return out


def count_key(name: str, metrics: Mapping[str, Any]) -> str | None:
    """The count metric `name` is a mean over, if `metrics` has it: `tokens` for `accuracy`,
    `tokens_<x>` for `loss_<x>` (one task family's loss), `<p>_samples` for any other `<p>_...`
    (e.g. `rgbd_loss` over the `rgbd_samples` of the alignment stage); else None."""
    if name == "accuracy":
        key = "tokens"
    elif name.startswith("loss_"):
        key = "tokens_" + name.removeprefix("loss_")
    elif "_" in name and not name.endswith("_samples"):
        key = name.split("_", 1)[0] + "_samples"
    else:
        return None
    return key if key in metrics else None


def without_empty(metrics: Mapping[str, float]) -> dict[str, float]:
    """`metrics` less the means over nothing (a family absent from the batch has count 0 and a
    placeholder mean of 0, which must not reach a log or a curve)."""
    return {
        name: value
        for name, value in metrics.items()
        if (key := count_key(name, metrics)) is None or metrics[key] > 0
    }


def weighted_mean(records: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Metrics averaged over records (batches): a mean with a count (`count_key`) weighted by
    that count, so `loss_<family>` is that family's mean over all of its tokens; every other
    metric with equal weight per record. Means whose count is 0 in every record are left out."""
    sums: dict[str, float] = {}
    weights: dict[str, float] = {}
    for record in records:
        for name, value in record.items():
            key = count_key(name, record)
            w = 1.0 if key is None else record[key]
            if w > 0:
                sums[name] = sums.get(name, 0.0) + w * value
                weights[name] = weights.get(name, 0.0) + w
    return {name: total / weights[name] for name, total in sums.items()}


def _json_value(value: float) -> float | None:
    return value if math.isfinite(value) else None


def read_metrics(workdir: str | Path) -> list[dict[str, Any]]:
    """Every record of `workdir/metrics.jsonl`, in file order."""
    path = Path(workdir) / METRICS_FILE
    with path.open() as f:
        return [json.loads(line) for line in f if line.strip()]


class MetricsWriter:
    """Appends metrics to `workdir/metrics.jsonl` and TensorBoard events under
    `workdir/tensorboard/`. Only the writing process (process 0 by default) touches files; on
    the others every method is a no-op, so callers need no `if`."""

    def __init__(
        self,
        workdir: str | Path,
        *,
        start_step: int = 0,
        tensorboard: bool = True,
        enabled: bool | None = None,
    ):
        self.enabled = jax.process_index() == 0 if enabled is None else enabled
        self.path = Path(workdir) / METRICS_FILE
        self._file = None
        self._tb = None
        if not self.enabled:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("a", encoding="utf-8")
        if tensorboard:
            # purge_step drops events a crashed run wrote past the checkpoint we resume from.
            purge = start_step + 1 if start_step > 0 else None
            self._tb = SummaryWriter(str(Path(workdir) / TENSORBOARD_DIR), purge_step=purge)

    def write(self, step: int, metrics: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
        """Record `metrics` (scalars) at `step`, names prefixed with `prefix` (e.g. "eval/").

        Returns the JSON record written (on every process, whether it writes or not).
        """
        values = {f"{prefix}{k}": v for k, v in to_host(metrics).items()}
        record = {"step": int(step), **{k: _json_value(v) for k, v in values.items()}}
        if self._file is not None:
            self._file.write(json.dumps(record, allow_nan=False) + "\n")
            self._file.flush()
        if self._tb is not None:
            for name, value in values.items():
                self._tb.add_scalar(name, value, int(step))
            self._tb.flush()
        return record

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def __enter__(self) -> "MetricsWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Progress:
    """A tqdm bar over train steps showing steps/s and the latest loss (process 0 only)."""

    def __init__(self, total: int, start: int = 0, enabled: bool | None = None):
        enabled = jax.process_index() == 0 if enabled is None else enabled
        self._bar = tqdm.tqdm(
            total=total, initial=start, unit="step", dynamic_ncols=True, disable=not enabled
        )
        self._last = (start, time.perf_counter())

    def update(self, step: int, loss: float | None = None) -> None:
        """Move the bar to `step`; show `loss` when given (a logged step)."""
        self._bar.update(step - self._bar.n)
        if loss is not None:
            now = time.perf_counter()
            done, then = self._last
            rate = (step - done) / max(now - then, 1e-9)
            self._bar.set_postfix(loss=f"{loss:.4g}", steps_per_s=f"{rate:.3g}", refresh=False)
            self._last = (step, now)

    def close(self) -> None:
        self._bar.close()
