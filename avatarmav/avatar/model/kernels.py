"""The field's named fast paths (:class:`Kernels`): how it computes, not what. :data:`FAST` is the default,
:data:`REFERENCE` the plain version kept in the package for the tests and as the speed baseline (docs/model.md,
"Performance notes")."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

from .grids import INTERPOLATIONS, LAYOUTS, Interpolation, Layout

MlpKernel = Literal["fast", "reference"]


@dataclass(frozen=True)
class Kernels:
    """The field's named fast paths: how it computes, not what (docs/model.md, "Performance notes"). Every
    choice gives the same function to rounding; :data:`REFERENCE` is the plain version, kept in the package for
    the tests and as the speed baseline (``bench/speed.py``). Not saved with a run: any checkpoint renders with
    any kernels.

    ``layout``: ``auto`` puts the samples in one block per CPU thread (PyTorch's CPU ``grid_sample``
    parallelises over blocks only), ``flat`` in one block. ``interpolation``: :data:`~.grids.INTERPOLATIONS`.
    ``mlp``: ``fast`` runs the products in the model's ``mlp_precision``, padded to reused sizes, encodes by the
    double-angle formulas into the products' input and gathers a sample's ray part by index as table rows;
    ``reference`` is the same function in float32 with PyTorch's plain operations and autograd.
    """

    layout: Layout = "auto"
    interpolation: Interpolation = "auto"
    mlp: MlpKernel = "fast"

    def __post_init__(self) -> None:
        for name, value, allowed in (("layout", self.layout, LAYOUTS), ("interpolation", self.interpolation,
                                     INTERPOLATIONS), ("mlp", self.mlp, get_args(MlpKernel))):
            if value not in allowed:
                raise ValueError(f"unknown {name} {value!r}; choose one of {', '.join(allowed)}")


FAST = Kernels()
REFERENCE = Kernels(layout="flat", interpolation="reference", mlp="reference")
