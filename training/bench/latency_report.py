"""Aggregates and reports of the latency benchmark (latency.py): percentiles per case label, the
stage breakdown and how often each stage ran, `chosen` shares, ICP and the ratio, accuracy,
FLOPs and achieved GFLOP/s; latency.json / latency.md / latency.png, and the before / after
table of two runs. Times in ms, AR and shares printed x 100."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from .protocol import ADD_THRESHOLD, DEGRADED_MARGIN
from .report import pyplot, software_line
from .sweep import aggregate

# stage keys in pipeline order; keys not listed follow in the order they first appear
STAGE_ORDER = ("mesh_prepare", "mask_recentre", "crop_render", "network", "encoder", "iterations", "numpy", "recrop",
               "polish", "register", "multistart", "turn", "relocate", "total")
NETWORK_PARTS = ("encoder", "iterations")  # the graphs' own time, for the achieved GFLOP/s
METHODS = ("initial", "scflow2", "icp")


def percentiles(x: Sequence[float]) -> dict | None:
    """{n, p50, p90, p99, max, mean} of x (None when empty)."""
    if not len(x):
        return None
    x = np.asarray(x, np.float64)
    p50, p90, p99 = np.percentile(x, [50, 90, 99])
    return {"n": len(x), "p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(x.max()),
            "mean": float(x.mean())}


def _shares(values: Sequence[str]) -> dict[str, float]:
    return {v: values.count(v) / len(values) for v in dict.fromkeys(values)} if values else {}


def stage_keys(timings: Sequence[dict]) -> list[str]:
    seen = list(dict.fromkeys(k for t in timings for k in t))
    return [k for k in STAGE_ORDER if k in seen] + [k for k in seen if k not in STAGE_ORDER]


def stage_summary(timings: Sequence[dict]) -> dict[str, dict]:
    """Per key of timings_ms: p50 / p90 over the cases where it appears, and their share."""
    return {k: {"p50": float(np.median(v)), "p90": float(np.percentile(v, 90)), "share": len(v) / len(timings)}
            for k in stage_keys(timings) for v in [[t[k] for t in timings if k in t]]}


def case_flops(outcome: dict, costs: dict) -> float | None:
    """FLOPs of the graph runs of one refine: the counted rows x each graph's FLOPs, else (no
    counts) encoder + iterations x (iteration + pose head) when the encoder ran."""
    rows = outcome.get("graph_rows") or {}
    if rows:
        return float(sum(n * costs[g]["flops"] for g, n in rows.items() if g in costs))
    if "encoder" not in outcome["timings_ms"]:
        return 0.0
    return float(costs["encoder"]["flops"] + outcome["iterations"] * (costs["iteration"]["flops"] + costs["pose_head"]["flops"]))


def network_summary(outcomes: Sequence[dict], costs: dict) -> dict:
    """GFLOP per refine, iterations, the graphs' time and the achieved GFLOP/s (median over the
    cases where the network ran)."""
    flops = [case_flops(o, costs) for o in outcomes]
    net_ms = [sum(o["timings_ms"].get(k, 0.0) for k in NETWORK_PARTS) for o in outcomes]
    ran = [i for i, ms in enumerate(net_ms) if ms > 0 and flops[i]]
    rate = [flops[i] / (net_ms[i] * 1e6) for i in ran]
    return {"gflop_p50": float(np.median(flops)) / 1e9, "gflop_p90": float(np.percentile(flops, 90)) / 1e9,
            "iterations_p50": float(np.median([o["iterations"] for o in outcomes])),
            "network_ms_p50": float(np.median([net_ms[i] for i in ran])) if ran else 0.0,
            "gflops_p50": float(np.median(rate)) if rate else 0.0, "ran_share": len(ran) / len(outcomes)}


def accuracy_summary(recs: Sequence[dict], init: Sequence[dict]) -> dict:
    rows = [{**r, "time_s": 0.0} for r in recs]
    a = aggregate(rows, [{**r, "time_s": 0.0} for r in init])
    keep = ("ar", "add_recall", "median_rot_err_deg", "median_trans_err_mm", "improved", "degraded")
    return {k: a[k] for k in keep}


def summarise(records: Sequence[dict], costs: dict) -> dict:
    """records (latency.run_case) -> {label: aggregates}, labels in the order of the records."""
    out = {}
    for label in dict.fromkeys(r["label"] for r in records):
        rs = [r for r in records if r["label"] == label]
        warm, first = [r["scflow2"] for r in rs], [r["first"] for r in rs]
        a = {"scflow2": percentiles([o["ms"] for o in warm]),
             "first": {**percentiles([o["ms"] for o in first]), "prepare_ms_p50": float(np.median([o["prepare_ms"] for o in first]))},
             "stages": stage_summary([o["timings_ms"] for o in warm]),
             "first_stages": stage_summary([o["timings_ms"] for o in first]),
             "chosen": _shares([o["chosen"] for o in warm]), "first_chosen": _shares([o["chosen"] for o in first]),
             "status": _shares([o["status"] for o in warm]), "network": network_summary(warm, costs),
             "budget_skipped": {k: sum(k in o.get("budget_skipped", ()) for o in warm) / len(warm)
                                for k in dict.fromkeys(k for o in warm for k in o.get("budget_skipped", ()))}}
        if all("icp" in r for r in rs):
            a["icp"] = percentiles([r["icp"]["ms"] for r in rs])
            a["ratio_p50"] = a["scflow2"]["p50"] / a["icp"]["p50"]
        init = [r["initial"]["accuracy"] for r in rs]
        a["accuracy"] = {m: accuracy_summary([r[m]["accuracy"] for r in rs], init) for m in METHODS if m in rs[0]}
        out[label] = a
    return out


# ---------------------------------------------------------------- markdown


def _f(x: float | None, d: int = 0) -> str:
    return "-" if x is None else f"{x:.{d}f}"


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def _by_label(agg: dict, rows: Sequence[str], cell) -> list[list[str]]:
    return [[k] + [cell(a, k) for a in agg.values()] for k in rows]


def _time_lines(meta: dict, agg: dict) -> list[str]:
    """The header, the refine-time table and the ICP table."""
    lines = ["# Latency of PoseRefiner.refine (640x480 synthetic RGB-D, novel meshes)", "",
             f"Command: `{meta['command']}`  ",
             f"Date: {meta['date']}; model: `{meta['model']}`; onnxruntime threads: {meta['threads']}; n = {meta['n']} "
             f"a level, {meta['paper_n']} paper jitter; seed {meta['seed']}; repeats {meta['repeats']}; meshes: "
             f"{meta['meshes']} ({meta['meshes_warmed']} in these frames, each prepared and refined once before timing); "
             f"wall time {meta['wall_s']:.0f} s; peak memory {meta['peak_rss_mib']:.0f} MiB; "
             f"numpy float32 matmul peak {meta['numpy_peak_gflops']:.1f} GFLOP/s.{software_line(meta)}", "",
             *([f"In the same run, alternating case by case with `{meta['paired_with']['model']}` "
                "(latency_compare.md).", ""] if meta.get("paired_with") else []),
             "Warm refine: the wall time of `refine` on a mesh already prepared and refined once. First refine: "
             "the first `refine` of a newly built `PreparedMesh` (its build and `PoseRefiner.prepare_mesh`, which builds what refine needs, timed apart as `prepare`).", "",
             "## Refine time (ms)", ""]
    lines += _table(["cases", "n", "p50", "p90", "p99", "max", "first p50", "first p90", "first max", "prepare p50"],
                    [[k, str(a["scflow2"]["n"]), *(_f(a["scflow2"][q]) for q in ("p50", "p90", "p99", "max")),
                      *(_f(a["first"][q]) for q in ("p50", "p90", "max")), _f(a["first"]["prepare_ms_p50"], 1)]
                     for k, a in agg.items()])
    lines += ["", "## Open3D ICP on the same cases (ms)", ""]
    if meta.get("icp_skipped"):
        return lines + [f"Skipped: {meta['icp_skipped']}."]
    lines += ["Point-to-plane, Tukey kernel (`bench/methods.py` IcpMethod), from the same starts, timed in the same run.", ""]
    return lines + _table(["cases", "ICP p50", "ICP p90", "ICP max", "scflow2 p50", "scflow2 / ICP (p50)"],
                          [[k, *(_f(a["icp"][q]) for q in ("p50", "p90", "max")), _f(a["scflow2"]["p50"]),
                            f"{a['ratio_p50']:.2f}"] for k, a in agg.items() if "icp" in a])


def _accuracy_lines(agg: dict) -> list[str]:
    methods = [m for m in METHODS if all(m in a["accuracy"] for a in agg.values())]
    refined = [m for m in methods if m != "initial"]
    head = (["cases"] + [f"ADD(-S) < {ADD_THRESHOLD} d {m}" for m in methods] + [f"BOP AR {m}" for m in methods]
            + [f"made worse {m}" for m in refined])
    rows = [[k] + [_pct(a["accuracy"][m][q]) for q, ms in (("add_recall", methods), ("ar", methods), ("degraded", refined))
                   for m in ms] for k, a in agg.items()]
    return ["", f"## Accuracy on the same cases (x 100; made worse: MSSD grew by > {DEGRADED_MARGIN} d)", ""] + _table(head, rows)


def _stage_lines(agg: dict) -> list[str]:
    """Stage breakdowns (warm and first refine), how often each stage ran, `chosen` shares."""
    labels = list(agg)
    keys = stage_keys([{k: 0 for k in a["stages"]} for a in agg.values()])
    lines = ["", "## Stage breakdown of the warm refine: median (p90) ms over the cases where the stage ran", "",
             "`encoder`, `iterations` (iteration + pose-head graphs) and `numpy` are parts of `network`, and of "
             "`multistart` / `relocate` when they run the network (summed over every network run of the call); "
             "`total` is the whole call.", ""]
    lines += _table(["stage"] + labels, _by_label(agg, keys, lambda a, k: (
        f"{a['stages'][k]['p50']:.1f} ({a['stages'][k]['p90']:.1f})" if k in a["stages"] else "-")))
    lines += ["", "## How often each stage ran (% of cases where its key appears): warm refine", ""]
    skipped = list(dict.fromkeys(k for a in agg.values() for k in a.get("budget_skipped", {})))
    lines += _table(["stage"] + labels, _by_label(agg, keys, lambda a, k: _pct(a["stages"].get(k, {}).get("share", 0.0)))
                    + [[f"{k}: skipped by the time budget"] + [_pct(a.get("budget_skipped", {}).get(k, 0.0)) for a in agg.values()]
                       for k in skipped])
    first_keys = stage_keys([{k: 0 for k in a["first_stages"]} for a in agg.values()])
    lines += ["", "## Stage breakdown of the first refine: median ms (% of cases where it ran)", ""]
    lines += _table(["stage"] + labels, _by_label(agg, first_keys, lambda a, k: (
        f"{a['first_stages'][k]['p50']:.1f} ({_pct(a['first_stages'][k]['share'])})" if k in a["first_stages"] else "-")))
    chosen = list(dict.fromkeys(c for a in agg.values() for c in list(a["chosen"]) + list(a["first_chosen"])))
    lines += ["", "## `chosen` of the returned pose (% of cases): warm refine (first refine)", ""]
    return lines + _table(["chosen"] + labels, _by_label(agg, chosen, lambda a, c: (
        f"{_pct(a['chosen'].get(c, 0.0))} ({_pct(a['first_chosen'].get(c, 0.0))})")))


def _flops_lines(agg: dict, costs: dict, peak: float) -> list[str]:
    lines = ["", "## Arithmetic: the graphs' FLOPs and the achieved rate", "",
             "FLOPs at batch 1 (`bench/flops.py`: 2 x the multiply-adds of Conv / ConvTranspose / MatMul / Gemm / Einsum, "
             "GridSample 8 a sample; elementwise ops not counted):", ""]
    lines += _table(["graph", "file", "MFLOP", "by op (MFLOP)"],
                    [[g, c["file"], f"{c['flops'] / 1e6:.1f}", ", ".join(f"{k} {v / 1e6:.1f}" for k, v in c["by_op"].items())]
                     for g, c in costs.items()])
    lines += ["", "Per warm refine: every graph run counted (batch rows x the graph's FLOPs: the network and any rescue "
              "that runs it); GFLOP/s = those FLOPs / (encoder + iterations time), median over the cases where the "
              f"network ran; against the numpy float32 matmul peak of {peak:.1f} GFLOP/s.", ""]
    return lines + _table(["cases", "network ran %", "iterations p50", "GFLOP p50", "GFLOP p90", "graphs ms p50",
                           "GFLOP/s p50", "% of matmul peak"],
                          [[k, _pct(n["ran_share"]), _f(n["iterations_p50"]), f"{n['gflop_p50']:.2f}", f"{n['gflop_p90']:.2f}",
                            _f(n["network_ms_p50"], 1), _f(n["gflops_p50"], 1), _pct(n["gflops_p50"] / peak if peak else None)]
                           for k, a in agg.items() for n in [a["network"]]])


def markdown(data: dict, image: str | None = "latency.png") -> str:
    """latency.md: times, ICP, accuracy, stages, chosen, FLOPs (and the plot `image`)."""
    meta, agg = data["meta"], data["aggregates"]
    lines = (_time_lines(meta, agg) + _accuracy_lines(agg) + _stage_lines(agg)
             + _flops_lines(agg, data["graphs"], meta["numpy_peak_gflops"]))
    lines += ["", f"![latency]({image})", ""] if image else [""]
    return "\n".join(lines)


def plot(path: Path, data: dict) -> None:
    """Per case label: boxes (whiskers p10-p90, fliers beyond) of warm scflow2, its first refine and ICP."""
    plt = pyplot()
    agg_labels = list(data["aggregates"])
    recs = data["records"]
    series = [("scflow2", lambda r: r["scflow2"]["ms"], "tab:green"), ("first refine", lambda r: r["first"]["ms"], "tab:olive")]
    if all("icp" in r for r in recs):
        series.append(("Open3D ICP", lambda r: r["icp"]["ms"], "tab:gray"))
    fig, ax = plt.subplots(figsize=(max(6, 1.8 * len(agg_labels)), 4.2))
    w = 0.8 / len(series)
    for j, (name, get, color) in enumerate(series):
        vals = [[get(r) for r in recs if r["label"] == k] for k in agg_labels]
        pos = [i + (j - (len(series) - 1) / 2) * w for i in range(len(agg_labels))]
        bp = ax.boxplot(vals, positions=pos, widths=w * 0.9, whis=(10, 90), patch_artist=True, manage_ticks=False,
                        medianprops={"color": "black"})
        for b in bp["boxes"]:
            b.set_facecolor(color)
        ax.plot([], [], color=color, lw=6, label=name)
    ax.set_xticks(range(len(agg_labels)), ["paper jitter" if k == "paper" else k for k in agg_labels])
    ax.set_yscale("log")
    ax.set_ylabel("ms per refine (log)")
    ax.set_title(f"refine wall time, n = {data['meta']['n']} a level\n(box: quartiles, line: median, whiskers: p10-p90)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def write_report(out: Path, data: dict, stem: str = "latency", plot_it: bool = True) -> str:
    """STEM.json, STEM.md and (plot_it) STEM.png into out -> the markdown."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.json").write_text(json.dumps(data, indent=1, default=_json_default))
    md = markdown(data, f"{stem}.png" if plot_it else None)
    (out / f"{stem}.md").write_text(md)
    if plot_it:
        plot(out / f"{stem}.png", data)
    return md


def write_compare(out: Path, md: str) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "latency_compare.md").write_text(md)


# ---------------------------------------------------------------- before / after


def _paired_lines(before: Sequence[dict], after: Sequence[dict]) -> list[str]:
    """Per case label, the median and quartiles of each case's after / before time (the same
    cases in the same order) for the refine and its network iterations."""
    rows = []
    for label in dict.fromkeys(r["label"] for r in after):
        pairs = [(a["scflow2"], b["scflow2"]) for a, b in zip(after, before) if a["label"] == label == b["label"]]
        q = np.percentile([a["ms"] / b["ms"] for a, b in pairs], [25, 50, 75])
        its = [a["timings_ms"]["iterations"] / b["timings_ms"]["iterations"] for a, b in pairs
               if a["timings_ms"].get("iterations") and b["timings_ms"].get("iterations")]
        qi = np.percentile(its, [25, 50, 75]) if its else None
        rows.append([label, str(len(pairs)), f"{q[1]:.3f}", f"{q[0]:.3f}-{q[2]:.3f}",
                     f"{qi[1]:.3f}" if qi is not None else "-", f"{qi[0]:.3f}-{qi[2]:.3f}" if qi is not None else "-"])
    return ["Per case, after / before (the two times of the same case):", ""] + _table(
        ["cases", "n", "refine median", "refine quartiles", "iterations median", "iterations quartiles"], rows)


def compare_markdown(before: dict, after: dict, name_before: str = "before", name_after: str = "after") -> str:
    """A before / after table of two latency.json: per case label present in both, p50 / p90 /
    max and the first refine's p50 (ms), the ICP ratio, ADD(-S) and BOP AR (x 100)."""
    mb, ma = before["meta"], after["meta"]
    paired = (bool(mb.get("paired_with")) and mb["date"] == ma["date"]
              and mb["paired_with"] == {"model": ma["model"], "config": ma.get("config")})
    lines = ["# Latency before / after", "", f"Before: `{name_before}` ({mb['date']}, model `{mb['model']}`): `{mb['command']}`  ",
             f"After: `{name_after}` ({ma['date']}, model `{ma['model']}`): `{ma['command']}`", ""]
    same = [k for k in ("n", "paper_n", "seed", "levels") + (() if paired else ("model",)) if mb.get(k) != ma.get(k)]
    if same:
        lines += [f"**Not the same cases**: {', '.join(f'{k} {mb.get(k)} vs {ma.get(k)}' for k in same)}.", ""]
    if paired:
        lines += ["One run: the two refined every case alternately (who went first alternating case by case), so "
                  "their timings compare directly.", ""]
        diff = {k: (v, ma["config"].get(k)) for k, v in (mb.get("config") or {}).items() if ma["config"].get(k) != v}
        if diff:
            lines += ["Settings that differ (before vs after): " + ", ".join(f"`{k}` {b} vs {a}" for k, (b, a) in diff.items()) + ".", ""]
    else:
        lines += [f"Two runs: timings compare only on the same idle machine (numpy matmul peak {mb['numpy_peak_gflops']:.1f} "
                  f"vs {ma['numpy_peak_gflops']:.1f} GFLOP/s).", ""]
    rows = []
    for k in [k for k in before["aggregates"] if k in after["aggregates"]]:
        b, a = before["aggregates"][k], after["aggregates"][k]
        cells = [k]
        for q in ("p50", "p90", "max"):
            cells += [_f(b["scflow2"][q]), _f(a["scflow2"][q]), f"{100 * (a['scflow2'][q] / b['scflow2'][q] - 1):+.0f} %"]
        cells += [_f(b["first"]["p50"]), _f(a["first"]["p50"])]
        cells += [_f(b.get("ratio_p50"), 2), _f(a.get("ratio_p50"), 2)]
        for m in ("add_recall", "ar"):
            cells += [_pct(b["accuracy"]["scflow2"][m]), _pct(a["accuracy"]["scflow2"][m])]
        cells += [_pct(b["accuracy"]["scflow2"]["degraded"]), _pct(a["accuracy"]["scflow2"]["degraded"])]
        rows.append(cells)
    if paired:
        lines += _paired_lines(before["records"], after["records"]) + [""]
    head = ["cases"] + [f"{q} {w}" for q in ("p50", "p90", "max") for w in ("before", "after", "change")]
    head += ["first p50 before", "after", "/ ICP before", "after", "ADD(-S) before", "after", "AR before", "after",
             "made worse before", "after"]
    return "\n".join(lines + _table(head, rows)) + "\n"
