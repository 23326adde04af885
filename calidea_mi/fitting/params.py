"""Free parameters of a multilayer model: names, start values, bounds, and the map from a
parameter vector to the layers' thicknesses and indices (NumPy or Dr.Jit, differentiable).

Names (``free=...``):

* ``period_nm``: the thickness of one period (layers 0 + 1), all layers scaled with it;
* ``d_high_nm`` / ``d_low_nm``: the thickness of every even (high, air side) / odd layer;
* ``n_high`` / ``n_low``: the real index of every even / odd layer;
* ``k_high`` / ``k_low`` / ``k``: absorption (imaginary index) of even / odd / all layers;
* ``gradient``: a linear thickness gradient g, d_i x (1 + g (i / (N - 1) - 1/2));
* ``d{i}_nm`` / ``n{i}`` / ``k{i}``: one layer (0 = the outermost);
* ``scale`` and ``background``: the model is ``scale * R + background`` (the paper removes a
  constant background from its measurement).

The number of periods is an integer: :func:`calidea_mi.fitting.fit` scans it (``periods=``).
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ..optics import Layer, Stack

__all__ = ["StackParameters", "DEFAULT_BOUNDS"]

#: (lower, upper) bound of each kind of parameter
DEFAULT_BOUNDS = {"thickness": (1.0, 2000.0), "index": (1.0, 4.0), "k": (0.0, 2.0),
                  "gradient": (-0.9, 0.9), "scale": (0.0, 100.0), "background": (-1.0, 1.0)}

_LAYER = re.compile(r"^(d|n|k)(\d+)(_nm)?$")
_TIED = {"period_nm": "thickness", "d_high_nm": "thickness", "d_low_nm": "thickness",
         "n_high": "index", "n_low": "index", "k_high": "k", "k_low": "k", "k": "k",
         "gradient": "gradient", "scale": "scale", "background": "background"}


def _kind(name: str, n_layers: int) -> str:
    if name in _TIED:
        return _TIED[name]
    m = _LAYER.match(name)
    if m is None or (m.group(1) == "d") != (m.group(3) == "_nm"):
        raise ValueError(f"free: unknown parameter {name!r}; allowed: {', '.join(_TIED)}, d<i>_nm, n<i>, k<i>")
    if int(m.group(2)) >= n_layers:
        raise ValueError(f"free: {name!r} names layer {m.group(2)} of a {n_layers}-layer stack")
    return {"d": "thickness", "n": "index", "k": "k"}[m.group(1)]


def _layers_set(name: str, n_layers: int) -> list[int] | None:
    """The layers parameter ``name`` sets (None: not a layer parameter)."""
    if name in ("scale", "background"):
        return None
    if name in ("period_nm", "k"):
        return list(range(n_layers))
    if name == "gradient":
        return list(range(n_layers)) if n_layers > 1 else []
    if name in _TIED:
        return list(range(0 if name.endswith(("high", "high_nm")) else 1, n_layers, 2))
    return [int(_LAYER.match(name).group(2))]


def _check_acts(stack: Stack, name: str, kind: str) -> None:
    """Refuse a free parameter that sets no layer (``n_low`` of a one-layer stack: an
    IndexError, or "a parameter that changes no layer" deep in the solver), or a free index
    that would replace a dispersive material by one constant (its n at 550 nm: a fit of data
    made by that very stack ended at chi^2 31 with k on its bound)."""
    layers = _layers_set(name, len(stack.layers))
    if layers == []:
        what = ("a gradient needs two layers" if name == "gradient" else
                "it sets the odd layers (1, 3, ...)" if name.endswith(("low", "low_nm")) else
                "it sets the even layers (0, 2, ...)" if name.endswith(("high", "high_nm")) else "it sets every layer")
        raise ValueError(f"free: {name} sets no layer of this {len(stack.layers)}-layer stack ({what})")
    for i in (layers or []) if kind in ("index", "k") else []:
        material = stack.layers[i].material
        if not material.is_constant():
            z = complex(material.nk(550.0).flat[0])
            raise ValueError(f"free: {name} sets one constant index for layer {i}, whose material {material.name} is "
                             f"dispersive: the fit would drop its dispersion; give layer {i} a constant index (e.g. "
                             f"{z.real:.4g} at 550 nm) to fit it, or leave {name} fixed")


@dataclass(frozen=True)
class StackParameters:
    """The free parameters of ``stack`` and how they set its layers.

    Parameters
    ----------
    stack : Stack
        The start (and for fixed parameters, the final) structure; its constant indices are read
        at 550 nm for the start values of index parameters.
    free : sequence of str
        Parameter names (module docstring).
    bounds : dict, optional
        ``{name: (lower, upper)}`` replacing :data:`DEFAULT_BOUNDS` for those names.
    start : dict, optional
        ``{name: value}`` start values (default: the stack's own values; scale 1, background 0).
    """

    stack: Stack
    free: tuple
    bounds: tuple
    start: tuple

    @classmethod
    def build(cls, stack: Stack, free, bounds=None, start=None) -> "StackParameters":
        if isinstance(free, str):
            names = [f.strip() for f in free.split(",")]
            if "" in names and free.strip():      # (a,,b: a name left out, as the CLI's lists refuse)
                raise ValueError(f"free: {free!r} has an empty entry (a comma with no name on one side)")
            free = [f for f in names if f]
        free = tuple(free)
        if not free:
            raise ValueError("free: name at least one parameter to fit")
        if len(set(free)) != len(free):
            raise ValueError(f"free: a parameter is named twice in {list(free)}")
        if "period_nm" in free and ({"d_high_nm", "d_low_nm"} & set(free)):
            raise ValueError("free: period_nm and d_high_nm/d_low_nm set the same thicknesses; choose one")
        bounds, start = dict(bounds or {}), dict(start or {})
        for key in list(bounds) + list(start):
            if key not in free:
                raise ValueError(f"bounds/start name {key!r}, which is not in free={list(free)}")
        kinds = [_kind(f, len(stack.layers)) for f in free]
        for f, k in zip(free, kinds):
            _check_acts(stack, f, k)
        b = tuple(tuple(float(v) for v in bounds.get(f, DEFAULT_BOUNDS[k])) for f, k in zip(free, kinds))
        self = cls(stack, free, b, ())
        x0 = [float(start[f]) if f in start else self._stack_value(f) for f in free]
        for f, v, (lo, hi) in zip(free, x0, b):
            if not lo <= v <= hi:
                raise ValueError(f"start value of {f} = {v:g} is outside its bounds [{lo:g}, {hi:g}]")
        return cls(stack, free, b, tuple(x0))

    # ------------------------------------------------------------------ values
    def _stack_value(self, name: str) -> float:
        layers = self.stack.layers
        nk = [complex(l.material.nk(550.0).flat[0]) for l in layers]
        if name == "period_nm":
            return float(sum(l.thickness_nm for l in layers[:2]))
        if name in ("d_high_nm", "d_low_nm"):
            return float(layers[0 if name == "d_high_nm" else 1].thickness_nm)
        if name in ("n_high", "n_low"):
            return nk[0 if name == "n_high" else 1].real
        if name in ("k_high", "k_low", "k"):
            return nk[1 if name == "k_low" else 0].imag
        if name in ("gradient", "background"):
            return 0.0
        if name == "scale":
            return 1.0
        m = _LAYER.match(name)
        i = int(m.group(2))
        return {"d": layers[i].thickness_nm, "n": nk[i].real, "k": nk[i].imag}[m.group(1)]

    @property
    def lower(self) -> np.ndarray:
        return np.array([b[0] for b in self.bounds])

    @property
    def upper(self) -> np.ndarray:
        return np.array([b[1] for b in self.bounds])

    def named(self, x) -> dict:
        return dict(zip(self.free, x))

    def layer_values(self, x):
        """(thicknesses, {layer: (n, k)}, scale, background) for the vector ``x`` (floats or
        Dr.Jit values): only layers whose index is free appear in the dict."""
        p = self.named(x)
        layers = self.stack.layers
        N = len(layers)
        d = [l.thickness_nm for l in layers]
        if "period_nm" in p:
            period0 = sum(d[:2])
            d = [di / period0 * p["period_nm"] for di in d]
        for i in range(N):
            tied = "d_high_nm" if i % 2 == 0 else "d_low_nm"
            if tied in p:
                d[i] = p[tied] + 0.0 * d[i]
            if f"d{i}_nm" in p:
                d[i] = p[f"d{i}_nm"]
        if "gradient" in p and N > 1:
            d = [di * (1.0 + p["gradient"] * (i / (N - 1) - 0.5)) for i, di in enumerate(d)]
        nk = {}
        for i, layer in enumerate(layers):
            side = "high" if i % 2 == 0 else "low"
            keys_n = [f"n_{side}", f"n{i}"]
            keys_k = [f"k_{side}", "k", f"k{i}"]
            if any(k in p for k in keys_n + keys_k):
                z = complex(layer.material.nk(550.0).flat[0])
                n = next((p[k] for k in reversed(keys_n) if k in p), z.real)
                k = next((p[k] for k in reversed(keys_k) if k in p), z.imag)
                nk[i] = (n, k)
        return d, nk, p.get("scale", 1.0), p.get("background", 0.0)

    def layer_jacobian(self, x):
        """d thickness_i / d x_j, (layers, P) [nm], and {layer: (d n_i / d x_j, d k_i / d x_j)}
        ((P,) each) at ``x``, exact: :meth:`layer_values` is polynomial in ``x``, so a complex
        step (x_j + i h, h = 1e-30) gives its derivatives to rounding, without a difference."""
        x = np.asarray(x, dtype=np.float64)
        h = 1e-30
        P = len(x)
        # all P steps at once: parameter i is the vector (x_i + i h delta_ij)_j
        d, nk, _, _ = self.layer_values(list(x[:, None] + 1j * h * np.eye(P)))

        def slope(v):
            return np.broadcast_to(np.imag(v) / h, (P,)).copy()

        return np.array([slope(v) for v in d]).reshape(len(d), P), {i: (slope(n), slope(k)) for i, (n, k) in nk.items()}

    def stack_at(self, x, repeats: int | None = None) -> Stack:
        """The :class:`Stack` of the vector ``x`` (NumPy floats)."""
        d, nk, _, _ = self.layer_values([float(v) for v in x])
        layers = [Layer(complex(*nk[i]) if i in nk and nk[i][1] else (nk[i][0] if i in nk else l.material), d[i])
                  for i, l in enumerate(self.stack.layers)]
        return Stack(layers, self.stack.incident, self.stack.substrate)

    def with_periods(self, periods: int, unit_layers: int = 2) -> "StackParameters":
        """The same parameters on a stack of ``periods`` repeats of the first ``unit_layers``;
        refused for a stack that is not such a repeat (the layers after the unit were dropped,
        unsaid: a 5-layer stack came back as 12 layers of its first two)."""
        layers = list(self.stack.layers)
        unit = layers[:unit_layers]
        odd = next((k for k, layer in enumerate(layers) if len(unit) < unit_layers or layer != unit[k % unit_layers]),
                   None)
        if odd is not None or len(layers) % unit_layers:
            where = f"layer {odd + 1} is not layer {odd % unit_layers + 1}'s repeat" if odd is not None else \
                f"{len(layers)} layers are no whole number of {unit_layers}-layer periods"
            raise ValueError(f"periods: the stack is not a repeat of its first {unit_layers} layers ({where}); a "
                             f"period scan repeats that unit: give a periodic stack, or drop periods")
        stack = Stack.periodic(unit, periods, self.stack.incident, self.stack.substrate)
        return StackParameters.build(stack, self.free, dict(zip(self.free, self.bounds)), dict(zip(self.free, self.start)))
