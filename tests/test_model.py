"""SCFlow2-Lite in torch: shapes, gradients, the dense SE(3) layer, torch/numpy parity of the
shared geometry, and a tiny overfit run."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from scflow2.geometry import apply_pose_update as np_update  # noqa: E402
from scflow2.geometry import make_pose as np_make_pose  # noqa: E402
from scflow2.geometry import pose_update_target, random_rotation, rot6d_to_matrix as np_rot6d, se3_exp as np_exp  # noqa: E402
from scflow2.refine.induced_flow import pose_induced_flow as np_flow  # noqa: E402
from scflow2.refine.pose_update import compose_pose as np_compose  # noqa: E402
from scflow2_training.data.dataset import SyntheticPoseDataset  # noqa: E402
from scflow2_training.loop.loss import sequence_loss  # noqa: E402
from scflow2_training.data.meshes import procedural_zoo  # noqa: E402
from scflow2_training.model import ModelConfig, PoseUpdateMode, SCFlow2Lite, compose_pose  # noqa: E402
from scflow2_training.model.config import DepthResidual  # noqa: E402
from scflow2_training.model.geometry import (  # noqa: E402
    apply_pose_update, pose_induced_flow, project, rot6d_to_matrix, se3_exp,
)
from scflow2_training.model.correlation import build_pyramid, lookup, lookup_grid_sample  # noqa: E402
from scflow2_training.model.se3_layer import cholesky_solve6, gauss_newton_field, gauss_newton_step, refined_field  # noqa: E402


@pytest.fixture(scope="module")
def batch():
    ds = SyntheticPoseDataset(procedural_zoo(6, seed=0), seed=0)
    items = [ds[i] for i in range(3)]
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def test_forward_shapes(batch):
    torch.manual_seed(0)
    model = SCFlow2Lite(ModelConfig())
    out = model(batch, iters=3)
    assert len(out["poses"]) == 3 and out["poses"][0].shape == (3, 4, 4)
    assert out["aux_flows"][0].shape == (3, 2, 16, 16)
    assert all(torch.isfinite(P).all() for P in out["poses"])
    assert 0.8e6 < sum(p.numel() for p in model.parameters()) < 2e6


@pytest.mark.parametrize("mode", list(PoseUpdateMode))
def test_gradients_reach_every_parameter(batch, mode):
    torch.manual_seed(0)
    model = SCFlow2Lite(ModelConfig(pose_update=mode))
    with torch.no_grad():  # move the zero-initialised heads off zero so every path carries gradient
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    loss, _ = sequence_loss(model(batch, iters=2), batch, 8)
    loss.backward()
    unused = {"pose_head"} if mode is PoseUpdateMode.GAUSS_NEWTON else set()
    missing = [n for n, p in model.named_parameters()
               if n.split(".")[0] not in unused and (p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0)]
    assert not missing, missing


def test_cholesky_matches_solve():
    g = torch.Generator().manual_seed(0)
    A = torch.randn(10, 6, 6, generator=g, dtype=torch.float64)
    H = A @ A.transpose(1, 2) + 0.5 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(10, 6, generator=g, dtype=torch.float64)
    np.testing.assert_allclose(cholesky_solve6(H, b).numpy(), torch.linalg.solve(H, b).numpy(), atol=1e-10)


def test_gather_lookup_equals_grid_sample():
    """The exported lookup (one gather a level) is the bilinear, zero-padded grid_sample lookup,
    also for windows partly or wholly off the map (flows of up to 30 cells)."""
    g = torch.Generator().manual_seed(0)
    for side in (16, 15):  # an odd grid: the levels' floored sides (15, 7, 3)
        pyramid = [torch.randn(2, (side >> lvl) ** 2, side * side, generator=g, dtype=torch.float64) for lvl in range(3)]
        for scale in (0.5, 4.0, 30.0):
            flow = torch.randn(2, 2, side, side, generator=g, dtype=torch.float64) * scale
            np.testing.assert_allclose(lookup(pyramid, flow, 3).numpy(), lookup_grid_sample(pyramid, flow, 3).numpy(),
                                       atol=1e-12)


def test_pyramid_is_the_pooled_all_pairs_volume():
    """Level l (real positions of the pooled features against rendered cells) equals the all-pairs
    volume <f_ren_i, f_real_q> / sqrt(C) average-pooled 2^l x over the real positions."""
    g = torch.Generator().manual_seed(2)
    f_ren, f_real = (torch.randn(2, 12, 16, 16, generator=g, dtype=torch.float64) for _ in range(2))
    full = torch.einsum("bci,bcj->bij", f_ren.reshape(2, 12, 256), f_real.reshape(2, 12, 256)) / 12**0.5
    for lvl, level in enumerate(build_pyramid(f_ren, f_real, 3)):
        side = 16 // 2**lvl
        pooled = torch.nn.functional.avg_pool2d(full.reshape(512, 1, 16, 16), 2**lvl) if lvl else full.reshape(512, 1, 16, 16)
        np.testing.assert_allclose(level.numpy(), pooled.reshape(2, 256, side * side).transpose(1, 2).numpy(), atol=1e-12)


def test_cells_last_solve_equals_the_reference_step():
    """gauss_newton_field (the exported, cells-last form) = gauss_newton_step + refined_field."""
    g = torch.Generator().manual_seed(1)
    B, n, E = 2, 64, 8
    X1 = torch.randn(B, n, 3, generator=g, dtype=torch.float64) * 0.04 + torch.tensor([0.01, -0.02, 0.6], dtype=torch.float64)
    delta = torch.randn(B, n, 3, generator=g, dtype=torch.float64)
    weight = torch.rand(B, n, 3, generator=g, dtype=torch.float64)
    ae = torch.randn(B, n, E, generator=g, dtype=torch.float64)
    valid = (torch.rand(B, n, generator=g) > 0.2).to(torch.float64)
    K = torch.tensor([[40.0, 0, 7.5], [0, 40.0, 7.5], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    R = torch.linalg.matrix_exp(torch.tensor([[0, -0.1, 0.2], [0.1, 0, -0.3], [-0.2, 0.3, 0]], dtype=torch.float64)).expand(B, 3, 3)
    t = torch.randn(B, 3, generator=g, dtype=torch.float64) * 0.01
    dx, dx_global = gauss_newton_step(X1, delta, weight, ae, valid, K, DepthResidual.METRIC, 2.5, 1e-4)
    R_i, t_i = refined_field(dx, R, t)
    ref = torch.cat([R_i.reshape(B, n, 9), 10 * t_i, dx, valid[..., None]], -1).transpose(1, 2)
    cols = lambda x: x.transpose(1, 2)  # noqa: E731
    field, glob = gauss_newton_field(X1, cols(delta), cols(weight), cols(ae), valid[:, None], K, R, t, 2.5, 1e-4)
    np.testing.assert_allclose(field.numpy(), ref.numpy(), atol=1e-10)
    np.testing.assert_allclose(glob.numpy(), dx_global.numpy(), atol=1e-10)


def test_gauss_newton_recovers_known_small_motion():
    """Exact correspondences, uniform weights: < 0.1 mm and < 0.01 deg (two GN steps)."""
    g = torch.Generator().manual_seed(0)
    X0 = torch.randn(1, 256, 3, generator=g, dtype=torch.float64) * 0.04 + torch.tensor([0.02, -0.01, 0.6], dtype=torch.float64)
    K = torch.tensor([[[70.0, 0, 7.5], [0, 70.0, 7.5], [0, 0, 1]]], dtype=torch.float64)
    xi = torch.tensor([[0.004, -0.003, 0.006, 0.02, -0.015, 0.01]], dtype=torch.float64)
    Rt, tt = se3_exp(xi)
    Xt = X0 @ Rt.transpose(1, 2) + tt[:, None]
    R, t = torch.eye(3, dtype=torch.float64)[None], torch.zeros(1, 3, dtype=torch.float64)
    for _ in range(2):
        X1 = X0 @ R.transpose(1, 2) + t[:, None]
        dz = (Xt[..., 2] - X1[..., 2]) * K[:, 0, 0, None] / X1[..., 2]  # metric z in pixel-equivalent units
        delta = torch.cat([project(K, Xt) - project(K, X1), dz[..., None]], -1)
        ones = torch.ones(1, 256, 3, dtype=torch.float64)
        _, dxg = gauss_newton_step(X1, delta, ones, torch.zeros(1, 256, 8, dtype=torch.float64), ones[..., 0], K,
                                   DepthResidual.METRIC, 1e-6, 0.0)
        dR, dt = se3_exp(dxg)
        R, t = dR @ R, (dR @ t[..., None])[..., 0] + dt
    assert (t - tt).norm().item() < 1e-4
    ang = torch.rad2deg(torch.acos(((R.transpose(1, 2) @ Rt).diagonal(dim1=1, dim2=2).sum() - 1).clamp(-2, 2) / 2))
    assert ang.item() < 0.01


def test_official_inverse_depth_residual_is_biased():
    """The official kernel's mixed z residual does not converge to the true motion (D5)."""
    g = torch.Generator().manual_seed(1)
    X0 = torch.randn(1, 256, 3, generator=g, dtype=torch.float64) * 0.04 + torch.tensor([0.0, 0.0, 0.7], dtype=torch.float64)
    K = torch.tensor([[[70.0, 0, 7.5], [0, 70.0, 7.5], [0, 0, 1]]], dtype=torch.float64)
    xi = torch.tensor([[0.0, 0.0, 0.01, 0.0, 0.0, 0.0]], dtype=torch.float64)
    Rt, tt = se3_exp(xi)
    Xt = X0 @ Rt.transpose(1, 2) + tt[:, None]
    delta = torch.cat([project(K, Xt) - project(K, X0), (Xt[..., 2] - X0[..., 2])[..., None]], -1)
    ones = torch.ones(1, 256, 3, dtype=torch.float64)
    _, dxg = gauss_newton_step(X0, delta, ones, torch.zeros(1, 256, 8, dtype=torch.float64), ones[..., 0], K,
                               DepthResidual.OFFICIAL_INVERSE, 1e-6, 0.0)
    assert abs(dxg[0, 2].item() - 0.01) > 1e-3


def test_torch_geometry_matches_numpy(rng):
    R = random_rotation(rng, 8)
    P = np_make_pose(R, np.c_[rng.uniform(-0.1, 0.1, (8, 2)), rng.uniform(0.4, 1.0, 8)])
    Q = np_make_pose(random_rotation(rng, 8), np.c_[rng.uniform(-0.1, 0.1, (8, 2)), rng.uniform(0.4, 1.0, 8)])
    dR, dt = pose_update_target(P, Q)
    t = lambda a: torch.from_numpy(np.asarray(a))  # noqa: E731
    np.testing.assert_allclose(apply_pose_update(t(P), t(dR), t(dt)).numpy(), np_update(P, dR, dt), atol=1e-12)
    np.testing.assert_allclose(apply_pose_update(t(P), t(dR), t(dt)).numpy(), Q, atol=1e-12)  # round trip
    r6 = rng.normal(size=(8, 6))
    np.testing.assert_allclose(rot6d_to_matrix(t(r6)).numpy(), np_rot6d(r6), atol=1e-12)
    xi = rng.normal(scale=0.3, size=(8, 6))
    Rx, tx = se3_exp(t(xi))
    np.testing.assert_allclose(Rx.numpy(), np_exp(xi)[:, :3, :3], atol=1e-12)
    np.testing.assert_allclose(tx.numpy(), np_exp(xi)[:, :3, 3], atol=1e-12)
    xyz = rng.normal(scale=0.05, size=(8, 16, 16, 3))
    valid = rng.uniform(size=(8, 16, 16)) > 0.3
    K = np.array([[70.0, 0, 7.5], [0, 70.0, 7.5], [0, 0, 1]])
    want = np.stack([np_flow(xyz[b], valid[b], K, P[b], Q[b]) for b in range(8)]).transpose(0, 3, 1, 2)
    got = pose_induced_flow(t(xyz), t(valid.astype(np.float64)), t(np.broadcast_to(K, (8, 3, 3)).copy()), t(P), t(Q))
    np.testing.assert_allclose(got.numpy(), want, atol=1e-9)
    for mode in PoseUpdateMode:
        dxg = rng.normal(scale=0.01, size=(8, 6))
        from scflow2_training.model.geometry import relative_field

        fR, ft = relative_field(t(P), t(Q))
        want = np_compose(mode.value, Q, P, dxg, r6, dt)
        got = compose_pose(mode, t(Q), t(P), fR, ft, t(dxg), t(r6), t(dt))
        np.testing.assert_allclose(got.numpy(), want, atol=1e-10)


def test_tiny_overfit_drives_loss_down():
    torch.manual_seed(0)
    ds = SyntheticPoseDataset(procedural_zoo(4, seed=1), seed=3, curriculum=None)
    items = [ds[i] for i in range(4)]
    b = {k: torch.stack([it[k] for it in items]) for k in items[0]}
    model = SCFlow2Lite(ModelConfig(train_iters=2))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    first = None
    for step in range(60):
        loss, logs = sequence_loss(model(b), b, 8)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        first = first if first is not None else float(loss)
    assert float(loss) < first / 3, (first, float(loss))  # gauss_newton (default): 10.3 -> 2.5
