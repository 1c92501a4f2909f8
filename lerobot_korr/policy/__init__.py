"""The `korr` policy: a Koopman-guided residual around a frozen LeRobot diffusion policy."""
