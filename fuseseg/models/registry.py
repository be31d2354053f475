"""The model registry: ``@register_model("name")``, :func:`list_models`, :func:`build_model`, as torchvision does.

A model is registered where it is defined, by decorating its class (or a builder function returning an
``nn.Module``); fixed keyword arguments make one class serve several names::

    @register_model("sqseg")
    @register_model("sqseg_rgb", point_colors=True)
    class SqueezeSeg(RangeSegmenter): ...

Every module of the :mod:`fuseseg.models` package is imported the first time the registry is asked, so a new
model file in the package is found without being listed anywhere. A model outside the package is named by its
import path, ``"my_package.models:MyFusion"`` (the module is imported, the attribute is the class or builder);
the configuration's ``model.variant`` takes both forms.

Example:
    >>> "fuseseg" in list_models()
    True
    >>> build_model("sqseg", crf=False).crf is None
    True
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from torch import nn

__all__ = ["ModelEntry", "build_model", "get_model", "is_import_path", "list_models", "register_model"]

T = TypeVar("T", bound=Callable[..., nn.Module])

_REGISTRY: dict[str, ModelEntry] = {}
_discovered = False


@dataclass(frozen=True)
class ModelEntry:
    """A registered (or imported) model: what builds it and the keyword arguments its name fixes."""

    name: str
    builder: Callable[..., nn.Module]
    fixed: dict[str, Any] = field(default_factory=dict)

    @property
    def arguments(self) -> tuple[str, ...]:
        """The keyword arguments :func:`build_model` may pass (the builder's parameters less the fixed ones)."""
        target = self.builder.__init__ if inspect.isclass(self.builder) else self.builder
        try:
            params = inspect.signature(target).parameters.values()
        except (TypeError, ValueError):  # a builtin without a signature takes no keyword we could check
            return ()
        return tuple(
            p.name
            for p in params
            if p.name != "self" and p.name not in self.fixed and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
        )

    def build(self, **kwargs: Any) -> nn.Module:
        """Build the model; an argument it does not take is a ``TypeError`` naming what it takes."""
        unknown = sorted(set(kwargs) - set(self.arguments))
        if unknown:
            takes = ", ".join(self.arguments) or "none"
            raise TypeError(f"model {self.name!r} got unexpected arguments {unknown}; it takes {takes}")
        model = self.builder(**self.fixed, **kwargs)
        if not isinstance(model, nn.Module):
            raise TypeError(f"model {self.name!r} built a {type(model).__name__}, expected a torch.nn.Module")
        return model


def register_model(name: str | None = None, **fixed: Any) -> Callable[[T], T]:
    """Register a model class or builder function under ``name`` (default: its ``__name__`` in lower case).

    Args:
        name: the name :func:`build_model` and ``model.variant`` take; must be new and not contain ``":"``.
        **fixed: keyword arguments this name always passes (the callers may not set them).

    Raises:
        ValueError: the name is taken by another model or malformed.
    """

    def wrapper(builder: T) -> T:
        key = name or builder.__name__.lower()
        if not key or ":" in key:
            raise ValueError(f"model name must be non-empty and hold no ':', got {key!r}")
        entry = ModelEntry(key, builder, dict(fixed))
        known = _REGISTRY.get(key)
        same = known is not None and (known.builder.__qualname__, known.fixed) == (builder.__qualname__, entry.fixed)
        if known is not None and not same:  # re-importing the same module (a reload) registers it again
            raise ValueError(f"a model named {key!r} is already registered ({known.builder.__qualname__})")
        _REGISTRY[key] = entry
        return builder

    return wrapper


def _discover() -> None:
    """Import every public module of :mod:`fuseseg.models` once, so that their decorators have run."""
    global _discovered
    if _discovered:
        return
    _discovered = True
    package = importlib.import_module("fuseseg.models")
    for info in pkgutil.iter_modules(package.__path__):
        if not info.name.startswith("_"):
            importlib.import_module(f"fuseseg.models.{info.name}")


def list_models() -> list[str]:
    """The registered names, sorted (the paper's variants and every model registered since)."""
    _discover()
    return sorted(_REGISTRY)


def is_import_path(name: str) -> bool:
    """Whether ``name`` has the ``"package.module:Attribute"`` form of a model outside the registry."""
    module, sep, attribute = name.partition(":")
    return bool(sep) and all(part.isidentifier() for part in (*module.split("."), *attribute.split(".")))


def get_model(name: str) -> ModelEntry:
    """The entry of a registered name or of an import path ``"package.module:Attribute"``.

    Raises:
        ValueError: an unknown name, or an import path whose module or attribute is missing or not a model.
    """
    if is_import_path(name):
        module_name, _, attribute = name.partition(":")
        try:
            target: Any = importlib.import_module(module_name)
        except ImportError as e:
            raise ValueError(f"model {name!r}: cannot import {module_name!r} ({e})") from e
        for part in attribute.split("."):
            if not hasattr(target, part):
                raise ValueError(f"model {name!r}: {module_name!r} has no attribute {attribute!r}")
            target = getattr(target, part)
        if not callable(target):
            raise ValueError(f"model {name!r} is a {type(target).__name__}, expected an nn.Module class or builder")
        return ModelEntry(name, target)
    known = list_models()
    if name not in known:
        raise ValueError(
            f"Unknown model {name!r}: expected one of {', '.join(known)} or an import path 'package.module:Class'"
        )
    return _REGISTRY[name]


def build_model(name: str, **kwargs: Any) -> nn.Module:
    """Build a registered model (or one named by its import path) with its constructor's keyword arguments.

    Args:
        name: one of :func:`list_models` (the paper's: ``sqseg``, ``sqseg_rgb``, ``fuseseg_rrgb``, ``fuseseg``),
            or ``"package.module:Class"``.
        **kwargs: keyword arguments of the model's class or builder, e.g. ``num_control_points=48``,
            ``rgb_weights="mobilenet_v2-b0353104.pth"``, ``crf=False``.

    Returns:
        The model (in training mode, as every ``nn.Module`` starts).

    Raises:
        ValueError: an unknown name. TypeError: an argument the model does not take (or one its name fixes).
    """
    return get_model(name).build(**kwargs)
