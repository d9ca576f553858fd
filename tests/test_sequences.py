"""Synthetic RGB-D sequences (scflow2_training.data.sequence): reproducible from the seed, ground
truth that matches the renders, the profile's peak speeds, the hidden stretch, the occluder
crossing and the BOP-style writer read back."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
import trimesh

from scflow2.bop import pose_from_mm
from scflow2.render import render
from scflow2_training.data.sequence import PROFILES, Z_RANGE_M, event_frames, make_sequence, profile_sources, write_sequence

SIZE = (240, 320)  # (H, W): small frames keep the tests fast


@pytest.fixture(scope="module")
def hidden_seq(bumpy_mesh):
    return make_sequence(bumpy_mesh, dataclasses.replace(PROFILES["hidden"], hidden_frames=4), frames=16, seed=3, size=SIZE)


@pytest.fixture(scope="module")
def hidden_frames(hidden_seq):
    return list(hidden_seq)


def test_same_seed_same_sequence_other_seed_another(bumpy_mesh):
    a = make_sequence(bumpy_mesh, "medium-camera", frames=12, seed=5, size=SIZE)
    b = make_sequence(bumpy_mesh, "medium-camera", frames=12, seed=5, size=SIZE)
    c = make_sequence(bumpy_mesh, "medium-camera", frames=12, seed=6, size=SIZE)
    assert np.array_equal(a.T_cam_obj, b.T_cam_obj) and not np.allclose(a.T_cam_obj, c.T_cam_obj)
    for i in (0, 7):
        fa, fb = a.frame(i), b.frame(i)
        assert np.array_equal(fa.rgb, fb.rgb) and np.array_equal(fa.depth, fb.depth)
    assert np.array_equal(a.frame(7).depth, list(b)[7].depth)  # random access = iteration


def test_ground_truth_matches_the_renders(hidden_seq, hidden_frames):
    for fr in hidden_frames[:3]:
        alone = render(hidden_seq.mesh, hidden_seq.K, fr.T_cam_obj, SIZE)
        v = fr.visible
        assert v.sum() > 200 and not (v & ~alone.mask).any()
        assert np.array_equal(alone.depth[v], fr.clean_depth[v])
        ok = v & (fr.depth > 0)
        assert ok.sum() > 0.5 * v.sum()
        assert np.median(np.abs(fr.depth[ok] - alone.depth[ok])) < 0.004  # sensor noise, metres


def test_hidden_stretch_shows_no_object_pixel(hidden_seq, hidden_frames):
    hid = np.flatnonzero(hidden_seq.hidden)
    assert len(hid) == 4 and np.array_equal(hid, np.arange(hid[0], hid[0] + 4))
    assert all(hidden_frames[i].visible.sum() == 0 and hidden_frames[i].visib_fract == 0 for i in hid)
    assert hidden_frames[hid[0] - 1].visible.sum() > 0 and hidden_frames[hid[-1] + 1].visible.sum() > 0
    assert all(fr.visib_fract > 0.2 for fr in hidden_frames if not fr.hidden)
    assert [fr.hidden for fr in hidden_frames] == hidden_seq.hidden.tolist()


def test_profiles_peak_speeds_and_view(bumpy_mesh):
    for name in ("fast-object", "fast-camera"):
        p = PROFILES[name]
        seq = make_sequence(bumpy_mesh, name, frames=30, seed=1, size=(480, 640))
        assert seq.peaks["object_m_s"] == pytest.approx(p.object_speed_m_s, rel=1e-3, abs=1e-6)
        assert seq.peaks["object_deg_s"] == pytest.approx(p.object_rate_deg_s, rel=0.01, abs=1e-6)
        assert seq.peaks["camera_m_s"] == pytest.approx(p.camera_speed_m_s, rel=1e-3, abs=1e-6)
        assert seq.peaks["camera_deg_s"] == pytest.approx(p.camera_rate_deg_s, rel=0.01, abs=1e-6)
        z = seq.T_cam_obj[:, 2, 3]
        assert z.min() > Z_RANGE_M[0] - 0.1 and z.max() < Z_RANGE_M[1] + 0.1
    with pytest.raises(ValueError, match="frames"):
        make_sequence(bumpy_mesh, "slow-object", frames=1)


def test_occluder_crossing_hides_part_of_the_object(bumpy_mesh):
    seq = make_sequence(bumpy_mesh, "occluder", frames=24, seed=2, size=SIZE)
    _, crossings = event_frames(seq.profile, 24)
    a, b = crossings[0]
    visib = [seq.frame(i).visib_fract for i in range(a, b)]
    assert 0.0 < min(visib) < 0.9 and not seq.hidden.any()


def test_events_and_profile_meshes():
    hidden, crossings = event_frames(PROFILES["hidden"], 300)
    assert hidden.sum() == 10 and np.flatnonzero(hidden)[0] == 145 and crossings == []
    hidden, crossings = event_frames(PROFILES["occluder"], 300)
    assert not hidden.any() and crossings == [(80, 120), (180, 220)]
    fakes = [type("Src", (), {"name": f"m{k}"})() for k in range(40)]
    picks = profile_sources(list(PROFILES), 0, fakes)
    assert len({p.name for p in picks}) == len(PROFILES)
    assert profile_sources(["hidden"], 0, fakes)[0] is picks[list(PROFILES).index("hidden")]
    with pytest.raises(ValueError, match="unknown profiles"):
        profile_sources(["walk"], 0, fakes)


def test_bop_style_writer_reads_back(tmp_path, hidden_seq, hidden_frames):
    info = write_sequence(hidden_seq, tmp_path, progress=False)
    n = len(hidden_seq)
    assert sorted(p.name for p in (tmp_path / "rgb").iterdir()) == [f"{i:06d}.png" for i in range(n)]
    gt = json.loads((tmp_path / "scene_gt.json").read_text())
    cam = json.loads((tmp_path / "scene_camera.json").read_text())
    for i in (0, n - 1):
        e = gt[str(i)][0]
        assert e["obj_id"] == 1
        assert np.allclose(pose_from_mm(e["cam_R_m2c"], e["cam_t_m2c"]), hidden_frames[i].T_cam_obj, atol=1e-9)
        assert np.allclose(np.reshape(cam[str(i)]["cam_K"], (3, 3)), hidden_seq.K)
        png = cv2.imread(str(tmp_path / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16
        depth_m = png * cam[str(i)]["depth_scale"] / 1000.0
        assert np.abs(depth_m - hidden_frames[i].depth).max() < 0.6e-4
        rgb = cv2.cvtColor(cv2.imread(str(tmp_path / "rgb" / f"{i:06d}.png")), cv2.COLOR_BGR2RGB)
        assert np.array_equal(rgb, hidden_frames[i].rgb)
    mesh = trimesh.load(tmp_path / "mesh.ply", process=False)
    assert np.allclose(mesh.vertices, hidden_seq.mesh.vertices, atol=1e-6)  # metres
    assert info["hidden_frames"] == [int(np.flatnonzero(hidden_seq.hidden)[0]), int(np.flatnonzero(hidden_seq.hidden)[-1]) + 1]
    assert json.loads((tmp_path / "sequence.json").read_text())["mesh_units"] == "m" and info["render_ms"] > 0
