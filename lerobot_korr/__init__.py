"""lerobot-korr: KORR residual refinement for LeRobot policies and a MuJoCo furniture-assembly world."""

from lerobot_korr import envs as envs  # registers gymnasium ids and LeRobot's `furniture` env type
from lerobot_korr import policy as policy  # registers LeRobot's `korr` policy type

__version__ = "0.1.0"
