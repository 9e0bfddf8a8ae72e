"""Pure-PyTorch kNN / local attention / attention layers against brute-force references written here."""

from __future__ import annotations

import math

import pytest
import torch

from mtr_kinematic.backbone.layers import (
    MultiheadAttention,
    MultiheadAttentionLocal,
    build_mlps,
    gen_sineembed_for_position,
)
from mtr_kinematic.backbone.ops import (
    attention_value_computation,
    attention_weight_computation,
    batch_offsets_from_counts,
    choose_kernel,
    knn_batch_mlogk,
    knn_dense,
    knn_stacked,
    local_attention_values,
    local_attention_weights,
)

KERNELS = ("gather", "dense")


# ----------------------------------------------------------------------------- references
def brute_knn(points: torch.Tensor, k: int) -> list[list[int]]:
    """k nearest (3-D squared distance) of every point among ``points``, python loops, -1 padded."""
    out = []
    n = points.shape[0]
    for i in range(n):
        d = [(float(((points[i] - points[j]) ** 2).sum()), j) for j in range(n)]
        d.sort()
        row = [j for _, j in d[:k]]
        out.append(row + [-1] * (k - len(row)))
    return out


def random_stacked_layout(counts, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = [torch.rand(c, 3, generator=g) * torch.tensor([50.0, 50.0, 20.0]) for c in counts]
    return pts, g


def ref_local_weights(q, k, index_pair, qbatch, key_cnt):
    offsets = [0]
    for c in key_cnt.tolist():
        offsets.append(offsets[-1] + c)
    out = torch.zeros(index_pair.shape[0], index_pair.shape[1], q.shape[1], dtype=q.dtype)
    for i in range(index_pair.shape[0]):
        for j in range(index_pair.shape[1]):
            idx = int(index_pair[i, j])
            if idx == -1:
                continue
            out[i, j] = (q[i] * k[offsets[int(qbatch[i])] + idx]).sum(-1)
    return out


def ref_local_values(w, v, index_pair, qbatch, key_cnt):
    offsets = [0]
    for c in key_cnt.tolist():
        offsets.append(offsets[-1] + c)
    out = torch.zeros(index_pair.shape[0], v.shape[1], v.shape[2], dtype=v.dtype)
    for i in range(index_pair.shape[0]):
        for j in range(index_pair.shape[1]):
            idx = int(index_pair[i, j])
            if idx == -1:
                continue
            out[i] += w[i, j][:, None] * v[offsets[int(qbatch[i])] + idx]
    return out


def make_local_problem(
    key_counts, q_counts, list_len, h=2, d=4, dv=3, seed=0, shuffle_queries=True, duplicates=False, dtype=torch.float64
):
    """Random stacked q/k/v and index lists with -1 entries, samples of different sizes."""
    g = torch.Generator().manual_seed(seed)
    key_cnt = torch.tensor(key_counts, dtype=torch.int32)
    qbatch = torch.cat([torch.full((c,), b, dtype=torch.int32) for b, c in enumerate(q_counts)])
    if shuffle_queries:
        qbatch = qbatch[torch.randperm(qbatch.numel(), generator=g)]
    rows = []
    for b in qbatch.tolist():
        n = key_counts[b]
        if duplicates:
            row = torch.randint(0, n, (list_len,), generator=g)
        else:
            perm = torch.randperm(n, generator=g)[:list_len]
            row = torch.full((list_len,), -1, dtype=torch.long)
            row[: perm.numel()] = perm
        drop = torch.rand(list_len, generator=g) < 0.25
        row = torch.where(drop, torch.full_like(row, -1), row)
        rows.append(row)
    index_pair = torch.stack(rows).int()
    q = torch.randn(qbatch.numel(), h, d, generator=g, dtype=dtype)
    k = torch.randn(int(key_cnt.sum()), h, d, generator=g, dtype=dtype)
    v = torch.randn(int(key_cnt.sum()), h, dv, generator=g, dtype=dtype)
    return q, k, v, index_pair, qbatch, key_cnt


# ----------------------------------------------------------------------------- kNN
def test_knn_dense_matches_brute_force_with_padding_and_small_samples():
    counts = [7, 1, 3, 12, 0]  # includes a one-token sample, fewer tokens than k, and an empty row
    n, k = 12, 5
    pts, g = random_stacked_layout(counts, seed=1)
    pos = torch.rand(len(counts), n, 3, generator=g) * 100  # garbage at invalid slots
    mask = torch.zeros(len(counts), n, dtype=torch.bool)
    for b, c in enumerate(counts):
        slots = torch.randperm(n, generator=g)[:c].sort().values  # valid tokens scattered among invalid ones
        pos[b, slots] = pts[b]
        mask[b, slots] = True
    idx = knn_dense(pos, mask, k)
    assert idx.shape == (len(counts), n, k) and idx.dtype == torch.long
    for b, c in enumerate(counts):
        ref = brute_knn(pts[b], k)
        got = idx[b][mask[b]].tolist()
        assert len(got) == c
        for r_row, g_row in zip(ref, got):
            assert r_row == g_row  # sorted by distance, no ties with random floats; -1 padded
        assert (idx[b][~mask[b]] == -1).all()


def test_knn_uses_3d_distance():
    # xy-nearest is token 1, xyz-nearest is token 2
    pos = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 10.0], [0.0, 3.0, 0.0]]])
    mask = torch.ones(1, 3, dtype=torch.bool)
    assert knn_dense(pos, mask, 2)[0, 0].tolist() == [0, 2]


@pytest.mark.parametrize("k", [1, 4, 20])
def test_knn_stacked_and_upstream_wrapper_match_brute_force(k):
    counts = [9, 2, 15]
    pts, g = random_stacked_layout(counts, seed=2)
    xyz = torch.cat(pts)
    batch = torch.cat([torch.full((c,), b) for b, c in enumerate(counts)]).int()
    offsets = batch_offsets_from_counts(torch.tensor(counts, dtype=torch.int32))
    perm = torch.randperm(xyz.shape[0], generator=g)  # queries in any order
    got = knn_stacked(xyz[perm], batch[perm], xyz, offsets, k)
    up = knn_batch_mlogk(xyz, xyz, batch, offsets, k)
    assert up.dtype == torch.int32
    refs = [brute_knn(p, k) for p in pts]
    local = torch.cat([torch.arange(c) for c in counts])
    for row, i in enumerate(perm.tolist()):
        assert got[row].tolist() == refs[int(batch[i])][int(local[i])]
        assert up[i].tolist() == refs[int(batch[i])][int(local[i])]


def test_knn_validates_inputs():
    with pytest.raises(ValueError, match="mask must be a bool"):
        knn_dense(torch.zeros(1, 3, 3), torch.ones(1, 3), 2)
    with pytest.raises(ValueError, match="base_offsets"):
        knn_stacked(torch.zeros(2, 3), torch.zeros(2, dtype=torch.long), torch.zeros(2, 3), torch.tensor([0, 3]), 1)


# ----------------------------------------------------------------------------- local attention products
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("duplicates", [False, True])
@pytest.mark.parametrize("shuffle", [False, True])
def test_local_products_match_loop_reference(kernel, duplicates, shuffle):
    q, k, v, ip, qb, kc = make_local_problem(
        [6, 2, 9], [4, 3, 5], list_len=5, duplicates=duplicates, shuffle_queries=shuffle
    )
    w = local_attention_weights(q, k, ip, qb, kc, kernel=kernel)
    torch.testing.assert_close(w, ref_local_weights(q, k, ip, qb, kc))
    probs = torch.rand(w.shape, dtype=w.dtype)
    out = local_attention_values(probs, v, ip, qb, kc, kernel=kernel)
    torch.testing.assert_close(out, ref_local_values(probs, v, ip, qb, kc))
    # upstream argument order
    torch.testing.assert_close(attention_weight_computation(None, kc, qb, ip, q, k, kernel=kernel), w)
    torch.testing.assert_close(attention_value_computation(None, kc, qb, ip, probs, v, kernel=kernel), out)


def test_local_products_equal_key_counts_fast_path():
    # the map decoder layout: every sample has the same number of keys and of (sorted) queries
    q, k, v, ip, qb, kc = make_local_problem([8, 8, 8], [3, 3, 3], list_len=6, shuffle_queries=False)
    for kernel in KERNELS:
        torch.testing.assert_close(
            local_attention_weights(q, k, ip, qb, kc, kernel=kernel), ref_local_weights(q, k, ip, qb, kc)
        )


def test_auto_kernel_choice():
    assert choose_kernel("auto", 16, torch.tensor([900, 850])) == "gather"
    assert choose_kernel("auto", 384, torch.tensor([768, 768])) == "dense"
    with pytest.raises(ValueError, match="'auto', 'gather' or 'dense'"):
        choose_kernel("fast", 3, torch.tensor([3]))


def dense_masked_reference(query, key, value, index_pair, qbatch, key_cnt, num_heads, attn: MultiheadAttentionLocal):
    """Per query: ordinary softmax attention over the keys of its sample, with unlisted keys masked."""
    e = attn.embed_dim
    if attn.without_weight:
        q, kk, vv = query, key, value
    else:
        w, b = attn.in_proj_weight, attn.in_proj_bias
        q, kk, vv = query @ w[:e].T + b[:e], key @ w[e : 2 * e].T + b[e : 2 * e], value @ w[2 * e :].T + b[2 * e :]
    hd, vd = e // num_heads, vv.shape[1] // num_heads
    offsets = torch.cumsum(key_cnt.long(), 0) - key_cnt.long()
    outs = []
    for i in range(query.shape[0]):
        b = int(qbatch[i])
        lo, n = int(offsets[b]), int(key_cnt[b])
        listed = torch.zeros(n, dtype=torch.bool)
        for idx in index_pair[i].tolist():
            if idx >= 0:
                listed[idx] = True
        head_out = []
        for hh in range(num_heads):
            qi = q[i, hh * hd : (hh + 1) * hd]
            ki = kk[lo : lo + n, hh * hd : (hh + 1) * hd]
            vi = vv[lo : lo + n, hh * vd : (hh + 1) * vd]
            logits = (ki @ qi) / math.sqrt(hd)
            if listed.any():
                p = torch.softmax(logits.masked_fill(~listed, float("-inf")), 0)
                head_out.append(p @ vi)
            else:
                head_out.append(vi.new_zeros(vd))
        outs.append(torch.cat(head_out))
    out = torch.stack(outs)
    return out @ attn.out_proj.weight.T + attn.out_proj.bias


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("without_weight", [False, True])
def test_local_attention_module_and_gradients_match_dense_masked_reference(kernel, without_weight):
    torch.manual_seed(0)
    h, e = 2, 8
    vdim = 6 if without_weight else e
    _, _, _, ip, qb, kc = make_local_problem([5, 1, 7], [3, 2, 4], list_len=4)
    ip[0] = -1  # a query without any key
    nq, nk = ip.shape[0], int(kc.sum())
    attn = MultiheadAttentionLocal(e, h, dropout=0.0, without_weight=without_weight, vdim=vdim, kernel=kernel)
    attn = attn.double()
    with torch.no_grad():
        attn.out_proj.bias.normal_()
        if not without_weight:
            attn.in_proj_bias.normal_()
    query = torch.randn(nq, e, dtype=torch.float64, requires_grad=True)
    key = torch.randn(nk, e, dtype=torch.float64, requires_grad=True)
    value = torch.randn(nk, vdim, dtype=torch.float64, requires_grad=True)
    out, weights = attn(
        query,
        key,
        value,
        index_pair=ip,
        query_batch_cnt=None,
        key_batch_cnt=kc,
        index_pair_batch=qb,
        vdim=vdim if without_weight else None,
    )
    ref = dense_masked_reference(query, key, value, ip, qb, kc, h, attn)
    torch.testing.assert_close(out, ref)
    assert weights.shape == ip.shape and torch.isfinite(weights).all()
    torch.testing.assert_close(weights[0], torch.zeros_like(weights[0]))
    listed = ip >= 0
    torch.testing.assert_close(weights.sum(1)[listed.any(1)], torch.ones(int(listed.any(1).sum()), dtype=torch.float64))
    g = torch.randn_like(out)
    grads = torch.autograd.grad((out * g).sum(), (query, key, value))
    grads_ref = torch.autograd.grad((ref * g).sum(), (query, key, value))
    for a, b in zip(grads, grads_ref):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b)


def test_local_attention_attn_mask_blocks_entries():
    torch.manual_seed(1)
    _, _, _, ip, qb, kc = make_local_problem([6, 6], [2, 2], list_len=4, shuffle_queries=False)
    attn = MultiheadAttentionLocal(4, 2).double().eval()
    x = torch.randn(int(kc.sum()), 4, dtype=torch.float64)
    q = torch.randn(ip.shape[0], 4, dtype=torch.float64)
    block = torch.zeros_like(ip, dtype=torch.bool)
    block[:, 0] = True
    out_masked = attn(q, x, x, ip, None, kc, qb, attn_mask=block)[0]
    out_dropped = attn(q, x, x, torch.where(block, torch.full_like(ip, -1), ip), None, kc, qb)[0]
    torch.testing.assert_close(out_masked, out_dropped)


# ----------------------------------------------------------------------------- dense attention
def test_multihead_attention_matches_torch_nn():
    torch.manual_seed(0)
    e, h, L, S, N = 8, 2, 3, 5, 4
    ours = MultiheadAttention(e, h, dropout=0.0)
    ref = torch.nn.MultiheadAttention(e, h, dropout=0.0)
    assert set(ours.state_dict()) == set(ref.state_dict())
    with torch.no_grad():
        ours.in_proj_bias.normal_()
        ours.out_proj.bias.normal_()
    ref.load_state_dict(ours.state_dict())
    q, k, v = torch.randn(L, N, e), torch.randn(S, N, e), torch.randn(S, N, e)
    kpm = torch.zeros(N, S, dtype=torch.bool)
    kpm[1, :3] = True
    am = torch.zeros(L, S, dtype=torch.bool)
    am[0, 4] = True
    o1, w1 = ours(q, k, v, key_padding_mask=kpm, attn_mask=am)
    o2, w2 = ref(q, k, v, key_padding_mask=kpm, attn_mask=am)
    torch.testing.assert_close(o1, o2)
    torch.testing.assert_close(w1, w2)
    bf = MultiheadAttention(e, h, batch_first=True)
    bf.load_state_dict(ours.state_dict())
    o3, _ = bf(q.transpose(0, 1), k.transpose(0, 1), v.transpose(0, 1), key_padding_mask=kpm, attn_mask=am)
    torch.testing.assert_close(o3.transpose(0, 1), o2)


def test_multihead_attention_without_weight_and_vdim():
    """DAB-DETR cross-attention layout: q/k of width 2d, values of width d, no in-projection."""
    torch.manual_seed(0)
    e, vdim, h, L, S, N = 8, 4, 2, 3, 5, 2
    attn = MultiheadAttention(e, h, vdim=vdim, without_weight=True)
    assert sorted(attn.state_dict()) == ["out_proj.bias", "out_proj.weight"]
    assert attn.out_proj.weight.shape == (vdim, vdim) and (attn.out_proj.bias == 0).all()
    q, k, v = torch.randn(L, N, e), torch.randn(S, N, e), torch.randn(S, N, vdim)
    kpm = torch.zeros(N, S, dtype=torch.bool)
    kpm[0, -2:] = True
    out, _ = attn(q, k, v, key_padding_mask=kpm)
    hd, vd = e // h, vdim // h
    ref = torch.zeros(L, N, vdim)
    for n in range(N):
        for hh in range(h):
            logits = q[:, n, hh * hd : (hh + 1) * hd] @ k[:, n, hh * hd : (hh + 1) * hd].T / math.sqrt(hd)
            p = torch.softmax(logits.masked_fill(kpm[n][None], float("-inf")), -1)
            ref[:, n, hh * vd : (hh + 1) * vd] = p @ v[:, n, hh * vd : (hh + 1) * vd]
    ref = ref @ attn.out_proj.weight.T + attn.out_proj.bias
    torch.testing.assert_close(out, ref)


def test_attention_parameter_layout():
    assert set(MultiheadAttention(6, 2, kdim=4, vdim=4).state_dict()) == {
        "q_proj_weight",
        "k_proj_weight",
        "v_proj_weight",
        "in_proj_bias",
        "out_proj.weight",
        "out_proj.bias",
    }
    local = MultiheadAttentionLocal(8, 2)
    assert {k: tuple(v.shape) for k, v in local.state_dict().items()} == {
        "in_proj_weight": (24, 8),
        "in_proj_bias": (24,),
        "out_proj.weight": (8, 8),
        "out_proj.bias": (8,),
    }
    assert sorted(MultiheadAttentionLocal(16, 2, without_weight=True, vdim=8).state_dict()) == [
        "out_proj.bias",
        "out_proj.weight",
    ]
    with pytest.raises(ValueError, match="multiple of num_heads"):
        MultiheadAttention(6, 4)


# ----------------------------------------------------------------------------- small layers
@pytest.mark.parametrize("hidden_dim", [16, 64])
def test_sine_embedding_matches_formula(hidden_dim):
    pos = torch.randn(3, 4, 4) * 10
    half = hidden_dim // 2

    def embed(u):
        cols = []
        for i in range(half):
            t = 10000 ** (2 * (i // 2) / half)
            a = u * 2 * math.pi / t
            cols.append(torch.sin(a) if i % 2 == 0 else torch.cos(a))
        return torch.stack(cols, -1)

    got2 = gen_sineembed_for_position(pos[..., :2], hidden_dim)
    torch.testing.assert_close(got2, torch.cat([embed(pos[..., 1]), embed(pos[..., 0])], -1))
    got4 = gen_sineembed_for_position(pos, hidden_dim)
    ref4 = torch.cat([embed(pos[..., 1]), embed(pos[..., 0]), embed(pos[..., 2]), embed(pos[..., 3])], -1)
    torch.testing.assert_close(got4, ref4)
    torch.testing.assert_close(gen_sineembed_for_position(pos[0, :, :2], hidden_dim), got2[0])  # any leading dims
    with pytest.raises(ValueError, match="must be 2"):
        gen_sineembed_for_position(pos[..., :3], hidden_dim)


def test_build_mlps_layout():
    m = build_mlps(5, [7, 7, 3], ret_before_act=True)
    assert [type(x).__name__ for x in m] == ["Linear", "BatchNorm1d", "ReLU"] * 2 + ["Linear"]
    assert m[0].bias is None and m[6].bias is not None
    m = build_mlps(5, [7, 3], without_norm=True)
    assert [type(x).__name__ for x in m] == ["Linear", "ReLU", "Linear", "ReLU"]
    assert sorted(m.state_dict()) == ["0.bias", "0.weight", "2.bias", "2.weight"]
    assert m(torch.randn(4, 5)).shape == (4, 3)
    with pytest.raises(ValueError, match="at least one"):
        build_mlps(5, [])


@pytest.mark.parametrize("kernel", KERNELS)
def test_local_products_sample_without_keys(kernel):
    # sample 1 has no keys: its queries list only -1 and get zero weights/values
    q, k, v, ip, qb, kc = make_local_problem([4, 0, 3], [2, 2, 2], list_len=3, shuffle_queries=False)
    ip[qb == 1] = -1
    w = local_attention_weights(q, k, ip, qb, kc, kernel=kernel)
    torch.testing.assert_close(w, ref_local_weights(q, k, ip, qb, kc))
    out = local_attention_values(torch.rand_like(w), v, ip, qb, kc, kernel=kernel)
    assert (out[qb == 1] == 0).all()
    empty = local_attention_values(w[:, :, :], v[:0], torch.full_like(ip, -1), qb, torch.zeros_like(kc), kernel=kernel)
    assert empty.shape == (ip.shape[0], v.shape[1], v.shape[2]) and (empty == 0).all()


# ----------------------------------------------------------------------------- blocked kernels (speed paths)
@pytest.mark.parametrize("block", [1, 40, 1 << 19])  # one query row per block, a few rows, everything at once
def test_blocked_gather_kernel_forward_and_gradcheck(monkeypatch, block):
    """The gather kernel works on blocks of query rows and re-gathers in backward: every block size gives
    the loop reference, and the hand-written backward passes gradcheck, with repeated keys, -1 entries, a
    sample with fewer keys than the list length and a sample without keys."""
    import mtr_kinematic.backbone.kernels.cpu.local_attention as la

    monkeypatch.setattr(la, "_GATHER_BLOCK_ELEMS", block)
    q, k, v, ip, qb, kc = make_local_problem([6, 2, 0, 9], [3, 2, 2, 4], list_len=5, duplicates=False)
    ip[qb == 2] = -1  # the sample without keys lists nothing
    ip[0, :3] = ip[0, 3]  # a key listed several times counts several times
    w = local_attention_weights(q, k, ip, qb, kc, kernel="gather")
    torch.testing.assert_close(w, ref_local_weights(q, k, ip, qb, kc))
    probs = torch.rand(w.shape, dtype=w.dtype)
    torch.testing.assert_close(
        local_attention_values(probs, v, ip, qb, kc, kernel="gather"), ref_local_values(probs, v, ip, qb, kc)
    )
    qg, kg, vg, pg = (t.clone().requires_grad_() for t in (q, k, v, probs))
    assert torch.autograd.gradcheck(lambda a, b: local_attention_weights(a, b, ip, qb, kc, kernel="gather"), (qg, kg))
    assert torch.autograd.gradcheck(lambda a, b: local_attention_values(a, b, ip, qb, kc, kernel="gather"), (pg, vg))


def test_blocked_gather_kernel_mixed_dtypes_follow_promotion():
    # under autocast the queries may be bfloat16 while the keys are float32: computed in the promoted dtype
    q, k, v, ip, qb, kc = make_local_problem([5, 4], [3, 3], list_len=3, dtype=torch.float32)
    w = local_attention_weights(q.bfloat16(), k, ip, qb, kc, kernel="gather")
    assert w.dtype == torch.float32
    torch.testing.assert_close(w, ref_local_weights(q.bfloat16().float(), k, ip, qb, kc))


@pytest.mark.parametrize("block", [1, 30, 1 << 20])  # query rows of one sample per block, or several samples
def test_knn_blocking_does_not_change_the_result(monkeypatch, block):
    import mtr_kinematic.backbone.kernels.cpu.knn as knn_module

    counts = [7, 1, 3, 12, 0]
    n, k = 12, 5
    pts, g = random_stacked_layout(counts, seed=3)
    pos = torch.rand(len(counts), n, 3, generator=g) * 100
    mask = torch.zeros(len(counts), n, dtype=torch.bool)
    for b, c in enumerate(counts):
        slots = torch.randperm(n, generator=g)[:c].sort().values
        pos[b, slots] = pts[b]
        mask[b, slots] = True
    monkeypatch.setattr(knn_module, "_BLOCK_ELEMS", block)
    idx = knn_dense(pos, mask, k)
    for b in range(len(counts)):
        assert idx[b][mask[b]].tolist() == brute_knn(pts[b], k)
        assert (idx[b][~mask[b]] == -1).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_knn_two_stage_selection_equals_the_full_ranking(monkeypatch, dtype):
    import mtr_kinematic.backbone.kernels.cpu.knn as knn_module

    widths = []
    ranked = knn_module.smallest_k

    def spy(x, k, dim=-1, sorted=True):
        widths.append(x.shape[-1])
        return ranked(x, k, dim=dim, sorted=sorted)

    monkeypatch.setattr(knn_module, "smallest_k", spy)
    g = torch.Generator().manual_seed(5)
    k, cols = 16, 8 * 40
    dist = torch.rand(60, cols, generator=g, dtype=dtype) * 100
    dist[:, 3::7] = float("inf")  # missing columns
    dist[7, 10:] = float("inf")  # a row with fewer than k finite entries
    dist[8] = float("inf")  # a row with none
    dist[9, :5] = 0.0  # zeros, ties among them below the k-th place
    vals, cols_got = knn_module._smallest_k_two_stage(dist, k)
    assert widths == [cols // 8, k * 8]  # the group minima, then the chosen groups' entries
    ref_vals, ref_cols = ranked(dist, k)
    assert torch.equal(vals, ref_vals)  # the row's own values, sorted
    assert torch.equal(vals, dist.gather(1, cols_got))
    finite = torch.isfinite(ref_vals)
    for r in range(dist.shape[0]):  # random floats: the same columns (order within the zeros of row 9 aside)
        assert sorted(cols_got[r][finite[r]].tolist()) == sorted(ref_cols[r][finite[r]].tolist())
    widths.clear()
    knn_module._smallest_k_two_stage(dist[:, : cols - 1], k)  # not whole groups: the full ranking
    knn_module._smallest_k_two_stage(dist[:, : 8 * (2 * k - 1)], k)  # fewer than 2 k groups: the full ranking
    assert widths == [cols - 1, 8 * (2 * k - 1)]


@pytest.mark.parametrize("block", [1 << 19, 1000])
def test_knn_dense_on_large_samples_with_ties_returns_k_nearest(monkeypatch, block):
    # integer coordinates: squared distances exact in float32 and full of ties; samples of 300 (whole groups
    # after padding to 304), 257, exactly k and fewer than k tokens, an empty one; 1000 floats per block: many
    # row blocks per sample, of unequal sizes
    import mtr_kinematic.backbone.kernels.cpu.knn as knn_module

    monkeypatch.setattr(knn_module, "_BLOCK_ELEMS", block)
    counts, n, k = [300, 10, 0, 257, 16], 300, 16
    g = torch.Generator().manual_seed(6)
    pos = torch.randint(-40, 40, (len(counts), n, 3), generator=g).float()
    pos[..., 2] = torch.randint(0, 3, (len(counts), n), generator=g).float()
    mask = torch.zeros(len(counts), n, dtype=torch.bool)
    for b, c in enumerate(counts):
        mask[b, torch.randperm(n, generator=g)[:c]] = True
    idx = knn_dense(pos, mask, k)
    for b, c in enumerate(counts):
        pts = pos[b][mask[b]].double()
        d = ((pts[:, None] - pts[None]) ** 2).sum(-1)  # exact
        got = idx[b][mask[b]]
        assert (idx[b][~mask[b]] == -1).all()
        if c < k:
            assert (got[:, c:] == -1).all()
        m = min(c, k)
        for i in range(c):
            row = got[i, :m]
            assert row.min() >= 0 and len(set(row.tolist())) == m  # distinct tokens of the sample
            chosen = d[i, row]
            assert torch.equal(chosen, chosen.sort().values)  # sorted by distance
            assert torch.equal(chosen, d[i].sort().values[:m])  # the k smallest distances (ties: any of them)


def test_knn_exact_ties_return_one_of_the_tied_tokens():
    # tokens 1 and 2 are at exactly the same distance from token 0; k=2 must return 0 and one of them
    pos = torch.tensor([[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [9.0, 9.0, 0.0]]])
    got = knn_dense(pos, torch.ones(1, 4, dtype=torch.bool), 2)[0, 0].tolist()
    assert got[0] == 0 and got[1] in (1, 2)


# ----------------------------------------------------------------------------- waypoint distances (map collection)
def _broadcast_min_distance(waypoints, points):
    """Upstream's formulation: one broadcast difference, ``vector_norm`` over xy, min over the waypoints."""
    return (
        torch.linalg.vector_norm(waypoints[:, :, None, :, :] - points[:, None, :, None, :], dim=-1).min(dim=-1).values
    )


@pytest.mark.parametrize("shape", [(3, 5, 7, 40), (2, 3, 1, 50), (1, 70, 80, 20)])
def test_min_waypoint_distance_is_bit_identical_to_the_broadcast(monkeypatch, shape):
    import mtr_kinematic.backbone.kernels.cpu.point_distance as pd
    from mtr_kinematic.backbone.ops import min_waypoint_distance

    n, q, t, p = shape
    g = torch.Generator().manual_seed(sum(shape))
    waypoints = torch.randn(n, q, t, 2, generator=g) * 60
    points = torch.randn(n, p, 2, generator=g) * 60
    ref = _broadcast_min_distance(waypoints, points)
    for block in (64, 1 << 18):  # several query blocks per sample / several samples per block
        monkeypatch.setattr(pd, "_BLOCK_ELEMS", block)
        assert torch.equal(min_waypoint_distance(waypoints, points), ref)


def _assert_exact_top_k_sets(idx, ref, k):
    """Every row of ``idx (N, Q, k)`` holds k distinct points: all those strictly nearer than the k-th exact
    distance of ``ref (N, Q, P)`` and otherwise only points at exactly that distance; samples 1.. have no
    ties, so there it is exactly topk's set."""
    kth = ref.sort(dim=-1).values[..., k - 1 : k]
    for s in range(idx.shape[0]):
        for j in range(idx.shape[1]):
            chosen = set(idx[s, j].tolist())
            assert len(chosen) == k
            strictly_inside = set((ref[s, j] < kth[s, j]).nonzero().flatten().tolist())
            at_boundary = set((ref[s, j] == kth[s, j]).nonzero().flatten().tolist())
            assert strictly_inside <= chosen <= strictly_inside | at_boundary
            if s > 0:
                assert chosen == set(ref[s, j].topk(k, largest=False).indices.tolist())


@pytest.mark.parametrize("set_only", [False, True])  # nearest_to_waypoints / nearest_set_to_waypoints
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("t", [3, 9])  # 3: the elementwise ranking; 9: the expanded (matrix-product) one
def test_nearest_to_waypoints_selects_exactly_the_broadcast_set(monkeypatch, dtype, t, set_only):
    """The fast ranking plus the exact re-check of unsure rows returns the exact top-k set, including rows
    whose k-th and (k+1)-th distances tie exactly (duplicated points) and the k == P case; the set-only
    variant proves its sets from the ranking's bounds alone (no chosen distances) and finds the same sets."""
    import mtr_kinematic.backbone.kernels.cpu.point_distance as pd
    from mtr_kinematic.backbone.ops import nearest_set_to_waypoints, nearest_to_waypoints

    g = torch.Generator().manual_seed(4)
    n, q, p, k = 3, 6, 60, 9  # odd k: the k-th and (k+1)-th of sample 0 are a duplicated pair
    waypoints = (torch.randn(n, q, t, 2, generator=g) * 50).to(dtype)
    points = (torch.randn(n, p, 2, generator=g) * 50).to(dtype)
    points[0, 1::2] = points[0, 0::2]  # sample 0: every point twice -> exact ties at the boundary
    ref = _broadcast_min_distance(waypoints, points)
    calls = []
    real_exact = pd.waypoint_distance
    monkeypatch.setattr(pd, "waypoint_distance", lambda w, pts: calls.append(w.shape[1]) or real_exact(w, pts))
    monkeypatch.setattr(pd, "_BLOCK_ELEMS", 100)  # several blocks in the fast pass too
    if set_only:
        idx = nearest_set_to_waypoints(waypoints, points, k)
        assert idx.shape == (n, q, k) and idx.dtype == torch.int64
    else:
        vals, idx = nearest_to_waypoints(waypoints, points, k)
    assert calls, "the tied rows of sample 0 must have been re-checked exactly"
    _assert_exact_top_k_sets(idx, ref, k)
    if set_only:
        monkeypatch.setattr(pd, "waypoint_distance", real_exact)
        full_idx = nearest_to_waypoints(waypoints, points, k)[1]
        assert torch.equal(idx[1:].sort(dim=-1).values, full_idx[1:].sort(dim=-1).values)  # no ties there
        all_idx = nearest_set_to_waypoints(waypoints, points, p)
    else:
        torch.testing.assert_close(vals, ref.gather(-1, idx), rtol=1e-5, atol=0)
        all_idx = nearest_to_waypoints(waypoints, points, p)[1]
    assert (all_idx.sort(dim=-1).values == torch.arange(p)).all()
    fn = nearest_set_to_waypoints if set_only else nearest_to_waypoints
    with pytest.raises(ValueError, match=f"{fn.__name__}: k must be in"):
        fn(waypoints, points, p + 1)


@pytest.mark.parametrize("t", [3, 9])
def test_nearest_set_to_waypoints_max_distance_masks_as_the_distances_would(t):
    """``max_distance``: the chosen points beyond it become -1, exactly where nearest_to_waypoints' distances
    exceed it: far-away (invalid) points at 1e7, and a limit set to a chosen point's own distance (kept) or the
    float just below it (dropped), where the bounds cannot decide and the distance is computed."""
    from mtr_kinematic.backbone.ops import nearest_set_to_waypoints, nearest_to_waypoints

    g = torch.Generator().manual_seed(13)
    n, q, p, k = 2, 5, 40, 12
    waypoints = torch.cumsum(torch.randn(n, q, t, 2, generator=g), dim=2) * 10
    points = torch.randn(n, p, 2, generator=g) * 30
    points[:, 30:] = 1e7  # invalid polylines as the decoder fills them
    points[1, 2:6] = 5e5  # sample 1: 2 near points, 4 at (5e5, 5e5), 34 invalid: 6 invalid ones chosen
    points[1, 6:] = 1e7
    vals, ref_idx = nearest_to_waypoints(waypoints, points, k)

    def as_sets(idx):
        return [sorted(r) for r in idx.flatten(0, 1).tolist()]

    for limit in (1e7, 1e6, 1e4, float(vals[0, 0, 3])):
        want = ref_idx.masked_fill(vals > limit, -1)
        assert as_sets(nearest_set_to_waypoints(waypoints, points, k, max_distance=limit)) == as_sets(want)
    d = vals[0, 0, 3].item()  # a chosen point's distance: kept at the limit d, dropped just below it
    below = torch.nextafter(vals[0, 0, 3], torch.tensor(0.0)).item()
    kept = nearest_set_to_waypoints(waypoints, points, k, max_distance=d)
    dropped = nearest_set_to_waypoints(waypoints, points, k, max_distance=below)
    assert int(ref_idx[0, 0, 3]) in kept[0, 0].tolist()
    assert int(ref_idx[0, 0, 3]) not in dropped[0, 0].tolist()
    assert as_sets(dropped) == as_sets(ref_idx.masked_fill(vals > below, -1))


def test_waypoint_distances_of_16_bit_waypoints_are_computed_in_float32():
    # under autocast the predicted waypoints arrive in bfloat16, the map in float32
    from mtr_kinematic.backbone.ops import min_waypoint_distance, nearest_to_waypoints

    g = torch.Generator().manual_seed(8)
    waypoints = (torch.randn(2, 3, 5, 2, generator=g) * 30).bfloat16()
    points = torch.randn(2, 20, 2, generator=g) * 30
    ref = _broadcast_min_distance(waypoints.float(), points)
    assert torch.equal(min_waypoint_distance(waypoints, points), ref)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        vals, idx = nearest_to_waypoints(waypoints, points, 4)
    assert vals.dtype == torch.float32
    assert torch.equal(idx.sort(-1).values, ref.topk(4, largest=False).indices.sort(-1).values)


def test_single_intra_op_thread_restores_the_thread_count():
    from mtr_kinematic.backbone.kernels.cpu.threads import single_intra_op_thread

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with single_intra_op_thread():
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        with pytest.raises(RuntimeError):
            with single_intra_op_thread():
                raise RuntimeError("inside")
        assert torch.get_num_threads() == 2
        with single_intra_op_thread(enabled=False):
            assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_expanded_waypoint_ranking_stays_within_its_error_bound():
    """The matrix-product ranking of nearest_to_waypoints: |approx - exact squared distance| <= bound, with
    map coordinates up to 200 m, near-zero distances and far-away (invalid) points at 1e7."""
    import mtr_kinematic.backbone.kernels.cpu.point_distance as pd

    g = torch.Generator().manual_seed(9)
    waypoints = torch.cumsum(torch.randn(3, 5, 40, 2, generator=g), dim=2) * 3 + 100
    points = torch.randn(3, 50, 2, generator=g) * 200
    points[:, :5] = waypoints[:, 0, ::8]  # points on the trajectory: distance 0
    points[:, -4:] = 1e7
    approx, bound = pd._min_squared_expanded(waypoints, points)
    exact = _broadcast_min_distance(waypoints.double(), points.double()).square()
    assert ((approx.double() - exact).abs() <= bound.double()).all()
    assert bound.max() < 1e-4 * exact.max()  # not vacuous


def test_nearest_to_waypoints_same_sets_with_reduced_precision_matmuls():
    """Where float32 matmuls may be reduced precision the ranking falls back to the elementwise path:
    same index sets as the default (full precision) path."""
    from mtr_kinematic.backbone.ops import nearest_to_waypoints

    g = torch.Generator().manual_seed(10)
    waypoints = torch.cumsum(torch.randn(4, 8, 30, 2, generator=g), dim=2) * 2
    points = torch.randn(4, 90, 2, generator=g) * 40
    vals, idx = nearest_to_waypoints(waypoints, points, 12)
    ref = _broadcast_min_distance(waypoints, points).topk(12, largest=False)
    assert torch.equal(idx.sort(-1).values, ref.indices.sort(-1).values)  # no ties in this draw
    previous = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("high")
    try:
        vals2, idx2 = nearest_to_waypoints(waypoints, points, 12)
    finally:
        torch.set_float32_matmul_precision(previous)
    assert torch.equal(idx2.sort(-1).values, idx.sort(-1).values)
    torch.testing.assert_close(vals2, vals, rtol=1e-6, atol=0)


def test_min_squared_blocked_with_per_query_points_equals_the_shared_points():
    import mtr_kinematic.backbone.kernels.cpu.point_distance as pd

    g = torch.Generator().manual_seed(11)
    waypoints = torch.randn(2, 3, 17, 2, generator=g) * 10
    points = torch.randn(2, 20, 2, generator=g) * 10
    shared = pd._min_squared_blocked(waypoints, points)
    per_query = pd._min_squared_blocked(waypoints, points[:, None].expand(-1, 3, -1, -1))
    assert torch.equal(per_query, shared)
    torch.testing.assert_close(shared.sqrt(), _broadcast_min_distance(waypoints, points), rtol=1e-6, atol=0)


# ----------------------------------------------------------------------------- masked dense attention
def _listed_softmax_reference(q, k, v, ip, qb, kc, blocked=None):
    """softmax over the (Q, L, H) logits with -inf at -1 / blocked entries (rows without a key: 0), then the
    value products: the two-product path that :func:`masked_dense_attention` replaces."""
    logits = ref_local_weights(q, k, ip, qb, kc)
    listed = ip >= 0 if blocked is None else (ip >= 0) & ~blocked
    probs = torch.softmax(logits.masked_fill(~listed[:, :, None], float("-inf")), dim=1)
    probs = torch.nan_to_num(probs, nan=0.0)  # a row with no listed key
    return ref_local_values(probs, v, ip, qb, kc)


@pytest.mark.parametrize("duplicates", [False, True])
def test_masked_dense_attention_matches_listed_softmax_and_its_gradients(duplicates):
    """Equal per-sample counts (the map decoder's layout): forward and the hand-written backward against
    softmax over the listed entries, with -1 entries, blocked entries, a query without any key and (with
    ``duplicates``) keys listed several times, which weigh as several entries; gradcheck in float64."""
    from mtr_kinematic.backbone.kernels.cpu.local_attention import masked_dense_attention

    q, k, v, ip, qb, kc = make_local_problem(
        [7, 7, 7], [4, 4, 4], list_len=5, duplicates=duplicates, shuffle_queries=False
    )
    ip[5] = -1  # no key at all
    blocked = torch.zeros(ip.shape, dtype=torch.bool)
    blocked[2, :2] = True
    want = _listed_softmax_reference(q, k, v, ip, qb, kc, blocked)
    got = masked_dense_attention(q, k, v, ip, qb, kc, blocked=blocked)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    assert (got[5] == 0).all()
    qg, kg, vg = (t.clone().requires_grad_() for t in (q, k, v))
    assert torch.autograd.gradcheck(
        lambda a, b, c: masked_dense_attention(a, b, c, ip, qb, kc, blocked=blocked), (qg, kg, vg)
    )
    g = torch.randn_like(want)
    grads = torch.autograd.grad(
        (masked_dense_attention(qg, kg, vg, ip, qb, kc, blocked=blocked) * g).sum(), (qg, kg, vg)
    )
    grads_ref = torch.autograd.grad(
        (_listed_softmax_reference(qg, kg, vg, ip, qb, kc, blocked) * g).sum(), (qg, kg, vg)
    )
    for a, b in zip(grads, grads_ref):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_masked_dense_attention_applies_the_drawn_mask_and_declines_what_it_cannot_do():
    """With dropout the drawn ``(H, B, Qm, Km)`` mask drops exactly those probabilities (the result equals the
    listed softmax with the same entries zeroed and the rest scaled); the path returns ``None`` for unequal
    per-sample counts, other dtypes, and keys listed twice under dropout."""
    from mtr_kinematic.backbone.kernels.cpu.local_attention import masked_dense_attention

    q, k, v, ip, qb, kc = make_local_problem([6, 6], [3, 3], list_len=4, shuffle_queries=False)
    p = 0.3
    masks = []

    def draw(shape):
        masks.append(torch.rand(shape, generator=torch.Generator().manual_seed(3)) < p)
        return masks[-1]

    qg, kg, vg = (t.clone().requires_grad_() for t in (q, k, v))
    got = masked_dense_attention(qg, kg, vg, ip, qb, kc, dropout_p=p, draw_mask=draw)
    drop = masks[0]
    assert drop.shape == (2, 2, 3, 6) and drop.any() and not drop.all()
    # the reference: every (query, key, head) weight of the listed softmax, dropped where the mask says
    logits = ref_local_weights(q, k, ip, qb, kc)
    listed = ip >= 0
    probs = torch.nan_to_num(torch.softmax(logits.masked_fill(~listed[:, :, None], float("-inf")), dim=1), nan=0.0)
    b_of = qb.long()
    rank = torch.arange(ip.shape[0]) - b_of * 3
    key = ip.long().clamp_min(0)
    dropped = drop.permute(1, 2, 3, 0)[b_of[:, None], rank[:, None], key]  # (Q, L, H)
    want = ref_local_values(torch.where(dropped, 0.0, probs / (1 - p)), v, ip, qb, kc)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    assert torch.autograd.gradcheck(
        lambda a, b, c: masked_dense_attention(a, b, c, ip, qb, kc, dropout_p=p, draw_mask=lambda s: drop), (qg, kg, vg)
    )

    uneven = make_local_problem([6, 5], [3, 3], list_len=4, shuffle_queries=False)
    assert masked_dense_attention(*uneven) is None
    assert masked_dense_attention(q.float(), k, v, ip, qb, kc) is None
    twice = ip.clone()
    twice[0, :2] = 1
    assert masked_dense_attention(q, k, v, twice, qb, kc, dropout_p=p, draw_mask=draw) is None
    assert masked_dense_attention(q, k, v, twice, qb, kc) is not None  # without dropout a count works


def test_local_attention_module_without_weights_takes_the_masked_dense_path():
    """``need_weights=False`` on the dense kernel's layout gives the two-product path's output and gradients
    (float64, eval and training with dropout 0), and no weights."""
    torch.manual_seed(4)
    _, _, _, ip, qb, kc = make_local_problem([9, 9], [4, 4], list_len=6, shuffle_queries=False)
    attn = MultiheadAttentionLocal(8, 2, dropout=0.0, without_weight=True, vdim=4, kernel="dense").double()
    query = torch.randn(ip.shape[0], 8, dtype=torch.float64, requires_grad=True)
    key = torch.randn(int(kc.sum()), 8, dtype=torch.float64, requires_grad=True)
    value = torch.randn(int(kc.sum()), 4, dtype=torch.float64, requires_grad=True)
    for training in (False, True):
        attn.train(training)
        outs = [attn(query, key, value, ip, None, kc, qb, vdim=4, need_weights=nw) for nw in (True, False)]
        assert outs[1][1] is None and outs[0][1] is not None
        torch.testing.assert_close(outs[1][0], outs[0][0], rtol=1e-12, atol=1e-12)
        g = torch.randn_like(outs[0][0])
        ga, gb = (torch.autograd.grad((o[0] * g).sum(), (query, key, value)) for o in outs)
        for a, b in zip(ga, gb):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
