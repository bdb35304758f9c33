"""A recording as an Adaptive Optics Telemetry (AOT) FITS file, written with ``aotpy``.

AOT is the AO community's exchange format for telemetry; ``aotpy`` writes and
reads it. One recording (:mod:`services.recording`) maps to one SCAO
``aotpy.AOSystem``:

* **WFS** — ``ShackHartmann`` ``"wfs"`` with the N x N subaperture grid
  (``subaperture_mask``: valid subapertures numbered row by row, -1 outside
  the pupil) and, if the recording has ``wfs_slopes``, its ``measurements``
  ``(t, 2, s_v)`` (x then y, nm of phase difference per subaperture, the
  valid subapertures in mask order).
* **Correctors** — ``DeformableMirror`` ``"woofer"`` (n_act actuators),
  ``DeformableMirror`` ``"tweeter"`` (N x N actuators), ``TipTiltMirror``
  ``"tip-tilt"``, each with its stroke (m of phase).
* **Loops** — one ``ControlLoop`` per corrector, fed by the WFS, with the
  frame rate (Hz) and the delay (frames); ``commands`` from ``dm_commands.*``
  (converted to m; AOT's unit for commands). The tweeter loop also carries
  the residual: ``modal_coefficients`` ``(t, 2 M)`` are the real parts then
  the imaginary parts of the M half-plane Fourier modes of ``residual``
  (unnormalised ``rfft2``, :mod:`pfc_core.fourier`; nm), a description is in
  the image's metadata.
* Every time series has its own ``aotpy.Time`` with the bench frame numbers
  (streams may have different gaps); the configuration is the system's
  ``config`` (compact JSON: FITS headers are one-line ASCII); the software version and the recording's path are metadata.

Streams a recording does not have are simply absent from the file.
"""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

__all__ = ["export_aot", "subaperture_mask"]

NM_TO_M = 1e-9


def subaperture_mask(aperture: np.ndarray) -> np.ndarray:
    """AOT subaperture mask: index of each valid subaperture (row-major order), -1 elsewhere."""
    ap = np.asarray(aperture, dtype=bool)
    mask = np.full(ap.shape, -1, dtype=np.int32)
    mask[ap] = np.arange(int(ap.sum()), dtype=np.int32)
    return mask


def export_aot(recording: str | Path, out: str | Path, *, overwrite: bool = False) -> Path:
    """Write ``recording`` as an AOT FITS file ``out``; returns the path.

    Raises
    ------
    services.recording.RecordingError
        If the recording cannot be read.
    FileExistsError
        If ``out`` exists and ``overwrite`` is False.
    """
    import aotpy

    from services.assembly import build_aperture
    from services.recording import open_recording

    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (use --overwrite)")
    rec = open_recording(recording)
    cfg = rec.config()
    n = cfg.system.grid_size
    aperture = build_aperture(cfg)
    mask = subaperture_mask(aperture)
    valid = aperture.astype(bool)
    rate = float(cfg.system.frame_rate_hz)
    delay = float(cfg.system.delay_frames)

    def time_of(stream: str, uid: str):
        return aotpy.Time(uid=uid, frame_numbers=[float(f) for f in rec.frames[stream]])

    source = aotpy.NaturalGuideStar(uid="bench source")
    telescope = aotpy.MainTelescope(uid="bench")
    wfs = aotpy.ShackHartmann(
        uid="wfs", source=source, n_valid_subapertures=int(valid.sum()),
        subaperture_mask=aotpy.Image("wfs subaperture mask", mask),
    )
    if "wfs_slopes" in rec.data:
        slopes = rec.data["wfs_slopes"]  # (t, 2, N, N)
        wfs.measurements = aotpy.Image("wfs measurements", np.ascontiguousarray(slopes[:, :, valid], dtype=np.float32),
                                       unit="nm", time=time_of("wfs_slopes", "wfs_slopes frames"))
    dm = cfg.bench.dm
    n_woofer = int(dm.woofer.actuators_across) ** 2
    woofer = aotpy.DeformableMirror(uid="woofer", telescope=telescope, n_valid_actuators=n_woofer,
                                    stroke=dm.woofer.stroke_nm * NM_TO_M)
    tweeter = aotpy.DeformableMirror(uid="tweeter", telescope=telescope, n_valid_actuators=n * n,
                                     stroke=dm.tweeter.stroke_nm * NM_TO_M)
    tip_tilt = aotpy.TipTiltMirror(uid="tip-tilt", telescope=telescope)
    loops = []
    for corrector, stream in ((woofer, "dm_commands.woofer"), (tweeter, "dm_commands.tweeter"),
                              (tip_tilt, "dm_commands.tip_tilt")):
        loop = aotpy.ControlLoop(uid=f"{corrector.uid} loop", commanded_corrector=corrector, input_sensor=wfs,
                                 framerate=rate, delay=delay)
        if stream in rec.data:
            cmd = rec.data[stream].reshape(rec.data[stream].shape[0], -1) * NM_TO_M
            loop.commands = aotpy.Image(f"{corrector.uid} commands", cmd.astype(np.float32), unit="m",
                                        time=time_of(stream, f"{stream} frames"))
        loops.append(loop)
    if "residual" in rec.data:
        res = rec.data["residual"]  # (t, N, N//2+1) complex half-plane modes
        flat = res.reshape(res.shape[0], -1)
        coeffs = np.concatenate([flat.real, flat.imag], axis=1).astype(np.float32)
        loops[1].modal_coefficients = aotpy.Image(
            "residual modes", coeffs, unit="nm", time=time_of("residual", "residual frames"),
            metadata=[aotpy.Metadatum("LAYOUT", f"re then im of {n}x{n // 2 + 1} rfft2 half-plane modes [l, k]",
                                      "pfc-rtc residual")],
        )
    system = aotpy.AOSystem(
        # FITS headers hold printable ASCII on one line: the validated configuration as compact JSON
        ao_mode="SCAO", name="PFC-RTC bench", config=json.dumps(cfg.model_dump(mode="json"), separators=(",", ":")),
        date_beginning=datetime.fromtimestamp(rec.created_unix, tz=timezone.utc).replace(tzinfo=None),
        main_telescope=telescope, sources=[source], wavefront_sensors=[wfs],
        wavefront_correctors=[woofer, tweeter, tip_tilt], loops=loops,
        metadata=[aotpy.Metadatum("PFCSOFT", rec.software_version[:60], "software that recorded the data"),
                  aotpy.Metadatum("PFCREC", Path(recording).name[:60], "source pfc recording")],
    )
    system.write_to_file(out, file_type="fits", overwrite=overwrite)
    return out
