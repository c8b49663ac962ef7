"""`bench rollout` smoke run: the random policy without images through the evaluation's compiled
program on two short chains (counts and rates consistent, not timings), and config errors."""

import json
import math

import pytest

from experiments import bench
from vla3d_jax import bench_rollout as br


def test_bench_rollout_rows_are_consistent(tmp_path, capsys, monkeypatch):
    out = tmp_path / "rollout.json"
    monkeypatch.setattr(
        "sys.argv",
        ["bench", "rollout", "--policy", "random", "--no-images", "--batch-sizes", "2",
         "--length", "1", "--steps", "6", "--repeats", "1", "--json", str(out)],
    )  # fmt: skip
    bench.main()
    result = json.loads(out.read_text())
    assert result["benchmark"] == "rollout" and result["config"]["policy"] == "random"
    (row,) = result["rows"]
    assert row["batch"] == 2 and row["render_steps"] == 0
    # The random policy never succeeds: every chain runs its one subtask's whole budget.
    assert row["loop_steps"] == 6 and row["avg_len"] == 0.0
    assert math.isclose(row["env_steps_per_s"], 2 * 6 / row["run_s"])
    assert row["first_call_s"] > 0 and row["chains_per_s"] > 0
    assert "env-steps/s" in capsys.readouterr().out


def test_bench_rollout_config_errors():
    with pytest.raises(ValueError, match="RolloutBench.policy must be one of"):
        br.RolloutBench(policy="checkpoint")
    with pytest.raises(ValueError, match="must be >= 1"):
        br.RolloutBench(batch_sizes=(0,))
    with pytest.raises(ValueError, match="must be >= 1"):
        br.RolloutBench(batch_sizes=())
