"""The interaction-model file of ``pfc calibrate``: an ``.npz`` of :meth:`InteractionModel.to_dict`.

One file per system: its arrays (woofer slopes per actuator, the tweeter kernel, the tip/tilt
maps, the aperture) and its metadata (grid size, actuators, delay, version, creation time, the
poke plan, the error estimate, and the fingerprint of the configuration it was measured on,
with the fields hashed so that a mismatch names them). Written without pickles: every field is
a plain array or a string. :func:`services.assembly.load_interaction_model` reads it for a
configuration and refuses one made for another system.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pfc_core.calibration import CalibrationError, InteractionModel

__all__ = ["save_interaction_model", "read_interaction_model"]


def save_interaction_model(path, model: InteractionModel) -> Path:
    """Write ``model`` to ``path`` (``.npz`` appended if missing), atomically; returns the path written."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    d = model.validate().to_dict()
    arrays = {k: (np.asarray(v) if not isinstance(v, str) else np.array(v)) for k, v in d.items()}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)  # a loop reading the file never sees half of it
    return path


def read_interaction_model(path) -> InteractionModel:
    """Read an interaction-model file; :class:`CalibrationError` (naming the file) if it is not one."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise CalibrationError(f"calibration file {path} does not exist (write it with `pfc calibrate --out`)") from None
    except (OSError, ValueError) as exc:
        raise CalibrationError(f"calibration file {path} is not an interaction model: {exc}") from None
    try:
        return InteractionModel.from_dict({k: (v.item() if v.ndim == 0 and v.dtype.kind in "USO" else v)
                                           for k, v in d.items()})
    except CalibrationError as exc:
        raise CalibrationError(f"calibration file {path}: {exc}") from None
