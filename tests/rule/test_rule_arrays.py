"""The core's small array helpers."""

from __future__ import annotations

import numpy as np
import pytest

from services.rule_aeb.arrays import as_complex, windows


@pytest.mark.parametrize("shape", [(7,), (7, 3), (6, 2, 2)])
def test_windows_index_k_j_is_the_element_k_plus_j(shape: tuple[int, ...]) -> None:
    a = np.arange(np.prod(shape), dtype=float).reshape(shape) + 0.5j
    view = windows(a, 3)
    assert view.shape == (shape[0] - 2, 3, *shape[1:])
    for k in range(shape[0] - 2):
        for j in range(3):
            assert np.array_equal(view[k, j], a[k + j])
    with pytest.raises(ValueError):
        view[0, 0] = 0  # a view on the rollout: read-only


def test_windows_of_a_strided_array_copy_it_first() -> None:
    a = np.arange(20.0).reshape(10, 2)[:, 0]  # every other element
    assert np.array_equal(windows(a, 4)[2], a[2:6])


def test_complex_views_share_the_rows_and_copy_otherwise() -> None:
    rows = np.arange(12.0).reshape(3, 4)
    z = as_complex(rows[:, :2])
    assert np.shares_memory(z, rows) and np.array_equal(z, rows[:, 0] + 1j * rows[:, 1])
    apart = as_complex(rows[:, ::2])  # x and y not side by side: a copy
    assert not np.shares_memory(apart, rows)
    assert np.array_equal(apart, rows[:, 0] + 1j * rows[:, 2])
