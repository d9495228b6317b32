"""The experiment report: Markdown tables in the layout of the paper's Table
"all-stats" beside the paper's own numbers, Throttled-BC and Dropped-BC plots,
test-loss curves and a few rollout GIFs, all built from the grid's run
directories. The paper's numbers are in `paper`, reading results in `results`,
the Markdown in `tables` and the figures in `plots`."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import time
from pathlib import Path
from typing import Any

from infuser.core.config import MODEL_NAMES, MODELS
from infuser.experiment.configs import find_preset, summary
from infuser.experiment.presets import PROTOCOLS
from infuser.experiment.summary import machine
from infuser.learn import runs
from infuser.learn.atomic import write_json_atomic
from infuser.report.headline import (
    ENVS,
    TITLES,
    best_presets,
    headline,
    opening,
    verdicts,
)
from infuser.report.machine_time import machine_time_table
from infuser.report.paper import PAPER as PAPER
from infuser.report.paper_protocol import paper_protocol
from infuser.report.plots import (
    plot_delayed,
    plot_dropped,
    plot_dropped_paper,
    plot_learning,
    plot_loss,
    plot_throttled,
)
from infuser.report.results import (
    LossRows,
    delayed_results,
    dropped_results,
    grid_records,
    load_json,
    loss_rows,
)
from infuser.report.results import summary_records as summary_records
from infuser.report.results import throttled_results as throttled_results
from infuser.report.tables import (
    delayed_table,
    diagnostics,
    dropped_table,
    paper_protocol_table,
    preset_tables,
    scale_line,
    throttled_tables,
)
from infuser.sim.data.dataset import metadata
from infuser.sim.video import checkpoint_gif


@dataclasses.dataclass(frozen=True)
class _Section:
    """One grid's part of the report, and what the opening reads from it."""

    env: str
    preset: str
    lines: list[str]
    res: Any
    pp: Any
    drop: Any


def build_report(
    root: str | Path, out: str | Path, *, command: str, gifs: int = 2
) -> Path:
    """Write `out/report.md` (each environment's best preset first, beside the
    paper) and `out/report-other.md` (every other grid of those environments),
    their figures from every grid found under `root`, and `summary.json`; copy
    each run's evaluation JSON next to them."""
    root, out = Path(root), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stamp = [
        f"- command: `{command}`",
        f"- built: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
        f"- machine: {machine()}",
        "",
        "Each cell is mean ± σ across seeds of each seed's figure (a final "
        "evaluation, or the mean of the last evaluations of its run: see the "
        "preset); the paper's numbers sit beside ours. – marks a run that has not "
        "finished.",
        "",
    ]
    # What each GIF shows and what it was recorded from: a grid whose checkpoints
    # are gone keeps the GIF an earlier build recorded, and one whose checkpoint
    # has not changed is not rolled out again.
    recorded_path = out / "rollouts.json"
    recorded: dict[str, Any] = load_json(recorded_path) or {}
    grids = sorted(p for p in root.iterdir() if p.is_dir() and "-" in p.name)
    # env -> preset -> (Throttled results, T0 loss rows per model)
    by_env: dict[str, dict[str, tuple[Any, LossRows]]] = {}
    records: list[dict[str, Any]] = []  # summary.json
    sections: list[_Section] = []
    for grid in grids:
        env, preset_name = runs.grid_parts(grid)
        if env not in PROTOCOLS:
            continue
        # A grid with no finished T0 run (only data collected for a diagnostic, or
        # its first run still training) has nothing to report yet: every other
        # cell starts from a T0 checkpoint.
        res = throttled_results(grid, env)
        if not res:
            continue
        T0 = PROTOCOLS[env].Ts[0]
        losses = {m: loss_rows(grid, m, T0) for m in MODELS}
        by_env.setdefault(env, {})[preset_name] = (res, losses)
        section = _grid_section(grid, env, preset_name, res, losses, out)
        records += grid_records(grid, env, preset_name, res, section.drop)
        for model in GIF_MODELS if gifs else ():
            tail = "" if model == "infuser" else f"_{model}"
            gif = out / f"rollouts_{env}_{preset_name}{tail}.gif"
            before = recorded.get(gif.name)
            entry = _rollouts_gif(env, grid, model, gif, gifs, before)
            if entry:
                recorded[gif.name] = entry
            if gif.exists() and gif.name in recorded:
                caption = _caption(recorded[gif.name])
                section.lines.extend(
                    [f"Rollouts: {caption}: ![rollouts]({gif.name})", ""]
                )
        copy_evaluations(grid, out / "runs" / grid.name)
        sections.append(section)
    best = best_presets()
    first = [s for s in sections if best.get(s.env, s.preset) == s.preset]
    other = [s for s in sections if s not in first]
    lines = ["# InFuser and the paper: Throttled-BC, Dropped-BC and Delayed-BC", ""]
    lines += stamp + opening(best, {s.preset for s in first}, out)
    tops = {s.env: s for s in first if best.get(s.env) == s.preset}
    if tops:
        lines += ["## Each environment at its best preset, beside the paper", ""]
        for env in ENVS:
            if env in tops:
                t = tops[env]
                lines += headline(env, t.preset, t.res, t.pp)
        fig = out / "dropped_paper.png"
        plot_dropped_paper(
            {env: tops[env].drop for env in ENVS if env in tops}, TITLES, fig
        )
        lines += [
            "### Dropped-BC, as the paper draws it",
            "",
            f"![Dropped-BC]({fig.name})",
            "",
            "The paper gives this figure as curves without numbers, so it is not "
            "drawn beside ours; an environment whose best preset has no Dropped-BC "
            "run says so in its panel.",
            "",
        ]
    lines += ["## Every grid of the best presets in detail", ""]
    for s in first:
        lines += s.lines
    if other:
        lines += [
            "## Other grids",
            "",
            "The `cpu` scale and the ablations, each with what it was for: "
            "[report-other.md](report-other.md).",
            "",
        ]
        rest = ["# Other grids: the `cpu` scale and the ablations", "", *stamp]
        for s in other:
            rest += s.lines[:1] + [f"What it was for: {_purpose(s.preset)}", ""]
            rest += s.lines[1:]
        rest += preset_tables(by_env)
        (out / "report-other.md").write_text("\n".join(rest) + "\n")
    else:
        lines += preset_tables(by_env)
    write_json_atomic(recorded_path, recorded)
    write_json_atomic(out / "summary.json", records)
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _purpose(preset: str) -> str:
    try:
        return summary(preset) or "(its preset gives no reason)"
    except (OSError, KeyError):
        return "(its preset is no longer defined)"


def _grid_section(
    grid: Path, env: str, preset_name: str, res: Any, losses: LossRows, out: Path
) -> _Section:
    lines = [f"## {env}, preset `{preset_name}`", ""]
    preset = find_preset(preset_name)
    if preset is not None:
        lines += [scale_line(preset.for_env(env), env), ""]
    lines += ["### Throttled-BC", ""]
    lines += throttled_tables(env, res)
    pp = paper_protocol(grid, res)
    if pp:
        lines += [
            "Under the paper's protocol (the mean of the 15-rollout evaluations "
            "along training over one window, `infuser/report/paper_protocol.py`) "
            "beside ours (the final evaluation):",
            "",
        ]
        lines += paper_protocol_table(env, res, pp)
    fig = out / f"throttled_{env}_{preset_name}.png"
    plot_throttled(env, res, fig)
    lines += [f"![Throttled-BC {env}]({fig.name})", ""]
    loss_fig = out / f"loss_{env}_{preset_name}.png"
    if plot_loss(env, grid, loss_fig):
        lines += [f"![test loss {env}]({loss_fig.name})", ""]
    if preset is not None:
        learn_fig = out / f"learning_{env}_{preset_name}.png"
        if plot_learning(env, grid, preset.for_env(env).steps_t0, learn_fig):
            lines += [f"![r_max along training {env}]({learn_fig.name})", ""]
    lines += machine_time_table(grid, PROTOCOLS[env].Ts)
    diag = diagnostics(env, grid, res, losses)
    if diag:
        lines += ["What limits the T0 runs, measured:", ""] + diag
    if env in PAPER:
        lines += verdicts(env, res, pp)
    if env == "cc":
        near = [
            f"{MODEL_NAMES[m]} T={T}: {r['r_max_mean']:.3f}"
            for m, byT in res.items()
            for T, r in byT.items()
        ]
        ok = all(r["r_max_mean"] >= 0.95 for byT in res.values() for r in byT.values())
        lines += [
            f"All models near r_max ≈ 0.99 (≥ 0.95): **{'yes' if ok else 'no'}** "
            f"({', '.join(near)})",
            "",
        ]
    drop = dropped_results(grid)
    lines += ["### Dropped-BC", ""]
    if drop:
        fig = out / f"dropped_{env}_{preset_name}.png"
        plot_dropped(env, drop, fig)
        lines += [f"![Dropped-BC {env}]({fig.name})", ""]
        lines += dropped_table(drop)
    else:
        lines += ["No Dropped-BC runs yet.", ""]
    delayed = delayed_results(grid)
    if delayed:
        lines += ["### Delayed-BC (beyond the paper)", ""]
        fig = out / f"delayed_{env}_{preset_name}.png"
        plot_delayed(env, delayed, fig)
        lines += [f"![Delayed-BC {env}]({fig.name})", ""]
        lines += delayed_table(delayed)
    return _Section(env, preset_name, lines, res, pp, drop)


# InFuser, and ACT beside it where a grid ran it: today's baseline, which a
# reader will want to watch too.
GIF_MODELS = ("infuser", "act")


def _rollouts_gif(
    env: str, grid: Path, model: str, path: Path, rollouts: int, before: Any
) -> dict[str, str] | None:
    """Rollouts of `model` at the largest T it finished, recorded into `path`
    unless `before` (what the GIF there was recorded from) says it is the same
    checkpoint, settings and rollouts; the GIF's caption and source."""
    for T in reversed(PROTOCOLS[env].Ts):
        ckpt = runs.throttled(grid, model, T) / runs.CHECKPOINT
        if (ckpt.parent / runs.RESULT).exists():
            data = runs.data_dir(grid)
            if not ckpt.exists() or not data.exists():
                # Results restored from the committed JSON keep no checkpoint,
                # and a restored checkpoint's dataset is collected only when its
                # grid runs again: the GIF an earlier build recorded stays.
                return None
            cfg = {**metadata(data)["env_config"], "T": T}
            digest = hashlib.sha256(ckpt.read_bytes()).hexdigest()
            source = f"{digest} {rollouts} {json.dumps(cfg, sort_keys=True)}"
            same = isinstance(before, dict) and before.get("source") == source
            if same and path.exists():
                return before
            checkpoint_gif(path, ckpt, env, cfg, rollouts)
            day = time.strftime("%Y-%m-%d")
            return {
                "caption": f"{MODEL_NAMES[model]} (seed 0) at T = {T}, recorded {day}",
                "source": source,
            }
    return None


def _caption(entry: Any) -> str:
    # Builds before sources were recorded kept the caption alone.
    return entry if isinstance(entry, str) else str(entry["caption"])


def copy_evaluations(grid: Path, dest: Path) -> None:
    """The per-run evaluation JSON (not checkpoints or datasets). `dest` mirrors the
    grid: a run removed from the grid leaves no stale copy behind."""
    shutil.rmtree(dest, ignore_errors=True)
    if (grid / runs.PRESET).exists():
        dest.mkdir(parents=True)
        (dest / runs.PRESET).write_text((grid / runs.PRESET).read_text())
    # Not into data/: a collection in progress there renames its temporary folders.
    for phase in (p for p in grid.iterdir() if p.is_dir() and p.name != "data"):
        for p in phase.rglob("*.json*"):
            if p.suffix in (".json", ".jsonl"):
                target = dest / p.relative_to(grid)
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_text(p.read_text())
