"""`opformer_mf.cuda_graphs`: what a failed capture is reported by (CPU); the generator reset is checked on CUDA by
tests/nerf/test_step_graph.py's forced failure."""

from __future__ import annotations

from opformer_mf.cuda_graphs import first_capture_error, one_line


def test_the_first_error_of_a_failed_capture_is_the_one_reported():
    try:
        try:
            raise RuntimeError("operation not permitted when stream is capturing\nCUDA kernel errors might be ...")
        except RuntimeError:
            raise RuntimeError("CUDA error: operation failed due to a previous error during capture")
    except RuntimeError as e:
        assert one_line(first_capture_error(e)) == "RuntimeError: operation not permitted when stream is capturing"
    alone = ValueError("no graph")
    assert first_capture_error(alone) is alone and one_line(alone) == "ValueError: no graph"
    assert one_line(KeyError()) == "KeyError: "
