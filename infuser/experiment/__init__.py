"""The paper's protocols as resumable grids: presets, the grid itself, the
executors that run its cells, and carrying a grid between machines."""
