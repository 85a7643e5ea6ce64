"""The evaluation report (Markdown + PNG plots + results.json) and the model card."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from uwbposed import outputs

# ---- model card ------------------------------------------------------------------------------

INTENDED_USE = (
    "Recognising nine held body postures (standby, up, down, takeoff, land, left, right, forward, "
    "backward) from the ten distances between five DWM1001 UWB nodes worn on both wrists, both "
    "ankles and the belly (TIERS ToF firmware), to command a robot through uwbposed, with a human "
    "supervising and the debouncer and fail-safe of the daemon in the loop."
)
LIMITS = [
    "Trained on four wearers only; accuracy on a new wearer varies a lot between people "
    "(see the leave-one-wearer-out folds and the whole chain). Enroll each new wearer first "
    "(`uwbposed enroll`: 3 s of each posture, under a minute): the enrolled model is that "
    "wearer's own and is the one to fly with.",
    "A frame with a range under the model's body floors (`uwbposed.body_floor_m`: half the least "
    "training range of each pair that never comes close on a body) is not read: nodes off the body "
    "give no posture, and putting them on takes the stance anew.",
    "A model with a stance baseline (`feature_spec.baseline`) takes the wearer's stance from the "
    "first seconds of the stream (`baseline_s`; with none, the narrowest ankle range seen since it "
    "started): stand in standby (feet together) when the daemon starts or the nodes reconnect, "
    "for a few seconds, before any other posture (`uwbposed ctl arm` takes it anew). Its stance "
    "veto makes takeoff and land impossible while the ankles are wider apart than in standby: do "
    "them with the feet together. "
    "Its hands veto makes them impossible while the wrists are apart (wrist-wrist over the two "
    "wrist-belly ranges above a threshold fitted on the training wearers' own takeoff and land): "
    "do them with the hands together.",
    "Postures were held still while recording; transitions between postures are not in the data "
    "and are misclassified for a moment.",
    "The node ids and their placement must match the training (nodes 2,3 wrists; 4,5 ankles; 6 belly).",
    "Not a safety function: never the only barrier between a person and a moving robot.",
]


def headline_table(results: dict[str, Any], models: Sequence[str] | None = None) -> str:
    """Markdown table: model, per-fold accuracies, mean, worst, balanced accuracy."""
    lowo = results["lowo"]
    names = list(models) if models else list(lowo)
    wearers = results["meta"]["wearers"]
    head = "| model | " + " | ".join(wearers) + " | mean | worst | mean balanced acc. |"
    sep = "|---" * (len(wearers) + 4) + "|"
    rows = [head, sep]
    for m in names:
        if m not in lowo:
            continue
        r = lowo[m]
        folds = " | ".join(f"{r['fold_accuracy'].get(w, float('nan')):.3f}" for w in wearers)
        rows.append(
            f"| {m} | {folds} | **{r['mean_accuracy']:.3f}** | {r['worst_accuracy']:.3f} | "
            f"{r['mean_balanced_accuracy']:.3f} |"
        )
    return "\n".join(rows)


def _lat(r: dict[str, Any], a: str, b: str) -> str:
    x, y = r.get(a), r.get(b)
    return "–" if x is None else f"{x:.2f} / {y:.2f}"


CHAIN_HEAD = (
    "| {what} | wearer | state = truth ≥ 1.5 s in | frame acc. ≥ 1 s in | change → state median / p95 (s) | "
    "moves / takeoff-land median (s) | change → command median / p95 (s) | segments never entered | "
    "postures never entered | spurious takeoff/land | wrong postures entered |"
)


def chain_rows(name: str, per_wearer: dict[str, dict[str, Any]]) -> list[str]:
    """Rows of one variant (one per wearer and a summary): the whole chain's figures."""
    rows = []
    for i, (w, r) in enumerate(per_wearer.items()):
        never = ", ".join(r["never_entered"]) or "none"
        moves = "–" if r["move_latency_median_s"] is None else f"{r['move_latency_median_s']:.2f}"
        costly = "–" if r["costly_latency_median_s"] is None else f"{r['costly_latency_median_s']:.2f}"
        rows.append(
            f"| {name if i == 0 else ''} | {w} | {r['state_accuracy']:.3f} | {r['frame_accuracy']:.3f} | "
            f"{_lat(r, 'state_latency_median_s', 'state_latency_p95_s')} | {moves} / {costly} | "
            f"{_lat(r, 'command_latency_median_s', 'command_latency_p95_s')} | "
            f"{r['segments_missed']} of {r['segments']} | {never} | {r['spurious_costly']} | {r['wrong_entries']} |")
    vals = list(per_wearer.values())
    acc = [r["state_accuracy"] for r in vals]
    fr = [r["frame_accuracy"] for r in vals]
    rows.append(
        f"| | **mean / worst** | **{np.mean(acc):.3f} / {np.min(acc):.3f}** | "
        f"{np.mean(fr):.3f} / {np.min(fr):.3f} | | | | "
        f"{sum(r['segments_missed'] for r in vals)} of {sum(r['segments'] for r in vals)} | "
        f"{sum(len(r['never_entered']) for r in vals)} | {sum(r['spurious_costly'] for r in vals)} | "
        f"{sum(r['wrong_entries'] for r in vals)} |")
    return rows


def chain_markdown(results: dict[str, Any]) -> list[str]:
    """The whole-chain section: every chain model zero-shot with the default debouncer, ours with
    the shipped choice (fixed) and with its folds' own (nested) choices, the wearers enrolled."""
    ch = results.get("chain")
    if not ch:
        return []
    if "skipped" in ch:
        return ["## The whole chain", "", f"Not run: {ch['skipped']}.", ""]
    st = ch["setup"]
    sep = "|---" * 11 + "|"
    fixed = st["fixed_choice"]
    differing = {name: (sum(d["frames"] for d in per.values()), sum(d["commands"] for d in per.values()))
                 for name, per in ch.get("differing", {}).items()}
    agree = [n for n, (f, c) in differing.items() if f == 0 and c == 0]
    disagree = [f"{n} ({f} frames, {c} commands)" for n, (f, c) in differing.items() if f or c]
    md = [
        "## The whole chain: what a new wearer gets",
        "",
        f"Each left-out wearer's recordings as {st['orders']} logs of {st['repeats']} × 9 postures of "
        f"{st['seconds']:g} s in shuffled orders (standby first, no posture twice in a row; stretches from "
        f"{st['skip_s']:g} s into each recording), as the listener's lines with non-range lines mixed in, "
        "replayed flat out through the daemon (`Service`: parser, frame assembler, the fold's model "
        "exported to ONNX, debouncer, robot runner) to a console robot with the Tello's fail-safe (land after "
        "10 s of stall). State accuracy counts unsure as wrong. Latency: from the posture change in the log to "
        "the first frame in the right state, and to the first command of its action (standby's command is the "
        "same as unsure's, so it has none). Spurious takeoff/land: those commands (from the posture or the "
        "fail-safe's land) while another posture was shown.",
        "",
        "The same logs run offline (the chain's deterministic parts) gave the Service's labels, states and "
        f"commands for {', '.join(agree) or 'none'}"
        + (f"; not for {', '.join(disagree)}: ties of the neighbours' votes (two classes with as many), which "
           "onnxruntime breaks differently in the Service's chunks and in offline's one batch" if disagree else "")
        + ".",
        "",
        f"*defaults*: the default debouncer (`PostureConfig()`: {_posture_text(st['default_posture'])}) with the "
        "model's own threshold (`uwbposed.min_confidence`; 0.6 for a model without one). *ours, fixed*: each fold "
        f"refitted with the shipped choice (window {fixed['window']}, C {fixed['C']}, stance baseline "
        f"{'on' if fixed['stance'] else 'off'}, stance veto {_veto_text(fixed.get('veto'))}, hands veto "
        f"{'on, its threshold fitted per fold' if fixed.get('hands') else 'off'}, temperature "
        f"{fixed['temperature']}, threshold "
        f"{fixed['min_confidence']}) and the default debouncer; that choice and the defaults were made on all "
        "four wearers, so this row is fixed-choice (optimistic). *ours, nested*: each fold's model as it chose "
        "itself by leave-one-wearer-out on its three training wearers (window, C, stance baseline, stance veto, "
        "temperature, threshold; the hands veto's threshold fitted on them) with the debouncer it chose there: "
        "the honest estimate. *ours, fixed, standby misread as takeoff*: the same models on a wearer none of the "
        "recordings has, each left-out wearer's standby frames moved part of the way to their takeoff "
        "(`chain.misread_standby`) until their fold reads half of them as takeoff with no arming; the daemon "
        "arms them and calibrates its standby on their first standby (`uwbposed.stance`).",
        "",
        CHAIN_HEAD.format(what="model (zero-shot)"),
        sep,
    ]
    for name, v in ch["models"].items():
        md += chain_rows(name, v["runs"])
    if ch.get("enrolled"):
        md += [
            "",
            f"Enrolled: each wearer through `uwbposed enroll`'s method on the first {st['enroll_s']:g} s of each "
            "recording, the same logs (which start later in each recording); *defaults* as above, *nested* with "
            "the debouncer the wearer's ours fold chose:",
            "",
            CHAIN_HEAD.format(what="enrolled"),
            sep,
        ]
        md += chain_rows("defaults", {w: r["defaults"] for w, r in ch["enrolled"].items()})
        md += chain_rows("nested", {w: r["nested"] for w, r in ch["enrolled"].items()})
    thr = {m: v.get("min_confidence", {}) for m, v in ch["models"].items()}
    md += ["", "Thresholds carried by the fold models (none: 0.6): " + "; ".join(
        f"{m} " + ", ".join(f"{w} {'none' if t is None else t}" for w, t in per.items()) for m, per in thr.items())]
    nested = ch["models"].get("ours, nested", {}).get("posture", {})
    if nested:
        md += ["", "Debouncers the ours folds chose: " + "; ".join(
            f"{w} {_posture_text(p)}" for w, p in nested.items())]
    md.append("")
    return md


def _posture_text(p: dict[str, Any]) -> str:
    return (f"n {p['n']}, k {p['k']}, k_exit {p['k_exit']}, hold {p['hold_s']:g} s, takeoff/land hold "
            f"{p['long_hold_s']:g} s")


def _veto_text(veto: float | None) -> str:
    return "off" if veto is None else f"{veto:g} m"


def card_paths(model_path: Path) -> tuple[Path, Path]:
    """Where a model's card goes: ``<model>.json`` and ``<model>.md`` beside it."""
    return model_path.with_suffix(".json"), model_path.with_suffix(".md")


def write_model_card(model_path: Path, card: dict[str, Any], evaluation: dict[str, Any] | None = None, *,
                     force: bool = False) -> None:
    """``<model>.md`` and ``<model>.json`` beside the model (``force``: replace them)."""
    if evaluation is not None:
        card = card | {"evaluation": _evaluation_summary(evaluation)}
    json_path, md_path = card_paths(model_path)
    outputs.check(md_path, force)  # both refused before either is written
    outputs.write_text(json_path, json.dumps(card, indent=2, sort_keys=True) + "\n", force=force)
    lowo = card.get("lowo") or {}
    lines = [
        f"# Model card: `{card['model']}`",
        "",
        f"- **Estimator**: {card['estimator']}"
        + (f" (chosen: {json.dumps(card['params'])})" if card.get("params") else ""),
        f"- **Features**: `{json.dumps(card['feature_spec'], sort_keys=True)}`",
        f"- **Classes**: {', '.join(card['classes'])}",
        f"- **Nodes**: {', '.join(map(str, card['nodes']))}; pairs in this order: "
        + " ".join(f"({a},{b})" for a, b in card["pairs"]),
        f"- **Source**: {card['source']}",
        f"- **Paper**: {card['paper']}",
        f"- **Training wearers**: {', '.join(card['training_wearers'])} "
        f"({card['frames']} frames at 15 Hz, {card['training_rows']} training rows)",
        f"- **Created**: {card['created']} on {card['host']}; {card['size_bytes']} bytes"
        + (f", by `{card['command']}`" if card.get("command") else ""),
        "- **onnxruntime vs scikit-learn label agreement**: "
        + ", ".join(f"{k} {v:.3%}" for k, v in card["onnx_agreement"].items()),
        f"- **Latency** (onnxruntime, one frame, 1 thread): median {card['latency_us']['median']} µs, "
        f"p99 {card['latency_us']['p99']} µs over {card['latency_us']['frames']} frames",
        "",
        "## Intended use",
        "",
        INTENDED_USE,
        "",
        "## Leave-one-wearer-out accuracy of this recipe",
        "",
    ]
    if lowo:
        folds = lowo["fold_accuracy"]
        lines += [
            "Trained on three wearers, tested on the fourth (frame accuracy):",
            "",
            "| " + " | ".join(folds) + " | mean | worst |",
            "|---" * (len(folds) + 2) + "|",
            "| "
            + " | ".join(f"{v:.3f}" for v in folds.values())
            + f" | **{lowo['mean_accuracy']:.3f}** | {lowo['worst_accuracy']:.3f} |",
            "",
        ]
        if lowo.get("per_class"):
            lines += [
                "| class | F1 | recall |",
                "|---|---|---|",
                *[f"| {c} | {v['f1']:.3f} | {v['recall']:.3f} |" for c, v in lowo["per_class"].items()],
                "",
            ]
    else:
        few = len(card.get("training_wearers") or []) < 2
        lines += [f"Not measured ({'fewer than two wearers' if few else 'trained with --no-lowo'}).", ""]
    if evaluation is not None:
        ev = card["evaluation"]
        lines += [
            "## Benchmark (`uwbposed evaluate`)",
            "",
            f"Command: `{ev.get('command', '')}`",
            "",
            ev["table"],
            "",
            *[f"- **{m}**: {d}" for m, d in ev.get("models", {}).items()],
            "",
            "Frame accuracy on each left-out wearer (trained on the other three). The full report "
            "(per-class figures, confusion matrices, noise, fewer nodes, latency) is `report.md` in the "
            "evaluate output folder; a copy of the one for this model is in `models/evaluation/`.",
            "",
        ]
        if ev.get("chain"):
            lines += [ev["chain"].replace("## The whole chain", "### The whole chain", 1), ""]
    lines += ["## Limits", "", *[f"- {x}" for x in LIMITS], ""]
    outputs.write_text(md_path, "\n".join(lines), force=force)


def _evaluation_summary(results: dict[str, Any]) -> dict[str, Any]:
    out = {
        "command": results["meta"].get("command", ""),
        "table": headline_table(results),
        "models": results["meta"].get("models", {}),
        "mean_accuracy": {m: r["mean_accuracy"] for m, r in results["lowo"].items()},
    }
    if results.get("chain") and "skipped" not in results["chain"]:
        out["chain"] = "\n".join(chain_markdown(results))
        out["chain_figures"] = {k: v for k, v in results["chain"].items() if k != "setup"}
    return out


# ---- evaluation report -----------------------------------------------------------------------


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig: Any, path: Path) -> None:
    """The figure as a PNG at ``path`` (its report's folder was checked: replaced if there)."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, dpi=110, format="png")
    outputs.write_bytes(path, buf.getvalue(), force=True)


def _save(fig: Any, out: Path, name: str) -> str:
    """Lay out, write as PNG, close; the file name is what the report links."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    _png(fig, out / name)
    plt.close(fig)
    return name


def plot_confusion(results: dict[str, Any], out: Path) -> list[str]:
    plt = _plt()
    classes = results["meta"]["classes"]
    files = []
    for m, r in results["lowo"].items():
        if "confusion" not in r:
            continue
        cm = np.asarray(r["confusion"], float)
        norm = cm / np.maximum(cm.sum(axis=1, keepdims=True), 1)
        fig, ax = plt.subplots(figsize=(6.4, 5.6))
        im = ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
        for i in range(len(classes)):
            for j in range(len(classes)):
                ax.text(
                    j,
                    i,
                    f"{norm[i, j]:.2f}",
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="white" if norm[i, j] > 0.6 else "black",
                )
        ax.set_xticks(range(len(classes)), classes, rotation=45, ha="right")
        ax.set_yticks(range(len(classes)), classes)
        ax.set_xlabel("predicted")
        ax.set_ylabel("true")
        ax.set_title(f"{m}: confusion summed over the leave-one-wearer-out folds (row-normalised)", fontsize=8)
        fig.colorbar(im, ax=ax, fraction=0.046)
        fig.tight_layout()
        name = f"confusion_{m}.png"
        _png(fig, out / name)
        plt.close(fig)
        files.append(name)
    return files


def plot_per_class(results: dict[str, Any], out: Path, metric: str) -> str:
    plt = _plt()
    classes = results["meta"]["classes"]
    names = [m for m, r in results["lowo"].items() if "per_class" in r]
    width = 0.8 / max(1, len(names))
    fig, ax = plt.subplots(figsize=(10, 4))
    for i, m in enumerate(names):
        vals = [results["lowo"][m]["per_class"][c][metric] for c in classes]
        ax.bar(np.arange(len(classes)) + i * width - 0.4 + width / 2, vals, width, label=m)
    ax.set_xticks(range(len(classes)), classes)
    ax.set_ylim(0, 1)
    ax.set_ylabel(metric)
    ax.set_title(f"per-class {metric}, pooled over the leave-one-wearer-out folds")
    ax.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    name = f"per_class_{metric}.png"
    _png(fig, out / name)
    plt.close(fig)
    return name


def plot_folds(results: dict[str, Any], out: Path) -> str:
    plt = _plt()
    wearers = results["meta"]["wearers"]
    names = list(results["lowo"])
    width = 0.8 / max(1, len(names))
    fig, ax = plt.subplots(figsize=(9, 4))
    for i, m in enumerate(names):
        vals = [results["lowo"][m]["fold_accuracy"][w] for w in wearers]
        ax.bar(np.arange(len(wearers)) + i * width - 0.4 + width / 2, vals, width, label=m)
    ax.set_xticks(range(len(wearers)), [f"test {w}" for w in wearers])
    ax.set_ylim(0, 1)
    ax.axhline(0.9, color="grey", lw=0.8, ls="--")
    ax.set_ylabel("accuracy")
    ax.set_title("accuracy on each left-out wearer")
    ax.legend(fontsize=7, ncol=4)
    return _save(fig, out, "folds.png")


def plot_elbow(results: dict[str, Any], out: Path) -> str | None:
    """The KNN inner-fold error against k for every outer fold, with the chosen k marked."""
    folds = results["lowo"].get("knn", {}).get("folds", [])
    curves = [(f["wearer"], f["params"].get("tuning", {})) for f in folds]
    curves = [(w, t) for w, t in curves if t.get("ks")]
    if not curves:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for w, t in curves:
        (line,) = ax.plot(t["ks"], t["inner_error"], marker=".", label=f"outer fold: test {w}")
        k = t["chosen_k"]
        ax.plot([k], [t["inner_error"][t["ks"].index(k)]], "o", ms=10, mfc="none", color=line.get_color())
    ax.set_xscale("log")
    ax.set_xlabel("k")
    ax.set_ylabel("inner-fold error")
    ax.set_title("KNN (Manhattan): elbow of the inner leave-one-wearer-out error (circled: chosen k)", fontsize=8)
    ax.legend(fontsize=7)
    return _save(fig, out, "knn_elbow.png")


def plot_noise(results: dict[str, Any], out: Path) -> str:
    plt = _plt()
    noise = results["noise"]
    modes = noise["modes"]
    fig, axes = plt.subplots(1, len(modes), figsize=(4 * len(modes), 3.6), sharey=True)
    for ax, mode in zip(np.atleast_1d(axes), modes, strict=True):
        for m, per_mode in noise["results"].items():
            lv = noise["levels_cm"]
            ax.plot(lv, [per_mode[mode][str(x)]["mean"] for x in lv], marker="o", label=m)
        ax.set_title(f"noise on {mode}")
        ax.set_xlabel("uniform noise amplitude (cm)")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("mean LOWO accuracy")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    return _save(fig, out, "noise.png")


def plot_ablation(results: dict[str, Any], out: Path) -> str:
    plt = _plt()
    abl = results["ablation"]
    names = list(abl)
    sizes = list(next(iter(abl.values())).keys())
    grid = np.array([[abl[m][s]["mean"] or np.nan for s in sizes] for m in names], float)
    fig, ax = plt.subplots(figsize=(1.4 * len(sizes) + 2, 0.6 * len(names) + 1.6))
    im = ax.imshow(grid, cmap="viridis", vmin=0, vmax=1, aspect="auto")
    for i in range(len(names)):
        for j in range(len(sizes)):
            ax.text(
                j,
                i,
                f"{grid[i, j]:.3f}",
                ha="center",
                va="center",
                color="black" if grid[i, j] > 0.6 else "white",
            )
    ax.set_xticks(range(len(sizes)), [f"{s} nodes" for s in sizes])
    ax.set_yticks(range(len(names)), names)
    ax.set_title("mean LOWO accuracy, averaged over node subsets", fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046)
    return _save(fig, out, "ablation.png")


def plot_latency(results: dict[str, Any], out: Path) -> str:
    plt = _plt()
    lat = results["latency"]
    data, labels = [], []
    for m, r in lat.items():
        data += [r["samples_us"]["sklearn"], r["samples_us"]["onnx"]]
        labels += [f"{m}\nsklearn", f"{m}\nonnx"]
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(data)), 4))
    ax.boxplot(data, showfliers=False)
    ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=7)
    ax.set_yscale("log")
    ax.set_ylabel("µs per frame (one frame per call)")
    ax.axhline(50, color="grey", lw=0.8, ls="--")
    ax.set_title("prediction latency per frame: scikit-learn predict vs onnxruntime")
    return _save(fig, out, "latency.png")


def write_report(results: dict[str, Any], out_dir: str | Path, *, force: bool = False) -> Path:
    """results.json, the PNG plots and report.md into ``out_dir``; a folder that holds a report
    already is refused without ``force`` (OutputError) before anything is written."""
    out = Path(out_dir)
    for name in ("report.md", "results.json"):
        outputs.check(out / name, force)
    out.mkdir(parents=True, exist_ok=True)
    outputs.write_text(out / "results.json", json.dumps(results, indent=1, sort_keys=False) + "\n", force=True)
    meta = results["meta"]
    classes = meta["classes"]
    md = [
        "# uwbposed evaluation: leave one wearer out",
        "",
        f"Command: `{meta.get('command', '')}`",
        "",
        f"{meta['frames']} frames at {meta['rate_hz']:g} Hz of {len(meta['wearers'])} wearers "
        f"({', '.join(f'{w} {n}' for w, n in meta['frames_per_wearer'].items())}), nodes "
        f"{','.join(map(str, meta['nodes']))} ({len(meta['pairs'])} pairs), {len(classes)} postures. "
        f"Started {meta['started']}, took {meta.get('duration_s', 0):.0f} s"
        f"{' (--quick)' if meta['quick'] else ''}.",
        "",
        "Each fold trains on all wearers but one and tests on every frame of the one left out. "
        "Tuning happens on inner folds that leave one *training* wearer out.",
        "",
        "## Accuracy per left-out wearer",
        "",
        headline_table(results),
        "",
        *[f"- **{m}**: {d}" for m, d in meta["models"].items()],
        "",
        "![folds](folds.png)",
        "",
    ]
    chosen = []
    for m, r in results["lowo"].items():
        ps = [
            f"{f['wearer']}: " + json.dumps({k: v for k, v in f["params"].items() if k != "tuning"})
            for f in r["folds"]
            if f["params"]
        ]
        if ps:
            chosen.append(f"- {m}: " + "; ".join(ps))
    if chosen:
        md += ["Hyperparameters chosen per fold (inner folds by wearer):", "", *chosen, ""]
    elbow = plot_elbow(results, out)
    if elbow:
        md += [f"![KNN elbow]({elbow})", ""]
    md += [
        "## Per class (pooled over folds)",
        "",
        "| model | " + " | ".join(classes) + " |",
        "|---" * (len(classes) + 1) + "|",
    ]
    for m, r in results["lowo"].items():
        if "per_class" in r:
            md.append(f"| {m} F1 | " + " | ".join(f"{r['per_class'][c]['f1']:.2f}" for c in classes) + " |")
            md.append(f"| {m} recall | " + " | ".join(f"{r['per_class'][c]['recall']:.2f}" for c in classes) + " |")
    md += [
        "",
        "![per-class F1](" + plot_per_class(results, out, "f1") + ")",
        "![per-class recall](" + plot_per_class(results, out, "recall") + ")",
        "",
        "## Confusion matrices (summed over folds)",
        "",
    ]
    md += [f"![{f}]({f})" for f in plot_confusion(results, out)]
    plot_folds(results, out)
    md.append("")
    setup = results.get("experiment_setup", {})
    if "noise" in results:
        noise = results["noise"]
        md += [
            "## Noise (uniform, ± amplitude on every distance)",
            "",
            f"Mean leave-one-wearer-out accuracy; {setup.get('note', '')}.",
            "",
            "| model | noise on | " + " | ".join(f"{lv} cm" for lv in noise["levels_cm"]) + " |",
            "|---" * (len(noise["levels_cm"]) + 2) + "|",
        ]
        for m, per_mode in noise["results"].items():
            for mode in noise["modes"]:
                vals = [per_mode[mode][str(lv)]["mean"] for lv in noise["levels_cm"]]
                md.append(f"| {m} | {mode} | " + " | ".join("–" if v is None else f"{v:.3f}" for v in vals) + " |")
        md += ["", f"![noise]({plot_noise(results, out)})", ""]
    if "ablation" in results:
        abl = results["ablation"]
        sizes = list(next(iter(abl.values())).keys())
        md += [
            "## Fewer nodes",
            "",
            "Mean leave-one-wearer-out accuracy averaged over every subset of the body nodes of that "
            f"size; {setup.get('note', '')}.",
            "",
            "| model | " + " | ".join(f"{s} nodes" for s in sizes) + " |",
            "|---" * (len(sizes) + 1) + "|",
        ]
        for m, per in abl.items():
            md.append(
                f"| {m} | "
                + " | ".join("–" if per[s]["mean"] is None else f"{per[s]['mean']:.3f}" for s in sizes)
                + " |"
            )
        best = []
        for m, per in abl.items():
            for s in sizes:
                subs = {k: v["mean"] for k, v in per[s]["subsets"].items() if v["mean"] is not None}
                if len(subs) > 1:
                    k = max(subs, key=lambda x: subs[x])
                    best.append(f"{m} {s} nodes: best {k} ({subs[k]:.3f})")
        md += [
            "",
            f"![ablation]({plot_ablation(results, out)})",
            "",
            "Best subset per size: " + "; ".join(best),
            "",
        ]
    if "latency" in results:
        lat = results["latency"]
        md += [
            "## Latency per frame",
            "",
            "One frame per call, 1 thread (µs; median / p99). `stream` is the daemon's path "
            "(ModelStream.push: feature window + onnxruntime).",
            "",
            "| model | scikit-learn predict | onnxruntime | stream | onnx agreement |",
            "|---|---|---|---|---|",
        ]
        for m, r in lat.items():
            md.append(
                f"| {m} | {r['sklearn_us']['median']:.0f} / {r['sklearn_us']['p99']:.0f} | "
                f"{r['onnx_us']['median']:.1f} / {r['onnx_us']['p99']:.1f} | "
                f"{r['stream_us']['median']:.1f} / {r['stream_us']['p99']:.1f} | {r['onnx_agreement']:.4f} |"
            )
        md += ["", f"![latency]({plot_latency(results, out)})", ""]
    md += chain_markdown(results)
    md += ["Every figure is in `results.json`.", ""]
    return outputs.write_text(out / "report.md", "\n".join(md), force=True)
