"""Training: the loop and its feed, schedule and chained-memory loss, the seed
ensemble, checkpoints, run directories, and sharding over devices."""
