"""refine-bop at scale: the synthetic BOP writer read back by scflow2.bop; the Ray engine's output
equal to the local one's; resume; a broken image, a bad row and a malformed line isolated; Ctrl-C
leaving a valid partial output; the CLI without Ray saying how to install it."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import scflow2
from scflow2.bop import BopDataset, read_results_csv
from scflow2.engines import LocalEngine
from scflow2.geometry.se3 import rotation_angle_deg
from scflow2.journal import journal_path
from scflow2.refine_bop import report_path, run_refine_bop

HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="ray is not installed (pip install 'scflow2[ray]')")
NOISE = 10.0


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """3 images of 2 novel objects, 2 perturbed estimates per instance."""
    from scflow2_training.data.bop_writer import write_bop_dataset

    return write_bop_dataset(tmp_path_factory.mktemp("synth"), images=3, objects=2, seed=0, hypotheses=2, noise=NOISE,
                             progress=False)


@pytest.fixture(scope="module")
def local_run(written, refiner, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "refined.csv"
    return out, run_refine_bop(refiner, written.root, written.results, out, quiet=True)


def _broken_copy(written, tmp_path) -> tuple[Path, Path]:
    """The dataset with image 2's depth PNG corrupt, plus a row of an object without a model and a malformed line."""
    root = tmp_path / "broken"
    shutil.copytree(written.root, root)
    (root / "test" / "000001" / "depth" / "000002.png").write_bytes(b"not a png")
    results = root / "inits" / written.results.name
    lines = results.read_text().splitlines()
    bad_obj = lines[1].split(",")
    bad_obj[2] = "99"
    results.write_text("\n".join([*lines, ",".join(bad_obj), "1,3,1,oops"]) + "\n")
    return root, results


# ---------------------------------------------------------------- the writer


def test_the_written_dataset_reads_back_through_scflow2_bop(written):
    ds = BopDataset(written.root)
    assert ds.scene_ids() == [1] and ds.im_ids(1) == [1, 2, 3] and ds.obj_ids() == [1, 2]
    targets = json.loads((written.root / "test_targets_bop19.json").read_text())
    assert [(t["scene_id"], t["im_id"], t["inst_count"]) for t in targets] == [(1, 1, 1), (1, 2, 1), (1, 3, 1)]
    ests = read_results_csv(written.results)
    assert len(ests) == written.estimates == 6
    for im in ds.im_ids(1):
        (gt,) = ds.gt(1, im)
        mesh, depth, K = ds.load_mesh(gt.obj_id), ds.depth(1, im), ds.camera(1, im)
        assert depth.dtype == np.float32 and depth.shape == ds.rgb(1, im).shape[:2] == (480, 640)
        assert 0.3 < gt.T_cam_obj[2, 3] < 1.2  # metres: mm became metres once
        info = ds.model_info(gt.obj_id)
        assert info.diameter_m == pytest.approx(np.ptp(mesh.vertices, axis=0).max(), rel=0.8) and info.diameter_m < 0.5
        u, v, _ = K @ gt.T_cam_obj[:3, 3] / gt.T_cam_obj[2, 3]
        assert abs(float(np.median(depth[depth > 0])) - gt.T_cam_obj[2, 3]) < 1.0
        (gi,) = ds.gt_info(1, im)
        x, y, w, h = gi["bbox_obj"]
        assert 0.1 <= gi["visib_fract"] <= 1.0 and x <= u <= x + w + 1 and y <= v <= y + h + 1
        for e in [e for e in ests if e.im_id == im]:  # each estimate exactly NOISE deg and NOISE mm off
            assert e.obj_id == gt.obj_id
            assert np.linalg.norm(e.T_cam_obj[:3, 3] - gt.T_cam_obj[:3, 3]) * 1000 == pytest.approx(NOISE, abs=1e-6)
            assert rotation_angle_deg(e.T_cam_obj[:3, :3] @ gt.T_cam_obj[:3, :3].T) == pytest.approx(NOISE, abs=1e-4)


def test_the_writer_rejects_bad_counts(tmp_path):
    from scflow2_training.data.bop_writer import write_bop_dataset

    with pytest.raises(ValueError, match="images, objects and hypotheses must be >= 1"):
        write_bop_dataset(tmp_path, images=0)


# ---------------------------------------------------------------- local engine: resume, failures, Ctrl-C


def test_the_local_run_refines_every_row_in_input_order(written, local_run):
    out, run = local_run
    rows_in, rows_out = read_results_csv(written.results), read_results_csv(out)
    assert [(r.scene_id, r.im_id, r.obj_id, r.score) for r in rows_in] == [(r.scene_id, r.im_id, r.obj_id, r.score)
                                                                           for r in rows_out]
    assert all(r.ok for r in run.reports) and run.skipped_images == 0 and not run.failed_images
    assert sum(r.moved for r in run.reports) >= 4  # 10 deg / 10 mm off: the refiner moves most of them
    for im in (1, 2, 3):  # BOP's time: one value per image
        assert len({r.time_s for r in rows_out if r.im_id == im}) == 1


def test_a_rerun_skips_the_images_done_and_redoes_a_deleted_one(written, local_run, refiner, tmp_path):
    src, first = local_run
    out = tmp_path / "refined.csv"
    for p in (src, report_path(src), journal_path(src)):
        shutil.copy(p, tmp_path / p.name)
    again = run_refine_bop(refiner, written.root, written.results, out, quiet=True)
    assert again.skipped_images == 3 and "skipped 3 of 3 images" in again.summary()
    assert out.read_text() == src.read_text()
    with pytest.raises(scflow2.InputError, match="records a run with other settings.*--no-resume"):
        run_refine_bop(refiner, written.root, written.results, out, iterations=2, quiet=True)
    lines = journal_path(out).read_text().splitlines()
    journal_path(out).write_text("\n".join(l for l in lines if '"im_id": 2,' not in l) + "\n")
    redone = run_refine_bop(refiner, written.root, written.results, out, quiet=True)
    assert redone.skipped_images == 2
    for a, b in zip(first.estimates, read_results_csv(out)):
        np.testing.assert_allclose(a.T_cam_obj, b.T_cam_obj, atol=1e-9)
        assert (a.time_s == b.time_s) == (a.im_id != 2)  # only image 2 was refined again


def test_a_broken_image_a_bad_row_and_a_malformed_line_are_reported_and_the_rest_go_on(written, refiner, tmp_path):
    root, results = _broken_copy(written, tmp_path)
    out = tmp_path / "out.csv"
    run = run_refine_bop(refiner, root, results, out, quiet=True)
    errors = [r for r in run.reports if r.status == "error"]
    assert sorted((r.im_id, r.obj_id == 99) for r in errors) == [(1, True), (2, False), (2, False)]
    assert all("uint16 depth PNG" in r.message for r in errors if r.im_id == 2)
    assert any("model of object 99 not found" in r.message for r in errors)
    assert all(r.ok for r in run.reports if r.status != "error")
    assert len(run.failed_images) == 1 and run.failed_images[0].startswith("scene 1 image 2: InputError")
    assert len(run.malformed_lines) == 1 and "line 9" in run.malformed_lines[0]
    assert not run.all_ok and any("1 image failed" in line for line in run.details())
    assert len(read_results_csv(out)) == 7 and len(report_path(out).read_text().splitlines()) == 8
    again = run_refine_bop(refiner, root, results, out, quiet=True)
    assert again.skipped_images == 2 and len(again.failed_images) == 1  # a failed image is tried again


class _StopAfterOne(LocalEngine):
    def run(self, job, works):
        for k, outcome in enumerate(super().run(job, works)):
            if k == 1:
                raise KeyboardInterrupt
            yield outcome


def test_ctrl_c_leaves_a_valid_partial_output_that_the_next_run_completes(written, local_run, refiner, tmp_path):
    out = tmp_path / "refined.csv"
    run = run_refine_bop(_StopAfterOne(refiner), written.root, written.results, out, quiet=True)
    assert run.interrupted and not run.all_ok and len(run.estimates) == 2
    assert [r.im_id for r in read_results_csv(out)] == [1, 1]
    rest = run_refine_bop(refiner, written.root, written.results, out, quiet=True)
    assert rest.skipped_images == 1 and not rest.interrupted
    for a, b in zip(local_run[1].estimates, read_results_csv(out)):
        np.testing.assert_allclose(a.T_cam_obj, b.T_cam_obj, atol=1e-9)


# ---------------------------------------------------------------- Ray


@pytest.fixture(scope="module")
def ray_cluster():
    if not HAVE_RAY:
        pytest.skip("ray is not installed (pip install 'scflow2[ray]')")
    import ray

    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    yield ray
    ray.shutdown()


@needs_ray
def test_ray_output_equals_the_local_output_with_a_broken_image_isolated_and_resumes(written, refiner, ray_cluster,
                                                                                     tmp_path):
    """One Ray run on the broken copy against the local run of it: the same rows, order, poses
    (1e-9), statuses and failures; then a re-run skips the two images done and retries the third."""
    from scflow2.engines import RayEngine

    root, results = _broken_copy(written, tmp_path)
    local = run_refine_bop(refiner, root, results, tmp_path / "local.csv", quiet=True)
    engine = RayEngine(scflow2.default_model_dir(), workers=2)
    run = run_refine_bop(engine, root, results, tmp_path / "ray.csv", quiet=True)
    rows_local, rows_ray = read_results_csv(tmp_path / "local.csv"), read_results_csv(tmp_path / "ray.csv")
    assert [(r.scene_id, r.im_id, r.obj_id, r.score) for r in rows_local] == [(r.scene_id, r.im_id, r.obj_id, r.score)
                                                                              for r in rows_ray]
    for a, b in zip(rows_local, rows_ray):
        np.testing.assert_allclose(a.T_cam_obj, b.T_cam_obj, atol=1e-9, rtol=0)
    assert [(r.status, r.chosen, r.message) for r in run.reports] == [(r.status, r.chosen, r.message) for r in local.reports]
    assert sum(r.ok for r in run.reports) == 4 and run.malformed_lines == local.malformed_lines
    assert [f.split(":")[0] for f in run.failed_images] == ["scene 1 image 2"]
    for im in (1, 3):  # BOP's time: one value per image, measured on the worker
        assert len({r.time_s for r in rows_ray if r.im_id == im}) == 1
    again = run_refine_bop(engine, root, results, tmp_path / "ray.csv", quiet=True)
    assert again.skipped_images == 2 and len(again.failed_images) == 1
    assert ray_cluster.is_initialized()  # the engine leaves running a cluster it did not start


def test_ray_engine_checks_its_arguments(written, tmp_path):
    from scflow2.engines import RayEngine

    with pytest.raises(scflow2.InputError, match="must be a PoseRefiner or an engine"):
        run_refine_bop("model", written.root, written.results, tmp_path / "o.csv")

    with pytest.raises(scflow2.InputError, match="workers must be a whole number"):
        RayEngine(scflow2.default_model_dir(), workers=0)
    with pytest.raises(scflow2.InputError, match="has no manifest.json"):
        RayEngine(Path("/nonexistent"))


# ---------------------------------------------------------------- without the extra


def test_without_ray_the_cli_says_how_to_install_it_and_scflow2_never_imports_it(written, tmp_path):
    code = ("import sys\n"
            "import scflow2, scflow2.cli, scflow2.refine_bop, scflow2.engines\n"
            "assert 'ray' not in sys.modules, 'scflow2 imported ray'\n"
            "sys.modules['ray'] = None  # as if the extra were not installed\n"
            "from scflow2.cli import main\n"
            f"sys.exit(main(['refine-bop', '--dataset', {str(written.root)!r}, '--results', {str(written.results)!r},"
            f" '--out', {str(tmp_path / 'o.csv')!r}, '--engine', 'ray']))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "pip install 'scflow2[ray]'" in proc.stderr and "Traceback" not in proc.stderr


def test_ray_flags_without_the_ray_engine_exit_2(written, tmp_path, capsys):
    from scflow2.cli import EXIT_USAGE, main

    rc = main(["refine-bop", "--dataset", str(written.root), "--results", str(written.results), "--out",
               str(tmp_path / "o.csv"), "--workers", "2"])
    assert rc == EXIT_USAGE and "--address and --workers apply to --engine ray" in capsys.readouterr().err
