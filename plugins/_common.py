"""Glue shared by the multilayer BSDFs: reading the stack from Mitsuba properties, the
differentiable parameters exposed through ``traverse``, and the per-path multilayer response
(exact Dr.Jit recursion or precomputed table) in the variant's colour representation.

Nothing here does optics: the numbers come from :mod:`calidea_mi.optics`.
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

from calidea_mi.optics import ConstantIndex, Layer, Stack
from calidea_mi.optics.schema import PLUGIN_PROPERTIES, is_stack_property
from calidea_mi.optics.cmath import DrComplex
from calidea_mi.optics.solver import Response
from calidea_mi.optics.drjit_backend import LOOP_LAYERS, polarized_channels, stack_response, stack_response_loop
from calidea_mi.optics.table import CHANNELS, ResponseTable, critical_ratio, snell_cos_squared
from calidea_mi.spectral import MITSUBA_RANGE_NM, mitsuba_wavelengths

#: The plugins' own parameters (the stack's are :data:`calidea_mi.optics.schema.PLUGIN_PROPERTIES`):
#: name -> (type, description).
PLUGIN_OPTIONS = {
    "transmission": ("boolean", "keep the transmitted lobe (default: true unless the substrate absorbs)"),
    "method": ("string", "'table' (precomputed R(lambda, cos theta), default) or 'exact' (layer recursion "
                         "per sample); a parameter with gradients enabled always runs exact"),
    "table_step_nm": ("float", "wavelength step of the table at its shortest wavelength [nm] (default 0.25; "
                               "nodes uniform in 1 / wavelength)"),
    "table_cos_samples": ("integer", "cos(theta) nodes of the table (default 512)"),
    "rgb_wavelengths": ("integer", "RGB/mono with 'exact': quadrature wavelengths per evaluation (default 64)"),
}
#: RGB / mono with the exact recursion: wavelengths per evaluation (default of ``rgb_wavelengths``).
#: Against the 1-nm table's channels (0.5-nm reference): 16 were 6.8e-3 off on the paper's stack
#: and 1.3e-2 on a 1-um film (a colour that changed when gradients switched the exact recursion
#: on), 32 5.8e-5 / 2.2e-4, 64 2.5e-5 / 2.0e-5.
RGB_WAVELENGTHS = 64
#: Every parameter of the multilayer plugins: name -> (type, description).
COMMON_PARAMETERS = {**PLUGIN_PROPERTIES, **PLUGIN_OPTIONS}

#: A side's table is used only if its measured max interpolation error (any channel) is below this.
TABLE_TOLERANCE = 1e-4


def _lossless(material) -> bool:
    """No absorption over Mitsuba's wavelength range."""
    return bool(np.all(material.nk(mitsuba_wavelengths(5.0)).imag == 0))


class PluginError(ValueError):
    """A bad plugin parameter; the message names the plugin, the parameter and the value."""


def _number(plugin, props, key, default, minimum, integer=False):
    if key not in props:
        return default
    value = props[key]
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not ok or (integer and not float(value).is_integer()) or not np.isfinite(float(value)):
        kind = "an integer" if integer else "a finite number"
        raise PluginError(f"{plugin}: parameter '{key}' must be {kind}, got {value!r}")
    if value < minimum:
        raise PluginError(f"{plugin}: parameter '{key}' must be >= {minimum}, got {value!r}")
    return int(value) if integer else float(value)


def negation(mask):
    """``~mask`` for a Dr.Jit mask, ``not mask`` for a scalar variant's Python bool (whose
    ``~True`` is -2, a true value)."""
    return (not mask) if isinstance(mask, bool) else ~mask


def choice(plugin: str, key: str, value, allowed: tuple):
    """``value`` of the string option ``key`` if it is one of ``allowed``, else a PluginError
    naming the plugin, the parameter, the allowed values and the value."""
    if value not in allowed:
        names = " or ".join(repr(name) for name in allowed)
        raise PluginError(f"{plugin}: parameter '{key}' must be {names}, got {value!r}")
    return value


def parse_stack(plugin: str, props, allowed_extra: dict) -> dict:
    """Read and validate a multilayer description from Mitsuba ``Properties``.

    The stack comes from :meth:`Stack.from_plugin_properties` (the one schema); this adds the
    plugins' options. Returns a dict with ``stack``, ``transmission``, ``method``, the table
    settings, ``rgb_wavelengths`` and the ``allowed_extra`` keys that were given.
    """
    props = {key: props[key] for key in props.keys()}     # Mitsuba Properties -> dict
    keys = list(props)
    for key in keys:
        if not is_stack_property(key) and key not in PLUGIN_OPTIONS and key not in allowed_extra:
            allowed = ", ".join(sorted(COMMON_PARAMETERS) + sorted(allowed_extra))
            raise PluginError(f"{plugin}: unknown parameter '{key}' (allowed: {allowed})")
    try:
        stack = Stack.from_plugin_properties({k: props[k] for k in keys if is_stack_property(k)}, _resolve,
                                             max_layers=max_layers())
    except (ValueError, TypeError) as e:
        raise PluginError(f"{plugin}: {e}") from None
    absorbing = stack.substrate.k > 0
    transmission = props["transmission"] if "transmission" in keys else not absorbing
    if not isinstance(transmission, bool):
        raise PluginError(f"{plugin}: parameter 'transmission' must be a boolean, got {transmission!r}")
    if transmission and absorbing:
        raise PluginError(f"{plugin}: 'transmission' cannot be true with an absorbing substrate "
                          f"(int_k = {stack.substrate.k}): refraction into an absorber is not a ray")
    method = choice(plugin, "method", props["method"] if "method" in keys else "table", ("table", "exact"))
    lo, hi = MITSUBA_RANGE_NM
    for m in _unique_materials(stack, media=False):
        try:
            m.check_range(lo, hi, who=plugin)
        except ValueError as e:
            text = str(e).removeprefix(f"{plugin}: ")      # (its message may name the plugin already)
            raise PluginError(f"{plugin}: {text} (Mitsuba samples {lo:g}-{hi:g} nm)") from None
    cfg = dict(stack=stack, transmission=transmission, method=method, table_wavelength_axis="wavenumber",
               table_step_nm=_number(plugin, props, "table_step_nm", 0.25, 1e-3),
               # (3: a critical axis, the denser side's, needs a node at the kink and one either side)
               table_cos_samples=_number(plugin, props, "table_cos_samples", 512, 3, integer=True),
               rgb_wavelengths=_number(plugin, props, "rgb_wavelengths", RGB_WAVELENGTHS, 2, integer=True))
    cfg.update({key: props[key] for key in allowed_extra if key in keys})
    return cfg


def _resolve(path: str) -> Path:
    try:
        import mitsuba as mi
        return Path(str(mi.file_resolver().resolve(path)))
    except Exception:  # no Mitsuba thread (plain Python use)
        return Path(path)


def _unique_materials(stack: Stack, media: bool = True) -> list:
    """The distinct materials of ``stack`` (layers, and the media if ``media``), once each."""
    mats = ([stack.incident, stack.substrate] if media else []) + [l.material for l in stack.layers]
    return list({id(m): m for m in mats}.values())



def optical_thickness_nm(stack: Stack) -> float:
    """The layers' total optical thickness sum(|n| d) [nm] at Mitsuba's shortest wavelength
    (where phases grow fastest)."""
    lam = float(MITSUBA_RANGE_NM[0])
    index = {id(m): abs(complex(m.nk(lam).flat[0])) for m in _unique_materials(stack, media=False)}
    return float(sum(index[id(l.material)] * l.thickness_nm for l in stack.layers))


#: Above this total optical thickness [nm] the exact recursion runs in float64 (cast in and out,
#: differentiable; ~3x slower on LLVM): a float32 phase errs in R by ~5e-10 n d (measured on one
#: n = 1.5 layer, 360-830 nm, against the float64 NumPy solver: 1.5e4 nm optical 1e-5 at 60 deg,
#: 4.5e4 nm 3.6e-5, 1.5e5 nm 1.1e-4, 1.5e6 nm 1.2e-3, and NaN from 1.5e12 nm). Below it float32
#: errs by < 3.5e-5, a third of the tables' bound (the paper's stack: 1.8 um optical).
DOUBLE_PHASE_OPTICAL_NM = 4.5e4


def _cast(value, to_double: bool):
    """A Dr.Jit value, :class:`DrComplex` or Python number in float64 (``to_double``) or float32."""
    import drjit as dr
    if isinstance(value, DrComplex):
        return DrComplex(_cast(value.re, to_double), _cast(value.im, to_double))
    if value is None or isinstance(value, (int, float)):
        return value
    cast = dr.float64_array_t if to_double else dr.float32_array_t
    return cast(type(value))(value)


#: A table is not even built when its predicted error exceeds the bound this many times.
HOPELESS = 10.0


def predicted_table_error(stack: Stack, step_nm: float, cos_samples: int) -> float:
    """A cheap upper estimate of a table's interpolation error, before building it.

    Linear interpolation of a fringe of period P on a grid of step h errs by up to
    (h^2 / 8) (2 pi / P)^2. A stack of total thickness D and optical thickness D_opt has
    fringes of period lambda^2 / (2 D_opt) in wavelength and about lambda n_min / (2 D) in
    cos(theta) at the shortest wavelength. Measured on the paper's stack: 12 layers pass
    (4e-5; predicted 3.5e-4), 16 fail (1.1e-4; predicted 6e-4), 100 fail (0.12; predicted 0.024).
    """
    if not stack.layers:
        return 0.0
    lam = float(MITSUBA_RANGE_NM[0])
    n_min = min(abs(complex(m.nk(lam).flat[0])) for m in _unique_materials(stack, media=False))
    D, D_opt = float(sum(l.thickness_nm for l in stack.layers)), optical_thickness_nm(stack)
    if D == 0:
        return 0.0
    period_wl = lam * lam / (2 * D_opt)
    period_cos = lam * n_min / (2 * D)
    h_cos = 1.0 / (cos_samples - 1)
    with np.errstate(over="ignore"):           # (a layer of 1e300 nm: inf, hopeless, not an OverflowError)
        return float(max(np.float64(step_nm) ** 2 / 8 * (2 * np.pi / np.float64(period_wl)) ** 2,
                         h_cos ** 2 / 8 * (2 * np.pi / np.float64(period_cos)) ** 2))


#: Memory per layer of a loaded multilayer BSDF, measured (Mitsuba 3.9: 200 000 layers):
#: the Layer objects, the traversed Dr.Jit values (thickness, n, k) and the loop's gathered arrays.
BYTES_PER_LAYER = 2000
#: Memory of a response table per node and channel (float64 values, float32 upload, the
#: kernel's output and NumPy copies).
TABLE_BYTES_PER_VALUE = 40


def setup_bytes(stack: Stack, method: str, step_nm: float, cos_samples: int, mode: str) -> float:
    """Estimated peak memory [bytes] of a multilayer BSDF's set-up: the layers, plus the tables
    of ``method="table"`` (two sides) unless they are predicted hopeless (not built)."""
    lo, hi = MITSUBA_RANGE_NM
    nodes = (int(np.ceil((hi - lo) / step_nm)) + 1) * cos_samples
    table = nodes * len(CHANNELS[mode]) * TABLE_BYTES_PER_VALUE * 2
    if method != "table" or predicted_table_error(stack, step_nm, cos_samples) > HOPELESS * TABLE_TOLERANCE:
        table = 0
    return table + len(stack.layers) * BYTES_PER_LAYER


def memory_budget() -> float:
    """A quarter of the machine's physical memory [bytes]: the most one BSDF's set-up may take."""
    from calidea_mi import resources
    return resources.physical_memory_bytes() / 4


def check_setup_memory(plugin: str, stack: Stack, method: str, step_nm: float, cos_samples: int,
                       mode: str) -> None:
    """Refuse (one line naming the parameters) a set-up that would need more than
    :func:`memory_budget`, before any of it is allocated."""
    need = setup_bytes(stack, method, step_nm, cos_samples, mode)
    if need > memory_budget():
        raise PluginError(
            f"{plugin}: method={method!r} with 'table_step_nm'={step_nm:g} and 'table_cos_samples'="
            f"{cos_samples} would need about {need / 2 ** 30:.1f} GiB for its tables, more than a quarter "
            f"of this machine's memory ({4 * memory_budget() / 2 ** 30:.1f} GiB); use a coarser grid or "
            f"method='exact'")


def max_layers() -> int:
    """The most layers (``layer_<i>_*`` x ``repeat``) a BSDF may have within :func:`memory_budget`."""
    return int(memory_budget() // BYTES_PER_LAYER)


class _SetupProgress:
    """A tqdm bar on stderr over the table set-ups (one per side), shown only when their
    estimated time exceeds :data:`PROGRESS_AFTER_S`."""

    def __init__(self, plugin: str, stack: Stack, step_nm: float, cos_samples: int, sides: int,
                 seconds_per_layer_node: float | None = None):
        lo, hi = MITSUBA_RANGE_NM
        nodes = (int(np.ceil((hi - lo) / step_nm)) + 1) * cos_samples
        rate = SECONDS_PER_LAYER_NODE if seconds_per_layer_node is None else seconds_per_layer_node
        self.estimate_s = rate * max(len(stack.layers), 1) * nodes * sides
        self.bar = None
        if self.estimate_s > PROGRESS_AFTER_S:
            from tqdm import tqdm
            self.bar = tqdm(total=sides, desc=f"{plugin}: response tables ({len(stack.layers)} layers)",
                            unit="side", file=sys.stderr)

    def update(self):
        if self.bar is not None:
            self.bar.update(1)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.close()


#: Table set-up time per layer and grid node (Dr.Jit LLVM, float64, measured: 100 layers, 1e6
#: nodes, 6 s), and the estimated set-up time above which progress is shown.
SECONDS_PER_LAYER_NODE = 6e-8
PROGRESS_AFTER_S = 2.0


def rgb_channel_weights(wavelengths_nm: np.ndarray, mono: bool = False) -> np.ndarray:
    """Weights w[c, j] turning a reflectance sampled at ``wavelengths_nm`` into linear sRGB (or
    luminance Y if ``mono``) under D65: channel = sum_j w[c, j] R(lambda_j), with R = 1 giving 1.

    The tristimulus weights are :func:`calidea_mi.color.weighting_matrix` (colour-science's
    integration under D65), mapped through colour-science's XYZ -> sRGB matrix.
    """
    import colour
    from calidea_mi.color import weighting_matrix
    W = weighting_matrix(np.asarray(wavelengths_nm, dtype=np.float64), "D65").T      # (3, N) XYZ
    w = W[1:2] if mono else colour.RGB_COLOURSPACES["sRGB"].matrix_XYZ_to_RGB @ W
    return w / w.sum(axis=1, keepdims=True)


class LayerResponse:
    """The multilayer response for one BSDF instance, in the active variant's representation.

    ``evaluate(wavelengths, cos_abs, front)`` returns per-path channel values:
    ``(R, T)`` (unpolarized spectral, RGB or mono) or the eight polarized channels of
    :data:`calidea_mi.optics.table.CHANNELS` (each an ``UnpolarizedSpectrum``), for light hitting
    the front (``front`` True: from ext_ior) or the back (from the substrate).
    """

    def __init__(self, mi, plugin: str, cfg: dict):
        self.mi = mi
        self.plugin = plugin
        self.stack: Stack = cfg["stack"]
        self.transmission: bool = cfg["transmission"]
        self.method: str = cfg["method"]
        self.table_step_nm = cfg["table_step_nm"]
        self.table_cos_samples = cfg["table_cos_samples"]
        #: the spectral tables' wavelength axis (see ResponseTable): "wavenumber" for the BSDFs
        self.table_wavelength_axis = cfg.get("table_wavelength_axis", "wavelength")
        self.polarized = bool(mi.is_polarized)
        self.spectral = bool(mi.is_spectral)
        self.rgb = bool(mi.is_rgb)
        self.mono = bool(mi.is_monochromatic)
        if self.polarized and not self.spectral:     # (its first sample crashed inside the Mueller maths)
            raise PluginError(f"{plugin}: variant {mi.variant()!r} is not supported: a polarized render needs a "
                              f"spectral variant (llvm_ad_spectral_polarized), or drop the polarization (llvm_ad_mono)")
        self.mode = "polarized" if self.polarized else "unpolarized"
        self.scalar = mi.variant().startswith("scalar")
        if self.scalar and self.method == "table":
            self.method = "exact"  # scalar variants trace one path at a time: no gathers
        if not self.spectral:
            self.rgb_wl = np.linspace(380.0, 780.0, cfg["rgb_wavelengths"])
            self.rgb_w = rgb_channel_weights(self.rgb_wl, mono=self.mono)
        check_setup_memory(plugin, self.stack, self.method, self.table_step_nm, self.table_cos_samples,
                           self.mode)
        #: the method evaluating now: "exact" while a traversed parameter has gradients enabled
        self.active_method = self.method
        self._choose_precision()
        self._init_parameters()
        self._build_tables()

    def _choose_precision(self):
        """Whether the exact recursion runs in float64 (a stack whose phases float32 cannot
        resolve: :data:`DOUBLE_PHASE_OPTICAL_NM`; nothing to do where Float is float64)."""
        import drjit as dr
        single = self.scalar or dr.type_v(self.mi.Float) == dr.VarType.Float32
        self.double_phase = single and optical_thickness_nm(self.stack) > DOUBLE_PHASE_OPTICAL_NM

    # ------------------------------------------------------------ parameters (traverse)
    def _init_parameters(self):
        Float = self.mi.Float
        self._tracked = set()
        self.thickness = [Float(l.thickness_nm) for l in self.stack.layers]
        self.index_n, self.index_k = {}, {}
        for i, layer in enumerate(self.stack.layers):
            if isinstance(layer.material, ConstantIndex):
                self.index_n[i] = Float(layer.material.n)
                self.index_k[i] = Float(layer.material.k)

    def _restore_parameters(self):
        """Put the last accepted stack's values back into the traversed parameters, in place (a
        refused ``params.update()`` had left the exact recursion reading the refused value)."""
        if self.scalar:
            self._init_parameters()
            return
        import drjit as dr
        Float = self.mi.Float

        def put(variable, value, name):         # (in place, with gradients where the last accepted update had them)
            self.mi.set_property(variable, Float(value))
            if name in self._tracked:
                dr.enable_grad(variable)
        for i, layer in enumerate(self.stack.layers):
            put(self.thickness[i], layer.thickness_nm, f"layer_{i}_thickness_nm")
            if i in self.index_n:
                put(self.index_n[i], layer.material.n, f"layer_{i}_index")
                put(self.index_k[i], layer.material.k, f"layer_{i}_k")

    def _traversed(self):
        """(name, value) of every exposed parameter."""
        for i, d in enumerate(self.thickness):
            yield f"layer_{i}_thickness_nm", d
        for i in self.index_n:
            yield f"layer_{i}_index", self.index_n[i]
            yield f"layer_{i}_k", self.index_k[i]

    def traverse(self, cb):
        """Every layer parameter is differentiable: with gradients enabled on any of them the
        response is evaluated by the exact recursion, whatever ``method`` says."""
        for name, value in self._traversed():
            cb.put(name, value, self.mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys=()):
        """Rebuild the Python-side stack from the traversed values; evaluate exactly while any
        of them has gradients enabled, else rebuild the tables of ``method="table"``."""
        import drjit as dr
        layers = []
        scalar = lambda v: float(v if self.scalar else v[0])
        for i, layer in enumerate(self.stack.layers):
            mat = layer.material
            try:
                if i in self.index_n:
                    mat = ConstantIndex(scalar(self.index_n[i]), scalar(self.index_k[i]))
                layers.append(Layer(mat, scalar(self.thickness[i])))
            except ValueError as e:
                self._restore_parameters()
                raise PluginError(f"{self.plugin}: layer {i}: {e} (the update is undone)") from None
        self.stack = Stack(layers, self.stack.incident, self.stack.substrate)
        self._choose_precision()
        #: the parameters with gradients at the last accepted update (a refused one restores them)
        self._tracked = set() if self.scalar else {name for name, v in self._traversed() if dr.grad_enabled(v)}
        grads = not self.scalar and any(dr.grad_enabled(v) for _, v in self._traversed())
        self.active_method = "exact" if grads else self.method
        self._build_tables()

    # ------------------------------------------------------------ tables
    def _build_tables(self):
        """Tables for ``active_method == "table"``: per side (0 front, 1 back) a table, or None
        where the exact recursion serves that side (a table that cannot meet
        :data:`TABLE_TOLERANCE`, or the back side served from the front one by reciprocity)."""
        self.tables = [None, None]
        self.table_errors = []
        self.back_by_reciprocity = False
        #: channel indices the table lookups gather (:meth:`_gathered_channels`)
        self.table_channels = ()
        #: cos theta below which the back table is not used (total reflection, exact there)
        self.back_exact_below = 0.0
        #: the front and back tables joined (one lookup per hit), where both sides have one
        self.joined = None
        for m in _unique_materials(self.stack):
            m.prepare_drjit(self.mi.Float)   # the exact path may serve a side whose table is too coarse
        if self.active_method != "table":
            return
        if not self.spectral:
            self._build_rgb_tables()
            return
        predicted = predicted_table_error(self.stack, self.table_step_nm, self.table_cos_samples)
        if predicted > HOPELESS * TABLE_TOLERANCE:
            # the stack's fringes are far finer than the grid: no table could pass, skip its cost
            # (the prediction holds for both sides: the same layers)
            self.table_errors = [predicted] * (1 + self.transmission)
            return
        with _SetupProgress(self.plugin, self.stack, self.table_step_nm, self.table_cos_samples,
                            1 + self.transmission) as bar:
            # Lossless layers: the substrate side needs no table of its own. By reciprocity
            # T_back(theta_sub) = T_front(theta_ext) at the Snell-conjugate angle, and R_back =
            # 1 - T_back (= 1 beyond the critical angle); polarized, (t_s* t_p) f is the same too
            # and the table adds the reversed stack's r_s* r_p (mode "reciprocal"). The front
            # table serves both sides, on the exterior's angles: no critical-angle kink. Without
            # a front table (too coarse for this stack) both sides are exact.
            recip = self._reciprocal_possible()
            mode = "reciprocal" if recip and self.polarized else self.mode
            self.tables[0] = self._spectral_table(self.stack, bar, mode)
            self.back_by_reciprocity = recip and self.tables[0] is not None
            if self.transmission and not self.back_by_reciprocity:
                self.tables[1] = self._back_table(bar)
        if self.tables[0] is not None and self.tables[1] is not None:
            # both sides in one array: a hit looks its side up with one gather
            self.joined = ResponseTable.joined(self.tables)
            for t, table in enumerate(self.tables):      # views of the joined values: no second copy
                table.values = self.joined.values[t:t + 1]
        self.table_channels = self._gathered_channels()
        for table in [self.joined] if self.joined is not None else self.tables:
            if table is not None:
                table.prepare_drjit(self.mi.Float, self.table_channels)     # before any kernel is traced

    def _reciprocal_possible(self) -> bool:
        """Whether the front table can serve the substrate side (see :meth:`_build_tables`):
        lossless layers; polarized, also a denser substrate (the back's conjugate angle real)."""
        if not self.transmission or not all(_lossless(m) for m in _unique_materials(self.stack, media=False)):
            return False
        return self.mode == "unpolarized" or self.stack.substrate.n > self.stack.incident.n

    def _gathered_channels(self) -> tuple:
        """The channels a lookup gathers: those the lobes need. Unpolarized: R, T, or T alone
        by reciprocity (R = 1 - T), or R alone without a transmitted lobe; polarized: all 8,
        or the reflection's 4 without a transmitted lobe."""
        if self.mode == "unpolarized":
            return (1,) if self.back_by_reciprocity else (0, 1) if self.transmission else (0,)
        return tuple(range(8)) if self.transmission else (0, 1, 2, 3)

    def _table_values(self, table, wl, cos_abs, side=0, *, samples=None):
        """All channels (``UnpolarizedSpectrum``) from ``table``, gathering only
        :attr:`table_channels` (the others, unused by the lobes, are 0)."""
        U = self.mi.UnpolarizedSpectrum
        looked_up = table.lookup_drjit(wl, cos_abs, side, self.table_channels, samples=samples)
        got = dict(zip(self.table_channels, looked_up))
        return [U(got[c]) if c in got else U(0.0) for c in range(len(CHANNELS[self.mode]))]

    def _reversed(self) -> Stack:
        """The stack seen from the substrate (built once per stack)."""
        if getattr(self, "_reversed_of", None) is not self.stack:
            self._reversed_stack, self._reversed_of = self.stack.reversed(), self.stack
        return self._reversed_stack

    def _spectral_table(self, side: Stack, bar, mode=None) -> ResponseTable | None:
        """The table of one side (channels of ``mode``, default the variant's) if it meets the
        bound (measured), else None (exact)."""
        table = ResponseTable(side, MITSUBA_RANGE_NM, self.table_step_nm, self.table_cos_samples, mode or self.mode,
                              wavelength_axis=self.table_wavelength_axis)
        err = max(table.quantize().max_error(n_probe=4096).values())       # 16-bit values measured
        self.table_errors.append(err)
        bar.update()
        if err > TABLE_TOLERANCE:
            # e.g. a stack whose fringes are finer than the grid
            return None
        return table

    def _build_rgb_tables(self):
        """RGB / mono: the spectrum integrated per channel once, on a 1-nm grid: the response
        table weighted by the channels' colour-matching weights, a table in cos only, measured
        between its nodes; a side beyond :data:`TABLE_TOLERANCE` makes the plugin exact (a
        coarse ``table_cos_samples`` had been used as it came: 16 nodes erred by 0.009 in R, 3 by
        0.46, with no word)."""
        wl = mitsuba_wavelengths(1.0)
        w = rgb_channel_weights(wl, mono=self.mono)
        sides = [self.stack] + ([self._reversed()] if self.transmission else [])
        with _SetupProgress(self.plugin, self.stack, 1.0, self.table_cos_samples, len(sides)) as bar:
            for i, s in enumerate(sides):
                # a side seen from the denser medium on a critical axis (nodes crowd the kink where
                # total reflection begins: on a cos axis the paper's substrate side was 0.07 off there)
                axis = "critical" if critical_ratio([s]) is not None else "cos"     # (either side may be denser)
                base = ResponseTable(s, cos_samples=self.table_cos_samples, wavelength_nodes_nm=wl, axis=axis)
                self.tables[i] = base.weighted(w)                  # nodes: R, G, B (or Y)
                self.table_errors.append(self.tables[i].weighted_max_error())
                bar.update()
        if max(self.table_errors) > TABLE_TOLERANCE:
            self.tables, self.active_method = [None, None], "exact"
            return
        for table in self.tables[:len(sides)]:
            table.prepare_drjit(self.mi.Float, nodes=True)         # (read by lookup_node_drjit)

    # ------------------------------------------------------------ evaluation
    def _exact(self, stack_side, reverse: bool, wl, cos_abs, want_t: bool, double: bool | None = None):
        """The exact recursion: unrolled on the traversed values (differentiable) for few layers
        or while gradients are enabled, else one symbolic loop over the layers (a kernel whose
        size does not grow with their number). A thick stack (``double_phase``) runs in float64,
        its result cast back to the variant's float32."""
        if double is None and self.double_phase:
            resp = self._exact(stack_side, reverse, _cast(wl, True), _cast(cos_abs, True), want_t, double=True)
            return Response(*(_cast(getattr(resp, f.name), False) for f in dataclasses.fields(Response)))
        double = bool(double)
        n_layers = len(self.thickness)
        if not self.scalar and n_layers > LOOP_LAYERS:
            import drjit as dr
            if not any(dr.grad_enabled(v) for _, v in self._traversed()):
                return stack_response_loop(stack_side, wl, cos_abs, transmission=want_t, double=double)
        order = list(range(n_layers))[::-1] if reverse else list(range(n_layers))
        as_used = (lambda v: _cast(v, True)) if double else (lambda v: v)
        thickness = [as_used(self.thickness[i]) for i in order]
        nk = {j: DrComplex(as_used(self.index_n[i]), as_used(self.index_k[i]))
              for j, i in enumerate(order) if i in self.index_n}
        return stack_response(stack_side, wl, cos_abs, thickness_nm=thickness, nk=nk, transmission=want_t,
                              double=double)

    def _side(self, side: int, wl, cos_abs, mask=None, *, samples=None):
        """Channels for one side (0 front, 1 back) as a list of ``UnpolarizedSpectrum``; the
        exact recursion runs only on the lanes of ``mask`` (None: all) that need it
        (``samples``: see :meth:`evaluate`)."""
        U = self.mi.UnpolarizedSpectrum
        if self.active_method == "table" and not self.spectral:
            return self._rgb_table(side, cos_abs)
        if self.active_method == "table" and side == 1 and self.back_by_reciprocity:
            return self._reciprocal_values(wl, cos_abs, self.mi.Bool(False), samples=samples)
        if self.active_method == "table" and self.tables[side] is not None:
            values = lambda: self._table_values(self.tables[side], wl, cos_abs, 0, samples=samples)  # noqa: E731
            if side == 0 or self.back_exact_below == 0.0:
                return values()
            tir = cos_abs < self.back_exact_below              # total reflection: exact there
            return self._exact_where(tir if mask is None else tir & mask, side, wl, cos_abs, values)
        return self._exact_where(mask, side, wl, cos_abs, None)

    def _exact_channels(self, side: int, wl, cos_abs, spectrum: bool = True):
        """The exact recursion's channels for one side (``UnpolarizedSpectrum`` values if
        ``spectrum``, else shaped like ``wl``)."""
        as_value = self.mi.UnpolarizedSpectrum if spectrum else (lambda v: v)
        stack_side = self.stack if side == 0 else self._reversed()
        resp = self._exact(stack_side, side == 1, wl, cos_abs, self.transmission)
        if self.mode == "unpolarized":
            return [as_value(0.5 * (resp.R_s + resp.R_p)), as_value(0.5 * (resp.T_s + resp.T_p))]
        ch = polarized_channels(resp)
        return [as_value(ch[name]) for name in CHANNELS["polarized"]]

    def _exact_where(self, mask, side: int, wl, cos_abs, otherwise, channels=None):
        """The exact channels (indices ``channels``, default all) on the lanes of ``mask``,
        ``otherwise()`` (a function giving them elsewhere; None: zeros) on the others: a
        symbolic ``if``, so that the recursion costs nothing in packets of lanes that need none
        (plain evaluation in scalar variants, while gradients are enabled, or without a mask;
        there, without ``otherwise``, on all lanes). ``otherwise`` is called
        after the ``if``: values live across it cost even when it is not taken (spills around
        the recursion's loop; measured ~8 % of a polarized render)."""
        import drjit as dr
        grads = any(dr.grad_enabled(v) for _, v in self._traversed())
        picked = range(len(CHANNELS[self.mode])) if channels is None else channels
        compute = lambda w, c: tuple(self._exact_channels(side, w, c)[k] for k in picked)  # noqa: E731
        if mask is None or self.scalar or grads:
            exact = compute(wl, cos_abs)
            if otherwise is None or mask is None:
                return list(exact)             # (the callers select the masked lanes themselves)
            return [dr.select(mask, a, b) for a, b in zip(exact, otherwise())]
        U = self.mi.UnpolarizedSpectrum
        zeros = tuple(dr.zeros(U, dr.width(cos_abs)) for _ in picked)
        exact = dr.if_stmt((wl, cos_abs), mask, compute, lambda w, c: zeros, label="calidea_mi.exact_side")
        if otherwise is None:
            return list(exact)
        return [dr.select(mask, a, b) for a, b in zip(exact, otherwise())]

    def _cos_outside(self, cos_abs):
        """cos theta in the exterior of light hitting the back at ``cos_abs`` (Snell), and
        whether it is totally reflected there."""
        import drjit as dr
        cos2_ext = snell_cos_squared(cos_abs, self.stack.substrate.n, self.stack.incident.n)
        return dr.safe_sqrt(cos2_ext), cos2_ext <= 0

    def _reciprocal_values(self, wl, cos_abs, front, *, samples=None):
        """Both sides from the front table (lossless layers, see :meth:`_build_tables`): the
        substrate side at the exterior angle, R = 1 - T; polarized, the reversed stack's
        r_s* r_p from its own channels, and the exact recursion beyond the critical angle
        (guided modes of the layers turn its phase too fast for a table)."""
        import drjit as dr
        U = self.mi.UnpolarizedSpectrum
        cos_ext, tir = self._cos_outside(cos_abs)
        at = dr.select(front, cos_abs, cos_ext)
        if not self.polarized:
            T = self.tables[0].lookup_drjit(wl, at, channels=(1,), samples=samples)[0]
            T = dr.select(front | ~tir, T, 0.0)
            return [U(1.0 - T), U(T)]
        total = ~front & tir
        # lossless layers beyond the critical angle: R_s = R_p = 1, T = 0; r_s* r_p exactly
        exact_re, exact_im = self._exact_where(total, 1, wl, cos_abs, None, channels=(2, 3))
        R_s, R_p, rr_re, rr_im, tt_re, tt_im, rrb_re, rrb_im = self.tables[0].lookup_drjit(
            wl, at, samples=samples)
        one, zero = U(1.0), U(0.0)
        return [dr.select(total, one, U(R_s)), dr.select(total, one, U(R_p)),
                dr.select(total, exact_re, U(dr.select(front, rr_re, rrb_re))),
                dr.select(total, exact_im, U(dr.select(front, rr_im, rrb_im))),
                dr.select(total, zero, U(1.0 - R_s)), dr.select(total, zero, U(1.0 - R_p)),
                dr.select(total, zero, U(tt_re)), dr.select(total, zero, U(tt_im))]

    def _both_sides_table(self, wl, cos_abs, front, *, samples=None):
        """Both sides' channels from one table lookup per hit (None where a side has no
        table): the front table at the hit's or, by reciprocity, at the exterior angle; or the
        joined front and back tables (the exact recursion beyond the critical angle where the
        back table misses the bound there)."""
        import drjit as dr
        if self.back_by_reciprocity:
            return self._reciprocal_values(wl, cos_abs, front, samples=samples)
        if self.joined is None:
            return None
        side = dr.select(front, self.mi.UInt32(0), self.mi.UInt32(1))
        values = lambda: self._table_values(self.joined, wl, cos_abs, side, samples=samples)  # noqa: E731
        if self.back_exact_below == 0.0:
            return values()
        tir = ~front & (cos_abs < self.back_exact_below)
        return self._exact_where(tir, 1, wl, cos_abs, values)

    def _back_table(self, bar) -> ResponseTable | None:
        """The substrate side's table, on a :class:`~calidea_mi.optics.table.CriticalAxis`
        where the substrate is the denser medium (no kink at the critical angle), each part
        (light that gets out / total reflection) held to the bound on its own: beyond the
        critical angle, where guided modes of the layers turn the phase of conj(r_s) r_p too
        fast for any table, the exact recursion serves the lanes that get there."""
        side = self._reversed()
        if critical_ratio([side]) is None:
            return self._spectral_table(side, bar)
        table = ResponseTable(side, MITSUBA_RANGE_NM, self.table_step_nm, self.table_cos_samples, self.mode,
                              axis="critical", wavelength_axis=self.table_wavelength_axis).quantize()
        cos_c = table.axis.cos_critical
        out = max(table.max_error(n_probe=4096, cos_range=(cos_c, 1.0)).values())
        tir = max(table.max_error(n_probe=4096, seed=1, cos_range=(0.0, cos_c)).values())
        #: the back table's measured errors: where light gets out, and beyond the critical angle
        self.back_errors = {"out": out, "tir": tir}
        bar.update()
        if out > TABLE_TOLERANCE:
            self.table_errors.append(max(out, tir))
            return None
        self.back_exact_below = cos_c if tir > TABLE_TOLERANCE else 0.0
        self.table_errors.append(out if tir > TABLE_TOLERANCE else max(out, tir))  # where it serves
        return table

    def _rgb_table(self, side, cos_abs):
        """(R, T) per colour channel from the weighted table of one side."""
        table = self.tables[side]
        pairs = [table.lookup_node_drjit(c, cos_abs) for c in range(table.values.shape[1])]
        Color = self.mi.UnpolarizedSpectrum
        return [Color(*[p[0] for p in pairs]), Color(*[p[1] for p in pairs])]

    def evaluate(self, wavelengths, cos_abs, front, *, samples=None):
        """Channel values (``UnpolarizedSpectrum`` each) for hits on the front or back side.
        ``samples`` (two uniform ``Float`` per path; spectral tables only): interpolate the
        tables stochastically (:meth:`ResponseTable.lookup_drjit`: unbiased, half the gathers
        for one channel, a quarter for several); None: bilinear."""
        import drjit as dr
        if not self.spectral and self.active_method == "exact":
            return self._rgb_exact(cos_abs, front)
        wl = wavelengths if self.spectral else None
        if self.active_method == "table" and self.spectral and self.transmission and not self.scalar:
            values = self._both_sides_table(wl, cos_abs, front, samples=samples)
            if values is not None:
                return values
        front_vals = self._side(0, wl, cos_abs, front, samples=samples)
        if not self.transmission:
            # no transmitted lobe: nothing is ever inside; a back-side hit is absorbed
            return [dr.select(front, v, 0.0) for v in front_vals]
        back_vals = self._side(1, wl, cos_abs, negation(front), samples=samples)
        return [dr.select(front, a, b) for a, b in zip(front_vals, back_vals)]

    def _rgb_exact(self, cos_abs, front):
        """RGB / mono with the exact recursion: quadrature over ``rgb_wavelengths`` points."""
        import drjit as dr
        mi = self.mi
        n_ch = self.rgb_w.shape[0]
        acc_R = [0.0] * n_ch
        acc_T = [0.0] * n_ch
        for j, lam in enumerate(self.rgb_wl):
            wl = mi.Float(float(lam)) + 0.0 * cos_abs
            R, T = self._exact_channels(0, wl, cos_abs, spectrum=False)
            if self.transmission:
                Rb, Tb = self._exact_channels(1, wl, cos_abs, spectrum=False)
                R, T = dr.select(front, R, Rb), dr.select(front, T, Tb)
            else:
                R, T = dr.select(front, R, 0.0), dr.select(front, T, 0.0)
            for c in range(n_ch):
                acc_R[c] = acc_R[c] + float(self.rgb_w[c, j]) * R
                acc_T[c] = acc_T[c] + float(self.rgb_w[c, j]) * T
        Color = mi.UnpolarizedSpectrum
        return [Color(*acc_R), Color(*acc_T)]

    def describe(self) -> str:
        s = self.stack
        layers = ", ".join(f"{l.material.name}/{l.thickness_nm:g}nm" for l in s.layers[:6])
        more = f", ... ({len(s.layers)} layers)" if len(s.layers) > 6 else ""
        return (f"  ext_ior = {s.incident.name}, int_ior = {s.substrate.name},\n"
                f"  layers = [{layers}{more}],\n  transmission = {self.transmission}, method = {self.active_method}")


def lobe_flags(mi, kind: str, transmission: bool):
    """(components, flags) of a two-sided BSDF with a ``kind`` ("Delta" or "Glossy") reflection
    lobe and, if ``transmission``, a non-symmetric transmission lobe."""
    sides = mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
    components = [getattr(mi.BSDFFlags, f"{kind}Reflection") | sides]
    if transmission:
        components.append(getattr(mi.BSDFFlags, f"{kind}Transmission") | sides | mi.BSDFFlags.NonSymmetric)
    flags = components[0]
    for c in components[1:]:
        flags = flags | c
    return components, flags
