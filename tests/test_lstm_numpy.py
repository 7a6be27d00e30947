"""The numpy forward pass of the slice classifier against torch: same probabilities for every
architecture the model card allows, the shipped model's companion mirrors its .pt, a stale or
foreign companion is never used, and a detect process never imports torch."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from damage_inspection.detect import classifier, lstm_numpy
from damage_inspection.detect.classifier import (
    DEFAULT_MODEL,
    ModelConfig,
    SliceEnsemble,
    SliceLSTM,
    save_model,
)
from damage_inspection.detect.slice_inputs import N_SCALARS, ModelError
from damage_inspection.detect.wavelets import slice_features
from tests.synthetic_maps import map_from_residual

torch.set_num_threads(2)


def _random_model(seed: int, **config) -> SliceLSTM:
    torch.manual_seed(seed)
    model = SliceLSTM(ModelConfig(**config))
    with torch.no_grad():  # weights well away from zero, so that a wrong gate order shows
        for p in model.parameters():
            p.mul_(3.0)
    return model.eval()


def _inputs(t: int, channels: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(t, channels, 64)).astype(np.float32) * 2,
            rng.normal(size=(t, N_SCALARS)).astype(np.float32))


def _numpy_of(model: SliceLSTM | SliceEnsemble, tmp_path) -> lstm_numpy.NumpySliceModel:
    path = save_model(model, tmp_path / "m.pt")
    return lstm_numpy.load_numpy_model(lstm_numpy.companion_path(path),
                                       lstm_numpy.file_sha256(path))


@pytest.mark.parametrize("config", [
    {"z_kernel": 9, "profile_channels": 3},               # the shipped members' encoder
    {"z_kernel": 3, "profile_channels": 2, "conv_channels": 5, "hidden": 7},
    {"z_kernel": 1},                                      # per-slice circular 1-D encoder
    {"encoder": False, "bidirectional": False, "hidden": 9},
])  # fmt: skip
def test_numpy_gives_torchs_probabilities(tmp_path, config) -> None:
    model = _random_model(3, **config)
    profile, scalars = _inputs(57, model.config.profile_channels, 4)
    expected = classifier.predict(model, profile, scalars)
    got = _numpy_of(model, tmp_path).predict(profile, scalars)
    assert got.dtype == np.float32 and got.shape == expected.shape
    np.testing.assert_allclose(got, expected, atol=2e-5)
    assert 0.05 < expected.mean() < 0.95  # the inputs exercise both classes


def test_an_ensemble_of_unlike_members_matches(tmp_path) -> None:
    ensemble = SliceEnsemble([_random_model(5, z_kernel=9, profile_channels=2),
                              _random_model(6, z_kernel=9, profile_channels=3, hidden=12)])
    profile, scalars = _inputs(40, 3, 7)
    np.testing.assert_allclose(_numpy_of(ensemble, tmp_path).predict(profile, scalars),
                               classifier.predict(ensemble.eval(), profile, scalars), atol=2e-5)
    assert _numpy_of(ensemble, tmp_path).predict(profile[:0], scalars[:0]).shape == (0,)


def test_the_shipped_model_has_a_companion_that_mirrors_it() -> None:
    model = lstm_numpy.numpy_model_for("")
    assert model is not None, ("models/slice_lstm.npz is missing or stale: write it with "
                               "classifier.write_numpy_companion")
    sigma = 1e-5
    rng = np.random.default_rng(0)
    residual = rng.normal(0, sigma, (300, 720))
    residual[120:160, 300:340] -= 12 * sigma  # a dent
    dmap = map_from_residual(residual, sigma)
    features = slice_features(dmap)
    got = lstm_numpy.classify_slices(dmap, features)
    expected = classifier.predict(classifier.cached_model(""), *(
        classifier.slice_profiles(dmap, 64, model.config.profile_channels),
        classifier.slice_scalars(dmap, features)))
    np.testing.assert_allclose(got, expected, atol=2e-5)
    assert got[130:150].min() > 0.5 and got[:80].max() < 0.5


def test_a_stale_or_damaged_companion_is_not_used(tmp_path) -> None:
    pt = tmp_path / "m.pt"
    shutil.copy(DEFAULT_MODEL, pt)
    shutil.copy(lstm_numpy.companion_path(DEFAULT_MODEL), lstm_numpy.companion_path(pt))
    assert lstm_numpy.numpy_model_for(pt) is not None
    other = tmp_path / "other.pt"
    save_model(_random_model(1, z_kernel=3), other)  # writes its own companion
    shutil.copy(lstm_numpy.companion_path(DEFAULT_MODEL), lstm_numpy.companion_path(other))
    assert lstm_numpy.numpy_model_for(other) is None  # mirrors another .pt: torch runs
    with pytest.raises(ModelError, match="mirrors another"):
        lstm_numpy.load_numpy_model(lstm_numpy.companion_path(other),
                                    lstm_numpy.file_sha256(other))
    bad = tmp_path / "bad.pt"
    shutil.copy(DEFAULT_MODEL, bad)
    lstm_numpy.companion_path(bad).write_bytes(b"not an npz")
    assert lstm_numpy.numpy_model_for(bad) is None
    with pytest.raises(ModelError, match="not a numpy slice-LSTM"):
        lstm_numpy.load_numpy_model(lstm_numpy.companion_path(bad))
    with pytest.raises(ModelError, match="no such model file"):
        lstm_numpy.numpy_model_for(tmp_path / "none.pt")


def test_a_detect_process_never_imports_torch() -> None:
    code = ("import sys; from pathlib import Path; "
            "from damage_inspection.cli.detect_file import detect_input; "
            "from damage_inspection.pipeline import DetectParams; "
            "r = detect_input(Path(sys.argv[1]), DetectParams(detector='lstm')); "
            "print(r.report.detector, len(r.report.ranges), 'torch' in sys.modules)")
    bag = Path(__file__).resolve().parents[1] / "bags" / "validation_part.mcap"
    res = subprocess.run([sys.executable, "-c", code, str(bag)], capture_output=True,
                         text=True, timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.split() == ["lstm", "2", "False"]
