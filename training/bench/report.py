"""Reports of the benchmark: Markdown tables, JSON and PNG plots of the noise and iteration
sweeps, the before / after tables of a BOP results file, and the run facts in their headers
(command line, peak memory, CPU and library versions). AR and rates are printed x 100."""

from __future__ import annotations

import json
import platform
import resource
import shlex
from importlib import metadata
from pathlib import Path
from typing import Sequence

import numpy as np

from scflow2.refine.refiner import CHOSEN

from .protocol import LEVELS, LMO_SYMMETRIC, N_MODEL_POINTS, PAPER_INIT_AR, PAPER_REFINED_AR, PROTOCOL_CHECK_AR


def shown_path(path) -> str:
    """A path as a report shows it: relative to the repository when inside it."""
    try:
        return str(Path(path).resolve().relative_to(Path(__file__).resolve().parents[2]))
    except ValueError:
        return str(path)


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far (MiB, ru_maxrss)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


SOFTWARE = ("numpy", "onnxruntime", "opencv-python-headless", "embreex", "trimesh", "open3d")


def software() -> dict:
    """What a run's results depend on beside the code and model: the CPU and the versions of the
    libraries whose arithmetic they go through (another CPU or onnxruntime rounds differently, and a
    track on a knife's edge can be kept on one and lost on the other)."""
    cpu = next((line.split(":", 1)[1].strip() for line in _read("/proc/cpuinfo").splitlines()
                if line.startswith("model name")), platform.processor() or platform.machine())
    out = {"cpu": cpu, "python": platform.python_version()}
    for name in SOFTWARE:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def software_line(meta: dict, sep: str = " ") -> str:
    """sep + software() as a report's header shows it ("" for a run that did not record it)."""
    sw = meta.get("software")
    if not sw:
        return ""
    return sep + f"CPU: {sw['cpu']}; " + ", ".join(f"{k} {v}" for k, v in sw.items() if k != "cpu") + "."


def _read(path: str) -> str:
    try:
        return Path(path).read_text()
    except OSError:
        return ""


def command_line(prog: str, argv: Sequence[str]) -> str:
    """The command line as typed: the program words, then the quoted arguments."""
    return " ".join([prog, shlex.join(list(argv))]).strip()


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _aggregate_cells(a: dict) -> str:
    """The table cells of one aggregate, AR .. median time (without the outer bars)."""
    lo, hi = a["ar_ci95"]
    return (f"{_pct(a['ar'])} | {_pct(lo)}-{_pct(hi)} | {_pct(a['ar_vsd'])} | {_pct(a['ar_mssd'])} | "
            f"{_pct(a['ar_mspd'])} | {_pct(a['add_recall'])} | {a['median_rot_err_deg']:.2f} | "
            f"{a['median_trans_err_mm']:.1f} | {_pct(a.get('improved', 0))} | {_pct(a.get('degraded', 0))} | "
            f"{a['median_time_ms']:.0f}")


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _header(meta: dict) -> str:
    return (f"Command: `{meta['command']}`  \n"
            f"Date: {meta['date']}; model: `{meta['model']}` (iterations: {meta['iterations']}); "
            f"n = {meta['n']} per level; seed {meta['seed']}; meshes: {meta['meshes']}; "
            f"wall time {meta['wall_s']:.0f} s; peak memory {meta['peak_rss_mib']:.0f} MiB (ru_maxrss)"
            + software_line(meta, "  \n"))


def sanity_lines(agg_initial: dict) -> list[str]:
    """The 'initial' row next to the paper's Initialization row (and EVALUATION.md's check)."""
    levels = [L for L in LEVELS if str(L) in agg_initial]
    lines = ["| | " + " | ".join(f"L{L}" for L in levels) + " |", "|---|" + "---|" * len(levels)]
    lines.append("| initial (this run) | " + " | ".join(_pct(agg_initial[str(L)]["ar"]) for L in levels) + " |")
    lines.append("| paper Initialization (YCB-V) | " + " | ".join(f"{PAPER_INIT_AR[L]:.1f}" for L in levels) + " |")
    lines.append("| difference | " + " | ".join(f"{100 * agg_initial[str(L)]['ar'] - PAPER_INIT_AR[L]:+.1f}" for L in levels) + " |")
    lines.append("| EVALUATION.md check (YCB-V-like synthetic) | " + " | ".join(f"{PROTOCOL_CHECK_AR[L]:.1f}" for L in levels) + " |")
    return lines


def _symmetry_note(meta: dict) -> str:
    if meta.get("symmetries", "identity only") == "identity only":
        return "no symmetries (identity only) for these meshes."
    return (f"symmetries found per mesh by aligning it with itself (`bench/symmetry.py`: rotations that keep "
            f"the surface within 2 % of the diameter; shape only, the refiner is not given the frames' random "
            f"textures): {meta.get('symmetric_instances', '?')} of {meta['n']} instances are symmetric, and "
            f"ADD(-S) is ADD-S for them.")


def write_sweep_report(out: Path, res: dict, meta: dict) -> None:
    """noise_sweep.md / .json / .png."""
    out = Path(out)
    agg = res["aggregates"]
    levels = meta["levels"]
    lines = ["# Noise-level sweep (BOP AR x 100, synthetic 640x480 RGB-D, novel meshes)", "", _header(meta), ""]
    lines += ["| method | " + " | ".join(f"L{L}" for L in levels) + " |", "|---|" + "---|" * len(levels)]
    for m in agg:
        lines.append(f"| {m} | " + " | ".join(_pct(agg[m][str(L)]["ar"]) for L in levels) + " |")
    lines.append("| *paper refined (real YCB-V)* | " + " | ".join(
        f"*{PAPER_REFINED_AR[L]:.1f}*" if L in PAPER_REFINED_AR else "" for L in levels) + " |")
    if "initial" in agg:
        lines += ["", "Sanity check: the 'initial' row against the paper's Initialization row "
                  "(same protocol; our meshes, sizes and distances differ from YCB-V, and n is small, so a few points "
                  "of difference are expected — see the 95 % bootstrap intervals below):", ""]
        lines += sanity_lines(agg["initial"])
    lines += ["", "All aggregates per (method, level): AR and its components x 100 with a 95 % bootstrap interval "
              "of AR; ADD(-S) < 0.1 d recall (%); median rotation (deg) / translation (mm) error; improved = MSSD "
              "smaller than the initial pose's, degraded = MSSD grew by more than 0.05 d (%); median wall time "
              "per pose (ms); failures = calls that raised (counted as returning the initial pose).", ""]
    lines += ["| method | level | AR | AR 95% CI | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S)<0.1d | med rot (deg) | "
              "med trans (mm) | improved | degraded | time (ms) | failures |", "|---|" + "---|" * 13]
    for m in agg:
        for L in levels:
            a = agg[m][str(L)]
            lines.append(f"| {m} | {L} | {_aggregate_cells(a)} | {a['failures']} |")
    lines += ["", "Notes: L = initial error of exactly L deg and L mm (EVALUATION.md protocol; inputs in "
              "`init_LXX.csv`, outputs in `estimates/`). VSD: renders through integer pixel centres (the BOP "
              "toolkit samples at +0.5 px; ~0.002 difference), test depth = the frame's noisy sensor depth, "
              "delta 15 mm, tau 0.05-0.5 d. MSSD / MSPD / ADD on "
              f"{N_MODEL_POINTS} points uniform on the surface; " + _symmetry_note(meta) + " "
              "Times are wall-clock, of one process on the machine that ran the command."]
    for name, per_level in res.get("selection", {}).items():
        lines += ["", f"Which pose `{name}` returned (share of instances) and how often the divergence guard fired:", "",
                  "| level | " + " | ".join(CHOSEN) + " | guard fired |", "|---|" + "---|" * (len(CHOSEN) + 1)]
        for L, r in per_level.items():
            lines.append(f"| {L} | " + " | ".join(f"{r.get(k, 0.0):.2f}" for k in CHOSEN) + f" | {r['guard']:.2f} |")
    if meta.get("skipped"):
        lines += ["", f"Skipped rows: {meta['skipped']}"]
    (out / "noise_sweep.md").write_text("\n".join(lines) + "\n")
    (out / "noise_sweep.json").write_text(json.dumps({"meta": meta, "paper_init_ar": PAPER_INIT_AR,
                                                       "paper_refined_ar": PAPER_REFINED_AR, **res}, indent=1))
    _plot_sweep(out / "noise_sweep.png", agg, levels, meta)


def _plot_sweep(path: Path, agg: dict, levels: Sequence[float], meta: dict) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for m in agg:
        y = [100 * agg[m][str(L)]["ar"] for L in levels]
        lo = [100 * agg[m][str(L)]["ar_ci95"][0] for L in levels]
        hi = [100 * agg[m][str(L)]["ar_ci95"][1] for L in levels]
        (line,) = ax.plot(levels, y, marker="o", label=m)
        ax.fill_between(levels, lo, hi, color=line.get_color(), alpha=0.12)
    pl = [L for L in levels if L in PAPER_INIT_AR]
    ax.plot(pl, [PAPER_INIT_AR[L] for L in pl], "k--", lw=1, label="paper init (YCB-V)")
    ax.plot(pl, [PAPER_REFINED_AR[L] for L in pl], "k:", lw=1, label="paper refined (YCB-V)")
    ax.set_xlabel("noise level L (deg and mm)")
    ax.set_ylabel("BOP AR (x100)")
    ax.set_ylim(0, 100)
    ax.set_title(f"Noise sweep, n={meta['n']} per level")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_iteration_report(out: Path, res: dict, meta: dict) -> None:
    """iteration_sweep.md / .json / .png."""
    out = Path(out)
    rows = res["rows"]
    lines = [f"# scflow2 iteration sweep at L{res['level']} (BOP AR x 100)", "", _header(meta), "",
             "| iterations | AR | AR 95% CI | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S)<0.1d | med rot (deg) | med trans (mm) | "
             "improved | degraded | median time (ms) |", "|---|" + "---|" * 11]
    for k, a in rows.items():
        lines.append(f"| {'0 (initial)' if k == '0' else k} | {_aggregate_cells(a)} |")
    lines += ["", f"Inputs: the frames and initial poses of the noise sweep with the same --seed and meshes (identical to its "
              f"`init_L{int(res['level']):02d}.csv`). Iterations = 0 is the initial pose. Times are wall-clock per pose "
              "(refine() on the full frame, crop and render included)."]
    (out / "iteration_sweep.md").write_text("\n".join(lines) + "\n")
    (out / "iteration_sweep.json").write_text(json.dumps({"meta": meta, **res}, indent=1))
    _plot_iterations(out / "iteration_sweep.png", res, meta)


def _plot_iterations(path: Path, res: dict, meta: dict) -> None:
    plt = pyplot()
    rows = res["rows"]
    ks = [int(k) for k in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(ks, [100 * rows[str(k)]["ar"] for k in ks], "o-", label="AR")
    ax.set_xlabel("scflow2 iterations (0 = initial pose)")
    ax.set_ylabel("BOP AR (x100)")
    ax2 = ax.twinx()
    ax2.plot(ks, [rows[str(k)]["median_time_ms"] for k in ks], "s--", color="tab:red", label="median time")
    ax2.set_ylabel("median time per pose (ms)", color="tab:red")
    ax.set_title(f"Iteration sweep at L{res['level']}, n={meta['n']}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def bop_markdown(res: dict, lmo: bool = False) -> str:
    """The before / after Markdown tables of bench_bop."""
    b, a, meta = res["before"], res["after"], res["meta"]
    L = ["# BOP results file before / after scflow2 refinement", ""]
    if meta.get("command"):
        L.append(f"Command: `{meta['command']}`  ")
    L += [f"Dataset `{meta['dataset']}`, results `{meta['results']}` ({meta['estimates']} estimates), model "
          f"`{meta['model']}` (iterations: {meta['iterations']}); {meta['date']}; refinement "
          f"{meta['refine_s']:.2f} s ({meta['refine_ms_per_estimate']:.0f} ms per estimate, refine_many per image); "
          f"wall {meta['wall_s']:.1f} s; peak memory {meta['peak_rss_mib']:.0f} MiB" + software_line(meta, "; "), "",
          "| | targets | AR | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S)<0.1d |", "|---|---|---|---|---|---|---|"]
    for name, r in (("before", b), ("after", a)):
        L.append(f"| {name} | {r['targets']} | {_pct(r['ar'])} | {_pct(r['ar_vsd'])} | {_pct(r['ar_mssd'])} | "
                 f"{_pct(r['ar_mspd'])} | {_pct(r['add_recall'])} |")
    L += ["", "Per object (top-scoring estimate of the object in the image vs its closest GT; before -> after; "
          "AR over that object's targets):", "",
          "| obj | est. | ADD (mm) | ADD-S (mm) | MSSD (mm) | MSPD (px) | VSD (mean over tau) | rot (deg) | trans (mm) | "
          "ADD(-S)<0.1d | AR | depth floor ADD (mm) |", "|---|" + "---|" * 11]
    names = meta.get("names", {})
    for obj, ob in b["per_object"].items():
        oa = a["per_object"][obj]
        label = f"{obj} {names.get(obj, '')}".strip() + ("*" if lmo and int(obj) in LMO_SYMMETRIC else "")
        if not ob["top"]:
            L.append(f"| {label} | 0 | - | - | - | - | - | - | - | - | {_pct(ob['ar'])} -> {_pct(oa['ar'])} | - |")
            continue
        tb, ta = ob["top"][0], oa["top"][0]
        f = lambda k, fmt: f"{format(tb[k], fmt)} -> {format(ta[k], fmt)}"  # noqa: E731
        ok = lambda t: "yes" if t["add_s_ok"] else "no"  # noqa: E731
        L.append(f"| {label} | {ob['estimates']} | {f('add_mm', '.1f')} | {f('adds_mm', '.1f')} | {f('mssd_mm', '.1f')} | "
                 f"{f('mspd_px', '.1f')} | {f('vsd_mean', '.3f')} | {f('rot_err_deg', '.2f')} | {f('trans_err_mm', '.1f')} | "
                 f"{ok(tb)} -> {ok(ta)} | {_pct(ob['ar'])} -> {_pct(oa['ar'])} | "
                 f"{format(ta['depth_floor_add_mm'], '.1f') if 'depth_floor_add_mm' in ta else '-'} |")
    L += ["", "Matching: BOP19 rule (per image and object, the highest-scoring estimates, as many as GT targets, "
          "matched greedily at each threshold; `metrics.match_greedy`); targets = all GT instances of the covered "
          "images (visib_fract >= 0.1 when scene_gt_info.json exists). Refined estimates keep their input score. "
          "GT and estimated rotations are re-orthonormalised (SVD) before evaluation (text precision). "
          f"MSSD / MSPD / ADD on {N_MODEL_POINTS} points sampled uniformly on models/ (not models_eval); VSD renders "
          "through integer pixel centres, delta 15 mm, test depth = the dataset depth.",
          "Depth floor: ADD of the depth's own preferred pose near the GT (the refiner's depth polish started at the "
          "GT pose, 0 network iterations, kept if it scores higher; `bop_eval.depth_floor`): where GT and depth "
          "disagree (calibration, depth registration) no depth-based refinement can come closer to the GT than this."]
    sym = meta.get("symmetric_in_models_info", [])
    L.append(f"Symmetries: taken from models_info.json only ({'objects ' + str(sym) if sym else 'none listed'}).")
    if lmo:
        L.append("\\* 10 eggbox and 11 glue are symmetric in BOP's LM-O models_info (and use ADD-S in the LM-O "
                 "literature), but this models_info.json has no symmetry fields: their MSSD / MSPD here use the "
                 "identity only and ADD(-S) is plain ADD (the ADD-S column shows the symmetric error). VSD is "
                 "symmetry-invariant.")
    return "\n".join(L) + "\n"


def size_table(instances: Sequence[dict], methods: Sequence[str], edges_m: Sequence[float] = (0.08, 0.15, 0.25)) -> list[str]:
    """Markdown rows: per method (columns) and diameter bin (rows, then "all"), the share of
    instances with ADD < 0.1 d and with ADD(-S) < 0.1 d, as "ADD / ADD(-S)" in %, and the bin's n."""
    bounds = [0.0, *edges_m, float("inf")]
    bins = [(f"{lo * 1000:.0f}-{hi * 1000:.0f} mm" if np.isfinite(hi) else f">= {lo * 1000:.0f} mm", lo, hi)
            for lo, hi in zip(bounds[:-1], bounds[1:])] + [("all", 0.0, float("inf"))]
    rows = ["| diameter | n | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
    for label, lo, hi in bins:
        cells = []
        for m in methods:
            sel = [r for r in instances if r["method"] == m and lo <= r["diameter"] < hi]
            cells.append("-" if not sel else "{:.1f} / {:.1f}".format(
                100 * np.mean([r["add_m"] < 0.1 * r["diameter"] for r in sel]),
                100 * np.mean([r["add_s_m"] < 0.1 * r["diameter"] for r in sel])))
        n = sum(1 for r in instances if r["method"] == methods[0] and lo <= r["diameter"] < hi) if methods else 0
        rows.append(f"| {label} | {n} | " + " | ".join(cells) + " |")
    return rows


def write_paper_jitter_report(out: Path, res: dict, meta: dict) -> None:
    """paper_jitter.md / .json: every method from initial poses drawn like the paper's
    training jitter (the validation protocol of training, on full frames through the SDK)."""
    out = Path(out)
    lines = ["# Paper training jitter (synthetic 640x480 RGB-D, novel meshes)", "", _header(meta), "",
             "Initial poses: rotation N(0, 15 deg) per axis, translation N(0, (15, 15, 50) mm), as the paper's "
             "training jitter (`sample.jitter_pose`, `SampleConfig()`). MSSD / MSPD / ADD(-S): " + _symmetry_note(meta)
             + " Median ADD is plain ADD for every instance.", "",
             "| method | median ADD (mm) | median ADD / initial | AR | AR 95% CI | AR_VSD | AR_MSSD | "
             "AR_MSPD | ADD(-S)<0.1d | med rot (deg) | med trans (mm) | improved | degraded | time (ms) |",
             "|---|" + "---|" * 13]
    for name, a in res["aggregates"].items():
        lines.append(f"| {name} | {a['median_add_mm']:.1f} | {a['median_add_ratio']:.2f} | {_aggregate_cells(a)} |")
    for name, r in res.get("selection", {}).items():
        lines += ["", f"`{name}` returned (share of instances): " + ", ".join(f"{k} {v:.2f}" for k, v in r.items() if k != "guard")
                  + f"; the divergence guard fired on {r['guard']:.2f}"]
    lines += ["", "By object size (diameter), ADD < 0.1 d / ADD(-S) < 0.1 d in %, plain ADD for every instance first:", "",
              *size_table(res["instances"], list(res["aggregates"]))]
    (out / "paper_jitter.md").write_text("\n".join(lines) + "\n")
    (out / "paper_jitter.json").write_text(json.dumps({"meta": meta, **res}, indent=1, default=float))
