"""The fast CSV number formatter writes exactly what ``repr`` writes (shortest round-trip, no -0)."""
import numpy as np
import pytest

from orchestrator.store import csv as csv_store
from orchestrator.store.csv import _format_rows, _format_rows_repr

pytestmark = pytest.mark.skipif(csv_store._orjson is None, reason="orjson not installed (repr is used)")


def _reference(a):
    return _format_rows_repr(np.asarray(a, dtype=float) + 0.0)


def test_random_bit_patterns_format_as_repr():
    rng = np.random.default_rng(12)
    x = rng.integers(0, 2 ** 63, size=(20000, 9), dtype=np.int64).view(np.float64)
    x = x[np.isfinite(x).all(axis=1)] * rng.choice([-1.0, 1.0], size=(1, 9))
    assert _format_rows(x) == _reference(x)


@pytest.mark.parametrize("decimals", [None, 3, 9])
def test_every_decade_formats_as_repr(decimals):
    rng = np.random.default_rng(7)
    x = rng.standard_normal((5000, 8)) * 10.0 ** rng.integers(-22, 24, size=(5000, 8))
    if decimals is not None:
        x = np.round(x, decimals)
    assert _format_rows(x) == _reference(x)


def test_layout_boundaries_format_as_repr():
    x = np.array([[1e-5, -1e-5, 1.5e-5, 9.999999999999999e-05, 1e-4, 10.00001, 20.00001e-3, 0.0],
                  [-0.0, 1e16, 9999999999999998.0, 1e15, 1e-7, 1.2e-9, 5e-324, 1.7976931348623157e308],
                  [0.03, 0.1 + 0.2, -1e-300, 1.0, 2.0 ** 60, 1e22, 1e-10, 100.0]])
    text = _format_rows(x)
    assert text == _reference(x)
    assert text.split(b"\n")[1].startswith(b"0.0,1e+16,")   # -0 written as 0


def test_non_finite_blocks_use_repr():
    x = np.array([[0.0, np.nan, np.inf, -np.inf, -0.0]])
    assert _format_rows(x) == b"0.0,nan,inf,-inf,0.0\n"


def test_compiled_and_python_layout_fixups_agree(monkeypatch):
    """The kernel's one-pass layout (fmus/native/kernel.c) and the Python fix-ups: the same bytes."""
    from fmus.native.kernel import load_kernel

    if load_kernel() is None:
        pytest.skip("no compiled kernel: the Python fix-ups are the only path")
    rng = np.random.default_rng(3)
    x = rng.standard_normal((3000, 7)) * 10.0 ** rng.integers(-9, 20, size=(3000, 7))
    x[::7, 0] = rng.uniform(1e-5, 1e-4, size=len(x[::7]))
    compiled = _format_rows(x)
    monkeypatch.setattr(csv_store, "_compiled_layout", lambda s: None)
    assert compiled == _format_rows(x) == _reference(x)
    assert _format_rows(x[:1, :1]) == _reference(x[:1, :1])
