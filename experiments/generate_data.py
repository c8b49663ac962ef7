"""Generate a synthetic 3D-language-action dataset from the MJX scripted experts.

    python -m experiments.generate_data --config generate_debug              # a few minutes on CPU
    python -m experiments.generate_data --config generate_calvin --out DIR --episodes 4096 --seed 0
    python -m experiments.generate_data --config generate_calvin --out DIR --resume   # continue
    python -m experiments.generate_data --config generate_rlbench --out DIR2 --tokenizer-from DIR

Writes ArrayRecord shards, `manifest.json` (finished shards), `dataset_info.json` and a
SentencePiece tokenizer into `--out`: trained on the training text, or with `--tokenizer-from
DIR` the tokenizer of the dataset in DIR (so that the two can be trained on together; it must
cover this dataset's text). Reruns with the same config and seed give the same bytes; an
interrupted run continues with `--resume`.
"""

from vla3d_jax import configs
from vla3d_jax.data.generate import GenerateConfig, generate
from vla3d_jax.runtime import enable_compilation_cache


def main(argv: list[str] | None = None) -> dict:
    cfg = configs.cli(GenerateConfig, argv, default="generate_debug")
    enable_compilation_cache()
    info = generate(cfg)
    ep = info["episodes"]
    print(
        f"{cfg.out}: {ep.get('kept', 0)} episodes kept ({ep.get('failed', 0)} failed, "
        f"{ep.get('diverged', 0)} diverged) -> {info['num_records']} records; "
        f"{len(info['tasks'])} tasks, families {info['families']}"
    )
    clipped = info.get("clipped", {})
    if any(clipped.values()):
        print(
            f"warning: the bounds cut {clipped.get('action_steps', 0)} action steps (targets "
            f"outside --templates.action-bounds) and {clipped.get('boxes_at_bounds', 0)} object "
            "boxes (objects reaching past the workspace, --annotate.bounds); see 'clipped' in "
            "dataset_info.json"
        )
    return info


if __name__ == "__main__":
    main()
