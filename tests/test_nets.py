"""The network's blocks: shapes for both presets, and each op against a plain reference."""
import warnings

import numpy as np
import pytest
import torch

from stages.errors import InputError
from stages.gaussians.random import random_gaussians
from stages.nets.attention import Aligner, linear_attention, full_attention, sine_encoding_2d
from stages.nets.config import PRESETS, ModelConfig, preset
from stages.nets.kpconv import KPConv, kernel_points
from stages.nets.matching import FineMatching, dual_softmax, mutual_nearest, window_coords
from stages.nets.model import IN_DIM, GSVisLoc, gaussian_features, prepare_scene
from stages.nets.pointops import (build_adaptive_pyramid, build_pyramid, grid_subsample, octree_leaves,
                                  radius_neighbors, voxel_for_count)
from stages.nets.weights import load_model, save_model


def small(cfg: ModelConfig) -> ModelConfig:
    """The preset's architecture with a small scene, so that a forward pass is quick."""
    return cfg.with_(num_gaussians=3000, num_points=200)


def make(cfg):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.manual_seed(0)
        return GSVisLoc(cfg).eval()


def test_grid_subsample_matches_brute_force(rng):
    pts = rng.uniform(0, 1, (500, 3)).astype(np.float32)
    lengths = np.array([300, 200])
    out, out_len = grid_subsample(pts, lengths, 0.25)
    ref = []
    for a, b in ((0, 300), (300, 500)):
        cells = {}
        for p in pts[a:b].astype(np.float64):
            cells.setdefault(tuple(np.floor(p / 0.25).astype(int)), []).append(p)
        ref.append(sorted(tuple(np.mean(v, 0)) for v in cells.values()))
    assert list(out_len) == [len(ref[0]), len(ref[1])]
    got0 = sorted(map(tuple, out[: out_len[0]].astype(np.float64)))
    np.testing.assert_allclose(got0, ref[0], atol=1e-6)
    got1 = sorted(map(tuple, out[out_len[0]:].astype(np.float64)))
    np.testing.assert_allclose(got1, ref[1], atol=1e-6)


def test_radius_neighbors_match_brute_force(rng):
    s = rng.uniform(0, 1, (300, 3)).astype(np.float32)
    q = rng.uniform(0, 1, (50, 3)).astype(np.float32)
    nb = radius_neighbors(q, np.array([30, 20]), s, np.array([200, 100]), 0.2, 12)
    for m in range(50):
        a, b = (0, 200) if m < 30 else (200, 300)
        d = np.linalg.norm(s[a:b] - q[m], axis=1)
        want = (np.argsort(d, kind="stable")[: 12] + a)[np.sort(d)[:12] <= 0.2]
        got = nb[m][nb[m] < 300]
        assert list(got) == list(want)
        assert (nb[m][len(got):] == 300).all()  # shadow padding


def test_voxel_for_count_hits_target(rng):
    pts = rng.uniform(-3, 3, (20000, 3)).astype(np.float32)
    v = voxel_for_count(pts, 500)
    n = len(grid_subsample(pts, np.array([20000]), v)[0])
    assert 400 <= n <= 520
    v10 = voxel_for_count(pts * 10, 500)  # unit-free: scaling the scene scales the voxel
    assert v10 == pytest.approx(10 * v, rel=0.02)


def kpconv_reference(q, s, nb, x, W, kp, sigma):
    out = np.zeros((len(q), W.shape[2]))
    for m in range(len(q)):
        acc, count = np.zeros(W.shape[2]), 0
        for n in nb[m]:
            if n >= len(s):
                continue
            count += 1
            for k in range(len(kp)):
                h = max(0.0, 1 - np.linalg.norm(s[n] - q[m] - kp[k]) / sigma)
                acc += h * x[n] @ W[k]
        out[m] = acc / max(count, 1)
    return out


def test_kpconv_matches_brute_force(rng):
    s = rng.uniform(0, 1, (40, 3)).astype(np.float32)
    q = s[:15]
    radius = 0.4
    nb = radius_neighbors(q, np.array([15]), s, np.array([40]), radius, 10)
    x = rng.normal(size=(40, 6)).astype(np.float32)
    conv = KPConv(6, 5, chunk=4)  # chunking must not change the result
    torch.nn.init.normal_(conv.weight)
    got = conv(torch.tensor(q), torch.tensor(s), torch.tensor(nb), torch.tensor(x), radius).detach().numpy()
    W = conv.weight.detach().numpy()
    kp = kernel_points(radius).numpy()
    want = kpconv_reference(q, s, nb, x, W, kp, conv.sigma * radius)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    assert kp.shape == (15, 3) and np.allclose(kp[0], 0)


def test_kpconv_is_scale_invariant(rng):
    s = rng.uniform(0, 1, (60, 3)).astype(np.float32)
    nb = radius_neighbors(s, np.array([60]), s, np.array([60]), 0.3, 16)
    conv = KPConv(4, 3)
    x = torch.randn(60, 4)
    a = conv(torch.tensor(s), torch.tensor(s), torch.tensor(nb), x, 0.3)
    b = conv(torch.tensor(s * 7), torch.tensor(s * 7), torch.tensor(nb), x, 2.1)
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)



def test_radius_neighbors_take_a_radius_per_query(rng):
    s = rng.uniform(0, 1, (300, 3)).astype(np.float32)
    q = rng.uniform(0, 1, (40, 3)).astype(np.float32)
    r = rng.uniform(0.05, 0.3, 40)
    nb = radius_neighbors(q, np.array([40]), s, np.array([300]), r, 12)
    for m in range(40):
        d = np.linalg.norm(s - q[m], axis=1)
        want = np.argsort(d, kind="stable")[:12][np.sort(d)[:12] <= r[m]]
        got = nb[m][nb[m] < 300]
        assert list(got) == list(want)


def test_kpconv_with_a_radius_per_query_matches_brute_force(rng):
    s = rng.uniform(0, 1, (40, 3)).astype(np.float32)
    q = s[:15]
    radius = rng.uniform(0.2, 0.5, 15).astype(np.float32)
    nb = radius_neighbors(q, np.array([15]), s, np.array([40]), radius, 10)
    x = rng.normal(size=(40, 6)).astype(np.float32)
    conv = KPConv(6, 5, chunk=4)
    torch.nn.init.normal_(conv.weight)
    got = conv(torch.tensor(q), torch.tensor(s), torch.tensor(nb), torch.tensor(x), torch.tensor(radius))
    W = conv.weight.detach().numpy()
    for m in range(15):  # each query against the reference at its own radius
        want = kpconv_reference(q[m:m + 1], s, nb[m:m + 1], x, W, kernel_points(float(radius[m])).numpy(),
                                conv.sigma * radius[m])
        np.testing.assert_allclose(got[m:m + 1].detach().numpy(), want, rtol=1e-4, atol=1e-5)


def test_octree_leaves_partition_the_cloud_into_nested_cells_of_at_most_cap_points(rng):
    pts = np.concatenate([rng.normal(0, 0.05, (3000, 3)), rng.uniform(-4, 4, (1000, 3))]).astype(np.float32)
    cents, edges, leaf_of = octree_leaves(pts, cap=25)
    counts = np.bincount(leaf_of, minlength=len(cents))
    assert counts.min() >= 1 and counts.sum() == len(pts) and counts.max() <= 25
    for k in rng.choice(len(cents), 50, replace=False):  # a barycentre of its members, which lie in its cube
        members = pts[leaf_of == k].astype(np.float64)
        np.testing.assert_allclose(cents[k], members.mean(0), atol=1e-5)
        assert np.ptp(members, axis=0).max() <= edges[k] * (1 + 1e-5)
    assert np.median(edges[leaf_of[:3000]]) < np.median(edges[leaf_of[3000:]]) / 8  # small where dense


def test_adaptive_pyramid_puts_the_points_where_the_gaussians_are(rng):
    """An object (half the points, in a ball of radius 0.5) before a backdrop 10x wider: a uniform grid gives the
    object a few per cent of its last-stage points; the adaptive layout about its share of the input."""
    obj = rng.normal(0, 0.2, (20000, 3)).clip(-0.5, 0.5)
    dome = rng.normal(size=(20000, 3))
    dome = 5 * dome / np.linalg.norm(dome, axis=1, keepdims=True)
    pts = np.concatenate([obj, dome]).astype(np.float32)
    on_obj = lambda p: float(np.mean(np.linalg.norm(p, axis=1) < 1))  # noqa: E731
    grid = build_pyramid(pts, np.array([len(pts)]), 3, voxel_for_count(pts, 1000), 2.5, [24, 24, 24])
    ad = build_adaptive_pyramid(pts, 3, 1000, 2.5, [24, 24, 24])
    assert on_obj(grid.points[-1]) < 0.1
    assert 0.3 < on_obj(ad.points[-1]) < 0.7 and 800 <= len(ad.points[-1]) <= 1200
    assert 3000 <= len(ad.points[1]) <= 5000  # four times as many at the stage before
    r_obj, r_dome = (np.median(ad.point_radii[-1][m]) for m in
                     (np.linalg.norm(ad.points[-1], axis=1) < 1, np.linalg.norm(ad.points[-1], axis=1) > 3))
    assert r_obj < r_dome / 4  # a point's neighbourhood follows the density
    fill = [(nb < len(ad.points[s])).sum(1).mean() for s, nb in enumerate(ad.neighbors)]
    assert min(fill) > 8  # the radii give every stage real neighbourhoods
    np.testing.assert_allclose(ad.pool_radii[0], ad.point_radii[1] / 2)
    scaled = build_adaptive_pyramid(pts * 10, 3, 1000, 2.5, [24, 24, 24])  # unit-free
    np.testing.assert_allclose(scaled.point_radii[-1], 10 * ad.point_radii[-1], rtol=1e-5)


def test_the_adaptive_layout_is_a_model_setting_that_encodes_and_is_recorded():
    cfg = small(preset("cpu")).with_(point_layout="adaptive")
    g = random_gaussians(3000, 2, seed=3)
    sc = prepare_scene(g, cfg)
    assert sc.pyramid.point_radii is not None and 150 <= len(sc.pyramid.points[-1]) <= 250
    assert prepare_scene(g, small(preset("cpu"))).pyramid.point_radii is None  # the grid stays the default
    net = make(cfg)
    with torch.no_grad():
        Q, F, A = net.encode_scene(sc)
    assert Q.shape[0] == F.shape[0] == len(sc.pyramid.points[-1]) and torch.isfinite(F).all()
    assert ModelConfig.from_json(cfg.to_json()).point_layout == "adaptive"
    assert "point_layout" not in preset("cpu").to_json()  # omitted at its default: old JSON stays the same
    with pytest.raises(ValueError, match="point_layout"):
        preset("cpu").with_(point_layout="octree")


def test_training_reuses_the_scene_geometry_with_the_same_outputs_and_gradients():
    """Training steps on one scene input read the encoder's kernel influences and first-layer input from a cache:
    outputs and gradients equal a fresh uncached pass; another scene input gets its own."""
    cfg = small(preset("cpu"))
    sc1, sc2 = (prepare_scene(random_gaussians(3000, 2, seed=s), cfg) for s in (4, 5))

    def run(net, sc):
        net.zero_grad()
        Q, F, A = net.encode_scene(sc)
        (F.square().mean() + A.square().mean()).backward()
        return F.detach().clone(), {n: p.grad.clone() for n, p in net.scene_encoder.named_parameters()}

    net = make(cfg).train()
    want1, want2 = run(make(cfg).eval(), sc1), run(make(cfg).eval(), sc2)  # eval: no cache (GroupNorm only)
    first = run(net, sc1)
    cache = net._geo[2]
    assert ("nb", 0) in cache and "input" in cache and cache[("nb", 0)].shape[0] == len(sc1.pyramid.points[0])
    cache[("nb", 0)] = cache[("nb", 0)] * 0  # the second step must read the cache: spoiled, it changes the output
    spoiled = run(net, sc1)
    assert not torch.allclose(spoiled[0], first[0])
    net._geo = None
    for sc, want in ((sc1, want1), (sc1, want1), (sc2, want2), (sc1, want1)):
        got = run(net, sc)
        torch.testing.assert_close(got[0], want[0])
        for n in want[1]:
            torch.testing.assert_close(got[1][n], want[1][n], msg=n)
    assert net._geo[0]() is sc1


def test_a_frozen_first_stage_is_computed_once_per_scene_input_with_the_same_outputs_and_later_gradients():
    """With stage 0's weights frozen (training's freeze_scene_stage0) its output is cached with the scene input:
    the encoder's outputs and the later stages' gradients equal an unfrozen pass's; stage 0 gets none."""
    cfg = small(preset("cpu"))
    sc = prepare_scene(random_gaussians(3000, 2, seed=4), cfg)

    def run(net):
        net.zero_grad()
        Q, F, A = net.encode_scene(sc)
        (F.square().mean() + A.square().mean()).backward()
        return F.detach().clone(), {n: p.grad for n, p in net.scene_encoder.named_parameters()}

    want = run(make(cfg).train())
    net = make(cfg).train()
    net.scene_encoder.s1.requires_grad_(False)
    for k in range(2):
        got = run(net)
        assert "stage0" in net._geo[2]
        torch.testing.assert_close(got[0], want[0])
        for n, g in want[1].items():
            if n.startswith("s1."):
                assert got[1][n] is None, n
            else:
                torch.testing.assert_close(got[1][n], g, msg=n)
    net._geo[2]["stage0"] = net._geo[2]["stage0"] * 0  # a later step must read the cache: spoiled, it changes
    assert not torch.allclose(run(net)[0], want[0])


def test_dual_softmax_and_mnn_hand_made():
    sim = torch.log(torch.tensor([[[4.0, 1.0, 1.0], [1.0, 1.0, 1.0], [1.0, 1.0, 8.0]]]))
    conf = dual_softmax(sim)
    row = sim.exp() / sim.exp().sum(2, keepdim=True)
    col = sim.exp() / sim.exp().sum(1, keepdim=True)
    torch.testing.assert_close(conf, row * col)
    b, i, j = mutual_nearest(conf, 0.3)
    assert list(zip(i.tolist(), j.tolist())) == [(0, 0), (2, 2)]  # cell 1 has no clear partner
    b, i, j = mutual_nearest(conf, 0.6)
    assert list(zip(i.tolist(), j.tolist())) == [(2, 2)]  # conf[0,0] = 4/6 * 4/6 = 0.44
    # masked scene points never match and leave the other probabilities normalised
    conf_m = dual_softmax(sim, torch.tensor([[True, True, False]]))
    assert conf_m[0, :, 2].abs().max() == 0
    torch.testing.assert_close(conf_m[0, 0, 0], torch.tensor(4 / 5 * 4 / 6))  # row over 2 points, column over 3


def _spike_window_module(origin: str, window: int) -> FineMatching:
    """A fine module whose heatmap is the window's channel 0 (attention and 3D projection neutralised)."""
    fm = FineMatching(8, 4, window=window, heads=1, origin=origin)
    with torch.no_grad():
        for p in fm.attn.parameters():
            p.zero_()
        fm.attn.norm2.weight.zero_()
        fm.proj3d.weight.zero_()
        fm.proj3d.bias.copy_(torch.tensor([1.0, 0, 0, 0]))
    return fm


def test_fine_expectation_and_variance_on_synthetic_heatmap():
    fm = _spike_window_module("corner", 5)
    offs = window_coords(5)  # (25, 2): 1, 3, 5, 7, 9 px from the cell corner
    assert offs[0].tolist() == [1, 1] and offs[-1].tolist() == [9, 9] and offs[1].tolist() == [3, 1]
    # a heatmap with all mass on two window pixels, 50/50
    heat = torch.zeros(1, 25)
    heat[0, 7], heat[0, 8] = 0.5, 0.5  # (x, y) = (5, 3) and (7, 3)
    mean = heat @ offs
    var = (heat[:, :, None] * (offs[None] - mean[:, None]) ** 2).sum((1, 2))
    assert mean.tolist() == [[6.0, 3.0]] and var.item() == pytest.approx(1.0)
    # the module: identity attention input replaced by a window whose features favour one pixel
    fine = torch.zeros(1, 4, 8, 8)
    fine[0, 0, 2 * 1 + 2, 4 * 0 + 3] = 50.0  # fine pixel (x=3, y=4) of coarse cell (0, 1)
    with torch.no_grad():
        mean, var = fm(fine, torch.zeros(1, 8), torch.tensor([0]), torch.tensor([2]), coarse_w=2)
    # cell index 2 with coarse width 2 -> (cx, cy) = (0, 1): corner (0, 8); fine pixel (3, 4) centre (7, 9)
    assert mean[0].tolist() == pytest.approx([7.0, 9.0], abs=1e-3)
    assert var.shape == (1, 2) and var.max().item() < 1e-2


def test_centred_window_reaches_the_neighbour_cells_and_the_corner_window_does_not():
    """Issue 13: with the window starting at the cell's corner a point in the left neighbour cell cannot be
    reached; a centred 8-wide window covers half of each neighbour."""
    fine = torch.zeros(1, 4, 16, 16)  # 4 x 4 coarse cells of 8 px
    fine[0, 0, 5, 2] = 60.0  # fine pixel (x=2, y=5): centre (5, 11), in coarse cell (0, 1) -- left of cell (1, 1)
    cell = torch.tensor([1 * 4 + 1])  # (cx, cy) = (1, 1): image x in [8, 16)
    with torch.no_grad():
        centred, var = _spike_window_module("centre", 8)(fine, torch.zeros(1, 8), torch.tensor([0]), cell, coarse_w=4)
        corner, _ = _spike_window_module("corner", 5)(fine, torch.zeros(1, 8), torch.tensor([0]), cell, coarse_w=4)
    assert centred[0].tolist() == pytest.approx([5.0, 11.0], abs=1e-3)  # found, 3 px left of the cell
    assert corner[0, 0].item() >= 8.0  # the corner window starts at the cell: the point is out of reach
    # the centred window of an even width is centred on the cell: uniform heatmap -> the cell centre
    fm = _spike_window_module("centre", 8)
    with torch.no_grad():
        mean, var = fm(torch.zeros(1, 4, 16, 16), torch.zeros(1, 8), torch.tensor([0]), cell, coarse_w=4)
    assert mean[0].tolist() == pytest.approx([12.0, 12.0]) and var[0].tolist() == pytest.approx([21.0, 21.0])


def test_fine_variance_is_per_axis():
    fine = torch.zeros(1, 4, 8, 8)
    fine[0, 0, 2, 1] = fine[0, 0, 2, 3] = 60.0  # two fine pixels on one row: x spread 4 px, no y spread
    with torch.no_grad():
        mean, var = _spike_window_module("corner", 5)(fine, torch.zeros(1, 8), torch.tensor([0]), torch.tensor([0]),
                                                      coarse_w=2)
    assert mean[0].tolist() == pytest.approx([5.0, 5.0], abs=1e-3)
    assert var[0].tolist() == pytest.approx([4.0, 0.0], abs=1e-3)



def test_peak_read_out_follows_the_stronger_mode_and_training_reads_the_mean():
    """fine_readout="peak": a heatmap with two modes puts the match on the stronger one, where the window's
    expectation lies between them; training (heatmap(readout="mean")) still reads the expectation."""
    fine = torch.zeros(1, 4, 8, 8)
    fine[0, 0, 1, 0], fine[0, 0, 3, 4] = 8.0, 7.0  # fine pixels (0, 1) and (4, 3): centres (1, 3) and (9, 7)
    args = (fine, torch.zeros(1, 8), torch.tensor([0]), torch.tensor([0]))
    fm = _spike_window_module("corner", 5)
    with torch.no_grad():
        mean, _ = fm(*args, coarse_w=2)
        fm.readout = "peak"
        peak, var = fm(*args, coarse_w=2)
        trained, _, _, _ = fm.heatmap(*args, coarse_w=2, readout="mean")
    logits = torch.zeros(25)
    logits[5 * 1 + 0], logits[5 * 3 + 4] = 8.0 / 2, 7.0 / 2  # feature . projection / sqrt(fine_dim = 4)
    assert mean[0].tolist() == pytest.approx((torch.softmax(logits, 0) @ window_coords(5)).tolist(), abs=1e-4)
    assert 2.0 < mean[0, 0].item() < 8.0  # between the modes
    # on the stronger one: the 3 x 3 around fine pixel (0, 1), clipped to the window, is pixel centres x in {1, 3},
    # y in {1, 3, 5}, with weight e^4 at the peak (1, 3) and 1 at the five others
    e4 = np.exp(4.0)
    assert peak[0].tolist() == pytest.approx([(e4 + 11) / (e4 + 5), 3.0], abs=1e-4)
    torch.testing.assert_close(trained, mean)
    cfg = ModelConfig(fine_readout="peak")
    assert cfg.to_json()["fine_readout"] == "peak" and "fine_readout" not in ModelConfig().to_json()
    with pytest.raises(ValueError, match="fine_readout"):
        ModelConfig(fine_readout="max")

class _OneHotWindow(torch.nn.Module):
    """Stands in for the fine window's self-attention: match m's window gets channel 0 = 50 at window pixel k[m]
    only, so that (with the 3D projection on channel 0) its heatmap is all on that pixel, padding included."""

    def __init__(self, k_M: torch.Tensor):
        super().__init__()
        self.k = k_M

    def forward(self, q, kv):
        out = torch.zeros_like(q)
        out[torch.arange(len(q)), self.k, 0] = 50.0
        return out


@pytest.mark.parametrize("origin,window", [("centre", 8), ("corner", 5)])
@pytest.mark.parametrize("readout", ["mean", "peak"])
def test_fine_keypoints_lie_inside_the_image_at_every_border(origin, window, readout):
    """Issue 48: a border cell's window reaches past the image, and a heatmap on its padding put the keypoint
    outside (y = 483.87 in a 480-row query). Every cell of a 4 x 3 grid (corners, edges, interior) with its heatmap
    on each pixel of its window in turn: the keypoint is the pixel's centre clamped into [0, W] x [0, H] (unchanged
    where it lies inside), and training's heatmap() still reads the unclamped one."""
    wc, hc, w = 4, 3, window
    W, H = 8 * wc, 8 * hc
    cells, k = torch.meshgrid(torch.arange(wc * hc), torch.arange(w * w), indexing="ij")
    cells, k = cells.reshape(-1), k.reshape(-1)
    fm = _spike_window_module(origin, w)
    fm.readout = readout
    fm.attn = _OneHotWindow(k)
    args = (torch.zeros(1, 4, H // 2, W // 2), torch.zeros(len(k), 8), torch.zeros_like(k), cells)
    with torch.no_grad():
        xy, _ = fm(*args, coarse_w=wc)
        raw, _, _, origin_M2 = fm.heatmap(*args, coarse_w=wc)
    torch.testing.assert_close(raw, origin_M2 + window_coords(w)[k], atol=1e-3, rtol=0)  # the pixel's centre
    cx, cy = cells % wc, cells // wc
    outside_x, outside_y = (raw[:, 0] < 0) | (raw[:, 0] > W), (raw[:, 1] < 0) | (raw[:, 1] > H)
    # the windows do reach past the image: on the right and bottom always, on the left and top when centred
    assert outside_x[cx == wc - 1].any() and outside_y[cy == hc - 1].any()
    assert (outside_x[cx == 0].any() and outside_y[cy == 0].any()) == (origin == "centre")
    assert (outside_x & outside_y)[(cx == wc - 1) & (cy == hc - 1)].any()  # the corner: both at once
    assert not (outside_x | outside_y)[(cx > 0) & (cx < wc - 1) & (cy > 0) & (cy < hc - 1)].any()
    assert (xy[:, 0] >= 0).all() and (xy[:, 0] <= W).all() and (xy[:, 1] >= 0).all() and (xy[:, 1] <= H).all()
    torch.testing.assert_close(xy, torch.stack([raw[:, 0].clamp(0, W), raw[:, 1].clamp(0, H)], -1))


def test_dustbin_dual_softmax_hand_computed():
    from stages.nets.matching import CoarseMatching

    cm = CoarseMatching(4, dustbin=True)
    with torch.no_grad():
        cm.bin_score.fill_(0.5)
    sim = torch.tensor([[[2.0, -1.0, 0.0], [0.0, 1.0, -3.0]]])  # (1, L=2, S=3)
    logS, bin_pts, bin_cells = cm._log_parts(sim)
    e, z = sim.exp(), np.exp(0.5)
    over_cells = e / (e.sum(1, keepdim=True) + z)  # softmax over cells and the dustbin cell
    over_pts = e / (e.sum(2, keepdim=True) + z)
    torch.testing.assert_close(logS.exp(), over_cells * over_pts)
    torch.testing.assert_close(bin_pts.exp(), z / (e.sum(1) + z))
    torch.testing.assert_close(bin_cells.exp(), z / (e.sum(2) + z))
    # a point that matches nothing well puts its mass in the dustbin: every S(., j) is small
    sim2 = torch.cat([sim, torch.full((1, 2, 1), -8.0)], 2)
    S2 = cm._log_parts(sim2)[0].exp()
    assert S2[0, :, 3].max() < 1e-3 and S2[0, 0, 0] > 0.5


def test_anchor_is_the_gaussian_nearest_to_each_last_stage_point():
    cfg = small(preset("cpu"))
    g = random_gaussians(3000, 2, seed=4)
    sc = prepare_scene(g, cfg)
    p0, pl = sc.pyramid.points[0], sc.pyramid.points[-1]
    d = np.linalg.norm(pl[:, None] - p0[None], axis=-1)
    np.testing.assert_allclose(d[np.arange(len(pl)), sc.anchor_ids], d.min(1), rtol=1e-6)  # nearest (ties aside)
    net = make(cfg)
    with torch.no_grad():
        Q, F, A = net.encode_scene(sc)
    np.testing.assert_array_equal(Q.numpy(), p0[sc.anchor_ids])  # a real Gaussian's mean, not the centroid
    legacy = make(cfg.with_(anchor="centroid", fine_query="coarse"))
    with torch.no_grad():
        Qc, _, Ac = legacy.encode_scene(prepare_scene(g, legacy.cfg))
    np.testing.assert_array_equal(Qc.numpy(), pl)
    assert Ac is None


def test_attention_backends_agree_in_shape_and_linear_is_exact_formula():
    q, k, v = torch.randn(2, 7, 2, 4), torch.randn(2, 5, 2, 4), torch.randn(2, 5, 2, 4)
    lin = linear_attention(q, k, v)
    fq, fk = torch.nn.functional.elu(q) + 1, torch.nn.functional.elu(k) + 1
    w = torch.einsum("blhd,bshd->bhls", fq, fk)
    ref = torch.einsum("bhls,bshd->blhd", w / w.sum(-1, keepdim=True), v)
    torch.testing.assert_close(lin, ref, rtol=1e-4, atol=1e-5)
    full = full_attention(q, k, v)
    w = torch.softmax(torch.einsum("blhd,bshd->bhls", q, k) / 2.0, -1)
    torch.testing.assert_close(full, torch.einsum("bhls,bshd->blhd", w, v), rtol=1e-4, atol=1e-5)
    pe = sine_encoding_2d(16, 3, 5)
    assert pe.shape == (16, 3, 5) and torch.allclose(pe[1], torch.cos(torch.arange(5.0))[None].expand(3, 5))
    al = Aligner(16, 2, 2, "linear")
    a, b = al(torch.randn(1, 15, 16), torch.randn(1, 9, 16))
    assert a.shape == (1, 15, 16) and b.shape == (1, 9, 16)


def test_mixed_attention_is_linear_in_the_self_layers_and_softmax_in_the_cross_layers():
    torch.manual_seed(0)
    img, pts = torch.randn(2, 15, 16), torch.randn(2, 9, 16)
    mixed = Aligner(16, 2, 2, "mixed", shared=False)
    assert [layer.backend for layer in mixed.layers] == ["linear", "full", "linear", "full"]
    outs = {}
    for backend in ("linear", "full"):
        other = Aligner(16, 2, 2, backend, shared=False)
        other.load_state_dict(mixed.state_dict())
        outs[backend] = other(img, pts)
    a, b = img, pts  # by hand: each layer with the attention its parity asks for
    for i, (layer, layer3d) in enumerate(zip(mixed.layers, mixed.layers3d)):
        src_a, src_b = (a, b) if i % 2 == 0 else (b, a)
        a, b = layer(a, src_a), layer3d(b, src_b)
    got = mixed(img, pts)
    torch.testing.assert_close(got[0], a)
    torch.testing.assert_close(got[1], b)
    for backend in ("linear", "full"):  # and it is neither of the uniform backends
        assert not torch.allclose(got[0], outs[backend][0], atol=1e-4)
    with pytest.raises(ValueError, match="attention backend"):
        Aligner(16, 2, 1, "sparse")
    assert ModelConfig(attn_backend="mixed").attn_backend == "mixed"


def test_aligner_with_separate_weights_gives_the_scene_stream_its_own_layers():
    torch.manual_seed(0)
    shared, separate = Aligner(16, 2, 1, "linear"), Aligner(16, 2, 1, "linear", shared=False)
    # shared: the state dict of the first design (old checkpoints load), no second set
    assert shared.layers3d is None and not any("layers3d" in k for k in shared.state_dict())
    separate.layers.load_state_dict(shared.layers.state_dict())
    img, pts = torch.randn(1, 15, 16), torch.randn(1, 9, 16)
    a0, b0 = shared(img, pts)
    a1, b1 = separate(img, pts)
    assert not torch.allclose(b0, b1)  # the scene stream went through other weights
    separate.layers3d.load_state_dict(shared.layers.state_dict())
    a2, b2 = separate(img, pts)  # the same weights in both sets: the shared design exactly
    torch.testing.assert_close(a2, a0)
    torch.testing.assert_close(b2, b0)
    cfg = ModelConfig(attn_shared=False)
    assert cfg.to_json()["attn_shared"] is False and "attn_shared" not in ModelConfig().to_json()
    assert ModelConfig.from_json(cfg.to_json()) == cfg


@pytest.mark.parametrize("pairs,backend", [(1, "linear"), (2, "mixed")])
def test_scene_self_attention_runs_once_for_views_that_share_the_scene_with_the_same_values_and_gradients(
        pairs, backend, monkeypatch):
    from stages.nets import attention

    torch.manual_seed(0)
    al = Aligner(16, 2, pairs, backend).double()  # float64: the sums' order differs, not their terms
    img, pts = torch.randn(3, 15, 16, dtype=torch.float64), torch.randn(1, 9, 16, dtype=torch.float64)
    w = al.layers[0].q.weight

    def run(scene):
        al.zero_grad()
        a, b = al(img, scene)
        ((a ** 2).sum() + (b * torch.arange(b.numel()).view_as(b)).sum()).backward()
        return a, b, w.grad.clone()

    calls = []
    real = attention.AttentionLayer.forward
    monkeypatch.setattr(attention.AttentionLayer, "forward",
                        lambda self, x, s: calls.append(len(x)) or real(self, x, s))
    a0, b0, g0 = run(pts.expand(3, -1, -1).contiguous())  # three copies in memory: each computed
    n0, calls[:] = list(calls), []
    a1, b1, g1 = run(pts.expand(3, -1, -1))  # one tensor three times: the scene's first self layer once
    assert n0[:2] == [3, 3] and calls[:2] == [3, 1]  # the image's self layer (3 views), then the scene's
    assert calls[2:] == n0[2:]  # after a cross layer the views' scene tokens differ: each its own
    torch.testing.assert_close(a1, a0)
    torch.testing.assert_close(b1, b0)
    torch.testing.assert_close(g1, g0)


@pytest.mark.parametrize("shared", [True, False])
def test_a_scenes_tokens_computed_once_align_every_image_as_before(shared):
    """Issue 50: the scene's part of the alignment (its tokens through the first self layer) depends on the scene
    alone; computed once and given to align, every image's alignment is exactly the one align computes itself."""
    net = make(small(preset("cpu")).with_(attn_shared=shared))
    torch.manual_seed(1)
    pts, feats = torch.randn(50, 3), torch.randn(50, net.cfg.coarse_dim)
    centre, extent = torch.zeros(3), 2.0
    with torch.no_grad():
        tokens = net.scene_tokens(pts, feats, centre, extent)
        for seed in (2, 3):
            x = torch.rand(1, 3, 96, 128, generator=torch.Generator().manual_seed(seed))
            plain = net.align(x, pts, feats, centre, extent)
            given = net.align(x, pts, feats, centre, extent, scene_tokens=tokens)
            for a, b in zip(plain, given):
                if isinstance(a, torch.Tensor):
                    assert torch.equal(a, b)
                else:
                    assert a == b


@pytest.mark.parametrize("name", ["cpu", "paper"])
def test_block_shapes_for_presets(name):
    cfg = small(preset(name))
    net = make(cfg)
    g = random_gaussians(5000, 2, seed=1)
    sc = prepare_scene(g, cfg)
    assert sc.features_NF.shape == (cfg.num_gaussians, IN_DIM)
    assert len(sc.pyramid.points) == 3 and len(sc.pyramid.points[0]) == cfg.num_gaussians
    img = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        coarse, fine = net.image_encoder(img)
        assert coarse.shape == (2, cfg.coarse_dim, 8, 12) and fine.shape == (2, cfg.fine_dim, 32, 48)
        Q, F, A = net.encode_scene(sc)
        S = len(sc.pyramid.points[-1])
        assert Q.shape == (S, 3) and F.shape == (S, cfg.coarse_dim) and A.shape == (S, cfg.kp_dims[0])
        assert 0.5 * cfg.num_points <= S <= 1.5 * cfg.num_points
        out = net(img, Q, F, torch.tensor(sc.centre_3), sc.extent, threshold=0.0, anchor_SA=A)
    assert out["conf"].shape == (2, 96, S)
    M = len(out["b"])
    assert out["xy"].shape == (M, 2) and out["var"].shape == (M, 2) and out["points3d"].shape == (M, 3)
    assert (out["mconf"][:-1] >= out["mconf"][1:]).all()  # sorted by confidence
    assert torch.allclose(out["conf"].sum(), out["conf"].sum())  # finite
    assert ((out["xy"] >= -4) & (out["xy"] <= torch.tensor([96.0 + 4, 64.0 + 4]))).all()  # centred windows


def test_gaussian_features_normalised():
    g = random_gaussians(2000, 3, seed=2)
    f = gaussian_features(g, voxel0=0.02)
    assert f.shape == (2000, IN_DIM) and np.all(f[:, 0] == 1)
    assert np.abs(f).max() < 20 and (f[:, 50] >= 0).all()  # w >= 0 for the quaternion
    # scaling the scene (and its voxel) leaves the features unchanged: unit-free
    g.scales_N3 *= 10
    np.testing.assert_allclose(gaussian_features(g, voxel0=0.2), f, atol=1e-5)


def test_invariant_features_describe_the_gaussian_not_its_quaternion():
    from stages.geometry.poses import rotmat_from_wxyz, wxyz_from_rotmat
    from stages.nets.model import IN_DIMS

    g = random_gaussians(500, 3, seed=4)
    g.scales_N3[:, 2] = g.scales_N3[:, :2].min(1) * 0.05  # flat: the third axis is the normal
    f = gaussian_features(g, voxel0=0.02, kind="invariant")
    assert f.shape == (500, IN_DIMS["invariant"]) and np.all(f[:, 0] == 1)
    R = rotmat_from_wxyz(g.quats_N4)
    n = R[:, :, 2]
    np.testing.assert_allclose(f[:, 8:11], n ** 2, atol=1e-5)  # the normal's product, whatever its sign
    np.testing.assert_allclose(f[:, 11], np.sqrt(2) * n[:, 0] * n[:, 1], atol=1e-5)
    # the same Gaussians written down otherwise: negated quaternions, the axes reordered (scales with them),
    # and a turn about the normal of those that are round in their plane
    h = random_gaussians(500, 3, seed=4)
    h.scales_N3[:] = g.scales_N3[:, [2, 0, 1]]
    M = np.eye(3)[:, [2, 0, 1]]  # new axis i = old axis [2, 0, 1][i] (a cyclic order: still a rotation)
    quats = lambda Rs: np.array([wxyz_from_rotmat(r) for r in Rs], np.float32)  # noqa: E731
    h.quats_N4[:] = -quats(R @ M)
    round_ = np.arange(250)
    h.scales_N3[round_, 1:] = h.scales_N3[round_, 1:].mean(1, keepdims=True)
    g.scales_N3[round_, :2] = h.scales_N3[round_, 1:]
    c, s_ = np.cos(0.7), np.sin(0.7)
    turn = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])  # about the old third axis (the normal)
    Rr = R.copy()
    Rr[round_] = R[round_] @ turn
    h.quats_N4[round_] = quats(Rr[round_] @ M)
    np.testing.assert_allclose(gaussian_features(h, 0.02, "invariant"), gaussian_features(g, 0.02, "invariant"),
                               atol=1e-4)
    assert not np.allclose(gaussian_features(h, 0.02), gaussian_features(g, 0.02), atol=1e-2)  # raw: they differ
    with pytest.raises(ValueError, match="scene_features"):
        ModelConfig(scene_features="sorted")
    cfg = small(preset("cpu")).with_(scene_features="invariant")
    net = make(cfg)
    sc = prepare_scene(random_gaussians(3000, 2, seed=1), cfg)
    assert sc.features_NF.shape[1] == IN_DIMS["invariant"]
    with torch.no_grad():
        Q, F, _ = net.encode_scene(sc)
    assert F.shape == (len(sc.pyramid.points[-1]), cfg.coarse_dim) and torch.isfinite(F).all()


def test_weights_round_trip_and_mismatch(tmp_path):
    cfg = small(preset("cpu"))
    net = make(cfg)
    path = save_model(net, tmp_path / "m.safetensors")
    back, model_id = load_model(path)
    assert back.cfg == cfg and len(model_id) == 64
    for k, v in net.state_dict().items():
        assert torch.equal(v, back.state_dict()[k]), k
    import json

    meta = json.loads((tmp_path / "m.json").read_text())
    meta["model"]["coarse_dim"] = 128  # a config that does not fit the weights
    (tmp_path / "m.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="weights do not fit the config"):
        load_model(path)
    meta["model"]["coarse_dimm"] = 128
    (tmp_path / "m.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="unknown model config keys: coarse_dimm"):
        load_model(path)
    (tmp_path / "m.safetensors").write_bytes(b"\x00" * 20)
    with pytest.raises(InputError):
        load_model(path)


def test_presets_are_frozen_and_checked():
    with pytest.raises(Exception):
        PRESETS["cpu"].coarse_dim = 3
    with pytest.raises(ValueError, match="attn_backend"):
        ModelConfig(attn_backend="fast")
    with pytest.raises(ValueError, match="multiple of 8"):
        ModelConfig(image_width=484)


def test_backbone_weights_from_a_local_file(tmp_path):
    """--backbone-weights FILE goes through timm's pretrained_cfg_overlay: the features-only backbone
    carries exactly the file's tensors (timm names stage i of features_only models 'stages_i')."""
    import re

    import timm
    from safetensors.torch import save_file

    from stages.nets.image import create_backbone

    torch.manual_seed(1)
    full = timm.create_model("convformer_s18", pretrained=False).state_dict()
    save_file({k: v.contiguous() for k, v in full.items()}, str(tmp_path / "cf.safetensors"))
    b = create_backbone("convformer_s18", tmp_path / "cf.safetensors").state_dict()
    assert len(b) > 50
    for k, v in b.items():
        assert torch.equal(v, full[re.sub(r"^stages_(\d+)", r"stages.\1", k)]), k
    with pytest.warns(UserWarning, match="random initialisation"):
        create_backbone("convformer_s18", None)
    with pytest.raises(InputError, match="not found"):
        create_backbone("convformer_s18", tmp_path / "missing.safetensors")
