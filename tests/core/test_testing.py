"""pow3rmap.testing.count_host_reads: what it counts, and that torch is itself again afterwards."""

import numpy as np
import pytest
import torch

from pow3rmap.testing import HOST_READ_METHODS, count_host_reads


def test_every_kind_of_host_read_is_counted_by_name():
    t = torch.arange(4.0)
    A = torch.eye(2, dtype=torch.float64) * 2.0
    with count_host_reads() as reads:
        t[0].item()
        f"{t[1]:.2f}"  # Tensor.__format__ calls item
        if t[1] > 0:  # __bool__
            pass
        float(t[2]), int(t[3]), range(5)[t[3].long()]  # __float__, __int__, __index__
        t.tolist(), t.cpu(), np.asarray(t)  # np.asarray calls Tensor.numpy
        t.nonzero(), torch.nonzero(t)
        torch.linalg.solve(A, torch.ones(2, dtype=torch.float64)), torch.linalg.inv(A), torch.linalg.cholesky(A)
    assert dict(reads) == {"item": 2, "__bool__": 1, "__float__": 1, "__int__": 1, "__index__": 1, "tolist": 1,
                           "cpu": 1, "numpy": 1, "nonzero": 1, "torch.nonzero": 1, "torch.linalg.solve": 1,
                           "torch.linalg.inv": 1, "torch.linalg.cholesky": 1}
    assert reads.total() == 14


def test_device_side_work_is_not_counted():
    # The non-raising variants and arithmetic stay on the device: nothing to count.
    A = torch.eye(6, dtype=torch.float64) * 3.0
    with count_host_reads() as reads:
        x, info = torch.linalg.solve_ex(A, torch.ones(6, dtype=torch.float64))
        L, info2 = torch.linalg.cholesky_ex(A)
        torch.nonzero_static(x, size=6)
        torch.where(info == 0, x, torch.zeros_like(x)).sum() * 2
    assert reads.total() == 0, dict(reads)


def test_torch_is_restored_even_when_the_block_raises():
    before = {name: getattr(torch.Tensor, name) for name in HOST_READ_METHODS}
    functions = (torch.nonzero, torch.linalg.solve, torch.linalg.svd)
    with pytest.raises(ZeroDivisionError), count_host_reads():
        assert torch.Tensor.item is not before["item"]  # patched inside
        raise ZeroDivisionError
    assert all(getattr(torch.Tensor, name) is before[name] for name in HOST_READ_METHODS)
    assert all(a is b for a, b in zip((torch.nonzero, torch.linalg.solve, torch.linalg.svd), functions))
    assert "item" not in vars(torch.Tensor)  # the wrapper is gone, torch._C.TensorBase's method shows again
    with count_host_reads() as reads:
        pass
    torch.arange(3.0)[0].item()  # after the block: not counted
    assert reads.total() == 0
