"""The numpy adapters of torch_rlmpc/qp/xp.py: the plain spellings the host path calls (fancy indexing,
the ufunc reductions, the argsort method) give numpy's library functions' results bit for bit, and the
torch adapters' (the batched path's) exactly."""
import numpy as np
import torch

from torch_rlmpc.qp.xp import NP, TORCH


def _data(seed=0):
    rng = np.random.default_rng(seed)
    E = rng.integers(0, 3, size=(5, 7)).astype(np.float64)        # many ties
    E[1, 2] = np.nan
    return rng, E


def test_amax_is_the_max_method_and_nan_propagates_as_there():
    rng, E = _data()
    for v in (E, rng.standard_normal((2, 3, 4)), np.full((3, 2), -np.inf)):
        assert np.array_equal(NP.amax(v), v.max(-1), equal_nan=True)
    assert np.array_equal(NP.amax(np.zeros((3, 0))), np.zeros(3))
    assert np.array_equal(NP.amax(E), TORCH.amax(torch.from_numpy(E)).numpy(), equal_nan=True)


def test_stable_desc_order_is_argsort_and_keeps_ties_in_order_as_torch_does():
    _, E = _data()
    assert np.array_equal(NP.stable_desc_order(E), np.argsort(-E, axis=-1, kind="stable"))
    F = E[[0, 2, 3, 4]]                                              # torch sorts NaN elsewhere: compare without
    assert np.array_equal(NP.stable_desc_order(F), TORCH.stable_desc_order(torch.from_numpy(F)).numpy())


def test_take_cols_is_take_along_axis():
    rng, E = _data()
    idx = rng.integers(0, 7, size=(5, 4))
    assert np.array_equal(NP.take_cols(E, idx), np.take_along_axis(E, idx, axis=1), equal_nan=True)
    C = rng.standard_normal((5, 7, 3))
    assert np.array_equal(NP.take_cols(C, idx), np.take_along_axis(C, idx[..., None], axis=1))
    assert np.array_equal(NP.take_cols(C, idx), TORCH.take_cols(torch.from_numpy(C), torch.from_numpy(idx)).numpy())
    assert np.array_equal(NP.take_cols(E[:1], idx), np.take_along_axis(E[:1], idx, axis=1))   # one shared row


def test_eye_is_a_cached_read_only_identity_and_namespace_of_takes_subclasses():
    import pytest
    from torch_rlmpc.qp.xp import namespace_of
    like = np.zeros(1)
    e = NP.eye(4, like)
    assert np.array_equal(e, np.eye(4)) and e.dtype == np.float64 and NP.eye(4, like) is e
    assert NP.eye(3, like.astype(np.float32)).dtype == np.float32
    with pytest.raises(ValueError):
        e[0, 0] = 2.0
    assert namespace_of(np.zeros(2)) is NP and namespace_of(np.ma.zeros(2)) is NP
    assert namespace_of(torch.zeros(2)) is TORCH and namespace_of(torch.nn.Parameter(torch.zeros(2))) is TORCH


def test_sum_last_is_the_sum_method():
    rng = np.random.default_rng(5)
    for v in (rng.standard_normal((3, 37)), rng.standard_normal((2, 4, 129)) * 1e8, np.zeros((2, 0))):
        assert np.array_equal(NP.sum_last(v), v.sum(-1))
        t = torch.from_numpy(v).requires_grad_()
        assert torch.equal(TORCH.sum_last(t), t.sum(-1))
        assert TORCH.sum_last(t).requires_grad


def test_cat_joins_along_the_axis_given():
    a, b = np.arange(6.0).reshape(2, 3), np.ones((2, 1))
    assert np.array_equal(NP.cat([a, b], -1), np.concatenate([a, b], axis=-1))
    assert np.array_equal(NP.cat([a, a], 0), TORCH.cat([torch.from_numpy(a)] * 2, 0).numpy())
