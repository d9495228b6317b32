"""The simulated tasks: environments, their privileged experts, datasets of
expert demonstrations, and closed-loop evaluation of a checkpoint."""
