"""Running a trained policy next to a control loop: the online controller."""
