"""The slice classifier's forward pass in numpy: the same numbers as torch, without torch.

Importing torch costs about 1.5 s and loading the weights 0.3 s, more than the whole LSTM path
then takes. Inference needs neither: :func:`classify_slices` runs the network of
``classifier.SliceLSTM`` / ``SliceEnsemble`` (2-D or 1-D circular convolutional encoder, two
bidirectional LSTM layers, a linear layer, softmax; an ensemble averages its members'
probabilities) from a weights file of plain arrays, ``NAME.npz`` beside ``NAME.pt``, that
``classifier.save_model`` writes with the SHA-256 of the ``.pt`` it mirrors. A companion that
does not match its ``.pt`` (retrained, replaced) is ignored and torch runs the ``.pt``, so the
two can never disagree silently. ``tests/test_lstm_numpy.py`` holds the two paths equal.
"""

from __future__ import annotations

import hashlib
import json
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

from damage_inspection.detect.slice_inputs import (
    FORMAT,
    FORMAT_VERSION,
    SCALAR_NAMES,
    ModelConfig,
    ModelError,
    ensemble_config,
    model_file_key,
    slice_profiles,
    slice_scalars,
)
from damage_inspection.detect.slicing import DeviationMap

__all__ = ["NumpySliceModel", "classify_slices", "companion_path", "load_numpy_model",
           "numpy_model_for", "write_companion"]

_F = np.float32


def companion_path(pt_path: str | Path) -> Path:
    """Where the numpy weights of a ``.pt`` file live: the same name, ``.npz``."""
    return Path(pt_path).with_suffix(".npz")


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes, hex."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return _F(0.5) * (np.tanh(_F(0.5) * x) + _F(1.0))


class _Member:
    """One SliceLSTM as arrays (the names of its torch ``state_dict``)."""

    def __init__(self, config: ModelConfig, weights: dict[str, np.ndarray]) -> None:
        config.validate()
        self.config = config
        self.w = {k: np.ascontiguousarray(v, _F) for k, v in weights.items()}
        dirs = 2 if config.bidirectional else 1
        for layer in ("lstm1", "lstm2"):
            for suffix in ("", "_reverse")[:dirs]:
                for name in ("weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0"):
                    if f"{layer}.{name}{suffix}" not in self.w:
                        raise ValueError(f"missing weights {layer}.{name}{suffix}")
        if "fc.weight" not in self.w or "fc.bias" not in self.w:
            raise ValueError("missing weights fc.weight / fc.bias")

    # -- encoder ---------------------------------------------------------------------------

    @staticmethod
    def _conv2d(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, pad_z: int,
                dilation_z: int) -> np.ndarray:  # fmt: skip
        """Conv2d over (slice, sector) of ``x (K, T, P)``: zero padding along z, circular (2
        sectors) around the circle, kernel ``(kz, 5)``; returns ``(C, T, P)``."""
        k, t, p = x.shape
        kz, kp = weight.shape[2], weight.shape[3]
        padded = np.zeros((k, t + 2 * pad_z, p + kp - 1), _F)
        half = (kp - 1) // 2
        padded[:, pad_z:pad_z + t, half:half + p] = x
        padded[:, pad_z:pad_z + t, :half] = x[:, :, p - half:]
        padded[:, pad_z:pad_z + t, half + p:] = x[:, :, :half]
        c_out = weight.shape[0]
        out = np.empty((c_out, t * p), _F)
        out[:] = bias[:, None]
        for dz in range(kz):
            rows = padded[:, dz * dilation_z:dz * dilation_z + t]
            # One matrix product a kernel row: the kp shifted copies side by side (im2col).
            cols = np.stack([rows[:, :, dp:dp + p] for dp in range(kp)], axis=1)
            out += weight[:, :, dz, :].reshape(c_out, k * kp) @ cols.reshape(k * kp, t * p)
        return out.reshape(c_out, t, p)

    @staticmethod
    def _conv1d(x: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
        """Circular Conv1d (kernel 5, padding 2) of ``x (T, K, P)``; returns ``(T, C, P)``."""
        kp = weight.shape[2]
        half = (kp - 1) // 2
        padded = np.concatenate([x[:, :, -half:], x, x[:, :, :half]], axis=2)
        p = x.shape[2]
        out = np.empty((x.shape[0], weight.shape[0], p), _F)
        out[:] = bias[None, :, None]
        for dp in range(kp):
            out += np.einsum("ck,tkp->tcp", weight[:, :, dp], padded[:, :, dp:dp + p],
                             optimize=True)  # fmt: skip
        return out

    def _encode(self, profile: np.ndarray) -> np.ndarray:
        """``(T, K, P)`` profiles -> ``(T, features)`` per-slice encodings."""
        c, w = self.config, self.w
        if c.encoder and c.z_kernel > 1:
            x = profile.transpose(1, 0, 2)  # (K, T, P)
            x = np.maximum(self._conv2d(x, w["conv.conv1.weight"], w["conv.conv1.bias"],
                                        c.z_kernel // 2, 1), _F(0))  # fmt: skip
            x = np.maximum(self._conv2d(x, w["conv.conv2.weight"], w["conv.conv2.bias"],
                                        c.z_kernel // 2 * 2, 2), _F(0))  # fmt: skip
            return np.concatenate([x.max(axis=2), x.mean(axis=2, dtype=_F)], axis=0).T
        if c.encoder:
            h = np.maximum(self._conv1d(profile, w["conv.0.weight"], w["conv.0.bias"]), _F(0))
            h = np.maximum(self._conv1d(h, w["conv.2.weight"], w["conv.2.bias"]), _F(0))
            return np.concatenate([h.max(axis=2), h.mean(axis=2, dtype=_F)], axis=1)
        return profile.reshape(profile.shape[0], -1)

    # -- LSTMs -----------------------------------------------------------------------------

    def lstm_jobs(self, x: np.ndarray, layer: str) -> list[tuple[np.ndarray, np.ndarray, bool]]:
        """The directions of one LSTM layer over ``x (T, in)``: (input gates ``(T, 4H)``,
        recurrent weights ``(H, 4H)``, reversed) each, for :func:`run_lstms`."""
        jobs = []
        for suffix in ("", "_reverse")[:2 if self.config.bidirectional else 1]:
            w_ih = self.w[f"{layer}.weight_ih_l0{suffix}"]
            bias = self.w[f"{layer}.bias_ih_l0{suffix}"] + self.w[f"{layer}.bias_hh_l0{suffix}"]
            jobs.append((x @ w_ih.T + bias, np.ascontiguousarray(
                self.w[f"{layer}.weight_hh_l0{suffix}"].T), suffix == "_reverse"))
        return jobs

    def encode(self, profile: np.ndarray, scalars: np.ndarray) -> np.ndarray:
        """The first LSTM layer's input: encodings and scalars, ``(T, features)``."""
        return np.concatenate([self._encode(profile[:, :self.config.profile_channels]),
                               scalars], axis=1).astype(_F)  # fmt: skip

    def head(self, x: np.ndarray) -> np.ndarray:
        """Softmax over {good, damaged} of the last LSTM layer's output, ``(T, 2)``."""
        logits = x @ self.w["fc.weight"].T + self.w["fc.bias"]
        logits = logits - logits.max(axis=1, keepdims=True)
        e = np.exp(logits)
        return e / e.sum(axis=1, keepdims=True)

def run_lstms(jobs: list[tuple[np.ndarray, np.ndarray, bool]]) -> list[np.ndarray]:
    """Run LSTM directions of one hidden size side by side, one time step for all at once.

    Each job is (input gates ``x W_ih^T + b_ih + b_hh`` of shape ``(T, 4H)``, ``W_hh^T`` of
    shape ``(H, 4H)``, reversed); returns each job's hidden states ``(T, H)`` in time order.
    Gates in torch's order i, f, g, o: ``c = f c + i g``, ``h = o tanh(c)``.
    """
    gates_x = np.stack([g[::-1] if rev else g for g, _, rev in jobs])  # (K, T, 4H)
    w_hh = np.stack([w for _, w, _ in jobs])  # (K, H, 4H)
    k, t_len, four_h = gates_x.shape
    hidden = four_h // 4
    h = np.zeros((k, 1, hidden), _F)
    cell = np.zeros((k, hidden), _F)
    out = np.empty((k, t_len, hidden), _F)
    for t in range(t_len):
        g = gates_x[:, t] + np.matmul(h, w_hh)[:, 0]
        s = _sigmoid(g)
        cand = np.tanh(g[:, 2 * hidden:3 * hidden])
        cell = s[:, hidden:2 * hidden] * cell + s[:, :hidden] * cand
        h_t = s[:, 3 * hidden:] * np.tanh(cell)
        out[:, t] = h_t
        h = h_t[:, None, :]
    return [out[j, ::-1] if rev else out[j] for j, (_, _, rev) in enumerate(jobs)]


def _lstm_layer(members: list[_Member], inputs: list[np.ndarray], layer: str) -> list[np.ndarray]:
    """One LSTM layer of every member, their directions side by side where the hidden sizes
    agree; each member's output ``(T, dirs H)``."""
    jobs = [m.lstm_jobs(x, layer) for m, x in zip(members, inputs, strict=True)]
    sizes = {w.shape[0] for js in jobs for _, w, _ in js}
    flat = [j for js in jobs for j in js]
    done = run_lstms(flat) if len(sizes) == 1 else [run_lstms([j])[0] for j in flat]
    out, at = [], 0
    for js in jobs:
        out.append(np.concatenate(done[at:at + len(js)], axis=1))
        at += len(js)
    return out


class NumpySliceModel:
    """A SliceLSTM or an ensemble of them, evaluated in numpy (float32, as torch on a CPU)."""

    def __init__(self, members: list[tuple[ModelConfig, dict[str, np.ndarray]]]) -> None:
        if not members:
            raise ValueError("a model needs at least one member")
        self.members = [_Member(c, w) for c, w in members]
        self.config = ensemble_config([m.config for m in self.members])

    def predict(self, profiles: np.ndarray, scalars: np.ndarray) -> np.ndarray:
        """P(damaged) per slice: ``(T, C, P)``, ``(T, S)`` -> ``(T,)`` float32 (as
        ``classifier.predict``)."""
        if profiles.shape[0] == 0:
            return np.zeros(0, _F)
        profiles = np.ascontiguousarray(profiles, _F)
        scalars = np.ascontiguousarray(scalars, _F)
        x = [m.encode(profiles, scalars) for m in self.members]
        x = _lstm_layer(self.members, _lstm_layer(self.members, x, "lstm1"), "lstm2")
        probs = [m.head(h) for m, h in zip(self.members, x, strict=True)]
        if len(probs) == 1:
            return probs[0][:, 1].astype(_F)
        # SliceEnsemble: softmax(log(max(mean, 1e-12))), i.e. the clamped mean renormalised.
        mean = np.maximum(np.mean(probs, axis=0), _F(1e-12))
        return (mean[:, 1] / mean.sum(axis=1)).astype(_F)


def write_companion(members: list[tuple[dict[str, Any], dict[str, np.ndarray]]],
                    pt_path: str | Path) -> Path:  # fmt: skip
    """Write the numpy weights of the model saved at ``pt_path`` beside it (``.npz``):
    each member's config and arrays, and the SHA-256 of the ``.pt`` they mirror."""
    arrays: dict[str, np.ndarray] = {}
    for k, (_, weights) in enumerate(members):
        for name, value in weights.items():
            arrays[f"m{k}/{name}"] = np.asarray(value, _F)
    header = {"format": FORMAT, "version": FORMAT_VERSION, "scalar_names": list(SCALAR_NAMES),
              "pt_sha256": file_sha256(pt_path), "configs": [c for c, _ in members]}
    path = companion_path(pt_path)
    with path.open("wb") as out:
        np.savez(out, header=np.array(json.dumps(header)), **arrays)
    return path


def load_numpy_model(npz_path: str | Path, pt_sha256: str | None = None) -> NumpySliceModel:
    """The numpy model of a companion file; ``pt_sha256``: refuse it unless it mirrors the
    ``.pt`` of that hash.

    Raises
    ------
    ModelError
        Naming the file: unreadable, not ours, of another ``.pt``, weights that do not fit.
    """
    path = Path(npz_path)
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(str(data["header"]))
            arrays = {k: data[k] for k in data.files if k != "header"}
    except (OSError, ValueError, KeyError) as exc:
        raise ModelError(f"{path}: not a numpy slice-LSTM weights file ({exc})") from None
    if header.get("format") != FORMAT or header.get("version") != FORMAT_VERSION:
        raise ModelError(f"{path}: not a numpy slice-LSTM weights file of format "
                         f"{FORMAT} {FORMAT_VERSION}")  # fmt: skip
    if list(header.get("scalar_names", [])) != list(SCALAR_NAMES):
        raise ModelError(f"{path}: trained on other features")
    if pt_sha256 is not None and header.get("pt_sha256") != pt_sha256:
        raise ModelError(f"{path}: mirrors another .pt file than the one beside it")
    members = []
    try:
        for k, config in enumerate(header["configs"]):
            prefix = f"m{k}/"
            members.append((ModelConfig(**config), {n[len(prefix):]: v for n, v in
                                                     arrays.items() if n.startswith(prefix)}))
        return NumpySliceModel(members)
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelError(f"{path}: weights do not fit the slice-LSTM ({exc})") from None


_CACHE: dict[tuple[str, int, int], NumpySliceModel | None] = {}
_CACHE_LOCK = threading.Lock()


def numpy_model_for(model_path: str | Path = "") -> NumpySliceModel | None:
    """The numpy model mirroring the ``.pt`` at ``model_path`` (empty: the shipped one), once
    per process; None when there is no companion or it does not mirror that ``.pt``."""
    path, key = model_file_key(model_path)
    with _CACHE_LOCK:
        if key not in _CACHE:
            npz = companion_path(path)
            model = None
            if npz.is_file():
                try:
                    model = load_numpy_model(npz, file_sha256(path))
                except ModelError:
                    model = None  # torch runs the .pt itself
            _CACHE[key] = model
        return _CACHE[key]


def classify_slices(dmap: DeviationMap, features: np.ndarray, model_path: str | Path = ""
                    ) -> np.ndarray:
    """``classifier.classify_slices`` by numpy where the model has a matching companion and
    torch has not loaded it already, else by torch. Same arguments, result and errors."""
    # A process that loaded the torch model (a node preloads it: warm, torch is ~0.1 s faster
    # a scan than this pass) keeps using it; a one-shot process never pays torch's import.
    torch_side = sys.modules.get("damage_inspection.detect.classifier")
    model = None
    if torch_side is None or not torch_side.is_cached(model_path):
        model = numpy_model_for(model_path)
    if model is None:
        from damage_inspection.detect import classifier

        return classifier.classify_slices(dmap, features, model_path)
    n = dmap.n_slices
    if n == 0 or not dmap:
        return np.zeros(n, _F)
    return model.predict(slice_profiles(dmap, model.config.profile_len,
                                        model.config.profile_channels),
                         slice_scalars(dmap, features))
