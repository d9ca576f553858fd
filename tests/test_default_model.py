"""The bundled default model: its ONNX graphs agree with the committed torch checkpoint they
were exported from (graph outputs to 1e-4, the 8-iteration trajectory to 1e-5 m / 1e-4 rad)."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import scflow2  # noqa: E402
from scflow2.geometry import perturb_pose  # noqa: E402
from scflow2_export.graphs import EncoderGraph, example_inputs  # noqa: E402
from scflow2_training.model import ModelConfig, SCFlow2Lite  # noqa: E402

from conftest import REPO, assert_trajectory_matches, torch_batch  # noqa: E402

CHECKPOINT = REPO / "training" / "checkpoints" / "default" / "model.pt"


@pytest.fixture(scope="module")
def trained():
    if not CHECKPOINT.exists():
        pytest.skip("no committed default checkpoint")
    ckpt = torch.load(CHECKPOINT, map_location="cpu", weights_only=False)
    model = SCFlow2Lite(ModelConfig.from_dict(ckpt["config"]))
    model.load_state_dict(ckpt["model"])
    return model.eval(), ckpt


def test_bundled_model_comes_from_the_checkpoint(trained):
    _, ckpt = trained
    manifest = json.loads((scflow2.default_model_dir() / "manifest.json").read_text())
    assert manifest["provenance"]["step"] == ckpt["step"]
    # the divergence guard's threshold was calibrated for this model (benchmarks/confidence_study.py)
    th = manifest["calibration"]["guard_min_confidence"]
    assert 0.0 < th < 0.1 and scflow2.PoseRefiner.from_onnx(scflow2.default_model_dir()).min_confidence == th


def test_bundled_graphs_match_torch(trained):
    model, _ = trained
    ref = scflow2.PoseRefiner.from_onnx(scflow2.default_model_dir())
    ex = example_inputs(model.cfg, batch=2)
    with torch.no_grad():
        want = EncoderGraph(model)(*ex["encoder"])
        got = ref.graphs.encode(*(x.numpy() for x in ex["encoder"]))
        for w, g in zip(want, (*got.corr, got.h0, got.inp)):
            np.testing.assert_allclose(g, w.numpy(), atol=1e-4, rtol=1e-4)
        want = model.pose_head(*ex["pose_head"])
        got = ref.graphs.pose_head(ex["pose_head"][0].numpy())
        for w, g in zip(want, (got.rot6d, got.dt)):
            np.testing.assert_allclose(g, w.numpy(), atol=1e-4, rtol=1e-4)


def test_bundled_trajectory_matches_torch(trained):
    model, _ = trained
    from scflow2.demo import sample_frame

    f = sample_frame(0)
    ref = scflow2.PoseRefiner.from_onnx(scflow2.default_model_dir(), config=scflow2.RefinerConfig(early_stop=False, network_below=0.0))
    P0 = perturb_pose(f.T_gt, 8, 0.008, np.random.default_rng(2))
    res = ref.refine(f.rgb, f.depth, f.K, f.mesh, P0, iterations=8)
    batch, C = torch_batch(ref, f.rgb, f.depth, f.K, f.mesh, P0)
    with torch.no_grad():
        poses = model(batch, iters=8)["poses"]
    assert_trajectory_matches(res.poses, poses, C)


def test_evaluate_command_validates_a_checkpoint(trained, tmp_path, capsys):
    """`python -m scflow2_training.evaluate CKPT --n N`: the committed default refines held-out
    samples (median ADD falls) and the line names the checkpoint and its step."""
    import re

    from scflow2_training.loop.evaluate import main

    main([str(CHECKPOINT), "--n", "8", "--zoo", "200", "--registry-cache", str(tmp_path / "none")])
    line = capsys.readouterr().out.strip().splitlines()[-1]
    m = re.search(r"\(step (\d+), \w+\): median ADD ([\d.]+) -> ([\d.]+) mm", line)
    assert m and int(m.group(1)) == trained[1]["step"] and float(m.group(3)) < float(m.group(2))


def test_evaluate_symmetric_reports_add_s_for_symmetric_meshes(trained, tmp_path, capsys):
    """--symmetric adds ADD(-S) < 0.1 d: ADD-S (never above ADD) for the samples whose mesh has a
    symmetry, so its recall is at least the ADD recall; it counts the symmetric samples."""
    import re

    import torch

    from scflow2_training.loop.evaluate import adds_error, add_error, main

    P = torch.eye(4).repeat(2, 1, 1)
    P[1, :3, 3] = torch.tensor([0.01, 0.0, 0.0])
    pts = torch.randn(2, 50, 3) * 0.05
    assert torch.all(adds_error(P, torch.eye(4).repeat(2, 1, 1), pts) <= add_error(P, torch.eye(4).repeat(2, 1, 1), pts) + 1e-5)
    main([str(CHECKPOINT), "--n", "8", "--zoo", "200", "--registry-cache", str(tmp_path / "none"), "--symmetric"])
    line = capsys.readouterr().out.strip().splitlines()[-1]
    m = re.search(r"ADD<0.1d [\d.]+ -> ([\d.]+) %.*ADD\(-S\)<0.1d [\d.]+ -> ([\d.]+) % \((\d+) of 8 samples symmetric", line)
    assert m and float(m.group(2)) >= float(m.group(1)) and 0 <= int(m.group(3)) <= 8


def test_evaluate_by_size_splits_the_samples_by_diameter(trained, tmp_path, capsys):
    """--by-size EDGES: one line per diameter bin, whose counts add up to --n; bad edges fail."""
    import re

    import pytest

    from scflow2_training.loop.evaluate import main

    main([str(CHECKPOINT), "--n", "8", "--zoo", "200", "--registry-cache", str(tmp_path / "none"), "--by-size", "100", "200"])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip().startswith("diameter")]
    ranges = [re.search(r"diameter (\S+) mm: n (\d+)", ln).groups() for ln in lines]
    assert [r for r, _ in ranges] == ["0-100", "100-200", "200-inf"] and sum(int(k) for _, k in ranges) == 8
    with pytest.raises(SystemExit):
        main([str(CHECKPOINT), "--n", "8", "--by-size", "200", "100"])
