"""The slice classifier's inputs and architecture record, without torch.

:func:`slice_profiles` and :func:`slice_scalars` turn a deviation map into what the network
reads (``classifier`` explains each input); :class:`ModelConfig` is the architecture stored with
the weights. Both the torch model (``classifier``) and its numpy forward pass (``lstm_numpy``)
read them from here, so a process that only infers need not import torch.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from damage_inspection.detect.slicing import DeviationMap
from damage_inspection.detect.wavelets import FEATURE_NAMES

#: Sectors a slice profile is pooled to.
PROFILE_LEN = 64
#: Channels of a slice profile: max-|.| pooled residual, finite fraction, measured-mean z-score.
PROFILE_CHANNELS = 3
#: Per-slice scalar inputs: the wavelet/deviation features plus two absolute-scale ones.
SCALAR_NAMES: tuple[str, ...] = FEATURE_NAMES + ("log10_map_sigma_10um", "max_abs_dev_10um")
N_SCALARS = len(SCALAR_NAMES)
#: Columns of :data:`FEATURE_NAMES` that are fractions (left as they are, not compressed).
_FRACTION_COLUMNS = tuple(i for i, n in enumerate(FEATURE_NAMES)
                          if n.startswith("frac") or n in ("coverage", "observed_fraction"))
#: File format marker and version of the saved weights.
FORMAT = "damage_inspection.slice_lstm"
FORMAT_VERSION = 1
#: The model shipped in the package.
DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / "slice_lstm.pt"
#: Absolute deviation scale of the absolute-scale inputs, metres.
_ABS_SCALE = 1e-5
#: Least noise scale the inputs are normalised by, metres (the training maps' least
#: ``map_sigma`` was 2.9 um; 1 % of them were below 3.4 um).
SIGMA_FLOOR = 3e-6
#: Columns of :data:`FEATURE_NAMES` proportional to 1 / map_sigma (rescaled to the floor).
_LINEAR_COLUMNS = tuple(i for i, n in enumerate(FEATURE_NAMES)
                        if n.endswith("_dev") or n.startswith(("robust", "row_", "col_")))


class ModelError(ValueError):
    """A model file that is not a slice-LSTM of ours (or cannot be read)."""


def model_file_key(model_path: str | Path = "") -> tuple[Path, tuple[str, int, int]]:
    """The model file (empty: the shipped one) and the key its per-process caches hold it by
    (resolved path, modification time, size: a file replaced in place is loaded again).

    Raises ModelError when there is no such file.
    """
    path = Path(model_path) if str(model_path) else DEFAULT_MODEL
    try:
        st = path.stat()
    except OSError:
        raise ModelError(f"{path}: no such model file") from None
    return path, (str(path.resolve()), st.st_mtime_ns, st.st_size)


# -- features ------------------------------------------------------------------------------


def compress(x: np.ndarray, knee: float = 3.0) -> np.ndarray:
    """Sign-preserving ``knee * log1p(|x| / knee)``: ~x for ``|x| << knee``, logarithmic above."""
    x = np.asarray(x, dtype=np.float32)
    return np.sign(x) * knee * np.log1p(np.abs(x) / knee)


def _raw_scale(dmap: DeviationMap) -> float:
    for s in (dmap.map_sigma, dmap.noise_sigma):
        if math.isfinite(s) and s > 0:
            return float(s)
    return SIGMA_FLOOR


def _map_scale(dmap: DeviationMap) -> float:
    # Never below the least map noise of the training scans: a noiseless map (the thesis's
    # ordered grid) would otherwise make every deviation look like hundreds of sigmas.
    return max(_raw_scale(dmap), SIGMA_FLOOR)


def slice_profiles(dmap: DeviationMap, length: int = PROFILE_LEN,
                   channels: int = PROFILE_CHANNELS) -> np.ndarray:
    """Pooled, normalised deviation profiles of every slice.

    Parameters
    ----------
    dmap : DeviationMap
    length : int
        Sectors around the circle, in [4, dmap.angle_bins].
    channels : int
        2 or 3: the channels below, the first ``channels`` of them.

    Returns
    -------
    (n_slices, channels, length) float32
        Channel 0: ``compress(max-|.| of residual / map_sigma)`` per sector (0 where no bin is
        finite); channel 1: fraction of the sector's bins that are finite; channel 2:
        ``compress(sum(r) / sqrt(n))`` over the sector's ``n`` measured bins (residual in map
        sigmas; 0 where none is measured). Under pure noise channel 2 is a standard normal
        whatever ``n``; a damage of depth ``d`` sigmas covering the sector lifts it to
        ``d sqrt(n)``.
    """
    n, n_ang = dmap.deviation.shape
    if not 4 <= int(length) <= max(n_ang, 4):
        raise ValueError(f"length must be in [4, angle_bins = {n_ang}], got {length}")
    if channels not in (2, 3):
        raise ValueError(f"channels must be 2 or 3, got {channels!r}")
    out = np.zeros((n, int(channels), int(length)), np.float32)
    if n == 0 or n_ang == 0:
        return out
    r = dmap.residual.astype(np.float32) / np.float32(_map_scale(dmap))
    finite = np.isfinite(r)
    r = np.where(finite, r, np.float32(0.0))
    starts = np.round(np.linspace(0, n_ang, int(length) + 1)).astype(np.int64)
    widths = np.diff(starts)
    hi = np.maximum.reduceat(r, starts[:-1], axis=1)
    lo = np.minimum.reduceat(r, starts[:-1], axis=1)
    out[:, 0] = compress(np.where(hi >= -lo, hi, lo))
    out[:, 1] = np.add.reduceat(finite, starts[:-1], axis=1) / widths
    if channels == 3:
        # Interpolated bins repeat their neighbours: only the measured ones are independent.
        measured = finite & np.asarray(dmap.observed, bool)
        total = np.add.reduceat(np.where(measured, r, np.float32(0.0)), starts[:-1], axis=1)
        count = np.add.reduceat(measured, starts[:-1], axis=1).astype(np.float32)
        out[:, 2] = compress(total / np.sqrt(np.maximum(count, np.float32(1.0))))
    return out


def slice_scalars(dmap: DeviationMap, features: np.ndarray) -> np.ndarray:
    """Per-slice scalar inputs (columns :data:`SCALAR_NAMES`).

    Parameters
    ----------
    dmap : DeviationMap
    features : (n_slices, len(FEATURE_NAMES)) array
        :func:`wavelets.slice_features` of ``dmap``.

    Returns
    -------
    (n_slices, N_SCALARS) float32
    """
    features = np.asarray(features, dtype=np.float32)
    n = dmap.n_slices
    if features.shape != (n, len(FEATURE_NAMES)):
        raise ValueError(f"features must have shape ({n}, {len(FEATURE_NAMES)}), "
                         f"got {features.shape}")
    out = np.zeros((n, N_SCALARS), np.float32)
    feats = np.nan_to_num(features, nan=0.0, posinf=1e6, neginf=-1e6)
    # wavelets.slice_features divides by the map noise itself: bring it to the floored scale.
    feats[:, list(_LINEAR_COLUMNS)] *= np.float32(_raw_scale(dmap) / _map_scale(dmap))
    out[:, :len(FEATURE_NAMES)] = compress(feats)
    out[:, list(_FRACTION_COLUMNS)] = feats[:, list(_FRACTION_COLUMNS)]
    sigma = _map_scale(dmap)
    out[:, -2] = math.log10(sigma / _ABS_SCALE)
    out[:, -1] = compress(feats[:, 0] * sigma / _ABS_SCALE)
    return out


# -- architecture --------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelConfig:
    """Architecture hyper-parameters (saved with the weights)."""

    profile_len: int = PROFILE_LEN
    n_scalars: int = N_SCALARS
    #: Profile channels read (:func:`slice_profiles`); 2 for the models before the third.
    profile_channels: int = 2
    conv_channels: int = 16
    hidden: int = 32
    bidirectional: bool = True
    encoder: bool = True
    dropout: float = 0.2
    #: Slices the encoder's convolutions span along z (odd; 1: each slice encoded alone).
    #: Above 1 the encoder is 2-D over (slice, sector): a faint damage's signal lines up
    #: around the circle from one slice to the next, which the per-slice pooling around the
    #: circle would otherwise hide from the LSTMs.
    z_kernel: int = 1

    def validate(self) -> None:
        """Raise ValueError naming the first parameter out of its range."""
        for name, lo, hi in (("profile_len", 4, 4096), ("n_scalars", 0, 1024),
                             ("conv_channels", 1, 512), ("hidden", 1, 1024)):
            value = getattr(self, name)
            if not isinstance(value, int) or not lo <= value <= hi:
                raise ValueError(f"{name} must be an int in [{lo}, {hi}], got {value!r}")
        if self.profile_channels not in (2, 3) or not isinstance(self.profile_channels, int):
            raise ValueError(f"profile_channels must be 2 or 3, got {self.profile_channels!r}")
        if not isinstance(self.z_kernel, int) or self.z_kernel < 1 or self.z_kernel % 2 == 0 \
                or self.z_kernel > 63:
            raise ValueError(f"z_kernel must be an odd int in [1, 63], got {self.z_kernel!r}")
        if not 0.0 <= float(self.dropout) < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")


def ensemble_config(configs: list[ModelConfig]) -> ModelConfig:
    """What an ensemble's inputs must be: the first member's config with the widest member's
    ``profile_channels`` (each member reads its own first channels)."""
    return ModelConfig(**{**asdict(configs[0]),
                          "profile_channels": max(c.profile_channels for c in configs)})
