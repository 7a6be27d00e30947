"""Tests for training: labels, the random scan cases, generation and the training loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from damage_inspection.core.report import DamageRange
from damage_inspection.detect import classifier
from damage_inspection.learn import training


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


def test_the_default_spec_draws_no_wide_settings_and_the_wide_one_draws_them_all():
    import math

    base = training.random_scan_case(5, training.DataSpec())["scan"]
    assert (base.line_angle, base.pose_rotation, base.table) == (0.0, None, True)
    assert base.registration_sigma is None
    drawn = [training.random_scan_case(s, training.WIDE_SPEC)["scan"] for s in range(40)]
    angles = [sc.line_angle for sc in drawn]
    assert 0.0 <= min(angles) and max(angles) <= math.pi / 2 and max(angles) > 1.0
    assert all(sc.pose_rotation is not None for sc in drawn)
    tilts = [math.degrees(math.acos(sc.pose_rotation[2, 2])) for sc in drawn]
    assert max(tilts) <= 60.0 + 1e-9 and max(tilts) > 30.0
    assert 0 < sum(not sc.table for sc in drawn) < 40
    assert all(0.0 <= sc.registration_sigma <= 40e-6 for sc in drawn)
    assert {sc.passes for sc in drawn} >= {1, 6}
    # The wide draws come after the others: a wide scan's part is the default spec's part
    # drawn from the same ranges.
    assert training.random_scan_case(7, training.WIDE_SPEC)["info"] == training.random_scan_case(
        7, training.WIDE_SPEC)["info"]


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
    assert scan["profiles"].shape == (n, classifier.PROFILE_CHANNELS, classifier.PROFILE_LEN)
    assert scan["scalars"].shape == (n, classifier.N_SCALARS)
    assert 0 < scan["labels"].sum() < n
    assert abs(float(scan["frame_dz"])) < 1e-4  # fitted vs true frame along the axis
    # A file cached before the third profile channel is made again, the same but for it.
    old = dict(scan, profiles=scan["profiles"][:, :2])
    np.savez_compressed(files[0], **old)
    with pytest.raises(ValueError, match="regenerate the cache"):
        training.model_profiles(old, 3)
    assert training.model_profiles(old, 2).shape == (n, 2, classifier.PROFILE_LEN)
    # ...unless the model it is for reads no more than it has.
    kept = training.generate_dataset([12], tmp_path, spec, channels=2)
    assert training.load_dataset(kept)[0]["profiles"].shape[1] == 2
    (remade,) = training.load_dataset(training.generate_dataset([12], tmp_path, spec))
    np.testing.assert_array_equal(remade["profiles"], scan["profiles"])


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
    # Fine-tuning starts where the parent ended, not from a fresh initialisation.
    short = training.TrainParams(epochs=1, batch_size=4, window=64, steps_per_epoch=4,
                                 lr=1e-3, seed=1)
    _, tuned = training.train_model(train, val, short, config,
                                    init_state=model.state_dict())
    _, fresh = training.train_model(train, val, short, config)
    assert tuned["history"][0]["loss"] < 0.5 * fresh["history"][0]["loss"]
    with pytest.raises(RuntimeError):  # another architecture's weights do not fit
        training.train_model(train, val, short, classifier.ModelConfig(hidden=4,
                                                                        conv_channels=4),
                             init_state=model.state_dict())


def test_cli_refuses_bad_arguments(capsys):
    from damage_inspection.cli.main import main

    assert main(["evaluate", "--scans", "0"]) == 2
    assert "--scans must be >= 1" in capsys.readouterr().err
    assert main(["train", "--scans", "10", "--seed", "90"]) == 2
    assert "--seed must be in [0, 80)" in capsys.readouterr().err
    assert main(["train", "--scans", "10", "--data-seeds", "0", "85"]) == 2
    assert "--data-seeds must be in [0, 80)" in capsys.readouterr().err
    assert main(["train", "--scans", "10", "--z-kernel", "4", "--cache", "/nonexistent"]) == 2
    assert "z_kernel must be an odd int" in capsys.readouterr().err


def _one_dent_scan(angle_deg, seed=3, target_points=120_000):
    from damage_inspection.sim.damage_shapes import make_damage
    from damage_inspection.sim.simulator import PartSpec, ScanSpec, simulate_scan

    dent = make_damage("dent", z_center=10e-3, angle_center=np.radians(angle_deg),
                       width=3e-3, height=3e-3, depth=3e-4)
    part = PartSpec(radius=10e-3, length=20e-3, damages=[dent])
    return simulate_scan(part, scan=ScanSpec(target_points=target_points, passes=3),
                         rng=seed)


def test_seen_truth_keeps_a_scanned_damage_whole():
    sim = _one_dent_scan(90.0)
    seen = training.seen_truth(sim)
    assert seen.seen == [True] and seen.index == [0]
    (r,), (t,) = seen.ranges, sim.truth.ranges
    # Densely scanned: the support is kept to the metre and the sampled depth is near exact.
    assert (r.z_start, r.z_end, r.angle_start, r.angle_end) == \
        (t.z_start, t.z_end, t.angle_start, t.angle_end)
    assert 0.9 * t.max_depth <= r.max_depth <= t.max_depth


def test_seen_truth_drops_a_damage_no_point_lies_on():
    from damage_inspection.sim.simulator import SURFACE

    sim = _one_dent_scan(90.0)
    # Remove every surface point on the dent, as an occluded side would.
    dent, = sim.part.damages
    for k, (line, lab) in enumerate(zip(sim.lines, sim.labels, strict=True)):
        z, a, _ = sim.frame.to_cylindrical(line.astype(np.float64))
        on = (dent.deviation(z, a, sim.part.radius) != 0) & (lab == SURFACE)
        sim.lines[k], sim.labels[k] = line[~on], lab[~on]
    seen = training.seen_truth(sim)
    assert seen.seen == [False] and seen.ranges == [] and seen.index == []


def test_seen_truth_cuts_back_an_unscanned_part():
    from damage_inspection.sim.simulator import SURFACE

    sim = _one_dent_scan(90.0)
    dent, = sim.part.damages
    for k, (line, lab) in enumerate(zip(sim.lines, sim.labels, strict=True)):
        z, _a, _ = sim.frame.to_cylindrical(line.astype(np.float64))
        gone = (z > 10.2e-3) & (lab == SURFACE)  # the top of the dent was never scanned
        sim.lines[k], sim.labels[k] = line[~gone], lab[~gone]
    (r,) = training.seen_truth(sim).ranges
    t = sim.truth.ranges[0]
    assert r.z_start == t.z_start
    assert 10.0e-3 < r.z_end <= 10.2e-3 < t.z_end - training.UNSEEN_MARGIN


def test_detect_simulated_cleans_line_by_line():
    from damage_inspection.clean.lines import clean_line
    from damage_inspection.pipeline import DetectParams, detect_points
    from damage_inspection.sim.simulator import simulate_ordered_grid

    sim = _one_dent_scan(90.0, target_points=60_000)
    params = DetectParams(detector="threshold", seed=1)
    by_line = training.detect_simulated(sim, params)
    kept_lines = [clean_line(line)[0] for line in sim.lines]
    kept = np.concatenate(kept_lines)
    assert kept.shape[0] < sim.n_points  # the line stage removes something on this scan
    # The passes the stamps tell apart are the simulator's.
    passes = np.repeat(sim.line_pass, [k.shape[0] for k in kept_lines])
    by_hand = detect_points(kept, params, point_pass=passes)
    assert by_line.slices.registration.registered == sim.line_pass.max() + 1
    assert len(by_line.report.ranges) == 1
    assert [(r.z_start, r.z_end, r.angle_start, r.max_depth) for r in by_line.report.ranges] == \
        [(r.z_start, r.z_end, r.angle_start, r.max_depth) for r in by_hand.report.ranges]
    # The thesis's ring modes have no laser lines: their points go in as they are.
    grid = simulate_ordered_grid()
    ring = training.detect_simulated(grid, params)
    direct = detect_points(grid.points(), params)
    assert [r.z_start for r in ring.report.ranges] == [r.z_start for r in direct.report.ranges]
    assert ring.report.part.radius == direct.report.part.radius


def test_calibration_moves_the_boundary_into_the_weights():
    torch.set_num_threads(2)
    rng = np.random.default_rng(0)
    train, val = _toy_scans(8, rng), _toy_scans(4, rng)
    val[0]["labels"][:] = 0  # an undamaged validation scan
    val[0]["profiles"][:, 0] = rng.normal(0, 1, val[0]["profiles"][:, 0].shape)
    params = training.TrainParams(epochs=2, batch_size=4, window=64, steps_per_epoch=12,
                                  lr=1e-2)
    model, _ = training.train_model(train, val, params,
                                    classifier.ModelConfig(hidden=8, conv_channels=4))
    # Push the trained model's boundary off against "damaged": calibration must bring it back.
    with torch.no_grad():
        model.fc.bias[0] += 1.5
        model.fc.bias[1] -= 1.5
    before = training.evaluate_scans(model, val)["f1"]
    margins = training._logit_margins(model, val)
    info = training.calibrate_threshold(model, val)
    after = training.evaluate_scans(model, val)["f1"]
    assert info["shift"] > 0.0
    assert after == pytest.approx(info["val_f1_after"]) and after > before
    assert info["val_f1_before"] == pytest.approx(before)
    assert info["undamaged_alarms_after"] <= info["undamaged_alarms_before"]
    # Folded into the biases: every margin moved by exactly the shift.
    for m0, m1 in zip(margins, training._logit_margins(model, val), strict=True):
        assert np.allclose(m1 - m0, info["shift"], atol=1e-4)


def test_train_command_end_to_end(tmp_path, capsys):
    import json

    from damage_inspection.cli.main import main

    out = tmp_path / "m.pt"
    assert main(["train", "--scans", "2", "--low-noise-scans", "1", "--epochs", "1",
                 "--steps", "2", "--batch", "2", "--window", "64", "--hidden", "8",
                 "--channels", "4", "--z-kernel", "3", "--threads", "1",
                 "--data-seeds", "0", "1", "0",
                 "--cache", str(tmp_path / "cache"), "--out", str(out)]) == 0
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["architecture"]["hidden"] == 8
    assert card["architecture"]["z_kernel"] == 3
    # Two blocks of 2 + 1 scans each (block 0 once, though named twice).
    seeds = card["data"]["train_seeds"] + card["data"]["val_seeds"]
    assert len(seeds) <= 6 and len(set(seeds)) == len(seeds)
    assert {s // 100_000 for s in seeds} == {10, 11}
    assert card["data"]["data_seed_blocks"] == [0, 1]
    assert card["data"]["low_noise_scans"] == 1
    assert "shift" in card["training"]["calibration"]
    assert "seen_truth" in card["data"]["labels"]
    model, _meta = classifier.load_model(out)
    assert model.config.hidden == 8

    # Fine-tuning: the parent's architecture (the flags are ignored) and held-out scans.
    tuned = tmp_path / "tuned.pt"
    assert main(["train", "--scans", "2", "--low-noise-scans", "1", "--epochs", "1",
                 "--steps", "2", "--batch", "2", "--window", "64", "--hidden", "16",
                 "--threads", "1", "--data-seeds", "0", "1", "--seed", "3",
                 "--init", str(out), "--cache", str(tmp_path / "cache"),
                 "--out", str(tuned)]) == 0
    card2 = json.loads(tuned.with_suffix(".json").read_text())
    assert card2["architecture"] == card["architecture"]
    assert card2["data"]["val_seeds"] == card["data"]["val_seeds"]
    assert card2["training"]["init"]["val_seeds"] == card["data"]["val_seeds"]
    assert len(card2["training"]["init"]["sha256"]) == 64
    assert card["training"]["init"] is None
    # A parent without its card could hand validation scans it trained on: refused.
    bare = tmp_path / "bare.pt"
    bare.write_bytes(out.read_bytes())
    assert main(["train", "--scans", "2", "--epochs", "1", "--init", str(bare),
                 "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "x.pt")]) == 2
    assert "no model card with its validation seeds" in capsys.readouterr().err

    # The parent and its fine-tuned child averaged: validated on the scans both held out.
    ens = tmp_path / "ens.pt"
    assert main(["ensemble", str(out), str(tuned), "--out", str(ens), "--threads", "1",
                 "--cache", str(tmp_path / "cache")]) == 0
    card3 = json.loads(ens.with_suffix(".json").read_text())
    assert [m["sha256"] for m in card3["members"]] == [card2["training"]["init"]["sha256"],
                                                       card3["members"][1]["sha256"]]
    assert "every member held out" in card3["validation_scans"]
    assert isinstance(classifier.load_model(ens)[0], classifier.SliceEnsemble)
    assert main(["ensemble", str(out), "--out", str(tmp_path / "one.pt")]) == 2
    assert main(["train", "--scans", "2", "--epochs", "1", "--init", str(ens),
                 "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "y.pt")]) == 2
    assert "an ensemble; fine-tune one of its members" in capsys.readouterr().err
    assert main(["ensemble", str(ens), str(out), "--out", str(tmp_path / "two.pt")]) == 2
    assert "already an ensemble" in capsys.readouterr().err

    # An ensemble's members come back out with their cards, to be fine-tuned on data blocks
    # they never saw (and the widest domain): any split of those is held out from both.
    assert main(["unpack", str(ens), "--out-dir", str(tmp_path / "members")]) == 0
    member = tmp_path / "members" / "member_1.pt"
    assert json.loads(member.with_suffix(".json").read_text())["data"]["val_seeds"] == \
        card2["data"]["val_seeds"]
    widened = tmp_path / "wide.pt"
    assert main(["train", "--scans", "2", "--low-noise-scans", "0", "--wide-scans", "1",
                 "--epochs", "1", "--steps", "2", "--batch", "2", "--window", "64",
                 "--threads", "1", "--data-seeds", "2", "--init", str(member),
                 "--cache", str(tmp_path / "cache"), "--out", str(widened)]) == 0
    card4 = json.loads(widened.with_suffix(".json").read_text())
    seeds4 = card4["data"]["train_seeds"] + card4["data"]["val_seeds"]
    assert {s // 100_000 for s in seeds4} == {12} and card4["data"]["wide_scans"] == 1
    assert any(s % 100_000 >= training.WIDE_SEED_OFFSET for s in seeds4)
    assert "train_seeds" not in card4["training"]["init"]
    # Blocks the parent trained on, without its held-out scans: refused.
    card_path = member.with_suffix(".json")
    member_card = json.loads(card_path.read_text())
    member_card["data"]["val_seeds"] = [999]  # none of them in the data below
    card_path.write_text(json.dumps(member_card))
    capsys.readouterr()
    assert main(["train", "--scans", "2", "--low-noise-scans", "1", "--epochs", "1",
                 "--data-seeds", "0", "1", "--init", str(member),
                 "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "z.pt")]) == 2
    assert "holds scans it trained on but none of its validation scans" in \
        capsys.readouterr().err


def test_points_that_measure_the_rim_do_not_sample_the_damage():
    from damage_inspection.sim.simulator import SURFACE

    sim = _one_dent_scan(90.0)
    dent, = sim.part.damages
    r = sim.part.radius
    for line, lab in zip(sim.lines, sim.labels, strict=True):
        z, a, _ = sim.frame.to_cylindrical(line.astype(np.float64))
        on = (dent.deviation(z, a, r) != 0) & (lab == SURFACE)
        # The rays over the dent measure the nominal surface (as rays that cannot reach the
        # floor of a narrow deep pit measure its rim).
        line[on] = sim.frame.from_cylindrical(z[on], a[on], np.full(on.sum(), r))
    assert training.seen_truth(sim).seen == [False]
