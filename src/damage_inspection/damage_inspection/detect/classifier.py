"""Slice-sequence LSTM classifier: features, model, load/save and :func:`classify_slices`.

Thesis 6.2.4 classified slices with a sequence-to-sequence LSTM (two LSTM layers, each followed
by dropout 0.2, a fully connected layer, softmax over {good, damaged}). This module keeps that
shape and adds two things that measurably help (docs/MODEL.md has the numbers): the LSTMs are
bidirectional (a slice's label depends on the slices on both sides of it), and the profiles
first go through a small convolutional encoder followed by a max and mean pool around the circle
(so the encoding does not depend on where around the axis the damage sits). The shipped model's
encoder is 2-D over (slice, sector), 25 slices deep (``ModelConfig.z_kernel = 9``): a faint
damage is a weak signal at the same angle in slice after slice, which an encoder of one slice
at a time pools away before the LSTMs could add it up. ``z_kernel = 1`` is that per-slice
encoder (a circular 1-D convolution around each slice), the one of models before it. The
shipped file is a :class:`SliceEnsemble` of two such models, one reading two profile channels
and one three, whose probabilities are averaged: they err on different slices.

Inputs per slice (all noise-normalised, so that a model trained on one radius, noise or density
applies to another):

- **profile** ``(PROFILE_CHANNELS, PROFILE_LEN)``: the slice's residual row (``dmap.residual``:
  deviation minus the robust background) divided by ``dmap.map_sigma``, pooled to
  ``PROFILE_LEN`` equal sectors around the circle by sign-preserving max-|.| (a dent of one bin
  survives any pooling), NaN taken as 0, then compressed by :func:`compress` (linear to ~3
  sigma, logarithmic beyond, so a 2 mm flat at 5 um noise does not saturate the network);
  channel 1 is the fraction of each sector's bins that are finite (the mask: unseen sectors are
  not "flat"); channel 2 is the sector's measured bins summed and divided by the square root of
  their count, compressed: the sector's mean deviation in units of its own noise. A damage too
  faint for any one bin to stand out shifts the mean of all the bins it covers, while the
  maximum of a sector is its noisiest bin; models before it read channels 0-1 only
  (``ModelConfig.profile_channels = 2``).
- **scalars** ``(N_SCALARS,)``: :data:`wavelets.FEATURE_NAMES` (the sigma-normalised ones
  compressed, the fractions as they are), then two absolute-scale numbers:
  ``log10(map_sigma / 10 um)`` and the slice's ``compress(max|r| / 10 um)``: the arm's
  volumetric error (about 40 um) makes a 5-sigma deviation at 5 um noise less certain than the
  same sigma count at 50 um, and only an absolute scale lets the network learn that.

Weights are a plain ``state_dict`` plus metadata in one ``torch.save`` file that loads with
``torch.load(path, weights_only=True)`` (no code is ever unpickled); anything else is refused
with :class:`ModelError`.
"""

from __future__ import annotations

import threading
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from damage_inspection.detect.slice_inputs import (  # noqa: F401 - the classifier's public names
    DEFAULT_MODEL,
    FORMAT,
    FORMAT_VERSION,
    N_SCALARS,
    PROFILE_CHANNELS,
    PROFILE_LEN,
    SCALAR_NAMES,
    SIGMA_FLOOR,
    ModelConfig,
    ModelError,
    compress,
    ensemble_config,
    model_file_key,
    slice_profiles,
    slice_scalars,
)
from damage_inspection.detect.slicing import DeviationMap

# -- model ---------------------------------------------------------------------------------


class SliceLSTM(nn.Module):
    """Profile encoder, two (bi)LSTM layers each followed by dropout, a linear layer.

    ``forward(profile (B, T, C, P), scalars (B, T, S)) -> logits (B, T, 2)``, ``C`` =
    ``config.profile_channels``; softmax of the
    logits gives P(good), P(damaged) per slice.
    """

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = config or ModelConfig()
        self.config.validate()
        c = self.config
        if c.encoder and c.z_kernel > 1:
            self.conv = _SliceSectorEncoder(c.conv_channels, c.z_kernel, c.profile_channels)
            enc = 2 * c.conv_channels + c.n_scalars
        elif c.encoder:
            self.conv = nn.Sequential(
                nn.Conv1d(c.profile_channels, c.conv_channels, 5, padding=2,
                          padding_mode="circular"),
                nn.ReLU(),
                nn.Conv1d(c.conv_channels, c.conv_channels, 5, padding=2,
                          padding_mode="circular"),
                nn.ReLU(),
            )
            enc = 2 * c.conv_channels + c.n_scalars
        else:
            enc = c.profile_channels * c.profile_len + c.n_scalars
        dirs = 2 if c.bidirectional else 1
        self.lstm1 = nn.LSTM(enc, c.hidden, batch_first=True, bidirectional=c.bidirectional)
        self.drop1 = nn.Dropout(c.dropout)
        self.lstm2 = nn.LSTM(dirs * c.hidden, c.hidden, batch_first=True,
                             bidirectional=c.bidirectional)
        self.drop2 = nn.Dropout(c.dropout)
        self.fc = nn.Linear(dirs * c.hidden, 2)

    def forward(self, profile: torch.Tensor, scalars: torch.Tensor) -> torch.Tensor:
        b, t = profile.shape[:2]
        if self.config.encoder and self.config.z_kernel > 1:
            enc = self.conv(profile)
        elif self.config.encoder:
            h = self.conv(profile.reshape(b * t, self.config.profile_channels, -1))
            enc = torch.cat([h.amax(dim=2), h.mean(dim=2)], dim=1).reshape(b, t, -1)
        else:
            enc = profile.reshape(b, t, -1)
        x = torch.cat([enc, scalars], dim=2)
        x = self.drop1(self.lstm1(x)[0])
        x = self.drop2(self.lstm2(x)[0])
        return self.fc(x)


class _SliceSectorEncoder(nn.Module):
    """Two 2-D convolutions over (slice, sector), then max and mean pool around the circle.

    ``(B, T, K, P) -> (B, T, 2 C)`` (``K`` profile channels). Circular in angle, zero-padded
    along z (beyond the part's ends there is no surface); the second layer is dilated 2x along
    z, so the encoding of a slice sees ``3 (z_kernel - 1) + 1`` slices.
    """

    def __init__(self, channels: int, z_kernel: int, in_channels: int = 2) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, channels, (z_kernel, 5),
                               padding=(z_kernel // 2, 0))
        self.conv2 = nn.Conv2d(channels, channels, (z_kernel, 5),
                               padding=(z_kernel // 2 * 2, 0), dilation=(2, 1))

    def forward(self, profile: torch.Tensor) -> torch.Tensor:
        x = profile.permute(0, 2, 1, 3)  # (B, K, T, P)
        x = torch.relu(self.conv1(nn.functional.pad(x, (2, 2, 0, 0), mode="circular")))
        x = torch.relu(self.conv2(nn.functional.pad(x, (2, 2, 0, 0), mode="circular")))
        pooled = torch.cat([x.amax(dim=3), x.mean(dim=3)], dim=1)  # (B, 2C, T)
        return pooled.permute(0, 2, 1)


class SliceEnsemble(nn.Module):
    """Several :class:`SliceLSTM` whose damage probabilities are averaged.

    ``forward`` takes the profiles with the channels of its widest member (each member reads
    its own first ``profile_channels``) and returns ``log`` of the mean probabilities, so that
    a softmax of its output is that mean, as for one model. ``config`` is the first member's
    with the widest member's ``profile_channels``: what the inputs must be.
    """

    def __init__(self, members: list[SliceLSTM]) -> None:
        super().__init__()
        if not members:
            raise ValueError("an ensemble needs at least one member")
        first = members[0].config
        for m in members[1:]:
            if (m.config.profile_len, m.config.n_scalars) != (first.profile_len,
                                                              first.n_scalars):
                raise ValueError("ensemble members must read the same profile length and "
                                 "scalars")
        self.members = nn.ModuleList(members)
        self.config = ensemble_config([m.config for m in members])

    def forward(self, profile: torch.Tensor, scalars: torch.Tensor) -> torch.Tensor:
        probs = torch.stack([
            torch.softmax(m(profile[:, :, :m.config.profile_channels], scalars), dim=-1)
            for m in self.members]).mean(dim=0)
        return torch.log(probs.clamp_min(1e-12))


# -- save / load ---------------------------------------------------------------------------


def save_model(model: SliceLSTM | SliceEnsemble, path: str | Path,
               metadata: dict[str, Any] | None = None) -> Path:
    """Write ``model`` as plain state_dicts plus metadata (loads with ``weights_only=True``).

    An ensemble is stored as its members' configs and state_dicts (``members``).
    ``metadata`` must hold only str, int, float, bool, None, lists and dicts of those.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    def one(m: SliceLSTM) -> dict[str, Any]:
        return {"config": asdict(m.config),
                "state_dict": {k: v.detach().cpu().clone() for k, v in m.state_dict().items()}}

    blob: dict[str, Any] = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "scalar_names": list(SCALAR_NAMES),
        "metadata": dict(metadata or {}),
    }
    if isinstance(model, SliceEnsemble):
        blob["members"] = [one(m) for m in model.members]
    else:
        blob.update(one(model))
    torch.save(blob, path)
    write_numpy_companion(model, path)
    return path


def write_numpy_companion(model: SliceLSTM | SliceEnsemble, path: str | Path) -> Path:
    """Write the arrays of ``model``, saved at ``path``, beside it as ``NAME.npz``, for the
    torch-free forward pass (:mod:`lstm_numpy`), stamped with the ``.pt``'s SHA-256."""
    from damage_inspection.detect.lstm_numpy import write_companion

    members = model.members if isinstance(model, SliceEnsemble) else [model]
    return write_companion([(asdict(m.config), {k: v.detach().cpu().numpy() for k, v in
                                                m.state_dict().items()}) for m in members],
                           path)  # fmt: skip


def load_model(path: str | Path) -> tuple[SliceLSTM | SliceEnsemble, dict[str, Any]]:
    """Load a model (or an ensemble) written by :func:`save_model`, in eval mode.

    Raises
    ------
    ModelError
        Naming the file: missing, unreadable, not a weights-only file (a pickle that would run
        code is refused without running it), not our format, wrong keys or shapes.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such model file")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for foreign or corrupt files
        raise ModelError(f"{path}: not a slice-LSTM weights file "
                         f"({type(exc).__name__}: {_first_line(exc)})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ModelError(f"{path}: not a slice-LSTM weights file (no '{FORMAT}' marker)")
    if blob.get("version") != FORMAT_VERSION:
        raise ModelError(f"{path}: format version {blob.get('version')!r}, this code reads "
                         f"{FORMAT_VERSION}")
    if list(blob.get("scalar_names", [])) != list(SCALAR_NAMES):
        raise ModelError(f"{path}: trained on other features {blob.get('scalar_names')!r}")
    try:
        if "members" in blob:
            if not isinstance(blob["members"], list) or not blob["members"]:
                raise ValueError("members is not a non-empty list")
            model: SliceLSTM | SliceEnsemble = SliceEnsemble(
                [_one_model(m) for m in blob["members"]])
        else:
            model = _one_model(blob)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ModelError(f"{path}: weights do not fit the slice-LSTM "
                         f"({type(exc).__name__}: {_first_line(exc)})") from None
    model.eval()
    meta = blob.get("metadata", {})
    return model, meta if isinstance(meta, dict) else {}


def _one_model(entry: dict[str, Any]) -> SliceLSTM:
    """A SliceLSTM from a stored ``{"config", "state_dict"}``; raises on anything else."""
    if not isinstance(entry, dict):
        raise TypeError("a model entry is not a dict")
    config = ModelConfig(**entry["config"])
    config.validate()
    model = SliceLSTM(config)
    state = entry["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor)
                                              for v in state.values()):
        raise ValueError("state_dict is not a dict of tensors")
    model.load_state_dict(state, strict=True)
    return model


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0][:300] if lines else "no message"


_CACHE: dict[tuple[str, int, int], SliceLSTM | SliceEnsemble] = {}
_CACHE_LOCK = threading.Lock()


def is_cached(model_path: str | Path = "") -> bool:
    """Whether :func:`cached_model` has this model loaded already."""
    try:
        key = model_file_key(model_path)[1]
    except ModelError:
        return False
    with _CACHE_LOCK:
        return key in _CACHE


def cached_model(model_path: str | Path = "") -> SliceLSTM | SliceEnsemble:
    """The model at ``model_path`` (empty: the shipped one), loaded once per process."""
    path, key = model_file_key(model_path)
    with _CACHE_LOCK:
        if key not in _CACHE:
            _CACHE[key] = load_model(path)[0]
        return _CACHE[key]


# -- inference -----------------------------------------------------------------------------


def predict(model: SliceLSTM | SliceEnsemble, profiles: np.ndarray, scalars: np.ndarray
            ) -> np.ndarray:
    """P(damaged) per slice of one part: ``(T, C, P)``, ``(T, S)`` -> ``(T,)`` float32."""
    if profiles.shape[0] == 0:
        return np.zeros(0, np.float32)
    with torch.inference_mode():
        logits = model(torch.from_numpy(np.ascontiguousarray(profiles, np.float32))[None],
                       torch.from_numpy(np.ascontiguousarray(scalars, np.float32))[None])
        return torch.softmax(logits[0], dim=1)[:, 1].numpy().astype(np.float32)


def classify_slices(dmap: DeviationMap, features: np.ndarray, model_path: str | Path = ""
                    ) -> np.ndarray:
    """Damage probability of every slice of ``dmap`` (the pipeline's classify hook).

    Parameters
    ----------
    dmap : DeviationMap
    features : (n_slices, len(FEATURE_NAMES)) array
        :func:`wavelets.slice_features` of ``dmap``.
    model_path : str or Path
        Weights file; empty: the model shipped in the package (cached per process).

    Returns
    -------
    (n_slices,) float32 in [0, 1]; zeros for an empty map.

    Raises
    ------
    ModelError
        When the weights file is missing or not ours.
    """
    model = cached_model(model_path)
    n = dmap.n_slices
    if n == 0 or not dmap:
        return np.zeros(n, np.float32)
    return predict(model, slice_profiles(dmap, model.config.profile_len,
                                         model.config.profile_channels),
                   slice_scalars(dmap, features))

