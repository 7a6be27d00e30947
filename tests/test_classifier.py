"""Tests for classifier: features, save/load, refused files, the shipped model."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch

from damage_inspection.core.metrics import match_ranges
from damage_inspection.detect import classifier
from damage_inspection.detect.classifier import (
    DEFAULT_MODEL,
    ModelConfig,
    ModelError,
    SliceLSTM,
    load_model,
    save_model,
    slice_profiles,
    slice_scalars,
)
from damage_inspection.detect.wavelets import FEATURE_NAMES, slice_features
from tests.synthetic_maps import map_from_residual

torch.set_num_threads(2)


_map = map_from_residual


@pytest.mark.parametrize("n_ang", [360, 1000, 7000])
def test_profiles_pool_sign_preserving_with_mask(n_ang):
    sigma = 1e-5
    r = np.zeros((3, n_ang))
    r[0, 5] = -10 * sigma       # one deep bin survives pooling, with its sign
    r[1, n_ang // 2] = 4 * sigma
    r[1, n_ang // 2 + 1] = -2 * sigma
    r[2, : n_ang // 4] = np.nan  # a quarter unseen
    p = slice_profiles(_map(r, sigma))
    assert p.shape == (3, 3, classifier.PROFILE_LEN) and p.dtype == np.float32
    np.testing.assert_array_equal(slice_profiles(_map(r, sigma), channels=2), p[:, :2])
    assert p[0, 0].min() == pytest.approx(float(classifier.compress(-10.0)))
    assert p[0, 0].max() == 0.0
    assert p[1, 0].max() == pytest.approx(float(classifier.compress(4.0)))
    assert np.all(np.isfinite(p))
    assert p[2, 1].mean() == pytest.approx(0.75, abs=0.02)
    assert np.all(p[:2, 1] == 1.0)
    with pytest.raises(ValueError, match="length"):
        slice_profiles(_map(r, sigma), length=2)
    with pytest.raises(ValueError, match="channels"):
        slice_profiles(_map(r, sigma), channels=4)


def test_the_mean_channel_adds_up_a_faint_offset_over_the_measured_bins():
    sigma = 1e-5
    n_ang, sector = 640, 10  # 64 sectors of 10 bins
    rng = np.random.default_rng(2)
    r = rng.standard_normal((400, n_ang)) * sigma
    r[:200, :sector] -= 1.0 * sigma  # 1 sigma deep: no bin of it stands out
    m = _map(r, sigma)
    def expand(y):  # the inverse of classifier.compress (knee 3)
        return np.sign(y) * 3.0 * np.expm1(np.abs(y) / 3.0)

    p = slice_profiles(m)
    # Pure noise: a standard normal whatever the sector's size; the faint dent: -sqrt(10).
    assert np.std(expand(p[200:, 2])) == pytest.approx(1.0, abs=0.05)
    assert np.mean(expand(p[:200, 2, 0])) == pytest.approx(-math.sqrt(10), abs=0.2)
    # The max-|.| channel reads the noisiest bin: as much beside the dent as on it.
    assert abs(np.mean(np.abs(expand(p[:200, 0, 0]))) - np.mean(np.abs(expand(p[200:, 0])))) < 1
    # Interpolated bins repeat their neighbours: left out of the sum and the count.
    m.observed[:, 1:sector] = False
    q = slice_profiles(m)
    assert np.mean(expand(q[:200, 2, 0])) == pytest.approx(-1.0, abs=0.2)


def test_features_are_noise_normalised():
    rng = np.random.default_rng(0)
    base = rng.standard_normal((50, 400))
    a = _map(base * 5e-6, 5e-6)
    b = _map(base * 5e-5, 5e-5)
    np.testing.assert_allclose(slice_profiles(a), slice_profiles(b), atol=1e-5)
    sa = slice_scalars(a, slice_features(a))
    sb = slice_scalars(b, slice_features(b))
    k = len(FEATURE_NAMES)
    np.testing.assert_allclose(sa[:, :k], sb[:, :k], atol=1e-4)
    assert sa[0, k] == pytest.approx(math.log10(0.5), abs=1e-6)
    assert sb[0, k] == pytest.approx(math.log10(5.0), abs=1e-6)
    with pytest.raises(ValueError, match="features"):
        slice_scalars(a, np.zeros((3, k)))


def _tiny():
    torch.manual_seed(0)
    return SliceLSTM(ModelConfig(hidden=4, conv_channels=3)).eval()


def _inputs(t=30):
    rng = np.random.default_rng(1)
    return (rng.normal(size=(t, 2, classifier.PROFILE_LEN)).astype(np.float32),
            rng.normal(size=(t, classifier.N_SCALARS)).astype(np.float32))


def test_save_load_round_trip(tmp_path):
    model = _tiny()
    path = save_model(model, tmp_path / "m.pt", {"note": "test", "val": [1.0, 2.0]})
    loaded, meta = load_model(path)
    assert meta == {"note": "test", "val": [1.0, 2.0]}
    assert loaded.config == model.config and not loaded.training
    prof, sca = _inputs()
    p0 = classifier.predict(model, prof, sca)
    p1 = classifier.predict(loaded, prof, sca)
    np.testing.assert_array_equal(p0, p1)
    assert p0.shape == (30,) and np.all((p0 >= 0) & (p0 <= 1))
    assert classifier.predict(loaded, prof[:0], sca[:0]).shape == (0,)
    # The file is a plain weights-only file.
    assert isinstance(torch.load(path, weights_only=True)["state_dict"], dict)


class _Evil:
    def __reduce__(self):
        import os
        return (os.system, ("touch EVIL_MARKER_SHOULD_NOT_EXIST",))


def _blob(model):
    return {"format": classifier.FORMAT, "version": classifier.FORMAT_VERSION,
            "config": dict(model.config.__dict__), "scalar_names": list(classifier.SCALAR_NAMES),
            "state_dict": model.state_dict(), "metadata": {}}


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_refused_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    model = _tiny()
    cases = {}
    blob = _blob(model)
    blob["state_dict"] = {**model.state_dict(), "extra.weight": torch.zeros(2)}
    cases["wrong_keys.pt"] = blob
    blob = _blob(model)
    blob["config"] = {**blob["config"], "hidden": 5}
    cases["wrong_shapes.pt"] = blob
    cases["foreign.pt"] = {"state_dict": model.state_dict()}
    blob = _blob(model)
    blob["scalar_names"] = ["a"]
    cases["other_features.pt"] = blob
    for name, b in cases.items():
        torch.save(b, tmp_path / name)
    with open(tmp_path / "evil.pt", "wb") as f:
        pickle.dump({"format": classifier.FORMAT, "x": _Evil()}, f)
    torch.save({"format": classifier.FORMAT, "x": _Evil()}, tmp_path / "evil_torch.pt")
    (tmp_path / "garbage.pt").write_bytes(np.random.default_rng(0).bytes(4000))
    (tmp_path / "empty.pt").write_bytes(b"")
    messages = {"wrong_keys.pt": "do not fit", "wrong_shapes.pt": "do not fit",
                "foreign.pt": "marker", "other_features.pt": "other features",
                "evil.pt": "not a slice-LSTM", "evil_torch.pt": "not a slice-LSTM",
                "garbage.pt": "not a slice-LSTM", "empty.pt": "not a slice-LSTM",
                "missing.pt": "no such"}
    for name, msg in messages.items():
        with pytest.raises(ModelError, match=msg) as err:
            load_model(tmp_path / name)
        assert name in str(err.value)
        assert isinstance(err.value, ValueError)
    assert not (tmp_path / "EVIL_MARKER_SHOULD_NOT_EXIST").exists()


def test_shipped_model_loads_and_is_small():
    model, meta = load_model(DEFAULT_MODEL)
    assert DEFAULT_MODEL.stat().st_size < 2_000_000
    assert meta["card"]["validation"]["f1"] > 0.75
    # A whole 100 mm part (2000 slices) is one sequence; its speed is the card's
    # inference_2000_slices_s and benchmarks/bench_pipeline.py's classify stage.
    prof = np.zeros((2000, model.config.profile_channels, model.config.profile_len),
                    np.float32)
    sca = np.zeros((2000, classifier.N_SCALARS), np.float32)
    p = classifier.predict(model, prof, sca)
    assert p.shape == (2000,) and np.all(np.isfinite(p))


def _encoder_model(z_kernel):
    torch.manual_seed(0)
    return SliceLSTM(ModelConfig(hidden=4, conv_channels=3, z_kernel=z_kernel)).eval()


def test_slice_sector_encoder_is_rotation_invariant_and_local_in_z():
    model = _encoder_model(5)
    prof, sca = _inputs(40)
    x = torch.from_numpy(prof)[None]
    with torch.inference_mode():
        enc = model.conv(x)[0].numpy()
        rolled = model.conv(torch.roll(x, 17, dims=3))[0].numpy()
        bumped = x.clone()
        bumped[0, 20, 0, 5] += 10.0
        changed = np.abs(model.conv(bumped)[0].numpy() - enc).max(axis=1) > 1e-6
    assert enc.shape == (40, 2 * 3)
    # Where the damage sits around the axis does not matter...
    np.testing.assert_allclose(rolled, enc, atol=1e-5)
    # ...and a slice's encoding sees 3 (z_kernel - 1) + 1 = 13 slices, centred on it.
    assert np.flatnonzero(changed).tolist() == list(range(14, 27))
    np.testing.assert_allclose(classifier.predict(model, np.roll(prof, 9, axis=2), sca),
                               classifier.predict(model, prof, sca), atol=1e-5)


def test_z_kernel_config_round_trips_and_old_files_still_load(tmp_path):
    with pytest.raises(ValueError, match="z_kernel"):
        ModelConfig(z_kernel=4).validate()
    with pytest.raises(ValueError, match="z_kernel"):
        ModelConfig(z_kernel=0).validate()
    model = _encoder_model(5)
    loaded, _ = load_model(save_model(model, tmp_path / "zk5.pt"))
    assert loaded.config.z_kernel == 5
    prof, sca = _inputs()
    np.testing.assert_array_equal(classifier.predict(loaded, prof, sca),
                                  classifier.predict(model, prof, sca))
    # A file written before the option existed has no z_kernel: it is a per-slice encoder.
    old = _tiny()
    blob = _blob(old)
    del blob["config"]["z_kernel"]
    torch.save(blob, tmp_path / "old.pt")
    assert load_model(tmp_path / "old.pt")[0].config.z_kernel == 1
    # 2-D weights under a config of another kernel are refused, not half-loaded.
    blob = _blob(model)
    blob["config"]["z_kernel"] = 3
    torch.save(blob, tmp_path / "zk_mismatch.pt")
    with pytest.raises(ModelError, match="do not fit"):
        load_model(tmp_path / "zk_mismatch.pt")


def test_profile_channels_round_trip_and_old_files_read_two(tmp_path):
    for bad in (1, 4):
        with pytest.raises(ValueError, match="profile_channels"):
            ModelConfig(profile_channels=bad).validate()
    for z_kernel in (1, 3):
        torch.manual_seed(0)
        model = SliceLSTM(ModelConfig(hidden=4, conv_channels=3, z_kernel=z_kernel,
                                      profile_channels=3)).eval()
        loaded, _ = load_model(save_model(model, tmp_path / f"pc3_{z_kernel}.pt"))
        assert loaded.config.profile_channels == 3
        prof = np.random.default_rng(3).normal(size=(20, 3, classifier.PROFILE_LEN))
        sca = np.zeros((20, classifier.N_SCALARS), np.float32)
        np.testing.assert_array_equal(classifier.predict(loaded, prof, sca),
                                      classifier.predict(model, prof, sca))
    # A map goes in with as many channels as the model reads: the old files' two.
    blob = _blob(_tiny())
    del blob["config"]["profile_channels"]
    torch.save(blob, tmp_path / "old2.pt")
    old = load_model(tmp_path / "old2.pt")[0]
    assert old.config.profile_channels == 2
    r = np.random.default_rng(4).normal(size=(40, 360)) * 1e-5
    m = _map(r, 1e-5)
    p = classifier.classify_slices(m, slice_features(m), tmp_path / "old2.pt")
    assert p.shape == (40,) and np.all((p >= 0) & (p <= 1))


def test_an_ensemble_averages_its_members_and_round_trips(tmp_path):
    torch.manual_seed(0)
    two = SliceLSTM(ModelConfig(hidden=4, conv_channels=3, z_kernel=3)).eval()
    three = SliceLSTM(ModelConfig(hidden=4, conv_channels=3, z_kernel=3,
                                  profile_channels=3)).eval()
    ens = classifier.SliceEnsemble([two, three]).eval()
    assert ens.config.profile_channels == 3  # the inputs of its widest member
    prof = np.random.default_rng(5).normal(size=(30, 3, classifier.PROFILE_LEN))
    sca = np.random.default_rng(6).normal(size=(30, classifier.N_SCALARS))
    expected = (classifier.predict(two, prof[:, :2], sca)
                + classifier.predict(three, prof, sca)) / 2
    np.testing.assert_allclose(classifier.predict(ens, prof, sca), expected, atol=1e-6)
    loaded, meta = load_model(save_model(ens, tmp_path / "ens.pt", {"card": {"n": 2}}))
    assert isinstance(loaded, classifier.SliceEnsemble) and meta["card"]["n"] == 2
    np.testing.assert_allclose(classifier.predict(loaded, prof, sca), expected, atol=1e-6)
    # A member that is not ours, or no member at all, is refused like any foreign file.
    blob = torch.load(tmp_path / "ens.pt", weights_only=True)
    blob["members"][1]["state_dict"] = {"x": torch.zeros(2)}
    torch.save(blob, tmp_path / "bad_member.pt")
    blob["members"] = []
    torch.save(blob, tmp_path / "no_members.pt")
    for name in ("bad_member.pt", "no_members.pt"):
        with pytest.raises(ModelError, match="do not fit"):
            load_model(tmp_path / name)
    with pytest.raises(ValueError, match="same profile length"):
        classifier.SliceEnsemble([two, SliceLSTM(ModelConfig(hidden=4, conv_channels=3,
                                                             profile_len=32))])


def test_shipped_model_finds_a_dent_in_the_pipeline():
    from damage_inspection.pipeline import DetectParams, detect_points
    from damage_inspection.sim.damage_shapes import make_damage
    from damage_inspection.sim.simulator import PartSpec, ScanSpec, simulate_scan

    part = PartSpec(8e-3, 16e-3, [make_damage("dent", z_center=8e-3, angle_center=2.0,
                                              width=3e-3, height=2e-3, depth=2.5e-4)])
    scan = simulate_scan(part, scan=ScanSpec(target_points=120_000), rng=5)
    res = detect_points(scan.points(), DetectParams())
    assert res.report.detector == "lstm"
    prob = res.classification.probability
    z = res.slices.dmap.z_centers
    inside = (z > 7.3e-3) & (z < 8.7e-3)
    far = (np.abs(z - 8e-3) > 2e-3) & (z > 1e-3) & (z < 15e-3)
    assert prob[inside].mean() > 0.9
    assert prob[far].max() < 0.5
    z_damaged = z[prob >= 0.5]
    # Three slices: the rim's last ~0.07 mm lies within 3 map sigmas of the surface (the
    # dent's visible extent, evaluation.visible_z_intervals, is 7.07-8.93 mm).
    assert abs(z_damaged[0] - 7e-3) < 1.5e-4 and abs(z_damaged[-1] - 9e-3) < 1.5e-4
    # The main range is the dent; ranges.py adds one-slice pieces for the rim slices where
    # no bin stands out (at the largest |deviation| of the slice: not always on the dent).
    (truth,) = scan.truth.ranges
    main = max(res.report.ranges, key=lambda r: r.z_end - r.z_start)
    assert match_ranges([main], [truth])[0]
    assert all(r.slice_end == r.slice_start for r in res.report.ranges if r is not main)
    assert abs(main.z_start - 7e-3) < 1.5e-4 and abs(main.z_end - 9e-3) < 1.5e-4
    assert abs(main.max_depth - 2.5e-4) < 4e-5
