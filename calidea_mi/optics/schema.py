"""The one schema between a :class:`~calidea_mi.optics.Stack` and the Mitsuba plugin parameters
(``multilayer``, ``rough_multilayer``): :func:`to_plugin_properties` writes it, and
:func:`from_plugin_properties` reads and validates it. Layers are validated by the same code as
the JSON form (:meth:`Stack.from_dict`), with errors naming the plugin parameter.

A stack reaches a plugin in one of three ways: inline ``layer_<i>_*`` parameters (constant
indices and built-in materials; ``mi.traverse`` exposes them), ``stack_json`` (the JSON form as
a string: any material, nothing written to disk) or ``stack`` (a JSON file).

>>> from calidea_mi.optics import Stack
>>> props = Stack.paper(2).to_plugin_properties()
>>> sorted(props)[:3], props["int_ior"]
(['ext_ior', 'int_ior', 'layer_0_index'], 1.56)
>>> Stack.from_plugin_properties(props) == Stack.paper(2)
True
"""
from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any, Callable, Mapping

from ..validate import reworded
from .materials import ConstantIndex, as_material, mitsuba_ior
from .stack import Stack, layer_from_dict

__all__ = ["PLUGIN_PROPERTIES", "is_stack_property", "to_plugin_properties", "from_plugin_properties"]

#: The stack's plugin parameters: name -> (type, description). ``<i>`` = 0, 1, ... (0 outermost).
PLUGIN_PROPERTIES = {
    "stack": ("string", "JSON stack file (Stack.save), resolved like other scene files"),
    "stack_json": ("string", "the stack as a JSON string (Stack.to_json), instead of a file"),
    "layer_<i>_index": ("float", "real index n of layer i (0 = outermost, on the ext_ior side)"),
    "layer_<i>_k": ("float", "extinction coefficient k of layer i (default 0)"),
    "layer_<i>_material": ("string", "built-in material name of layer i, instead of an index"),
    "layer_<i>_thickness_nm": ("float", "thickness of layer i [nm]"),
    "repeat": ("integer", "repeats the inline layer list (default 1)"),
    "ext_ior": ("float|string", "exterior medium, the side the normal points to: an index or a name "
                                "of Mitsuba's IOR table (as dielectric) (default: the stack's, else 1.0)"),
    "int_ior": ("float|string", "substrate: an index or a name of Mitsuba's IOR table "
                                "(default: the stack's, else 1.56, chitin)"),
    "int_k": ("float", "extinction coefficient of the substrate (default 0)"),
}

_LAYER_KEY = re.compile(r"^layer_(\d+)_(index|k|material|thickness_nm)$")
_SOURCES = ("stack", "stack_json")


def is_stack_property(key: str) -> bool:
    """True for the parameters :func:`from_plugin_properties` reads."""
    return (key in PLUGIN_PROPERTIES and "<i>" not in key) or bool(_LAYER_KEY.match(key))


def to_plugin_properties(stack: Stack) -> dict:
    """Plugin parameters describing ``stack``: inline ``layer_<i>_*`` parameters where every
    layer is a constant index or a built-in material and both media are constant (so
    ``mi.traverse`` can expose them), else ``stack_json``. Media go as numbers. An absorbing
    incident medium is refused (the plugins' ``ext_ior`` has no k: it was dropped)."""
    if isinstance(stack.incident, ConstantIndex) and stack.incident.k != 0:
        raise ValueError(f"the stack's incident medium {stack.incident.name} absorbs (k = {stack.incident.k:g}): the "
                         f"plugins' ext_ior must not; put the absorber in a layer")
    from .stack import _is_builtin        # (the material itself, not one named like it: a user's
    #                                        chitin.csv went to the plugins as the built-in chitin)
    inline = all(isinstance(l.material, ConstantIndex) or _is_builtin(l.material) for l in stack.layers)
    if not (inline and all(isinstance(m, ConstantIndex) for m in (stack.incident, stack.substrate))):
        return {"stack_json": stack.to_json(indent=None)}
    props = {}
    for i, layer in enumerate(stack.layers):
        m = layer.material
        if isinstance(m, ConstantIndex):
            props[f"layer_{i}_index"] = m.n
            if m.k:
                props[f"layer_{i}_k"] = m.k
        else:
            props[f"layer_{i}_material"] = m.name
        props[f"layer_{i}_thickness_nm"] = layer.thickness_nm
    props["ext_ior"] = stack.incident.n
    props["int_ior"] = stack.substrate.n
    if stack.substrate.k:
        props["int_k"] = stack.substrate.k
    return props


def from_plugin_properties(props: Mapping[str, Any], resolve: Callable[[str], Path] | None = None,
                           max_layers: int | None = None) -> Stack:
    """The stack described by plugin parameters ``props`` (a mapping of the keys
    :func:`is_stack_property` accepts; others are refused). ``resolve`` turns a ``stack`` file
    name into a path (a plugin passes Mitsuba's file resolver). More than ``max_layers`` layers
    (inline layers x ``repeat``) are refused before they are built.

    Raises ``ValueError`` (or ``TypeError``) naming the parameter and the value. The plugins'
    own constraints are checked here too: both media non-dispersive (one refraction direction
    per path), the exterior non-absorbing.
    """
    unknown = [k for k in props if not is_stack_property(k)]
    if unknown:
        raise ValueError(f"unknown stack parameter(s) {unknown}")
    layer_keys: dict[int, dict[str, str]] = {}
    for key in props:
        m = _LAYER_KEY.match(key)
        if m:
            layer_keys.setdefault(int(m.group(1)), {})[m.group(2)] = key
    given = [k for k in _SOURCES if k in props] + (["layer_<i>_*"] if layer_keys else [])
    if len(given) > 1:
        raise ValueError(f"give one of 'stack' (a file), 'stack_json' or inline layer_<i>_* parameters, "
                         f"got {' and '.join(given)}")
    base = _source_stack(props, resolve)
    if base is None:
        layers = _inline_layers(props, layer_keys)
    elif "repeat" in props:
        raise ValueError("'repeat' applies to inline layers; put \"repeat\" in the stack's JSON")
    else:
        layers = list(base.layers)
    if max_layers is not None and len(layers) > max_layers:
        raise ValueError(f"the stack has {len(layers)} layers, more than the {max_layers} that fit in a "
                         f"quarter of this machine's memory")
    if "repeat" in props:
        repeat = props["repeat"]
        if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 0:
            raise ValueError(f"parameter 'repeat' must be an integer >= 0, got {repeat!r}")
        if repeat == 0 and layers:          # (it loaded as a bare interface, with no word)
            raise ValueError(f"parameter 'repeat'=0 drops the {len(layers)} layer(s) given: give repeat >= 1, or no "
                             f"layer_<i>_* for a bare interface")
        if max_layers is not None and len(layers) * repeat > max_layers:
            raise ValueError(f"parameter 'repeat'={repeat} makes {len(layers) * repeat} layers, more than the "
                             f"{max_layers} that fit in a quarter of this machine's memory")
        layers = layers * repeat
    ext = _medium(props, "ext_ior", base.incident if base is not None else ConstantIndex(1.0, name="air"))
    sub = _medium(props, "int_ior", base.substrate if base is not None else ConstantIndex(1.56, name="chitin"))
    if "int_k" in props:
        if not sub.is_constant():
            raise ValueError(f"'int_k' needs a constant int_ior, got {sub.name!r}")
        sub = _constant(sub.n, props["int_k"], "int_k")
    for key, m in (("ext_ior", ext), ("int_ior", sub)):
        if not m.is_constant():
            raise ValueError(f"parameter '{key}' must be non-dispersive (one refraction direction per path), "
                             f"got material {m.name!r}; put dispersive media in the layers")
    if ext.k != 0:
        raise ValueError(f"parameter 'ext_ior' must not absorb (k = {ext.k})")
    return Stack(layers, ext, sub)


def _source_stack(props, resolve) -> Stack | None:
    """The stack of a ``stack`` file or a ``stack_json`` string, or None (inline layers)."""
    if "stack_json" in props:
        text = props["stack_json"]
        if not isinstance(text, str):
            raise TypeError(f"parameter 'stack_json' must be a JSON string, got {text!r}")
        try:
            return Stack.from_json(text)
        except (ValueError, TypeError) as e:
            raise reworded(e, f"parameter 'stack_json': {e}") from None
    if "stack" in props:
        path = props["stack"]
        if not isinstance(path, str):
            raise TypeError(f"parameter 'stack' must be a file path string, got {path!r}")
        try:
            return Stack.load(resolve(path) if resolve else Path(path))
        except (ValueError, TypeError) as e:
            raise reworded(e, f"parameter 'stack' ({path}): {e}") from None
    return None


def _inline_layers(props, layer_keys: dict[int, dict[str, str]]) -> list:
    """Layers from ``layer_<i>_*``, through the JSON form's own layer check."""
    if sorted(layer_keys) != list(range(len(layer_keys))):
        raise ValueError(f"layers must be numbered 0..{len(layer_keys) - 1} without gaps, got {sorted(layer_keys)}")
    layers = []
    for i in range(len(layer_keys)):
        keys = layer_keys[i]
        spec = {name: props[key] for name, key in keys.items()}
        if "k" in spec:
            if "material" in spec:
                raise ValueError(f"'layer_{i}_k' goes with 'layer_{i}_index', not a material name")
            if "index" in spec:
                k = spec.pop("k")          # (checked here: as the index's imaginary part it was named 'layer_i_index')
                if isinstance(k, bool) or not isinstance(k, (int, float)) or not math.isfinite(k) or k < 0:
                    shown = repr(k) if isinstance(k, (int, float, str)) else f"a {type(k).__name__}"
                    raise ValueError(f"layer {i}: parameter 'layer_{i}_k' must be a finite number >= 0, got {shown}")
                spec["index"] = [spec["index"], k]
        layers.append(layer_from_dict(spec, f"layer {i}", key=lambda name, i=i: f"layer_{i}_{name}"))
    return layers


def _medium(props, key: str, default):
    """``ext_ior`` / ``int_ior``: a number, a name of Mitsuba's IOR table (as ``dielectric``) or
    another built-in constant material (chitin, chitin_pillars)."""
    if key not in props:
        return default
    value = props[key]
    if isinstance(value, str):
        n = mitsuba_ior(value)
        if n is not None:
            return ConstantIndex(n, name=value.strip().lower())
    try:
        return as_material(value, key)
    except (ValueError, TypeError) as e:
        raise reworded(e, f"parameter '{key}': {e}") from None


def _constant(n, k, key: str) -> ConstantIndex:
    try:
        return ConstantIndex(n, k)
    except (ValueError, TypeError) as e:
        raise reworded(e, f"parameter '{key}': {e}") from None
