"""masked_rows / take_rows / put_rows against boolean-mask indexing: values and gradients, exactly."""

from __future__ import annotations

import pytest
import torch

from mtr_kinematic.backbone.layers.masked_rows import masked_rows, put_rows, take_rows
from mtr_kinematic.backbone.layers.mlp import apply_to_valid


@pytest.mark.parametrize("trailing", [(5,), (3, 4)])
@pytest.mark.parametrize("density", [0.0, 0.4, 1.0])
def test_take_and_put_rows_equal_mask_indexing_with_gradients(trailing, density):
    g = torch.Generator().manual_seed(0)
    mask = torch.rand(3, 7, generator=g) < density
    x = torch.randn(3, 7, *trailing, generator=g, dtype=torch.float64)
    rows = masked_rows(mask)
    assert rows.dtype == torch.long and rows.tolist() == [i for i, m in enumerate(mask.reshape(-1).tolist()) if m]

    xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
    taken_ref, taken = xa[mask], take_rows(xb, rows, 2)
    assert torch.equal(taken, taken_ref)
    weight = torch.randn(taken.shape, generator=g, dtype=torch.float64)
    (taken_ref * weight).sum().backward()
    (taken * weight).sum().backward()
    assert torch.equal(xb.grad, xa.grad)  # the gradient lands on the same rows, zeros elsewhere

    values = torch.randn(int(mask.sum()), *trailing, generator=g, dtype=torch.float64)
    va, vb = values.clone().requires_grad_(), values.clone().requires_grad_()
    ref = va.new_zeros(3, 7, *trailing)
    ref[mask] = va
    put = put_rows(vb, rows, mask.shape)
    assert put.shape == (3, 7, *trailing) and torch.equal(put, ref)
    upstream = torch.randn(put.shape, generator=g, dtype=torch.float64)
    (ref * upstream).sum().backward()
    (put * upstream).sum().backward()
    assert torch.equal(vb.grad, va.grad)


def test_take_rows_of_a_non_contiguous_tensor_and_put_rows_dtype():
    x = torch.arange(2 * 4 * 3, dtype=torch.float32).view(2, 3, 4).transpose(1, 2)  # (2, 4, 3), not contiguous
    mask = torch.tensor([[True, False, True, True], [False, True, False, False]])
    assert torch.equal(take_rows(x, masked_rows(mask), 2), x[mask])
    out = put_rows(torch.ones(4, 3, dtype=torch.bfloat16), masked_rows(mask), mask.shape)
    assert out.dtype == torch.bfloat16 and out.sum().item() == 12.0 and (out[~mask] == 0).all()


def test_masked_rows_wants_a_bool_mask():
    with pytest.raises(TypeError, match="mask must be bool"):
        masked_rows(torch.ones(2, 3))


def test_apply_to_valid_equals_the_module_on_the_masked_rows():
    g = torch.Generator().manual_seed(1)
    torch.manual_seed(0)
    module = torch.nn.Sequential(torch.nn.Linear(6, 4, bias=False), torch.nn.BatchNorm1d(4), torch.nn.ReLU()).double()
    x = torch.randn(4, 9, 6, generator=g, dtype=torch.float64, requires_grad=True)
    mask = torch.rand(4, 9, generator=g) < 0.6
    out = apply_to_valid(module, x, mask)
    ref = module(x[mask])  # BatchNorm statistics over the valid rows only
    assert torch.equal(out[mask], ref) and (out[~mask] == 0).all()
    (grad_x,) = torch.autograd.grad(out.square().sum(), x)
    (grad_ref,) = torch.autograd.grad(ref.square().sum(), x)
    torch.testing.assert_close(grad_x, grad_ref, rtol=1e-12, atol=1e-12)


def test_put_rows_keeps_only_the_rows_for_backward():
    # out-of-place index_copy would keep the values as well (its gradient formula reads their shape)
    mask = torch.tensor([[True, False, True], [True, True, False]])
    rows = masked_rows(mask)
    values = torch.randn(4, 8, requires_grad=True)
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t) or t, lambda t: t):
        out = put_rows(values, rows, mask.shape)
    assert len(saved) == 1 and saved[0].dtype == torch.long and torch.equal(saved[0], rows)
    (grad,) = torch.autograd.grad(out.sum(), values)
    assert torch.equal(grad, torch.ones(4, 8))
