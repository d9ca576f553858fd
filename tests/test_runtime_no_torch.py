"""The runtime package imports and renders with torch made unimportable."""

import subprocess
import sys
import textwrap


def test_runtime_imports_and_renders_without_torch():
    code = textwrap.dedent(
        """
        import sys
        class _Block:
            def find_spec(self, name, path=None, target=None):
                if name == "torch" or name.startswith("torch."):
                    raise ImportError("torch is blocked in this test")
        sys.meta_path.insert(0, _Block())
        import numpy as np, trimesh
        import scflow2
        from scflow2.render import render
        from scflow2.refine.crop import crop_box_from_pose
        from scflow2.geometry import make_pose
        pm = scflow2.PreparedMesh(trimesh.creation.box(extents=(0.1, 0.1, 0.1)))
        K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        T = make_pose(np.eye(3), [0, 0, 0.5])
        box = crop_box_from_pose(pm, K, T, 1.1, 128)
        r = render(pm, box.K_crop(K), T, (128, 128))
        assert r.mask.sum() > 1000
        assert "torch" not in sys.modules
        print("ok")
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")
