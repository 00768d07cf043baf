"""The shared argument checks: each class of bad value gets the named error, good values pass."""
import math

import numpy as np
import pytest
import torch

from torchmimesis.checks import (check_bool_tensor, check_choice, check_device, check_finite, check_float_dtype,
                                 check_float_tensor, check_int, check_lengths, check_number, check_path,
                                 check_tensor)


def test_check_tensor_rejects_non_tensors_complex_and_wrong_rank():
    with pytest.raises(TypeError, match="x must be a torch.Tensor"):
        check_tensor(np.zeros(3), "x")
    with pytest.raises(TypeError, match="x must be real"):
        check_tensor(torch.zeros(3, dtype=torch.complex64), "x")
    with pytest.raises(ValueError, match=r"x must have shape \[B, T, D\]"):
        check_tensor(torch.zeros(2, 3), "x", ndim=3, shape="[B, T, D]")
    t = torch.zeros(2, 3, 4, dtype=torch.int64)
    assert check_tensor(t, "x", ndim=3) is t


@pytest.mark.parametrize("dtype", [torch.int64, torch.bool, torch.float16, torch.bfloat16, torch.complex128])
def test_check_float_tensor_rejects_other_dtypes(dtype):
    with pytest.raises(TypeError, match="x must be"):
        check_float_tensor(torch.zeros(2, dtype=dtype), "x")


def test_check_float_tensor_finite():
    x = torch.tensor([1.0, float("nan"), float("inf")], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"x must be finite, got 2 non-finite value\(s\) \(1 NaN\) first at index \[1\]"):
        check_float_tensor(x, "x", finite=True)
    assert check_float_tensor(x, "x") is x
    # only where the mask says so
    check_finite(x, "x", where=torch.tensor([True, False, False]))


def test_check_bool_tensor():
    with pytest.raises(TypeError, match="mask must be a bool tensor"):
        check_bool_tensor(torch.zeros(2), "mask")
    with pytest.raises(ValueError, match=r"mask must have shape \[2, 3\] \(the shape of x\)"):
        check_bool_tensor(torch.zeros(3, 2, dtype=torch.bool), "mask", shape=(2, 3), like="x")


@pytest.mark.parametrize("bad, err", [
    (torch.tensor([3.0, 2.0]), TypeError),          # floats would be truncated
    ([3.0, 2.0], TypeError),
    ([3, True], TypeError),
    (torch.tensor([True, True]), TypeError),
    ("32", TypeError),
    (5, TypeError),
    (torch.tensor([3, 2, 1]), ValueError),          # not one per sequence
    (torch.tensor([[3, 2]]), ValueError),
    (torch.tensor([0, 2]), ValueError),
    (torch.tensor([3, 6]), ValueError),             # above T
])
def test_check_lengths_rejects(bad, err):
    with pytest.raises(err, match="lengths"):
        check_lengths(bad, 2, 5)


def test_check_lengths_accepts_lists_tuples_numpy_ints_and_none():
    assert check_lengths([3, 5], 2, 5).tolist() == [3, 5]
    assert check_lengths((np.int64(3), 5), 2, 5).dtype == torch.long
    assert check_lengths(torch.tensor([1, 5], dtype=torch.int32), 2, 5).dtype == torch.long
    assert check_lengths(None, 3, 4).tolist() == [4, 4, 4]
    assert check_lengths([], 0, 4).shape == (0,)


@pytest.mark.parametrize("bad, err", [
    (True, TypeError), ("1", TypeError), (1j, TypeError), (None, TypeError),
    (torch.ones(2), TypeError), (float("nan"), ValueError), (math.inf, ValueError),
    (-1.0, ValueError), (0.0, ValueError),
])
def test_check_number_rejects(bad, err):
    with pytest.raises(err, match="noise_px"):
        check_number(bad, "noise_px", low=0.0, low_open=True)


def test_check_number_accepts_numbers_of_every_kind():
    assert check_number(np.float32(0.5), "a", low=0, high=1) == 0.5
    assert check_number(torch.tensor(2.0), "a") == 2.0
    assert check_number(3, "a", low=3) == 3.0
    assert check_number(math.inf, "a", finite=False) == math.inf
    with pytest.raises(ValueError, match="a must be < 1"):
        check_number(1, "a", high=1, high_open=True)


@pytest.mark.parametrize("bad, err", [(3.0, TypeError), (True, TypeError), ("3", TypeError), (-1, ValueError)])
def test_check_int_rejects(bad, err):
    with pytest.raises(err, match="n_iter"):
        check_int(bad, "n_iter", low=0)


def test_check_int_and_choice_accept():
    assert check_int(np.int32(4), "n", low=0, high=4) == 4
    assert check_choice("II", "strategy", ("I", "ray", "II")) == "II"
    with pytest.raises(ValueError, match="strategy must be one of 'I', 'ray', 'II', got 'bogus'"):
        check_choice("bogus", "strategy", ("I", "ray", "II"))
    with pytest.raises(ValueError, match="strategy"):
        check_choice(["I"], "strategy", ("I",))  # unhashable


@pytest.mark.parametrize("bad", [torch.int64, torch.float16, torch.complex64, "float32", None])
def test_check_float_dtype_rejects(bad):
    with pytest.raises(TypeError, match="dtype must be torch.float32 or torch.float64"):
        check_float_dtype(bad)


@pytest.mark.parametrize("bad", [3, b"file.beh", None, ["a"]])
def test_check_path_rejects_what_is_not_a_path(bad):
    with pytest.raises(TypeError, match="directory must be a file path"):
        check_path(bad, "directory")


def test_check_path_and_device_accept():
    from pathlib import Path
    assert check_path("a.beh") == "a.beh" and check_path(Path("a")) == Path("a")
    assert check_device("cpu") == torch.device("cpu") and check_device(torch.device("meta")).type == "meta"


@pytest.mark.parametrize("bad, err", [("bogus", ValueError), ("cuda:x", ValueError), (True, TypeError),
                                      (None, TypeError), (1.5, TypeError)])
def test_check_device_rejects(bad, err):
    with pytest.raises(err, match="device must"):
        check_device(bad)
