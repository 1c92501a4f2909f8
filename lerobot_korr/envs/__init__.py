"""The MuJoCo furniture-assembly world as gymnasium envs, registered for gymnasium and LeRobot."""
