"""The evaluation's human-readable output: report.md (the paper's tables beside this
run's figures), grid.png (inputs and reconstructions) and distributions.png (per-model
metric distributions per method)."""
from __future__ import annotations

from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from PIL import Image

from img2cadseq.eval.baselines import BASELINES, PAPER_NAMES
from img2cadseq.eval.intervals import LEVEL, RESAMPLES
from img2cadseq.eval.metrics import PAPER_SCALE
from img2cadseq.geometry.sheets import example_sheet
from img2cadseq.synth.families import family_of

# (key in metrics.json, key in PAPER_SCALE, column title, better)
COLUMNS = {
    "image": [("cd", "cd", "CD x10^2", "lower"), ("hf", "hf", "HF %", "lower"), ("seg_acc", "seg_acc", "Seg Acc %", "higher")],
    "points": [("acc_err", "acc_err", "Acc Err x10^3", "lower"), ("comp_err", "comp_err", "Comp Err x10^3", "lower"),
               ("precision", "precision", "Precision", "higher"), ("recall", "recall", "Recall", "higher")],
    "unconditional": [("mmd", "mmd", "MMD x10^2", "lower"), ("cov", "cov", "COV %", "higher"),
                      ("jsd", "jsd", "JSD x10^2", "lower"), ("ir", "ir", "IR %", "lower"),
                      ("novelty", "nov", "Nov %", "higher"), ("uniqueness", "uniq", "Uniq %", "higher")],
}
# the paper's printed figures (already scaled): Tab. 1, Tab. 2, Tab. 3 and the ablation table
PAPER = {
    "image": [("paper: Img2CADSeq (Tab. 1)", {"cd": 1.21, "hf": 2.2, "seg_acc": 97.2}),
              ("paper: Model 1 (ablation)", {"cd": 1.65, "hf": 14.8, "seg_acc": 91.5}),
              ("paper: Model 3 (ablation)", {"cd": 4.12, "hf": 6.4, "seg_acc": 84.3})],
    "points": [("paper: Img2CADSeq (Tab. 2)", {"acc_err": 6.49, "comp_err": 4.91, "precision": 0.947, "recall": 0.923})],
    "unconditional": [("paper: Img2CADSeq (Tab. 3)", {"mmd": 0.958, "cov": 80.17, "jsd": 0.839, "ir": 10.89,
                                                      "novelty": 97.2, "uniqueness": 96.4})],
}
TITLES = {"image": "Image-conditioned (paper Tab. 1 and the ablation table)",
          "points": "Point-cloud-conditioned (paper Tab. 2)",
          "unconditional": "Unconditional generation (paper Tab. 3)"}
METHOD_LABELS = {"full": "this run: full model", **{k: f"this run: {v}" for k, v in PAPER_NAMES.items()},
                 "full_fit": "this run: full model + fit", "retrieval_fit": "this run: retrieval + fit",
                 "full_picture": "this run: full model + picture ranking",
                 "product": "this run: product (generated + retrieved)", "product_fit": "this run: product + fit"}
# the rows after the full model's own: fitted, and the product (generated + retrieved)
DERIVED_METHODS = ("full_fit", "retrieval_fit", "product", "product_fit")
PICTURE_METHODS = ("full_picture",)


def _fmt(v, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}" if abs(v) < 1000 else f"{v:.0f}"


def _count(values: dict, setting: str) -> str:
    if setting == "unconditional":
        return f"{values.get('valid', 0)}/{values.get('samples', 0)} valid"
    return f"{values.get('scored', 0)}/{values.get('models', 0)} scored"


def _rows_of(metrics: dict, setting: str):
    """(label, values or None, note) per method of this run, the full model first."""
    if setting in metrics:
        yield METHOD_LABELS["full"], metrics[setting], _count(metrics[setting], setting)
    for name in (*PICTURE_METHODS, *DERIVED_METHODS, *BASELINES):
        values = metrics.get("baselines", {}).get(name, {}).get(setting)
        if values is None:
            continue
        if "missing" in values:
            yield METHOD_LABELS[name], None, values["missing"]
        else:
            yield METHOD_LABELS[name], values, _count(values, setting)


def setting_table(metrics: dict, setting: str) -> str:
    cols = COLUMNS[setting]
    head = "| method | " + " | ".join(f"{t} ({'lower' if b == 'lower' else 'higher'} is better)" for _, _, t, b in cols)
    lines = [head + " | models |", "|---|" + "---|" * (len(cols) + 1)]
    digits = 3 if setting == "points" else 2
    for label, values in PAPER[setting]:
        lines.append(f"| *{label}* | " + " | ".join(_fmt(values.get(k), digits) for k, _, _, _ in cols) + " | |")
    for label, values, note in _rows_of(metrics, setting):
        cells = ["-" if values is None or values.get(k) is None else _fmt(values[k] * PAPER_SCALE[s], digits)
                 for k, s, _, _ in cols]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {note} |")
    return "\n".join(lines)


def report_markdown(metrics: dict, records: dict | None = None) -> str:
    parts = [f"# Evaluation of `{metrics['run']}`", "",
             f"Data `{metrics['data']}`, {metrics['split']} split: {metrics['models']} models; "
             f"{metrics['candidates']} candidates per input, {metrics['steps']} sampling steps, guidance "
             f"{metrics.get('guidance', 1.0):g}, "
             f"{metrics['points_per_shape']:,} surface points per shape for the conditioned metrics, seed "
             f"{metrics['seed']}. {metrics['seconds']:.0f} s in all.", "",
             "Paper rows are the paper's printed figures (DeepCAD/ABC test sets, full-size models); this run's "
             "rows are measured here, scaled the same way (`eval.metrics.PAPER_SCALE`). Means are over the "
             "scored pairs: a prediction with no valid candidate is left out and counted in the last column, "
             "as the paper excludes invalid outputs.", ""]
    for setting in ("image", "points", "unconditional"):
        if setting not in metrics and not any(setting in b for b in metrics.get("baselines", {}).values()):
            continue
        parts += [f"## {TITLES[setting]}", "", setting_table(metrics, setting), ""]
        if setting == "image" and "image" in metrics:
            m = metrics["image"]
            parts += [f"Also measured (full model): Acc Err x10^3 {_fmt(_scaled(m, 'acc_err'))}, Comp Err x10^3 "
                      f"{_fmt(_scaled(m, 'comp_err'))}, primitive precision {_fmt(m.get('precision'), 3)} / recall "
                      f"{_fmt(m.get('recall'), 3)}; median CD x10^2 {_fmt(_scaled(m['median'], 'cd'))}.", ""]
        if setting == "unconditional" and "unconditional" in metrics:
            m = metrics["unconditional"]
            parts += [f"Token-sequence novelty {_fmt(100 * m['novelty_tokens'], 1)}% and uniqueness "
                      f"{_fmt(100 * m['uniqueness_tokens'], 1)}% (full model). MMD/COV/JSD: "
                      f"{m.get('repeats', '-')} draws of {m.get('subset_size', '-')} of the "
                      f"{m.get('reference_shapes', '-')} held-out shapes against up to 3x as many valid samples.", ""]
    parts += intervals_section(metrics)
    parts += family_section(records or {})
    parts += ["## How each figure is computed", "",
              "- CD: unsquared Chamfer distance, the sum of the two mean nearest distances, between 10,000 points "
              "sampled on each surface, both shapes normalised (box centred, largest half-extent 0.75).",
              "- HF: share of the predicted solid's faces with an edge no other face shares. Only candidates that "
              "pass BRepCheck are kept as predictions, so HF is 0 unless a valid solid has free edges; failures "
              "show in the scored count instead. Seg Acc: share of predicted points whose primitive type matches "
              "the nearest ground-truth point's.",
              "- Acc/Comp Err: the two one-way mean distances; precision/recall: faces matched one to one "
              "(same type, face-to-face Chamfer <= 0.1).",
              "- MMD/COV: squared Chamfer on 2,000 points per shape, clouds centred and scaled to max |coord| 1 "
              "(DeepCAD/BrepGen); JSD on the 28^3 grid; Novelty/Uniqueness by a geometric key of the solid "
              "(face counts by type, volume, box), IR the share of samples that give no valid solid.",
              "- Baselines: `img2cadseq/eval/baselines.py` says what each one is.",
              "", "Figures: `grid.png` (input, each method's reconstruction, ground truth), `distributions.png`.", ""]
    return "\n".join(parts)


VERDICTS = {"holds": "full model better", "reversed": "baseline better", "unresolved": "not resolved"}
GOALS = {"ir": ("at most", 0.10), "cov": ("at least", 0.50)}


def _interval(ci, key: str) -> str:
    return "-" if ci is None else f"[{_fmt(ci[0] * PAPER_SCALE[key])}, {_fmt(ci[1] * PAPER_SCALE[key])}]"


def _verdict_text(o: dict) -> str:
    method = o.get("method", "full")
    text = VERDICTS[o["verdict"]]
    return text if method == "full" else text.replace("full model", METHOD_LABELS[method].replace("this run: ", ""))


def intervals_section(metrics: dict) -> list[str]:
    """95% bootstrap intervals per method, the paired orderings, and the unconditional goals."""
    lines = []
    intervals = metrics.get("intervals") or {}
    for setting, per_method in intervals.items():
        keys = [k for k, _, _, _ in COLUMNS[setting]] + (["cd"] if setting == "points" else [])
        if not lines:
            lines += [f"## {LEVEL:.0%} intervals and orderings", "",
                      f"Intervals: percentile bootstrap of each mean over the scored models ({RESAMPLES} "
                      "resamples). An ordering compares the full model with a baseline model by model, over "
                      "the models both scored: it holds when the interval of the mean difference lies wholly "
                      "on the better side of 0.", ""]
        lines += [f"**{setting}** (scaled as the tables)", "",
                  "| method | " + " | ".join(k for k in keys) + " |", "|---|" + "---|" * len(keys)]
        for method, cis in per_method.items():
            label = METHOD_LABELS.get(method, method).replace("this run: ", "")
            lines.append(f"| {label} | " + " | ".join(_interval(cis.get(k), k) for k in keys) + " |")
        lines.append("")
    rows = metrics.get("orderings") or []
    if rows:
        lines += ["| setting | metric | full (or method) - baseline | models | mean difference | interval | ratio of means "
                  "| verdict |", "|---|---|---|---|---|---|---|---|"]
        for o in rows:
            k = o["metric"]
            mean = "-" if o["mean"] is None else _fmt(o["mean"] * PAPER_SCALE[k])
            ratio = "-" if o.get("ratio") is None else f"{o['ratio']:.2f}"
            pair = o["baseline"] if o.get("method", "full") == "full" else f"{o['method']} - {o['baseline']}"
            lines.append(f"| {o['setting']} | {k} ({o['better']} is better) | {pair} | {o['n']} | {mean} "
                         f"| {_interval(o['ci'], k)} | {ratio} "
                         f"| {_verdict_text(o)} |")
        lines.append("")
    u = metrics.get("unconditional")
    if u and u.get("samples"):
        ir_ci = u.get("ir_ci")
        goal_lines = []
        for key, (how, target) in GOALS.items():
            v = u.get(key)
            if v is None:
                continue
            ok = v <= target if how == "at most" else v >= target
            extra = f", interval [{100 * ir_ci[0]:.1f}, {100 * ir_ci[1]:.1f}]%" if key == "ir" and ir_ci else \
                f", +- {100 * u['std'][key]:.1f} over the draws" if key == "cov" and u.get("std") else ""
            goal_lines.append(f"- {key.upper()} {100 * v:.1f}%{extra}: goal {how} {100 * target:.0f}%, "
                              f"{'met' if ok else 'not met'}")
        if goal_lines:
            lines += ["**Unconditional goals** (full model)", "", *goal_lines, ""]
    return lines


FAMILY_METRICS = {"image": ("cd", "seg_acc"), "points": ("cd", "acc_err", "comp_err")}


def family_section(records: dict) -> list[str]:
    """Per generated-part family, each method's mean of the main metrics (models whose id
    is not a generated part's are left out; nothing when none is)."""
    lines = []
    for setting, keys in FAMILY_METRICS.items():
        table: dict = {}
        for r in records.get(setting, []):
            family = family_of(r["id"])
            if family is not None and "metrics" in r:
                table.setdefault(family, {}).setdefault(r["method"], []).append(r["metrics"])
        if not table:
            continue
        methods = list(dict.fromkeys(m for fam in table.values() for m in fam))
        if not lines:
            lines += ["## By part family", "", "Means over each family's scored models (count in brackets), "
                      "scaled as the tables.", ""]
        head = " | ".join(f"{m}: {k}" for m in methods for k in keys)
        lines += [f"**{setting}**", "", f"| family | {head} |", "|---|" + "---|" * (len(methods) * len(keys))]
        for family in sorted(table):
            cells = []
            for m in methods:
                rows = table[family].get(m, [])
                for k in keys:
                    cells.append(f"{_fmt(np.mean([x[k] for x in rows]) * PAPER_SCALE[k])} ({len(rows)})" if rows
                                 else "-")
            lines.append(f"| {family} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _scaled(values: dict, key: str):
    v = values.get(key)
    return None if v is None else v * PAPER_SCALE[key]


def grid_figure(records: list[dict], path: Path, size: int) -> bool:
    """Rows of input | each method's reconstruction (with its CD) | ground truth."""
    by_model: dict[str, dict] = {}
    for r in records:
        if r.get("input_image") is not None:  # the first models of the run carry renders
            by_model.setdefault(r["id"], {})[r["method"]] = r
    if not by_model:
        return False
    methods = ["full"] + [b for b in BASELINES if any(b in m for m in by_model.values())]
    rows = []
    for model_id, recs in by_model.items():
        first = recs["full"]
        tiles, labels = [first["input_image"]], [model_id[-21:]]
        for m in methods:
            r = recs.get(m, {})
            tiles.append(r.get("pred_image"))
            cd = r.get("metrics", {}).get("cd")
            labels.append(f"{m} " + ("failed" if cd is None else f"CD {100 * cd:.1f}"))
        tiles.append(first.get("truth_image"))
        labels.append("ground truth")
        rows.append(example_sheet(tiles, labels, size))
    sheet = Image.new("RGB", (rows[0].width, sum(r.height for r in rows)), "white")
    y = 0
    for r in rows:
        sheet.paste(r, (0, y))
        y += r.height
    sheet.save(path)
    return True


def distributions_figure(records: dict, nearest: dict, path: Path) -> bool:
    """Box plots of the per-model metrics per method, and the unconditional samples'
    distance to their nearest held-out shape."""
    matplotlib.use("Agg")
    panels = []
    for setting, key, title in (("image", "cd", "image: CD x10^2"), ("image", "seg_acc", "image: Seg Acc %"),
                                ("points", "acc_err", "points: Acc Err x10^3"),
                                ("points", "comp_err", "points: Comp Err x10^3")):
        data = {}
        for r in records.get(setting, []):
            if "metrics" in r:
                data.setdefault(r["method"], []).append(r["metrics"][key] * PAPER_SCALE[key])
        if data:
            panels.append((title, data))
    if nearest:
        panels.append(("unconditional: squared CD to nearest held-out x10^2",
                       {m: [100 * v for v in vals] for m, vals in nearest.items()}))
    if not panels:
        return False
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    for ax, (title, data) in zip(axes[0], panels):
        names = list(data)
        ax.boxplot([data[n] for n in names], showmeans=True)
        ax.set_xticks(range(1, len(names) + 1), [n.replace("_", "\n") for n in names], fontsize=8)
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def write_report(metrics: dict, records: dict, nearest: dict, out: Path, tile: int = 128) -> None:
    out = Path(out)
    (out / "report.md").write_text(report_markdown(metrics, records))
    grid_figure(records.get("image", []), out / "grid.png", tile)
    distributions_figure(records, nearest, out / "distributions.png")
