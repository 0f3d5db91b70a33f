"""Multi-scale deformable attention against a naive loop with hand-written bilinear interpolation."""

import math

import torch

from crt6d.model.deform_attn import MSDeformAttn


def bilinear(img, x, y):
    """img [C,H,W]; x, y continuous pixel coords (pixel centres at integers); zeros outside."""
    C, H, W = img.shape
    x0, y0 = math.floor(x), math.floor(y)
    out = torch.zeros(C, dtype=img.dtype)
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            w = (1 - abs(x - xi)) * (1 - abs(y - yi))
            if 0 <= xi < W and 0 <= yi < H:
                out += w * img[:, yi, xi]
    return out


def naive(module, query, ref, values):
    B, Q, D = query.shape
    H, L, P = module.n_heads, module.n_levels, module.n_points
    C = D // H
    out = torch.zeros(B, Q, D, dtype=query.dtype)
    for b in range(B):
        vproj = [module.value_proj(v[b].flatten(1).T).T.reshape(D, *v.shape[-2:]) for v in values]
        for q in range(Q):
            off = module.sampling_offsets(query[b, q]).view(H, L, P, 2)
            logits = module.attention_weights(query[b, q]).view(H, L * P)
            attn = torch.softmax(logits, -1).view(H, L, P)
            for h in range(H):
                acc = torch.zeros(C, dtype=query.dtype)
                for l in range(L):
                    Hl, Wl = values[l].shape[-2:]
                    for p in range(P):
                        # normalised location -> pixel: x_pix = loc * W - 0.5
                        lx = ref[b, q, 0] + off[h, l, p, 0] / Wl
                        ly = ref[b, q, 1] + off[h, l, p, 1] / Hl
                        val = bilinear(vproj[l][h * C:(h + 1) * C], float(lx * Wl - 0.5), float(ly * Hl - 0.5))
                        acc += attn[h, l, p] * val
                out[b, q, h * C:(h + 1) * C] = acc
    return module.output_proj(out)


def test_matches_naive_including_outside_points():
    torch.manual_seed(0)
    m = MSDeformAttn(d_model=16, n_levels=3, n_heads=2, n_points=3).double()
    with torch.no_grad():  # random, large offsets so many samples fall outside the maps
        for p in m.parameters():
            p.normal_(0, 0.5)
        m.sampling_offsets.weight.normal_(0, 3.0)
    B, Q = 2, 5
    query = torch.randn(B, Q, 16, dtype=torch.float64)
    ref = torch.rand(B, Q, 2, dtype=torch.float64) * 1.4 - 0.2  # some references outside [0,1]
    values = [torch.randn(B, 16, 8, 8, dtype=torch.float64), torch.randn(B, 16, 4, 4, dtype=torch.float64),
              torch.randn(B, 16, 2, 3, dtype=torch.float64)]
    out, loc, w = m(query, ref, values)
    assert ((loc < 0) | (loc > 1)).any(), "test must include samples outside the maps"
    with torch.no_grad():
        ref_out = naive(m, query, ref, values)
    torch.testing.assert_close(out, ref_out, atol=1e-9, rtol=1e-9)
    assert torch.allclose(w.sum((-1, -2)), torch.ones(B, Q, 2, dtype=torch.float64))


def test_constructor_validates():
    import pytest

    with pytest.raises(ValueError):
        MSDeformAttn(d_model=30, n_heads=8)
