"""Figures, table and markdown report of an end-to-end run (``deformpam experiment``).

Figures follow the paper's: per-step metric curves per method (Fig. 4), final-state heatmaps against
the target (Fig. 6), normalised implicit reward against sampling order (Fig. 5a) and final coverage
against the number of candidates for RAS and random choice (Fig. 5b). The paper's five claims are
checked against the measured numbers and each is reported as agreeing or not, with the figures.
"""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from console.experiments.pipeline import PipelineResult  # noqa: E402
from console.experiments.stats import paired_ci  # noqa: E402
from hardware.tasks import TaskSpec, get_task  # noqa: E402
from hardware.topdown import save_metric_bands  # noqa: E402

METRICS = ("iou", "coverage", "emd")


def mean_ci(values: list[float], z: float = 1.96) -> tuple[float, float]:
    """Mean and the half-width of its normal-approximation 95 % interval (0 for a single value)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if len(v) == 0:
        return float("nan"), float("nan")
    half = z * v.std(ddof=1) / math.sqrt(len(v)) if len(v) > 1 else 0.0
    return float(v.mean()), float(half)


def better(task: TaskSpec, a: float, b: float) -> bool:
    """Is value ``a`` of the task's success metric better than ``b``?"""
    return a < b if task.success_metric == "emd" else a > b


def summary_table(result: PipelineResult) -> dict[str, dict[str, Any]]:
    """Per method: final metric mean ± CI, success rate, steps to completion (successful trials)."""
    rows = {}
    for name, m in result.methods.items():
        final = m.final()
        row: dict[str, Any] = {k: mean_ci(final[k]) for k in METRICS}
        row["std"] = {k: float(np.std(final[k])) for k in METRICS}
        done = [s for s in m.steps_to_success if s is not None]
        row["success_rate"] = len(done) / max(1, len(m.steps_to_success))
        row["steps_to_success"] = mean_ci(done) if done else (float("nan"), float("nan"))
        row["trials"] = len(m.curves)
        row["eval_s"] = m.seconds
        rows[name] = row
    return rows


def _spearman(x: list[float], y: list[float]) -> float:
    """Rank correlation with ties averaged; 0 when either side is constant."""
    from scipy.stats import rankdata

    rx, ry = rankdata(x), rankdata(y)
    if np.std(rx) == 0 or np.std(ry) == 0:
        return 0.0
    return float(np.corrcoef(rx, ry)[0, 1])


def check_claims(result: PipelineResult, table: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The paper's claims (1)-(5), each with the measured numbers and whether the run agrees (True, False,
    "partly" for claim 1 when only one of its two halves holds, None where the paper makes no claim)."""
    task = get_task(result.config.task)
    k = task.success_metric
    mean = {n: r[k][0] for n, r in table.items()}
    std = {n: r["std"][k] for n, r in table.items()}
    claims: list[dict[str, Any]] = []

    def add(i: int, text: str, agrees: bool | str | None, measured: str) -> None:
        claims.append({"claim": i, "text": text, "agrees": agrees, "measured": measured})

    def paired(b: str, a: str) -> str:
        """'; paired by seed (n trials) b − a d ± h, an interval that ...' (empty without pairs)."""
        d, half, n = paired_ci(result.methods[b].final()[k], result.methods[a].final()[k])
        if not math.isfinite(half):
            return ""
        where = "excludes zero" if abs(d) > half else "includes zero"
        return f"; paired by seed ({n} trials) {b} − {a} {d:+.3f} ± {half:.3f}, an interval that {where}"

    if {"deformpam", "sl"} <= mean.keys():
        q, v = better(task, mean["deformpam"], mean["sl"]), std["deformpam"] <= std["sl"]
        ok = True if q and v else ("partly" if q or v else False)
        pairs = paired("deformpam", "sl")
        add(1, "DeformPAM beats SL in final quality with less variance", ok,
            f"final {k}: deformpam {mean['deformpam']:.3f} (std {std['deformpam']:.3f}) vs sl {mean['sl']:.3f} "
            f"(std {std['sl']:.3f}){pairs}")
    if {"sl+sl", "sl", "deformpam"} <= mean.keys():
        gain_slsl, gain_pam = abs(mean["sl+sl"] - mean["sl"]), abs(mean["deformpam"] - mean["sl"])
        ok = gain_slsl < gain_pam or not better(task, mean["sl+sl"], mean["sl"])
        add(2, "SL+SL helps little (less than reward-guided selection)", ok,
            f"final {k}: sl+sl {mean['sl+sl']:.3f}, sl {mean['sl']:.3f}, deformpam {mean['deformpam']:.3f}"
            + paired("sl+sl", "sl") + paired("deformpam", "sl+sl"))
    if {"dpo+implicit-ras", "deformpam"} <= mean.keys():
        ok = better(task, mean["deformpam"], mean["dpo+implicit-ras"])
        add(3, "DPO + implicit RAS is worse than DeformPAM", ok,
            f"final {k}: dpo+implicit-ras {mean['dpo+implicit-ras']:.3f} vs deformpam {mean['deformpam']:.3f}")
    if {"sl+explicit-ras", "deformpam"} <= mean.keys():
        shaping = task.name in ("granular", "rope")
        ok = better(task, mean["deformpam"], mean["sl+explicit-ras"]) if shaping else None
        add(4, "explicit RAS is worse on the shaping tasks" + ("" if shaping else " (not a shaping task: no claim)"),
            ok, f"final {k}: sl+explicit-ras {mean['sl+explicit-ras']:.3f} vs deformpam {mean['deformpam']:.3f}")
    if result.sweep.get("deformpam") and result.sweep.get("random"):
        ns = sorted(result.sweep["deformpam"])
        ras = [float(np.mean(result.sweep["deformpam"][n])) for n in ns]
        rnd = [float(np.mean(result.sweep["random"][n])) for n in ns]
        rho_ras, rho_rnd = _spearman(ns, ras), _spearman(ns, rnd)
        ok = rho_ras > 0 and ras[-1] > ras[0] and rho_ras > rho_rnd
        add(5, "RAS improves as N grows while random choice does not", ok,
            f"final coverage by N={ns}: RAS {[round(v, 3) for v in ras]} (Spearman {rho_ras:+.2f}), random "
            f"{[round(v, 3) for v in rnd]} (Spearman {rho_rnd:+.2f})")
    return claims


# -- figures -----------------------------------------------------------------------------------------

def save_heatmaps(path: Path, result: PipelineResult, bins: int = 60) -> Path:
    """Final-state occupancy over all evaluation trials per method (darker = more trials), target in red.
    Tasks whose target follows the object (T-shirt) are re-centred on the target's centroid first."""
    task = get_task(result.config.task)
    target = task.target_points()
    names = list(result.methods)
    cols = min(3, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 3.2 * rows), dpi=100, squeeze=False)
    lo, hi = np.asarray(task.workspace.lo[:2]), np.asarray(task.workspace.hi[:2])
    for ax, name in zip(axes.flat, names, strict=False):
        hist = np.zeros((bins, bins))
        for pts in result.methods[name].final_points:
            xy = np.asarray(pts, dtype=float)[:, :2]
            if task.align == "centroid":
                xy = xy - xy.mean(axis=0) + target[:, :2].mean(axis=0)
            h, _, _ = np.histogram2d(xy[:, 0], xy[:, 1], bins=bins, range=[[lo[0], hi[0]], [lo[1], hi[1]]])
            hist += h > 0
        n = max(1, len(result.methods[name].final_points))
        ax.imshow((hist / n).T, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), cmap="Greys", vmin=0, vmax=1)
        ax.scatter(target[:, 0], target[:, 1], s=0.3, c="tab:red", alpha=0.25)
        ax.set_title(f"{name} ({n} trials)", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    title = f"{task.name}: final states (grey: share of trials covering a cell) vs target (red)"
    fig.suptitle("\n".join(textwrap.wrap(title, width=40 * cols)), fontsize=9)  # one panel is narrow: wrap
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def save_reward_order(path: Path, result: PipelineResult) -> Path | None:
    """Fig. 5a: per-state normalised implicit reward of the N candidates, in the SL model's likelihood order."""
    states = result.reward_orders
    if not states:
        return None
    n = max(len(s["normalised_reward"]) for s in states)
    cols = [[s["normalised_reward"][i] for s in states if len(s["normalised_reward"]) > i] for i in range(n)]
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    ax.boxplot(cols, positions=range(1, n + 1), widths=0.6)
    ax.plot(range(1, n + 1), [np.mean(c) for c in cols], "o-", color="tab:blue", label="mean")
    ax.set_xlabel("candidate in the SL model's likelihood order (1 = most probable)")
    ax.set_ylabel("normalised implicit reward")
    ax.set_title(f"{result.config.task}: reward vs sampling order ({len(states)} states)", fontsize=9)
    return _save(fig, ax, path)


def save_sweep(path: Path, result: PipelineResult) -> Path | None:
    """Fig. 5b: final coverage against N for reward-guided selection and random choice (mean ± 95 % CI)."""
    if not result.sweep:
        return None
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    for name, by_n in result.sweep.items():
        ns = sorted(by_n)
        stats = [mean_ci(by_n[n]) for n in ns]
        ax.errorbar(ns, [s[0] for s in stats], yerr=[s[1] for s in stats], marker="o", capsize=3,
                    label="RAS (deformpam)" if name == "deformpam" else "random choice")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("candidates per step N")
    ax.set_ylabel("final coverage")
    ax.set_title(f"{result.config.task}: final coverage vs N", fontsize=9)
    return _save(fig, ax, path)


def _save(fig, ax, path: Path) -> Path:
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


# -- the report ----------------------------------------------------------------------------------------

def _fmt(ci: tuple[float, float], digits: int = 3) -> str:
    m, h = ci
    return "n/a" if math.isnan(m) else f"{m:.{digits}f} ± {h:.{digits}f}"


def stage_seconds(stage: dict[str, Any]) -> float:
    """A stage's wall time; a training stage resumed after an interruption counts its trainer's total."""
    trained = (stage.get("summary") or {}).get("train_wall_s")
    return max(float(stage.get("seconds", 0.0)), float(trained or 0.0))


def write_report(result: PipelineResult, command: str = "") -> dict[str, Any]:
    """Write the PNGs, ``report.md`` and ``report.json`` into the run's folder; return the JSON."""
    out = result.out
    task = get_task(result.config.task)
    figs: dict[str, str] = {}
    if result.methods:
        runs = {n: m.curves for n, m in result.methods.items()}
        figs["curves"] = str(save_metric_bands(out / "curves.png", runs,
                                               title=f"{task.name}: per-step metrics, mean ± std"))
        figs["heatmaps"] = str(save_heatmaps(out / "heatmaps.png", result))
    for key, fn in (("reward_order", save_reward_order), ("coverage_vs_n", save_sweep)):
        p = fn(out / f"{key}.png", result)
        if p is not None:
            figs[key] = str(p)
    table = summary_table(result)
    claims = check_claims(result, table)
    seconds = sum(stage_seconds(s) for s in result.stages.values())
    lines = [f"# End-to-end run: {task.name}", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    c = result.config
    lines += [f"Stage 1: {c.stage1_states} expert states (K = {c.k_aux}); stage 2: {c.stage2_states} ranked states "
              f"with N = {c.n_candidates}; evaluation: {c.trials} trials per method from seed {100_000}, at most "
              f"{c.steps} steps; model preset `{c.model}`. Stage time {seconds / 60:.1f} min in all.", "",
              "## Stages", "", "| stage | seconds |", "|---|---:|"]
    lines += [f"| {k} | {stage_seconds(v):.0f} |" for k, v in result.stages.items()]
    lines += ["", "## Final metrics (mean ± 95 % CI)", "",
              "| method | IoU | coverage | EMD (m) | success | steps to success |", "|---|---:|---:|---:|---:|---:|"]
    for name, r in table.items():
        lines.append(f"| {name} | {_fmt(r['iou'])} | {_fmt(r['coverage'])} | {_fmt(r['emd'], 4)} | "
                     f"{r['success_rate']:.0%} | {_fmt(r['steps_to_success'], 1)} |")
    lines += ["", "## The paper's claims", ""]
    for cl in claims:
        verdict = {True: "agrees", False: "DISAGREES", None: "no claim", "partly": "partly agrees"}[cl["agrees"]]
        lines.append(f"- ({cl['claim']}) {cl['text']}: **{verdict}**. {cl['measured']}")
    lines += ["", "## Figures", ""] + [f"![{k}]({Path(v).name})" for k, v in figs.items()]
    md = out / "report.md"
    md.write_text("\n".join(lines) + "\n")
    data = {
        "task": task.name,
        "methods": {n: {"final": {k: table[n][k][0] for k in METRICS},
                        "final_ci": {k: table[n][k][1] for k in METRICS},
                        "success_rate": table[n]["success_rate"],
                        "steps": [len(cv) - 1 for cv in m.curves],
                        "session": m.session} for n, m in result.methods.items()},
        "sweep": {n: {str(k): float(np.mean(v)) for k, v in by.items()} for n, by in result.sweep.items()},
        "claims": claims, "figures": figs, "stages_s": {k: stage_seconds(v) for k, v in result.stages.items()},
        "report": str(md),
    }
    (out / "report.json").write_text(json.dumps(data, indent=2, default=str))
    result.report = md
    return data
