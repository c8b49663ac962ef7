"""Language annotation: every task family of the paper as (prompt, answer) samples built with the
interaction tokens, from an episode and its 3D annotation.

Families (paper Table 7 plus embodied and what-if QA): verification, task_caption, localization,
dense_caption, image_goal, pcd_goal, key_actions, dense_actions, embodied_qa, what_if_qa, and
goal_key_actions (key actions given the current and the goal scene, which the world-model loop
feeds with its imagined goal). Every
template has at least five phrasings in a seeded paraphrase bank (standing in for the paper's
LLM rewriting); the phrasing used is recorded in `Sample.paraphrase`. A user-supplied rewriter
(`rewriter(text, context) -> text`) may rewrite prompts further; it must keep the interaction
tokens exactly as they were, which is checked.

Scenes are written `<scene></scene>`; the model splices the scene's embeddings right after each
`<scene>`. `Sample.scene_frames` says which frame of the episode each scene shows, in order.
"""

import dataclasses
import re
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from vla3d_jax import tokens as tk
from vla3d_jax.data.annotate import Annotation
from vla3d_jax.data.schema import Episode

SCENE = f"{tk.SCENE_START}{tk.SCENE_END}"
FAMILIES = (
    "verification",
    "task_caption",
    "localization",
    "dense_caption",
    "image_goal",
    "pcd_goal",
    "key_actions",
    "dense_actions",
    "embodied_qa",
    "what_if_qa",
    "goal_key_actions",
)
GOAL_FAMILIES = ("image_goal", "pcd_goal")

# {i}: instruction, {o}: object span, {l}: location tokens, {a}: action tokens. Index 0 is the
# paper's own template where it has one.
BANK: dict[str, tuple[str, ...]] = {
    "verification": (
        "The initial scene is {s0} and the current scene is {s1}. Instruction: {i}. Finished?",
        "Here is the start {s0} and here is now {s1}. Has the robot finished the task: {i}?",
        "Start: {s0} Now: {s1} Is the instruction '{i}' complete?",
        "Compare the first scene {s0} with the current one {s1}. Is '{i}' done?",
        "The robot was told to {i}. Scene before: {s0}. Scene now: {s1}. Finished?",
    ),
    "task_caption": (
        "The initial scene is {s0} and the final scene is {s1}. Describe the task.",
        "Before: {s0} After: {s1} What did the robot do?",
        "The scene changed from {s0} to {s1}. Which task was carried out?",
        "Look at the start {s0} and the end {s1}. Describe what happened.",
        "Initial {s0}, final {s1}. What instruction was the robot following?",
    ),
    "localization": (
        "The scene is {s0}. Locate: {o}.",
        "In the scene {s0}, where is {o}?",
        "Scene: {s0}. Give the 3D box of {o}.",
        "Find {o} in the scene {s0}.",
        "{s0} Where can {o} be found? Answer with its box.",
    ),
    "dense_caption": (
        "The scene is {s0}. What is located at {l}?",
        "In the scene {s0}, what object occupies {l}?",
        "Scene: {s0}. Name the object inside the box {l}.",
        "{s0} What can be seen at {l}?",
        "Describe the object at {l} in the scene {s0}.",
    ),
    "image_goal": (
        "The initial scene is {s0}. Instruction: {i}. Generate the goal image.",
        "Scene: {s0}. Imagine the image after the robot does this: {i}.",
        "Given {s0}, what will the camera see once the robot has done '{i}'?",
        "Start from {s0}. Task: {i}. Show the goal image.",
        "{s0} Picture the scene after: {i}.",
    ),
    "pcd_goal": (
        "The initial scene is {s0}. Instruction: {i}. Generate the goal point cloud.",
        "Scene: {s0}. Imagine the point cloud after the robot does this: {i}.",
        "Given {s0}, what will the 3D scene look like once the robot has done '{i}'?",
        "Start from {s0}. Task: {i}. Show the goal point cloud.",
        "{s0} Picture the 3D scene after: {i}.",
    ),
    "key_actions": (
        "{s0}. {i}. Predict key actions.",
        "Scene {s0}. Instruction: {i}. Predict key actions.",
        "{s0} The robot must {i}. Predict key actions.",
        "Given the scene {s0}, {i}. Predict key actions.",
        "Current scene: {s0}. Task: {i}. Predict key actions.",
    ),
    "dense_actions": (
        "{s0}. {i}. Predict dense actions.",
        "Scene {s0}. Instruction: {i}. Predict dense actions.",
        "{s0} The robot must {i}. Predict dense actions.",
        "Given the scene {s0}, {i}. Predict dense actions.",
        "Current scene: {s0}. Task: {i}. Predict dense actions.",
    ),
    "embodied_qa": (
        "The scene is {s0}. {q}",
        "Scene: {s0}. Question: {q}",
        "{s0} {q}",
        "Look at the scene {s0}. {q}",
        "Given the scene {s0}, answer: {q}",
    ),
    "what_if_qa": (
        "The scene is {s0}. What will happen if the robot executes {a}?",
        "Scene: {s0}. If the robot performs {a}, what happens?",
        "{s0} The robot runs the actions {a}. What is the result?",
        "Given {s0}, what task do the actions {a} accomplish?",
        "In the scene {s0}, what would executing {a} do?",
    ),
    # Key actions towards a goal scene (the final frame in the data; the imagined goal of the
    # world-model loop at inference).
    "goal_key_actions": (
        "The current scene is {s0} and the goal scene is {s1}. {i}. Predict key actions.",
        "Scene now: {s0}. Goal: {s1}. Instruction: {i}. Predict key actions.",
        "{s0} The robot must {i} and reach {s1}. Predict key actions.",
        "Given the scene {s0} and the goal {s1}, {i}. Predict key actions.",
        "Current scene: {s0}. Goal scene: {s1}. Task: {i}. Predict key actions.",
    ),
}


@dataclasses.dataclass(frozen=True)
class Sample:
    """One prompt/answer pair. Array targets (boxes, actions) are kept for metrics."""

    family: str
    prompt: str
    answer: str
    scene_frames: tuple[int, ...]  # episode frame shown by each <scene>, in order
    paraphrase: int  # index into BANK[family] (-1: the family has no bank entry)
    target_box: np.ndarray | None = None  # [6] localization target
    target_actions: np.ndarray | None = None  # [M, 7] action targets
    goal_frame: int | None = None  # frame of the goal for image / point-cloud generation
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class TemplateConfig:
    """How many samples of each kind an episode gives."""

    families: tuple[str, ...] = FAMILIES  # which families to build
    localization_objects: int = 3  # objects localised (and captioned) per episode
    action_frames: int = 2  # frames an action-prediction sample starts from, per family
    dense_horizon: int = 4  # dense actions predicted per sample
    action_bounds: tk.ActionBounds = tk.ActionBounds()
    box_bounds: tk.BoxBounds = tk.BoxBounds()

    def __post_init__(self):
        unknown = set(self.families) - set(FAMILIES)
        if unknown:
            raise ValueError(
                f"TemplateConfig.families: unknown {sorted(unknown)}; known {FAMILIES}"
            )


Rewriter = Callable[[str, Mapping[str, Any]], str]
_SPECIAL = re.compile(r"<[^<>\s]+>")


def _specials(text: str) -> list[str]:
    return [t for t in _SPECIAL.findall(text) if t in _SPECIAL_SET]


_SPECIAL_SET = frozenset(tk.special_tokens())


class Annotator:
    """Builds the samples of an episode; deterministic for (seed, episode index)."""

    def __init__(self, cfg: TemplateConfig = TemplateConfig(), rewriter: Rewriter | None = None):
        self.cfg, self.rewriter = cfg, rewriter

    def _phrase(self, rng, family: str, **fields) -> tuple[str, int]:
        k = int(rng.integers(len(BANK[family])))
        text = BANK[family][k].format(**fields)
        if self.rewriter is not None:
            new = self.rewriter(text, {"family": family, **fields})
            if _specials(new) != _specials(text):
                raise ValueError(
                    f"the rewriter changed the interaction tokens of a {family} prompt: "
                    f"{_specials(text)} -> {_specials(new)}"
                )
            text = new
        return text, k

    def samples(self, ep: Episode, ann: Annotation, seed: int) -> list[Sample]:
        """Every configured family's samples for `ep` (see the module docstring)."""
        index = int(ep.metadata.get("index", 0))
        rng = np.random.default_rng([seed, index, 0x7E3])
        out: list[Sample] = []
        for family in self.cfg.families:
            out.extend(getattr(self, f"_{family}")(ep, ann, rng))
        return out

    # ------------------------------------------------------------------------- helpers

    def _box_text(self, box: np.ndarray) -> str:
        return tk.encode_box(box, self.cfg.box_bounds).text

    def _grounded(self, ep: Episode, ann: Annotation, frame: int) -> str:
        """The instruction with the objects it names wrapped in <obj> ... </obj> + their box."""
        text, shift = ep.instruction, 0
        for k, obj in sorted(enumerate(ep.objects), key=lambda x: x[1].span or (1 << 30, 0)):
            if obj.span is None or not ann.box_present[frame, k]:
                continue
            a, b = obj.span[0] + shift, obj.span[1] + shift
            wrapped = tk.encode_object(text[a:b], ann.boxes[frame, k], self.cfg.box_bounds).text
            text = text[:a] + wrapped + text[b:]
            shift += len(wrapped) - (b - a)
        return text

    def _visible(self, ann: Annotation, frame: int) -> list[int]:
        return [k for k in range(len(ann.object_ids)) if ann.box_present[frame, k]]

    def _action_starts(self, ep: Episode, rng) -> list[int]:
        """Frames (not the last) that action samples start from: the first, then random ones."""
        frames = ep.num_frames - 1
        if frames < 1:
            return []
        picks = [0] + list(rng.choice(np.arange(1, frames), min(frames - 1, 8), replace=False))
        return sorted(set(int(f) for f in picks[: self.cfg.action_frames]))

    # ------------------------------------------------------------------------ families

    def _verification(self, ep, ann, rng):
        last = ep.num_frames - 1
        out = []
        for frame, answer in ((last, "yes"), (int(rng.integers(0, max(last, 1))), "no")):
            if answer == "no" and last == 0:
                continue
            prompt, k = self._phrase(rng, "verification", s0=SCENE, s1=SCENE, i=ep.instruction)
            out.append(Sample("verification", prompt, answer, (0, frame), k))
        return out

    def _task_caption(self, ep, ann, rng):
        prompt, k = self._phrase(rng, "task_caption", s0=SCENE, s1=SCENE)
        last = ep.num_frames - 1
        return [Sample("task_caption", prompt, ep.instruction, (0, last), k)]

    def _pick_objects(self, ann, rng, frame):
        visible = self._visible(ann, frame)
        n = min(self.cfg.localization_objects, len(visible))
        return [int(x) for x in rng.choice(visible, n, replace=False)] if n else []

    def _localization(self, ep, ann, rng):
        out = []
        for k in self._pick_objects(ann, rng, 0):
            name = ep.objects[k].name
            obj = f"{tk.OBJ_START} {name} {tk.OBJ_END}"
            prompt, p = self._phrase(rng, "localization", s0=SCENE, o=obj)
            box = ann.boxes[0, k]
            out.append(Sample("localization", prompt, self._box_text(box), (0,), p, target_box=box))
        return out

    def _dense_caption(self, ep, ann, rng):
        out = []
        for k in self._pick_objects(ann, rng, 0):
            box = ann.boxes[0, k]
            prompt, p = self._phrase(rng, "dense_caption", s0=SCENE, l=self._box_text(box))
            out.append(Sample("dense_caption", prompt, ep.objects[k].name, (0,), p, target_box=box))
        return out

    def _goal(self, family, start, end, ep, ann, rng):
        prompt, k = self._phrase(rng, family, s0=SCENE, i=ep.instruction)
        answer = f"{start} {self._grounded(ep, ann, 0)} {end}"
        goal = ann.goal_frame
        return [Sample(family, prompt, answer, (0,), k, goal_frame=goal)]

    def _image_goal(self, ep, ann, rng):
        return self._goal("image_goal", tk.IMAGE_START, tk.IMAGE_END, ep, ann, rng)

    def _pcd_goal(self, ep, ann, rng):
        return self._goal("pcd_goal", tk.PCD_START, tk.PCD_END, ep, ann, rng)

    def _key_actions(self, ep, ann, rng):
        out = []
        for frame in self._action_starts(ep, rng):
            step = int(ep.frame_steps[frame])
            ahead = ann.key_actions[ann.keyframes > step]
            if len(ahead) == 0:
                continue
            prompt, k = self._phrase(rng, "key_actions", s0=SCENE, i=ep.instruction)
            answer = tk.encode_actions(ahead, self.cfg.action_bounds).text
            out.append(Sample("key_actions", prompt, answer, (frame,), k, target_actions=ahead))
        return out

    def _goal_key_actions(self, ep, ann, rng):
        out = []
        goal = ann.goal_frame
        for frame in self._action_starts(ep, rng):
            step = int(ep.frame_steps[frame])
            ahead = ann.key_actions[ann.keyframes > step]
            if len(ahead) == 0 or frame == goal:
                continue
            prompt, k = self._phrase(rng, "goal_key_actions", s0=SCENE, s1=SCENE, i=ep.instruction)
            answer = tk.encode_actions(ahead, self.cfg.action_bounds).text
            scenes = (frame, goal)
            out.append(Sample("goal_key_actions", prompt, answer, scenes, k, target_actions=ahead))
        return out

    def _dense_actions(self, ep, ann, rng):
        out = []
        for frame in self._action_starts(ep, rng):
            step = int(ep.frame_steps[frame])
            ahead = ep.actions[step : step + self.cfg.dense_horizon]
            prompt, k = self._phrase(rng, "dense_actions", s0=SCENE, i=ep.instruction)
            answer = tk.encode_actions(ahead, self.cfg.action_bounds).text
            out.append(Sample("dense_actions", prompt, answer, (frame,), k, target_actions=ahead))
        return out

    def _embodied_qa(self, ep, ann, rng):
        """Questions the ground truth answers: what the task involves, the gripper's state, and
        which visible object is nearest the gripper."""
        frame = int(rng.integers(0, ep.num_frames))
        step = int(ep.frame_steps[frame])
        named = [o.name for o in ep.objects if o.span is not None]
        questions = []
        if named:
            questions.append(("Which objects does the task '{}' involve?", " and ".join(named)))
        gripper = "open" if ep.proprio.shape[1] and ep.actions[step, 6] > 0.5 else "closed"
        questions.append(("Is the gripper open or closed?", gripper))
        visible = self._visible(ann, frame)
        if visible and ep.proprio.shape[1] >= 3:
            centres = (ann.boxes[frame, visible, :3] + ann.boxes[frame, visible, 3:]) / 2
            dist = np.linalg.norm(centres - ep.proprio[step, :3], axis=-1)
            questions.append(
                ("Which object is closest to the gripper?", ep.objects[visible[dist.argmin()]].name)
            )
        out = []
        for question, answer in questions:
            question = question.format(ep.instruction)
            prompt, k = self._phrase(rng, "embodied_qa", s0=SCENE, q=question)
            out.append(Sample("embodied_qa", prompt, answer, (frame,), k))
        return out

    def _what_if_qa(self, ep, ann, rng):
        actions = tk.encode_actions(ann.key_actions, self.cfg.action_bounds).text
        prompt, k = self._phrase(rng, "what_if_qa", s0=SCENE, a=actions)
        answer = f"the robot will {ep.instruction}"
        return [
            Sample("what_if_qa", prompt, answer, (0,), k, target_actions=ann.key_actions.copy())
        ]


# ------------------------------------------------------------------ goal boxes (alignment)

GOAL_BOXES = ("stored", "prompt", "none")
_LOC_RUN = re.compile(r"(?:<loc\d+>)+")


def strip_boxes(text: str) -> str:
    """`text` without its `<loc>` tokens (the `<obj> ... </obj>` markers stay)."""
    return re.sub(r" {2,}", " ", _LOC_RUN.sub("", text)).strip()


def goal_instruction(answer: str) -> str:
    """The grounded instruction between a goal answer's enclosing tokens."""
    for start, end in ((tk.IMAGE_START, tk.IMAGE_END), (tk.PCD_START, tk.PCD_END)):
        if answer.startswith(start):
            if end not in answer:
                raise ValueError(f"goal answer {answer!r} opens {start} but has no {end}")
            return answer[len(start) : answer.index(end)].strip()
    raise ValueError(f"not a goal answer (no {tk.IMAGE_START} / {tk.PCD_START}): {answer!r}")


def goal_box_variant(prompt: str, answer: str, instruction: str, mode: str) -> tuple[str, str]:
    """A goal sample's (prompt, answer) with its object boxes placed as `mode` says.

    "stored": as generated (the boxes appear in the answer's goal span only); "prompt": also in
    the prompt, whose plain instruction is replaced by the grounded one from the answer (so a
    predicted box can be handed to the goal prompt at inference); "none": no boxes anywhere (the
    paper's "w/o Pred BBox" ablation). Raises if the prompt does not hold the instruction once.
    """
    if mode not in GOAL_BOXES:
        raise ValueError(f"goal boxes mode must be one of {GOAL_BOXES}, got {mode!r}")
    if mode == "stored":
        return prompt, answer
    if mode == "none":
        return prompt, strip_boxes(answer)
    if prompt.count(instruction) != 1:
        raise ValueError(
            f"goal prompt {prompt!r} holds the instruction {instruction!r} "
            f"{prompt.count(instruction)} times; 'prompt' boxes need it exactly once"
        )
    return prompt.replace(instruction, goal_instruction(answer)), answer
