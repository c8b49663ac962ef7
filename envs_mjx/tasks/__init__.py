"""Task suites over the MJX scenes: `base` (the scene-level task env), `playtable` (CALVIN-like),
`rlbench` (RLBench-like).

Importing a suite registers its tasks as `<prefix>/<task>` (`envs_mjx/__init__.py` imports them).
"""

from envs_mjx.tasks import (
    playtable,  # noqa: F401  (registers calvin/<task>)
    rlbench,  # noqa: F401  (registers rlbench/<task>)
)
