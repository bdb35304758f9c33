"""pfc_core/fourier.py is the one owner of the frozen-flow conventions.

The frozen-flow frequency ``-(k vx + l vy) / N``, the per-frame rotation
``exp(+-2 i pi f)`` that makes a layer's alpha, and the private FFT binding are
written once, in :mod:`pfc_core.fourier`; every other module of the source tree
(pfc_core, bench_sim, services) calls it. This test greps the tree and names the
line that restates one of them. Tests and benchmarks are not scanned: they write
the formulas out on purpose, to pin the convention independently.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCANNED = ("pfc_core", "bench_sim", "services")
OWNER = ROOT / "pfc_core" / "fourier.py"

_MODE = r"\b(?:k|l|kk|ll|k0|l0|kx|ky|fx|fy|fxx|fyy)\b(?:\[[^\]\n]*\])?"  # a mode number or spatial frequency
_VELOCITY = r"(?:\bv[xy]\b|\bv\[[01]\]|\b\w*(?:vel|wind)\w*\[[01]\])"  # a velocity component
_TWO_PI_I = r"(?:2(?:\.0)?j\s*\*\s*(?:np\.|math\.)?pi|1j\s*\*\s*2(?:\.0)?\s*\*\s*(?:np\.|math\.)?pi|" \
            r"2(?:\.0)?\s*\*\s*(?:np\.|math\.)?pi\s*\*\s*1j)"

_ROTATION = "2 pi i rotation built by hand"
_FORMULA = "frozen-flow formula restated"

#: pattern -> what it catches (each was in the tree once, outside fourier.py)
PATTERNS = {
    # `-(k * v[0] + l * v[1]) / n`, `fx[None] * v[0]`, `vx * k`: a mode number times a velocity
    "frozen-flow frequency written out": re.compile(
        rf"{_MODE}\s*\*\s*\(?\s*-?\s*{_VELOCITY}|{_VELOCITY}\s*\*\s*\(?\s*{_MODE}"),
    # `-6 * wind[0] / n`, `-k * 0.25 / n`: a mode number times a velocity (or a literal one) over N
    "frozen-flow frequency hard-coded": re.compile(
        r"\b(?:k|l|\d+)\s*\*\s*(?:\d*\.\d+|\w*(?:wind|vel)\w*\[[01]\])\s*/\s*n\b"),
    # `-(k vx + l vy)/N` in a docstring or comment: the formula is stated in fourier.py only
    _FORMULA: re.compile(r"k\s*\*?\s*vx\s*\+\s*l\s*\*?\s*vy"),
    # `np.exp(2j * np.pi * f)`, `exp(-1j * 2 * pi * ...)`: a per-frame (or any) 2 pi i rotation
    _ROTATION: re.compile(rf"exp\(\s*[-+]?\s*{_TWO_PI_I}"),
    # the private binding: fourier.py wraps it (rfft2_into, irfft2_into, fft2_inplace)
    "private pocketfft binding imported": re.compile(r"_pocketfft\s+import\s+pypocketfft"),
    # `_pocketfft.c2r(...)`, `pocketfft_binding.r2c(...)`: the binding called through a re-export
    "private pocketfft binding called": re.compile(r"\b\w*pocketfft\w*\.(?:r2c|c2r|c2c)\("),
}

#: (pattern, file, distinctive text of the line) -> why that line is not a second owner
ALLOWED = {
    (_ROTATION, "pfc_core/transfer.py", "freqs_cycles_per_frame"): "z^-1 on the unit circle for the ETF",
    (_ROTATION, "pfc_core/lmmse.py", "(off[:, None, None] - d"): "spatial shift theorem for the slope windows",
    (_ROTATION, "bench_sim/atmosphere.py", "fyy * y"): "the screen's subharmonics synthesised in space",
    (_ROTATION, "bench_sim/atmosphere.py", "fxx * x"): "the screen's subharmonics synthesised in space",
    (_ROTATION, "bench_sim/camera.py", "self.wavelength_nm"): "the optical field exp(2 i pi phase / lambda)",
    (_FORMULA, "services/view/page.py", "of the wind-ID layers"): "the viewer's label for the lines it draws "
                                                                  "(computed with fourier.frozen_flow_frequency)",
}


def _violations(path: Path, rel: str) -> list[str]:
    out = []
    for no, line in enumerate(path.read_text().splitlines(), 1):
        for what, pattern in PATTERNS.items():
            if not pattern.search(line):
                continue
            if any(w == what and f == rel and text in line for w, f, text in ALLOWED):
                continue
            out.append(f"{rel}:{no}: {what}: {line.strip()}")
    return out


def _sources():
    for top in SCANNED:
        for path in sorted((ROOT / top).rglob("*.py")):
            if path != OWNER:
                yield path, path.relative_to(ROOT).as_posix()


def test_no_module_but_fourier_restates_the_frozen_flow_conventions():
    found = [v for path, rel in _sources() for v in _violations(path, rel)]
    assert not found, "use pfc_core.fourier (frozen_flow_frequency, frozen_flow_alpha, FourierGrid.full_plane, " \
                      "rfft2_into / irfft2_into / fft2_inplace) instead:\n" + "\n".join(found)


def test_every_allowance_is_still_needed():
    # an allowance whose line is gone would let a frozen-flow rotation back in unnoticed
    for (what, rel, text), why in ALLOWED.items():
        lines = (ROOT / rel).read_text().splitlines()
        assert any(text in ln and PATTERNS[what].search(ln) for ln in lines), (rel, text, why)


@pytest.mark.parametrize("line, what", [
    ("    fpred = _wrap(-(k * v[0] + l * v[1]) / n)", "frozen-flow frequency written out"),
    ("    bx = (-k[None, :] * vx[:, None] / n) * n_bins", "frozen-flow frequency written out"),
    ("rot = np.exp(-2j * np.pi * (fx[None, None, :] * v[0] + fy[None, :, None] * v[1]) * t)",
     "frozen-flow frequency written out"),
    ("    f_wind = -6 * wind[0] / n", "frozen-flow frequency hard-coded"),
    ("            expect = -k * 0.25 / n", "frozen-flow frequency hard-coded"),
    ("   when its predicted frequency ``-(k vx + l vy)/N`` (cycles/frame, sign", "frozen-flow formula restated"),
    ("    rot = np.exp(2j * np.pi * grid.frequency(velocity_subap_per_frame))", "2 pi i rotation built by hand"),
    ("rot = np.where(nyq, 1.0, np.exp(2j * np.pi * np.nan_to_num(f_use)))", "2 pi i rotation built by hand"),
    ("z = np.exp(-1j * 2 * np.pi * f)", "2 pi i rotation built by hand"),
    ("        from scipy.fft._pocketfft import pypocketfft as _pp", "private pocketfft binding imported"),
    ("                s = _pocketfft.c2r(self._spec, (1, 2), n, False, 2, self._slopes, 1)",
     "private pocketfft binding called"),
])
def test_the_patterns_catch_what_they_are_for(line, what):
    assert PATTERNS[what].search(line), (what, line)


@pytest.mark.parametrize("line", [
    "    return 2.0 * np.pi * frozen_flow_frequency(k, l, velocity_subap_per_frame, n)",
    "    w = 2.0 * np.pi * float(frequency_cycles_per_frame)",  # an oscillator's line, not frozen flow
    "    f = grid.frequency((0.25, 0.0))",
    "    a = np.stack([k, l], axis=1).astype(float) / n",
    "    theta_x = 2.0 * np.pi * self.k / self.n",
    "    speeds = [float(np.hypot(*v)) for v in velocities]",
])
def test_the_patterns_leave_other_code_alone(line):
    assert not [what for what, p in PATTERNS.items() if p.search(line)], line
