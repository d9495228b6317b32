"""The report's Markdown: the paper-layout tables, the claim check, the
diagnostics and the description of each preset."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from infuser.core.config import (
    DELAY_SETTINGS,
    MODEL_NAMES,
    MODELS,
    PAPER_MODELS,
    SWEEP_MODES,
)
from infuser.experiment.presets import PROTOCOLS
from infuser.learn import runs
from infuser.report.paper import METRICS, PAPER
from infuser.report.results import LossRows, end_losses


def cell(res: dict[str, Any] | None, key: str) -> str:
    if res is None:
        return "–"
    cell = f"{res[f'{key}_mean']:.3f} ± {res[f'{key}_std']:.3f}"
    if f"{key}_se" in res:
        cell += f" (s.e. {res[f'{key}_se']:.3f})"
    return cell


def shown(*results: dict[str, Any]) -> list[str]:
    """The models a table shows: the paper's four, and any other that ran."""
    return [m for m in MODELS if m in PAPER_MODELS or any(m in r for r in results)]


def versus(res: dict[str, dict[int, dict[str, Any]]], other: str) -> list[str]:
    """InFuser against one model at every T both ran: who is ahead by more than
    one σ (the larger of the two), or neither."""
    lines = []
    for T in sorted(set(res.get("infuser", {})) & set(res.get(other, {}))):
        a, b = res["infuser"][T], res[other][T]
        gap = a["r_max_mean"] - b["r_max_mean"]
        sigma = max(a["r_max_std"], b["r_max_std"])
        who = (
            "InFuser ahead"
            if gap > sigma
            else f"{MODEL_NAMES[other]} ahead"
            if -gap > sigma
            else "within one σ"
        )
        lines.append(
            f"- T = {T}: **{who}** (r_max InFuser {a['r_max_mean']:.3f}, "
            f"{MODEL_NAMES[other]} {b['r_max_mean']:.3f}; gap {gap:+.3f}, "
            f"σ {sigma:.3f})"
        )
    return lines


def claim(env: str, res: dict[str, dict[int, dict[str, Any]]]) -> list[str]:
    """Whether InFuser beats every baseline by more than one sigma at T > T0:
    its mean above each baseline's mean by more than the larger of the two sigmas."""
    Ts = PROTOCOLS[env].Ts
    lines = []
    for key in ("r_max", "r_sum"):
        verdicts: list[str | None] = []
        for T in Ts[1:]:
            ours = res.get("infuser", {}).get(T)
            others = {m: res.get(m, {}).get(T) for m in PAPER_MODELS if m != "infuser"}
            if ours is None or any(v is None for v in others.values()):
                lines.append(f"- {METRICS[key]}, T = {T}: not all four models ran.")
                verdicts.append(None)
                continue
            beats = []
            for m, r in others.items():
                assert r is not None
                gap = ours[f"{key}_mean"] - r[f"{key}_mean"]
                sigma = max(ours[f"{key}_std"], r[f"{key}_std"])
                beats.append((m, gap > sigma, gap, sigma))
            verdict = "yes" if all(b for _, b, _, _ in beats) else "no"
            verdicts.append(verdict)
            detail = ", ".join(
                f"{MODEL_NAMES[m]} {g:+.3f} (σ {s:.3f})" for m, _, g, s in beats
            )
            lines.append(
                f"- {METRICS[key]}, T = {T}: **{verdict}** (InFuser minus {detail})"
            )
        # The paper's claim is for every T above T0 at once: one "no" settles it,
        # while a missing cell leaves a "yes" open.
        if "no" in verdicts:
            overall = "no"
        elif None in verdicts:
            overall = "not yet known (not every cell ran)"
        else:
            overall = "yes"
        lines.append(f"- {METRICS[key]}, every T > {Ts[0]}: **{overall}**")
    return lines


def throttled_tables(env: str, res, keys=tuple(METRICS)) -> list[str]:
    Ts = PROTOCOLS[env].Ts
    out = []
    for key in keys:
        label = METRICS[key]
        head = " | ".join(f"T={T} ours | T={T} paper" for T in Ts)
        out += [
            f"**{label}**",
            "",
            f"| model | {head} |",
            "|---" * (1 + 2 * len(Ts)) + "|",
        ]
        for m in shown(res):
            cells = []
            for k, T in enumerate(Ts):
                cells.append(cell(res.get(m, {}).get(T), key))
                paper = PAPER.get(env, {}).get(key, {}).get(m)
                mu, sd = paper[k] if paper else (np.nan, np.nan)
                cells.append(f"{mu:.3f} ± {sd:.3f}" if np.isfinite(mu) else "–")
            out.append(f"| {MODEL_NAMES[m]} | " + " | ".join(cells) + " |")
        out.append("")
    return out


def paper_protocol_table(env: str, res, pp) -> list[str]:
    """r_max per cell: ours (final evaluation), under the paper's protocol (with
    its window), and the paper's own."""
    Ts = PROTOCOLS[env].Ts
    head = " | ".join(f"T={T} ours | T={T} paper's protocol | T={T} paper" for T in Ts)
    out = [f"| model | {head} |", "|---" * (1 + 3 * len(Ts)) + "|"]
    for m in shown(res):
        cells = []
        for k, T in enumerate(Ts):
            cells.append(cell(res.get(m, {}).get(T), "r_max"))
            fig = pp.get(m, {}).get(T)
            cells.append(
                "–"
                if fig is None
                else f"{fig['r_max_mean']:.3f} ± {fig['r_max_std']:.3f}"
            )
            paper = PAPER.get(env, {}).get("r_max", {}).get(m)
            mu, sd = paper[k] if paper else (np.nan, np.nan)
            cells.append(f"{mu:.3f} ± {sd:.3f}" if np.isfinite(mu) else "–")
        out.append(f"| {MODEL_NAMES[m]} | " + " | ".join(cells) + " |")
    windows = sorted(
        {
            (T, tuple(f["window_steps"]), f["rollouts"])
            for byT in pp.values()
            for T, f in byT.items()
        }
    )
    out += [
        "",
        "Windows (training steps of the tracked evaluations averaged, the same for "
        "every model of a cell; rollouts a seed): "
        + "; ".join(f"T = {T}: {list(s)} ({n})" for T, s, n in windows),
        "",
    ]
    return out


def diagnostics(env: str, grid: Path, res, losses: LossRows) -> list[str]:
    """Measured hints at what limits the T0 runs: whether the test loss is still
    falling (training length), the train/test gap (data size), and how much of the
    across-seed sigma one window of rollouts explains on its own. `losses` holds
    each model's T0 rows from `loss_rows`."""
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
        test_end, gap = end_losses(last)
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


def preset_tables(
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
        models = shown(*(res for res, _ in by_preset.values()))
        header = [
            "| preset | " + " | ".join(MODEL_NAMES[m] for m in models) + " |",
            "|---" * (1 + len(models)) + "|",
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
            for m in models:
                r = res.get(m, {}).get(T0)
                cells.append(
                    "–" if r is None else f"{cell(r, 'r_max')} ({cell(r, 'r_sum')})"
                )
                if r is None or not losses[m]:
                    loss_cells.append("–")
                    continue
                test, gap = end_losses(losses[m][-1])
                loss_cells.append(f"{test:.4f} ({gap:+.4f})")
            scores.append(f"| `{preset_name}` | " + " | ".join(cells) + " |")
            loss_table.append(f"| `{preset_name}` | " + " | ".join(loss_cells) + " |")
        out += scores + [""] + loss_table + [""]
    return out


def dropped_table(drop) -> list[str]:
    return sweep_table(drop, SWEEP_MODES, "drop mode", "p_drop", "p={:.1f}")


def delayed_table(delayed) -> list[str]:
    return sweep_table(delayed, DELAY_SETTINGS, "images", "delay_ms", "{:g} ms")


def sweep_table(res, modes, mode_name: str, key: str, head: str) -> list[str]:
    """r_max (mean ± σ over seeds) of each model at each point of a sweep over
    `key`, one table per mode."""
    out = []
    for mode in modes:
        rows = {m: d[mode] for m, d in res.items() if mode in d}
        if not rows:
            continue
        xs = sorted({r[key] for v in rows.values() for r in v})
        out += [
            f"r_max, {mode_name} `{mode}`",
            "",
            "| model | " + " | ".join(head.format(x) for x in xs) + " |",
            "|---" * (1 + len(xs)) + "|",
        ]
        for m, v in rows.items():
            by_x = {r[key]: r for r in v}
            cells = []
            for x in xs:
                if x in by_x:
                    vals = [mm["r_max_mean"] for mm in by_x[x]["members"]]
                    cells.append(f"{np.mean(vals):.3f} ± {np.std(vals):.3f}")
                else:
                    cells.append("–")
            out.append(f"| {MODEL_NAMES[m]} | " + " | ".join(cells) + " |")
        out.append("")
    return out


def _finetune_budget(e: Any) -> str:
    """How a fine-tune's budget differs from T0's, if it does."""
    ft = e.budget(finetune=True)
    if not e.max_seconds or ft == e.max_seconds:
        return ""
    if ft is None:
        return " (a fine-tune: no time budget, its step limit)"
    return f" ({ft:.0f} s for a fine-tune)"


def stopping(e: Any) -> str:
    text = ""
    if e.stop_on != "train" or e.max_seconds is not None:
        text += (
            f" A run stops when its {e.stop_on} loss has gone {e.stop_epochs} epochs "
            f"without a new best (the rate cut by 5 after {e.stall_epochs})"
            + (f", or after {e.max_seconds:.0f} s of training" if e.max_seconds else "")
            + _finetune_budget(e)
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


def overrides(fields: Mapping[str, Any] | None, what: str) -> str:
    if not fields:
        return ""
    return (
        f" Changed from the default {what}: "
        + ", ".join(f"`{k}={v}`" for k, v in fields.items())
        + "."
    )


def scale_line(e: Any, env: str) -> str:
    """What a grid's preset runs, in words (`e`: the preset as that env runs it)."""
    return (
        f"Scale: {e.episodes} expert episodes, {e.steps_t0} steps at T0 and "
        f"{e.steps_finetune} per fine-tune, evaluations every "
        f"{e.eval_every} steps over {e.eval_rollouts} rollouts, the last "
        f"{e.window} averaged; images pooled {e.pool}x; widths of the "
        f"`{e.widths}` policy preset"
        + (f", fusion and decoder {e.width}" if e.width else "")
        + (f", CDE latent {e.latent}" if e.latent else "")
        + (f", encoder {e.encoder_width}" if e.encoder_width else "")
        + "."
        + (
            f" Expert data with DART noise σ = {e.dart[env]} on the executed actions."
            if e.dart.get(env)
            else ""
        )
        + overrides(e.env_overrides.get(env), "environment config")
        + overrides(e.protocol_overrides.get(env), "protocol")
        + stopping(e)
    )
