"""Pure numerics of Predictive Fourier Control: arrays in, arrays out, no I/O."""

from pfc_core.fourier import FourierGrid

__all__ = ["FourierGrid"]
