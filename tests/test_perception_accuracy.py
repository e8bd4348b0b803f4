"""The perception accuracy goal (as in benchmarks/perception.py) on a CI-sized sample of
rendered frames with known truth.

`benchmarks/perception.py` runs the same evaluation on >= 200 states; here 40 frames (cameras
D435 / D405 straight down and D435 tilted 20 degrees, four rope/table colour pairs, forced loops
and lifted stretches among them) must meet the same thresholds: median per-point error <= 2 mm,
95th percentile <= 5 mm (order-invariant), and traversal on >= 97 % of frames (40 frames: at
most one may fail).
"""

from __future__ import annotations

import pytest

pytest.importorskip("cv2")
pytest.importorskip("skimage")


@pytest.fixture(scope="module")
def report():
    from dlo_data.perception.evaluation import evaluate

    return evaluate(40, seed=11)


def test_sample_covers_crossings_and_lifts(report):
    assert (report.crossings > 0).sum() >= 8
    assert report.lifted.sum() >= 6


def test_median_and_p95_error(report):
    assert report.median_mm() <= 2.0, report.summary()
    assert report.p95_mm() <= 5.0, report.summary()


def test_traversal_rate(report):
    assert report.traversal_rate() >= 0.97, report.summary()


def test_frames_with_crossings_are_as_accurate(report):
    import numpy as np

    e = report.errors_m[report.crossings > 0] * 1000
    assert np.median(e) <= 2.0 and np.percentile(e, 95) <= 5.0, report.summary()


def test_quality_report_agrees_with_truth(report):
    """Frames the report calls ok are the accurate ones: no silent bad state."""
    import numpy as np

    ok = np.array([s == "ok" for s in report.status])
    assert ok.mean() >= 0.9
    assert np.percentile(report.errors_m[ok], 95) * 1000 <= 5.0
