"""Native CPU kernels: patch kNN against a NumPy brute force, gather-add-max against PyTorch, and the
model with and without them."""

import numpy as np
import pytest
import torch

from cmgpipe.models.cmgnet import native
from cmgpipe.models.cmgnet.layers import gather_add_max
from cmgpipe.models.cmgnet.neighbours import PatchNeighbours


def brute_knn(p: np.ndarray, m: int, n: int, k: int, include_self: bool) -> np.ndarray:
    """(B, N, 3) → (B, m, k): stable argsort of float64 distances (ties by index), self first/excluded."""
    d = ((p[:, :m, None, :].astype(np.float64) - p[:, None, :n, :]) ** 2).sum(-1)
    i = np.arange(m)
    d[:, i, i] = -1.0 if include_self else np.inf
    return np.argsort(d, axis=-1, kind="stable")[..., :k]


def _patches(b=6, n=300, seed=0):
    g = np.random.default_rng(seed)
    uv = g.uniform(-1, 1, (b, n, 2))
    z = 0.3 * np.sin(3 * uv[..., :1]) * uv[..., 1:]  # a curved surface patch, like CMG-Net's inputs
    return np.concatenate([uv, z], -1).astype(np.float32)


@pytest.fixture
def lib():
    lib = native.native_library()
    if lib is None:
        pytest.skip("no C compiler: the native kNN kernel is not built here")
    return lib


@pytest.mark.parametrize(
    "m,n,k,include_self",
    [
        (300, 300, 33, True),
        (200, 300, 32, False),
        (120, 200, 16, False),
        (300, 300, 1, True),
        (50, 60, 59, False),
    ],
)
def test_native_matches_brute_force(lib, m, n, k, include_self):
    p = _patches()
    got = PatchNeighbours(torch.from_numpy(p))(m, n, k, include_self).numpy()
    ref = brute_knn(p, m, n, k, include_self)
    if include_self:  # sorted: equal rank by rank (random floats have no ties)
        np.testing.assert_array_equal(got, ref)
    else:
        np.testing.assert_array_equal(np.sort(got, -1), np.sort(ref, -1))


@pytest.mark.parametrize("native_on", [True, False])
def test_duplicates_self_first_or_absent(native_on):
    if native_on and native.native_library() is None:
        pytest.skip("no C compiler: the native kNN kernel is not built here")
    p = _patches(b=2, n=80)
    p[:, 40:60] = p[:, :1]  # 21 copies of point 0 (0 and 40…59)
    knn = PatchNeighbours(torch.from_numpy(p), native=native_on)
    assert knn.uses_native == native_on
    full = knn(80, 80, 25, include_self=True).numpy()
    if native_on:  # the kernel puts self first even among exact duplicates
        np.testing.assert_array_equal(full[..., 0], np.broadcast_to(np.arange(80), (2, 80)))
    assert set(full[0, 0, :21]) == {0, *range(40, 60)}  # the duplicates are the nearest
    other = knn(80, 80, 25).numpy()
    assert not (other == np.arange(80)[None, :, None]).any()  # self excluded
    assert set(other[0, 0]) >= set(range(40, 60))


def test_torch_path_agrees_with_native(lib):
    p = torch.from_numpy(_patches(seed=3))
    a, b = PatchNeighbours(p, native=True), PatchNeighbours(p, native=False)
    assert a.uses_native and not b.uses_native
    torch.testing.assert_close(a(300, 300, 17, True), b(300, 300, 17, True))
    sa, sb = a(150, 250, 16).sort(-1).values, b(150, 250, 16).sort(-1).values
    torch.testing.assert_close(sa, sb)
    torch.testing.assert_close(
        a(300, 300, 9, True), b(300, 300, 9, True)
    )  # diagonal restored after exclusion


def test_nan_points_give_valid_indices(lib):
    p = _patches(b=1, n=64)
    p[0, 5] = np.nan
    idx = PatchNeighbours(torch.from_numpy(p))(64, 64, 8, True).numpy()
    assert ((idx >= 0) & (idx < 64)).all()
    assert 5 not in idx[0, :5]  # a NaN point is farther than every finite one
    assert (idx[0, :, 0] == np.arange(64)).all()


def test_bad_query_is_a_clear_error():
    knn = PatchNeighbours(torch.zeros(1, 10, 3))
    with pytest.raises(ValueError, match="does not fit"):
        knn(10, 10, 10)  # 10 others needed, only 9 exist


def test_falls_back_without_compiler(monkeypatch, tmp_path):
    monkeypatch.setenv("CMGPIPE_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "/bin/false")
    native.native_library.cache_clear()
    try:
        assert native.native_library() is None
        assert list(tmp_path.iterdir()) == []  # nothing half-written left behind
        knn = PatchNeighbours(torch.from_numpy(_patches(b=1, n=50)))
        assert not knn.uses_native and knn(50, 50, 5, True).shape == (1, 50, 5)
        monkeypatch.setenv("CMGPIPE_NATIVE", "0")
        monkeypatch.delenv("CC")
        native.native_library.cache_clear()
        assert native.native_library() is None
    finally:
        native.native_library.cache_clear()


def test_many_ties_and_all_equal(lib):
    g = np.stack(np.meshgrid(np.arange(12), np.arange(12), indexing="ij"), -1).reshape(-1, 2)
    grid = np.concatenate([g, np.zeros((144, 1))], -1)[None].astype(np.float32)  # exact distance ties
    got = PatchNeighbours(torch.from_numpy(grid))(144, 144, 13, True).numpy()
    np.testing.assert_array_equal(got, brute_knn(grid, 144, 144, 13, True))  # ties by index, as documented
    same = np.zeros((1, 200, 3), np.float32)  # every point equal: no quadratic blow-up, self first
    got = PatchNeighbours(torch.from_numpy(same))(200, 200, 16, True).numpy()
    np.testing.assert_array_equal(got[0, :, 0], np.arange(200))
    np.testing.assert_array_equal(got[0, 150, 1:], np.arange(15))


def test_thread_count_does_not_change_neighbours(lib):
    p = torch.from_numpy(_patches(b=8, n=300, seed=5))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = PatchNeighbours(p)(300, 300, 20, True)
        torch.set_num_threads(max(2, before))
        many = PatchNeighbours(p)(300, 300, 20, True)
    finally:
        torch.set_num_threads(before)
    torch.testing.assert_close(one, many)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("indexed", [True, False])
def test_gather_add_max_matches_pytorch(lib, dtype, indexed):
    g = torch.Generator().manual_seed(0)
    r, k, c, rows = 37, 9, 70, 50
    q = torch.randn(rows if indexed else r * k, c, generator=g).to(dtype)
    nb = torch.randint(0, rows, (r, k), generator=g) if indexed else None
    d, w = torch.randn(r, k, 3, generator=g), torch.randn(c, 3, generator=g)
    edges = q[nb].float() if indexed else q.float().view(r, k, c)
    ref = (edges + d @ w.t()).amax(dim=1)  # float32 reference
    with torch.inference_mode():
        got = gather_add_max(q.clone(), nb, d, w)
        slow = gather_add_max(q.clone(), nb, d, w, native=False)
    assert got.dtype == slow.dtype == dtype and got.shape == (r, c)
    tol = 1e-5 if dtype == torch.float32 else 0.05
    torch.testing.assert_close(got.float(), ref, atol=tol, rtol=tol)
    torch.testing.assert_close(slow.float(), ref, atol=tol * 4, rtol=tol * 4)


def test_model_with_and_without_native_kernels(lib):
    from cmgpipe.models.cmgnet.config import CMGNetConfig
    from cmgpipe.models.cmgnet.network import CMGNet

    cfg = CMGNetConfig(
        patch_size=64,
        knn_small=4,
        knn_large=8,
        hier_k=(8, 8, 4, 4),
        decoder_k=4,
        qstn=(16, 32, 64, 32, 16),
        lfe_transition=6,
        lfe_growth=4,
        lfe_layers=2,
        lfe_blocks=2,
        phi3=(16, 24),
        hier_global=(32, 16),
        code=16,
        pos_dim=8,
        decoder_hidden=16,
        decoder_blocks=2,
    )
    torch.manual_seed(0)
    m = CMGNet(cfg).eval()
    x = torch.from_numpy(_patches(b=5, n=64, seed=2))
    with torch.inference_mode():
        a = m.set_native(True)(x)[0]
        b = m.set_native(False)(x)[0]
    assert (a - b).abs().max() < 1e-4


@pytest.mark.parametrize("x_dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("autocast", [False, True])
@pytest.mark.parametrize("per_centre", [False, True])
def test_affine_relu_matches_pytorch(lib, x_dtype, autocast, per_centre):
    from cmgpipe.models.cmgnet.layers import affine_relu

    g = torch.Generator().manual_seed(1)
    x = torch.randn(300, 7, 33, generator=g).to(x_dtype)  # 300 centres × 7 edges × 33 channels
    s = torch.randn(33, generator=g)
    t = torch.randn(300, 33, generator=g) if per_centre else torch.randn(33, generator=g)
    ref = torch.relu(x.float() * s + (t.unsqueeze(1) if per_centre else t))
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        got, slow = affine_relu(x, s, t), affine_relu(x, s, t, native=False)
    want = torch.bfloat16 if autocast else x_dtype
    assert got.dtype == slow.dtype == want and got.shape == x.shape
    assert (got >= 0).all() and ((got == 0) == (ref.to(want) == 0)).float().mean() > 0.99
    tol = 1e-6 if want == torch.float32 else 1e-2
    torch.testing.assert_close(got.float(), ref, atol=tol, rtol=tol)
    torch.testing.assert_close(got.float(), slow.float(), atol=tol, rtol=tol)


@pytest.mark.parametrize("growth,layers", [(4, 2), (6, 3), (12, 3), (12, 1)])
def test_lfe_branch_native_matches_pytorch(lib, growth, layers):
    """The fused edge-block kernel has copies specialised for some widths (6, 12) and a generic one."""
    from cmgpipe.models.cmgnet.config import CMGNetConfig
    from cmgpipe.models.cmgnet.network import LFEBranch

    cfg = CMGNetConfig(
        patch_size=64,
        knn_small=4,
        knn_large=8,
        hier_k=(8, 8, 4, 4),
        decoder_k=4,
        lfe_transition=2 * growth,
        lfe_growth=growth,
        lfe_layers=layers,
        lfe_blocks=2,
    )
    torch.manual_seed(growth)
    branch = LFEBranch(cfg).eval()
    for mod in branch.modules():  # non-trivial folded BatchNorms
        if isinstance(mod, torch.nn.BatchNorm1d):
            mod.running_mean.normal_(0, 0.3)
            mod.running_var.uniform_(0.5, 1.5)
    p = torch.from_numpy(_patches(b=3, n=64, seed=growth))
    idx = PatchNeighbours(p)(64, 64, 9, True)[..., 1:]
    with torch.inference_mode():
        fast = branch(p, idx)
        branch.native = False
        slow = branch(p, idx)
    assert fast.shape == slow.shape == (3, 64, cfg.lfe_out)
    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_max_mid_matches_amax(lib, dtype):
    from cmgpipe.models.cmgnet.layers import max_mid

    x = torch.randn(3, 41, 300, generator=torch.Generator().manual_seed(4)).to(
        dtype
    )  # 300 > one channel tile
    with torch.inference_mode():
        got = max_mid(x)
    assert got.dtype == dtype
    torch.testing.assert_close(got, x.amax(dim=1), atol=0, rtol=0)  # the max is one of the inputs: exact


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_max_neighbour_distance_matches_gram_form(lib, dtype):
    from cmgpipe.models.cmgnet.layers import flat_neighbours, max_neighbour_distance
    from cmgpipe.models.cmgnet.network import HierarchicalStage

    g = torch.Generator().manual_seed(6)
    b, nh, m, k, c = 3, 50, 30, 7, 37  # 37 channels: a 16-wide body and a tail
    f = torch.randn(b, nh, c, generator=g).to(dtype)
    idx = torch.randint(0, nh, (b, m, k), generator=g)
    stage = HierarchicalStage(c, 8, 8, geometric=False, has_previous=False, eps=0.0)
    with torch.inference_mode():
        got = max_neighbour_distance(f, flat_neighbours(idx, nh), m)
        ref = stage._feature_radius(f, idx, m).reshape(-1)
    direct = (f.float()[torch.arange(b)[:, None, None], idx] - f.float()[:, :m, None]).norm(dim=-1).amax(-1)
    torch.testing.assert_close(got, direct.reshape(-1), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got, ref, atol=1e-3, rtol=1e-4)


def test_scaled_offsets_match_pytorch_for_any_slice(lib):
    from cmgpipe.models.cmgnet.layers import flat_neighbours, scaled_offsets

    g = torch.Generator().manual_seed(7)
    b, nh, m, k = 3, 40, 25, 6
    pos = torch.randn(b, nh, 3, generator=g)
    nb = flat_neighbours(torch.randint(0, nh, (b, m, k), generator=g), nh)
    flat = pos.reshape(-1, 3)
    whole = scaled_offsets(flat, nh, nb, m, 1e-8, native=False)
    bi, i = torch.arange(b * m) // m, torch.arange(b * m) % m
    d = pos.reshape(-1, 3)[nb] - pos[bi, i].unsqueeze(1)
    torch.testing.assert_close(whole, d / d.norm(dim=-1).amax(-1)[:, None, None])
    with torch.inference_mode():
        for first, stop in ((0, b * m), (7, 31), (50, 75)):  # slices that cut across patches
            part = scaled_offsets(flat, nh, nb[first:stop], m, 1e-8, first)
            torch.testing.assert_close(part, whole[first:stop], atol=1e-6, rtol=1e-6)
