"""Assertions shared by the tests that compare a distributed run with the in-process loop."""

from __future__ import annotations

import numpy as np


def assert_same_search(result, ref, tol: float = 1e-12) -> None:
    """Same views (ids, verdicts, rules, reasons, patch counts), same grasp and qualities.

    Floats are compared to ``tol``, not bit for bit: the cores themselves are not
    bit-reproducible (two in-process runs of the stone search in one process differ by up to
    1.3e-15 in Q, from floating-point summation order in numpy and open3d).
    """
    assert [{k: v for k, v in d.items() if not isinstance(v, float)} for d in result.views] == \
        [{k: v for k, v in d.items() if not isinstance(v, float)} for d in ref.views]
    for got, want in zip(result.views, ref.views, strict=True):
        for k, v in want.items():
            if isinstance(v, float):
                assert abs(got[k] - v) <= tol, (k, got[k], v)
    np.testing.assert_allclose(result.quality_after, ref.quality_after, rtol=0, atol=tol)
    assert (result.success, result.reason) == (ref.success, ref.reason)
    np.testing.assert_allclose(result.grasp.p1, ref.grasp.p1, rtol=0, atol=tol)
    np.testing.assert_allclose(result.grasp.p2, ref.grasp.p2, rtol=0, atol=tol)
    assert abs(result.grasp.quality - ref.grasp.quality) <= tol
