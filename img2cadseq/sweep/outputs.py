"""What a sweep leaves in RUN/sweep/<name>/, from Tune's results:

- results.csv   one row per trial: the parameters (named as in the config), the metrics,
                status (completed | stopped early | error), seconds, and the error;
- best.json     the best completed trial's parameters as a config file: for the alignment
                the nested stage keys (`train align --config best.json`), for the sampler
                the reconstructor's options (`reconstruct --config best.json`);
- summary.json  the objective, the best trial against the default trial, the counts;
- objective.png the objective against each parameter.
"""
from __future__ import annotations

import csv
import json
import logging
import math
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
from matplotlib.ticker import NullFormatter

from img2cadseq.sweep.space import SweepSpace, align_overrides

METRICS = ("heldout_retrieval", "chamfer", "chamfer_valid", "valid_rate", "train_steps", "diffusion_steps", "tau",
           "seconds_per_model")
OBJECTIVES = {"chamfer": "min", "retrieval": "max"}
OBJECTIVE_KEYS = {"chamfer": "chamfer", "retrieval": "heldout_retrieval"}


def _one_line(error) -> str:
    lines = [ln.strip() for ln in str(error).splitlines() if ln.strip()]
    # a trial's error ends with the exception that stopped it
    return (lines[-1] if lines else type(error).__name__)[:300]


def saved_statuses(tune_dir: Path) -> dict:
    """{trial id: status (TERMINATED, ERROR, PENDING, ...)} as Tune saved them, which is
    what a resume goes by. The ResultGrid of an interrupted fit shows a stopped trial as
    TERMINATED, like one ASHA stopped, so read the saved state."""

    from ray.tune import ExperimentAnalysis  # Ray: loaded only where it is needed
    logging.getLogger("ray.tune.analysis.experiment_analysis").setLevel(logging.ERROR)
    return {t.trial_id: t.status for t in ExperimentAnalysis(str(tune_dir)).trials}


def trial_rows(results, space: SweepSpace, default: dict | None, statuses: dict) -> list[dict]:
    """One dict per trial of a ResultGrid, in trial order. status: completed (it reported
    its final metrics), stopped early (by ASHA), error, or unfinished (the sweep was
    interrupted before it ended: --resume runs it). statuses: `saved_statuses`."""
    rows = []
    for r in results:
        metrics = r.metrics or {}
        config = r.config or {}
        trial = metrics.get("trial_id") or _trial_id(r.path)
        if r.error is not None:
            status = "error"
        elif metrics.get("final"):
            status = "completed"
        else:
            status = "stopped early" if statuses.get(trial, "TERMINATED") == "TERMINATED" else "unfinished"
        row = {"trial": trial, **{p: config.get(p) for p in space.params}}
        row.update({m: metrics.get(m) for m in METRICS})
        row.update(status=status, seconds=round(float(metrics.get("time_total_s") or 0.0), 1),
                   error=_one_line(r.error) if r.error is not None else "",
                   default=bool(default) and all(config.get(k) == v for k, v in default.items()))
        rows.append(row)
    return sorted(rows, key=lambda row: row["trial"])


def _trial_id(path) -> str:
    """Tune's trial folder `<trainable>_<id>_<n>_<params>` -> "<id>"."""
    parts = Path(str(path)).name.split("_")
    return "_".join(parts[2:4]) if len(parts) >= 4 else Path(str(path)).name


def best_row(rows: list[dict], objective: str) -> dict | None:
    key, mode = OBJECTIVE_KEYS[objective], OBJECTIVES[objective]
    done = [r for r in rows if r["status"] == "completed" and _finite(r.get(key))]
    if not done:
        return None
    return (min if mode == "min" else max)(done, key=lambda r: r[key])


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def best_config(space: SweepSpace, row: dict) -> dict:
    params = {p: row[p] for p in space.params}
    return align_overrides(params) if space.stage == "align" else params


def write_outputs(out: Path, rows: list[dict], space: SweepSpace, objective: str, extra: dict,
                  expected: int) -> dict:
    """results.csv, best.json (when a trial completed), summary.json, objective.png; returns
    the summary. expected: the trials the sweep makes in all (fewer rows: it was interrupted)."""
    out.mkdir(parents=True, exist_ok=True)
    keys = list(rows[0]) if rows else ["trial", *space.params, *METRICS, "status", "seconds", "error", "default"]
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    best = best_row(rows, objective)
    key = OBJECTIVE_KEYS[objective]
    if best is not None:
        (out / "best.json").write_text(json.dumps(best_config(space, best), indent=1) + "\n")
    default = next((r for r in rows if r["default"]), None)
    counts = {s: sum(r["status"] == s for r in rows) for s in ("completed", "stopped early", "error", "unfinished")}
    counts["unfinished"] += max(0, expected - len(rows))  # trials not yet started
    summary = {"stage": space.stage, "objective": objective, "objective_key": key, "mode": OBJECTIVES[objective],
               "trials": len(rows), **{k.replace(" ", "_"): v for k, v in counts.items()},
               "best": best, "default": default, **extra}
    if best is not None and default is not None and _finite(default.get(key)):
        summary["best_vs_default"] = {"best": best[key], "default": default[key],
                                      "change": best[key] - default[key]}
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str) + "\n")
    plot_objective(out / "objective.png", rows, space, key, best)
    return summary


def plot_objective(path: Path, rows: list[dict], space: SweepSpace, key: str, best: dict | None) -> None:
    matplotlib.use("Agg")
    names = list(space.params)
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.0), squeeze=False)
    done = [r for r in rows if r["status"] == "completed" and _finite(r.get(key))]
    for ax, name in zip(axes[0], names):
        xs = [float(r[name]) for r in done]
        ax.scatter(xs, [r[key] for r in done], s=18, color="tab:blue", label="trial")
        for r, marker, color, label in ((next((r for r in done if r["default"]), None), "s", "tab:orange", "default"),
                                        (best, "*", "tab:red", "best")):
            if r is not None:
                ax.scatter([float(r[name])], [r[key]], s=90, marker=marker, color=color, label=label, zorder=3)
        if space.params[name].log_scale:
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(NullFormatter())  # the minor labels overlap
        if all(isinstance(v, bool) for v in space.params[name].values):
            ax.set_xticks([0, 1], ["False", "True"])
            ax.set_xlim(-0.5, 1.5)
        ax.set_xlabel(name)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(key)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{space.stage} sweep: {key} of {len(done)} completed trials ({len(rows)} in all)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
