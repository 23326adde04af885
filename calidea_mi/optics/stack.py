"""Layers and stacks, ordered from the outside (the side the surface normal points to) inwards.

>>> from calidea_mi.optics import Stack
>>> stack = Stack.paper()                      # 12 x 90 nm, 1.56 / 1.40, air | ... | 1.56
>>> stack.reflectance([500.0, 560.0], 15.0).round(3).tolist()   # NumPy float64, broadcast shape
[0.386, 0.334]
"""
from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from ..validate import reworded
from .materials import Material, as_material, check_wavelengths
from .solver import POLARIZATIONS, Response, numpy_response

__all__ = ["Layer", "Stack", "check_angles", "layer_from_dict"]

BACKENDS = ("numpy", "drjit")
PRECISIONS = ("single", "double")


def check_angles(angle_deg: Any, name: str = "angle_deg") -> np.ndarray:
    """Return ``angle_deg`` as float64, refusing values outside [0, 90] degrees or NaN, and what
    is not numbers (:func:`~calidea_mi.validate.number_array`)."""
    from ..validate import number_array
    ang = number_array(name, angle_deg)
    bad = ~((ang >= 0) & (ang <= 90))
    if np.any(bad):
        raise ValueError(f"{name} must be in [0, 90] degrees, got {float(ang[bad].flat[0])!r}")
    return ang


#: the thickest layer [nm] (1 m): a coherent layer's phase there (~5e7 rad per unit index) is
#: resolved by the NumPy float64 recursion and by the plugins' (Dr.Jit's float64 sin and cos keep
#: it to 3e-8 in R up to 1e10 nm at n = 1.5; at 3e10 nm they are 0.15 off, at 1e11 R reads 25)
MAX_THICKNESS_NM = 1e9


def _thickness(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"thickness_nm must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"thickness_nm must be finite and >= 0, got {value!r}")
    if value > MAX_THICKNESS_NM:
        raise ValueError(f"thickness_nm must be <= {MAX_THICKNESS_NM:g} (1 m: a thicker coherent layer's phase "
                         f"is not resolved in float64), got {value!r}")
    return value


@dataclass(frozen=True, init=False)
class Layer:
    """One homogeneous layer: a material (or index) and a thickness [nm].

    ``Layer(1.56, 90)``, ``Layer((2.0, 1.0), 50)`` (n + ik), ``Layer("chitin", 90)``.
    """

    material: Material
    thickness_nm: float

    def __init__(self, material: Any, thickness_nm: Any):
        object.__setattr__(self, "material", as_material(material, "layer index"))
        object.__setattr__(self, "thickness_nm", _thickness(thickness_nm))

    def to_dict(self) -> dict:
        mat = self.material
        key = "material" if (_is_builtin(mat) or not mat.is_constant()) else "index"
        return {key: _medium_json(mat), "thickness_nm": self.thickness_nm}


def _is_builtin(m: Material) -> bool:
    """Whether ``m`` is the built-in (or registered) material of its name, not merely named like
    one: a ConstantIndex(1.7, name="chitin") saved as "chitin" came back as n = 1.56. (The
    registry as it is now: a cached name set missed materials registered later.)"""
    from .materials import _BUILTINS
    return _BUILTINS.get(str(m.name).strip().lower()) is m


def _medium_json(m: Material):
    """A material in the JSON form: a built-in's name, else its values."""
    return m.name if _is_builtin(m) else m.to_json()


#: the most layers a stack's JSON form may make (layers x repeat): far beyond any structural
#: colour's multilayer, and refused before the layer list is built
MAX_JSON_LAYERS = 1_000_000


@dataclass(frozen=True, init=False)
class Stack:
    """A planar multilayer: ``incident | layers[0] | ... | layers[-1] | substrate``.

    The incident medium must be non-absorbing (an incidence angle is defined there); the
    substrate may absorb. ``Stack([], n1, n2)`` is a bare interface.
    """

    layers: tuple[Layer, ...]
    incident: Material
    substrate: Material

    def __init__(self, layers: Iterable[Layer | Sequence | dict] = (), incident: Any = 1.0,
                 substrate: Any = 1.0):
        if isinstance(layers, (Layer, str, dict)) or not hasattr(layers, "__iter__"):
            raise TypeError(f"layers must be a sequence of Layer (or [index, thickness_nm] pairs), got {layers!r}")
        built = []
        for i, layer in enumerate(layers):
            if isinstance(layer, Layer):
                built.append(layer)
            elif isinstance(layer, dict):
                built.append(layer_from_dict(layer, f"layers[{i}]"))
            elif isinstance(layer, (list, tuple)) and len(layer) == 2:
                built.append(Layer(*layer))
            else:
                raise TypeError(f"layers[{i}] must be a Layer, a dict or an (index, thickness_nm) "
                                f"pair, got {layer!r}")
        object.__setattr__(self, "layers", tuple(built))
        object.__setattr__(self, "incident", as_material(incident, "incident"))
        object.__setattr__(self, "substrate", as_material(substrate, "substrate"))

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def periodic(cls, unit: Sequence[Layer | Sequence], repeats: int, incident: Any = 1.0,
                 substrate: Any = 1.0, cap: Sequence[Layer | Sequence] = (),
                 base: Sequence[Layer | Sequence] = ()) -> "Stack":
        """``cap + unit * repeats + base`` (e.g. a Bragg mirror of ``repeats`` periods)."""
        if isinstance(repeats, bool) or not isinstance(repeats, numbers.Integral) or repeats < 0:
            raise ValueError(f"repeats must be an integer >= 0, got {repeats!r}")
        return cls(list(cap) + list(unit) * int(repeats) + list(base), incident, substrate)

    @classmethod
    def paper(cls, n_layers: int = 12, thickness_nm: float = 90.0, n_high: float = 1.56,
              n_low: float = 1.40, incident: Any = 1.0, substrate: Any = 1.56) -> "Stack":
        """The paper's model exocuticle (Sec. V): ``n_layers`` layers of ``thickness_nm``
        alternating ``n_high`` (chitin, on the air side) and ``n_low``, on a 1.56 substrate."""
        if isinstance(n_layers, bool) or not isinstance(n_layers, numbers.Integral) or n_layers < 0:
            raise ValueError(f"n_layers must be an integer >= 0, got {n_layers!r}")
        return cls([Layer(n_high if i % 2 == 0 else n_low, thickness_nm) for i in range(n_layers)],
                   incident, substrate)

    def reversed(self) -> "Stack":
        """The same stack seen from the substrate side."""
        return Stack(self.layers[::-1], self.substrate, self.incident)

    def __len__(self) -> int:
        return len(self.layers)

    def __bool__(self) -> bool:
        """Always true: a bare interface (no layers) is a stack too. With only ``__len__`` it was
        falsy, and ``stack or default`` swapped a bare gold mirror for the paper's stack (the
        plugins' stack_json lost its media: R 0.05 instead of 0.41-0.97)."""
        return True

    # ------------------------------------------------------------------ JSON form
    def to_dict(self) -> dict:
        return {"incident": _medium_json(self.incident), "substrate": _medium_json(self.substrate),
                "layers": [layer.to_dict() for layer in self.layers]}

    @classmethod
    def from_dict(cls, d: dict, base_dir: str | Path | None = None) -> "Stack":
        """Read the JSON form ``{"incident": .., "substrate": .., "layers": [..], "repeat": n}``.

        Each layer is ``{"index": n | [n, k] | {...}, "thickness_nm": d}`` or
        ``{"material": name | {...}, "thickness_nm": d}``; ``"repeat"`` (optional) repeats the
        layer list.
        """
        if not isinstance(d, dict):
            raise TypeError(f"a stack must be a JSON object, got {type(d).__name__}")
        unknown = set(d) - {"incident", "substrate", "layers", "repeat", "name", "comment"}
        if unknown:
            raise ValueError(f"stack: unknown key(s) {sorted(unknown)}; allowed: incident, substrate, "
                             "layers, repeat, name, comment")
        layers = d.get("layers", [])
        if not isinstance(layers, list):
            raise TypeError(f"stack: 'layers' must be a list, got {layers!r}")
        built = [layer_from_dict(x, f"layers[{i}]", base_dir) for i, x in enumerate(layers)]
        repeat = d.get("repeat", 1)
        if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 0:
            raise ValueError(f"stack: 'repeat' must be an integer >= 0, got {repeat!r}")
        if repeat == 0 and built:            # (a bare interface, with no word; as the plugins' repeat)
            raise ValueError(f"stack: 'repeat' 0 drops the {len(built)} layer(s) given: give repeat >= 1, or "
                             f"no layers for a bare interface")
        if len(built) * repeat > MAX_JSON_LAYERS:   # (repeat 1e8 grew past 4 GB until it was killed)
            raise ValueError(f"stack: 'repeat' {repeat} x {len(built)} layers makes {len(built) * repeat:.3g} layers; "
                             f"at most {MAX_JSON_LAYERS:,}")
        return cls(built * repeat,
                   as_material(d.get("incident", 1.0), "incident", base_dir),
                   as_material(d.get("substrate", 1.0), "substrate", base_dir))

    def to_plugin_properties(self) -> dict:
        """Parameters of the ``multilayer`` / ``rough_multilayer`` plugins describing this stack
        (:func:`calidea_mi.optics.schema.to_plugin_properties`)."""
        from .schema import to_plugin_properties
        return to_plugin_properties(self)

    @classmethod
    def from_plugin_properties(cls, props: Mapping[str, Any], resolve=None, max_layers: int | None = None) -> "Stack":
        """The stack described by plugin parameters, validated
        (:func:`calidea_mi.optics.schema.from_plugin_properties`)."""
        from .schema import from_plugin_properties
        return from_plugin_properties(props, resolve, max_layers)

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_json(cls, text: str, base_dir: str | Path | None = None) -> "Stack":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"stack JSON is malformed: {e}") from None
        return cls.from_dict(data, base_dir)

    def save(self, path: str | Path) -> None:
        from ..files import atomic_write
        with atomic_write(path, name="path") as f:            # (a stopped save leaves no half file)
            f.write(self.to_json() + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "Stack":
        path = Path(path)
        if path.is_dir():
            raise ValueError(f"stack file {str(path)!r} is a folder; give a stack's JSON file")
        if not path.is_file():
            raise ValueError(f"stack file {str(path)!r} does not exist")
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise ValueError(f"stack file {str(path)!r} is not text (a stack is a JSON file)") from None
        return cls.from_json(text, base_dir=path.parent)

    # ------------------------------------------------------------------ optics
    def amplitudes(self, wavelength_nm: Any, angle_deg: Any, backend: str = "numpy",
                   precision: str = "double") -> Response:
        """Complex r_s, r_p, t_s, t_p and R_s, R_p, T_s, T_p as NumPy arrays.

        Parameters
        ----------
        wavelength_nm : array_like
            Vacuum wavelengths [nm], > 0.
        angle_deg : array_like
            Incidence angles in the incident medium [deg], in [0, 90]; broadcast against
            ``wavelength_nm`` (e.g. shapes (401, 1) and (90,) give (401, 90)).
        backend : {"numpy", "drjit"}
            NumPy complex128, or Dr.Jit's LLVM back end (``precision`` "single" or "double").
        """
        return self._evaluate(wavelength_nm, angle_deg, backend, precision, "all")

    def reflectance(self, wavelength_nm: Any, angle_deg: Any, polarization: str = "unpolarized",
                    backend: str = "numpy", precision: str = "double") -> np.ndarray:
        """Power reflectance R (s, p or their mean for unpolarized light); see :meth:`amplitudes`."""
        _check_polarization(polarization)
        return self._evaluate(wavelength_nm, angle_deg, backend, precision, "R").R(polarization)

    def transmittance(self, wavelength_nm: Any, angle_deg: Any, polarization: str = "unpolarized",
                      backend: str = "numpy", precision: str = "double") -> np.ndarray:
        """Power transmittance T into the substrate; see :meth:`amplitudes`."""
        _check_polarization(polarization)
        return self._evaluate(wavelength_nm, angle_deg, backend, precision, "RT").T(polarization)

    def absorptance(self, wavelength_nm: Any, angle_deg: Any, polarization: str = "unpolarized",
                    backend: str = "numpy", precision: str = "double") -> np.ndarray:
        """A = 1 - R - T, the power absorbed in the layers; see :meth:`amplitudes`."""
        _check_polarization(polarization)
        return self._evaluate(wavelength_nm, angle_deg, backend, precision, "RT").A(polarization)

    def incident_index(self, wl: np.ndarray) -> np.ndarray:
        """Real index of the incident medium at ``wl``; refuses an absorbing incident medium."""
        n0 = self.incident.nk(wl)
        if np.any(n0.imag != 0):
            raise ValueError(f"incident medium {self.incident.name!r} absorbs (k > 0): an incidence "
                             "angle is undefined there; put the absorber in a layer or the substrate")
        return n0.real

    def _evaluate(self, wavelength_nm, angle_deg, backend, precision, what) -> Response:
        """Validate, then run one back end; ``what`` ("all", "RT", "R") skips unneeded work."""
        wl = check_wavelengths(wavelength_nm)
        ang = check_angles(angle_deg)
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        if backend == "numpy" and precision != "double":
            raise ValueError("backend='numpy' computes in double precision only; "
                             "use backend='drjit' for precision='single'")
        try:
            empty = np.broadcast_shapes(wl.shape, ang.shape)
        except ValueError:
            raise ValueError(f"wavelength_nm (shape {wl.shape}) and angle_deg (shape {ang.shape}) must broadcast "
                             f"to one shape") from None
        if 0 in empty:             # nothing to compute (a width-0 Dr.Jit kernel aborts the process)
            return Response(*(np.zeros(empty, dtype=complex if f[0] in "rt" else float)
                              for f in Response.__dataclass_fields__))
        if backend == "drjit":
            from .drjit_backend import evaluate_numpy
            out = evaluate_numpy(self, wl, ang, double=(precision == "double"), what=what)
            zeros = np.zeros(np.broadcast_shapes(wl.shape, ang.shape))
            return Response(*(out.get(f, zeros) for f in Response.__dataclass_fields__))
        shape = np.broadcast_shapes(wl.shape, ang.shape)
        n0 = self.incident_index(wl)
        if self.incident.is_constant():
            n0 = n0.flat[0] if n0.size else 1.0
        cos0 = np.where(ang >= 90.0, 0.0, np.cos(np.deg2rad(ang)))
        cache: dict[int, Any] = {}

        def eps(m: Material):
            # a constant index stays a scalar: q then depends on the angle alone
            if id(m) not in cache:
                cache[id(m)] = complex(m.nk(1.0).flat[0]) ** 2 if m.is_constant() else m.nk(wl) ** 2
            return cache[id(m)]

        resp = numpy_response(2.0 * np.pi / wl, n0, cos0, [eps(l.material) for l in self.layers],
                              [l.thickness_nm for l in self.layers], eps(self.substrate),
                              transmission=(what != "R"))
        return Response(*(np.broadcast_to(getattr(resp, f), shape).copy()
                          for f in Response.__dataclass_fields__))


def _check_polarization(polarization):
    if polarization not in POLARIZATIONS:
        raise ValueError(f"polarization must be one of {POLARIZATIONS}, got {polarization!r}")


def layer_from_dict(d: Any, where: str, base_dir=None, key: Callable[[str], str] = str) -> Layer:
    """A layer from its JSON form ``{"index" | "material": ..., "thickness_nm": d}`` (the one
    layer check: the plugins' inline parameters come here too). ``where`` locates the layer in
    messages and ``key`` names its fields there (a plugin: ``thickness_nm`` -> ``layer_0_thickness_nm``)."""
    if not isinstance(d, dict):
        raise TypeError(f"{where} must be an object with 'index' or 'material' and 'thickness_nm', got {d!r}")
    unknown = set(d) - {"index", "material", "thickness_nm", "name"}
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: index, material, thickness_nm")
    if ("index" in d) == ("material" in d):
        raise ValueError(f"{where} needs exactly one of {key('index')!r} or {key('material')!r}, "
                         f"got {sorted(key(k) for k in d)}")
    if "thickness_nm" not in d:
        raise ValueError(f"{where} needs {key('thickness_nm')!r}")
    field_name = "index" if "index" in d else "material"
    try:
        mat = as_material(d[field_name], f"{where} {field_name}", base_dir)
    except (ValueError, TypeError) as e:
        raise reworded(e, f"{where}: parameter {key(field_name)!r}: {e}") from None
    try:
        thickness = _thickness(d["thickness_nm"])
    except (ValueError, TypeError) as e:
        raise reworded(e, f"{where}: parameter {key('thickness_nm')!r}: {e}") from None
    return Layer(mat, thickness)
