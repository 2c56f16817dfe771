"""The simulator: robot, crowd, static obstacles, checkpoints and reward, as a Gymnasium environment."""
