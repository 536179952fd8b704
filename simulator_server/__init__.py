"""ActiveNav simulator: a deterministic first-person world, four tasks and their teachers.

Importing it registers the Gymnasium environments `ActiveNav/ReachFlag-v0`, `ActiveNav/FollowLine-v0`,
`ActiveNav/ReachCorrectObject-v0` and `ActiveNav/EatDisks-v0`.
"""

from __future__ import annotations

import gymnasium as gym

ENV_IDS = {
    "ActiveNav/ReachFlag-v0": "reach_flag",
    "ActiveNav/FollowLine-v0": "follow_line",
    "ActiveNav/ReachCorrectObject-v0": "reach_correct_object",
    "ActiveNav/EatDisks-v0": "eat_disks",
}

for _env_id, _task in ENV_IDS.items():
    if _env_id not in gym.registry:
        gym.register(id=_env_id, entry_point="simulator_server.env:NavigationEnv", kwargs={"task": _task})
