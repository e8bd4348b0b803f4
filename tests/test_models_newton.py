"""On Newton data (`dlo-data generate`), a few hundred training steps beat the zero-order hold.

Newton costs seconds per transition on a CPU, so this test reads a dataset made beforehand:
set DLO_DATA_NEWTON_DATASET to a folder written by `dlo-data generate --recipe forwarddlo`
(20 episodes or more; scripts/gpu_train_eval.sh runs it on the GPU-made set). Without it, skipped.
DLO_DATA_NEWTON_DEVICE picks the device (default cpu).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from dlo_data import open_dataset  # noqa: E402
from dlo_data.models.train import TrainConfig, train  # noqa: E402

DATASET = os.environ.get("DLO_DATA_NEWTON_DATASET")


@pytest.mark.slow
@pytest.mark.skipif(not DATASET, reason="set DLO_DATA_NEWTON_DATASET to a generated dataset")
def test_short_training_on_newton_data_beats_the_hold(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    data = Path(str(DATASET))
    ds = open_dataset(data)
    assert ds.manifest.source.get("kind") == "sim", "expects `dlo-data generate` output"
    assert ds.n_episodes >= 20
    monkeypatch.setenv("DLO_DATA_CACHE", str(tmp_path / "cache"))
    device = os.environ.get("DLO_DATA_NEWTON_DEVICE", "cpu")
    threads = torch.get_num_threads()
    if device == "cpu":
        torch.set_num_threads(1)  # small batches: more threads only thrash a shared CPU
    cfg = TrainConfig(epochs=10_000, batch_size=32, window=4, max_steps=400, beta_epochs=1.0,
                      val_fraction=0.2, device=device)
    try:
        r = train(data, tmp_path / "run", cfg, progress=False)
    finally:
        torch.set_num_threads(threads)
    assert r["val_transitions"] >= 20
    print(f"\nNewton one-step val RMSE {r['val_rmse_mm']:.3f} mm vs hold {r['val_zoh_mm']:.3f} mm")
    assert r["val_rmse_mm"] < r["val_zoh_mm"], r
