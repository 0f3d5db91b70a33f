"""scripts/probe_appearance.py: the photo with its annotated objects re-drawn replaces exactly the rendered
pixels inside each visible box, and nothing else; interior and outline split those pixels between them."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("moderngl")


def _egl_or_skip():
    import moderngl

    try:
        moderngl.create_standalone_context(backend="egl").release()
    except Exception as e:  # pragma: no cover - machines without EGL / Mesa
        pytest.skip(f"no headless EGL context: {e}")


class _Photo:
    """A BopImage stand-in: a noisy grey photo with one annotated square, its visible box the left half."""

    def __init__(self, K, inst, rgb):
        self.K, self.instances, self._rgb = K, (inst,), rgb

    def load_rgb(self):
        return self._rgb.copy()


def test_pasted_pixels_are_the_render_inside_the_visible_box(script):
    _egl_or_skip()
    from crt6d.model.data.bop import GtInstance
    from crt6d.model.data.mesh import Mesh
    from crt6d.model.data.render import Renderer

    probe = script("probe_appearance")
    W, H = 80, 60
    K = np.array([[100.0, 0, 40.2], [0, 100.0, 30.1], [0, 0, 1]])
    h = 60.0  # half side (mm) at z = 500: the square covers u, v within 40.2 +- 12 and 30.1 +- 12
    v = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
    mesh = Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]), np.full((4, 3), 230, np.uint8), None)
    ren = Renderer(W, H)
    try:
        ren.add_mesh("obj/7", mesh)
        inst = GtInstance(gt_id=0, obj_id=7, R=np.eye(3), t=np.array([0.0, 0.0, 500.0]),
                          bbox_visib=(28, 18, 12, 24))  # the left half of the square only
        rgb = np.random.default_rng(0).integers(40, 60, (H, W, 3)).astype(np.uint8)
        photo = _Photo(K, inst, rgb)
        u, vv = np.arange(W)[None, :], np.arange(H)[:, None]
        square = (np.abs(u - 40.2) < 12) & (np.abs(vv - 30.1) < 12)
        in_box = (u >= 28) & (u <= 40) & (vv >= 18) & (vv <= 42)

        same = probe.PastedImage(photo, "photo", ren, {7}).load_rgb()
        assert np.array_equal(same, rgb)
        pasted = probe.PastedImage(photo, "paste", ren, {7}).load_rgb()
        changed = np.any(pasted != rgb, axis=-1)
        np.testing.assert_array_equal(changed, square & in_box)  # the render, only inside the visible box
        assert pasted[changed].min() > 100  # the bright square, not the grey photo
        inner = np.any(probe.PastedImage(photo, "interior", ren, {7}).load_rgb() != rgb, axis=-1)
        band = np.any(probe.PastedImage(photo, "outline", ren, {7}).load_rgb() != rgb, axis=-1)
        assert inner.any() and band.any() and not (inner & band).any()
        np.testing.assert_array_equal(inner | band, changed)
        # an object the checkpoint does not know is left as photographed
        assert np.array_equal(probe.PastedImage(photo, "paste", ren, {8}).load_rgb(), rgb)
    finally:
        ren.release()


def test_unknown_mode_is_refused(script, capsys):
    probe = script("probe_appearance")
    with pytest.raises(SystemExit) as e:
        probe.main(["--modes", "photo,sepia"])
    assert e.value.code == 2
    assert "--modes" in capsys.readouterr().err
