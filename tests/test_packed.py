"""PackedLayout: offsets, views and packing of flat kernel vectors."""

import numpy as np
import pytest

from mfi_drake._packed import PackedLayout


def test_offsets_follow_declaration_order():
    layout = PackedLayout("demo", [("theta", 3), ("Gamma", (2, 3)), ("x_latch", 1)])
    assert layout.size == 10
    assert [layout.offset(n) for n in layout.names] == [0, 3, 9]
    assert layout.slice("Gamma") == slice(3, 9)


def test_view_reads_and_writes_through():
    layout = PackedLayout("demo", [("theta", 3), ("Gamma", (2, 3)), ("x_latch", 1)])
    v = layout.pack(theta=[1.0, 2.0, 3.0], x_latch=0.5)
    view = layout.view(v)
    assert view.x_latch == 0.5
    np.testing.assert_array_equal(view.theta, [1.0, 2.0, 3.0])
    view.Gamma = np.arange(6.0).reshape(2, 3)
    np.testing.assert_array_equal(v[3:9], np.arange(6.0))
    assert view.Gamma.shape == (2, 3)


def test_errors_name_the_field():
    with pytest.raises(ValueError, match="twice"):
        PackedLayout("demo", [("a", 1), ("a", 2)])
    layout = PackedLayout("demo", [("a", 2)])
    with pytest.raises(KeyError, match="unknown"):
        layout.pack(b=1.0)
    with pytest.raises(ValueError, match="expected 2"):
        layout.view(np.zeros(3))


def test_get_reads_a_field_of_every_row_of_a_stack():
    layout = PackedLayout("demo", [("theta", 3), ("Gamma", (2, 2)), ("x_latch", 1)])
    stack = np.arange(16.0).reshape(2, 8)
    np.testing.assert_array_equal(layout.get(stack, "x_latch"), [7.0, 15.0])
    assert layout.get(stack, "Gamma").shape == (2, 2, 2)
    np.testing.assert_array_equal(layout.get(stack, "Gamma")[1], [[11.0, 12.0], [13.0, 14.0]])
