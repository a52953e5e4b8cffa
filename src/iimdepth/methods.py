"""One registry for every depth method, learned or classical, behind one interface.

A method is an object with a ``name`` and ``estimate(lf, *, interval=None) -> (H, W) float32``
disparity of the centre view in pixels per step of ``lf``'s own view grid (HCI sign convention; a
method that works on a star at interval k divides by k before returning). ``interval=None`` lets the
method pick the largest star interval that fits (`LightField.max_star_interval`).

Two optional parts of the interface, each used where present:

* ``estimate_with_confidence(lf, *, interval=None) -> (disparity, confidence)``: the same disparity and
  a per-pixel confidence in [0, 1] (higher: more likely right), written by ``iimdepth run`` as
  ``confidence.tif`` and scored by ``iimdepth evaluate`` with the sparsification curve
  (`iimdepth.metrics.sparsification`). The module's `estimate` calls it where a method has it, else
  `estimate` (and returns no confidence): the pipeline and `evaluate` call every method through it.
* Which views a method reads (`views_read`): ``views_read(lf, *, interval)`` where defined (a method
  that reads more than the star, e.g. "occlusion-cv"), else the star of `star_views` (default 9) per
  direction at the interval used. The views it does
  not read are held out for the no-ground-truth score (`iimdepth.consistency`).

Entries are ``"module:factory"`` strings imported on first use, so listing methods imports no torch.
Add a method by adding one line to `_REGISTRY`; a factory is a class or function taking keyword options
(a `TypeError` from it is reported as a bad option by `get_method`).
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any, Protocol, runtime_checkable

import numpy as np

from iimdepth.errors import InputError, finite_number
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
    "refined-cv": "iimdepth.models.refiner:RefinedCostVolume",  # the cost volume corrected by a small learned refiner
    "cnn3d2d": "iimdepth.models.inference:cnn3d2d_method",
    "cnn3d2d-cv": "iimdepth.hybrid:NetworkCostVolume",  # the network refined by the star cost volume around it (beyond the paper)
    "epinet": "iimdepth.models.epinet:method",
    "cnn3dlf": "iimdepth.models.cnn3dlf:method",
    "epiorm": "iimdepth.models.epiorm:method",
    "manet": "iimdepth.models.manet:method",
}


def estimate(method: DepthMethod, lf: LightField, *, interval: int | None = None
             ) -> tuple[np.ndarray, np.ndarray | None]:
    """``(disparity, confidence or None)`` of `method` on `lf`: its ``estimate_with_confidence`` where it
    has one, else its ``estimate`` and no confidence. Shapes and the confidence's range are checked."""
    if hasattr(method, "estimate_with_confidence"):
        d, conf = method.estimate_with_confidence(lf, interval=interval)
        conf = np.asarray(conf, np.float32)
        if conf.shape != lf.size:
            raise InputError(f"method {method.name!r} returned a confidence of shape {conf.shape}, expected {lf.size}")
        conf = np.clip(np.nan_to_num(conf, nan=0.0), 0.0, 1.0)
    else:
        d, conf = method.estimate(lf, interval=interval), None
    d = np.asarray(d, np.float32)
    if d.shape != lf.size:
        raise InputError(f"method {getattr(method, 'name', method)!r} returned shape {d.shape}, expected {lf.size}")
    return d, conf


def star_views(method: Any) -> int | None:
    """Star views per direction that `method` reads: its network's (also inside `iimdepth.hybrid`), or
    its ``n_views`` option; None where it says nothing."""
    for obj in (method, getattr(method, "net", None)):
        model = getattr(obj, "model", None)
        if isinstance(getattr(model, "n_views", None), int):
            return model.n_views
    n = getattr(method, "n_views", None)
    return n if isinstance(n, int) else None


def star_step_limit(method: Any) -> float | None:
    """The largest |disparity| per *star* step `method` reads (its ``star_step_limit``: a network's
    training range), None where it has none (a plane sweep searches per view step at any interval)."""
    limit = getattr(method, "star_step_limit", None)
    return float(limit) if isinstance(limit, (int, float)) and not isinstance(limit, bool) else None


def method_interval(method: Any, lf: LightField, interval: int | None = None, n_views: int | None = None) -> int:
    """The star interval `method` runs at on `lf`: `interval` checked against the grid, or the one it picks
    (`LightField.star_interval` with its `star_step_limit`)."""
    n = n_views or star_views(method) or 9
    return lf.star_interval(n, interval, step_limit=star_step_limit(method))


def views_read(method: DepthMethod, lf: LightField, *, interval: int | None = None) -> np.ndarray:
    """(K, 2) int array of the (v, u) views of `lf` that `method` reads at `interval` (module doc).

    ``interval=None`` is the interval the method picks itself (`method_interval`).
    """
    if hasattr(method, "views_read"):
        return np.asarray(method.views_read(lf, interval=interval), np.int64).reshape(-1, 2)
    from iimdepth.lightfield import star_offsets

    n = star_views(method) or 9
    if lf.max_star_interval(n) < 1:
        raise InputError(f"a star of {n} views per direction does not fit a {lf.grid[0]}x{lf.grid[1]} view grid")
    k = method_interval(method, lf, interval, n)
    return (star_offsets(n, k) + np.array(lf.centre_index)).reshape(-1, 2)


def register(name: str, target: str) -> None:
    """Register ``target`` ("module:factory") under ``name`` (used by tests and plug-ins)."""
    _REGISTRY[name] = target


def available() -> list[str]:
    return sorted(_REGISTRY)


def _factory(name: str):
    if not isinstance(name, str) or name not in _REGISTRY:  # a list is no name (and not hashable)
        raise InputError(f"unknown method {name!r}; available: {', '.join(available()) or 'none'}")
    module_name, _, factory_name = _REGISTRY[name].partition(":")
    return getattr(importlib.import_module(module_name), factory_name)


def get_method(name: str, /, **options: Any) -> DepthMethod:
    """Instantiate the method registered as `name` with keyword `options` (an unknown or ill-typed
    option is an `InputError` naming the method)."""
    factory = _factory(name)
    known = option_names(name)
    unknown = sorted(set(options) - set(known)) if known is not None else []
    if unknown:
        raise InputError(f"{name}: unknown option{'s' * (len(unknown) > 1)} {', '.join(unknown)}; it takes "
                         f"{', '.join(known) or 'none'}")
    for key in _boolean_options(name):  # "False" (a string) would switch the option on
        if key in options and not isinstance(options[key], (bool, np.bool_)):
            raise InputError(f"{name}: option {key} must be true or false, got {options[key]!r}")
    try:
        method = factory(**options)  # first: its own checks say more (the range) than the one below
    except TypeError as exc:
        raise InputError(f"{name}: bad options {sorted(options)} ({exc})") from None
    for key in _number_options(name):  # what a factory let through: 'x', [1, 2], true or nan reached
        v = options.get(key)           # OpenCV or numpy as a traceback when the method ran
        if key in options and not finite_number(v.item() if isinstance(v, np.generic) else v):
            raise InputError(f"{name}: option {key} must be a finite number, got {v!r:.80}")
    return method


def _boolean_options(name: str) -> list[str]:
    """The options of method `name` whose default is true or false (read from the factory's signature)."""
    return [p.name for p in _parameters(name) or () if isinstance(p.default, bool)]


def _number_options(name: str) -> list[str]:
    """The options of method `name` whose default is a number (not true or false)."""
    return [p.name for p in _parameters(name) or ()
            if isinstance(p.default, (int, float)) and not isinstance(p.default, bool)]


def gives_confidence(name: str) -> bool:
    """Whether method `name` has ``estimate_with_confidence``, read from its factory (a class, or a
    function whose return annotation is one) without building it (nothing is loaded)."""
    import typing

    factory = _factory(name)
    if not inspect.isclass(factory):
        try:
            factory = typing.get_type_hints(factory).get("return")
        except Exception:  # noqa: BLE001 - an annotation that does not resolve: nothing to read
            return False
    return inspect.isclass(factory) and hasattr(factory, "estimate_with_confidence")


def _parameters(name: str) -> list[inspect.Parameter] | None:
    """The parameters of the factory of method `name` (nothing is built, so no weights are loaded); None
    where it has no signature to read (a builtin)."""
    try:
        return list(inspect.signature(_factory(name)).parameters.values())
    except (TypeError, ValueError):
        return None


def _keywords(name: str) -> tuple[list[str], bool] | None:
    """(the keywords the factory of method `name` takes by name, whether it takes any other keyword too),
    read from its signature; None where it has none to read."""
    params = _parameters(name)
    if params is None:
        return None
    named = [p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    return named, any(p.kind == p.VAR_KEYWORD for p in params)


def option_names(name: str) -> list[str] | None:
    """The keyword options the factory of method `name` takes, from its signature (None where it takes
    any keyword or has no signature to read)."""
    keywords = _keywords(name)
    if keywords is None or keywords[1]:
        return None
    # ``name`` is how the registry labels an instance, not the user's to set (evaluate keys rows by it)
    return sorted(k for k in keywords[0] if k != "name")


def accepts(name: str, option: str) -> bool:
    """Whether the factory of method `name` takes the keyword `option` by name."""
    keywords = _keywords(name)
    return keywords is not None and option in keywords[0]
