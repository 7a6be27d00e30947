"""Tests for training: labels, the random scan cases, generation and the training loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from damage_inspection import classifier, training
from damage_inspection.report import DamageRange


def test_slice_labels_overlap_rule():
    edges = np.arange(11) * 5e-5  # 10 slices of 0.05 mm
    truth = [DamageRange(z_start=1.2e-4, z_end=2.0e-4), DamageRange(z_start=4.6e-4,
                                                                     z_end=4.7e-4)]
    lab = training.slice_labels(edges, truth)
    # [0.10, 0.15) .. [0.15, 0.20) overlap the first (the slice starting at 0.20 only touches).
    assert lab.tolist() == [0, 0, 1, 1, 0, 0, 0, 0, 0, 1]
    assert training.slice_labels(edges, []).sum() == 0
    assert training.slice_labels(np.zeros(1), truth).size == 0


@pytest.mark.parametrize("seed", range(12))
def test_random_cases_stay_inside_the_spec(seed):
    spec = training.DataSpec()
    case = training.random_scan_case(seed, spec)
    part, info = case["part"], case["info"]
    assert spec.radius[0] <= part.radius <= spec.radius[1]
    assert spec.length[0] <= part.length <= spec.length[1]
    assert spec.noise_sigma[0] <= info["noise_sigma"] <= spec.noise_sigma[1]
    assert 0 <= len(part.damages) <= spec.max_damages
    for d in part.damages:
        d.validate(part.radius, part.length)
        assert d.max_depth(part.radius) <= spec.depth[1] + 1e-12
    assert training.random_scan_case(seed, spec)["info"] == info  # same seed, same case


def test_data_spec_validation():
    with pytest.raises(ValueError, match="radius"):
        training.DataSpec(radius=(2e-3, 1e-3)).validate()
    with pytest.raises(ValueError, match="epochs"):
        training.TrainParams(epochs=0).validate()


def test_generate_scan_through_the_pipeline(tmp_path):
    spec = training.DataSpec(radius=(6e-3, 6e-3), length=(12e-3, 12e-3), p_undamaged=0.0,
                             max_damages=1, depth=(3e-4, 3e-4), target_points=(80_000, 80_000))
    files = training.generate_dataset([12], tmp_path, spec)
    assert len(files) == 1 and files[0].is_file()
    again = training.generate_dataset([12], tmp_path, spec)  # cached: not regenerated
    assert again == files and again[0].stat().st_mtime_ns == files[0].stat().st_mtime_ns
    (scan,) = training.load_dataset(files)
    n = scan["labels"].shape[0]
    assert 200 <= n <= 241
    assert scan["profiles"].shape == (n, 2, classifier.PROFILE_LEN)
    assert scan["scalars"].shape == (n, classifier.N_SCALARS)
    assert 0 < scan["labels"].sum() < n
    assert abs(float(scan["frame_dz"])) < 1e-4  # fitted vs true frame along the axis


def _toy_scans(n_scans, rng):
    """Synthetic sequences: damaged slices carry a bump in the profile."""
    out = []
    for _ in range(n_scans):
        t = 120
        lab = np.zeros(t, np.uint8)
        a = int(rng.integers(10, 80))
        lab[a:a + 25] = 1
        prof = np.zeros((t, 2, classifier.PROFILE_LEN), np.float32)
        prof[:, 0] = rng.normal(0, 1, (t, classifier.PROFILE_LEN))
        prof[:, 1] = 1.0
        prof[lab == 1, 0, 20:26] -= 6.0
        out.append({"profiles": prof.astype(np.float16), "labels": lab,
                    "scalars": np.zeros((t, classifier.N_SCALARS), np.float32)})
    return out


def test_training_lowers_the_loss():
    torch.set_num_threads(2)
    rng = np.random.default_rng(0)
    train = _toy_scans(8, rng)
    val = _toy_scans(2, rng)
    config = classifier.ModelConfig(hidden=8, conv_channels=4)
    params = training.TrainParams(epochs=3, batch_size=4, window=64, steps_per_epoch=12,
                                  lr=1e-2)
    model, hist = training.train_model(train, val, params, config)
    losses = [h["loss"] for h in hist["history"]]
    assert losses[-1] < 0.7 * losses[0]
    assert hist["history"][-1]["val_f1"] > 0.8
    with pytest.raises(ValueError, match="train"):
        training.train_model([], val, params, config)


def test_cli_refuses_bad_arguments(capsys):
    from damage_inspection.cli import main

    assert main(["evaluate", "--scans", "0"]) == 2
    assert "--scans must be >= 1" in capsys.readouterr().err
    assert main(["train", "--scans", "10", "--seed", "90"]) == 2
    assert "--seed must be in [0, 80)" in capsys.readouterr().err
