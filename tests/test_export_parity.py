"""Export to a temporary folder; ONNX Runtime vs torch for every graph and for the whole
refine loop; model-loading faults; refine with torch unimportable."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import trimesh

torch = pytest.importorskip("torch")

import scflow2  # noqa: E402
from scflow2 import InputError, ModelLoadError, PoseRefiner  # noqa: E402
from scflow2.geometry import make_pose, perturb_pose, so3_exp  # noqa: E402
from scflow2.render import PreparedMesh, render  # noqa: E402
from scflow2_export.export_onnx import export_model  # noqa: E402
from scflow2_export.graphs import EncoderGraph, example_inputs  # noqa: E402
from scflow2_training.model import ModelConfig, SCFlow2Lite  # noqa: E402

from conftest import assert_trajectory_matches, torch_batch  # noqa: E402


def _randomise(model: SCFlow2Lite) -> SCFlow2Lite:
    """Random weights everywhere (the zero-initialised heads would hide mismatches)."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.02 * torch.randn(p.shape, generator=g))
    return model.eval()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(0)
    model = _randomise(SCFlow2Lite(ModelConfig(test_iters=8)))
    folder = tmp_path_factory.mktemp("model")
    export_model(model, folder, {"note": "test"})
    return model, folder


@pytest.fixture(scope="module")
def frame():
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    v = m.vertices * (1 + 0.2 * np.sin(8 * m.vertices[:, :1] / 0.05)) * [1.2, 0.9, 0.7]
    colours = ((0.5 + 0.5 * np.sin(v * 60)) * 255).astype(np.uint8)
    pm = PreparedMesh(trimesh.Trimesh(v, m.faces, vertex_colors=colours, process=False))
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    T = make_pose(so3_exp([0.3, 0.5, -0.2]), [0.02, 0.01, 0.6])
    r = render(pm, K, T, (480, 640))
    return (r.rgb * 255).astype(np.uint8), r.depth, K, pm, T


def test_graph_outputs_match_torch(exported):
    model, folder = exported
    ref = PoseRefiner.from_onnx(folder)
    ex = example_inputs(model.cfg, batch=3)
    with torch.no_grad():
        want = EncoderGraph(model)(*ex["encoder"])
        got = ref.graphs.encode(*(x.numpy() for x in ex["encoder"]))
        for w, g in zip(want, (*got.corr, got.h0, got.inp)):
            np.testing.assert_allclose(g, w.numpy(), atol=1e-4, rtol=1e-4)
        want = model.iteration(*ex["iteration"], with_confidence=True)
        names = ["corr0", "corr1", "corr2", "h", "inp", "ae", "lookup_flow", "induced_flow", "field_R", "field_t",
                 "ren_depth", "real_depth", "grid_mask", "K_grid"]
        got = ref.graphs.iterate({n: x.numpy() for n, x in zip(names, ex["iteration"])})
        for w, g in zip(want, (got.h, got.ae, got.field, got.aux_flow, got.dx_global, got.confidence)):
            np.testing.assert_allclose(g, w.numpy(), atol=1e-4, rtol=1e-4)
        assert got.confidence.shape == (3,) and np.all((got.confidence > 0) & (got.confidence < 1))
        want = model.pose_head(*ex["pose_head"])
        got = ref.graphs.pose_head(ex["pose_head"][0].numpy())
        for w, g in zip(want, (got.rot6d, got.dt)):
            np.testing.assert_allclose(g, w.numpy(), atol=1e-4, rtol=1e-4)


def test_refine_loop_matches_torch(exported, frame):
    model, folder = exported
    rgb, depth, K, pm, T = frame
    ref = PoseRefiner.from_onnx(folder, config=scflow2.RefinerConfig(early_stop=False, network_below=0.0))  # every iteration, as torch
    P0 = perturb_pose(T, 8, 0.008, np.random.default_rng(3))
    res = ref.refine(rgb, depth, K, pm, P0, iterations=8)
    batch, C = torch_batch(ref, rgb, depth, K, pm, P0)
    with torch.no_grad():
        poses = model(batch, iters=8)["poses"]
    assert_trajectory_matches(res.poses, poses, C)
    assert np.isfinite(res.pose).all() and res.status is scflow2.Status.OK


def test_refine_many_equals_single_calls(exported, frame):
    _, folder = exported
    rgb, depth, K, pm, T = frame
    ref = PoseRefiner.from_onnx(folder, config=scflow2.RefinerConfig(network_below=0.0))
    rng = np.random.default_rng(5)
    P0s = [perturb_pose(T, 5 * (i + 1), 0.005 * (i + 1), rng) for i in range(3)]
    many = ref.refine_many(rgb, depth, K, [pm] * 3, P0s, iterations=4)
    for P0, r in zip(P0s, many):
        single = ref.refine(rgb, depth, K, pm, P0, iterations=4)
        np.testing.assert_allclose(r.pose, single.pose, atol=1e-5)


def test_refine_input_errors(exported, frame):
    _, folder = exported
    rgb, depth, K, pm, T = frame
    ref = PoseRefiner.from_onnx(folder)
    with pytest.raises(InputError, match="rgb"):
        ref.refine(rgb.transpose(2, 0, 1), depth, K, pm, T)
    with pytest.raises(InputError, match="millimetres"):
        ref.refine(rgb, depth * 1000, K, pm, T)
    with pytest.raises(InputError, match="behind"):
        ref.refine(rgb, depth, K, pm, make_pose(np.eye(3), [0, 0, -0.5]))
    with pytest.raises(InputError, match="iterations"):
        ref.refine(rgb, depth, K, pm, T, iterations=-1)
    out = ref.refine(rgb, depth, K, pm, make_pose(np.eye(3), [5.0, 0, 0.6]))  # far off-image
    assert out.status is scflow2.Status.OUT_OF_IMAGE and np.allclose(out.pose, out.initial_pose)


def _corrupt(folder, tmp_path, how):
    dst = tmp_path / "m"
    shutil.copytree(folder, dst)
    man = json.loads((dst / "manifest.json").read_text())
    if how == "missing_graph":
        (dst / "iteration.onnx").unlink()
    elif how == "truncated":
        data = (dst / "encoder.onnx").read_bytes()
        (dst / "encoder.onnx").write_bytes(data[: len(data) // 2])
    elif how == "bad_hash_but_valid":
        man["graphs"]["pose_head"]["sha256"] = "0" * 64
    elif how == "names":
        man["graphs"]["pose_head"]["inputs"] = {"not_field": [1, 19, 16, 16]}
    elif how == "opset":
        man["opset"] = 9
    elif how == "manifest_json":
        (dst / "manifest.json").write_text("{not json")
        return dst
    elif how == "no_manifest":
        (dst / "manifest.json").unlink()
        return dst
    (dst / "manifest.json").write_text(json.dumps(man))
    return dst


@pytest.mark.parametrize("how, match", [
    ("missing_graph", "missing"), ("truncated", "sha256"), ("bad_hash_but_valid", "sha256"),
    ("opset", "opset"), ("manifest_json", "not a valid"), ("no_manifest", "missing"),
])
def test_model_faults_raise_at_load(exported, tmp_path, how, match):
    _, folder = exported
    with pytest.raises(ModelLoadError, match=match):
        PoseRefiner.from_onnx(_corrupt(folder, tmp_path, how))


def test_manifest_names_mismatch(exported, tmp_path):
    _, folder = exported
    dst = _corrupt(folder, tmp_path, "names")
    man = json.loads((dst / "manifest.json").read_text())
    man["graphs"]["pose_head"]["sha256"] = __import__("hashlib").sha256((dst / "pose_head.onnx").read_bytes()).hexdigest()
    (dst / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ModelLoadError, match="differ from the manifest"):
        PoseRefiner.from_onnx(dst)


def test_confidence_guard(exported, frame):
    """The network's confidence (mean GN weight) is reported; below GuardConfig.min_confidence the
    result is DIVERGED and keeps the initial pose."""
    from scflow2 import GuardConfig, RefinerConfig, Status

    _, folder = exported
    rgb, depth, K, pm, T = frame
    T0 = perturb_pose(T, 5.0, 0.005, np.random.default_rng(3))
    res = PoseRefiner.from_onnx(folder, config=RefinerConfig(network_below=0.0)).refine(rgb, depth, K, pm, T0)
    assert res.confidence is not None and 0.0 < res.confidence < 1.0
    cfg = RefinerConfig(guard=GuardConfig(min_confidence=min(res.confidence + 0.01, 0.999)), select_by_score=False)
    low = PoseRefiner.from_onnx(folder, config=cfg).refine(rgb, depth, K, pm, T0)
    assert low.status is Status.DIVERGED and "confidence" in low.message
    np.testing.assert_array_equal(low.pose, T0)
    off = PoseRefiner.from_onnx(folder, config=RefinerConfig(guard=GuardConfig(enabled=False, min_confidence=0.999), select_by_score=False))
    assert off.refine(rgb, depth, K, pm, T0).status is Status.OK


def test_guard_threshold_comes_from_the_manifest_unless_configured(exported, frame, tmp_path):
    """calibration.guard_min_confidence in manifest.json is the model's threshold (none: no
    confidence check); GuardConfig.min_confidence overrides it; a bad value fails at load."""
    from scflow2 import GuardConfig, RefinerConfig, Status

    _, folder = exported
    assert PoseRefiner.from_onnx(folder).min_confidence == 0.0  # exported without a calibration
    rgb, depth, K, pm, T = frame
    T0 = perturb_pose(T, 5.0, 0.005, np.random.default_rng(3))
    conf = PoseRefiner.from_onnx(folder, config=RefinerConfig(network_below=0.0)).refine(rgb, depth, K, pm, T0).confidence
    dst = tmp_path / "calibrated"
    shutil.copytree(folder, dst)
    man = json.loads((dst / "manifest.json").read_text())
    man["calibration"] = {"guard_min_confidence": min(conf + 0.01, 0.999)}
    (dst / "manifest.json").write_text(json.dumps(man))
    ref = PoseRefiner.from_onnx(dst, config=RefinerConfig(select_by_score=False))
    assert ref.min_confidence == pytest.approx(min(conf + 0.01, 0.999))
    assert ref.refine(rgb, depth, K, pm, T0).status is Status.DIVERGED
    over = PoseRefiner.from_onnx(dst, config=RefinerConfig(select_by_score=False, guard=GuardConfig(min_confidence=0.0)))
    assert over.min_confidence == 0.0 and over.refine(rgb, depth, K, pm, T0).status is Status.OK
    for bad in (1.5, -0.1, "high"):
        man["calibration"] = {"guard_min_confidence": bad}
        (dst / "manifest.json").write_text(json.dumps(man))
        with pytest.raises(ModelLoadError, match="guard_min_confidence"):
            PoseRefiner.from_onnx(dst)
    # the multi-start's gate likewise: none calibrated -> 1 (no gate); the config's wins; bad values fail
    assert PoseRefiner.from_onnx(folder).multistart_max_confidence == 1.0
    man["calibration"] = {"multistart_max_confidence": 0.05}
    (dst / "manifest.json").write_text(json.dumps(man))
    assert PoseRefiner.from_onnx(dst).multistart_max_confidence == 0.05
    assert PoseRefiner.from_onnx(dst, config=RefinerConfig(multistart_max_confidence=0.2)).multistart_max_confidence == 0.2
    for bad in (1.5, -0.1, "high"):
        man["calibration"] = {"multistart_max_confidence": bad}
        (dst / "manifest.json").write_text(json.dumps(man))
        with pytest.raises(ModelLoadError, match="multistart_max_confidence"):
            PoseRefiner.from_onnx(dst)


def test_model_without_confidence_output_still_loads(exported, frame, tmp_path):
    """A model folder exported before the confidence output: refine works, confidence None."""
    import hashlib

    import onnx

    _, folder = exported
    dst = tmp_path / "old"
    shutil.copytree(folder, dst)
    g = onnx.load(str(dst / "iteration.onnx"))
    keep = [o for o in g.graph.output if o.name != "confidence"]
    del g.graph.output[:]
    g.graph.output.extend(keep)
    onnx.save(g, str(dst / "iteration.onnx"))
    man = json.loads((dst / "manifest.json").read_text())
    man["graphs"]["iteration"]["outputs"].pop("confidence")
    man["graphs"]["iteration"]["sha256"] = hashlib.sha256((dst / "iteration.onnx").read_bytes()).hexdigest()
    (dst / "manifest.json").write_text(json.dumps(man))
    rgb, depth, K, pm, T = frame
    res = PoseRefiner.from_onnx(dst, config=scflow2.RefinerConfig(network_below=0.0)).refine(rgb, depth, K, pm, T)
    assert res.confidence is None and res.status.value == "ok" and "network" in res.timings_ms


def test_bad_provider_and_missing_folder(exported, tmp_path):
    _, folder = exported
    with pytest.raises(ModelLoadError, match="provider"):
        PoseRefiner.from_onnx(folder, providers=["NoSuchExecutionProvider"])
    with pytest.raises(ModelLoadError, match="does not exist"):
        PoseRefiner.from_onnx(tmp_path / "nope")


def test_refine_runs_with_torch_unimportable(exported):
    _, folder = exported
    code = textwrap.dedent(f"""
        import sys
        class _Block:
            def find_spec(self, name, path=None, target=None):
                if name == "torch" or name.startswith("torch."):
                    raise ImportError("blocked")
        sys.meta_path.insert(0, _Block())
        import numpy as np, trimesh, scflow2
        from scflow2.geometry import make_pose
        from scflow2.render import render, PreparedMesh
        pm = PreparedMesh(trimesh.creation.box(extents=(0.1, 0.08, 0.06)))
        K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
        T = make_pose(np.eye(3), [0, 0, 0.6])
        r = render(pm, K, T, (480, 640))
        ref = scflow2.PoseRefiner.from_onnx({str(folder)!r})
        out = ref.refine((r.rgb * 255).astype(np.uint8), r.depth, K, pm, T)
        assert np.isfinite(out.pose).all() and "torch" not in sys.modules
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr


def test_reexport_keeps_the_calibration_of_the_same_checkpoint(exported, tmp_path, capsys):
    """A re-export of the same checkpoint (the same provenance) keeps the folder's calibration;
    another step, or the same step retrained (another validation record), does not inherit it; an
    unreadable manifest is replaced."""
    model, _ = exported
    prov = {"checkpoint": "runs/a/model.pt", "step": 10, "validation": {"time": 1.0}}
    path = tmp_path / "manifest.json"
    path.write_text("{not json")
    export_model(model, tmp_path, prov)
    man = json.loads(path.read_text())
    man["calibration"] = {"guard_min_confidence": 0.02}
    path.write_text(json.dumps(man))
    export_model(model, tmp_path, json.loads(json.dumps(prov)))
    assert json.loads(path.read_text())["calibration"] == {"guard_min_confidence": 0.02}
    assert "kept the calibration" in capsys.readouterr().out
    for other in ({**prov, "step": 11}, {**prov, "validation": {"time": 2.0}}):
        man = json.loads(path.read_text())
        man["calibration"], man["provenance"] = {"guard_min_confidence": 0.02}, prov
        path.write_text(json.dumps(man))
        export_model(model, tmp_path, other)
        assert "calibration" not in json.loads(path.read_text())
        assert "dropped the calibration" in capsys.readouterr().out


def test_a_two_level_pyramid_exports_and_refines(tmp_path, frame):
    """corr_levels=2: the encoder pads the third level to one position, the iteration graph has no
    input for it, and the SDK refines with the folder."""
    torch.manual_seed(0)
    model = SCFlow2Lite(ModelConfig(corr_levels=2, test_iters=2))
    export_model(model, tmp_path, {"note": "test"})
    ref = PoseRefiner.from_onnx(tmp_path, config=scflow2.RefinerConfig(network_below=0.0))
    assert "corr2" not in {i.name for i in ref.graphs.sessions["iteration"].get_inputs()}
    ex = example_inputs(model.cfg, batch=1)
    assert ref.graphs.encode(*(x.numpy() for x in ex["encoder"])).corr[2].shape == (1, 1, model.cfg.grid ** 2)
    rgb, depth, K, pm, T = frame
    res = ref.refine(rgb, depth, K, pm, perturb_pose(T, 5.0, 0.005, np.random.default_rng(0)))
    assert len(res.poses) >= 2 and np.isfinite(res.pose).all()  # the network ran
