"""The throughput layers of issue 11: segment max-pooling (ties, empty segments), the 1-byte-mask dropout and the
FFN with its hidden layer recomputed in backward."""

from __future__ import annotations

import math

import pytest
import torch

from mtr_kinematic.backbone.kernels.cpu import feed_forward as ff
from mtr_kinematic.backbone.kernels.cpu.dropout import draw_drop_mask, dropout, relu_dropout_
from mtr_kinematic.backbone.kernels.cpu.segment_max import segment_max, segment_max_backward
from mtr_kinematic.backbone.layers.dropout import Dropout


def _dense_max(x: torch.Tensor, segment_of: torch.Tensor, num_segments: int, width: int) -> torch.Tensor:
    """Reference: rows scattered into a zero-filled (G, W, H) layout in row order, then ``max(dim=1)``."""
    slot = torch.zeros_like(segment_of)
    seen: dict[int, int] = {}
    for r, g in enumerate(segment_of.tolist()):
        slot[r] = seen.get(g, 0)
        seen[g] = slot[r].item() + 1
    dense = x.new_zeros(num_segments, width, x.shape[1])
    dense = dense.index_put((segment_of, slot), x)
    return dense.max(dim=1).values


def test_segment_max_equals_the_zero_filled_dense_max_values_and_gradients():
    torch.manual_seed(0)
    segment_of = torch.tensor([0, 0, 2, 2, 2, 0, 4, 4, 1])  # rows of a segment need not be contiguous
    x = torch.randn(9, 5, dtype=torch.float64).relu_().requires_grad_()
    x_ref = x.detach().clone().requires_grad_()
    out = segment_max(x, segment_of, 6)
    want = _dense_max(x_ref, segment_of, 6, 4)
    torch.testing.assert_close(out, want, rtol=0, atol=0)
    assert (out[3] == 0).all() and (out[5] == 0).all()  # segments without rows
    g = torch.randn_like(out)
    (out * g).sum().backward()
    (want * g).sum().backward()
    # the dense max may route a 0 maximum to a zero-filled slot or a zero row; neither passes a ReLU
    positive = x_ref.detach() > 0
    torch.testing.assert_close(x.grad[positive], x_ref.grad[positive], rtol=0, atol=0)
    assert (x.grad[~positive] == 0).all()


def test_segment_max_gradcheck_without_ties():
    torch.manual_seed(1)
    x = (torch.rand(12, 3, dtype=torch.float64) + 0.1).requires_grad_()
    segment_of = torch.tensor([0, 1, 1, 2, 2, 2, 0, 3, 3, 1, 0, 2])
    assert torch.autograd.gradcheck(lambda t: segment_max(t, segment_of, 4), (x,))


@pytest.mark.parametrize("segment_rows", [3, 300])
def test_segment_max_tied_maximum_sends_the_gradient_to_the_first_row(segment_rows):
    torch.manual_seed(2)
    x = torch.rand(segment_rows + 2, 4, dtype=torch.float64)
    segment_of = torch.tensor([0] * segment_rows + [1, 1])
    x[1] = x[:segment_rows].max(dim=0).values + 1.0  # row 1 holds the maximum of segment 0 ...
    x[segment_rows - 1] = x[1]  # ... and so does the last row of the segment: a tie in every channel
    x[segment_rows + 1] = x[segment_rows]  # segment 1: its two rows tie too
    out = segment_max(x, segment_of, 2)
    grad = segment_max_backward(torch.ones_like(out), x, out, segment_of)
    want = torch.zeros_like(x)
    want[1] = 1.0
    want[segment_rows] = 1.0
    torch.testing.assert_close(grad, want, rtol=0, atol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_segment_max_backward_on_pre_relu_values_equals_on_the_relu_outputs(dtype):
    """The fused point path finds the maxima on the BatchNorm outputs before the ReLU: same gradient as on
    the ReLU outputs, also where a pre-ReLU value is exactly -1 or NaN-free zeros tie, and with ties."""
    torch.manual_seed(5)
    segment_of = torch.tensor([0, 0, 0, 1, 1, 3, 3, 3, 3, 0])
    z = torch.randn(10, 6).to(dtype)
    z[3:5, 0] = -1.0  # segment 1, channel 0: maximum 0 after the ReLU, pre-ReLU values -1
    z[5:9, 1] = -2.0
    z[9] = z[0].clamp_min(3.0)  # segment 0: rows 0 and 9 tie where z[0] >= 3 ...
    z[0, 2] = z[9, 2] = 5.0  # ... and in channel 2 for sure
    relu = z.clamp_min(0)
    out = segment_max(relu, segment_of, 4)
    grad_out = torch.randn(4, 6).to(dtype)
    from_relu = segment_max_backward(grad_out, relu, out, segment_of)
    from_z = segment_max_backward(grad_out, z, out, segment_of)
    assert torch.equal(from_relu, from_z)
    assert from_z[9, 2] == 0 and from_z[0, 2] == grad_out[0, 2]  # the first of the tied rows
    assert (from_z[3:5, 0] == 0).all() and (from_z[:, :][segment_of == 2] == 0).all()
    buf = torch.full_like(z, 7.0)
    assert segment_max_backward(grad_out, z, out, segment_of, buffer=buf) is buf and torch.equal(buf, from_z)


def test_segment_max_rejects_bad_shapes():
    with pytest.raises(ValueError, match="segment_of"):
        segment_max(torch.zeros(4, 2), torch.zeros(3, dtype=torch.long), 2)


def test_drop_mask_frequency_and_reproducibility():
    torch.manual_seed(3)
    n, p = 2_000_001, 0.1  # odd: the last int64 word is half used
    drop = draw_drop_mask((n,), p)
    assert drop.dtype == torch.bool and drop.shape == (n,)
    sigma = math.sqrt(p * (1 - p) / n)
    assert abs(drop.double().mean().item() - p) < 5 * sigma
    # the two 31-bit halves of a word are independent: neighbouring entries are uncorrelated
    pairs = drop[: n - 1].view(-1, 2).double()
    assert abs((pairs[:, 0] * pairs[:, 1]).mean().item() - p * p) < 5 * math.sqrt(p * p / pairs.shape[0])
    torch.manual_seed(3)
    assert torch.equal(draw_drop_mask((n,), p), drop)


def test_large_drop_masks_in_parts_do_not_depend_on_the_thread_count(monkeypatch):
    """Masks above PART_ELEMS are drawn in independently seeded parts spread over the threads: same frequency,
    no repeated part, the same mask for 1 and 2 threads under the same seed."""
    import mtr_kinematic.backbone.kernels.cpu.dropout as dr

    monkeypatch.setattr(dr, "PART_ELEMS", 4096)
    n, p = 40 * 4096 + 3, 0.2  # 41 parts, the last one of 3 entries
    masks = []
    previous = torch.get_num_threads()
    try:
        for threads in (1, 2, 2):
            torch.set_num_threads(threads)
            torch.manual_seed(11)
            masks.append(draw_drop_mask((n,), p))
    finally:
        torch.set_num_threads(previous)
    assert torch.equal(masks[0], masks[1]) and torch.equal(masks[1], masks[2])
    drop = masks[0]
    sigma = math.sqrt(p * (1 - p) / n)
    assert abs(drop.double().mean().item() - p) < 5 * sigma
    parts = drop[: 40 * 4096].view(40, 4096)
    assert len({tuple(row.nonzero().squeeze(1)[:20].tolist()) for row in parts}) == 40  # distinct streams
    # neighbouring parts are uncorrelated
    a, b = parts[:-1].double(), parts[1:].double()
    assert abs((a * b).mean().item() - p * p) < 5 * math.sqrt(p * p / a.numel())
    torch.manual_seed(12)
    assert not torch.equal(draw_drop_mask((n,), p), drop)


def test_part_streams_give_the_same_mask_for_any_draw_size(monkeypatch):
    """A part's stream is read in steps of _DRAW_ELEMS entries: any even step size gives the same mask, a mask
    just above STREAM_MIN_ELEMS (one part) has the drop frequency, and the small-mask path below it is kept."""
    import mtr_kinematic.backbone.kernels.cpu.dropout as dr

    monkeypatch.setattr(dr, "PART_ELEMS", 8192)
    n, p = 5 * 8192 + 11, 0.3
    masks = []
    for step in (8192, 1000, 2):
        monkeypatch.setattr(dr, "_DRAW_ELEMS", step)
        torch.manual_seed(5)
        masks.append(draw_drop_mask((n,), p))
    assert torch.equal(masks[0], masks[1]) and torch.equal(masks[0], masks[2])
    monkeypatch.undo()
    m = dr.STREAM_MIN_ELEMS + 1
    drop = draw_drop_mask((m,), p)
    assert abs(drop.double().mean().item() - p) < 5 * math.sqrt(p * (1 - p) / m)
    torch.manual_seed(6)
    small = draw_drop_mask((dr.STREAM_MIN_ELEMS,), p)
    torch.manual_seed(6)
    words = torch.empty(dr.STREAM_MIN_ELEMS // 2, dtype=torch.int64).random_()
    assert torch.equal(small, words.view(torch.int32).bitwise_and((1 << 31) - 1) < int(p * (1 << 31)))


def test_dropout_scales_kept_entries_and_masks_the_gradient():
    x = torch.randn(64, 33, dtype=torch.float64, requires_grad=True)
    torch.manual_seed(4)
    out = dropout(x, 0.25, training=True)
    torch.manual_seed(4)
    drop = draw_drop_mask(x.shape, 0.25)
    torch.testing.assert_close(out, torch.where(drop, 0.0, x / 0.75), rtol=1e-15, atol=0)
    g = torch.randn_like(out)
    out.backward(g)
    torch.testing.assert_close(x.grad, torch.where(drop, 0.0, g / 0.75), rtol=1e-15, atol=0)
    assert dropout(x, 0.25, training=False) is x or torch.equal(dropout(x, 0.25, training=False), x)


def test_relu_dropout_in_place_equals_relu_then_dropout():
    base = torch.randn(50, 40, dtype=torch.float64)
    x = base.clone().requires_grad_()
    hidden = x * 1.0  # a fresh non-leaf tensor, as a Linear output is
    torch.manual_seed(5)
    out = relu_dropout_(hidden, 0.3, training=True)
    assert out.data_ptr() == hidden.data_ptr()  # computed in the input's storage
    torch.manual_seed(5)
    drop = draw_drop_mask(base.shape, 0.3)
    want = torch.where(drop, 0.0, base.relu() / 0.7)
    torch.testing.assert_close(out, want, rtol=1e-15, atol=0)
    g = torch.randn_like(out)
    out.backward(g)
    torch.testing.assert_close(x.grad, torch.where(drop | (base <= 0), 0.0, g / 0.7), rtol=1e-15, atol=0)
    ev = relu_dropout_(base.clone(), 0.3, training=False)
    torch.testing.assert_close(ev, base.relu(), rtol=0, atol=0)


def test_dropout_module_keeps_nn_dropout_interface():
    m = Dropout(0.1)
    assert isinstance(m, torch.nn.Dropout) and m.p == 0.1 and not m.state_dict()
    x = torch.randn(1000)
    assert torch.equal(m.eval()(x), x)
    y = m.train()(x)
    kept = y != 0
    torch.testing.assert_close(y[kept], x[kept] / 0.9, rtol=1e-6, atol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_smallest_k_equals_topk_on_non_negative_values(dtype):
    from mtr_kinematic.backbone.ops._compat import smallest_k

    torch.manual_seed(6)
    x = torch.rand(7, 300, dtype=dtype) * 1e3
    x[:, ::7] = float("inf")
    x[:, 3] = 0.0
    vals, idx = smallest_k(x, 20)
    want_vals, want_idx = x.topk(20, dim=-1, largest=False, sorted=True)
    assert torch.equal(vals, want_vals) and torch.equal(idx, want_idx)  # no ties in this draw


def test_spread_blocks_splits_in_order_and_keeps_grad_mode_and_errors():
    from mtr_kinematic.backbone.kernels.cpu.threads import spread_blocks

    previous = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        seen = []

        def run(part):
            seen.append((list(part), torch.is_grad_enabled(), torch.get_num_threads()))
            return sum(part)

        assert spread_blocks(run, list(range(10))) == [sum(range(0, 3)), sum(range(3, 6)), sum(range(6, 10))]
        assert sorted(p for p, _, _ in seen) == [[0, 1, 2], [3, 4, 5], [6, 7, 8, 9]]
        assert all(grad and threads == 1 for _, grad, threads in seen)  # one intra-op thread per part
        seen.clear()
        with torch.no_grad():
            spread_blocks(run, list(range(4)))
        assert len(seen) == 3 and not any(grad for _, grad, _ in seen)
        assert spread_blocks(run, [5]) == [5]  # a single block: not split
        assert torch.get_num_threads() == 3  # restored

        def fail(part):
            if 7 in part:
                raise ValueError("block 7")
            return 0

        with pytest.raises(ValueError, match="block 7"):
            spread_blocks(fail, list(range(10)))
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(previous)


def test_blocked_gather_gradients_do_not_depend_on_the_thread_split():
    """The gather kernel's backward sums the key gradients per thread part: the same up to float rounding
    for 1, 2 and 3 parts (float64)."""
    from mtr_kinematic.backbone.kernels.cpu import local_attention as la

    torch.manual_seed(6)
    q = torch.randn(300, 2, 8, dtype=torch.float64, requires_grad=True)
    k = torch.randn(200, 2, 8, dtype=torch.float64, requires_grad=True)
    rows = torch.randint(0, 200, (300, 16))
    previous, block = torch.get_num_threads(), la._GATHER_BLOCK_ELEMS
    results = []
    try:
        la._GATHER_BLOCK_ELEMS = 16 * 2 * 8 * 10  # 10 query rows per block: 30 blocks
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            out = la._gather_weights(q, k, rows)
            gq, gk = torch.autograd.grad((out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum(), (q, k))
            results.append((out, gq, gk))
    finally:
        torch.set_num_threads(previous)
        la._GATHER_BLOCK_ELEMS = block
    for out, gq, gk in results[1:]:
        assert torch.equal(out, results[0][0]) and torch.equal(gq, results[0][1])
        torch.testing.assert_close(gk, results[0][2], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_masked_scale_equals_multiply_then_masked_fill(dtype):
    """The chunked byte-mask application gives x * scale where kept and 0 where dropped, bit for bit as
    ``x.mul(scale).masked_fill_(drop, 0)`` (16-bit inputs take that path itself), over several chunks."""
    from mtr_kinematic.backbone.kernels.cpu.masked_scale import CHUNK_ELEMS, masked_scale

    torch.manual_seed(12)
    x = torch.randn(3 * CHUNK_ELEMS + 17).to(dtype)
    drop = draw_drop_mask(x.shape, 0.3)
    scale = 1.0 / 0.7
    got = masked_scale(x, drop, scale, torch.empty_like(x))
    want = x.mul(scale).masked_fill_(drop, 0.0)
    assert torch.equal(got, want) and not got[drop].any()


def _ffn_pair(dtype, d=24, f=96, seed=0):
    torch.manual_seed(seed)
    return torch.nn.Linear(d, f).to(dtype), torch.nn.Linear(f, d).to(dtype)


def _ffn_step(x0, l1, l2, p, g, recompute, monkeypatch):
    monkeypatch.setattr(ff, "recompute_applies", (lambda *a: True) if recompute else (lambda *a: False))
    for m in (l1, l2):
        m.zero_grad(set_to_none=True)
    x = x0.clone().requires_grad_()
    torch.manual_seed(11)
    out = ff.feed_forward(x, l1, l2, p, training=True)
    out.backward(g)
    return out.detach(), [x.grad] + [t.grad.clone() for t in (l1.weight, l1.bias, l2.weight, l2.bias)]


@pytest.mark.parametrize("chunk_rows", [1024, 64, 7])  # one chunk; several; rows not a multiple of it
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-13), (torch.float32, 1e-5)])
@pytest.mark.parametrize("p", [0.0, 0.3])
def test_recomputed_feed_forward_equals_the_plain_path(dtype, tol, p, chunk_rows, monkeypatch):
    monkeypatch.setattr(ff, "CHUNK_ROWS", chunk_rows)
    l1, l2 = _ffn_pair(dtype)
    x0 = torch.randn(300, 24, dtype=dtype)
    g = torch.randn(300, 24, dtype=dtype)
    out_r, grads_r = _ffn_step(x0, l1, l2, p, g, True, monkeypatch)
    out_p, grads_p = _ffn_step(x0, l1, l2, p, g, False, monkeypatch)
    # same mask (same generator state); by chunks of rows the products may round differently (the BLAS picks
    # kernels by row count), in one chunk they are the same products
    torch.testing.assert_close(out_r, out_p, rtol=tol, atol=tol)
    if chunk_rows >= x0.shape[0]:
        assert torch.equal(out_r, out_p)
    for a, b in zip(grads_r, grads_p):
        torch.testing.assert_close(a, b, rtol=tol, atol=tol)
    # against the formula with the mask drawn explicitly
    torch.manual_seed(11)
    drop = draw_drop_mask((300, 96), p) if p > 0 else torch.zeros(300, 96, dtype=torch.bool)
    want = l2(torch.where(drop, 0.0, l1(x0).relu() / (1 - p)))
    torch.testing.assert_close(out_r, want.detach(), rtol=tol, atol=tol)


def test_recomputed_feed_forward_keeps_no_hidden_float_tensor():
    l1, l2 = _ffn_pair(torch.float32, d=16, f=64)
    x = torch.randn(200, 16, requires_grad=True)
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t) or t, lambda t: t):
        out = ff.feed_forward(x, l1, l2, 0.2, training=True)
    assert ff.recompute_applies(x, 0.2, True)
    hidden_like = [t for t in saved if t.shape == (200, 64)]
    assert hidden_like and all(t.dtype == torch.bool for t in hidden_like)  # one byte per hidden entry
    assert all(t.numel() <= 200 * 64 for t in saved)
    out.sum().backward()
    assert x.grad is not None and l1.weight.grad is not None


@pytest.mark.parametrize("p", [0.0, 0.2])
def test_recomputed_feed_forward_backward_makes_no_hidden_sized_tensor(p, monkeypatch):
    """Backward runs CHUNK_ROWS rows at a time: no op output there is as large as the (M, 4 d) hidden layer
    (the recomputed hidden chunk and its gradient live in two reused (CHUNK_ROWS, 4 d) buffers)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Sizes(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.largest = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            for t in out if isinstance(out, (tuple, list)) else (out,):
                if isinstance(t, torch.Tensor):
                    self.largest = max(self.largest, t.numel())
            return out

    monkeypatch.setattr(ff, "CHUNK_ROWS", 64)
    l1, l2 = _ffn_pair(torch.float32, d=16, f=64)
    x = torch.randn(500, 16, requires_grad=True)
    out = ff.feed_forward(x, l1, l2, p, training=True)
    sizes = Sizes()
    with sizes:
        out.backward(torch.randn_like(out))
    assert 0 < sizes.largest < 500 * 64 // 2  # at most a few chunks' worth of hidden entries
    assert x.grad is not None and l1.weight.grad is not None and l2.bias.grad is not None


def test_feed_forward_uses_the_plain_path_where_recompute_does_not_apply():
    l1, l2 = _ffn_pair(torch.float32, d=8, f=32)
    x = torch.randn(10, 8)
    assert not ff.recompute_applies(x, 0.1, training=False)
    assert not ff.recompute_applies(x.view(2, 5, 8), 0.1, training=True)  # not (M, d)
    assert not ff.recompute_applies(x, 1.0, training=True)
    with torch.no_grad():
        assert not ff.recompute_applies(x, 0.1, training=True)
        torch.testing.assert_close(ff.feed_forward(x, l1, l2, 0.1, training=False), l2(l1(x).relu()), rtol=0, atol=0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not ff.recompute_applies(x, 0.1, training=True)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_feed_forward_inference_by_chunks_equals_the_modules(dtype, monkeypatch):
    """Without autograd and without active dropout the FFN runs a chunk of rows at a time through one reused
    hidden buffer: the module path's numbers up to the rounding of the products (the last chunk is 44 rows);
    with autograd, or dropout on, the module path itself."""
    monkeypatch.setattr(ff, "CHUNK_ROWS", 64)
    l1, l2 = _ffn_pair(dtype)
    x = torch.randn(300, 24, dtype=dtype)
    tol = 1e-13 if dtype == torch.float64 else 1e-6
    calls = []
    real = ff._forward_rows
    monkeypatch.setattr(ff, "_forward_rows", lambda *a: calls.append(a[0].shape) or real(*a))
    with torch.no_grad():
        want = l2(l1(x).relu())
        torch.testing.assert_close(ff.feed_forward(x, l1, l2, 0.3, training=False), want, rtol=tol, atol=tol)
        torch.testing.assert_close(ff.feed_forward(x, l1, l2, 0.0, training=True), want, rtol=tol, atol=tol)  # p = 0
        assert len(calls) == 2
        ff.feed_forward(x, l1, l2, 0.3, training=True)  # dropout on: the module path
        assert len(calls) == 2
    out = ff.feed_forward(x, l1, l2, 0.3, training=False)  # parameters need gradients: the module path
    assert len(calls) == 2 and out.requires_grad and torch.equal(out.detach(), want)
    for t in (l1.weight, l2.weight, l1.bias):
        t.requires_grad_(False)
    out = ff.feed_forward(x, l1, l2, 0.3, training=False)  # only linear2's bias trains: still the module path
    assert len(calls) == 2 and out.requires_grad
    out.sum().backward()
    assert l2.bias.grad is not None


@pytest.mark.parametrize("path", ["cpu", "reference", "device"])
def test_feed_forward_recomputes_on_the_cpu_kernels_only(path):
    """The recomputing FFN node is the ``cpu`` kernels' (its grad_fn says which path ran); ``reference`` and
    ``device`` run ``linear2(dropout(relu(linear1(x))))`` with autograd, with the same output without dropout."""
    from mtr_kinematic.backbone.layers.feed_forward import feed_forward

    l1, l2 = _ffn_pair(torch.float64, d=8, f=32)
    x = torch.randn(10, 8, dtype=torch.float64, requires_grad=True)
    assert ff.recompute_applies(x, 0.1, training=True)
    out = feed_forward(x, l1, l2, 0.1, training=True, kernels=path)
    plain = feed_forward(x, l1, l2, 0.0, training=True, kernels=path)
    recomputed = type(out.grad_fn).__name__.startswith("_RecomputedFeedForward")
    assert recomputed == (path == "cpu"), type(out.grad_fn).__name__
    torch.testing.assert_close(plain, l2(l1(x).relu()), rtol=1e-13, atol=1e-13)
