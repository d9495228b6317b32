"""The experiment report: Markdown tables in the layout of the paper's Table
"all-stats" beside the paper's own numbers, Throttled-BC and Dropped-BC plots,
test-loss curves and a few rollout GIFs, all built from the grid's run
directories."""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from . import runs  # noqa: E402
from . import seeds as seed_ranges  # noqa: E402
from .checkpoint import write_json_atomic  # noqa: E402
from .config import DROP_MODES, MODEL_NAMES, MODELS  # noqa: E402
from .experiment import PRESETS, PROTOCOLS, machine  # noqa: E402

# The paper's Table "all-stats": (mean, sigma) over 3 seeds, per T.
PAPER: dict[str, dict[str, dict[str, list[tuple[float, float]]]]] = {
    "cc": {
        "r_max": {
            "infuser": [(0.989, 0.005), (0.987, 0.002), (0.984, 0.002)],
            "ndp": [(0.989, 0.004), (0.984, 0.008), (0.923, 0.017)],
            "sb": [(0.984, 0.003), (0.99, 0.002), (0.99, 0.001)],
            "masb": [(0.99, 0.004), (0.99, 0.002), (0.987, 0.001)],
        },
        "r_sum": {
            "infuser": [(37.06, 0.86), (37.16, 0.23), (37.35, 0.67)],
            "ndp": [(36.85, 0.58), (36.46, 0.58), (33.83, 0.86)],
            "sb": [(36.34, 0.30), (37.25, 0.16), (37.28, 0.03)],
            "masb": [(36.97, 0.36), (37.13, 0.34), (37.16, 0.11)],
        },
    },
    "bic": {
        "r_max": {
            "infuser": [(0.975, 0.02), (0.878, 0.02), (0.745, 0.007), (0.601, 0.033)],
            "ndp": [(0.976, 0.004), (0.748, 0.01), (0.533, 0.027), (0.378, 0.052)],
            "sb": [(0.948, 0.006), (0.769, 0.01), (0.56, 0.085), (0.495, 0.018)],
            "masb": [(0.943, 0.002), (0.714, 0.03), (0.6, 0.019), (0.516, 0.023)],
        },
        "r_sum": {
            "infuser": [(3.30, 0.25), (2.35, 0.19), (1.14, 0.035), (-0.02, 0.28)],
            "ndp": [(3.30, 0.05), (1.21, 0.11), (-0.4, 0.2), (-1.65, 0.395)],
            "sb": [(3.09, 0.07), (1.46, 0.11), (-0.27, 0.71), (-0.77, 0.13)],
            "masb": [(2.81, 0.07), (1.00, 0.24), (0.0, 0.15), (-0.63, 0.232)],
        },
    },
    "vbic": {
        "r_max": {
            "infuser": [(0.973, 0.008), (0.861, 0.002), (0.717, 0.012), (0.617, 0.007)],
            "ndp": [(0.973, 0.005), (0.817, 0.01), (0.585, 0.004), (0.394, 0.019)],
            "sb": [(0.86, 0.013), (0.410, 0.011), (0.349, 0.002), (0.313, 0.013)],
            "masb": [(0.920, 0.008), (0.566, 0.009), (0.411, 0.007), (0.357, 0.009)],
        },
        "r_sum": {
            "infuser": [(3.30, 0.1), (1.85, 0.03), (0.452, 0.1), (-0.55, 0.05)],
            "ndp": [(3.16, 0.06), (1.20, 0.02), (-0.856, 0.02), (-2.35, 0.15)],
            "sb": [(1.69, 0.15), (-2.16, 0.08), (-2.65, 0.04), (-2.98, 0.11)],
            "masb": [(2.51, 0.09), (-0.90, 0.07), (-2.06, 0.08), (-2.65, 0.07)],
        },
    },
}

METRICS = {"r_max": "r_max", "r_sum": "r_Σ"}
# Per model, the metrics rows of its T0 run that carry a test loss.
LossRows = Mapping[str, list[dict[str, Any]]]


def _load(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.exists() else None


def _cell(res: dict[str, Any] | None, key: str) -> str:
    if res is None:
        return "–"
    cell = f"{res[f'{key}_mean']:.3f} ± {res[f'{key}_std']:.3f}"
    if f"{key}_se" in res:
        cell += f" (s.e. {res[f'{key}_se']:.3f})"
    return cell


def _figures(res: dict[str, Any]) -> dict[str, Any]:
    """A run's result with its figures from the final evaluation where it has one
    (mean and sigma across seeds, and the standard error)."""
    final = res.get("final")
    if final is None:
        return res
    keys = [f"{k}_{s}" for k in ("r_max", "r_sum") for s in ("mean", "std", "se")]
    return {**res, **{k: final[k] for k in keys}}


def throttled_results(grid: Path, env: str) -> dict[str, dict[int, dict[str, Any]]]:
    out: dict[str, dict[int, dict[str, Any]]] = {}
    for model in MODELS:
        for T in PROTOCOLS[env].Ts:
            res = _load(runs.throttled(grid, model, T) / runs.RESULT)
            if res is not None:
                out.setdefault(model, {})[T] = _figures(res)
    return out


def dropped_results(grid: Path) -> dict[str, dict[str, list[dict[str, Any]]]]:
    out: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for model in MODELS:
        for mode in DROP_MODES:
            rows = [
                json.loads(p.read_text())
                for p in runs.dropped_results(grid, model, mode)
            ]
            if rows:
                out.setdefault(model, {})[mode] = sorted(
                    rows, key=lambda r: r["p_drop"]
                )
    return out


def summary_records(root: Path) -> list[dict[str, Any]]:
    """One record per finished grid cell under `root`, from the per-run JSON: a
    Throttled-BC run's figure (its final evaluation where the preset has one,
    else its last evaluations' mean), or one Dropped-BC (mode, p_drop) point."""
    records = []
    for grid in sorted(p for p in Path(root).iterdir() if p.is_dir() and "-" in p.name):
        env, preset_name = grid.name.split("-", 1)
        if env in PROTOCOLS:
            records += _grid_records(
                grid,
                env,
                preset_name,
                throttled_results(grid, env),
                dropped_results(grid),
            )
    return records


def _grid_records(grid: Path, env: str, preset_name: str, res, drop) -> list[Any]:
    variant = PRESETS[preset_name].variant(env) if preset_name in PRESETS else "default"
    base = {"env": env, "variant": variant, "preset": preset_name}
    records = []
    for model, byT in res.items():
        for T, r in sorted(byT.items()):
            records.append(
                {
                    **base,
                    "protocol": "throttled",
                    "model": model,
                    "T": T,
                    "p_drop": 0.0,
                    "drop_mode": None,
                    **_run_figures(runs.throttled(grid, model, T), r),
                }
            )
    T0 = PROTOCOLS[env].Ts[0]
    for model, by_mode in drop.items():
        for mode, rows in by_mode.items():
            for row in rows:
                ms = row["members"]
                records.append(
                    {
                        **base,
                        "protocol": "dropped",
                        "model": model,
                        "T": T0,
                        "p_drop": row["p_drop"],
                        "drop_mode": mode,
                        "seeds": len(ms),
                        "rollouts_per_seed": ms[0]["rollouts"],
                        **{
                            f"{k}_{s}": float(
                                getattr(np, s)([m[f"{k}_mean"] for m in ms])
                            )
                            for k in ("r_max", "r_sum")
                            for s in ("mean", "std")
                        },
                    }
                )
    return records


def _run_figures(run: Path, res: dict[str, Any]) -> dict[str, Any]:
    """Seeds, rollouts per seed and the figures of a run (`_figures` applied)."""
    final = res.get("final")
    if final is not None:
        rollouts = final["rollouts_per_seed"]
    else:
        window = set(res["window_steps"])
        evals = runs.read_jsonl(run / runs.EVALS)
        rollouts = sum(
            r["members"][0]["rollouts"] for r in evals if r["step"] in window
        )
    keys = [f"{k}_{s}" for k in ("r_max", "r_sum") for s in ("mean", "std", "se")]
    return {
        "seeds": len(res["per_seed"]["r_max"]),
        "rollouts_per_seed": rollouts,
        **{k: res[k] for k in keys if k in res},
    }


def _claim(env: str, res: dict[str, dict[int, dict[str, Any]]]) -> list[str]:
    """Whether InFuser beats every baseline by more than one sigma at T > T0:
    its mean above each baseline's mean by more than the larger of the two sigmas."""
    Ts = PROTOCOLS[env].Ts
    lines = []
    for key in ("r_max", "r_sum"):
        for T in Ts[1:]:
            ours = res.get("infuser", {}).get(T)
            others = {m: res.get(m, {}).get(T) for m in MODELS if m != "infuser"}
            if ours is None or any(v is None for v in others.values()):
                lines.append(f"- {METRICS[key]}, T = {T}: not all four models ran.")
                continue
            beats = []
            for m, r in others.items():
                assert r is not None
                gap = ours[f"{key}_mean"] - r[f"{key}_mean"]
                sigma = max(ours[f"{key}_std"], r[f"{key}_std"])
                beats.append((m, gap > sigma, gap, sigma))
            verdict = "yes" if all(b for _, b, _, _ in beats) else "no"
            detail = ", ".join(
                f"{MODEL_NAMES[m]} {g:+.3f} (σ {s:.3f})" for m, _, g, s in beats
            )
            lines.append(
                f"- {METRICS[key]}, T = {T}: **{verdict}** (InFuser minus {detail})"
            )
    return lines


def _throttled_tables(env: str, res) -> list[str]:
    Ts = PROTOCOLS[env].Ts
    out = []
    for key, label in METRICS.items():
        head = " | ".join(f"T={T} ours | T={T} paper" for T in Ts)
        out += [
            f"**{label}**",
            "",
            f"| model | {head} |",
            "|---" * (1 + 2 * len(Ts)) + "|",
        ]
        for m in MODELS:
            cells = []
            for k, T in enumerate(Ts):
                cells.append(_cell(res.get(m, {}).get(T), key))
                mu, sd = PAPER[env][key][m][k] if env in PAPER else (np.nan, np.nan)
                cells.append(f"{mu:.3f} ± {sd:.3f}" if np.isfinite(mu) else "–")
            out.append(f"| {MODEL_NAMES[m]} | " + " | ".join(cells) + " |")
        out.append("")
    return out


def _save(fig: Any, title: str, path: Path) -> None:
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_throttled(env: str, res, path: Path) -> None:
    Ts = PROTOCOLS[env].Ts
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, (key, label) in zip(axes, METRICS.items(), strict=True):
        for i, m in enumerate(MODELS):
            colour = f"C{i}"
            have = [T for T in Ts if T in res.get(m, {})]
            if have:
                mu = np.array([res[m][T][f"{key}_mean"] for T in have])
                sd = np.array([res[m][T][f"{key}_std"] for T in have])
                ax.errorbar(
                    have,
                    mu,
                    sd,
                    color=colour,
                    marker="o",
                    capsize=3,
                    label=f"{MODEL_NAMES[m]} (ours)",
                )
            if env in PAPER:
                pm = np.array([v[0] for v in PAPER[env][key][m]])
                ax.plot(
                    Ts,
                    pm,
                    color=colour,
                    ls="--",
                    alpha=0.5,
                    label=f"{MODEL_NAMES[m]} (paper)",
                )
        ax.set_xlabel("T (control steps per image)")
        ax.set_ylabel(label)
        ax.set_xticks(Ts)
    axes[0].legend(fontsize=6, ncol=2)
    _save(fig, f"Throttled-BC, {env}", path)


def _plot_dropped(env: str, res, path: Path) -> None:
    fig, axes = plt.subplots(2, 2, figsize=(9, 6), squeeze=False)
    for r, mode in enumerate(DROP_MODES):
        for c, (key, label) in enumerate(METRICS.items()):
            ax = axes[r][c]
            for i, m in enumerate(MODELS):
                rows = res.get(m, {}).get(mode)
                if not rows:
                    continue
                p = np.array([row["p_drop"] for row in rows])
                vals = np.array(
                    [[mm[f"{key}_mean"] for mm in row["members"]] for row in rows]
                )
                mu, sd = vals.mean(1), vals.std(1)
                ax.plot(p, mu, marker="o", color=f"C{i}", label=MODEL_NAMES[m])
                ax.fill_between(p, mu - sd, mu + sd, color=f"C{i}", alpha=0.2)
            ax.set_xlabel("p_drop")
            ax.set_ylabel(label)
            ax.set_title(f"drop mode {mode}", fontsize=9)
    axes[0][0].legend(fontsize=7)
    _save(fig, f"Dropped-BC, {env}", path)


def _plot_loss(env: str, grid: Path, path: Path) -> bool:
    Ts = PROTOCOLS[env].Ts
    fig, axes = plt.subplots(1, len(Ts), figsize=(3.2 * len(Ts), 3), squeeze=False)
    drew = False
    for ax, T in zip(axes[0], Ts, strict=True):
        for i, m in enumerate(MODELS):
            rows = runs.read_jsonl(runs.throttled(grid, m, T) / runs.METRICS)
            rows = [r for r in rows if r.get("test_loss")]
            if not rows:
                continue
            steps = [r["step"] for r in rows]
            loss = np.array([r["test_loss"] for r in rows])
            ax.plot(steps, loss.mean(1), color=f"C{i}", label=MODEL_NAMES[m])
            drew = True
        ax.set_title(f"T = {T}", fontsize=9)
        ax.set_xlabel("training step")
        ax.set_yscale("log")
    axes[0][0].set_ylabel("test loss (mean over seeds)")
    if drew:
        axes[0][0].legend(fontsize=7)
    _save(fig, f"Throttled-BC test loss, {env}", path)
    return drew


def _plot_learning(env: str, grid: Path, steps_t0: int, path: Path) -> bool:
    """Closed-loop r_max along training: the T0 run, then each fine-tune placed
    after the T0 steps it starts from, so training length is on the x axis."""
    Ts = PROTOCOLS[env].Ts
    fig, axes = plt.subplots(
        1, len(Ts), figsize=(3.2 * len(Ts), 3), squeeze=False, sharey=True
    )
    drew = False
    for ax, T in zip(axes[0], Ts, strict=True):
        offset = 0 if T == Ts[0] else steps_t0
        for i, m in enumerate(MODELS):
            rows = runs.read_jsonl(runs.throttled(grid, m, T) / runs.EVALS)
            if not rows:
                continue
            rows = sorted(rows, key=lambda r: r["step"])
            steps = np.array([r["step"] + offset for r in rows])
            vals = np.array([[mm["r_max_mean"] for mm in r["members"]] for r in rows])
            mu, sd = vals.mean(1), vals.std(1)
            ax.plot(steps, mu, marker=".", color=f"C{i}", label=MODEL_NAMES[m])
            ax.fill_between(steps, mu - sd, mu + sd, color=f"C{i}", alpha=0.15)
            drew = True
        ax.set_title(f"T = {T}", fontsize=9)
        ax.set_xlabel("training steps (T0 + fine-tune)")
    axes[0][0].set_ylabel("r_max (mean ± σ over seeds)")
    if drew:
        axes[0][0].legend(fontsize=7)
    _save(fig, f"Throttled-BC closed-loop r_max along training, {env}", path)
    return drew


def _diagnostics(env: str, grid: Path, res, losses: LossRows) -> list[str]:
    """Measured hints at what limits the T0 runs: whether the test loss is still
    falling (training length), the train/test gap (data size), and how much of the
    across-seed sigma one window of rollouts explains on its own. `losses` holds
    each model's T0 rows from `_loss_rows`."""
    T0 = PROTOCOLS[env].Ts[0]
    out = [
        f"| model (T = {T0}) | test loss at end | change over last quarter | "
        "train − test loss | r_max σ across seeds | sampling σ of one seed's window |",
        "|---|---|---|---|---|---|",
    ]
    any_row = False
    for m in MODELS:
        rows = losses[m]
        r0 = res.get(m, {}).get(T0)
        if not rows or r0 is None:
            continue
        last = rows[-1]
        q = min(rows, key=lambda r: abs(r["step"] - 0.75 * last["step"]))
        test_end, gap = _end_losses(last)
        test_q = np.mean(q["test_loss"])
        evals = sorted(
            runs.read_jsonl(runs.throttled(grid, m, T0) / runs.EVALS),
            key=lambda r: r["step"],
        )
        window = [r for r in evals if r["step"] in r0["window_steps"]]
        # Sampling sigma of a window mean: each evaluation's spread over its
        # rollouts, divided down by the number of rollouts averaged.
        var = [
            mm["r_max_std"] ** 2 / mm["rollouts"] for r in window for mm in r["members"]
        ]
        sampling = float(np.sqrt(np.mean(var) / len(window))) if var else np.nan
        out.append(
            f"| {MODEL_NAMES[m]} | {test_end:.4f} | "
            f"{100 * (test_end / test_q - 1):+.0f}% "
            f"(from step {q['step']}) | {gap:+.4f} | {r0['r_max_std']:.3f} | "
            f"{sampling:.3f} |"
        )
        any_row = True
    return out + [""] if any_row else []


def _loss_rows(grid: Path, model: str, T: int) -> list[dict[str, Any]]:
    """A run's metrics rows with a test loss (none without a test split)."""
    rows = runs.read_jsonl(runs.throttled(grid, model, T) / runs.METRICS)
    return [r for r in rows if r.get("test_loss") and r.get("train_loss")]


def _end_losses(row: Mapping[str, Any]) -> tuple[float, float]:
    """Test loss and train − test gap of one metrics row, mean across seeds."""
    test = float(np.mean(row["test_loss"]))
    return test, float(np.mean(row["train_loss"])) - test


def _gif(env: str, grid: Path, path: Path, rollouts: int) -> str | None:
    """Rollouts of InFuser at the largest T it finished."""
    from .data.dataset import metadata
    from .envs import make
    from .evaluate import evaluate_checkpoint
    from .video import write_video

    for T in reversed(PROTOCOLS[env].Ts):
        ckpt = runs.throttled(grid, "infuser", T) / runs.CHECKPOINT
        if (ckpt.parent / runs.RESULT).exists():
            if not ckpt.exists():
                # Results restored from the committed JSON keep no checkpoint.
                return None
            cfg = {**metadata(runs.data_dir(grid))["env_config"], "T": T}
            [(_, frames)] = evaluate_checkpoint(
                ckpt,
                env,
                cfg,
                seed_ranges.seeds(seed_ranges.VIDEO, rollouts),
                members=[0],
                record=rollouts,
            )
            write_video(path, frames, make(env, **cfg).config.control_dt)
            return f"InFuser (seed 0) at T = {T}"
    return None


def build_report(
    root: str | Path, out: str | Path, *, command: str, gifs: int = 2
) -> Path:
    """Write `out/report.md` and its figures from every grid found under `root`;
    copy each run's evaluation JSON next to it."""
    root, out = Path(root), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Throttled-BC and Dropped-BC",
        "",
        f"- command: `{command}`",
        f"- built: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
        f"- machine: {machine()}",
        "",
        "Each cell is mean ± σ across seeds of each seed's mean over the last "
        "evaluations of its run (see the preset); the paper's numbers sit beside "
        "ours. – marks a run that has not finished.",
        "",
    ]
    # A grid whose checkpoints are gone keeps the GIF an earlier build recorded.
    captions_path = out / "rollouts.json"
    captions: dict[str, str] = _load(captions_path) or {}
    grids = sorted(p for p in root.iterdir() if p.is_dir() and "-" in p.name)
    # env -> preset -> (Throttled results, T0 loss rows per model)
    by_env: dict[str, dict[str, tuple[Any, LossRows]]] = {}
    records: list[dict[str, Any]] = []  # summary.json
    for grid in grids:
        env, preset_name = grid.name.split("-", 1)
        if env not in PROTOCOLS:
            continue
        lines += [f"## {env}, preset `{preset_name}`", ""]
        if preset_name in PRESETS:
            e = PRESETS[preset_name].for_env(env)
            lines += [
                f"Scale: {e.episodes} expert episodes, {e.steps_t0} steps at T0 and "
                f"{e.steps_finetune} per fine-tune, evaluations every "
                f"{e.eval_every} steps over {e.eval_rollouts} rollouts, the last "
                f"{e.window} averaged; images pooled {e.pool}x; widths of the "
                f"`{e.policy}` policy preset"
                + (f", fusion and decoder {e.width}" if e.width else "")
                + (f", encoder {e.encoder_width}" if e.encoder_width else "")
                + "."
                + (
                    f" Expert data with DART noise σ = {e.dart[env]} on the executed "
                    "actions."
                    if e.dart.get(env)
                    else ""
                )
                + _overrides(e.env_overrides.get(env), "environment config")
                + _overrides(e.protocol_overrides.get(env), "protocol")
                + _stopping(e),
                "",
            ]
        res = throttled_results(grid, env)
        T0 = PROTOCOLS[env].Ts[0]
        losses = {m: _loss_rows(grid, m, T0) for m in MODELS}
        by_env.setdefault(env, {})[preset_name] = (res, losses)
        lines += ["### Throttled-BC", ""]
        lines += _throttled_tables(env, res)
        fig = out / f"throttled_{env}_{preset_name}.png"
        _plot_throttled(env, res, fig)
        lines += [f"![Throttled-BC {env}]({fig.name})", ""]
        loss_fig = out / f"loss_{env}_{preset_name}.png"
        if _plot_loss(env, grid, loss_fig):
            lines += [f"![test loss {env}]({loss_fig.name})", ""]
        if preset_name in PRESETS:
            learn_fig = out / f"learning_{env}_{preset_name}.png"
            if _plot_learning(
                env, grid, PRESETS[preset_name].for_env(env).steps_t0, learn_fig
            ):
                lines += [f"![r_max along training {env}]({learn_fig.name})", ""]
        diag = _diagnostics(env, grid, res, losses)
        if diag:
            lines += ["What limits the T0 runs, measured:", ""] + diag
        if env in ("bic", "vbic"):
            lines += ["InFuser ahead of every baseline by more than one σ?", ""]
            lines += _claim(env, res) + [""]
        if env == "cc":
            near = [
                f"{MODEL_NAMES[m]} T={T}: {r['r_max_mean']:.3f}"
                for m, byT in res.items()
                for T, r in byT.items()
            ]
            ok = all(
                r["r_max_mean"] >= 0.95 for byT in res.values() for r in byT.values()
            )
            if near:
                lines += [
                    f"All models near r_max ≈ 0.99 (≥ 0.95): "
                    f"**{'yes' if ok else 'no'}** ({', '.join(near)})",
                    "",
                ]
            else:
                lines += ["All models near r_max ≈ 0.99: no runs yet.", ""]
        drop = dropped_results(grid)
        records += _grid_records(grid, env, preset_name, res, drop)
        lines += ["### Dropped-BC", ""]
        if drop:
            fig = out / f"dropped_{env}_{preset_name}.png"
            _plot_dropped(env, drop, fig)
            lines += [f"![Dropped-BC {env}]({fig.name})", ""]
            lines += _dropped_table(drop)
        else:
            lines += ["No Dropped-BC runs yet.", ""]
        if gifs:
            gif = out / f"rollouts_{env}_{preset_name}.gif"
            what = _gif(env, grid, gif, gifs)
            if what:
                captions[gif.name] = f"{what}, recorded {time.strftime('%Y-%m-%d')}"
            if gif.exists() and gif.name in captions:
                caption = captions[gif.name]
                lines += [f"Rollouts: {caption}: ![rollouts]({gif.name})", ""]
        _copy_evaluations(grid, out / "runs" / grid.name)
    lines += _preset_tables(by_env)
    write_json_atomic(captions_path, captions)
    write_json_atomic(out / "summary.json", records)
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _preset_tables(
    by_env: Mapping[str, Mapping[str, tuple[Any, LossRows]]],
) -> list[str]:
    """The ablations side by side: each environment's T0 result at every preset
    that ran it, so one changed field (length, resolution, data) reads across.
    The final test loss sits in a second table: it is far less noisy than a
    window of 15-rollout evaluations."""
    out: list[str] = []
    for env, by_preset in by_env.items():
        if len(by_preset) < 2:
            continue
        T0 = PROTOCOLS[env].Ts[0]
        if not out:
            out += ["## Presets compared at T0", ""]
        header = [
            "| preset | " + " | ".join(MODEL_NAMES[m] for m in MODELS) + " |",
            "|---" * (1 + len(MODELS)) + "|",
        ]
        scores = [f"{env}, T = {T0}: r_max (r_Σ), mean ± σ across seeds", ""]
        loss_table = [
            f"{env}, T = {T0}: test loss at the last step (train − test), mean "
            "across seeds",
            "",
        ]
        scores += header
        loss_table += header
        for preset_name, (res, losses) in by_preset.items():
            cells, loss_cells = [], []
            for m in MODELS:
                r = res.get(m, {}).get(T0)
                cells.append(
                    "–" if r is None else f"{_cell(r, 'r_max')} ({_cell(r, 'r_sum')})"
                )
                if r is None or not losses[m]:
                    loss_cells.append("–")
                    continue
                test, gap = _end_losses(losses[m][-1])
                loss_cells.append(f"{test:.4f} ({gap:+.4f})")
            scores.append(f"| `{preset_name}` | " + " | ".join(cells) + " |")
            loss_table.append(f"| `{preset_name}` | " + " | ".join(loss_cells) + " |")
        out += scores + [""] + loss_table + [""]
    return out


def _dropped_table(drop) -> list[str]:
    out = []
    for mode in DROP_MODES:
        rows = {m: d[mode] for m, d in drop.items() if mode in d}
        if not rows:
            continue
        ps = sorted({r["p_drop"] for v in rows.values() for r in v})
        out += [
            f"r_max, drop mode `{mode}`",
            "",
            "| model | " + " | ".join(f"p={p:.1f}" for p in ps) + " |",
            "|---" * (1 + len(ps)) + "|",
        ]
        for m, v in rows.items():
            by_p = {r["p_drop"]: r for r in v}
            cells = []
            for p in ps:
                if p in by_p:
                    vals = [mm["r_max_mean"] for mm in by_p[p]["members"]]
                    cells.append(f"{np.mean(vals):.3f} ± {np.std(vals):.3f}")
                else:
                    cells.append("–")
            out.append(f"| {MODEL_NAMES[m]} | " + " | ".join(cells) + " |")
        out.append("")
    return out


def _stopping(e: Any) -> str:
    text = ""
    if e.stop_on != "train" or e.max_seconds is not None:
        text += (
            f" A run stops when its {e.stop_on} loss has gone {e.stop_epochs} epochs "
            f"without a new best (the rate cut by 5 after {e.stall_epochs})"
            + (f", or after {e.max_seconds:.0f} s of training" if e.max_seconds else "")
            + "."
        )
    if e.anneal:
        text += (
            f" The last {e.anneal:.0%} of each run (by steps or by the time budget) "
            "anneals the rate on a half cosine."
        )
    if e.solver:
        text += f" The CDE takes {e.solver} steps instead of rk4's."
    if e.final_rollouts:
        text += (
            f" Each run's figure is a final evaluation over {e.final_rollouts} "
            "rollouts per seed on fixed held-out seeds: mean ± σ across seeds, with "
            "the standard error of the mean."
        )
    return text


def _overrides(fields: Mapping[str, Any] | None, what: str) -> str:
    if not fields:
        return ""
    return (
        f" Changed from the default {what}: "
        + ", ".join(f"`{k}={v}`" for k, v in fields.items())
        + "."
    )


def _copy_evaluations(grid: Path, dest: Path) -> None:
    """The per-run evaluation JSON (not checkpoints or datasets). `dest` mirrors the
    grid: a run removed from the grid leaves no stale copy behind."""
    shutil.rmtree(dest, ignore_errors=True)
    # Not into data/: a collection in progress there renames its temporary folders.
    for phase in (p for p in grid.iterdir() if p.is_dir() and p.name != "data"):
        for p in phase.rglob("*.json*"):
            if p.suffix in (".json", ".jsonl"):
                target = dest / p.relative_to(grid)
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_text(p.read_text())
