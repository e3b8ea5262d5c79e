"""Model parts against slow references: encoding, grid interpolation, MLP, motion variants, field."""

import itertools

import pytest
import torch

import avatarmav.avatar.model.mlp as mlp_module
from avatarmav.avatar.config import MOTION_KINDS, ModelConfig, grid_vertices
from avatarmav.avatar.model import AvatarField
from avatarmav.avatar.model.kernels import FAST, REFERENCE, Kernels
from avatarmav.avatar.model.mlp import MLP, matmul_dtype
from avatarmav.avatar.model.encoding import encoded_dim, positional_encoding, reference_encoding
from avatarmav.avatar.model.field import ConcatMotion, SumMotion, sample_bytes
from avatarmav.avatar.model.grids import multi_distance_sample, sample_grid

SMALL = dict(appearance_resolution=8, motion_resolution=4, expression_dim=5)


def reference_trilinear(grid: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
    """Slow trilinear interpolation of a (C, Lz, Ly, Lx) grid at one normalised (x, y, z) point."""
    _, lz, ly, lx = grid.shape
    # align_corners=True: -1 is vertex 0, +1 is vertex L-1
    fx, fy, fz = [(c.item() + 1) / 2 * (n - 1) for c, n in zip(point, (lx, ly, lz))]
    out = torch.zeros(grid.shape[0], dtype=torch.float64)
    for dx, dy, dz in itertools.product((0, 1), repeat=3):
        ix, iy, iz = int(fx) + dx, int(fy) + dy, int(fz) + dz
        w = (1 - abs(fx - ix)) * (1 - abs(fy - iy)) * (1 - abs(fz - iz))
        if w > 0 and ix < lx and iy < ly and iz < lz:
            out += w * grid[:, iz, iy, ix].double()
    return out


def test_positional_encoding_layout_and_size():
    x = torch.tensor([[0.5, -1.0], [2.0, 0.25]])  # (D=2, N=2)
    enc = positional_encoding(x, 3)
    assert enc.shape == (encoded_dim(2, 3), 2) == (14, 2)
    assert torch.equal(enc[:2], x)
    d, k = 1, 2  # sin(2^k x_d) sits at channel D + k * D + d, the cosine 2 * F * ... after the sines
    assert torch.allclose(enc[2 + k * 2 + d], torch.sin(4 * x[d]))
    assert torch.allclose(enc[2 + 6 + k * 2 + d], torch.cos(4 * x[d]))
    assert positional_encoding(x, 0) is x
    assert torch.equal(reference_encoding(x, 3)[:2], x)
    assert torch.allclose(reference_encoding(x, 3)[2 + 6 + k * 2 + d], torch.cos(4 * x[d]))


def test_positional_encoding_values_and_gradient_match_the_direct_formula():
    torch.manual_seed(0)
    x = (torch.randn(2, 5, 300) * 3).requires_grad_()  # (B, D, N), values well past 2 pi
    upstream = torch.randn(2, encoded_dim(5, 4), 300)
    fast, slow = positional_encoding(x, 4), reference_encoding(x, 4)
    assert torch.allclose(fast, slow, atol=1e-5)
    (grad_fast,) = torch.autograd.grad(fast, x, upstream)
    (grad_slow,) = torch.autograd.grad(slow, x, upstream)
    assert torch.allclose(grad_fast, grad_slow, rtol=1e-4, atol=1e-4)
    x64 = torch.randn(3, 2, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: positional_encoding(v, 3), (x64,))


def test_positional_encoding_written_into_a_padded_bfloat16_input():
    torch.manual_seed(1)
    x = (torch.randn(2, 5, 300) * 3).requires_grad_()
    enc = positional_encoding(x, 4, torch.bfloat16, 320)
    assert enc.shape == (2, encoded_dim(5, 4), 320) and enc.dtype == torch.bfloat16
    slow = reference_encoding(x, 4)
    assert torch.equal(enc[..., 300:], torch.zeros_like(enc[..., 300:]))
    assert torch.allclose(enc[..., :300].float(), slow, rtol=8e-3, atol=1e-5)  # rounded once, to 8 bits
    upstream = torch.randn(2, encoded_dim(5, 4), 320).to(torch.bfloat16)
    (grad,) = torch.autograd.grad(enc, x, upstream)
    (grad_slow,) = torch.autograd.grad(slow, x, upstream[..., :300].float())
    assert grad.dtype == torch.float32 and torch.allclose(grad, grad_slow, rtol=1e-4, atol=1e-4)
    converted = positional_encoding(x, 0, torch.bfloat16, 310)  # no frequencies: converted and padded only
    assert torch.equal(converted[..., :300], x.to(torch.bfloat16)) and not converted[..., 300:].any()
    with pytest.raises(ValueError, match="shorter"):
        positional_encoding(x, 4, length=299)


@pytest.mark.parametrize("blocks", [1, 2])
@pytest.mark.parametrize("method", ["reference", "slab", "sparse"])
def test_sample_grid_matches_slow_trilinear(blocks, method):
    torch.manual_seed(0)
    grid = torch.randn(3, 5, 6, 7)
    points = torch.rand(blocks, 8, 3) * 2 - 1
    out = sample_grid(grid, points, method)
    assert out.shape == (blocks, 3, 8)
    for b, n in itertools.product(range(blocks), range(8)):
        assert torch.allclose(out[b, :, n].double(), reference_trilinear(grid, points[b, n]), atol=1e-5)


def test_sample_grid_hits_vertices_at_box_corners_and_is_zero_outside():
    grid = torch.randn(2, 5, 5, 5)
    corners = torch.tensor([[[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [3.0, 0.0, 0.0]]])
    out = sample_grid(grid, corners)[0]
    assert torch.allclose(out[:, 0], grid[:, 0, 0, 0])
    assert torch.allclose(out[:, 1], grid[:, -1, -1, -1])
    assert torch.allclose(out[:, 2], grid[:, 0, 0, -1])  # x indexes the last axis
    assert torch.equal(out[:, 3], torch.zeros(2))


def test_multi_distance_sample_concatenates_subsampled_levels():
    torch.manual_seed(1)
    grid = torch.randn(2, 9, 9, 9)
    points = torch.rand(1, 6, 3) * 2 - 1
    out = multi_distance_sample(grid, points, levels=3)
    assert out.shape == (1, 6, 6)
    for level, stride in enumerate((1, 2, 4)):
        coarse = grid[:, ::stride, ::stride, ::stride]
        for n in range(6):
            ref = reference_trilinear(coarse, points[0, n])
            assert torch.allclose(out[0, 2 * level : 2 * level + 2, n].double(), ref, atol=1e-5)


def test_grid_vertices_requires_subsamplable_sizes():
    assert grid_vertices(64, 3) == 65 and grid_vertices(16, 3) == 17
    with pytest.raises(ValueError):
        grid_vertices(10, 3)


@pytest.mark.parametrize("n_freqs", [0, 2])
def test_mlp_shared_inputs_equal_plain_concatenation(n_freqs):
    torch.manual_seed(2)
    net = MLP(in_dim=6, width=16, depth=2, out_dim=4, ray_dim=3, cond_dim=5, n_freqs=n_freqs)
    blocks, rays, samples = 2, 3, 4
    x = torch.randn(blocks, 6, rays * samples)
    ray_input = torch.randn(blocks, 3, rays)
    cond = torch.randn(5)
    out = net(x, ray_input=ray_input, cond=cond)
    # the reference: every sample's inputs concatenated, as written out here for the first sample of ray 1
    first = torch.cat([reference_encoding(x[0, :, samples : samples + 1], n_freqs),
                       reference_encoding(ray_input[0, :, 1:2], n_freqs), cond[:, None]])[:, 0]
    h = first
    for i, layer in enumerate(net.layers):
        h = layer(h if i == 0 else torch.relu(h))
    assert torch.allclose(net.reference(x, ray_input, cond)[0, :, samples], h, atol=1e-5)
    assert torch.allclose(out, net.reference(x, ray_input, cond), atol=1e-5)
    index = torch.randint(0, rays, (blocks, rays * samples))  # each sample's ray given by its index
    by_index = net(x, ray_input=ray_input[:1], cond=cond, ray_index=index)
    assert torch.allclose(by_index, net.reference(x, ray_input[:1], cond, index), atol=1e-5)


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_samples_gathered_by_ray_index_without_gradients_match_the_gathering_with_them(precision):
    torch.manual_seed(3)
    net = MLP(in_dim=12, width=32, depth=1, out_dim=4, ray_dim=3, cond_dim=5, precision=precision, n_freqs=2)
    rays, samples = 37, 20  # 740 samples: padded inside with bfloat16
    x, ray_input, cond = torch.randn(2, 12, rays * samples), torch.randn(1, 3, rays), torch.randn(5)
    index = torch.randint(0, rays, (2, rays * samples))
    with_gradients = net(x, ray_input=ray_input, cond=cond, ray_index=index)
    assert with_gradients.requires_grad
    with torch.no_grad():  # columns gathered into each block instead of rows transposed
        without = net(x, ray_input=ray_input, cond=cond, ray_index=index)
    torch.testing.assert_close(without, with_gradients.detach(), atol=1e-6, rtol=0)


@pytest.mark.parametrize("layout", ["plain", "per ray", "by index"])
def test_a_bfloat16_mlp_matches_float32_within_bfloat16_rounding(layout):
    torch.manual_seed(7)
    net = MLP(in_dim=12, width=32, depth=1, out_dim=4, ray_dim=3, cond_dim=5)
    rays, samples = 37, 20  # 740 samples: padded to 768 inside with bfloat16, unless they come ray by ray
    x = torch.randn(2, 12, rays * samples, requires_grad=True)
    cond = torch.randn(5)
    ray_input, ray_index = {
        "plain": (None, None),
        "per ray": (torch.randn(2, 3, rays), None),
        "by index": (torch.randn(1, 3, rays), torch.randint(0, rays, (2, rays * samples))),
    }[layout]
    upstream = torch.randn(2, 4, rays * samples)
    results = {}
    for precision in ("float32", "bfloat16"):
        net.precision = precision
        out = net(x, ray_input=ray_input, cond=cond, ray_index=ray_index)
        grads = torch.autograd.grad(out, [x, net.layers[0].weight], upstream)
        results[precision] = (out, *grads)
    for (want, got), tolerance in zip(zip(results["float32"], results["bfloat16"]), (0.01, 0.1, 0.1)):
        assert got.dtype == torch.float32 and got.shape == want.shape
        # 8 significant bits. The gradients differ more: a few hidden units near zero round to the other side
        # of the ReLU, which switches them on or off for that sample.
        assert (got - want).norm() < tolerance * want.norm()


def test_mlp_precision_auto_means_bfloat16_only_on_cpus_with_bfloat16_instructions(monkeypatch):
    cpu, gpu = torch.device("cpu"), torch.device("cuda")
    assert matmul_dtype("float32", cpu) == torch.float32 and matmul_dtype("bfloat16", cpu) == torch.bfloat16
    assert matmul_dtype("auto", gpu) == torch.float32
    for native, dtype in ((True, torch.bfloat16), (False, torch.float32)):
        monkeypatch.setattr(mlp_module, "_native_cpu_bfloat16", lambda native=native: native)
        assert matmul_dtype("auto", cpu) == dtype
    with pytest.raises(ValueError, match="precision"):
        ModelConfig(mlp_precision="half")


def test_bucketed_sample_counts_take_16_sizes_per_octave_and_add_at_most_a_sixteenth():
    sizes = {n: mlp_module._bucket(n) for n in range(1, 5000)}
    assert all(n <= size < n * (1 + 1 / 16) for n, size in sizes.items())
    assert len({sizes[n] for n in range(2049, 4097)}) == 16


def test_concat_motion_equals_per_sample_weighting():
    """Weighting the basis grids once (eq. 4) equals weighting each sample's interpolated features."""
    torch.manual_seed(3)
    cfg = ModelConfig(motion="concat", **SMALL)
    motion = ConcatMotion(cfg)
    with torch.no_grad():
        motion.basis.normal_()
        motion.f_d.layers[-1].weight.normal_()
    theta = torch.randn(cfg.expression_dim)
    points = torch.rand(1, 10, 3) * 2 - 1
    feats = torch.cat([sample_grid(motion.basis[:, ::s, ::s, ::s], points) for s in (1, 2, 4)], dim=1)
    weights = theta.repeat_interleave(cfg.motion_channels).repeat(3)
    expected = motion.f_d(feats * weights[None, :, None])
    assert torch.allclose(motion(points, theta), expected, atol=1e-5)


@pytest.mark.parametrize("freqs, encoded", [(None, 4), (0, 0), (2, 2)])
def test_the_sum_motion_encodes_its_features_with_motion_freqs_or_else_n_freqs(freqs, encoded):
    torch.manual_seed(5)
    cfg = ModelConfig(motion="sum", n_freqs=4, motion_freqs=freqs, mlp_precision="float32", **SMALL)
    motion = SumMotion(cfg)
    with torch.no_grad():
        for p in motion.parameters():
            p.normal_()
    theta, points = torch.randn(cfg.expression_dim), torch.rand(1, 10, 3) * 2 - 1
    grid = motion.mean + torch.einsum("n,ncxyz->cxyz", theta, motion.basis)
    feats = torch.cat([sample_grid(grid[:, ::s, ::s, ::s], points) for s in (1, 2, 4)], dim=1)  # (1, 2 * 3, 10)
    layers = motion.f_d.layers
    assert layers[0].in_features == encoded_dim(feats.shape[1], encoded)
    hidden = torch.relu(layers[0](reference_encoding(feats[0], encoded).T))
    expected = cfg.sum_offset_scale * layers[1](hidden).T[None]
    assert torch.allclose(motion(points, theta), expected, atol=1e-5)


@pytest.mark.parametrize("freqs, encoded", [(None, 4), (0, 0), (2, 2)])
def test_the_memory_estimate_counts_the_sum_motions_encoding_as_built(freqs, encoded):
    # f_d's input is the motion features encoded with motion_freqs (n_freqs when None): ten bytes per value
    cfg = ModelConfig(motion="sum", n_freqs=4, motion_freqs=freqs, **SMALL)
    unencoded = ModelConfig(motion="sum", n_freqs=4, motion_freqs=0, **SMALL)
    features = cfg.motion_channels * cfg.interp_levels
    assert sample_bytes(cfg) - sample_bytes(unencoded) == 10 * (encoded_dim(features, encoded) - features)


@pytest.mark.parametrize("motion", MOTION_KINDS)
def test_every_variant_renders_shapes_starts_undeformed_and_learns_motion(motion):
    torch.manual_seed(4)
    cfg = ModelConfig(motion=motion, **SMALL)
    field = AvatarField(cfg, torch.tensor([-1.0, -1.0, -1.0]), torch.tensor([1.0, 1.0, 1.0]))
    points = torch.rand(6, 4, 3) * 2 - 1
    dirs = torch.nn.functional.normalize(torch.randn(6, 3), dim=-1)
    theta = torch.randn(cfg.expression_dim)
    out = field(points, dirs, theta)
    assert out.rgb.shape == (24, 3) and out.density.shape == (24,) and out.offsets.shape == (24, 3)
    assert ((out.rgb >= 0) & (out.rgb <= 1)).all() and (out.density >= 0).all()
    assert torch.equal(out.offsets, torch.zeros(24, 3))  # starts undeformed
    names = {n for n, _ in field.named_parameters()}
    grids = {id(p) for p in field.grid_parameters()}
    assert len(grids) + len(field.mlp_parameters()) == len(names)
    if motion == "none":
        return
    # A loss that asks for motion must move the motion parameters away from their zero start.
    optimizer = torch.optim.Adam(field.parameters(), lr=1e-2)
    for _ in range(3):
        loss = (field(points, dirs, theta).offsets - 0.1).square().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert field(points, dirs, theta).offsets.abs().max() > 1e-3


def test_density_is_zero_outside_the_box():
    field = AvatarField(ModelConfig(motion="sum", **SMALL), torch.tensor([-1.0] * 3), torch.tensor([1.0] * 3))
    points = torch.tensor([[[0.0, 0.0, 0.0], [1.5, 0.0, 0.0]]])
    out = field(points, torch.tensor([[0.0, 0.0, 1.0]]), torch.zeros(5))
    assert out.density[0] > 0 and out.density[1] == 0


def _random_field(motion: str, seed: int, kernels: Kernels = FAST) -> AvatarField:
    torch.manual_seed(seed)
    field = AvatarField(ModelConfig(motion=motion, mlp_precision="float32", **SMALL), torch.tensor([-1.0] * 3),
                        torch.tensor([1.0] * 3), kernels)
    for p in field.parameters():
        torch.nn.init.normal_(p, std=0.3)
    return field


@pytest.fixture
def four_threads():
    """Four blocks of samples in the ``auto`` layout on a CPU, whatever this machine has."""
    threads = torch.get_num_threads()
    torch.set_num_threads(4)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("motion", MOTION_KINDS)
def test_the_fast_kernels_compute_the_reference_field_and_its_gradients(motion, four_threads):
    """Every fast path (blocks per thread, slab and sparse interpolation, shared MLP inputs as biases, the
    double-angle encoding) against the plain version kept in the package, values and gradients."""
    fast, reference = _random_field(motion, 5), _random_field(motion, 5, REFERENCE)
    points, dirs = torch.rand(9, 5, 3) * 2.2 - 1.1, torch.nn.functional.normalize(torch.randn(9, 3))
    theta = torch.randn(5)
    results = []
    for field in (fast, reference):
        out = field(points, dirs, theta)
        loss = (out.rgb.sum(dim=-1) + out.density + out.offsets.sum(dim=-1)) @ torch.linspace(-1, 1, 45)
        results.append((out, torch.autograd.grad(loss, list(field.parameters()))))
    (got, got_grads), (want, want_grads) = results
    for a, b in ((got.rgb, want.rgb), (got.density, want.density), (got.offsets, want.offsets)):
        assert torch.allclose(a, b, atol=1e-4)
    for a, b in zip(got_grads, want_grads):
        assert torch.allclose(a, b, rtol=1e-3, atol=1e-3)


def test_the_flat_layout_and_blocks_per_thread_agree(four_threads):
    flat, blocked = _random_field("concat", 5, Kernels(layout="flat")), _random_field("concat", 5)
    points, dirs, theta = torch.rand(7, 5, 3) * 2 - 1, torch.nn.functional.normalize(torch.randn(7, 3)), torch.randn(5)
    one, four = flat(points, dirs, theta), blocked(points, dirs, theta)  # 7 rays: padded to 4 blocks
    for a, b in ((one.rgb, four.rgb), (one.density, four.density), (one.offsets, four.offsets)):
        assert torch.allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("kernels", [FAST, REFERENCE], ids=["fast", "reference"])
def test_samples_named_by_ray_index_match_the_same_samples_in_ray_order(kernels, four_threads):
    """The empty-space-skipping path (any samples, each with its ray's index; padded to the blocks) gives what
    the dense path gives for the same samples."""
    field = _random_field("sum", 6, kernels)
    points, dirs, theta = torch.rand(8, 5, 3) * 2 - 1, torch.nn.functional.normalize(torch.randn(8, 3)), torch.randn(5)
    dense = field(points, dirs, theta)
    keep = torch.tensor([0, 3, 4, 9, 17, 18, 22, 31, 38])  # 9 of 40 samples: not a multiple of 4 blocks
    kept = points.reshape(-1, 3)[keep]
    offsets = field.warp(kept, theta)
    rgb, density = field.shade(kept, offsets, dirs, theta, ray_index=keep // 5)
    for a, b in ((dense.rgb[keep], rgb), (dense.density[keep], density), (dense.offsets[keep], offsets)):
        assert a.shape == b.shape and torch.allclose(a, b, atol=1e-5)
    rgb, density = field.shade(kept[:0], offsets[:0], dirs, theta, ray_index=keep[:0])
    assert rgb.shape == (0, 3) and density.shape == (0,) and field.warp(kept[:0], theta).shape == (0, 3)


def test_unknown_kernels_are_refused():
    with pytest.raises(ValueError, match="unknown interpolation 'cubic'"):
        Kernels(interpolation="cubic")


def test_unknown_variant_is_refused():
    with pytest.raises(ValueError, match="motion = .warp.: Input should be .concat., .sum."):
        ModelConfig(motion="warp")


@pytest.mark.parametrize("needs", [(True, True), (True, False), (False, True)])
def test_multi_distance_sample_and_its_gradients_match_3d_grid_sample(needs):
    torch.manual_seed(2)
    grid = torch.randn(3, 17, 9, 13, requires_grad=needs[0])
    points = (torch.rand(2, 200, 3) * 2 - 1).requires_grad_(needs[1])
    upstream = torch.randn(2, 9, 200)
    ours = multi_distance_sample(grid, points, levels=3)
    reference = multi_distance_sample(grid, points, 3, "reference")
    assert torch.allclose(ours, reference, atol=1e-4)  # float32 rounding of the stacked slices' rows
    inputs = [t for t in (grid, points) if t.requires_grad]
    for got, want in zip(torch.autograd.grad(ours, inputs, upstream), torch.autograd.grad(reference, inputs, upstream)):
        assert torch.allclose(got, want, rtol=1e-3, atol=1e-3)


def test_multi_distance_sample_gradients_pass_gradcheck_and_vanish_outside_the_box():
    torch.manual_seed(3)
    grid = torch.randn(2, 5, 9, 5, dtype=torch.float64, requires_grad=True)
    points = (torch.rand(2, 12, 3, dtype=torch.float64) * 1.8 - 0.9).requires_grad_()
    assert torch.autograd.gradcheck(lambda g, p: multi_distance_sample(g, p, 2), (grid, points))
    outside = torch.tensor([[[1.05, 0.0, 0.0], [0.0, -1.2, 0.3], [0.2, 0.1, 3.0]]], requires_grad=True)
    out = multi_distance_sample(grid.float(), outside, 2)
    assert torch.equal(out, torch.zeros_like(out))
    (grad,) = torch.autograd.grad(out.sum(), outside)
    assert torch.equal(grad, torch.zeros_like(grad))


def test_sampling_a_large_grid_is_accurate_to_a_thousandth_of_a_cell():
    # Row positions of a 65^3 grid's 4225 stacked slices carry float32 rounding; a linear ramp shows it.
    ramp = torch.linspace(0, 64, 65).view(1, 1, 65, 1).expand(1, 65, 65, 65).contiguous()  # the y index
    points = torch.rand(2, 5000, 3, generator=torch.Generator().manual_seed(4)) * 2 - 1
    got = multi_distance_sample(ramp, points, 1)[:, 0]
    assert (got - (points[..., 1] + 1) * 32).abs().max() < 1e-3


def test_the_sparse_lookup_of_many_channels_matches_3d_grid_sample():
    from avatarmav.avatar.model import grids

    torch.manual_seed(5)
    grid = torch.randn(grids.SPARSE_FROM, 9, 5, 13, requires_grad=True)
    points = torch.rand(2, 300, 3) * 2.2 - 1.1  # a few outside the box: zero features
    upstream = torch.randn(2, 3 * grids.SPARSE_FROM, 300)
    ours = multi_distance_sample(grid, points, levels=3)
    assert ours.grad_fn.name().startswith("_SparseMultiDistanceSample")
    reference = multi_distance_sample(grid, points, 3, "reference")
    assert torch.allclose(ours, reference, atol=1e-5)
    (got,), (want,) = torch.autograd.grad(ours, grid, upstream), torch.autograd.grad(reference, grid, upstream)
    assert torch.allclose(got, want, atol=1e-4)
