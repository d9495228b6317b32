"""Where a grid's cells run. Without an executor, `Grid.run` trains them one after
another in this process; `RayExecutor` sends each cell to a Ray task (the optional
`ray` extra), on this machine or on an existing cluster.

A cell keeps the run directory it has locally: a task that dies (a worker killed,
a node lost) is retried by Ray and resumes that directory from its checkpoint, as
a local re-run would. A fine-tune's task starts once its T0 cell's task is done.
Every worker must see the grid's root (one machine, or a shared file system) and
have infuser installed.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from infuser.experiment.cells import Cell
from infuser.experiment.grid import GridSpec

EXECUTORS = ("local", "ray")


@dataclasses.dataclass(frozen=True)
class RayExecutor:
    """`address`: None starts a Ray instance on this machine for the grid (and
    stops it after); "auto" or "ray://host:10001" joins a running cluster.
    `cpus_per_cell`: the CPUs Ray reserves for each cell's task, so that on a
    machine of C CPUs at most C / cpus_per_cell cells train at once (each one's
    XLA uses every core it is given). `retries`: how many times a task whose worker
    died is started again."""

    address: str | None = None
    cpus_per_cell: float = 1.0
    retries: int = 3

    def run(self, spec: GridSpec, cells: list[Cell]) -> list[dict[str, Any]]:
        try:
            import ray
        except ImportError:
            raise RuntimeError(
                "The ray executor needs Ray: pip install 'infuser[ray]'."
            ) from None
        started = not ray.is_initialized()
        if started:
            ray.init(address=self.address)
        try:
            task = ray.remote(
                num_cpus=self.cpus_per_cell,
                max_retries=self.retries,
                retry_exceptions=False,
            )(_run_cell)
            refs: list[Any] = []
            for cell in cells:
                if any(i >= len(refs) for i in cell.after):
                    raise ValueError(
                        f"{cell.label} runs after cells {cell.after}, which do not "
                        "come before it."
                    )
                # Passing the earlier cells' results makes Ray wait for them.
                refs.append(task.remote(spec, cell, *(refs[i] for i in cell.after)))
            return list(ray.get(refs))
        finally:
            if started:
                ray.shutdown()


def _run_cell(spec: GridSpec, cell: Cell, *after: dict[str, Any]) -> dict[str, Any]:
    del after  # only their completion matters: their checkpoints are on disk
    return spec.grid().run_cell(cell)


def make_executor(
    name: str, address: str | None = None, cpus_per_cell: float = 1.0
) -> RayExecutor | None:
    """The executor of the name `infuser experiment --executor` takes (None: run
    here, in order)."""
    if name not in EXECUTORS:
        raise ValueError(f"Unknown executor {name!r}; expected one of {EXECUTORS}.")
    if name == "local":
        return None
    return RayExecutor(address=address, cpus_per_cell=cpus_per_cell)
