"""Reports of closed-loop evaluations: the protocol card, results tables in the paper's layout,
the markdown + JSON report and PNG image strips of rollouts.

    card = ProtocolCard(suite="calvin", policy="expert", episodes=1000, ...)
    write_report(out_dir, card, calvin_table([("expert", summary)]), summary)
    save_strip(out_dir / "chain_0.png", frames[:, 0], labels, every=30)

Every number we report carries its card: our environments differ from the original benchmarks,
so the card states the split, episodes, seeds, budgets, control rate and every deviation.
"""

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vla3d_jax.runtime import write_json

# The paper's rows (its own benchmarks, not ours: context, not a comparison).
PAPER_CALVIN = {"MCIL": (28.2, 2.5, 0.3, 0.0, 0.0), "3D-VLA": (44.7, 16.3, 8.1, 1.6, 0.0)}
PAPER_RLBENCH = {
    "LanCon-Learn": (28.8, 45.6, 23.2, None),
    "LanCon-Learn w/ His.": (32.2, 50.8, 44.2, None),
    "3D-VLA": (68.0, 52.0, 40.0, 24.0),
}
RLBENCH_HEADERS = {"knife": "Put Knife", "umbrella": "Take Umbrella", "cup": "Pick up Cup",
                   "cup_unseen": "Pick up Cup (unseen)"}  # fmt: skip

CALVIN_DEVIATIONS = (
    "Scene: our MJX playtable (a Panda-kinematics arm, primitive geometry), not CALVIN's PyBullet "
    "scenes A-D; no train/test scene split.",
    "Tasks: 33 of CALVIN's 34 (push_into_drawer is not ported: our drawer bottom stands proud "
    "of the table).",
    "Initial states: the reset of a fixture task drawn per chain (fixtures uniform, blocks on the "
    "table or in the sliding cabinet, nothing grasped or stacked), not CALVIN's fixed list of "
    "initial symbolic states.",
    "Chains: a randomised depth-first search uniform over feasible tasks at each position "
    "(envs_mjx.tasks.base.sample_chain), not CALVIN's sequence sampler.",
    "Success: CALVIN's thresholds ported to MJX state and contacts (envs_mjx.tasks.playtable).",
    "Actions: absolute end-effector targets tracked by damped-least-squares IK at 30 Hz.",
    "Images: our pure-JAX ray-cast camera (flat colours, Lambert shading), not PyBullet's.",
)
RLBENCH_DEVIATIONS = (
    "Scene: our MJX rlbench scene with primitive objects (square-tube cups, a capsule umbrella), "
    "not CoppeliaSim; success volumes are AABB tests in the fixture frame.",
    "Keyframes are reached by IK on an interpolated command (capped speed), not by a motion "
    "planner; the budget is control steps (plus an optional policy-call budget), not keyframes.",
    "Seen cup column: variation 0 (the paper trains on variation 0). Unseen column: a target "
    "colour drawn uniformly from 10 held-out colours (variations 10-19), where the paper uses "
    "RLBench's variation 1.",
    "Test episodes come from a key stream distinct from every data-generation seed's.",
)


@dataclasses.dataclass(frozen=True)
class ProtocolCard:
    """What a reported number was measured under."""

    suite: str  # "calvin" or "rlbench"
    policy: str  # the policy's name (expert, random, bc, checkpoint ...)
    episodes: int  # chains (calvin) or episodes in all (rlbench)
    episodes_per_column: int | None  # rlbench: test episodes per task column
    subtasks: int  # subtasks per chain (1 for rlbench)
    seed: int  # the evaluation seed
    key_stream: int  # the fold_in stream tag of evaluation keys (rollout.episode_keys)
    step_budget: int  # control steps per episode / per subtask
    call_budget: int  # policy calls per episode / subtask (0 = none)
    control_hz: float  # control rate
    policy_mode: str  # dense or keyframe
    policy_horizon: int  # actions (or keyframes) per policy call
    views: tuple[str, ...]  # rendered camera views
    image_size: tuple[int, int]  # (H, W)
    deviations: tuple[str, ...]  # from the original benchmark
    environment: dict[str, Any] = dataclasses.field(default_factory=dict)  # env config summary
    runtime: dict[str, Any] = dataclasses.field(default_factory=dict)  # device, jax, wall time

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self), default=str))

    def to_markdown(self) -> str:
        rows = [
            ("suite", self.suite),
            ("policy", f"{self.policy} ({self.policy_mode}, {self.policy_horizon} per call)"),
            ("episodes", self._episodes()),
            ("seed", f"{self.seed} (key stream 0x{self.key_stream:X})"),
            ("step budget", f"{self.step_budget} control steps per {self._unit()}"),
            ("policy-call budget", str(self.call_budget or "none")),
            ("control rate", f"{self.control_hz:g} Hz"),
            ("views", self._views()),
        ]
        rows += [(k, str(v)) for k, v in self.runtime.items()]
        lines = ["| field | value |", "|---|---|", *(f"| {k} | {v} |" for k, v in rows)]
        lines += ["", "Deviations from the original benchmark:", ""]
        lines += [f"- {d}" for d in self.deviations]
        return "\n".join(lines)

    def _views(self) -> str:
        if not self.views:
            return "none (the policy reads no images)"
        return f"{', '.join(self.views)} at {self.image_size[0]}x{self.image_size[1]}"

    def _unit(self) -> str:
        return "subtask" if self.suite == "calvin" else "episode"

    def _episodes(self) -> str:
        if self.suite == "calvin":
            return f"{self.episodes} chains of {self.subtasks} subtasks"
        return f"{self.episodes_per_column} per task column ({self.episodes} in all)"


def _pct(x: float | None) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.1f}"


def calvin_table(rows: Sequence[tuple[str, dict]], paper: bool = True) -> str:
    """The paper's CALVIN table: tasks completed in a row (%), k = 1..S, plus the average length.
    rows: (method, `calvin.summarise` output); `paper` appends the paper's rows (marked)."""
    if not rows:
        raise ValueError("calvin_table: no rows")
    length = len(rows[0][1]["in_a_row"])
    head = " | ".join(str(k) for k in range(1, length + 1))
    lines = [f"| method | {head} | avg. len |", "|---|" + "---|" * (length + 1)]
    for name, s in rows:
        cells = " | ".join(_pct(100 * r) for r in s["in_a_row"])
        lines.append(f"| {name} | {cells} | {s['avg_len']:.2f} |")
    if paper and length == 5:
        for name, rates in PAPER_CALVIN.items():
            cells = " | ".join(_pct(r) for r in rates)
            lines.append(f"| {name} (paper, original CALVIN) | {cells} | {sum(rates) / 100:.2f} |")
    return "\n".join(lines)


def rlbench_table(rows: Sequence[tuple[str, dict]], paper: bool = True) -> str:
    """The paper's RLBench table: success % per task column. rows: (method, `rlbench.summarise`
    output); `paper` appends the paper's rows (marked)."""
    if not rows:
        raise ValueError("rlbench_table: no rows")
    columns = list(rows[0][1]["columns"])
    head = " | ".join(RLBENCH_HEADERS[c] for c in columns)
    lines = [f"| method | {head} |", "|---|" + "---|" * len(columns)]
    for name, s in rows:
        cells = " | ".join(_pct(100 * s["columns"][c]["rate"]) for c in columns)
        lines.append(f"| {name} | {cells} |")
    if paper:
        order = list(RLBENCH_HEADERS)
        for name, rates in PAPER_RLBENCH.items():
            cells = " | ".join(_pct(rates[order.index(c)]) for c in columns)
            lines.append(f"| {name} (paper, original RLBench) | {cells} |")
    return "\n".join(lines)


def task_table(tasks: dict[str, dict]) -> str:
    """Per-task success of a CALVIN-like run (attempted tasks only)."""
    lines = ["| task | attempts | success % |", "|---|---|---|"]
    for name, t in sorted(tasks.items(), key=lambda kv: kv[0]):
        if t["attempts"]:
            lines.append(f"| {name} | {t['attempts']} | {_pct(100 * t['rate'])} |")
    return "\n".join(lines)


def write_report(
    out: str | Path, card: ProtocolCard, table: str, summary: dict, extra: str = ""
) -> dict[str, Path]:
    """`report.md` (card, table, `extra`) and `results.json` (card + summary) in `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    title = {"calvin": "CALVIN-like", "rlbench": "RLBench-like"}.get(card.suite, card.suite)
    text = [f"# {title} evaluation: {card.policy}", "", table, "", "## Protocol", "",
            card.to_markdown()]  # fmt: skip
    if extra:
        text += ["", extra]
    md = out / "report.md"
    md.write_text("\n".join(text) + "\n")
    js = write_json(out / "results.json", {"card": card.to_dict(), "summary": _plain(summary)})
    return {"markdown": md, "json": js}


def _plain(x: Any) -> Any:
    """JSON-ready copy: numpy scalars and arrays to Python, NaN to None."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and math.isnan(x):
        return None
    return x


def save_strip(
    path: str | Path,
    frames: np.ndarray,
    labels: Sequence[str],
    every: int,
    max_frames: int = 12,
    min_width: int = 128,
) -> Path:
    """A PNG of one rollout: `frames` [F, H, W, 3] uint8 RGB (frame f at control step f * every),
    at most `max_frames` of them evenly picked, side by side, each scaled up to `min_width`
    pixels, with its step and `labels[f]` under it (an empty label skips the frame: e.g. after
    the episode ended)."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"save_strip: frames must be uint8 [F, H, W, 3], got {frames.dtype} "
                         f"{list(frames.shape)}")  # fmt: skip
    if len(labels) != len(frames):
        raise ValueError(f"save_strip: {len(labels)} labels for {len(frames)} frames")
    keep = [f for f in range(len(frames)) if labels[f]]
    if not keep:
        raise ValueError("save_strip: every label is empty, nothing to draw")
    if len(keep) > max_frames:
        keep = sorted({keep[int(round(i))] for i in np.linspace(0, len(keep) - 1, max_frames)})
    scale = max(1, math.ceil(min_width / frames.shape[2]))
    tiles = []
    for f in keep:
        img = cv2.resize(frames[f], None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        h, w = img.shape[:2]
        band = np.full((30, w, 3), 255, np.uint8)
        chars = max(1, w // 7)
        for row, text in enumerate((f"t={f * every}", labels[f])):
            cv2.putText(band, text[:chars], (2, 12 + 14 * row), cv2.FONT_HERSHEY_PLAIN, 0.8,
                        (0, 0, 0))  # fmt: skip
        tiles.append(np.concatenate([img, band], 0))
        tiles.append(np.full((h + 30, 2, 3), 255, np.uint8))
    strip = np.concatenate(tiles[:-1], 1)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR)):
        raise OSError(f"save_strip: could not write {path}")
    return path
