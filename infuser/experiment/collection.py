"""How a grid gets its data: the expert episodes its preset asks for, then each
DAgger round, rolled out by the finished T0 of the preset that holds the rounds
before it; and the record of the resolved preset the grid's runs were made with."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from infuser.experiment.configs import get_preset
from infuser.experiment.presets import Dagger, EnvProtocol, ExperimentPreset
from infuser.lab.dagger import collect_dagger
from infuser.learn import runs
from infuser.learn.atomic import write_json_atomic
from infuser.sim.data import collect_to_store
from infuser.sim.data.dataset import metadata


class GridData:
    """The part of `grid.Grid` that collects its data (resumable; a second grid
    process waits for the first)."""

    env: str
    exp: ExperimentPreset
    proto: EnvProtocol
    seeds: int
    root: Path
    dir: Path
    data: Path
    log: Callable[[str], None]
    _env_cfg: Any
    _workers: int
    _meta: dict[str, Any] | None

    def collect(self) -> dict[str, Any]:
        """Collect whatever part of the grid's expert data is missing (resumable);
        the dataset's metadata."""
        if self._meta is None:
            self._record_preset()
            # Another grid process collecting the same data: wait for it, then
            # find the store complete.
            with runs.hold(self.data):
                self._meta = self._collect()
        return self._meta

    def _record_preset(self) -> None:
        """Write the resolved preset beside the grid's runs, or check that it is
        the one they were made with: a preset changed under an old name would
        mix two recipes in one grid."""
        path = self.dir / runs.PRESET
        mine = json.loads(json.dumps(dataclasses.asdict(self.exp)))
        if path.exists():
            # A field added since the grid began, at its default, is no change.
            theirs = {**field_defaults(), **json.loads(path.read_text())}
            differ = sorted(
                k for k in mine.keys() | theirs.keys() if mine.get(k) != theirs.get(k)
            )
            if differ:
                raise ValueError(
                    f"{self.dir} was made with another preset named {self.exp.name!r}: "
                    + "; ".join(
                        f"{k} was {theirs.get(k)!r}, now {mine.get(k)!r}"
                        for k in differ
                    )
                    + ". Name the changed preset anew (a file under configs/ or --set)."
                )
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, mine)

    def _collect(self) -> dict[str, Any]:
        rounds = self.exp.dagger.get(self.env, ())
        # Checked before any collection, which a missing source would waste.
        sources = [
            self._dagger_source(spec, rounds[:k]) for k, spec in enumerate(rounds)
        ]
        stats = collect_to_store(
            self.env,
            self._env_cfg,
            self.exp.episodes,
            self.data,
            seed=0,
            workers=self._workers,
            progress=False,
            dart=self.exp.dart.get(self.env, 0.0),
            expert=self.exp.expert.get(self.env),
        )
        if stats["new_episodes"]:
            self.log(
                f"{self.env}: collected {stats['new_episodes']} expert episodes "
                f"({stats['steps_per_s']:.0f} control steps/s)"
            )
        for spec, source in zip(rounds, sources, strict=True):
            self._collect_dagger(spec, source)
        return metadata(self.data)

    def _dagger_source(self, spec: Dagger, before: tuple[Dagger, ...]) -> Path:
        """The checkpoint that rolls out a round of this grid's DAgger episodes,
        checked to be a finished T0 on the data the grid holds before that round:
        the same expert episodes and DAgger rounds `before`."""
        base = self.at_preset(get_preset(spec.source))
        same = (
            base._env_cfg == self._env_cfg
            and base.exp.episodes == self.exp.episodes
            and base.exp.dart.get(self.env) == self.exp.dart.get(self.env)
            and base.exp.expert.get(self.env) == self.exp.expert.get(self.env)
            and tuple(base.exp.dagger.get(self.env, ())) == before
        )
        if not same:
            raise ValueError(
                f"Preset {self.exp.name}: DAgger from {spec.source} needs that "
                "preset's data (environment config, expert episodes, DART noise, "
                "expert and the DAgger rounds before this one), and they differ."
            )
        run = base.t0_dir(spec.model)
        if not (run / runs.RESULT).exists() or not (run / runs.CHECKPOINT).exists():
            raise RuntimeError(
                f"Preset {self.exp.name} adds DAgger episodes rolled out by "
                f"{spec.model}'s finished T0 at {spec.source} ({run}), which is not "
                "there: run that grid's T0 first, or `infuser experiment restore` "
                "its kept checkpoint."
            )
        return run / runs.CHECKPOINT

    def _collect_dagger(self, spec: Dagger, checkpoint: Path) -> None:
        stats = collect_dagger(
            self.data,
            checkpoint,
            spec.episodes,
            source=f"{spec.source}/{spec.model}/T{self.proto.Ts[0]}",
            beta=spec.beta,
        )
        if stats["new_episodes"]:
            self.log(
                f"{self.env}: collected {stats['new_episodes']} DAgger episodes "
                f"({stats['steps_per_s']:.0f} control steps/s, "
                f"{stats['failed']} failed)"
            )

    def at_preset(self, exp: ExperimentPreset) -> GridData:
        """The same environment's grid at another preset, under the same root."""
        raise NotImplementedError

    def t0_dir(self, model: str) -> Path:
        return runs.throttled(self.dir, model, self.proto.Ts[0])


def field_defaults() -> dict[str, Any]:
    """Each ExperimentPreset field that has a default, at it, as JSON."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(ExperimentPreset):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return json.loads(json.dumps(out))
