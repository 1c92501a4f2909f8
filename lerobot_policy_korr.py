"""Entry point that LeRobot's plugin loader imports (the distribution is named `lerobot_policy_korr`).

Importing it registers the `korr` policy type and the `furniture` env type with LeRobot's
draccus registries, and the gymnasium ids under `lerobot_korr/`.
"""

import lerobot_korr  # noqa: F401
