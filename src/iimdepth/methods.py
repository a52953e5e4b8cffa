"""One registry for every depth method, learned or classical, behind one interface.

A method is an object with a ``name`` and ``estimate(lf, *, interval=None) -> (H, W) float32``
disparity of the centre view in pixels per step of ``lf``'s own view grid (HCI sign convention; a
method that works on a star at interval k divides by k before returning). ``interval=None`` lets the
method pick the largest star interval that fits (`LightField.max_star_interval`).

Entries are ``"module:factory"`` strings imported on first use, so listing methods imports no torch.
Add a method by adding one line to `_REGISTRY`; a factory is a class or function taking keyword options
(a `TypeError` from it is reported as a bad option by `get_method`).
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any, Protocol, runtime_checkable

import numpy as np

from iimdepth.errors import InputError
from iimdepth.lightfield import LightField


@runtime_checkable
class DepthMethod(Protocol):
    name: str

    def estimate(self, lf: LightField, *, interval: int | None = None) -> np.ndarray: ...


_REGISTRY: dict[str, str] = {
    # name: "module:factory" -- factory(**options) returns a DepthMethod
    "epi-st": "iimdepth.classical.structure_tensor:EPIStructureTensor",
    "cost-volume": "iimdepth.classical.cost_volume:StarCostVolume",
    "occlusion-cv": "iimdepth.classical.occlusion:OcclusionCostVolume",  # half-grid occlusion-aware sweep over all views
    "cnn3d2d": "iimdepth.models.inference:cnn3d2d_method",
    "cnn3d2d-cv": "iimdepth.hybrid:NetworkCostVolume",  # the network refined by the star cost volume around it (beyond the paper)
    "epinet": "iimdepth.models.epinet:method",
    "cnn3dlf": "iimdepth.models.cnn3dlf:method",
    "epiorm": "iimdepth.models.epiorm:method",
    "manet": "iimdepth.models.manet:method",
}


def register(name: str, target: str) -> None:
    """Register ``target`` ("module:factory") under ``name`` (used by tests and plug-ins)."""
    _REGISTRY[name] = target


def available() -> list[str]:
    return sorted(_REGISTRY)


def _factory(name: str):
    if name not in _REGISTRY:
        raise InputError(f"unknown method {name!r}; available: {', '.join(available()) or 'none'}")
    module_name, _, factory_name = _REGISTRY[name].partition(":")
    return getattr(importlib.import_module(module_name), factory_name)


def get_method(name: str, **options: Any) -> DepthMethod:
    """Instantiate the method registered as `name` with keyword `options` (an unknown or ill-typed
    option is an `InputError` naming the method)."""
    factory = _factory(name)
    try:
        return factory(**options)
    except TypeError as exc:
        raise InputError(f"{name}: bad options {sorted(options)} ({exc})") from None


def accepts(name: str, option: str) -> bool:
    """Whether the factory of method `name` takes the keyword `option` by name (read from its signature:
    nothing is built, so no weights are loaded)."""
    try:
        params = inspect.signature(_factory(name)).parameters
    except (TypeError, ValueError):  # no signature to read (a builtin)
        return False
    p = params.get(option)
    return p is not None and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
