"""Tracking benchmark (scflow2_training.bench.track): its metrics on a hand-made trajectory of
known answers, the targets table, the --config reader and a tiny run end to end."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from scflow2 import TrackerConfig
from scflow2_training.bench import track

D = 0.1  # diameter, metres: good = ADD(-S) < 10 mm


def _hand_made():
    """20 frames, hidden 8-11: good before, wrong while hidden, wrong on 12-13, good from 14."""
    add = np.array([1.0] * 8 + [50.0] * 4 + [30.0, 30.0] + [2.0] * 6) / 1e3
    hidden = np.zeros(20, bool)
    hidden[8:12] = True
    status = ["tracking"] * 9 + ["predicted"] + ["lost"] * 3 + ["tracking"] * 7
    ms = np.array([100.0] + [10.0] * 18 + [50.0])
    return add, hidden, status, ms


def test_metrics_of_a_hand_made_trajectory():
    add, hidden, status, ms = _hand_made()
    m = track.sequence_metrics(add, D, hidden, status, ms, edge=5)
    assert m["share_good"] == pytest.approx(14 / 16)  # 16 visible frames, 12 and 13 wrong
    assert m["share_good_tracking"] == pytest.approx(14 / 16)
    assert m["share_tracking"] == pytest.approx(15 / 16)  # frame 12 is lost
    assert m["first_add_s_mm"] == pytest.approx(1.0) and m["last_add_s_mm"] == pytest.approx(2.0)
    assert m["drift_mm"] == pytest.approx(1.0)
    assert (m["first_ms"], m["median_ms"], m["max_ms"]) == (100.0, 10.0, 50.0)
    assert m["hidden_frames"] == [8, 12]
    assert m["frames_to_untracked"] == 2 and m["frames_to_lost"] == 3  # frames 9 and 10
    assert m["frames_to_relock"] == 3  # frame 14, the third after the stretch
    assert m["confident_wrong_hidden"] == 1 and m["tracking_hidden"] == 1  # frame 8
    assert m["wrong_tracking_frames"] == 1  # frame 13
    assert "share_good_adds" not in m
    # the ADD-S share: the shape's fit, here right on every visible frame but 12
    adds = np.where(np.arange(20) == 12, 0.03, 0.001)
    assert track.sequence_metrics(add, D, hidden, status, ms, edge=5, adds_m=adds)["share_good_adds"] == pytest.approx(15 / 16)
    # weak directions flagged on frames 13-15: frame 13, tracking and wrong, is then not "wrong, unflagged"
    weak = np.where((np.arange(20) >= 13) & (np.arange(20) <= 15), 1, 0)
    assert "share_flagged" not in m
    flagged = track.sequence_metrics(add, D, hidden, status, ms, edge=5, weak_dofs=weak)
    assert flagged["share_flagged"] == pytest.approx(3 / 16) and flagged["wrong_unflagged"] == 0
    assert track.sequence_metrics(add, D, hidden, status, ms, edge=5, weak_dofs=np.zeros(20))["wrong_unflagged"] == 1


def test_metrics_without_a_status_and_lost_before_the_stretch():
    add, hidden, status, ms = _hand_made()
    icp = track.sequence_metrics(add, D, hidden, None, ms, edge=5)
    assert icp["frames_to_lost"] is None and icp["frames_to_untracked"] is None
    assert icp["frames_to_relock"] == 3 and icp["confident_wrong_hidden"] == 4
    early = ["tracking"] * 7 + ["lost"] * 5 + ["tracking"] * 8
    m = track.sequence_metrics(add, D, hidden, early, ms, edge=5)
    assert m["frames_to_lost"] == 0 and m["frames_to_untracked"] == 0 and m["confident_wrong_hidden"] == 0
    never = track.sequence_metrics(np.full(20, 0.05), D, hidden, ["tracking"] * 20, ms)
    assert never["frames_to_lost"] is None and never["frames_to_relock"] is None and never["share_good"] == 0.0
    plain = track.sequence_metrics(add, D, np.zeros(20, bool), None)
    assert "frames_to_lost" not in plain and "median_ms" not in plain


def test_targets_table():
    add, hidden, status, ms = _hand_made()
    res = {"hidden": {"scflow2": track.sequence_metrics(add, D, hidden, status, ms),
                      "icp": track.sequence_metrics(add + 0.02, D, hidden, None, ms)},
           "slow-object": {"scflow2": track.sequence_metrics(np.full(20, 0.001), D, np.zeros(20, bool), None, ms)}}
    rows = {(r["sequence"], r["target"].split()[0]): r["pass"] for r in track.targets(res)}
    assert rows[("hidden", "median")] and rows[("hidden", "lost")] and not rows[("hidden", "no")]
    assert rows[("hidden", "more")] and rows[("slow-object", ">=")] and rows[("slow-object", "drift")]
    assert ("slow-object", "more") not in rows and ("hidden", ">=") not in rows
    res["hidden"]["icp"] = res["hidden"]["scflow2"]
    tie = next(r for r in track.targets(res) if r["sequence"] == "hidden" and r["target"].startswith("more"))
    assert tie["pass"] is None and "(tie; median ADD(-S) 1.5 vs 1.5 mm)" in tie["value"]  # median of the visible 8 x 1, 6 x 2, 2 x 30 mm


def test_tracker_config_from_json(tmp_path):
    assert track.tracker_config(None) == TrackerConfig()
    assert track.tracker_config('{"iterations": 1, "damping": 0.5}') == TrackerConfig(iterations=1, damping=0.5)
    path = tmp_path / "cfg.json"
    path.write_text('{"lost_after": 2}')
    assert track.tracker_config(str(path)).lost_after == 2
    with pytest.raises(ValueError, match="unknown TrackerConfig fields"):
        track.tracker_config('{"iters": 1}')
    with pytest.raises(SystemExit):
        track.parse_args(["--config", '{"iters": 1}'])


def test_tiny_run_writes_its_reports(tmp_path):
    icp = importlib.util.find_spec("open3d") is not None
    argv = ["--out", str(tmp_path), "--frames", "6", "--sequences", "hidden", "slow-object", "--no-progress"]
    data = track.main(argv + ([] if icp else ["--no-icp"]))
    for name in ("track.json", "track.md", "track.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    saved = json.loads((tmp_path / "track.json").read_text())
    assert saved["meta"]["frames"] == 6 and saved["meta"]["sequences"] == ["hidden", "slow-object"]
    assert list(saved["results"]) == ["hidden", "slow-object"]
    hid = saved["results"]["hidden"]["scflow2"]
    assert hid["hidden_frames"] == [2, 4] and saved["sequences"]["hidden"]["hidden_frames"] == [2, 4]
    assert len(saved["per_frame"]["slow-object"]["scflow2"]["add_s_mm"]) == 6
    assert ("icp" in saved["results"]["hidden"]) == icp
    assert saved["sequences"]["hidden"]["mesh"] != saved["sequences"]["slow-object"]["mesh"]
    md = (tmp_path / "track.md").read_text()
    assert saved["meta"]["command"] in md and "## Targets" in md and "| hidden |" in md
    assert data["targets"] == saved["targets"]
    sw = saved["meta"]["software"]  # what the shares depend on beside the code: the CPU and the libraries' versions
    assert sw["cpu"] and sw["numpy"] == np.__version__ and f"onnxruntime {sw['onnxruntime']}" in md


def test_frames_rendered_up_front_are_the_frames_the_sequence_renders():
    from scflow2 import PoseRefiner, default_model_dir
    from scflow2_training.data.sequence import make_sequence, profile_sources

    src = profile_sources(["slow-object"])[0]
    seq = make_sequence(src.mesh, "slow-object", frames=3, seed=0)
    frames, ms = track.render_frames(seq)
    assert len(frames) == len(ms) == 3 and all(t > 0 for t in ms)
    for fr, again in zip(frames, seq):
        assert fr.clean_depth is None and fr.index == again.index
        assert np.array_equal(fr.rgb, again.rgb) and np.array_equal(fr.depth, again.depth)
    rec = track.track_frames(seq, frames, src, PoseRefiner.from_onnx(default_model_dir()), TrackerConfig(), 0)
    assert len(rec["ms"]) == len(rec["add_s_mm"]) == 3 and rec["status"][0] == "tracking"
