"""``damage-inspect train`` and ``damage-inspect evaluate`` (the slice-LSTM subcommands)."""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from damage_inspection.core.progress import stderr_progress

#: Version of the model card layout and of the training recipe.
CARD_VERSION = "1.0"
#: Largest |fitted - true| origin offset along the axis of a training scan, metres.
MAX_FRAME_DZ = 2e-4
#: The shipped weights (as classifier.DEFAULT_MODEL, without importing torch for --help).
DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / "slice_lstm.pt"


def _positive_int(name: str, value: int, lo: int = 1) -> int:
    if value < lo:
        raise ValueError(f"{name} must be >= {lo}, got {value}")
    return value


def _inference_2000_slices_s(model: Any) -> float:
    """Seconds to classify a 2000-slice sequence (the longest training part), after a warm-up."""
    import numpy as np

    from damage_inspection.detect import classifier

    prof = np.zeros((2000, model.config.profile_channels, model.config.profile_len), np.float32)
    sca = np.zeros((2000, classifier.N_SCALARS), np.float32)
    classifier.predict(model, prof, sca)
    t0 = time.perf_counter()
    classifier.predict(model, prof, sca)
    return time.perf_counter() - t0


def _card_header() -> dict[str, Any]:
    """The fields every model card starts with."""
    import torch

    from damage_inspection.detect import classifier

    return {"name": "slice_lstm", "card_version": CARD_VERSION, "format": classifier.FORMAT,
            "format_version": classifier.FORMAT_VERSION, "created_unix": int(time.time()),
            "torch": torch.__version__, "python": platform.python_version()}


def _save_with_card(model: Any, out: Path, card: dict[str, Any]) -> Path:
    """Write the weights (with the card's name and validation inside) and the card beside."""
    from damage_inspection.detect import classifier

    classifier.save_model(model, out, {"card": {k: card[k] for k in
                                                ("name", "card_version", "validation")}})
    card["size_bytes"] = out.stat().st_size
    card_path = out.with_suffix(".json")
    card_path.write_text(json.dumps(card, indent=1) + "\n")
    return card_path


def _finite(metrics: dict[str, Any]) -> dict[str, Any]:
    """NaN metrics as None (JSON has no NaN)."""
    return {k: (None if isinstance(v, float) and math.isnan(v) else v)
            for k, v in metrics.items()}


def train_command(args: argparse.Namespace) -> int:
    """Generate (or reuse) the training scans, train, validate, save weights and card."""
    import numpy as np
    import torch

    from damage_inspection.detect import classifier
    from damage_inspection.learn import training
    from damage_inspection.learn.evaluation import EVAL_SEED_BASE, TRAIN_SEED_BASE

    n = _positive_int("--scans", args.scans, 2)
    _positive_int("--low-noise-scans", args.low_noise_scans, 0)
    _positive_int("--wide-scans", args.wide_scans, 0)
    _positive_int("--epochs", args.epochs)
    if not 0 <= args.seed < 80:
        raise ValueError(f"--seed must be in [0, 80) (keeps training and evaluation seeds "
                         f"apart), got {args.seed}")
    if not 0.0 < args.val_fraction < 1.0:
        raise ValueError(f"--val-fraction must be in (0, 1), got {args.val_fraction}")
    # The architecture is checked before minutes of data generation, not after.
    config = classifier.ModelConfig(hidden=args.hidden, conv_channels=args.channels,
                                    bidirectional=not args.unidirectional,
                                    encoder=not args.no_encoder,
                                    z_kernel=1 if args.no_encoder else args.z_kernel,
                                    profile_channels=args.profile_channels)
    config.validate()
    parent: dict[str, Any] | None = None
    init_state = None
    if args.init is not None:
        # Fine-tuning: the parent's architecture, weights and held-out scans (so validation
        # stays on scans neither model trained on); the architecture flags do not apply.
        parent_model, _ = classifier.load_model(args.init)
        if isinstance(parent_model, classifier.SliceEnsemble):
            raise ValueError(f"--init {args.init}: an ensemble; fine-tune one of its members "
                             "(its card names them)")
        config = parent_model.config
        init_state = parent_model.state_dict()
        parent_card_path = Path(args.init).with_suffix(".json")
        parent_card = (json.loads(parent_card_path.read_text())
                       if parent_card_path.is_file() else {})
        parent = {"path": str(args.init),
                  "sha256": hashlib.sha256(Path(args.init).read_bytes()).hexdigest(),
                  "val_seeds": list(parent_card.get("data", {}).get("val_seeds", [])),
                  "train_seeds": list(parent_card.get("data", {}).get("train_seeds", []))}
        if not parent["val_seeds"]:
            raise ValueError(f"--init {args.init}: no model card with its validation seeds "
                             f"beside it ({parent_card_path}); without them the validation "
                             "split could hold scans the parent trained on")
    torch.set_num_threads(max(1, args.threads))
    log = stderr_progress
    t0 = time.perf_counter()
    spec = training.DataSpec()
    data_seeds = list(args.data_seeds) if args.data_seeds else [args.seed]
    for s in data_seeds:
        if not 0 <= s < 80:
            raise ValueError(f"--data-seeds must be in [0, 80), got {s}")
    files = []
    for block in dict.fromkeys(data_seeds):  # each block of seeds once, in the order given
        seeds = [TRAIN_SEED_BASE + 100_000 * block + i for i in range(n)]
        files += training.generate_dataset(seeds, args.cache, spec, progress=log,
                                           channels=config.profile_channels)
        if args.low_noise_scans:
            base = TRAIN_SEED_BASE + 100_000 * block + training.LOW_NOISE_SEED_OFFSET
            files += training.generate_dataset(
                [base + i for i in range(args.low_noise_scans)], args.cache,
                training.LOW_NOISE_SPEC, progress=log, channels=config.profile_channels)
        if args.wide_scans:
            base = TRAIN_SEED_BASE + 100_000 * block + training.WIDE_SEED_OFFSET
            files += training.generate_dataset(
                [base + i for i in range(args.wide_scans)], args.cache, training.WIDE_SPEC,
                progress=log, channels=config.profile_channels)
    t_data = time.perf_counter() - t0
    scans = training.load_dataset(files)
    # A fit whose origin is far off the truth (it happens on short, wide parts) would teach
    # shifted labels: leave such scans out.
    keep = [i for i, sc in enumerate(scans) if abs(float(sc["frame_dz"])) <= MAX_FRAME_DZ]
    dropped = [int(files[i].stem.rsplit("_", 1)[1]) for i in range(len(files)) if i not in keep]
    files = [files[i] for i in keep]
    scans = [scans[i] for i in keep]
    rng = np.random.default_rng(args.seed)
    order = rng.permutation(len(scans))
    n_val = max(1, int(round(args.val_fraction * len(scans))))
    if parent is not None:
        seeds_here = [int(f.stem.rsplit("_", 1)[1]) for f in files]
        held = set(parent["val_seeds"])
        seen = set(parent["train_seeds"])
        if any(s in held for s in seeds_here):
            # The parent's own held-out scans stay held out.
            order = np.array([i for i, s in enumerate(seeds_here) if s in held]
                             + [i for i, s in enumerate(seeds_here) if s not in held])
            n_val = sum(s in held for s in seeds_here)
        elif not seen or any(s in seen for s in seeds_here):
            raise ValueError(f"--init {args.init}: the data holds scans it trained on but "
                             "none of its validation scans; give the --scans/--data-seeds it "
                             "was trained with, or data blocks it never saw")
        # else: data blocks the parent never saw; any split of them is held out from both.
    val = [scans[i] for i in order[:n_val]]
    train = [scans[i] for i in order[n_val:]]
    if not train:
        raise ValueError("--scans too small: nothing left to train on after the validation split")
    params = training.TrainParams(epochs=args.epochs, batch_size=args.batch,
                                  window=args.window, lr=args.lr, seed=args.seed,
                                  steps_per_epoch=args.steps)
    t1 = time.perf_counter()
    model, hist = training.train_model(train, val, params, config, progress=log,
                                       init_state=init_state)
    t_train = time.perf_counter() - t1
    calibration = (training.calibrate_threshold(model, val) if not args.no_calibrate
                   else {"shift": 0.0})
    log(f"decision boundary shift {calibration['shift']:+.2f} (logit margin)")
    val_metrics = training.evaluate_scans(model, val)
    t_inf = _inference_2000_slices_s(model)
    file_seeds = [int(f.stem.rsplit("_", 1)[1]) for f in files]
    val_idx = {int(i) for i in order[:n_val]}
    card: dict[str, Any] = {
        **_card_header(),
        "architecture": asdict(config),
        "inputs": {
            "profile": f"({config.profile_channels}, {config.profile_len}): compress(max-|.| "
                       "pooled residual / map_sigma), finite fraction"
                       + (", compress(sum / sqrt(count) of the measured residual / map_sigma)"
                          if config.profile_channels > 2 else ""),
            "scalars": list(classifier.SCALAR_NAMES),
        },
        "data": {
            "generator": "training.random_scan_case -> simulator.simulate_scan -> "
                         "training.detect_simulated (per-line cleaning, then "
                         "pipeline.detect_points, detector='threshold')",
            "labels": "training.seen_truth: the scanned part of each damage",
            "spec": {k: list(v) if isinstance(v, tuple) else v
                     for k, v in asdict(spec).items()},
            "scans_per_block": n,
            "data_seed_blocks": list(dict.fromkeys(data_seeds)),
            "low_noise_scans": args.low_noise_scans,
            "low_noise_spec": {k: list(v) if isinstance(v, tuple) else v
                               for k, v in asdict(training.LOW_NOISE_SPEC).items()},
            "wide_scans": args.wide_scans,
            "wide_spec": {k: list(v) if isinstance(v, tuple) else v
                          for k, v in asdict(training.WIDE_SPEC).items()},
            "kinds": list(training.KINDS),
            "train_seeds": [s for i, s in enumerate(file_seeds) if i not in val_idx],
            "val_seeds": [file_seeds[i] for i in sorted(val_idx)],
            "evaluation_seed_base": EVAL_SEED_BASE,
            "train_slices": hist["train_slices"],
            "dropped_seeds_frame_offset": dropped,
            "frame_dz_mm_abs_max": float(max(abs(float(s["frame_dz"])) for s in scans) * 1e3),
        },
        "training": {"init": ({k: v for k, v in parent.items() if k != "train_seeds"}
                              if parent else None), "params": hist["params"],
                     "steps_per_epoch": hist["steps_per_epoch"],
                     "history": hist["history"], "data_seconds": round(t_data, 1),
                     "train_seconds": round(t_train, 1), "threads": args.threads,
                     "calibration": calibration},
        "validation": _finite(val_metrics),
        "inference_2000_slices_s": round(t_inf, 4),
    }
    out = Path(args.out)
    card_path = _save_with_card(model, out, card)
    print(f"model {out} ({out.stat().st_size / 1e3:.0f} kB), card {card_path}; validation "
          + ", ".join(f"{k} {v:.4f}" for k, v in val_metrics.items())
          + f"; data {t_data:.0f} s, training {t_train:.0f} s")
    return 0


def add_train(sub: argparse._SubParsersAction) -> None:
    """Register ``damage-inspect train``."""
    from damage_inspection.learn.training import DEFAULT_CACHE

    p = sub.add_parser("train", help="train the slice LSTM on simulated scans")
    p.add_argument("--scans", type=int, default=900, help="simulated training scans")
    p.add_argument("--wide-scans", type=int, default=0,
                   help="scans per data block from the widest domain (training.WIDE_SPEC)")
    p.add_argument("--low-noise-scans", type=int, default=100,
                   help="extra scans with noise 0.5-5 um (below the main 5-50 um range)")
    p.add_argument("--epochs", type=int, default=12, help="training epochs")
    p.add_argument("--seed", type=int, default=0, help="data and initialisation seed, 0-79")
    p.add_argument("--data-seeds", type=int, nargs="+", default=None,
                   help="blocks of training scans to use, 0-79 each (default: --seed); each "
                        "block holds --scans and --low-noise-scans scans of its own seeds")
    p.add_argument("--out", type=Path, default=DEFAULT_MODEL, help="weights file (.pt)")
    p.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="generated-scan cache")
    p.add_argument("--val-fraction", type=float, default=0.1, help="held-out scans")
    p.add_argument("--batch", type=int, default=16, help="windows per batch")
    p.add_argument("--window", type=int, default=256, help="slices per training window")
    p.add_argument("--steps", type=int, default=0, help="steps per epoch (0: one pass)")
    p.add_argument("--lr", type=float, default=3e-3, help="peak learning rate")
    p.add_argument("--hidden", type=int, default=32, help="LSTM hidden units")
    p.add_argument("--channels", type=int, default=16, help="encoder conv channels")
    p.add_argument("--unidirectional", action="store_true", help="thesis-style one-way LSTMs")
    p.add_argument("--no-encoder", action="store_true", help="no conv encoder (ablation)")
    p.add_argument("--z-kernel", type=int, default=9,
                   help="slices the encoder's convolutions span along z (odd; 9: the shipped "
                        "2-D encoder; 1: the per-slice encoder of models before it)")
    p.add_argument("--profile-channels", type=int, default=3, choices=(2, 3),
                   help="profile channels read (2: without the measured-mean one, ablation)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--init", type=Path, default=None,
                   help="fine-tune this model (its architecture and validation scans; the "
                        "architecture flags are ignored)")
    p.add_argument("--no-calibrate", action="store_true",
                   help="keep the 0.5 decision boundary (no validation calibration)")
    p.set_defaults(handler=train_command)


def evaluate_command(args: argparse.Namespace) -> int:
    """Run the evaluation suite and write the table."""
    import torch

    from damage_inspection.learn import evaluation

    _positive_int("--scans", args.scans)
    if not 0 <= args.seed < 80:
        raise ValueError(f"--seed must be in [0, 80), got {args.seed}")
    if args.model and not Path(args.model).is_file():
        raise FileNotFoundError(f"{args.model}: no such model file")
    torch.set_num_threads(max(1, args.threads))
    text, _ = evaluation.evaluate(args.scans, args.seed, args.model or "",
                                  thesis=not args.no_thesis,
                                  progress=stderr_progress,
                                  scan_input=args.scan_input)
    flag = {"stamped": "", "unstamped": " --no-stamps",
            "unregistered": " --no-pass-registration"}[args.scan_input]
    header = (f"# damage-inspect evaluate --scans {args.scans} --seed {args.seed}"
              f"{' --model ' + str(args.model) if args.model else ''}{flag}\n\n")
    print(header + text)
    if args.out is not None:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(header + text)
        print(f"table written to {args.out}", file=sys.stderr)
    return 0


def add_evaluate(sub: argparse._SubParsersAction) -> None:
    """Register ``damage-inspect evaluate``."""
    p = sub.add_parser("evaluate", help="LSTM vs threshold detector on unseen simulated scans")
    p.add_argument("--scans", type=int, default=60, help="random scans in the suite")
    p.add_argument("--seed", type=int, default=0, help="suite seed, 0-79")
    p.add_argument("--out", type=Path, default=None, help="markdown table to write")
    p.add_argument("--model", default="", help="weights (default: the shipped model)")
    p.add_argument("--no-thesis", action="store_true", help="skip the thesis experiments")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--no-stamps", dest="scan_input", action="store_const",
                      const="unstamped", help="detect every scan as a point file in scan "
                      "order is: no line stamps, passes told apart by the point order")
    mode.add_argument("--no-pass-registration", dest="scan_input", action="store_const",
                      const="unregistered", help="detect every scan with its passes left "
                      "where the arm put them (no per-pass registration)")
    p.set_defaults(scan_input="stamped")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.set_defaults(handler=evaluate_command)


def ensemble_command(args: argparse.Namespace) -> int:
    """Average trained models into one file, with a card naming its members."""
    import torch

    from damage_inspection.detect import classifier
    from damage_inspection.learn import training

    if len(args.members) < 2:
        raise ValueError("an ensemble needs at least two member models")
    torch.set_num_threads(max(1, args.threads))
    members, cards = [], []
    for path in args.members:
        model, _ = classifier.load_model(path)
        if isinstance(model, classifier.SliceEnsemble):
            raise ValueError(f"{path}: already an ensemble; give its members")
        card_path = Path(path).with_suffix(".json")
        members.append(model)
        cards.append({"path": str(path),
                      "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest(),
                      "card": (json.loads(card_path.read_text()) if card_path.is_file()
                               else None)})
    ensemble = classifier.SliceEnsemble(members)
    # Validation on the scans no member trained on: those every member held out.
    held = [set(c["card"]["data"]["val_seeds"]) if c["card"] else set() for c in cards]
    common = sorted(set.intersection(*held))
    files = [f for s in common
             if (f := Path(args.cache) / f"scan_{s:07d}.npz").is_file()]
    validation: dict[str, Any] = {}
    if files:
        scans = training.load_dataset(files)
        validation = {"scans": len(files),
                      "ensemble": training.evaluate_scans(ensemble, scans),
                      "members": [training.evaluate_scans(m, scans) for m in members]}
    t_inf = _inference_2000_slices_s(ensemble)
    summary = validation.get("ensemble", {})
    card: dict[str, Any] = {
        **_card_header(),
        "ensemble": "mean of the members' damage probabilities",
        "inputs_profile_channels": ensemble.config.profile_channels,
        "members": cards,
        "validation_scans": ("the scans every member held out: "
                             f"{len(files)} found in {args.cache}"),
        "validation": _finite(summary),
        "validation_members": validation.get("members", []),
        "inference_2000_slices_s": round(t_inf, 4),
    }
    out = Path(args.out)
    _save_with_card(ensemble, out, card)
    print(f"ensemble {out} ({out.stat().st_size / 1e3:.0f} kB) of {len(members)} models; "
          + (f"validation on {len(files)} scans no member trained on: "
             + ", ".join(f"{k} {v:.4f}" for k, v in summary.items()) if files
             else "no held-out scans of every member in the cache: no validation"))
    return 0


def unpack_command(args: argparse.Namespace) -> int:
    """Write an ensemble's members as model files with their cards (to fine-tune one)."""
    from damage_inspection.detect import classifier

    model, _ = classifier.load_model(args.ensemble)
    if not isinstance(model, classifier.SliceEnsemble):
        raise ValueError(f"{args.ensemble}: one model, not an ensemble")
    card_path = Path(args.ensemble).with_suffix(".json")
    cards = (json.loads(card_path.read_text()).get("members", []) if card_path.is_file()
             else [])
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for i, member in enumerate(model.members):
        card = cards[i].get("card") if i < len(cards) else None
        path = out_dir / f"member_{i}.pt"
        if card:
            _save_with_card(member, path, dict(card))
        else:
            classifier.save_model(member, path)
        print(f"member {i}: {path}" + ("" if card else " (no card in the ensemble's)"))
    return 0


def domain_command(args: argparse.Namespace) -> int:
    """Measure the training domain of a model and write it into the card beside it."""
    from damage_inspection.learn import training
    from damage_inspection.learn.evaluation import TRAIN_SEED_BASE

    card_path = Path(args.model).with_suffix(".json")
    if not card_path.is_file():
        raise ValueError(f"{args.model}: no model card beside it ({card_path})")
    card = json.loads(card_path.read_text())
    seeds = [TRAIN_SEED_BASE + i for i in range(args.scans)]
    low = [TRAIN_SEED_BASE + training.LOW_NOISE_SEED_OFFSET + i
           for i in range(args.low_noise_scans)]
    wide = [TRAIN_SEED_BASE + training.WIDE_SEED_OFFSET + i for i in range(args.wide_scans)]
    card["measured_domain"] = training.measured_domain(seeds, low_noise_seeds=low,
                                                       progress=stderr_progress,
                                                       wide_seeds=wide)
    card_path.write_text(json.dumps(card, indent=1) + "\n")
    print(f"card {card_path}: measured domain of {card['measured_domain']['scans']} training "
          f"scans: {json.dumps(card['measured_domain'])}")
    return 0


def add_domain(sub: argparse._SubParsersAction) -> None:
    """Register ``damage-inspect domain``."""
    p = sub.add_parser("domain", help="measure a model's training domain into its card (the "
                       "report warns on scans outside it)")
    p.add_argument("model", type=Path, help="model file (.pt, card beside)")
    p.add_argument("--scans", type=int, default=60, help="training scans to measure")
    p.add_argument("--low-noise-scans", type=int, default=10,
                   help="low-noise training scans to measure")
    p.add_argument("--wide-scans", type=int, default=0,
                   help="widest-domain training scans to measure (training.WIDE_SPEC)")
    p.set_defaults(handler=domain_command)


def add_ensemble(sub: argparse._SubParsersAction) -> None:
    """Register ``damage-inspect ensemble``."""
    from damage_inspection.learn.training import DEFAULT_CACHE

    p = sub.add_parser("ensemble", help="average trained slice-LSTM models into one file")
    p.add_argument("members", nargs="+", type=Path, help="model files (.pt, cards beside)")
    p.add_argument("--out", type=Path, required=True, help="ensemble file (.pt)")
    p.add_argument("--cache", type=Path, default=DEFAULT_CACHE,
                   help="generated-scan cache holding the members' held-out scans")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.set_defaults(handler=ensemble_command)


def add_unpack(sub: argparse._SubParsersAction) -> None:
    """Register ``damage-inspect unpack``."""
    p = sub.add_parser("unpack", help="write an ensemble's members as model files with cards")
    p.add_argument("ensemble", type=Path, help="ensemble file (.pt, card beside)")
    p.add_argument("--out-dir", type=Path, required=True, help="folder for member_N.pt/.json")
    p.set_defaults(handler=unpack_command)
