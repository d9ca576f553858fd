"""Latency benchmark (scflow2_training.bench.latency): the FLOP counter on a hand-built graph of
known cost and on the bundled encoder's correlation, one tiny run end to end, its aggregates, the
before / after table and the --config reader."""

from __future__ import annotations

import copy
import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from scflow2 import default_model_dir
from scflow2.errors import InputError
from scflow2.render import PreparedMesh
from scflow2.refine.manifest import load_manifest
from scflow2_training.bench import latency, latency_report
from scflow2_training.bench.flops import GRID_SAMPLE_FLOPS, graph_cost


def _known_graph() -> tuple[onnx.ModelProto, int, int]:
    """A graph of one op of each counted kind (symbolic batch) -> (model, MACs, other flops) at batch 1."""
    rng = np.random.default_rng(0)
    inits = [numpy_helper.from_array(rng.standard_normal(s).astype(np.float32), n) for n, s in
             (("w_conv", (4, 3, 3, 3)), ("w_tr", (2, 3, 2, 2)), ("b_mm", (16, 5)), ("w_gemm", (7, 10)))]
    nodes = [helper.make_node("Conv", ["x", "w_conv"], ["y_conv"], pads=[1, 1, 1, 1]),           # 4*8*8 out x 3*3*3
             helper.make_node("ConvTranspose", ["t", "w_tr"], ["y_tr"], strides=[2, 2]),          # 2*4*4 in x 3*2*2
             helper.make_node("MatMul", ["a", "b_mm"], ["y_mm"]),                                 # 6*5 out x 16
             helper.make_node("Flatten", ["g"], ["g2"]),
             helper.make_node("Gemm", ["g2", "w_gemm"], ["y_gemm"], transB=1),                    # 7 out x 10
             helper.make_node("Einsum", ["e0", "e1"], ["y_ein"], equation="bij,bjk->bik"),        # 2*3*4
             helper.make_node("GridSample", ["s", "grid"], ["y_gs"])]                             # 2*3*5 out
    f = TensorProto.FLOAT
    inputs = [helper.make_tensor_value_info(n, f, ["batch", *s]) for n, s in
              (("x", (3, 8, 8)), ("t", (2, 4, 4)), ("a", (6, 16)), ("g", (10,)), ("e0", (2, 3)), ("e1", (3, 4)),
               ("s", (2, 4, 4)), ("grid", (3, 5, 2)))]
    outputs = [helper.make_tensor_value_info(n, f, ["batch", *s]) for n, s in
               (("y_conv", (4, 8, 8)), ("y_tr", (3, 8, 8)), ("y_mm", (6, 5)), ("y_gemm", (7,)), ("y_ein", (2, 4)),
                ("y_gs", (2, 3, 5)))]
    model = helper.make_model(helper.make_graph(nodes, "known", inputs, outputs, inits), opset_imports=[helper.make_opsetid("", 17)])
    macs = 4 * 8 * 8 * 27 + 2 * 4 * 4 * 12 + 6 * 5 * 16 + 7 * 10 + 2 * 3 * 4
    return model, macs, GRID_SAMPLE_FLOPS * 2 * 3 * 5


def test_flop_counter_on_a_graph_of_known_cost():
    model, macs, other = _known_graph()
    onnx.checker.check_model(model)
    c = graph_cost(model)
    assert (c.macs, c.other_flops) == (macs, other)
    assert c.flops == 2 * macs + other == sum(c.by_op.values())
    assert c.by_op["Conv"] == 2 * 4 * 8 * 8 * 27 and c.by_op["GridSample"] == other


def test_flop_counter_resolves_the_encoders_dynamic_correlation():
    # the correlation MatMuls' shapes come from Reshape chains that onnx's own inference leaves open:
    # level l pairs (g / 2^l)^2 pooled real positions with the g^2 rendered cells
    m = load_manifest(default_model_dir())
    c = graph_cost(default_model_dir() / m.graphs["encoder"].file)
    cells = m.grid ** 2
    positions = sum((m.grid >> lvl) ** 2 for lvl in range(m.model_config_["corr_levels"]))
    assert c.by_op["MatMul"] == 2 * m.model_config_["feat_dim"] * cells * positions
    assert c.by_op["Conv"] > 100e6


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("latency")
    data = latency.main(["--out", str(out), "--n", "1", "--levels", "5", "--paper-n", "0", "--no-icp",
                         "--no-progress", "--no-symmetries"])
    return out, data


def test_tiny_run_writes_its_reports(tiny_run):
    out, data = tiny_run
    for name in ("latency.json", "latency.md", "latency.png"):
        assert (out / name).stat().st_size > 0, name
    saved = json.loads((out / "latency.json").read_text())
    assert saved["meta"]["n"] == 1 and saved["meta"]["seed"] == 1 and saved["meta"]["icp_skipped"] == "--no-icp"
    assert [r["label"] for r in saved["records"]] == ["L5"] and list(saved["aggregates"]) == ["L5"]
    md = (out / "latency.md").read_text()
    assert "Command: `python -m scflow2_training.bench.latency --out" in md and "Skipped: --no-icp." in md
    assert f"onnxruntime {saved['meta']['software']['onnxruntime']}" in md and saved["meta"]["software"]["cpu"]
    for title in ("## Refine time (ms)", "## Stage breakdown", "## How often each stage ran", "`chosen`", "GFLOP/s p50"):
        assert title in md, title


def test_tiny_run_records_and_aggregates(tiny_run):
    _, data = tiny_run
    rec, agg = data["records"][0], data["aggregates"]["L5"]
    warm, first = rec["scflow2"], rec["first"]
    assert warm["ms"] > 0 and first["ms"] > 0 and first["prepare_ms"] > 0
    assert warm["timings_ms"]["total"] <= warm["ms"] + 1e-6  # the call's wall time includes its own total
    assert agg["scflow2"]["p50"] == pytest.approx(warm["ms"]) and agg["stages"]["total"]["share"] == 1.0
    assert agg["chosen"] == {warm["chosen"]: 1.0}
    if "encoder" in warm["timings_ms"]:  # the network ran: its graph runs were counted
        assert warm["graph_rows"]["encoder"] >= 1 and warm["graph_rows"]["iteration"] >= warm["iterations"]
        assert agg["network"]["gflops_p50"] > 0
    a = agg["accuracy"]
    assert set(a) == {"initial", "scflow2"} and 0 <= a["scflow2"]["ar"] <= 1


def test_fresh_mesh_has_nothing_built():
    import trimesh

    m = PreparedMesh(trimesh.creation.box((0.1, 0.05, 0.02)), name="box")
    m.embree, m.centred  # noqa: B018 (builds them)
    f = latency.fresh_mesh(m)
    assert f is not m and "embree" not in f.__dict__ and "centred" not in f.__dict__
    np.testing.assert_array_equal(f.vertices, m.vertices)


def test_compare_prints_before_after(tiny_run, tmp_path, capsys):
    _, data = tiny_run
    data = json.loads(json.dumps(data, default=latency_report._json_default))
    after = copy.deepcopy(data)
    for k in ("p50", "p90", "max"):
        after["aggregates"]["L5"]["scflow2"][k] = data["aggregates"]["L5"]["scflow2"][k] / 2
    after["meta"]["seed"] = 7
    (tmp_path / "b.json").write_text(json.dumps(data))
    (tmp_path / "a.json").write_text(json.dumps(after))
    latency.main(["--compare", str(tmp_path / "b.json"), str(tmp_path / "a.json"), "--out", str(tmp_path / "cmp")])
    printed = capsys.readouterr().out
    row = next(line for line in printed.splitlines() if line.startswith("| L5 |"))
    assert row.count("-50 %") == 3
    assert "**Not the same cases**: seed 1 vs 7" in printed
    assert (tmp_path / "cmp" / "latency_compare.md").read_text() == printed.rstrip("\n") + "\n"


def test_a_baseline_refines_the_same_cases_in_the_same_run(tmp_path, monkeypatch):
    """--baseline-config: both refiners refine every case in one run, who goes first alternating;
    each report holds its own refiner's outcomes; the before / after table says so."""
    order, run_case = [], latency.run_case

    def logged(refiner, icp, case, repeats, counters):
        order.append(refiner.config.early_stop)
        return run_case(refiner, icp, case, repeats, counters)

    monkeypatch.setattr(latency, "run_case", logged)
    data = latency.main(["--out", str(tmp_path), "--n", "2", "--levels", "5", "--paper-n", "0", "--no-icp",
                         "--no-progress", "--no-symmetries", "--baseline-config", '{"early_stop": false}'])
    assert order == [True, False, False, True]
    before = json.loads((tmp_path / "latency_before.json").read_text())
    assert [r["instance"] for r in before["records"]] == [r["instance"] for r in data["records"]]
    assert before["meta"]["config"]["early_stop"] is False and data["meta"]["config"]["early_stop"] is True
    assert before["meta"]["paired_with"]["config"]["early_stop"] is True
    for b, a in zip(before["records"], data["records"]):  # without the early stop every iteration runs
        if "encoder" in a["scflow2"]["timings_ms"]:
            assert b["scflow2"]["graph_rows"]["iteration"] >= a["scflow2"]["graph_rows"]["iteration"]
    cmp = (tmp_path / "latency_compare.md").read_text()
    assert "One run: the two refined every case alternately" in cmp and "| L5 |" in cmp and "Not the same cases" not in cmp
    assert "`early_stop` False vs True" in cmp and "Per case, after / before" in cmp and "| L5 | 2 |" in cmp
    assert "alternating case by case with" in (tmp_path / "latency.md").read_text()
    assert not (tmp_path / "latency_before.png").exists() and (tmp_path / "latency.png").exists()
    with pytest.raises(SystemExit):
        latency.parse_args(["--compare", "a.json", "b.json", "--baseline-config", "{}"])


def test_stage_summary_and_flops_fallback():
    s = latency_report.stage_summary([{"polish": 1.0, "total": 3.0}, {"total": 5.0, "zeta": 2.0}])
    assert list(s) == ["polish", "total", "zeta"]  # pipeline order, then the unknown keys
    assert s["polish"] == {"p50": 1.0, "p90": 1.0, "share": 0.5} and s["total"]["p50"] == 4.0
    costs = {"encoder": {"flops": 100}, "iteration": {"flops": 10}, "pose_head": {"flops": 1}}
    assert latency_report.case_flops({"graph_rows": {}, "timings_ms": {"encoder": 1.0}, "iterations": 3}, costs) == 133
    assert latency_report.case_flops({"graph_rows": {"encoder": 2, "iteration": 4}, "timings_ms": {}, "iterations": 0},
                                     costs) == 240
    assert latency_report.case_flops({"graph_rows": {}, "timings_ms": {}, "iterations": 0}, costs) == 0


def test_config_from_json():
    cfg = latency.config_from_json('{"turn_below": 0.0, "guard": {"max_rotation_deg": 45}}')
    assert cfg.turn_below == 0.0 and cfg.guard.max_rotation_deg == 45 and cfg.polish
    with pytest.raises(ValueError, match="unknown RefinerConfig fields"):
        latency.config_from_json('{"no_such": 1}')
    with pytest.raises(InputError):
        latency.config_from_json('{"turn_below": 2.0}')


def test_budget_skipped_stages_are_counted(tiny_run):
    _, data = tiny_run
    data = json.loads(json.dumps(data, default=latency_report._json_default))
    data["records"][0]["scflow2"]["budget_skipped"] = ["turn"]
    data["aggregates"] = latency_report.summarise(data["records"], data["graphs"])
    assert data["aggregates"]["L5"]["budget_skipped"] == {"turn": 1.0}
    assert "| turn: skipped by the time budget | 100.0 |" in latency_report.markdown(data)
